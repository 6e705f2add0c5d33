"""A training step's cost, with and without this code's savings, side by side.

    python recipes/bench_train_step.py [policy=framestack8 out=results/bench_train_step.json]

The benchmark's training batch (``batch`` rows of ``window`` frames in time order, each
frame with its last k frames for a frame stack: ``BatchBuilder``'s sliding windows over
an episode; each episode one of its task's own instructions, ``tasks`` taking turns)
through ``policy.loss`` and backward, for four copies of one policy (same weights, same
batch, same diffusion draws):
- ``current``: the code as it is;
- ``every_frame``: the vision towers run on every frame of every stack, not once per
  distinct frame (``VisionLanguageCognition._distinct``; frame stacks only);
- ``per_chunk_keys``: the DiT's perception attention given each training repeat's own
  copy of the perceptual tokens, so their keys and values are projected once per chunk,
  not once per frame (``DiT``);
- ``full_lm``: the LM's last block run at every position, not only at the end-of-sequence
  one whose hidden state is the cognitive token (``CausalLM``; the built-in LM);
- ``every_slot``: memory retrieval over all L slots of the bank, not only up to its last
  entry (``MemoryStream``; a training window fills a bank that starts empty);
- ``before``: all of them, the code before these savings.
Rounds alternate between the copies; the median is kept. Each copy's loss and gradient
norm on the batch are written too (the same, up to float rounding). Then the optimiser's
update on the current copy's gradients: ``torch.optim.AdamW``'s default against
``adamw``'s fused kernel (``mvla_rl.training.optim``), alternating. A copy whose LM reads
the instruction alone (``bare_prompt``, without the paper's template) is timed in the
rounds too, not checked (another input). ``compile=true`` adds a ``compiled`` copy of
``current`` (``compile_for_training``: the encoder and the DiT through ``torch.compile``),
checked and timed with the others; its first step, the compilation, is reported apart.
Writes JSON.
"""

from __future__ import annotations

import copy
import statistics
import time
import types
from pathlib import Path
from typing import Any
from unittest import mock

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import NonTensorStack, TensorDict
from torch import Tensor

import envs
from mvla_rl import MemoryVLAPolicy
from mvla_rl.action.dit import DiT
from mvla_rl.data.atomic import write_json
from mvla_rl.data.sampling import GroupSampler, history_indices
from mvla_rl.encoders.cognitive import CausalLM
from mvla_rl.encoders.vlc import VisionLanguageCognition
from mvla_rl.memory import retrieval
from mvla_rl.memory.retrieval import MemoryStream
from mvla_rl.training.imitation import compile_for_training, policy_config
from mvla_rl.training.optim import adamw


def every_frame(
    self: VisionLanguageCognition, image: Tensor, frames: int, words: Tensor | None
) -> tuple[Tensor, Tensor]:
    """The reference: the towers and the bottleneck on every frame of ``image`` (``words``:
    each row's instruction embedding, repeated for its frames)."""
    raw = self._raw(image, None if words is None else words.repeat_interleave(frames, 0))
    return self.perception(raw, self.grid), raw.view(-1, frames, *raw.shape[1:])[:, -1]


