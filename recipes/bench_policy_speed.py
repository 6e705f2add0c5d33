"""Policy call latency on the default config: reactive vs memory, side by side.

    python recipes/bench_policy_speed.py [image_size=32 out=results/bench_policy_speed_32px.json]
    python recipes/bench_policy_speed.py +overrides.cognition.width=512 ...   # a larger config

(1) reactive vs MemoryVLA at batch 1 and 8 (a full bank of L = 16 entries);
(2) MemoryVLA at episode step 1000 vs step 16 (the bank is bounded, so the same cost);
(3) for contrast, the same network fed the last 16 frames instead of a memory bank
(the vision towers run on all 16 frames, the LM on the newest as in the policy, and the
expert attends to all their perceptual tokens);
(4) MemoryVLA++ (imagination on) with the world model run every call and every 4th;
(5) the memory module and the world model's part of a refresh alone, for their shares of a call;
(6) the floating-point operations of each (``torch.utils.flop_counter``: matmuls,
attention, convolutions; a call's mean over one refresh cycle), so the compute floor of
each ratio, free of the machine's noise.
Rounds alternate between the variants; the median round is kept. Writes JSON.
``timed=false`` counts the FLOPs only (seconds, and the same on any machine).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import NonTensorStack, TensorDict
from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

from mvla_rl import MemoryVLAPolicy, PolicyConfig
from mvla_rl.data.atomic import write_json


def inputs(policy: MemoryVLAPolicy, batch: int, step: int) -> TensorDict:
    """A batch mid-episode: a full memory bank whose newest entry is at ``step``."""
    n = policy.config.vision.image_size
    td = TensorDict(
        {
            "observation": {
                "image": torch.randint(0, 256, (batch, 3, n, n), dtype=torch.uint8),
                "state": torch.rand(batch, policy.config.proprio.dim),
            },
            "is_init": torch.zeros(batch, 1, dtype=torch.bool),
        },
        batch_size=[batch],
    )
    td.set("language_instruction", NonTensorStack.from_list(["touch the cup that hides the ball"] * batch))
    td.update(policy.initial_state((batch,)))
    if policy.memory is not None:
        cap = policy.config.memory.length
        for s in policy.memory.streams:
            td["memory", s] = torch.randn_like(td["memory", s])
            td["memory", f"{s}_valid"] = torch.ones(batch, cap, dtype=torch.bool)
            td["memory", f"{s}_time"] = (
                torch.linspace(step - 5 * cap, step - 1, cap).expand(batch, cap).clone()
            )
        td["memory", "step"] = torch.full((batch, 1), step)
    return td


@torch.no_grad()
def history_call(policy: MemoryVLAPolicy, frames: torch.Tensor, texts: list[str]) -> torch.Tensor:
    """The reactive network fed the last k frames [B, k, 3, H, W]: perceptual tokens of all
    frames, the cognitive token of the newest, no memory bank."""
    b, k = frames.shape[:2]
    p, c = policy.encoder([frames.flatten(0, 1)], texts, frames=k)
    return policy.expert.sample(p.view(b, k * p.shape[1], p.shape[2]), c)


def call(policy: MemoryVLAPolicy, td: TensorDict) -> None:
    """One policy call; the imagination state is carried to the next call (so that the
    refresh interval acts), the memory bank stays full and fixed."""
    out = policy(td.clone())
    if ("next", "imagination") in out.keys(True):
        td.set("imagination", out["next", "imagination"])


def memory_step(policy: MemoryVLAPolicy, td: TensorDict):
    """The memory module's step (retrieval, fusion, write-back) on ``td``'s tokens and bank."""
    p, c = policy.encode(td)
    memory = td["memory"]
    is_init = td["is_init"].view(-1)
    return lambda: policy.memory.step(p, c, memory, is_init)


def world_model_step(policy: MemoryVLAPolicy, frames: torch.Tensor, texts: list[str]):
    """The world model's part of a refresh, as a policy call runs it: encode the current
    frame, then partial denoising from it and the carried latents of the frames before."""
    im = policy.imagination
    past = frames[:, -1 - im.cfg.world_model.past_frames : -1]
    carried = im.world_model.encode(past).flatten(1, 2)  # [B, P C, h, w]

    def step():
        zc = torch.cat([carried, im.world_model.encode(frames[:, -1])], 1)
        return im.latent_features(zc, texts)

    return step


def cycle_call(policy: MemoryVLAPolicy, td: TensorDict):
    """Consecutive calls over one imagination refresh cycle (one call without imagination)
    and their number, so that counted FLOPs are a call's mean and not one refresh's or one
    reuse's."""
    n = policy.config.imagination.refresh if policy.imagination is not None else 1
    return (lambda: [call(policy, td) for _ in range(n)]), n


