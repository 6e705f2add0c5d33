"""Data-parallel training with 2 CPU processes (gloo): ranks stay identical, and match
one process with the doubled batch."""

from __future__ import annotations

import os
import socket

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from tensordict import NonTensorStack, TensorDict

from mvla_rl.training.distributed import ImitationLoss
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
        loss, _ = module(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()


def _ddp_worker(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.set_num_threads(1)
    policy = _policy()
    ddp = torch.nn.parallel.DistributedDataParallel(ImitationLoss(policy))
    _steps(ddp, _batch()[2 * rank : 2 * rank + 2])
    torch.save(policy.state_dict(), os.path.join(out, f"rank{rank}.pt"))
    dist.destroy_process_group()


def _train_worker(rank: int, world: int, port: int, data: str, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    torch.set_num_threads(1)
    from mvla_rl.training.imitation import train
    from tests.test_imitation import _cfg

    train(_cfg(data, out, steps=STEPS, sampler="group", checkpoint_every=STEPS))


def test_ddp_ranks_match_one_process_with_the_doubled_batch(tmp_path):
    mp.spawn(_ddp_worker, args=(2, _port(), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = torch.load(tmp_path / "rank0.pt"), torch.load(tmp_path / "rank1.pt")
    single = _policy()
    _steps(ImitationLoss(single), _batch())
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
    mp.spawn(_train_worker, args=(2, _port(), data, str(tmp_path / "run")), nprocs=2, join=True)
    a = torch.load(tmp_path / "run/checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "run/checkpoint.rank1.pt", weights_only=False)
    assert a["step"] == b["step"] == STEPS
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=0, atol=0, msg=k)
    assert not torch.equal(a["sampler"]["generator"], b["sampler"]["generator"])  # own shards / draws
    assert (tmp_path / "run/final/model.safetensors").exists()
