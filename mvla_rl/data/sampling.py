"""Episodic samplers over a demo dataset's frames, and the index maps training needs.

Both samplers return frame indices ``[B, T]`` in time order and an ``is_init`` mask
``[B, T]`` (True where the memory bank must be cleared), with the paper's semantics:

- ``GroupSampler``: each row is one episode; T frames drawn from it without replacement
  and sorted in time (a "group"); the bank is cleared at the start of every group.
- ``StreamSampler``: each row walks its own episode in order, T frames per call, and
  moves on to the next episode (from a shuffled queue) when one ends; the bank is
  carried across calls and cleared only at an episode change.

Their positions and generators are in ``state_dict()``, so a resumed run draws the
same batches as an uninterrupted one.
"""

from __future__ import annotations

import torch
from torch import Tensor


def episode_bounds(episode: Tensor) -> tuple[Tensor, Tensor]:
    """First and last frame index of each frame's episode (frames of an episode are
    contiguous and in time order, as ``collect_demos`` writes them)."""
    n = episode.shape[0]
    change = torch.ones(n, dtype=torch.bool)
    change[1:] = episode[1:] != episode[:-1]
    starts = torch.nonzero(change).squeeze(-1)
    ends = torch.cat([starts[1:] - 1, torch.tensor([n - 1])])
    which = torch.cumsum(change.long(), 0) - 1
    return starts[which], ends[which]


def chunk_indices(episode: Tensor, chunk: int) -> tuple[Tensor, Tensor]:
    """For each frame, the frames of its next ``chunk`` actions [N, chunk] and a padding
    mask [N, chunk]: past the episode's end the last action repeats and is masked."""
    _, ends = episode_bounds(episode)
    idx = torch.arange(episode.shape[0])[:, None] + torch.arange(chunk)
    pad = idx > ends[:, None]
    return torch.minimum(idx, ends[:, None]), pad


def keyframe_weights(action: Tensor, episode: Tensor, strength: float) -> Tensor:
    """Per-frame loss weights [N] that up-weight the frames where the expert's action
    changes: ``1 + strength * ape / mean(ape)`` with ``ape_t = |a_t - a_{t-1}|_1`` (0 at an
    episode's first frame), the copycat-predictor error of keyframe-focused imitation
    (Wen et al., 2021). Why: in a memory task the cue decides the action only where it
    changes (the first move after a hold); elsewhere the robot's own motion already tells
    which way it goes, so with uniform weights a history policy can lower the loss without
    using its memory. ``strength`` 0 gives uniform weights (the paper's loss)."""
    action = action.float().flatten(1)
    starts, _ = episode_bounds(episode)
    prev = action[torch.maximum(torch.arange(episode.shape[0]) - 1, starts)]
    ape = (action - prev).abs().sum(-1)
    if strength == 0 or ape.mean() == 0:
        return torch.ones(episode.shape[0])
    return 1.0 + strength * ape / ape.mean()


def decision_frames(action: Tensor, episode: Tensor, dims: int = 3) -> Tensor:
    """A mask [N]: each episode's first frame whose first ``dims`` action dims (the
    position deltas) are not all zero, where the episode opens with a hold (in a memory
    task the move after the cue, which the cue alone decides). Episodes that move from
    their first frame, or never, have none."""
    moving = action[:, :dims].abs().sum(-1) > 0
    starts, _ = episode_bounds(episode)
    count = torch.cumsum(moving.long(), 0)
    before = torch.where(starts > 0, count[(starts - 1).clamp(min=0)], torch.zeros_like(count))
    first = moving & (count - before == 1)
    return first & (torch.arange(episode.shape[0]) > starts)


def next_decisions(decision: Tensor, episode: Tensor) -> Tensor:
    """For each frame [N], the index of its episode's first decision frame (``decision``
    [N], as ``decision_frames`` marks them) where that lies after the frame, else -1."""
    n = decision.shape[0]
    index = torch.arange(n)
    _, ep = torch.unique_consecutive(torch.as_tensor(episode), return_inverse=True)
    first = torch.full((int(ep.max()) + 1,), n, dtype=torch.long)
    first.scatter_reduce_(0, ep[decision], index[decision], reduce="amin")
    at = first[ep]
    return torch.where((at < n) & (index < at), at, torch.full_like(at, -1))


