from __future__ import annotations

import numpy as np
import pytest
import torch

from mvla_rl.training.checkpoint import load_checkpoint, save_checkpoint


def test_resume_restores_weights_optimiser_and_rng(tmp_path):
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters(), lr=0.1)
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    path = save_checkpoint(tmp_path / "ckpt.pt", model=model, optimizer=opt, step=7)
    expected = (torch.rand(3), np.random.rand(2))  # what the uninterrupted run draws next
    other, other_opt = torch.nn.Linear(3, 2), None
    other_opt = torch.optim.Adam(other.parameters(), lr=0.1)
    meta = load_checkpoint(path, model=other, optimizer=other_opt)
    assert meta["step"] == 7
    torch.testing.assert_close(other.weight, model.weight)
    assert other_opt.state_dict()["state"][0]["step"] == 1
    torch.testing.assert_close(torch.rand(3), expected[0])
    np.testing.assert_array_equal(np.random.rand(2), expected[1])
    assert not list(tmp_path.glob("*.tmp-*"))


def test_damaged_checkpoint_is_a_clear_error(tmp_path):
    path = save_checkpoint(tmp_path / "ckpt.pt", model=torch.nn.Linear(2, 2), step=1)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="corrupt"):
        load_checkpoint(path, model=torch.nn.Linear(2, 2))


def test_a_setting_the_checkpoint_predates_counts_as_its_default(tmp_path):
    model = torch.nn.Linear(2, 2)
    path = save_checkpoint(tmp_path / "ckpt.pt", model=model, step=3, recipe={"lr": 0.1})
    defaults = {"lr": 0.3, "parallel": "ddp"}
    meta = load_checkpoint(path, {"lr": 0.1, "parallel": "ddp"}, defaults, model=torch.nn.Linear(2, 2))
    assert meta["step"] == 3
    with pytest.raises(ValueError, match=r"other settings \(parallel\)"):  # not the default: another run
        load_checkpoint(path, {"lr": 0.1, "parallel": "fsdp"}, defaults, model=torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match=r"other settings \(parallel\)"):  # no defaults: strict
        load_checkpoint(path, {"lr": 0.1, "parallel": "ddp"}, model=torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match=r"other settings \(lr\)"):  # a stored setting is never overridden
        load_checkpoint(path, {"lr": 0.3, "parallel": "ddp"}, defaults, model=torch.nn.Linear(2, 2))


def test_a_resumed_run_logs_on_from_its_checkpoint_and_a_fresh_one_starts_over(tmp_path):
    from mvla_rl.training.checkpoint import make_logger

    logger = make_logger("csv", tmp_path, "run")
    for step in range(6):  # the run crashes after logging step 5; its checkpoint was at step 3
        logger.log_scalar("loss", float(step), step=step)
    logger = make_logger("csv", tmp_path, "run", start=3)
    for step in range(3, 5):
        logger.log_scalar("loss", 10.0 + step, step=step)
    rows = (tmp_path / "run/scalars/loss.csv").read_text().split()
    assert rows == ["0,0.0", "1,1.0", "2,2.0", "3,13.0", "4,14.0"]
    make_logger("csv", tmp_path, "run").log_scalar("loss", 7.0, step=0)  # started over
    assert (tmp_path / "run/scalars/loss.csv").read_text() == "0,7.0\n"
    with pytest.raises(ValueError, match="unknown logger 'neptune'"):
        make_logger("neptune", tmp_path, "run")


def test_an_optional_logger_that_is_not_installed_names_the_extra(tmp_path, monkeypatch):
    import importlib.util

    from mvla_rl.training.checkpoint import make_logger

    find = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda n, *a: None if n in ("wandb", "tensorboard") else find(n, *a)
    )
    with pytest.raises(ModuleNotFoundError, match=r'pip install "mvla_rl\[tb\]"'):
        make_logger("tensorboard", tmp_path, "run")
    with pytest.raises(ModuleNotFoundError, match=r'pip install "mvla_rl\[wandb\]"'):
        make_logger("wandb", tmp_path, "run")
    assert not any(tmp_path.iterdir())  # nothing written


def test_the_tensorboard_logger_writes_events_and_purges_on_resume(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from mvla_rl.training.checkpoint import make_logger

    logger = make_logger("tensorboard", tmp_path, "run")
    for step in range(4):
        logger.log_scalar("loss", float(step), step=step)
    logger.experiment.close()
    logger = make_logger("tensorboard", tmp_path, "run", start=2)
    logger.log_scalar("loss", 20.0, step=2)
    logger.experiment.close()
    events = EventAccumulator(str(tmp_path / "run")).Reload()
    assert [(e.step, e.value) for e in events.Scalars("loss")] == [(0, 0.0), (1, 1.0), (2, 20.0)]
