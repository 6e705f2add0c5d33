"""Training and inference cost against their floors, side by side in one run.

    python recipes/bench_cost.py [out=results/bench_cost.json threads=2]

Sections, every ratio from one process with the variants timed in alternating rounds
(the median round kept):
1. this machine's float32 matmul rate (a 1024 x 1024 product), the ceiling of the
   achieved rates below;
2. a training step (``policy.loss`` and backward) at the CPU benchmark's settings (8
   windows x 8 frames, 32 px, chunk 8, the two memory tasks' instructions) for reactive /
   MemoryVLA / MemoryVLA++ (its world-model features precomputed, as training reads them)
   / framestack8 (the defaults), plus MemoryVLA with the paper's LM (``cognition.layout=
   visual_first tokenizer=bytes``: every frame its own pass over the prompt), with the
   prompt-first LM on BPE tokens, and with one diffusion draw per frame
   (``action.repeat=1``): FLOPs (``torch.utils.flop_counter``, forward and backward),
   seconds, achieved GFLOP/s;
3. a policy call at 64 px, batch 1 and 8 (a full memory bank; MemoryVLA++ refreshing its
   imagination every call), with the compiled denoiser and world-model UNet (the
   defaults) and with the eager ones, at each of ``call_threads`` torch threads (at batch 1
   one thread can beat two: a call is many small kernels, each too small to split); FLOPs
   and milliseconds, and the memory's and the imagination's ratios of each (MemoryVLA over
   reactive, MemoryVLA++ over MemoryVLA) at the thread count that serves the batch fastest;
4. the same FLOP ratios at a paper-scale configuration (a 4096-wide 32-layer LM,
   1024/1152-wide 24-layer towers on 224 px (256 perceptual tokens), a DiT-B expert,
   SVD's UNet widths), counted on the ``meta`` device: no memory, no time.
Writes JSON (``results/bench_cost.json`` is the record README's speed section reads).
"""

from __future__ import annotations

import contextlib
import copy
import statistics
import time
from pathlib import Path
from typing import Any
from unittest import mock

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import NonTensorStack, TensorDict
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from mvla_rl import MemoryVLAPolicy
from mvla_rl.data.atomic import write_json
from mvla_rl.keys import IMAGINATION_FEATURES_KEY
from mvla_rl.memory import retrieval
from mvla_rl.training.imitation import policy_config
from recipes.bench_policy_speed import call, inputs
from recipes.bench_train_step import training_batch
from recipes.benchmark import commit

METHODS = ("reactive", "memoryvla", "memoryvla_pp", "framestack8")


def _attention_flops(query_shape, key_shape, value_shape, *args, **kwargs) -> int:
    return sdpa_flop_count(query_shape, key_shape, value_shape)


def _attention_backward_flops(grad_out_shape, query_shape, key_shape, value_shape, *args, **kwargs) -> int:
    return 2 * sdpa_flop_count(query_shape, key_shape, value_shape)


# FlopCounterMode has formulas for the GPU attention kernels, not the CPU ones
CPU_ATTENTION = {
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _attention_flops,
    torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward: _attention_backward_flops,
}


def gflop(fn) -> float:
    """The floating-point operations of ``fn()``, in billions (the fused inference fast
    path of ``nn.TransformerEncoderLayer`` is off while counting: it has no formula). A
    policy call is counted on a fresh policy: an episode's first call, which computes the
    instruction's keys and values (later calls read them from the cache)."""
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with FlopCounterMode(display=False, custom_mapping=CPU_ATTENTION) as counter:
            fn()
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    return counter.get_total_flops() / 1e9


def alternating(fns: dict[str, Any], repeats: int, calls: int) -> dict[str, float]:
    """Seconds per call of each ``fn``: ``repeats`` rounds over all of them in turn, each
    ``calls`` calls, after one warm-up call each; the median round."""
    for fn in fns.values():
        fn()
    rounds: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            for _ in range(calls):
                fn()
            rounds[name].append((time.perf_counter() - start) / calls)
    return {name: statistics.median(r) for name, r in rounds.items()}


def matmul_gflops(n: int = 1024, calls: int = 20) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    s = alternating({"mm": lambda: a @ b}, repeats=5, calls=calls)["mm"]
    return 2 * n**3 / s / 1e9


