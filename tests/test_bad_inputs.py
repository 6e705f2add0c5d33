"""Bad inputs, as an adversarial user gives them: each ends in one clear error that names
the problem, and leaves nothing behind. Also the silent failures this guards against:
damaged datasets, damaged shards on resume, a pinned episode lost in a wrapper, a resumed
run on changed data, an instruction cut at the LM's length."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import typing
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv

import envs
from mvla_rl import MemoryVLAPolicy, PolicyConfig
from mvla_rl.data import DemoConfig, DemoDataset, collect_demos
from mvla_rl.data.atomic import DamagedDataError, write_json
from mvla_rl.evaluation.rollout import EvalConfig
from mvla_rl.training.imitation import TrainConfig
from tests.policy_utils import obs, tiny_policy


def _wrong_value(hint) -> object:
    """A value of another type than ``hint`` admits."""
    origin = typing.get_origin(hint)
    if hint is bool:
        return "yes"
    if hint in (int, float):
        return "abc"
    if origin in (list, tuple):
        return 5
    return 3.5  # str, Literal, Optional[str], dict


def _fields(cls, prefix=""):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            yield from _fields(type(default), f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", hints[f.name]


POLICY_FIELDS = list(_fields(PolicyConfig))
TRAIN_FIELDS = [(k, h) for k, h in _fields(TrainConfig) if k not in ("overrides", "datasets")]


# ---- configs: every field, a value of the wrong type ----------------------------------
@pytest.mark.parametrize(("key", "hint"), POLICY_FIELDS, ids=[k for k, _ in POLICY_FIELDS])
def test_a_policy_field_of_the_wrong_type_is_named(key, hint):
    *path, name = key.split(".")
    given = {name: _wrong_value(hint)}
    for part in reversed(path):  # nested sections (imagination.world_model.*)
        given = {part: given}
    with pytest.raises(TypeError, match=rf"^{re.escape(key)}=.* must be "):
        PolicyConfig.from_dict(given)


@pytest.mark.parametrize(("key", "hint"), TRAIN_FIELDS, ids=[k for k, _ in TRAIN_FIELDS])
def test_a_training_field_of_the_wrong_type_is_named(key, hint):
    if "." in key:
        section, name = key.split(".")
        kwargs = {section: {name: _wrong_value(hint)}}
    else:
        kwargs = {key: _wrong_value(hint)}
    with pytest.raises(TypeError, match=rf"^{key}=.* must be "):
        TrainConfig(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"batch": 0}, "batch=0 must be >= 1"),
        ({"window": 0}, "window=0 must be >= 1"),
        ({"steps": -1}, "steps=-1 must be >= 0"),
        ({"warmup": -5}, "warmup=-5 must be >= 0"),
        ({"lr": 0.0}, "lr=0.0 must be > 0"),
        ({"lr": -1e-3}, "lr=-0.001 must be > 0"),
        ({"eval_envs": 0}, "eval_envs=0 must be >= 1"),
        ({"checkpoint_every": 0}, "checkpoint_every=0 must be >= 1"),
        ({"datasets": "/data/demos"}, r"must be a list: datasets=\[/data/demos\]"),
    ],
)
def test_training_values_out_of_range_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**kwargs)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"memroy": {}}, r"unknown config sections: \['memroy'\]"),
        ({"memory": {"lenght": 4}}, r"unknown memory config keys: \['lenght'\]"),
        ({"execution": {"mode": "teleport"}}, "execution.mode='teleport' must be one of"),
    ],
)
def test_unknown_policy_keys_and_values_are_named(data, match):
    with pytest.raises((ValueError, TypeError), match=match):
        PolicyConfig.from_dict(data)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"episodes": 0}, ValueError, "episodes=0 must be >= 1"),
        ({"workers": 0}, ValueError, "workers=0 must be >= 1"),
        ({"tasks": []}, ValueError, "tasks is empty"),
        ({"tasks": ["Nope"]}, KeyError, "unknown task 'Nope'"),
        ({"tasks": ["ShellGameTouch", "Nope"]}, KeyError, "unknown task 'Nope'"),
        ({"image_size": 8}, ValueError, "image_size=8"),
        ({"image_size": 300}, ValueError, "image_size=300"),
        ({"episodes": "abc"}, TypeError, "episodes='abc' must be an int"),
        ({"seed": 1.5}, TypeError, "seed=1.5 must be an int"),
        ({"wrist_camera": "no"}, TypeError, "wrist_camera='no' must be a bool"),
    ],
)
def test_bad_collection_settings_fail_before_anything_is_written(tmp_path, kwargs, error, match):
    out = tmp_path / "never"
    with pytest.raises(error, match=match):
        collect_demos(DemoConfig(**{"out_dir": str(out), **kwargs}), progress=False)
    assert not out.exists()  # no config.json left to block the corrected rerun


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"episodes": 0}, "episodes=0 must be >= 1"),
        ({"num_envs": 0}, "num_envs=0 must be >= 1"),
        ({"episodes": 10, "num_envs": 4}, "episodes=10 must be a multiple of num_envs=4"),
        ({"workers": -1}, "workers=-1 must be >= 0"),
        ({"backend": "mpi"}, "unknown backend 'mpi'"),
        ({"episodes": "ten"}, "episodes='ten' must be an int"),
    ],
)
def test_bad_evaluation_settings_are_named(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        EvalConfig(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"num_envs": 0}, ValueError, "num_envs must be an int >= 1, got 0"),
        ({"num_envs": 2.5}, ValueError, "num_envs must be an int >= 1, got 2.5"),
        ({"num_envs": True}, ValueError, "num_envs must be an int >= 1, got True"),
        ({"num_envs": 4, "num_workers": -1}, ValueError, "num_workers must be None or an int >= 0"),
        ({"num_envs": 4, "num_workers": 1.5}, ValueError, "num_workers must be None or an int >= 0"),
        ({"num_envs": 4, "num_workers": 3}, ValueError, "not a multiple of num_workers=3"),
        ({"image_size": 7}, ValueError, "image_size=7"),
    ],
)
def test_bad_env_settings_are_named(kwargs, error, match):
    with pytest.raises(error, match=match):
        envs.make("ShellGameTouch", **kwargs)


# ---- actions and policy inputs -----------------------------------------------------------
@pytest.mark.parametrize(
    ("action", "match"),
    [
        (torch.full((7,), float("nan")), "non-finite"),
        (torch.full((7,), float("inf")), "non-finite"),
        (torch.full((7,), 1.5), "outside the action space"),
        (torch.zeros(6), "shape"),
        (torch.zeros(2, 7), "shape"),
    ],
)
def test_bad_actions_to_the_torchrl_env_are_named(action, match):
    env = envs.make("ShellGameTouch", image_size=32)
    td = env.reset()
    with pytest.raises(ValueError, match=match):
        env.step(td.set("action", action))


def test_a_non_finite_action_to_a_parallel_env_is_refused_in_this_process():
    env = envs.make("ShellGameTouch", num_envs=2, image_size=32)
    try:
        td = env.reset()
        with pytest.raises(ValueError, match="non-finite"):
            env.step(td.set("action", torch.full((2, 7), float("nan"))))
        out = env.step(td.set("action", torch.zeros(2, 7)))  # the workers are alive
        assert out["next", "observation", "image"].shape == (2, 3, 32, 32)
    finally:
        env.close()


class _StalledEnv(envs.MvlaEnv):
    """An env whose step fails in the worker (a module-level class: spawned workers import it)."""

    def _step(self, tensordict):
        raise ZeroDivisionError("the belt motor stalled")


def test_a_worker_failure_reaches_the_parent_with_its_message_and_close_does_not_raise_again():
    import functools

    from envs.torchrl_env import CheckedParallelEnv

    create = functools.partial(_StalledEnv, "ShellGameTouch", image_size=32)
    env = CheckedParallelEnv(2, create, mp_start_method="spawn")
    td = env.reset()
    with pytest.raises(RuntimeError, match="a worker env failed: ZeroDivisionError: the belt motor stalled"):
        env.step(td.set("action", torch.zeros(2, 7)))
    env.close()


def _td(policy, b=2, texts=None):
    images = torch.randint(
        0, 256, (b, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(0)
    )
    return obs(images, texts or ["touch the cup"] * b, [True] * b, policy)


def test_bad_policy_inputs_are_named():
    policy = tiny_policy(proprio={"enabled": True})
    policy.state_normalizer.low.fill_(-1.0)
    policy.state_normalizer.high.fill_(1.0)
    good = _td(policy).set(("observation", "state"), torch.zeros(2, 10))
    cases = [
        (good.exclude("memory"), KeyError, r"no recurrent state \['memory'\]"),
        (good.exclude("language_instruction"), KeyError, "language_instruction"),
        (
            good.clone().set(("observation", "state"), torch.full((2, 10), float("nan"))),
            ValueError,
            "non-finite",
        ),
        (
            good.clone().set(("observation", "state"), torch.zeros(2, 3)),
            ValueError,
            r"must have shape \(2, 10\)",
        ),
        (good.exclude(("observation", "state")), KeyError, "no robot state"),
        (good.clone().set(("observation", "image"), torch.zeros(2, 3, 32, 32)), TypeError, "must be uint8"),
    ]
    for td, error, match in cases:
        with pytest.raises(error, match=match):
            policy(td)
    with pytest.raises(ValueError, match="expected 2 non-empty instruction strings"):
        policy(good.clone().set_non_tensor("language_instruction", ["", "x"]))


def test_an_instruction_longer_than_the_lm_raises_instead_of_being_cut():
    policy = tiny_policy()
    long = "touch the cup " + "and then the other cup " * 25
    a, b = long + "on the left", long + "on the right"  # differ only past the LM's length
    with pytest.raises(ValueError, match=r"more than the model's 128 \(cognition.max_prompt_tokens\)"):
        policy(_td(policy, texts=[a, b]))


def test_every_suite_instruction_fits_the_default_lm():
    from envs.base import TaskSim

    policy = MemoryVLAPolicy(PolicyConfig.memoryvla(vision={"image_size": 32}))
    texts = []
    for task in envs.TASKS:
        sim = TaskSim(envs.task_class(task))
        for seed in range(12):
            sim.reset(seed)
            texts.append(sim.instruction)
    policy.encoder.cognition.tokenizer.encode(
        [policy.config.cognition.prompt.format(instruction=t) for t in texts]
    )


# ---- checkpoints ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_policy().save_pretrained(tmp_path_factory.mktemp("ckpt") / "policy")


def _broken(tmp_path, checkpoint, config_text=None, weights=None) -> Path:
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text(
        config_text if config_text is not None else (checkpoint / "config.json").read_text()
    )
    data = (checkpoint / "model.safetensors").read_bytes()
    (bad / "model.safetensors").write_bytes(weights(data) if weights else data)
    if (checkpoint / "tokenizer.json").exists():
        (bad / "tokenizer.json").write_text((checkpoint / "tokenizer.json").read_text())
    return bad


def _config(checkpoint, edit) -> str:
    meta = json.loads((checkpoint / "config.json").read_text())
    return json.dumps(edit(meta))


def _section(checkpoint, section: str, values: dict) -> str:
    """The checkpoint's config.json with ``values`` set in one config section."""

    def edit(m):
        config = {**m["config"], section: {**m["config"].get(section, {}), **values}}
        return {**m, "config": config}

    return _config(checkpoint, edit)