def decision_choices(
    action: Tensor,
    episode: Tensor,
    chunk: int,
    classes: int,
    task: Tensor | None = None,
    seed: int = 0,
    dims: int = 3,
) -> Tensor:
    """Each decision frame's choice [N] (-1 elsewhere): the decision frames
    (``decision_frames``) of each task (``task`` [N], ids; None: one task) clustered by
    k-means (the best of 20 starts, ``seed``) into ``classes`` groups by their position
    displacement over the next ``chunk`` actions of their episode (the first ``dims`` action
    dims summed). Where a memory task's answer is one of a few places (which cup, which
    cube), the groups are those places, found from the actions alone; labels are ordered by
    the groups' centre along their widest dimension."""
    from scipy.cluster.vq import kmeans, vq

    decision = decision_frames(action, episode, dims)
    task = torch.zeros_like(episode) if task is None else task
    steps, pad = chunk_indices(episode, chunk)
    out = torch.full(episode.shape, -1, dtype=torch.long)
    for k in torch.unique(task[decision]).tolist():
        idx = torch.nonzero(decision & (task == k)).squeeze(-1)
        if len(idx) < classes:
            raise ValueError(
                f"choice_classes={classes}, but task {k}'s demos have {len(idx)} decision frames (a move "
                "after an opening hold): lower action.choice_classes or collect more demos"
            )
        move = (action[steps[idx], :dims].double() * (~pad[idx])[..., None]).sum(1).numpy()  # [n, dims]
        centre, _ = kmeans(move, classes, iter=20, rng=seed)
        if len(centre) < classes:
            raise ValueError(
                f"choice_classes={classes}, but task {k}'s decisions move to only {len(centre)} distinct "
                "places: lower action.choice_classes"
            )
        label, _ = vq(move, centre)
        centre = torch.as_tensor(centre)
        order = torch.argsort(torch.argsort(centre[:, int(centre.std(0).argmax())]))
        out[idx] = order[torch.as_tensor(label, dtype=torch.long)]
    return out


def history_indices(episode: Tensor, frames: int) -> Tensor:
    """For each frame, its last ``frames`` frames oldest first [N, frames], repeating the
    episode's first frame before it starts (as ``CatFrames`` pads at reset)."""
    starts, _ = episode_bounds(episode)
    idx = torch.arange(episode.shape[0])[:, None] + torch.arange(-frames + 1, 1)
    return torch.maximum(idx, starts[:, None])


class _EpisodeIndex:
    def __init__(self, episode: Tensor, seed: int):
        episode = torch.as_tensor(episode)
        change = torch.ones(episode.shape[0], dtype=torch.bool)
        change[1:] = episode[1:] != episode[:-1]
        self.starts = torch.nonzero(change).squeeze(-1)
        self.lengths = torch.diff(torch.cat([self.starts, torch.tensor([episode.shape[0]])]))
        if len(self.starts) == 0:
            raise ValueError("the dataset has no frames")
        self.generator = torch.Generator().manual_seed(seed)

    @property
    def num_episodes(self) -> int:
        return len(self.starts)


