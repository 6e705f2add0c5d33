"""Episodic samplers and index maps: values on hand-built episode layouts."""

from __future__ import annotations

import pytest
import torch

from mvla_rl.data.sampling import (
    GroupSampler,
    StreamSampler,
    chunk_indices,
    decision_choices,
    decision_frames,
    history_indices,
    keyframe_weights,
    next_decisions,
)

# three episodes of lengths 3, 5, 2 (frames 0-2, 3-7, 8-9)
EPISODE = torch.tensor([0, 0, 0, 1, 1, 1, 1, 1, 2, 2])


def test_chunk_indices_stop_at_the_episode_end_and_mask_the_padding():
    idx, pad = chunk_indices(EPISODE, 3)
    assert idx[1].tolist() == [1, 2, 2] and pad[1].tolist() == [False, False, True]
    assert idx[3].tolist() == [3, 4, 5] and not pad[3].any()
    assert idx[9].tolist() == [9, 9, 9] and pad[9].tolist() == [False, True, True]


def test_history_indices_repeat_the_first_frame_like_catframes():
    h = history_indices(EPISODE, 3)
    assert h[0].tolist() == [0, 0, 0]
    assert h[4].tolist() == [3, 3, 4]
    assert h[7].tolist() == [5, 6, 7]
    assert h[8].tolist() == [8, 8, 8]


def test_keyframe_weights_rise_where_the_action_changes_within_an_episode():
    action = torch.zeros(10, 2)
    action[2] = torch.tensor([1.0, 1.0])  # episode 0 holds, then moves: a change of 2
    action[3:5] = torch.tensor([1.0, 0.0])  # episode 1 starts moving: no change at its start
    action[5] = torch.tensor([0.0, 1.0])  # a change of 2, then of 1 when it stops
    ape = torch.tensor([0, 0, 2, 0, 0, 2, 1, 0, 0, 0.0])  # mean 0.5
    torch.testing.assert_close(keyframe_weights(action, EPISODE, strength=0.5), 1 + ape)
    assert torch.equal(keyframe_weights(action, EPISODE, strength=0.0), torch.ones(10))


def test_decision_frames_are_the_first_move_after_an_opening_hold():
    action = torch.zeros(10, 7)
    action[2, 0] = 1.0  # episode 0 holds two frames, then moves
    action[3:5, 1] = 1.0  # episode 1 moves from its first frame: no hold, no decision
    action[7, 6] = 1.0  # ... and later only its gripper changes: not a move
    action[9, 2] = -1.0  # episode 2 holds one frame, then moves
    assert torch.nonzero(decision_frames(action, EPISODE)).squeeze(-1).tolist() == [2, 9]


def test_decision_choices_cluster_the_decisions_by_where_they_move():
    # 30 episodes of 6 frames: a hold of 2, then 4 moves toward one of three places
    torch.manual_seed(0)
    episode = torch.arange(30).repeat_interleave(6)
    place = torch.arange(30) % 3  # the answer: left, centre, right
    action = torch.zeros(180, 7)
    for e in range(30):
        moves = action[e * 6 + 2 : e * 6 + 6]
        moves[:, 0] = (place[e] - 1).float() + 0.1 * torch.randn(4)  # lateral: the place
        moves[:, 1] = 1.0 + 0.2 * torch.randn(4)  # forward: the same for every place
    choice = decision_choices(action, episode, chunk=4, classes=3)
    decision = decision_frames(action, episode)
    assert (choice[~decision] == -1).all() and (choice[decision] >= 0).all()
    # one label per place, ordered along the lateral axis where the places lie apart
    assert choice[decision].tolist() == place.tolist()
    with pytest.raises(ValueError, match="choice_classes=40, but task 0's demos have 30 decision frames"):
        decision_choices(action, episode, chunk=4, classes=40)
    # two tasks whose places lie apart are clustered each on its own: labels 0-2 in each
    other = action.clone()
    other[:, 0] = torch.where(other[:, 1] != 0, other[:, 0] + 10.0, 0.0)
    both = torch.cat([action, other])
    task = torch.arange(2).repeat_interleave(180)
    joint = decision_choices(both, torch.cat([episode, episode + 30]), chunk=4, classes=3, task=task)
    assert joint[torch.cat([decision, decision])].tolist() == place.tolist() * 2
    flat = action.clone()
    flat[:, 0] = torch.where(flat[:, 1] != 0, 0.5, 0.0)  # every decision moves to one place
    flat[:, 1] = torch.where(flat[:, 1] != 0, 1.0, 0.0)
    with pytest.raises(ValueError, match="task 0's decisions move to only 1 distinct places"):
        decision_choices(flat, episode, chunk=4, classes=3)


def test_next_decisions_point_the_frames_before_a_decision_at_it():
    decision = torch.zeros(10, dtype=torch.bool)
    decision[[2, 9]] = True  # episode 0's frame 2, episode 2's frame 9; episode 1 has none
    assert next_decisions(decision, EPISODE).tolist() == [2, 2, -1, -1, -1, -1, -1, -1, 9, -1]


