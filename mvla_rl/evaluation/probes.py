"""Linear read-outs: is a quantity (the cue of a memory task) in a set of features?

A policy can only recall what its stored tokens carry. ``linear_probe`` fits a
multinomial logistic regression on some rows of features and scores it on the others;
``layout_labels`` gives what a memory task's layout hides: the cue shown at the start
and the object to touch at the end (the quantities to read out); ``decision_tokens``
the tokens a policy's action expert reads when the cue alone decides the move.
``ridge_probe`` is the regression counterpart (a position read out, its error in metres);
``episode_tokens`` the tokens of every frame of whole episodes, the imagination's included.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor

import envs
from envs.base import TaskEnv
from mvla_rl.data.sampling import episode_bounds
from mvla_rl.keys import IMAGINATION_FRAMES_KEY
from mvla_rl.policy import MemoryVLAPolicy, instructions_of
from mvla_rl.training.imitation import BatchBuilder, policy_inputs


def layout_labels(task: str, seeds: list[int], image_size: int = 32) -> dict[str, Tensor]:
    """What each layout seed of ``task`` hides, ``{"cue": [S], "target": [S]}``: the cue is
    the cued colour (palette index) of a RememberColor task, the hidden target otherwise
    (the ball's cup of the shell game); the target is the index of the object to touch
    (for the shell game the cue itself, for RememberColor the slot of the matching cube)."""
    env = TaskEnv(envs.task_class(task), image_size=image_size)
    cue, target = [], []
    for seed in seeds:
        env.reset(options={"episode_seed": int(seed)})
        t = env.sim.task
        cue.append(int(t.colors[t.target]) if hasattr(t, "colors") else int(t.target))
        target.append(int(t.target))
    env.close()
    return {"cue": torch.tensor(cue), "target": torch.tensor(target)}


def cue_on_view(task: str, privileged: Tensor) -> Tensor:
    """A mask [N]: the frames of ``task`` whose privileged state [N, P] has the cue on view
    (the shell game's ``cue_on``, a RememberColor task's phase 0)."""
    layout = envs.task_class(task).layout()
    if "cue_on" in layout.fields:
        return layout.get(privileged, "cue_on").squeeze(-1) > 0.5
    if "phase" in layout.fields:
        return layout.get(privileged, "phase").squeeze(-1) == 0
    raise ValueError(f"{task} shows no cue: its privileged state has neither 'cue_on' nor 'phase'")


def linear_probe(x: Tensor, y: Tensor, n_train: int, weight_decay: float = 1e-3) -> float:
    """Held-out accuracy of a multinomial logistic regression on ``x`` [N, ...] (flattened,
    standardised by the training rows' statistics) for labels ``y`` [N]: fitted by L-BFGS
    on the first ``n_train`` rows with an L2 penalty, scored on the rest."""
    if not 0 < n_train < len(y):
        raise ValueError(f"n_train must leave rows on both sides: {n_train} of {len(y)}")
    x = x.flatten(1).float()
    mean, std = x[:n_train].mean(0), x[:n_train].std(0) + 1e-6
    x = (x - mean) / std
    w = torch.zeros(x.shape[1], int(y.max()) + 1, requires_grad=True)
    b = torch.zeros(w.shape[1], requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=500, line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        logits = x[:n_train] @ w + b
        loss = torch.nn.functional.cross_entropy(logits, y[:n_train]) + weight_decay * w.square().sum()
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    with torch.no_grad():
        return float(((x[n_train:] @ w + b).argmax(-1) == y[n_train:]).float().mean())


def decision_tokens(
    policy: MemoryVLAPolicy, build: BatchBuilder, decision: Tensor
) -> tuple[dict[str, Tensor], TensorDict | None]:
    """The tokens at the decision frames (see ``decision_error``), each episode replayed
    from its start with its bank carried: the encoder's p [E, N, d_p] and c [E, d_c], and
    the memory's p~ and c~ (after retrieval and fusion; the bank as of the frame before);
    and the retrieval's attention there (``{stream: [E, L], stream_time, stream_valid}``,
    as ``PerceptualCognitiveMemory.step`` gives it). A policy without the bank: its
    encoder's tokens of the decision frames alone (with their frame history where it
    stacks frames; an LSTM's state is not replayed) and no attention."""
    policy.eval()
    if policy.memory is None:
        rows = build(decision[:, None], torch.ones(len(decision), 1, dtype=torch.bool))
        with torch.no_grad():
            p, c = policy.encode(policy_inputs(rows[:, 0]))
        return {"perceptual": p, "cognitive": c}, None
    starts = episode_bounds(build.table.episode)[0][decision]
    span = int((decision - starts).max()) + 1
    idx = torch.minimum(starts[:, None] + torch.arange(span), decision[:, None])
    rows = build(idx, torch.zeros_like(idx, dtype=torch.bool))
    memory = policy.memory.empty((len(decision),))
    out: dict[str, Tensor] = {}
    attention = None
    with torch.no_grad():
        for t in range(span):
            td = policy_inputs(rows[:, t])
            p, c = policy.encode(td)
            is_init = torch.full((len(decision),), t == 0)
            p_mem, c_mem, memory, weights = policy.memory.step(p, c, memory, is_init, need_weights=True)
            at = starts + t == decision
            attention = weights.clone().zero_() if attention is None else attention
            attention[at] = weights[at]
            for name, x in (
                ("perceptual", p),
                ("cognitive", c),
                ("perceptual_mem", p_mem),
                ("cognitive_mem", c_mem),
            ):
                out.setdefault(name, torch.zeros_like(x))[at] = x[at]
    return out, attention


def ridge_probe(
    x: Tensor,
    y: Tensor,
    n_train: int,
    penalties: tuple[float, ...] = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0),
    val_fraction: float = 0.2,
) -> dict[str, float]:
    """Held-out error of a linear read-out of a quantity ``y`` [N, Q] from ``x`` [N, ...]:
    ridge regression (features flattened, standardised by the training rows' statistics)
    fitted on the first ``n_train`` rows and scored on the rest, as the mean Euclidean
    distance between read-out and truth. The penalty is chosen from ``penalties`` on the
    last ``val_fraction`` of the training rows, then refitted on all of them. Rows are
    taken in order, so a caller that sorts them by episode splits by episode. Solved in
    the dual (an N x N system) when there are more features than rows; otherwise from the
    features' Gram matrix, summed once over the rows and shared by every penalty (the
    dominant cost: N x D^2)."""
    if not 0 < n_train < len(y):
        raise ValueError(f"n_train must leave rows on both sides: {n_train} of {len(y)}")
    n_fit = int(round((1.0 - val_fraction) * n_train))
    if not 0 < n_fit < n_train:
        raise ValueError(f"val_fraction={val_fraction} leaves no rows to fit or to choose the penalty on")
    x, y = x.flatten(1).double(), y.double()
    x = x - x[:n_fit].mean(0)  # a shift the standardisation removes; it keeps the Gram sums well conditioned
    primal = x.shape[1] <= n_fit
    if primal:  # raw sums over the first n_fit rows, then over the first n_train
        gram_fit = x[:n_fit].T @ x[:n_fit]
        gram = {n_fit: gram_fit, n_train: gram_fit + x[n_fit:n_train].T @ x[n_fit:n_train]}

    def fit(rows: int, penalty: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        mean, std = x[:rows].mean(0), x[:rows].std(0) + 1e-6
        y_mean = y[:rows].mean(0)
        if primal:  # A = (X - mean) / std: A^T A = (X^T X - rows mean mean^T) / (std std^T)
            ata = (gram[rows] - rows * torch.outer(mean, mean)) / torch.outer(std, std)
            aty = (x[:rows].T @ (y[:rows] - y_mean)) / std[:, None]
            eye = torch.eye(len(ata), dtype=ata.dtype)
            w = torch.linalg.solve(ata + penalty * eye, aty)
        else:  # dual: w = A^T (A A^T + l I)^-1 y
            a = (x[:rows] - mean) / std
            eye = torch.eye(rows, dtype=a.dtype)
            w = a.T @ torch.linalg.solve(a @ a.T + penalty * eye, y[:rows] - y_mean)
        return mean, std, w, y_mean

    def error(params: tuple[Tensor, Tensor, Tensor, Tensor], rows: slice) -> float:
        mean, std, w, y_mean = params
        pred = ((x[rows] - mean) / std) @ w + y_mean
        return float((pred - y[rows]).norm(dim=-1).mean())

    scores = {p: error(fit(n_fit, p), slice(n_fit, n_train)) for p in penalties}
    best = min(scores, key=scores.get)
    return {"error": error(fit(n_train, best), slice(n_train, None)), "penalty": best}


def episode_tokens(
    policy: MemoryVLAPolicy, build: BatchBuilder, starts: Tensor, ends: Tensor
) -> dict[str, Tensor]:
    """The tokens of every frame of the episodes whose first and last frames are ``starts``,
    ``ends`` [E] (indices of ``build.table``), each replayed from its start as in training
    (sequence mode, the bank carried, every frame imagined): the encoder's perceptual
    tokens p [F, N, d_p], the memory-augmented p~, the world model's input (the last P+1
    frames' latents [F, (P+1) C, h, w]) and its UNet features (flattened, [F, D]), the
    imagination latents z_img [F, K, N_q, d_p] and the integrated p_bar [F, N, d_p], F the
    episodes' frames in table order (where the policy has each part: p always, p~ with the
    bank, the rest with imagination). The features against the input: what the world
    model adds to the frames it reads; z_img against the features: what the FPN and
    former keep of it."""
    policy.eval()
    lengths = ends - starts + 1
    span = int(lengths.max())
    steps = torch.arange(span)
    idx = torch.minimum(starts[:, None] + steps, ends[:, None])
    is_init = (steps == 0).expand(len(starts), span).clone()
    batch = build(idx, is_init)
    e, t = idx.shape
    out: dict[str, Tensor] = {}
    inputs = policy_inputs(batch)
    with torch.no_grad():
        p, c = policy.encode(inputs)
        out["perceptual"] = p
        if policy.memory is not None:
            p, c, _ = policy.memory.sequence(
                p.view(e, t, *p.shape[1:]),
                c.view(e, t, -1),
                is_init,
                policy.memory.empty((e,)),
                batch["step"],
            )
            p = p.flatten(0, 1)
            out["perceptual_mem"] = p
        if policy.imagination is not None:
            texts = instructions_of(inputs, e * t)
            frames = batch.get(IMAGINATION_FRAMES_KEY).flatten(0, 1)
            zc = policy.imagination.world_model.condition(frames)
            features = policy.imagination.latent_features(zc, texts)
            z = policy.imagination.imagine(None, texts, features)
            out["world_model_input"] = zc
            out["world_model_features"] = torch.cat([f.flatten(1) for f in features], 1)
            out["imagination"] = z
            out["integrated"] = policy.imagination.integration(p, z)
    keep = (steps < lengths[:, None]).flatten()
    return {k: v[keep] for k, v in out.items()}
