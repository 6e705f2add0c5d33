"""Data-parallel training with 2 CPU processes (gloo), DDP and FSDP: ranks stay identical
(or hold the shards of one model), and match one process with the doubled batch."""

from __future__ import annotations

import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from tensordict import NonTensorStack, TensorDict

from mvla_rl.training import distributed
from mvla_rl.training.loss import DiffusionImitationLoss
from tests.policy_utils import tiny_policy

STEPS = 3


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _batch() -> TensorDict:
    """A fixed [4, 3] batch with fixed diffusion draws (rows 0-1 go to rank 0, 2-3 to rank 1)."""
    g = torch.Generator().manual_seed(0)
    b, t, chunk, repeat = 4, 3, 4, 4
    td = TensorDict(
        {
            "observation": {
                "image": torch.randint(0, 256, (b, t, 3, 32, 32), dtype=torch.uint8, generator=g)
            },
            "is_init": torch.tensor([True, False, False]).expand(b, t)[..., None].clone(),
            "vla_action": {
                "chunk": torch.rand(b, t, chunk, 7, generator=g) * 2 - 1,
                "noise": torch.randn(b, t, repeat, chunk, 7, generator=g),
                "tau": torch.randint(0, 100, (b, t, repeat), generator=g),
            },
        },
        batch_size=[b, t],
    )
    td.set("language_instruction", NonTensorStack.from_list([[f"task {i}"] * t for i in range(b)]))
    return td


def _policy():
    policy = tiny_policy(True, action={"cfg_dropout": 0.0}).train()
    policy.normalizer.low.fill_(-1.0)
    policy.normalizer.high.fill_(1.0)
    return policy


def _steps(module, batch) -> None:
    # SGD: updates linear in the gradient (Adam would turn float noise in near-zero
    # gradients into full-size steps and hide what is compared)
    opt = torch.optim.SGD(module.parameters(), lr=0.5)
    for _ in range(STEPS):
        loss = module(batch)["loss_diffusion"]
        opt.zero_grad()
        loss.backward()
        opt.step()


