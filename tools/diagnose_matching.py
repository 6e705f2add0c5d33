"""How many episodes does RememberColor's colour match take to learn, memory aside?

    python tools/diagnose_matching.py                      # RememberColor3, 32 px
    python tools/diagnose_matching.py task=RememberColor5 image_size=64

For each layout seed: the frame with the cue on view (the episode's first) and the frame
where the choices appear (the first of phase 2), the arm held still. A small CNN reads
the two frames stacked on channels and is trained, from scratch, to name the slot of the
cued colour, on each of ``sizes`` training layouts for each of ``updates`` steps of
``batch`` pairs; it is scored on ``test_episodes`` other layouts. The cue is handed to
it, so this measures the comparison alone: a policy trained on fewer demos (or fewer
decision frames) than the classifier needs cannot be expected to learn the task, with
any memory. ``without_cue``: the largest size and updates again with the cue frame
blanked (it should sit at chance). ``net``: ``cnn`` (three convolutions and a head), or
the policy's own ViT reading each frame, with its linear patch embedding
(``vit_patch``) or its pooled-convolution stem (``vit_conv``; ``vision.stem``), and a
transformer layer over both frames' tokens to compare them; or the policy's own path
from the cue to the decision (``memory``: ``MemoryPathMatcher``), with ``policy`` its
fields (``{vision: {stem: conv}, memory: {key_init: query}}``) and ``readout`` how the
fused tokens are read. ``loss=mse``: the slot's place regressed, not the slot classified.
Writes ``out`` (JSON).

    python tools/diagnose_matching.py net=vit_conv "sizes=[250,500,1000,2000]" \
      "updates=[200,400,1000]" without_cue=false out=outputs/diagnose_matching_vit_conv.json
"""

from __future__ import annotations

import time

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch import Tensor, nn

from envs.base import TaskEnv
from envs.registry import task_class
from envs.robot import ACTION_DIM
from envs.tasks.touch import RememberColor
from mvla_rl.config import PolicyConfig
from mvla_rl.data.atomic import write_json
from mvla_rl.encoders.vit import PatchViT
from mvla_rl.encoders.vlc import VisionLanguageCognition
from mvla_rl.memory.module import PerceptualCognitiveMemory

TRAIN_SEED, TEST_SEED = 10_000_000, 20_000_000  # layout seeds: disjoint ranges, not demo seeds
HOLD = np.zeros(ACTION_DIM)  # the arm stays where it is
NETS = ("cnn", "vit_patch", "vit_conv", "memory")
READOUTS = ("attention", "mean", "flat")
LOSSES = ("ce", "mse")


def matching_pairs(task: str, seeds: range, image_size: int) -> tuple[Tensor, Tensor]:
    """(frames uint8 [N, 6, H, W]: cue frame and choice frame stacked, target slot [N])."""
    cls = task_class(task)
    if not issubclass(cls, RememberColor):
        raise ValueError(f"{task} is not a RememberColor task (it has no cue / delay / choice phases)")
    env = TaskEnv(cls, image_size=image_size)
    frames, targets = [], []
    for seed in seeds:
        obs, _ = env.reset(options={"episode_seed": seed})
        cue = obs["image"]
        while env.sim.task.phase < 2:
            obs, *_ = env.step(HOLD)
        frames.append(np.concatenate([cue, obs["image"]], -1))
        targets.append(env.sim.task.target)
    env.close()
    return torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).contiguous(), torch.tensor(targets)


class TokenMatcher(nn.Module):
    """The policy's ViT (``PatchViT``, one layer) tokenises each frame; one transformer
    layer over both frames' tokens (each frame with its own embedding) compares them;
    a linear head reads the choice frame's tokens: [N, 6, H, W] -> logits [N, choices]."""

    def __init__(self, image_size: int, choices: int, stem: str, width: int = 64, patch: int = 8):
        super().__init__()
        self.vit = PatchViT(image_size, patch, width, depth=1, heads=4, stem=stem)
        self.frame = nn.Parameter(torch.randn(2, 1, width) * 0.02)
        layer = nn.TransformerEncoderLayer(
            width, 4, 4 * width, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
        )
        self.joint = nn.TransformerEncoder(layer, 1, enable_nested_tensor=False)
        n = self.vit.grid**2
        self.head = nn.Sequential(nn.LayerNorm(n * width), nn.Linear(n * width, choices))

    def forward(self, x: Tensor) -> Tensor:
        b, _, h, w = x.shape
        tokens = self.vit(x.reshape(b * 2, 3, h, w)).view(b, 2, -1, self.vit.width) + self.frame
        joint = self.joint(tokens.flatten(1, 2)).view(tokens.shape)
        return self.head(joint[:, 1].flatten(1))


