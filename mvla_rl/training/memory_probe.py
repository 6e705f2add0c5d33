"""Is the memory being learned? Measurements at the decision frames of held-out demos.

A memory task's cue decides the action at one frame per episode: the first move after
the opening hold (``data.sampling.decision_frames``, found from the actions alone). A
``MemoryProbe`` replays held-out demo episodes from their first frame to that frame in
step mode, the policy's state carried as in a rollout, and reports at the decision:

- ``decision_error``: the mean absolute error of the first predicted action's lateral
  dimension (which target) and ``decision_error_xyz`` over the three position dims,
  beside ``guess_error``, the error of always answering the demos' median action;
- per memory stream, the last retrieval layer's attention mass on the entries written at
  the episode's first frame (where the suite's memory tasks show their cue),
  ``attention_first``, its entropy over the stored entries divided by the log of their
  number (``attention_entropy``: 1 is uniform), and the fusion gate's mean
  (``gate``: the retrieved tokens' share);
- for a policy with the auxiliary head (``action.aux_weight``), ``aux_decision_error``:
  the error of the head's first action, read from the tokens the DiT is given at the
  decision. It says whether the retrieval brings the cue into those tokens, apart from
  whether the DiT reads it;
- for a policy with the choice head (``action.choice_weight``), ``choice_accuracy``: the
  fraction of decisions whose place the head classifies right from those tokens;
- for a policy with the foresight head (``action.foresight_weight``),
  ``foresight_error_first`` and ``foresight_error_last``: the error of that head's first
  action against the decision's, read at the episode's first frame (is the cue written
  legibly?) and at the frame before the decision (is it carried over the delay?).

``emerged(rows, fraction)``: the first probe step whose decision error is below
``fraction`` times the guessing error, the criterion "memory emerged at step S".
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from mvla_rl.data.sampling import decision_frames, episode_bounds
from mvla_rl.keys import ATTENTION_KEY, CHUNK_KEY
from mvla_rl.policy import MemoryVLAPolicy


def held_out_episodes(action: Tensor, episode: Tensor, count: int) -> Tensor:
    """The ids of the last ``count`` episodes that have a decision frame (an error if
    fewer do)."""
    decision = decision_frames(action, episode)
    ids = torch.unique(episode[decision])
    if len(ids) < count:
        raise ValueError(
            f"probe_episodes={count}, but only {len(ids)} demo episodes open with a hold before "
            "their first move: lower probe_episodes or collect more demos"
        )
    return ids[len(ids) - count :]


class MemoryProbe:
    """``probe(policy) -> {metric: value}`` over the episodes ``ids`` of a ``BatchBuilder``'s
    table (``build(idx, is_init)`` gives the policy inputs of frames ``idx``)."""

    def __init__(self, build, ids: Tensor, lateral_dim: int = 0):
        table = build.table
        self.build, self.lateral = build, lateral_dim
        mask = decision_frames(table.action, table.episode) & torch.isin(table.episode, ids)
        self.decision = torch.nonzero(mask).squeeze(-1)
        self.starts = episode_bounds(table.episode)[0][self.decision]
        true = table.action[self.decision, :3].float()
        self.true = true
        self.guess = float((true[:, lateral_dim] - true[:, lateral_dim].median()).abs().mean())

    @torch.no_grad()
    def __call__(self, policy: MemoryVLAPolicy) -> dict[str, float]:
        from mvla_rl.training.imitation import policy_inputs

        was_training, recording = policy.training, policy.record_attention
        has_memory = policy.memory is not None
        policy.eval()
        if has_memory:
            policy.record_memory_attention(True)
        gates: dict[str, Tensor] = {}
        hooks = []
        if has_memory:
            for name, stream in policy.memory.stream.items():
                if getattr(stream, "gate", None) is not None:
                    hooks.append(
                        stream.gate.register_forward_hook(
                            lambda _m, _i, out, n=name: gates.__setitem__(n, torch.sigmoid(out).mean(-1))
                        )
                    )
        try:
            return self._replay(policy, policy_inputs, gates, has_memory)
        finally:
            for h in hooks:
                h.remove()
            if has_memory:
                policy.record_memory_attention(recording)
            policy.train(was_training)

    def _replay(self, policy, policy_inputs, gates, has_memory) -> dict[str, float]:
        n = len(self.decision)
        span = int((self.decision - self.starts).max()) + 1
        idx = torch.minimum(self.starts[:, None] + torch.arange(span), self.decision[:, None])
        is_init = torch.zeros_like(idx, dtype=torch.bool)
        is_init[:, 0] = True
        rows = self.build(idx, is_init)
        device = next(policy.parameters()).device
        state = policy.initial_state((n,)).to(device)
        pred, aux = torch.empty(n, 3), torch.empty(n, 3)
        has_aux = policy.aux_head is not None
        has_choice = policy.choice_head is not None and getattr(self.build, "choice", None) is not None
        chosen = torch.full((n,), -1, dtype=torch.long)
        has_foresight = policy.foresight_head is not None
        ahead_first, ahead_last = torch.empty(n, 3), torch.empty(n, 3)
        context = None  # the decision frame's encoder tokens, for a foresight head that reads them
        if has_foresight and policy.config.action.foresight_context != "none":
            decision = policy_inputs(rows[:, span - 1]).to(device)  # idx stops at each decision
            context = policy.decision_context(
                policy._encode(*policy.inputs(decision))[0][:, None], torch.zeros(n, 1, dtype=torch.long)
            ).to(device)
        streams = list(policy.memory.streams) if has_memory else []
        first = {s: torch.zeros(n) for s in streams}
        entropy = {s: torch.zeros(n) for s in streams}
        gate = {
            s: torch.zeros(n) for s in streams if getattr(policy.memory.stream[s], "gate", None) is not None
        }
        for t in range(span):
            td = policy_inputs(rows[:, t]).to(device)
            td.update(state)
            at = (self.starts + t == self.decision).cpu()
            if has_aux and at.any():  # the tokens the call below conditions the DiT on
                aux[at] = self._aux_action(policy, td[at.to(device)]).cpu()
            if has_choice and at.any():
                chosen[at] = policy.choice_logits(*policy.temporal_tokens(td[at.to(device)])).argmax(-1).cpu()
            last = (self.starts + t + 1 == self.decision).cpu()
            if has_foresight and t == 0:  # the cue's frame, every episode's first
                ahead_first = self._aux_action(policy, td, policy.foresight_head, context).cpu()
                ahead_last[last] = ahead_first[last]
            elif has_foresight and last.any():  # the frame before the decision, where it is
                rows_last = last.to(device)
                ctx = context[rows_last] if context is not None else None
                ahead_last[last] = self._aux_action(policy, td[rows_last], policy.foresight_head, ctx).cpu()
            out = policy(td)
            state = out["next"].select(*state.keys())
            if not at.any():
                continue
            pred[at] = out[CHUNK_KEY][at, 0, :3].float().cpu()
            for s in streams:
                mass = out[(*ATTENTION_KEY, s)][at].float().cpu()  # [n_at, L]
                times = out[(*ATTENTION_KEY, f"{s}_time")][at].float().cpu()
                valid = out[(*ATTENTION_KEY, f"{s}_valid")][at].cpu()
                first[s][at] = (mass * ((times == 0) & valid)).sum(-1)
                p = mass.clamp(min=1e-12)
                count = valid.sum(-1).clamp(min=2).float()
                entropy[s][at] = -(p * p.log() * valid).sum(-1) / count.log()
                if s in gate:  # fusion="add" has no gate
                    gate[s][at] = gates[s][at.to(gates[s].device)].float().mean(-1).cpu()
        err = (pred - self.true).abs()
        out = {
            "decision_error": float(err[:, self.lateral].mean()),
            "decision_error_xyz": float(err.mean()),
            "guess_error": self.guess,
        }
        if has_aux:
            out["aux_decision_error"] = float((aux - self.true)[:, self.lateral].abs().mean())
        if has_choice:
            out["choice_accuracy"] = float((chosen == self.build.choice[self.decision]).float().mean())
        if has_foresight:
            for name, ahead in (("first", ahead_first), ("last", ahead_last)):
                out[f"foresight_error_{name}"] = float((ahead - self.true)[:, self.lateral].abs().mean())
        for s in streams:
            out[f"attention_first/{s}"] = float(first[s].mean())
            out[f"attention_entropy/{s}"] = float(entropy[s].mean())
            if s in gate:
                out[f"gate/{s}"] = float(gate[s].mean())
        return out

    @staticmethod
    def _aux_action(policy: MemoryVLAPolicy, td, head=None, context: Tensor | None = None) -> Tensor:
        """A read-out head's (the auxiliary one unless ``head``) first action (position
        dims, raw units) [n, 3] from the tokens of ``td`` and its stored state, as the
        policy call computes them (``context``: the foresight head's, where it reads one)."""
        p, c = policy.temporal_tokens(td)
        return policy.normalizer.unnormalize(policy.aux_chunk(p, c, head, context))[:, 0, :3].float()


def emerged(rows: list[dict], fraction: float) -> int | None:
    """The first probe step whose ``decision_error`` is below ``fraction`` times its
    ``guess_error`` (rows: ``{"step": int, ...MemoryProbe metrics}``), or None."""
    for row in sorted(rows, key=lambda r: r["step"]):
        if row["decision_error"] < fraction * row["guess_error"]:
            return int(row["step"])
    return None


def retrieval_grad_norms(policy: MemoryVLAPolicy) -> dict[str, float]:
    """The gradient norm of each memory stream's retrieval layers (after backward)."""
    if policy.memory is None:
        return {}
    out = {}
    for name, stream in policy.memory.stream.items():
        grads = [p.grad.detach().float().norm() for p in stream.layers.parameters() if p.grad is not None]
        out[name] = float(torch.stack(grads).norm()) if grads else 0.0
    return {k: v for k, v in out.items() if math.isfinite(v)}