def _ddp_worker(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.set_num_threads(1)
    policy = _policy()
    ddp = torch.nn.parallel.DistributedDataParallel(DiffusionImitationLoss(policy))
    _steps(ddp, _batch()[2 * rank : 2 * rank + 2])
    torch.save(policy.state_dict(), os.path.join(out, f"rank{rank}.pt"))
    dist.destroy_process_group()


def _fsdp_worker(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.set_num_threads(1)
    policy = _policy()
    loss = distributed.wrap(DiffusionImitationLoss(policy), torch.device("cpu"), parallel="fsdp")
    shards = [p for p in policy.parameters() if p.dim() > 0]
    local = sum(p.to_local().numel() for p in shards)
    _steps(loss, _batch()[2 * rank : 2 * rank + 2])
    full = {k: distributed.full_value(v).detach().clone() for k, v in policy.state_dict().items()}
    with distributed.gathered(loss):  # the full parameters, as the EMA update sees them
        whole = {k: v.detach().clone() for k, v in policy.named_parameters()}
    torch.save(
        {"full": full, "whole": whole, "local": local, "total": sum(p.numel() for p in shards)},
        os.path.join(out, f"rank{rank}.pt"),
    )
    dist.destroy_process_group()


def _train_worker(rank: int, world: int, port: int, data: str, out: str, kw: dict) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    torch.set_num_threads(1)
    from mvla_rl.training.imitation import train
    from tests.test_imitation import _cfg

    train(_cfg(data, out, **{"steps": STEPS, "sampler": "group", "checkpoint_every": STEPS, **kw}))


def test_ddp_ranks_match_one_process_with_the_doubled_batch(tmp_path):
    mp.spawn(_ddp_worker, args=(2, _port(), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    single = _policy()
    _steps(DiffusionImitationLoss(single), _batch())
    start = _policy().state_dict()
    moved = 0
    for k, v in single.state_dict().items():
        torch.testing.assert_close(r0[k], r1[k], rtol=0, atol=0, msg=k)  # ranks identical
        torch.testing.assert_close(r0[k], v, rtol=1e-4, atol=1e-5, msg=k)  # = the doubled batch
        moved += int(not torch.equal(v, start[k]))
    assert moved > 10  # the steps did change the weights


def test_torchrun_style_training_keeps_ranks_identical(tmp_path):
    from mvla_rl.data import DemoConfig, collect_demos

    data = str(
        collect_demos(
            DemoConfig(tasks=["ShellGameTouch"], episodes=4, image_size=32, out_dir=str(tmp_path / "d")),
            False,
        )
    )
    mp.spawn(_train_worker, args=(2, _port(), data, str(tmp_path / "run"), {}), nprocs=2, join=True)
    a = torch.load(tmp_path / "run/checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "run/checkpoint.rank1.pt", weights_only=False)
    assert a["step"] == b["step"] == STEPS
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=0, atol=0, msg=k)
    assert not torch.equal(a["sampler"]["generator"], b["sampler"]["generator"])  # own shards / draws
    assert (tmp_path / "run/final/model.safetensors").exists()


def test_fsdp_ranks_hold_shards_of_the_model_one_process_trains_with_the_doubled_batch(tmp_path):
    mp.spawn(_fsdp_worker, args=(2, _port(), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    assert r0["local"] + r1["local"] == r0["total"] and 0 < r0["local"] < r0["total"]  # sharded
    single = _policy()
    _steps(DiffusionImitationLoss(single), _batch())
    start = _policy().state_dict()
    moved = 0
    for k, v in single.state_dict().items():
        torch.testing.assert_close(r0["full"][k], r1["full"][k], rtol=0, atol=0, msg=k)
        torch.testing.assert_close(r0["full"][k], v, rtol=1e-4, atol=1e-5, msg=k)  # = the doubled batch
        moved += int(not torch.equal(v, start[k]))
    for k, v in single.named_parameters():
        torch.testing.assert_close(r0["whole"][k], v.detach(), rtol=1e-4, atol=1e-5, msg=k)
    assert moved > 10


def test_fsdp_training_resumes_from_its_sharded_checkpoints(tmp_path):
    from mvla_rl.data import DemoConfig, collect_demos

    data = str(
        collect_demos(
            DemoConfig(tasks=["ShellGameTouch"], episodes=4, image_size=32, out_dir=str(tmp_path / "d")),
            False,
        )
    )
    run = str(tmp_path / "run")
    mp.spawn(_train_worker, args=(2, _port(), data, run, {"parallel": "fsdp"}), nprocs=2, join=True)
    a = torch.load(tmp_path / "run/checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "run/checkpoint.rank1.pt", weights_only=False)
    assert a["step"] == b["step"] == STEPS
    key = next(k for k, v in a["model"].items() if v.dim() > 0 and v.shape[0] > 1)
    assert a["model"][key].to_local().shape[0] < a["model"][key].shape[0]  # each rank its shard
    torch.testing.assert_close(a["ema"], b["ema"], rtol=0, atol=0)  # the full EMA copy, identical
    assert (tmp_path / "run/final/model.safetensors").exists()
    kw = {"parallel": "fsdp", "steps": STEPS + 2, "checkpoint_every": STEPS + 2}
    mp.spawn(_train_worker, args=(2, _port(), data, run, kw), nprocs=2, join=True)
    again = torch.load(tmp_path / "run/checkpoint.pt", weights_only=False)
    assert again["step"] == STEPS + 2
    assert not torch.equal(again["model"][key].to_local(), a["model"][key].to_local())  # trained on


def test_fsdp_without_ema_is_refused_before_training(tmp_path):
    from mvla_rl.training.imitation import train
    from tests.test_imitation import _cfg

    with pytest.raises(ValueError, match="needs ema"):
        train(_cfg(str(tmp_path / "none"), tmp_path / "run", parallel="fsdp", ema=0.0))
    with pytest.raises(ValueError, match="unknown parallel"):
        train(_cfg(str(tmp_path / "none"), tmp_path / "run", parallel="zero"))