class MemoryPathMatcher(nn.Module):
    """The policy's own path from a cue to a decision, as a classifier: the perceptual
    encoder of ``PolicyConfig.memoryvla(**policy)`` (both ViTs and the SE bottleneck)
    tokenises each frame; the choice frame's tokens retrieve from a one-entry bank, the
    cue frame's tokens written 8 steps before, through the policy's perceptual
    ``MemoryStream`` (its retrieval layers, timestep encoding and fusion); the fused tokens
    are read by a learned query's cross-attention and an MLP, pre-LN residuals
    (``attention``: as a DiT block's action token reads them), by their mean (``mean``: as
    the training heads do) or all of them flattened (``flat``: ``TokenMatcher``'s head); a
    linear layer names the slot.
    [N, 6, H, W] -> logits [N, choices]."""

    def __init__(self, image_size: int, choices: int, policy: dict, readout: str, width: int = 64):
        super().__init__()
        if readout not in READOUTS:
            raise ValueError(f"unknown readout {readout!r}: use one of {READOUTS}")
        cfg = PolicyConfig.memoryvla(**policy)
        cfg.vision.image_size = image_size
        self.encoder = VisionLanguageCognition(cfg)
        d, n = cfg.perception.width, self.encoder.tokens_per_view
        cfg.memory.streams = "perceptual"  # the stream the policy builds for its perceptual bank
        self.memory = PerceptualCognitiveMemory(cfg.memory, n, d, self.encoder.cognitive_width).stream[
            "perceptual"
        ]
        self.readout = readout
        if readout == "attention":
            self.query = nn.Parameter(torch.randn(1, 1, width) * 0.02)
            self.norm = nn.LayerNorm(width)
            self.attn = nn.MultiheadAttention(width, 4, kdim=d, vdim=d, batch_first=True)
            self.mlp = nn.Sequential(
                nn.LayerNorm(width), nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width)
            )
            self.head = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, choices))
        else:
            inputs = d if readout == "mean" else n * d
            self.head = nn.Sequential(nn.LayerNorm(inputs), nn.Linear(inputs, choices))

    def tokens(self, x: Tensor) -> Tensor:
        """Frames [B, 3, H, W] in [0, 1] -> the policy's perceptual tokens [B, N, d_p]."""
        raw = self.encoder._raw(x * 255)  # its towers read the frame / 255
        return self.encoder.perception(raw, self.encoder.grid)

    def forward(self, x: Tensor) -> Tensor:
        b, _, h, w = x.shape
        p = self.tokens(x.reshape(b * 2, 3, h, w)).view(b, 2, -1, self.encoder.perceptual_width)
        cue, current = p[:, :1], p[:, 1]
        times = torch.full((b, 1), 8.0)
        fused, _ = self.memory(current, cue, times, torch.ones(b, 1, dtype=torch.bool))
        if self.readout == "mean":
            return self.head(fused.mean(1))
        if self.readout == "flat":
            return self.head(fused.flatten(1))
        q = self.query.expand(b, -1, -1)  # a DiT block's perception attention and MLP, pre-LN residuals
        h = q + self.attn(self.norm(q), fused, fused, need_weights=False)[0]
        h = h + self.mlp(h)
        return self.head(h[:, 0])


def check_net(net: str) -> None:
    if net not in NETS:
        raise ValueError(f"unknown net {net!r}: use one of {NETS}")


def matcher(
    image_size: int, choices: int, net: str, policy: dict | None = None, readout: str = "attention"
) -> nn.Module:
    """``cnn``: three 3x3 convolutions (two with stride 2) and a two-layer head;
    ``vit_patch`` / ``vit_conv``: a ``TokenMatcher`` with that stem; ``memory``: a
    ``MemoryPathMatcher``. [N, 6, H, W] -> logits."""
    check_net(net)
    if net == "memory":
        return MemoryPathMatcher(image_size, choices, policy or {}, readout)
    if net != "cnn":
        return TokenMatcher(image_size, choices, stem=net.removeprefix("vit_"))
    side = image_size // 4
    return nn.Sequential(
        nn.Conv2d(6, 32, 3, padding=1),
        nn.GELU(),
        nn.Conv2d(32, 64, 3, padding=1, stride=2),
        nn.GELU(),
        nn.Conv2d(64, 64, 3, padding=1, stride=2),
        nn.GELU(),
        nn.Flatten(),
        nn.Linear(64 * side * side, 128),
        nn.GELU(),
        nn.Linear(128, choices),
    )