# ---- training ---------------------------------------------------------------------------------
def training_cases(cfg: DictConfig) -> dict[str, tuple[MemoryVLAPolicy, TensorDict]]:
    """Each method's policy (train mode) and its training batch."""
    overrides = {"vision": {"image_size": cfg.train.image_size}, "action": {"chunk": cfg.train.chunk}}
    variants = {
        **{m: (m, {}) for m in METHODS},
        "memoryvla_visual_first": (
            "memoryvla",
            {"cognition": {"layout": "visual_first", "tokenizer": "bytes"}},
        ),
        "memoryvla_prompt_first_bpe": (
            "memoryvla",
            {"cognition": {"layout": "prompt_first", "tokenizer": "bpe"}},
        ),
        "memoryvla_repeat1": ("memoryvla", {"action": {"repeat": 1}}),
    }
    cases = {}
    for name, (preset, extra) in variants.items():
        merged = {k: {**overrides.get(k, {}), **extra.get(k, {})} for k in {*overrides, *extra}}
        torch.manual_seed(0)
        policy = MemoryVLAPolicy(policy_config(preset, merged)).train()
        # off the zero-initialised output layer, so every gradient is computed in earnest
        torch.nn.init.normal_(policy.expert.model.out.weight, std=0.05)
        batch = training_batch(cfg.train, policy)
        if policy.imagination is not None:
            batch = with_features(policy, batch)
        cases[name] = (policy, batch)
    return cases


def with_features(policy: MemoryVLAPolicy, batch: TensorDict) -> TensorDict:
    """The batch with the world model's features of its frames (``imagination.cache``'s
    layout), as MemoryVLA++ imitation reads them instead of running the world model."""
    b, t = batch.batch_size
    frames = batch["observation", "image"][:, :, -3:].flatten(0, 1)  # the newest frame of each row
    past = policy.config.imagination.world_model.past_frames
    with torch.no_grad():
        feats = policy.imagination.features(frames[:, None].expand(-1, past + 1, -1, -1, -1), [""] * (b * t))
    batch = batch.clone()
    batch[IMAGINATION_FEATURES_KEY] = TensorDict(
        {f"f{i}": f.reshape(b, t, *f.shape[1:]) for i, f in enumerate(feats)}, batch_size=[b, t]
    )
    return batch


def train_step(policy: MemoryVLAPolicy, batch: TensorDict) -> None:
    torch.manual_seed(0)
    loss, _ = policy.loss(batch)
    policy.zero_grad(set_to_none=True)
    loss.backward()


# ---- inference --------------------------------------------------------------------------------
def inference_policies(image_size: int, denoiser: str) -> dict[str, MemoryVLAPolicy]:
    overrides = {
        "vision": {"image_size": image_size},
        "execution": {"compiled": denoiser},
    }
    out = {}
    for name in METHODS:
        torch.manual_seed(0)
        out[name] = MemoryVLAPolicy(policy_config(name, overrides)).eval().requires_grad_(False)
    return out


def call_cases(policies: dict[str, MemoryVLAPolicy], batch: int) -> dict[str, Any]:
    out = {}
    for name, policy in policies.items():
        td = inputs(policy, batch, 16)
        if policy.config.vision.history > 1:  # a frame stack reads k frames per camera
            n = policy.config.vision.image_size
            td["observation", "image"] = torch.randint(
                0, 256, (batch, 3 * policy.config.vision.history, n, n), dtype=torch.uint8
            )
        out[name] = lambda p=policy, t=td: call(p, t)
    return out


# ---- paper scale --------------------------------------------------------------------------------
PAPER_SCALE = {
    "vision": {
        "image_size": 224,
        "patch_size": 14,
        "dino_width": 1024,
        "siglip_width": 1152,
        "depth": 24,
        "heads": 16,
    },
    "perception": {"hidden": 512, "se_reduction": 16, "width": 256},
    "cognition": {"width": 4096, "depth": 32, "heads": 32, "visual_tokens": 256},
    "memory": {"heads": 8},
    "action": {"width": 768, "depth": 12, "heads": 12},
    "execution": {"compiled": "eager"},
    "imagination": {
        "world_model": {
            "vae_channels": (128, 256, 512, 512),
            "unet_channels": (320, 640, 1280, 1280),
            "text_width": 1024,
        },
        "tokens": 64,
        "queries": 64,
        "heads": 8,
    },
}


