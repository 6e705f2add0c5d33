"""A tiny policy config shared by the policy tests (fast on CPU)."""

from __future__ import annotations

import torch
from tensordict import NonTensorStack, TensorDict

from mvla_rl import MemoryVLAPolicy, PolicyConfig


def tiny_config(with_memory: bool = True, **sections) -> PolicyConfig:
    base = {
        "vision": {
            "image_size": 32,
            "patch_size": 8,
            "dino_width": 16,
            "siglip_width": 16,
            "depth": 1,
            "heads": 2,
        },
        "perception": {"hidden": 16, "se_reduction": 4, "width": 16},
        "cognition": {"width": 32, "depth": 1, "heads": 2, "max_prompt_tokens": 128, "visual_tokens": 4},
        "memory": {"length": 4, "heads": 2, "enabled": with_memory},
        "action": {"width": 32, "depth": 1, "heads": 2, "chunk": 4, "inference_steps": 3},
        "proprio": {"enabled": False},  # images only; tests that feed a state turn it on
        "execution": {"ensemble_chunks": 2},  # the ensemble's two-chunk history, which the tests exercise
    }
    for name, values in sections.items():
        base[name] = {**base.get(name, {}), **values}
    return PolicyConfig.from_dict(base)


def tiny_policy(with_memory: bool = True, seed: int = 0, **sections) -> MemoryVLAPolicy:
    torch.manual_seed(seed)
    policy = MemoryVLAPolicy(tiny_config(with_memory, **sections), seed=seed)
    with torch.no_grad():  # leave the zero-initialised outputs: make the untrained net non-trivial
        for p in policy.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return policy.eval()


def obs(
    images: torch.Tensor, texts: list[str], is_init: list[bool], policy: MemoryVLAPolicy | None = None
) -> TensorDict:
    """A policy input of ``images`` [B, 3, H, W]; with ``policy``, its fresh recurrent state too."""
    b = images.shape[0]
    td = TensorDict(
        {"observation": {"image": images}, "is_init": torch.tensor(is_init).view(b, 1)}, batch_size=[b]
    )
    td.set("language_instruction", NonTensorStack.from_list(texts))
    if policy is not None:
        td.update(policy.initial_state((b,)))
    return td


def tiny_training(datasets: list, out_dir, **kw) -> dict:
    """``TrainConfig`` keyword arguments of a short run of the tiny MemoryVLA on ``datasets``
    (no augmentation, no progress bar); ``kw`` overrides any of them."""
    sections = tiny_config().to_dict()
    return {
        "datasets": [str(d) for d in datasets],
        "policy": "memoryvla",
        "overrides": {k: sections[k] for k in ("vision", "perception", "cognition", "memory", "action")},
        "batch": 2,
        "window": 4,
        "steps": 20,
        "warmup": 2,
        "checkpoint_every": 20,
        "augment": {"enabled": False},
        "out_dir": str(out_dir),
        "progress": False,
        **kw,
    }