def fit_and_score(
    x: Tensor, y: Tensor, x_test: Tensor, y_test: Tensor, cfg: DictConfig, choices: int, updates: int
) -> dict[str, float]:
    """Train a fresh ``matcher`` on (x, y) for ``updates`` steps; its accuracy on the
    training and the test pairs. ``cfg.loss``: ``ce`` classifies the slot; ``mse`` regresses
    its place (the slots evenly over [-1, 1], as a policy regresses where to move) from the
    net's first output, and a pair counts as named when the nearest place is the slot's."""
    loss_name = cfg.get("loss", "ce")
    if loss_name not in LOSSES:
        raise ValueError(f"unknown loss {loss_name!r}: use one of {LOSSES}")
    places = torch.linspace(-1, 1, choices)
    regress = loss_name == "mse"

    def named(inputs: Tensor) -> Tensor:
        out = net(inputs)
        return (out[:, :1] - places).abs().argmin(1) if regress else out.argmax(1)

    torch.manual_seed(cfg.seed)
    policy = OmegaConf.to_container(cfg.policy, resolve=True) if cfg.get("policy") else {}
    net = matcher(x.shape[-1], choices, cfg.net, policy, cfg.get("readout", "attention"))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    x, x_test = x.float() / 255, x_test.float() / 255
    for _ in range(updates):
        j = torch.randint(0, len(x), (cfg.batch,))
        out = net(x[j])
        loss = (out[:, 0] - places[y[j]]).pow(2).mean() if regress else nn.functional.cross_entropy(out, y[j])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        train_acc = (named(x) == y).float().mean().item()
        test_acc = (named(x_test) == y_test).float().mean().item()
    return {"train_accuracy": train_acc, "test_accuracy": test_acc}


@hydra.main(config_path="configs", config_name="diagnose_matching", version_base="1.3")
def main(cfg: DictConfig) -> None:
    t0 = time.perf_counter()
    check_net(cfg.net)  # before the rendering
    sizes = sorted(int(n) for n in cfg.sizes)
    updates = sorted(int(u) for u in cfg.updates)
    choices = task_class(cfg.task).n_choices
    x, y = matching_pairs(cfg.task, range(TRAIN_SEED, TRAIN_SEED + sizes[-1]), cfg.image_size)
    x_test, y_test = matching_pairs(cfg.task, range(TEST_SEED, TEST_SEED + cfg.test_episodes), cfg.image_size)
    majority = torch.bincount(y_test, minlength=choices).max().item() / len(y_test)
    report = {
        "task": cfg.task,
        "net": cfg.net,
        "policy": OmegaConf.to_container(cfg.policy, resolve=True) if cfg.net == "memory" else None,
        "readout": cfg.readout if cfg.net == "memory" else None,
        "loss": cfg.loss,
        "image_size": cfg.image_size,
        "test_episodes": cfg.test_episodes,
        "batch": cfg.batch,
        "chance": 1 / choices,
        "test_majority": majority,
        "fits": [],
    }
    for n in sizes:
        for u in updates:
            r = fit_and_score(x[:n], y[:n], x_test, y_test, cfg, choices, u)
            report["fits"].append({"layouts": n, "updates": u} | r)
            print(
                f"{n:6d} layouts, {u:5d} updates: "
                f"train {r['train_accuracy']:.1%}  test {r['test_accuracy']:.1%}",
                flush=True,
            )
    if cfg.without_cue:
        blank = x.clone()
        blank[:, :3] = 0
        blank_test = x_test.clone()
        blank_test[:, :3] = 0
        r = fit_and_score(blank, y, blank_test, y_test, cfg, choices, updates[-1])
        report["without_cue"] = {"layouts": sizes[-1], "updates": updates[-1]} | r
        print(
            f"{sizes[-1]:6d} layouts, {updates[-1]:5d} updates, "
            f"cue frame blanked: test {r['test_accuracy']:.1%}"
        )
    print(f"test majority {majority:.1%}, chance {1 / choices:.1%}")
    report["seconds"] = time.perf_counter() - t0
    write_json(cfg.out, report)
    print(f"wrote {cfg.out}")


if __name__ == "__main__":
    main()