def meta_gflop(overrides: dict, methods=("reactive", "memoryvla", "memoryvla_pp")) -> dict[str, float]:
    """GFLOP of one batch-1 call per method with config ``overrides``, on the meta device."""
    out = {}
    for name in methods:
        with torch.device("meta"):
            policy = MemoryVLAPolicy(policy_config(name, copy.deepcopy(overrides))).eval()
        policy.to("meta").requires_grad_(False)  # diffusers makes a few scalars on the CPU
        td = meta_inputs(policy)
        with torch.no_grad(), on_meta():
            out[name] = gflop(lambda p=policy, t=td: p(t))
    return out


class _NoGenerator:
    """``torch.Generator(device="meta").manual_seed(s)`` as None: meta tensors draw nothing."""

    def __init__(self, device=None):
        pass

    def manual_seed(self, seed):
        return None


@contextlib.contextmanager
def on_meta():
    """A policy call on meta tensors: their data-dependent checks (``bool(x)``,
    ``x.item()``) read as true / zero, ``nonzero`` and ``tolist`` as all rows, seeded
    generators as none, and retrieval reads the whole bank (a full one, whose entries the
    call cannot see). The FLOPs depend on shapes only."""
    bool_, item, tolist = torch.Tensor.__bool__, torch.Tensor.item, torch.Tensor.tolist

    def as_bool(self):
        return True if self.is_meta else bool_(self)

    def as_item(self):
        return 0 if self.is_meta else item(self)

    def as_list(self):  # an index vector: every row
        return list(range(self.shape[0])) if self.is_meta else tolist(self)

    with (
        mock.patch.object(torch.Tensor, "__bool__", as_bool),
        mock.patch.object(torch.Tensor, "item", as_item),
        mock.patch.object(torch.Tensor, "tolist", as_list),
        mock.patch.object(retrieval, "occupied", lambda valid: valid.shape[1]),
        torch.fx.experimental._config.patch(meta_nonzero_assume_all_nonzero=True),
        mock.patch.object(torch, "Generator", _NoGenerator),
    ):
        yield


def meta_inputs(policy: MemoryVLAPolicy) -> TensorDict:
    """A batch-1 input on the meta device, mid-episode with a full bank."""
    n = policy.config.vision.image_size
    td = TensorDict(
        {
            "observation": {
                "image": torch.empty(1, 3, n, n, dtype=torch.uint8, device="meta"),
                "state": torch.empty(1, policy.config.proprio.dim, device="meta"),
            },
            "is_init": torch.zeros(1, 1, dtype=torch.bool, device="meta"),
        },
        batch_size=[1],
    )
    td.set("language_instruction", NonTensorStack.from_list(["touch the cup that hides the ball"]))
    state = policy.initial_state((1,)).to("meta")
    td.update(state)
    return td


