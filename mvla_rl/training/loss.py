"""The imitation objective as a TorchRL ``LossModule``, to drop into any TorchRL loop.

``DiffusionImitationLoss(policy)(batch)`` is the policy's diffusion behaviour-cloning loss
(``MemoryVLAPolicy.loss``) on a ``[B, T]`` batch in time order (the memory runs in
sequence mode), returned as TorchRL losses are: a TensorDict whose ``loss_*`` entries sum
to the objective. Being a module, it is also what DDP and FSDP wrap.

    loss_fn = DiffusionImitationLoss(policy)
    out = loss_fn(batch)                      # batch: [B, T] frames, see MemoryVLAPolicy.loss
    out["loss_diffusion"].backward()
    # stream sampling: carry the bank across optimiser steps
    out = loss_fn(next_batch, state=out["final_state"])
"""

from __future__ import annotations

from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule


class DiffusionImitationLoss(LossModule):
    """``forward(batch [B, T], state [B] or None) -> {"loss_diffusion": [], "final_state": [B]}``.

    ``state``: the recurrent state (``memory`` and/or ``lstm``) before the batch's first
    step (None: empty); ``final_state``, present for a stateful policy, is the state after
    its last step (detached: no backpropagation across optimiser steps)."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, tensordict: TensorDictBase, state: TensorDictBase | None = None) -> TensorDict:
        loss, final = self.policy.loss(tensordict, state)
        out = TensorDict({"loss_diffusion": loss}, batch_size=[])
        if final is not None:
            out.set("final_state", final)
        return out

    def named_parameters(self, prefix: str = "", recurse: bool = True, remove_duplicate: bool = True):
        # nn.Module's signature (FSDP passes remove_duplicate); this loss has no target
        # networks, so LossModule's filtering has nothing to do
        return nn.Module.named_parameters(self, prefix, recurse, remove_duplicate)