def test_group_sampler_draws_sorted_frames_of_one_episode():
    sampler = GroupSampler(EPISODE, batch=64, group=2, seed=0)
    idx, is_init = sampler.sample()
    assert idx.shape == (64, 2)
    assert (EPISODE[idx[:, 0]] == EPISODE[idx[:, 1]]).all()  # one episode per group
    assert (idx[:, 1] > idx[:, 0]).all()  # sorted in time, without replacement
    assert is_init[:, 0].all() and not is_init[:, 1].any()
    assert set(EPISODE[idx[:, 0]].tolist()) == {0, 1, 2}
    # a group longer than an episode samples it with replacement, still sorted and in the episode
    idx, _ = GroupSampler(EPISODE, batch=32, group=4, seed=1).sample()
    assert (EPISODE[idx] == EPISODE[idx[:, :1]]).all() and (idx.diff(dim=1) >= 0).all()
    torch.testing.assert_close(
        GroupSampler(EPISODE, 8, 2, seed=3).sample(), GroupSampler(EPISODE, 8, 2, seed=3).sample()
    )


def test_stream_sampler_walks_whole_episodes_in_order_across_calls():
    sampler = StreamSampler(EPISODE, batch=2, window=4, seed=0)
    calls = [sampler.sample() for _ in range(5)]
    idx = torch.cat([c[0] for c in calls], 1)
    init = torch.cat([c[1] for c in calls], 1)
    for row, flags in zip(idx, init, strict=True):
        starts = torch.nonzero(flags).squeeze(-1).tolist()
        assert starts[0] == 0
        for a, b in zip(starts, starts[1:] + [len(row)], strict=True):
            seg = row[a:b]
            ep = EPISODE[seg[0]]
            length = int((EPISODE == ep).sum())
            assert (EPISODE[seg] == ep).all() and (seg.diff() == 1).all()  # consecutive frames of one episode
            assert seg[0] == int(torch.nonzero(EPISODE == ep)[0])  # from its first frame
            if b < len(row):
                assert len(seg) == length  # the whole episode before moving on
    # the first three episodes started (in time order) are the three episodes: a shuffled queue
    firsts = [int(EPISODE[i]) for i in idx.T[init.T].tolist()]
    assert sorted(firsts[:3]) == [0, 1, 2]


def test_stream_sampler_resumes_exactly_from_its_state():
    a = StreamSampler(EPISODE, batch=3, window=3, seed=5)
    a.sample()
    state = a.state_dict()
    expected = [a.sample() for _ in range(3)]
    b = StreamSampler(EPISODE, batch=3, window=3, seed=99)
    b.load_state_dict(state)
    for (i1, f1), (i2, f2) in zip(expected, [b.sample() for _ in range(3)], strict=True):
        assert torch.equal(i1, i2) and torch.equal(f1, f2)


def test_anchored_groups_hold_the_decision_frame_and_the_episodes_first_frame():
    # episodes of 12, 3 and 9 frames; decisions at offsets 7 (frame 7) and 5 (frame 20), none in the second
    episode = torch.tensor([0] * 12 + [1] * 3 + [2] * 9)
    anchors = torch.zeros(24, dtype=torch.bool)
    anchors[[7, 9, 20]] = True  # a second anchor in episode 0 (frame 9): the first one counts
    sampler = GroupSampler(episode, batch=64, group=4, seed=0, anchors=anchors)
    assert sampler.anchor.tolist() == [7, -1, 5]
    seen = {0: set(), 1: set(), 2: set()}
    for _ in range(20):
        idx, _ = sampler.sample()
        for row in idx.tolist():
            e = int(episode[row[0]])
            assert row == sorted(row) and all(int(episode[i]) == e for i in row)
            if e == 0:
                assert 0 in row and 7 in row and len(set(row)) == 4
            if e == 2:
                assert 15 in row and 20 in row and len(set(row)) == 4
            seen[e].update(row)
    assert seen[0] == set(range(12)) and seen[2] == set(range(15, 24))  # the other frames stay random
    assert seen[1] == {12, 13, 14}  # short episode (with replacement), no anchor: as before
    plain = GroupSampler(episode, batch=64, group=4, seed=0)
    hits = sum(7 in row for _ in range(20) for row in plain.sample()[0].tolist())
    assert hits < 20 * 64 / 3 * 0.6  # unanchored: the decision frame in about a third of episode 0's groups


def test_anchored_groups_of_short_episodes_still_hold_both():
    episode = torch.tensor([0, 0, 0])
    anchors = torch.tensor([False, False, True])
    idx, _ = GroupSampler(episode, batch=16, group=5, seed=1, anchors=anchors).sample()
    for row in idx.tolist():
        assert row[0] == 0 and 2 in row and row == sorted(row)
