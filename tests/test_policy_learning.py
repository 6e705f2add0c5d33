"""The policy with memory learns a two-step cue-recall toy that the reactive one cannot.

Step 0 shows a cue (a red or a blue frame); step 1 shows the same grey frame for
both cues. The target action (dim 0) is +0.8 or -0.8 by the cue at both steps: at
step 1 only a policy that remembers the cue can act on it.
"""

from __future__ import annotations

import torch
from tensordict import NonTensorStack, TensorDict

from tests.policy_utils import tiny_policy

CHUNK, STEPS = 4, 400


def _episode_batch(cues: torch.Tensor) -> TensorDict:
    b = cues.shape[0]
    images = torch.full((b, 2, 3, 32, 32), 100, dtype=torch.uint8)
    images[cues == 0, 0, 0] = 255  # red
    images[cues == 1, 0, 2] = 255  # blue
    target = torch.zeros(b, 2, CHUNK, 7)
    target[..., 0] = torch.where(cues == 0, 0.8, -0.8)[:, None, None]
    td = TensorDict(
        {
            "observation": {"image": images},
            "is_init": torch.tensor([True, False]).expand(b, 2)[..., None].clone(),
            "vla_action": {"chunk": target},
        },
        batch_size=[b, 2],
    )
    td.set("language_instruction", NonTensorStack.from_list([["recall the cue"] * 2] * b))
    return td


def _train(with_memory: bool):
    policy = tiny_policy(
        with_memory=with_memory, action={"chunk": CHUNK, "inference_steps": 5}
    )  # CFG as default
    policy.normalizer.low.fill_(-1.0)
    policy.normalizer.high.fill_(1.0)
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    for _ in range(STEPS):
        loss, _ = policy.loss(_episode_batch(torch.randint(0, 2, (8,), generator=gen)))
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
    return policy.eval()


def _recall(policy, cue: int) -> torch.Tensor:
    """Mean dim-0 action of the step-1 chunk after seeing ``cue`` at step 0."""
    ep = _episode_batch(torch.tensor([cue]))
    td = ep[:, 0].clone()
    td.update(policy.initial_state((1,)))
    out = policy(td)
    nxt = ep[:, 1].clone()
    nxt.update(out["next"].select("memory", "execution", strict=False))
    return policy(nxt)["vla_action", "chunk"][0, :, 0]


def test_memory_recalls_the_cue_and_the_reactive_policy_cannot():
    memory = _train(with_memory=True)
    left, right = _recall(memory, 0), _recall(memory, 1)
    assert left.mean() > 0.3 and right.mean() < -0.3, (left, right)
    reactive = _train(with_memory=False)
    # step 1 looks the same whatever the cue: without memory the output cannot depend on it
    torch.testing.assert_close(_recall(reactive, 0), _recall(reactive, 1))