def per_chunk_keys(dit: DiT) -> None:
    """The reference: every chunk gets its own copy of its perceptual row."""
    forward = dit.forward

    def repeated(noisy: Tensor, tau: Tensor, cognitive: Tensor, perceptual: Tensor) -> Tensor:
        return forward(
            noisy, tau, cognitive, perceptual.repeat_interleave(noisy.shape[0] // perceptual.shape[0], 0)
        )

    dit.forward = repeated


def full_lm(lm: CausalLM) -> None:
    """The reference: every position through the last block, then the one read."""
    forward = lm.forward

    def everywhere(embeds: Tensor, at: Tensor | None = None) -> Tensor:
        h = forward(embeds)
        return h if at is None else h[torch.arange(h.shape[0]), at]

    lm.forward = everywhere


def every_slot(stream: MemoryStream) -> None:
    """The reference: retrieval reads all the bank's slots, the empty ones masked."""
    forward = stream.forward

    def all_slots(*args: Any, **kwargs: Any) -> Any:
        with mock.patch.object(retrieval, "occupied", lambda valid: valid.shape[1]):
            return forward(*args, **kwargs)

    stream.forward = all_slots


def variants(policy: MemoryVLAPolicy) -> dict[str, MemoryVLAPolicy]:
    """``policy`` and its copies with one or all savings undone (see the module doc);
    a saving the policy cannot use (the towers' for a single frame, the LM's for an HF
    LM, the bank's without memory) is left out."""
    lm = getattr(policy.encoder.cognition, "lm", None)
    usable = {
        "every_frame": policy.config.vision.history > 1,
        "per_chunk_keys": True,
        "full_lm": isinstance(lm, CausalLM),
        "every_slot": policy.memory is not None,
    }
    undo = [name for name, ok in usable.items() if ok]
    out = {"current": policy}
    for name, undone in [(n, {n}) for n in undo] + [("before", set(undo))]:
        copy_ = copy.deepcopy(policy)
        if "every_frame" in undone:
            copy_.encoder._distinct = types.MethodType(every_frame, copy_.encoder)
        if "per_chunk_keys" in undone:
            per_chunk_keys(copy_.expert.model)
        if "full_lm" in undone:
            full_lm(copy_.encoder.cognition.lm)
        if "every_slot" in undone:
            for stream in copy_.memory.stream.values():
                every_slot(stream)
        out[name] = copy_
    return out


def training_batch(cfg: DictConfig, policy: MemoryVLAPolicy) -> TensorDict:
    """A batch as the benchmark trains on: ``GroupSampler``'s ``cfg.batch`` groups of
    ``cfg.window`` time-sorted frames, over ``cfg.episodes`` episodes of random frames
    with lengths drawn from ``cfg.episode_lengths`` ([lo, hi]), each frame stacked with
    its last k as ``BatchBuilder`` does."""
    n, k = policy.config.vision.image_size, policy.config.vision.history
    b, t = cfg.batch, cfg.window
    g = torch.Generator().manual_seed(0)
    lo, hi = cfg.episode_lengths
    lengths = torch.randint(lo, hi + 1, (cfg.episodes,), generator=g)
    episode = torch.arange(cfg.episodes).repeat_interleave(lengths)
    images = torch.randint(0, 256, (episode.shape[0], 3, n, n), dtype=torch.uint8, generator=g)
    idx, is_init = GroupSampler(episode, b, t).sample()
    stacks = images[history_indices(episode, k)[idx]].flatten(2, 3)  # [B, T, 3k, H, W]
    a = policy.config.action
    td = TensorDict(
        {
            "observation": {"image": stacks, "state": torch.rand(b, t, policy.config.proprio.dim)},
            "is_init": is_init[..., None],
            ("vla_action", "chunk"): torch.rand(b, t, a.chunk, a.action_dim, generator=g) * 2 - 1,
        },
        batch_size=[b, t],
    )
    # each episode one of its task's instructions (the tasks take turns), as in their demos:
    # the byte LM's sequence is as long as in training
    instructions = [envs.task_class(cfg.tasks[e % len(cfg.tasks)]).INSTRUCTIONS for e in range(cfg.episodes)]
    said = [i[int(torch.randint(len(i), (), generator=g))] for i in instructions]
    texts = [[said[int(e)] for e in row] for row in episode[idx]]
    td.set("language_instruction", NonTensorStack.from_list(texts))
    return td


def bare_prompt(policy: MemoryVLAPolicy) -> MemoryVLAPolicy:
    """A copy whose LM reads the instruction alone, not inside the config's template
    (``cognition.prompt="{instruction}"``): another input, so it is timed beside the
    variants but not checked against them."""
    copy_ = copy.deepcopy(policy)
    copy_.encoder.prompt = "{instruction}"
    return copy_


def optimizer_steps(policy: MemoryVLAPolicy, steps: int, repeats: int) -> dict[str, Any]:
    """``torch.optim.AdamW``'s default update (on CPU one tensor at a time) against
    ``adamw``'s (fused where it applies) on ``policy``'s gradients, alternating rounds of
    ``steps`` updates; the median of ``repeats`` rounds per kind, and how far apart the
    two leave the weights after one update from the same state (float rounding)."""
    params = [p for p in policy.parameters() if p.grad is not None]
    start = [p.detach().clone() for p in params]

    @torch.no_grad()
    def restore() -> None:
        for p, s in zip(params, start, strict=True):
            p.copy_(s)

    kinds = {"default": lambda: torch.optim.AdamW(params), "fused": lambda: adamw(params)}
    after, rounds = {}, {k: [] for k in kinds}
    for kind, make in kinds.items():
        make().step()
        after[kind] = [p.detach().clone() for p in params]
        restore()
    opts = {kind: make() for kind, make in kinds.items()}
    for _ in range(repeats):
        for kind, opt in opts.items():
            t = time.perf_counter()
            for _ in range(steps):
                opt.step()
            rounds[kind].append((time.perf_counter() - t) / steps)
    restore()
    diff = max(float((a - b).abs().max()) for a, b in zip(after["default"], after["fused"], strict=True))
    return {
        "tensors": len(params),
        "fused": opts["fused"].defaults["fused"] is True,
        "step_s": {kind: statistics.median(v) for kind, v in rounds.items()},
        "max_weight_difference": diff,
    }


def step(policy: MemoryVLAPolicy, batch: TensorDict) -> tuple[float, float]:
    """Loss and backward; the same diffusion draws for every copy. Returns the loss and
    the gradients' global norm."""
    torch.manual_seed(0)
    loss, _ = policy.loss(batch)
    policy.zero_grad(set_to_none=True)
    loss.backward()
    grads = [p.grad for p in policy.parameters() if p.grad is not None]
    return loss.item(), torch.linalg.vector_norm(torch.stack([g.norm() for g in grads])).item()


@hydra.main(config_path="configs", config_name="bench_train_step", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(cfg.threads)
    overrides = OmegaConf.to_container(cfg.overrides, resolve=True)
    overrides["vision"] = {**overrides.get("vision", {}), "image_size": cfg.image_size}
    policy = MemoryVLAPolicy(policy_config(cfg.policy, overrides)).train()
    # off the zero-initialised output layer, so the loss and every gradient depend on the
    # whole network (at initialisation the loss is the chunks' square alone): the
    # variants' losses and gradient norms are then a check that they compute the same
    out = policy.expert.model.out.weight
    torch.nn.init.normal_(out, std=0.05, generator=torch.Generator().manual_seed(0))
    policies = variants(policy)
    batch = training_batch(cfg, policies["current"])
    compile_s = None
    if cfg.compile:
        policies["compiled"] = copy.deepcopy(policies["current"])
        compile_for_training(policies["compiled"])
        start = time.perf_counter()
        step(policies["compiled"], batch)
        compile_s = time.perf_counter() - start
    timed = policies | {"bare_prompt": bare_prompt(policies["current"])}
    rounds: dict[str, list[float]] = {name: [] for name in timed}
    checks = {name: step(policy, batch) for name, policy in policies.items()}  # warm-up; all the same
    step(timed["bare_prompt"], batch)
    for _ in range(cfg.repeats):
        for name, policy in timed.items():
            start = time.perf_counter()
            for _ in range(cfg.steps):
                step(policy, batch)
            rounds[name].append((time.perf_counter() - start) / cfg.steps)
    s = {name: statistics.median(rounds[name]) for name in policies}
    bare_s = statistics.median(rounds["bare_prompt"])
    optimizer = optimizer_steps(policies["current"], cfg.steps, cfg.repeats)
    frames = batch["observation", "image"].reshape(-1, 3, *batch["observation", "image"].shape[-2:])
    results = {
        "policy": cfg.policy,
        "image_size": cfg.image_size,
        "threads": cfg.threads,
        "batch": cfg.batch,
        "window": cfg.window,
        "episode_lengths": list(cfg.episode_lengths),
        "frames_in_batch": frames.shape[0],
        "distinct_frames": int(torch.unique(frames.flatten(1), dim=0).shape[0]),
        "step_s": s,
        "rounds_s": rounds,
        "over_current": {name: v / s["current"] for name, v in s.items()},
        "loss": {name: v[0] for name, v in checks.items()},
        "grad_norm": {name: v[1] for name, v in checks.items()},
        "optimizer": optimizer,
        "prompt": policy.config.cognition.prompt,
        "bare_prompt_s": bare_s,
        "current_over_bare_prompt": s["current"] / bare_s,
        "compile_s": compile_s,
    }
    print(
        f"{cfg.policy} training step ({cfg.batch} x {cfg.window} rows, {results['frames_in_batch']} frames, "
        f"{results['distinct_frames']} distinct): "
        + " | ".join(f"{name} {v:.3f} s ({results['over_current'][name]:.2f}x)" for name, v in s.items()),
        flush=True,
    )
    print(
        f"the LM given the instruction alone, without {policy.config.cognition.prompt!r}: {bare_s:.3f} s "
        f"(the current step {results['current_over_bare_prompt']:.2f}x that)",
        flush=True,
    )
    if compile_s is not None:
        print(f"compiling the encoder and the DiT took {compile_s:.1f} s (the first step)", flush=True)
    o = optimizer["step_s"]
    print(
        f"AdamW update of {optimizer['tensors']} tensors: default {1e3 * o['default']:.1f} ms, "
        f"fused {1e3 * o['fused']:.1f} ms ({o['default'] / o['fused']:.2f}x), weights within "
        f"{optimizer['max_weight_difference']:.1e} after one update",
        flush=True,
    )
    write_json(Path(cfg.out), results)
    print(f"wrote {cfg.out}")


if __name__ == "__main__":
    main()