def _cpu_attention_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    return sdpa_flop_count(query_shape, key_shape, value_shape)


def megaflops(fn) -> float:
    """The floating-point operations of one ``fn()``, in millions. ``FlopCounterMode``
    has no formula for the CPU attention kernel (given here, as for the GPU ones) nor for
    the fused fast path of ``nn.TransformerEncoderLayer`` in inference (off while counting)."""
    fn()  # the steady state: the instruction's keys and values cached, as after an episode's first call
    cpu_attention = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_attention_flops}
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with FlopCounterMode(display=False, custom_mapping=cpu_attention) as counter:
            fn()
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    return counter.get_total_flops() / 1e6


def timed(fn, calls: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e3


RATIOS = {  # name: (numerator, denominator), for latencies and for FLOPs alike
    "memory_over_reactive": ("memoryvla_step16", "reactive"),
    "step1000_over_step16": ("memoryvla_step1000", "memoryvla_step16"),
    "pp_over_memoryvla": ("memoryvla_pp", "memoryvla_step16"),
    "pp_refresh4_over_memoryvla": ("memoryvla_pp_refresh4", "memoryvla_step16"),
    "memory_module_share": ("memory_module", "memoryvla_step16"),
    "world_model_share": ("world_model", "memoryvla_pp"),
}


def ratios(values: dict[str, float], suffix: str = "") -> dict[str, float]:
    """The ``RATIOS`` of ``values`` (latencies or FLOPs), each name with ``suffix``."""
    return {name + suffix: values[a] / values[b] for name, (a, b) in RATIOS.items()}


def timings(cfg: DictConfig, batch: int, cases: dict, parts: dict, history) -> dict:
    """Latencies of the cases, the parts and the 16-frame network, in alternating rounds
    (the median round kept), and their ratios."""
    rounds: dict[str, list[float]] = {k: [] for k in [*cases, *parts, "history16"]}
    with torch.no_grad():
        for _ in range(cfg.repeats):
            for name, (policy, td) in cases.items():
                rounds[name].append(timed(lambda p=policy, t=td: call(p, t), cfg.calls))
            for name, fn in parts.items():
                rounds[name].append(timed(fn, cfg.calls))
            rounds["history16"].append(timed(history, max(cfg.calls // 4, 2)))
    ms = {k: statistics.median(v) for k, v in rounds.items()}
    row = {
        "latency_ms": ms,
        "calls_per_s": {k: 1e3 / v for k, v in ms.items()},
        "actions_per_s": {k: batch * 1e3 / v for k, v in ms.items()},
        "history16_over_reactive": ms["history16"] / ms["reactive"],
        **ratios(ms),
    }
    print(
        f"batch {batch}: reactive {ms['reactive']:.1f} ms | memory {ms['memoryvla_step16']:.1f} ms "
        f"({row['memory_over_reactive']:.3f}x) | step 1000 vs 16: {row['step1000_over_step16']:.3f}x | "
        f"last-16-frames network {ms['history16']:.1f} ms ({row['history16_over_reactive']:.2f}x) | "
        f"MemoryVLA++ {ms['memoryvla_pp']:.1f} ms ({row['pp_over_memoryvla']:.2f}x of MemoryVLA), "
        f"refresh 4: {ms['memoryvla_pp_refresh4']:.1f} ms ({row['pp_refresh4_over_memoryvla']:.2f}x) | "
        f"memory module alone {ms['memory_module']:.1f} ms ({row['memory_module_share']:.1%} of a "
        f"MemoryVLA call) | world model alone {ms['world_model']:.1f} ms "
        f"({row['world_model_share']:.1%} of a MemoryVLA++ call)",
        flush=True,
    )
    return row


@hydra.main(config_path="configs", config_name="bench_policy_speed", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(0)
    shared = OmegaConf.to_container(cfg.overrides, resolve=True)
    shared["vision"] = {**shared.get("vision", {}), "image_size": cfg.image_size}
    refresh4 = {**shared, "imagination": {**shared.get("imagination", {}), "refresh": 4}}
    policies = {
        "reactive": MemoryVLAPolicy(PolicyConfig.reactive(**shared)).eval(),
        "memoryvla": MemoryVLAPolicy(PolicyConfig.memoryvla(**shared)).eval(),
        "memoryvla_pp": MemoryVLAPolicy(PolicyConfig.memoryvla_pp(**shared)).eval(),
        "memoryvla_pp_refresh4": MemoryVLAPolicy(PolicyConfig.memoryvla_pp(**refresh4)).eval(),
    }
    for policy in policies.values():  # inference only (and FlopCounterMode's module hooks trip on
        policy.requires_grad_(False)  # views of parameters that require grad)
    results: dict = {
        "threads": cfg.threads,
        "image_size": cfg.image_size,
        "overrides": shared,
        "perceptual_tokens": policies["memoryvla"].memory.shapes["perceptual"][0],
        "parameters": {k: p.num_parameters() for k, p in policies.items()},
    }
    for batch in cfg.batches:
        cases = {
            "reactive": (policies["reactive"], inputs(policies["reactive"], batch, 16)),
            "memoryvla_step16": (policies["memoryvla"], inputs(policies["memoryvla"], batch, 16)),
            "memoryvla_step1000": (policies["memoryvla"], inputs(policies["memoryvla"], batch, 1000)),
            "memoryvla_pp": (policies["memoryvla_pp"], inputs(policies["memoryvla_pp"], batch, 16)),
            "memoryvla_pp_refresh4": (
                policies["memoryvla_pp_refresh4"],
                inputs(policies["memoryvla_pp_refresh4"], batch, 16),
            ),
        }
        n = policies["reactive"].config.vision.image_size
        frames = torch.randint(0, 256, (batch, 16, 3, n, n), dtype=torch.uint8)
        texts = ["touch the cup that hides the ball"] * batch
        parts = {  # the memory module and the world model alone, on the same inputs
            "memory_module": memory_step(policies["memoryvla"], cases["memoryvla_step16"][1]),
            "world_model": world_model_step(policies["memoryvla_pp"], frames, texts),
        }
        with torch.no_grad():
            flops = {}
            for name, (policy, td) in cases.items():
                fn, calls = cycle_call(policy, td)
                flops[name] = megaflops(fn) / calls
            flops.update({name: megaflops(fn) for name, fn in parts.items()})
        row = {"megaflops": flops, **ratios(flops, "_flops")}
        print(
            f"batch {batch} FLOPs per call: reactive {flops['reactive']:.0f} M | memory "
            f"{row['memory_over_reactive_flops']:.3f}x | MemoryVLA++ {row['pp_over_memoryvla_flops']:.3f}x "
            f"of MemoryVLA, refresh 4 {row['pp_refresh4_over_memoryvla_flops']:.3f}x | memory module "
            f"{flops['memory_module']:.0f} M | world model {flops['world_model']:.0f} M",
            flush=True,
        )
        if cfg.timed:
            row |= timings(
                cfg, batch, cases, parts, lambda f=frames, t=texts: history_call(policies["reactive"], f, t)
            )
        results[f"batch{batch}"] = row
    write_json(Path(cfg.out), results)
    print(f"wrote {cfg.out}")


if __name__ == "__main__":
    main()