@hydra.main(config_path="configs", config_name="bench_cost", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(cfg.threads)
    results: dict[str, Any] = {
        "commit": commit(),
        "threads": cfg.threads,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    results["matmul_gflops"] = matmul_gflops()
    print(f"matmul: {results['matmul_gflops']:.1f} GFLOP/s on {cfg.threads} threads", flush=True)

    cases = training_cases(cfg)
    flops = {name: gflop(lambda p=p, b=b: train_step(p, b)) for name, (p, b) in cases.items()}
    seconds = alternating(
        {name: (lambda p=p, b=b: train_step(p, b)) for name, (p, b) in cases.items()},
        cfg.repeats,
        cfg.train.steps,
    )
    results["train_step"] = {
        name: {"gflop": flops[name], "seconds": seconds[name], "gflops_per_s": flops[name] / seconds[name]}
        for name in cases
    }
    for name, row in results["train_step"].items():
        print(
            f"training step {name}: {row['gflop']:.2f} GFLOP, {row['seconds']:.3f} s, "
            f"{row['gflops_per_s']:.1f} GFLOP/s",
            flush=True,
        )
    paper = results["train_step"]["memoryvla_visual_first"]
    results["cheaper_than_visual_first"] = {  # the paper's LM's step over the others'
        name: {"gflop": paper["gflop"] / flops[name], "seconds": paper["seconds"] / seconds[name]}
        for name in ("memoryvla", "memoryvla_prompt_first_bpe", "memoryvla_repeat1")
    }
    del cases

    latency: dict[str, dict[str, float]] = {}
    call_flops: dict[str, dict[str, float]] = {}
    by_threads: dict[str, dict[str, dict[str, float]]] = {}
    call_threads: dict[str, int] = {}
    compiled, eager = (inference_policies(cfg.image_size, d) for d in ("torchscript", "eager"))
    with torch.no_grad():
        for batch in cfg.batches:
            eager_fns = call_cases(eager, batch)  # counted eager: the compiled graphs run the same arithmetic
            call_flops[f"batch{batch}"] = {name: gflop(fn) * 1e3 for name, fn in eager_fns.items()}
            fns = call_cases(compiled, batch) | {f"{name}_eager": fn for name, fn in eager_fns.items()}
            for threads in cfg.call_threads:  # every variant timed side by side at each count
                torch.set_num_threads(threads)
                ms = {k: v * 1e3 for k, v in alternating(fns, cfg.repeats, cfg.calls).items()}
                by_threads.setdefault(str(threads), {})[f"batch{batch}"] = ms
                print(
                    f"batch {batch} call, {threads} threads: "
                    + " | ".join(f"{m} {ms[m]:.1f} ms (eager {ms[m + '_eager']:.1f})" for m in METHODS),
                    flush=True,
                )
            # the record: each batch size at the thread count that serves it fastest
            best = min(by_threads, key=lambda t: by_threads[t][f"batch{batch}"]["memoryvla"])
            latency[f"batch{batch}"] = by_threads[best][f"batch{batch}"]
            call_threads[f"batch{batch}"] = int(best)
    torch.set_num_threads(cfg.threads)
    results["latency_ms"] = latency
    results["latency_threads"] = call_threads
    results["latency_ms_by_threads"] = by_threads
    results["call_mflop"] = call_flops
    b1, f1 = latency["batch1"], call_flops["batch1"]
    results["flops_ratio"] = {
        "memory": f1["memoryvla"] / f1["reactive"],
        "imagination": f1["memoryvla_pp"] / f1["memoryvla"],
    }
    results["time_ratio"] = {
        "memory": b1["memoryvla"] / b1["reactive"],
        "imagination": b1["memoryvla_pp"] / b1["memoryvla"],
    }
    # the meta count checked against the CPU one at the default config, then at paper scale
    check = meta_gflop(
        {
            "vision": {"image_size": cfg.image_size},
            "execution": {"compiled": "eager"},
        }
    )
    checked = results["meta_check_mflop"] = {k: {"meta": v * 1e3, "cpu": f1[k]} for k, v in check.items()}
    print(
        "batch-1 MFLOP counted on meta vs on the CPU: "
        + " | ".join(f"{k} {v['meta']:.1f} vs {v['cpu']:.1f}" for k, v in checked.items()),
        flush=True,
    )
    paper = meta_gflop(PAPER_SCALE)
    results["paper_scale_gflop"] = paper
    results["paper_scale_flops_ratio"] = {
        "memory": paper["memoryvla"] / paper["reactive"],
        "imagination": paper["memoryvla_pp"] / paper["memoryvla"],
    }
    fr, tr, pr = results["flops_ratio"], results["time_ratio"], results["paper_scale_flops_ratio"]
    print(
        f"batch 1: memory {tr['memory']:.3f}x time vs {fr['memory']:.3f}x FLOPs, imagination "
        f"{tr['imagination']:.3f}x time vs {fr['imagination']:.3f}x FLOPs | paper scale FLOPs: memory "
        f"{pr['memory']:.3f}x, imagination {pr['imagination']:.3f}x "
        f"(reactive {paper['reactive']:.0f} GFLOP a call)",
        flush=True,
    )
    write_json(Path(cfg.out), results)
    print(f"wrote {cfg.out}")


if __name__ == "__main__":
    main()