@pytest.mark.parametrize(
    ("case", "match"),
    [
        ("list", "unknown checkpoint format 'list'"),
        ("no_config", "has no 'config' object"),
        ("string_int", r"invalid policy config: action.width='wide' must be an int"),
        ("unknown_key", r"invalid policy config: unknown memory config keys"),
        ("format", "unknown checkpoint format 'other/2'"),
        ("not_json", "is corrupt"),
        ("truncated_weights", "corrupt"),
        ("other_width", "does not match its config"),
    ],
)
def test_malformed_checkpoints_are_one_clear_error_each(tmp_path, checkpoint, case, match):
    edits = {
        "list": lambda: "[1, 2]",
        "no_config": lambda: _config(checkpoint, lambda m: {"format": m["format"]}),
        "string_int": lambda: _config(
            checkpoint,
            lambda m: {**m, "config": {**m["config"], "action": {**m["config"]["action"], "width": "wide"}}},
        ),
        "unknown_key": lambda: _config(
            checkpoint, lambda m: {**m, "config": {**m["config"], "memory": {"lenght": 3}}}
        ),
        "format": lambda: _config(checkpoint, lambda m: {**m, "format": "other/2"}),
        "not_json": lambda: "{not json",
        "truncated_weights": lambda: None,
        "other_width": lambda: _config(
            checkpoint,
            lambda m: {**m, "config": {**m["config"], "action": {**m["config"]["action"], "width": 64}}},
        ),
    }
    weights = (lambda d: d[: len(d) // 2]) if case == "truncated_weights" else None
    bad = _broken(tmp_path, checkpoint, edits[case](), weights)
    with pytest.raises(ValueError, match=match):
        MemoryVLAPolicy.from_pretrained(bad)


def test_a_missing_checkpoint_file_is_named(tmp_path, checkpoint):
    bad = _broken(tmp_path, checkpoint)
    (bad / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="model.safetensors is missing"):
        MemoryVLAPolicy.from_pretrained(bad)


def test_stale_temporary_files_of_killed_writers_are_removed_at_the_next_write(tmp_path):
    from mvla_rl.training.checkpoint import save_checkpoint

    dead = 2**22 + 12345  # no such process
    (tmp_path / f"checkpoint.pt.tmp-{dead}").write_bytes(b"x" * 100)
    (tmp_path / f"final.tmp-{dead}").mkdir()
    (tmp_path / f"card.json.tmp-{dead}").write_text("{")
    save_checkpoint(tmp_path / "checkpoint.pt", step=1)
    tiny_policy().save_pretrained(tmp_path / "final")
    write_json(tmp_path / "card.json", {})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["card.json", "checkpoint.pt", "final"]


# ---- datasets --------------------------------------------------------------------------------
@pytest.fixture()
def dataset(tmp_path):
    cfg = DemoConfig(tasks=["ShellGameTouch"], episodes=2, image_size=32, out_dir=str(tmp_path / "d"))
    return collect_demos(cfg, progress=False)


def _memmap(dataset: Path, name: str) -> Path:
    return next((dataset / "frames").rglob(name))


def test_a_truncated_frames_file_is_named_and_not_grown_back(dataset):
    """Silent before: it loaded as black images and the load grew the file back."""
    images = _memmap(dataset, "image.memmap")
    size = images.stat().st_size
    with open(images, "r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(DamagedDataError, match=r"image.memmap is damaged: \d+ bytes, \d+ when written"):
        DemoDataset(dataset)
    assert images.stat().st_size == size // 2  # the read did not rewrite it


@pytest.mark.parametrize(
    ("damage", "match"),
    [
        ("delete_action", r"action.memmap is missing"),
        ("flip_a_byte", "its checksum differs"),
        ("no_manifest", "has no manifest.json"),
        ("card_not_json", "card.json is corrupt"),
        ("card_a_list", "unknown dataset format 'list'"),
        ("card_of_another_dataset", "does not belong to"),
        ("old_card", "made before datasets carried checksums"),
        ("no_card", "not a finished demo dataset"),
    ],
)
def test_damaged_datasets_are_one_clear_error_each(dataset, damage, match):
    card = dataset / "card.json"
    meta = json.loads(card.read_text())
    if damage == "delete_action":
        _memmap(dataset, "action.memmap").unlink()
    elif damage == "flip_a_byte":
        path = _memmap(dataset, "image.memmap")
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))
    elif damage == "no_manifest":
        (dataset / "frames" / "manifest.json").unlink()
    elif damage == "card_not_json":
        card.write_text("{")
    elif damage == "card_a_list":
        card.write_text("[]")
    elif damage == "card_of_another_dataset":
        card.write_text(json.dumps({**meta, "frames_manifest": "0" * 32}))
    elif damage == "old_card":
        card.write_text(json.dumps({k: v for k, v in meta.items() if k != "frames_manifest"}))
    elif damage == "no_card":
        card.unlink()
    with pytest.raises((ValueError, FileNotFoundError), match=match):
        DemoDataset(dataset)


def test_demos_of_another_task_version_are_refused(tmp_path, monkeypatch):
    """RememberColor3 is at v1: a dataset that records no version (v0, the task before its
    change) or another one is refused, naming both versions; a change of version also
    makes a resumed collection refuse the directory."""
    cfg = DemoConfig(tasks=["RememberColor3"], episodes=1, image_size=32, out_dir=str(tmp_path / "d"))
    root = collect_demos(cfg, progress=False)
    card = root / "card.json"
    meta = json.loads(card.read_text())
    assert meta["task_versions"] == {"RememberColor3": 1}
    assert "task_versions" not in DemoConfig(tasks=["PickPlace"]).identity()  # v0: unmarked
    DemoDataset(root)
    card.write_text(json.dumps({k: v for k, v in meta.items() if k != "task_versions"}))
    old = "holds RememberColor3-v0 episodes, but the suite's RememberColor3 is now v1"
    with pytest.raises(ValueError, match=old):
        DemoDataset(root)
    card.write_text(json.dumps(meta))
    monkeypatch.setattr(envs.task_class("RememberColor3"), "version", 2)
    with pytest.raises(ValueError, match=r"RememberColor3-v1 episodes, but .* now v2 .*: collect its demos"):
        DemoDataset(root)
    with pytest.raises(
        ValueError, match=r"holds demos of other task versions .*: collect into another out_dir"
    ):
        collect_demos(cfg, progress=False)


def test_a_byte_flip_passes_the_size_check_when_checksums_are_skipped(dataset):
    path = _memmap(dataset, "image.memmap")
    data = bytearray(path.read_bytes())
    data[0] ^= 0xFF
    path.write_bytes(bytes(data))
    assert len(DemoDataset(dataset, checksum=False)) > 0  # explicitly asked for: sizes only
    with pytest.raises(DamagedDataError):
        DemoDataset(dataset)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    cfg = DemoConfig(
        tasks=["ShellGameTouch"], episodes=3, image_size=32, out_dir=str(tmp_path_factory.mktemp("w"))
    )
    return DemoDataset(collect_demos(cfg, progress=False)).content_hash()


@pytest.mark.parametrize("damage", ["truncated_frames", "no_meta_json", "no_manifest"])
def test_a_resumed_collection_recollects_a_damaged_shard(tmp_path, uninterrupted, damage):
    """Silent before: the truncated shard was merged and the dataset differed."""
    cfg = DemoConfig(tasks=["ShellGameTouch"], episodes=3, image_size=32, out_dir=str(tmp_path / "resumed"))
    collect_demos(cfg, progress=False, limit=2)  # killed after two episodes
    shard = tmp_path / "resumed/episodes/ShellGameTouch/000001"
    if damage == "truncated_frames":
        target = next(shard.rglob("image.memmap"))
        with open(target, "r+b") as f:
            f.truncate(target.stat().st_size - 64)
    else:
        (shard / ("meta.json" if damage == "no_meta_json" else "manifest.json")).unlink()
    assert DemoDataset(collect_demos(cfg, progress=False)).content_hash() == uninterrupted


def test_a_resumed_run_refuses_a_changed_dataset(tmp_path):
    """Silent before: the run went on with the new data mixed into the old run."""
    from mvla_rl.training.imitation import train
    from tests.policy_utils import tiny_training

    data = tmp_path / "d"

    def demos(seed: int) -> None:
        cfg = DemoConfig(tasks=["ShellGameTouch"], episodes=2, image_size=32, seed=seed, out_dir=str(data))
        collect_demos(cfg, progress=False)

    def run(steps: int) -> dict:
        return train(TrainConfig(**tiny_training([data], tmp_path / "run", steps=steps, checkpoint_every=1)))

    demos(0)
    run(2)
    shutil.rmtree(data)  # the same path, other demos
    demos(9)
    with pytest.raises(ValueError, match="trained on other data.*resume=false"):
        run(4)


# ---- a pinned episode through the wrappers ------------------------------------------------
def _pinned(env, seed: int, batch: tuple[int, ...]) -> torch.Tensor:
    td = TensorDict({"episode_seed": torch.full(batch, seed, dtype=torch.int64)}, batch)
    return env.reset(td)["privileged"]


def test_episode_seed_reaches_the_scene_through_transforms_and_a_parallel_env():
    """Silent before: ParallelEnv and any TransformedEnv dropped it and drew a layout."""
    policy = tiny_policy()
    reference = _pinned(envs.make("ShellGameTouch", image_size=32), 7, ())
    wrapped = TransformedEnv(envs.make("ShellGameTouch", image_size=32), Compose(*policy.env_transforms()))
    torch.testing.assert_close(_pinned(wrapped, 7, ()), reference)
    assert not torch.equal(_pinned(wrapped, 8, ()), reference)
    parallel = envs.make("ShellGameTouch", num_envs=2, image_size=32)
    try:
        both = _pinned(TransformedEnv(parallel, Compose(*policy.env_transforms())), 7, (2,))
        torch.testing.assert_close(both[0], reference)
        torch.testing.assert_close(both[1], reference)
    finally:
        parallel.close()


def test_a_carried_episode_seed_pins_one_episode_not_the_next():
    env = envs.make("ShellGameTouch", image_size=32)
    first = env.reset(TensorDict({"episode_seed": torch.tensor(7)}, []))
    assert first["episode_seed"].item() == -1  # consumed
    again = env.reset(first.clone())  # what an auto-reset passes on
    assert not torch.equal(again["privileged"], first["privileged"])


def test_the_state_observation_keeps_its_declared_bounds_under_full_turns():
    import gymnasium as gym

    env = gym.make("mvla/ShellGameTouch-v1", image_size=32)
    env.reset(seed=0)
    action = np.zeros(7, np.float32)
    action[5] = 1.0  # full yaw rate, every step: 7.5 rad in 30 steps
    for _ in range(30):
        obs, *_ = env.step(action)
        assert env.observation_space["state"].contains(obs["state"]), obs["state"]


# ---- recipes: a bad argument fails at once, exits non-zero, writes nothing -----------------
@pytest.mark.parametrize(
    ("script", "args", "match"),
    [
        ("collect_demos.py", ["episodes=0"], "episodes=0 must be >= 1"),
        ("collect_demos.py", ["tasks=[Nope]"], "unknown task 'Nope'"),
        ("train_imitation.py", ["datasets=[x]", "steps=abc"], "steps='abc' must be an int"),
        ("train_imitation.py", ["datasets=/data/demos"], r"must be a list: datasets=\[/data/demos\]"),
        ("train_imitation.py", ["datasets=[x]", "policy.memory.lenght=4"], "lenght"),
        ("evaluate.py", ["tasks=[ShellGameTouch,Nope]"], "unknown task 'Nope'"),
        ("evaluate.py", ["tasks=[ShellGameTouch]", "episodes=0"], "episodes=0 must be >= 1"),
    ],
)
def test_recipes_refuse_bad_arguments_before_any_work_or_output(tmp_path, checkpoint, script, args, match):
    from tests.recipe_runner import run_recipe

    out = tmp_path / "out"
    extra = [f"policy={checkpoint}"] if script == "evaluate.py" else []
    err = run_recipe(script, [*args, *extra, f"out_dir={out}"], check=False)
    assert re.search(match, err), err[-2000:]
    assert not out.exists()