class GroupSampler(_EpisodeIndex):
    """``batch`` groups of ``group`` time-sorted frames, each from one random episode
    (sampled with replacement when an episode is shorter than the group).

    ``anchors [N]`` (a frame mask, e.g. ``decision_frames``): a group from an episode with
    an anchor holds that frame and the episode's first, so a decision is never sampled
    without the opening frames where a memory task shows its cue (the other frames stay
    random). Without anchors every frame is equally likely, the paper's sampling."""

    def __init__(self, episode: Tensor, batch: int, group: int, seed: int = 0, anchors: Tensor | None = None):
        super().__init__(episode, seed)
        self.batch, self.group = batch, group
        self.anchor = None  # per episode: its first anchor's offset, -1 for none
        if anchors is not None:
            if group < 2:
                raise ValueError(f"anchored groups hold the first frame and the anchor: group={group} < 2")
            n = int(self.lengths.sum())
            offset = torch.arange(n) - self.starts.repeat_interleave(self.lengths)
            ep = torch.arange(self.num_episodes).repeat_interleave(self.lengths)
            marked = torch.as_tensor(anchors, dtype=torch.bool)
            first = torch.full((self.num_episodes,), n, dtype=torch.long)
            first.scatter_reduce_(0, ep[marked], offset[marked], reduce="amin")
            self.anchor = torch.where(first < n, first, -1)

    def sample(self) -> tuple[Tensor, Tensor]:
        eps = torch.randint(0, self.num_episodes, (self.batch,), generator=self.generator)
        lengths = self.lengths[eps]
        # without replacement: the T smallest of uniform keys over each episode's frames
        width = int(lengths.max())
        keys = torch.rand(self.batch, width, generator=self.generator)
        keys[torch.arange(width)[None] >= lengths[:, None]] = 2.0
        anchor = None if self.anchor is None else self.anchor[eps]
        if anchor is not None:  # the smallest keys: always drawn
            rows = torch.nonzero(anchor >= 0).squeeze(-1)
            keys[rows, 0] = -1.0
            keys[rows, anchor[rows]] = -1.0
        if width >= self.group:
            offsets = keys.topk(self.group, dim=1, largest=False).indices
        else:
            offsets = torch.empty(self.batch, 0, dtype=torch.long)
        short = lengths < self.group
        if short.any():  # with replacement for the rows whose episode is too short
            draw = (torch.rand(self.batch, self.group, generator=self.generator) * lengths[:, None]).long()
            if anchor is not None:
                draw[:, 0] = torch.where(anchor >= 0, 0, draw[:, 0])
                draw[:, 1] = torch.where(anchor >= 0, anchor, draw[:, 1])
            offsets = draw if offsets.numel() == 0 else torch.where(short[:, None], draw, offsets)
        offsets = offsets.sort(1).values
        is_init = torch.zeros(self.batch, self.group, dtype=torch.bool)
        is_init[:, 0] = True
        return self.starts[eps][:, None] + offsets, is_init

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])


class StreamSampler(_EpisodeIndex):
    """``batch`` rows, each streaming whole episodes in order, ``window`` frames per call."""

    def __init__(self, episode: Tensor, batch: int, window: int, seed: int = 0):
        super().__init__(episode, seed)
        self.batch, self.window = batch, window
        self.queue = torch.randperm(self.num_episodes, generator=self.generator)
        self.next_in_queue = 0
        self.current = torch.stack([self._next_episode() for _ in range(batch)])
        self.position = torch.zeros(batch, dtype=torch.long)

    def _next_episode(self) -> Tensor:
        if self.next_in_queue == len(self.queue):
            self.queue = torch.randperm(self.num_episodes, generator=self.generator)
            self.next_in_queue = 0
        ep = self.queue[self.next_in_queue]
        self.next_in_queue += 1
        return ep

    def sample(self) -> tuple[Tensor, Tensor]:
        idx = torch.empty(self.batch, self.window, dtype=torch.long)
        is_init = torch.empty(self.batch, self.window, dtype=torch.bool)
        for t in range(self.window):  # a loop over the window (T), vectorised over rows
            done = self.position >= self.lengths[self.current]
            for row in torch.nonzero(done).squeeze(-1).tolist():  # only rows whose episode ended
                self.current[row] = self._next_episode()
            self.position[done] = 0
            idx[:, t] = self.starts[self.current] + self.position
            is_init[:, t] = self.position == 0
            self.position += 1
        return idx, is_init

    def state_dict(self) -> dict:
        return {
            "generator": self.generator.get_state(),
            "queue": self.queue.clone(),
            "next_in_queue": self.next_in_queue,
            "current": self.current.clone(),
            "position": self.position.clone(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])
        self.queue, self.next_in_queue = state["queue"].clone(), state["next_in_queue"]
        self.current, self.position = state["current"].clone(), state["position"].clone()


SAMPLERS = {"group": GroupSampler, "stream": StreamSampler}
