"""The imitation recipe's Hydra config: generated from the dataclasses, every field
documented, policy fields set without '+', a GPU preset, and no drift from the code."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from mvla_rl import MemoryVLAPolicy, PolicyConfig
from mvla_rl.schema import field_docs, help_lines
from mvla_rl.training.configs import HIDDEN, imitation_help, register_imitation_configs, to_train_config
from mvla_rl.training.imitation import PRESETS, TrainConfig, policy_config

CONFIGS = Path(__file__).resolve().parents[1] / "recipes/configs/train_imitation"


def _compose(*overrides: str):
    register_imitation_configs()
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose("train_imitation", overrides=list(overrides))


def test_the_default_config_is_the_dataclass_defaults():
    cfg = to_train_config(_compose())
    expected = TrainConfig(out_dir="runs/imitation/memoryvla")  # the one value the YAML sets
    assert cfg == expected


def test_the_yaml_sets_only_fields_that_exist_and_the_schema_has_them_all():
    raw = OmegaConf.load(CONFIGS / "train_imitation.yaml")
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    assert set(raw) - {"defaults", "hydra"} <= fields - set(HIDDEN)  # a key the code lost fails here
    composed = _compose()
    assert set(composed) == (fields - set(HIDDEN)) | {"policy"}  # a field the schema lacks fails here
    assert set(composed.policy) == {"name"} | {f.name for f in dataclasses.fields(PolicyConfig)}


def test_policy_fields_are_set_without_plus_and_misspelt_ones_are_refused():
    cfg = to_train_config(
        _compose("policy=reactive", "policy.memory.length=4", "policy.action.chunk=8", "steps=7")
    )
    assert cfg.policy == "reactive" and cfg.steps == 7
    assert cfg.overrides == {"memory": {"length": 4}, "action": {"chunk": 8}}  # only what differs
    assert policy_config(cfg.policy, cfg.overrides).memory.length == 4
    with pytest.raises(ConfigCompositionException, match="lenght"):
        _compose("policy.memory.lenght=4")
    with pytest.raises(TypeError, match=r"steps='abc' must be an int"):
        to_train_config(_compose("steps=abc"))
    with pytest.raises(TypeError, match=r"memory.fusion='mul' must be one of 'gate', 'add'"):
        cfg = to_train_config(_compose("policy.memory.fusion=mul"))
        policy_config(cfg.policy, cfg.overrides)


@pytest.mark.parametrize("preset", PRESETS)
def test_every_policy_preset_is_a_group_option(preset):
    cfg = to_train_config(_compose(f"policy={preset}"))
    assert cfg.policy == preset and cfg.overrides == {} and cfg.out_dir == f"runs/imitation/{preset}"


def test_the_gpu_preset_composes_and_builds_its_policy():
    cfg = to_train_config(_compose("preset=gpu"))
    assert (cfg.batch, cfg.steps, cfg.device, cfg.compile) == (32, 20000, "cuda", True)
    assert cfg.overrides["action"] == {"width": 384, "depth": 6}
    policy = MemoryVLAPolicy(policy_config(cfg.policy, cfg.overrides))  # constructs on CPU
    assert policy.config.action.width == 384 and policy.config.cognition.width == 256
    cfg = to_train_config(_compose("preset=gpu", "batch=8"))  # the command line comes last
    assert cfg.batch == 8


def test_the_paper_preset_is_the_papers_recipe_without_this_projects_departures():
    cfg = to_train_config(_compose("preset=paper"))
    assert (cfg.batch * cfg.window, cfg.lr, cfg.schedule, cfg.warmup) == (256, 2e-5, "constant", 0)
    assert (cfg.weight_decay, cfg.grad_clip, cfg.ema, cfg.sampler) == (0.0, 1.0, 0.0, "group")
    assert cfg.augment.enabled and cfg.augment.per == "frame"
    assert (cfg.decision_windows, cfg.decision_weight, cfg.noise_bias, cfg.keyframe_weight) == (
        False,
        1.0,
        "none",
        0.0,
    )
    pcfg = policy_config(cfg.policy, cfg.overrides)
    assert cfg.policy == "memoryvla" and pcfg.cognition.layout == "visual_first"
    assert (pcfg.memory.length, pcfg.memory.consolidation, pcfg.memory.backprop_writes) == (
        16,
        "merge",
        False,
    )
    memory = pcfg.memory
    assert (memory.shared_qk, memory.key_init, memory.qk_norm, memory.token_position) == (
        False,
        "random",
        False,
        False,
    )
    action = pcfg.action
    assert (action.chunk, action.cfg_scale, action.aux_weight, action.foresight_weight) == (16, 1.5, 0.0, 0.0)
    assert pcfg.execution.ensemble_chunks == 2
    # where the defaults depart from it
    default = to_train_config(_compose())
    assert (
        not default.augment.enabled
        and policy_config(default.policy, default.overrides).execution.ensemble_chunks == 1
    )


def test_help_lists_every_field_with_its_doc():
    text = imitation_help()
    for cls, prefix in [(TrainConfig, ""), (PolicyConfig, "policy.")]:
        for line in help_lines(cls, prefix):
            key = line.split("=")[0].strip()
            if key in HIDDEN:
                continue
            assert line in text
            assert "  # " in line, f"{key} has no doc: add a comment to its field"


def test_field_docs_read_trailing_and_preceding_comments():
    from mvla_rl.config import MemoryConfig

    docs = field_docs(MemoryConfig)
    assert docs["length"] == "L"
    assert docs["backprop_writes"].startswith("training in sequence mode: entries written within a window")


def _drift(yaml_path: Path, cls: type, section: str | None = None) -> tuple[set, set]:
    raw = OmegaConf.to_container(OmegaConf.load(yaml_path))
    top = {k: v for k, v in raw.items() if k not in ("defaults", "hydra")}
    node = raw.get(section, {}) if section else top
    fields = {f.name for f in dataclasses.fields(cls)}
    return set(node) - fields, fields - set(node)


def test_the_other_recipes_yaml_match_their_dataclasses():
    from mvla_rl.data import DemoConfig
    from mvla_rl.rl import DPPOConfig
    from mvla_rl.training.world_model import WorldModelTrainConfig

    configs = CONFIGS.parent
    assert _drift(configs / "collect_demos.yaml", DemoConfig) == (set(), set())
    assert _drift(configs / "finetune_rl.yaml", DPPOConfig, "dppo") == (set(), set())
    assert _drift(configs / "train_world_model.yaml", WorldModelTrainConfig) == (set(), set())


def test_augment_fields_are_all_reachable():
    cfg = to_train_config(_compose("augment.per=clip", "augment.enabled=true"))  # on, as given
    assert cfg.augment.per == "clip" and cfg.augment.enabled is True


def test_the_memory_preset_is_the_benchmark_arm_that_learned_the_memory_from_every_seed():
    """``preset=memory`` trains as the shell table's foresight-4 rows did (the CPU preset's
    rate and steps, the row's own fields): the preset and the benchmark cannot drift apart."""
    bench = OmegaConf.load(CONFIGS.parents[0] / "benchmark.yaml").presets.cpu
    methods = bench.tables.shell.methods
    row = OmegaConf.to_container(methods.memoryvla_dense16_length4_foresight4_mean_norm_b16w4_seed1)
    cfg = to_train_config(_compose("preset=memory"))
    assert cfg.policy == row["policy"] == "memoryvla"
    assert (cfg.decision_windows, cfg.noise_bias) == (row["decision_windows"], row["noise_bias"])
    assert (cfg.batch, cfg.window) == (row["batch"], row["window"]) == (16, 4)
    train = bench.train
    assert (cfg.steps, cfg.lr, cfg.warmup) == (train.steps, train.lr, train.warmup)
    assert cfg.batch * cfg.window == train.batch * train.window  # the benchmark's frames a step
    pcfg = policy_config(cfg.policy, cfg.overrides)
    assert pcfg == policy_config(row["policy"], row["overrides"])
    assert (pcfg.memory.length, pcfg.memory.backprop_writes, pcfg.action.foresight_weight) == (4, True, 4.0)
    assert not cfg.augment.enabled and not train.augment.enabled
    assert pcfg.execution.ensemble_chunks == bench.executions[0].execution.ensemble_chunks == 1
