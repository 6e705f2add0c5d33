"""The imitation recipe's Hydra configs, generated from the dataclasses (``ConfigStore``).

``imitation_schema`` holds every ``TrainConfig`` field with its default; the ``policy``
group holds one node per preset (``policy=reactive``, ``memoryvla``, ...), each the whole
``PolicyConfig`` of that preset, so any policy field is set as ``policy.memory.length=4``
and a misspelt one is refused by Hydra. ``to_train_config`` turns the composed config back
into a ``TrainConfig`` (the preset's name and the fields that differ from it).
"""

from __future__ import annotations

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from mvla_rl.config import PolicyConfig
from mvla_rl.schema import help_lines, to_node
from mvla_rl.training.imitation import PRESETS, TrainConfig, policy_config

HIDDEN = ("policy", "overrides")  # TrainConfig fields the policy group stands for


def register_imitation_configs() -> None:
    """Store the schema and the policy presets, and the ``--help`` text's resolver."""
    store = ConfigStore.instance()
    schema = {k: v for k, v in to_node(TrainConfig()).items() if k not in HIDDEN}
    store.store(name="imitation_schema", node=schema)
    for name in PRESETS:
        store.store(group="policy", name=name, node={"name": name, **to_node(policy_config(name))})
    OmegaConf.register_new_resolver("imitation_help", imitation_help, replace=True)


def imitation_help() -> str:
    """Every field of the recipe, with its default and its doc (from the dataclasses)."""
    train = [line for line in help_lines(TrainConfig) if line.split("=")[0].strip() not in HIDDEN]
    return "\n".join(
        [
            "Imitation training: python recipes/train_imitation.py datasets=[DIR,...] [key=value ...]",
            "",
            "Training (TrainConfig):",
            *train,
            "",
            f"Policy: policy=NAME picks a preset ({', '.join(PRESETS)}); policy.SECTION.FIELD=VALUE",
            "changes one of its fields (PolicyConfig):",
            *help_lines(PolicyConfig, "policy."),
            "",
            "Presets: preset=gpu (larger model and batch, longer training; for one GPU)",
            "",
            "This run's config:",
            "$CONFIG",
        ]
    )


def to_train_config(cfg: DictConfig) -> TrainConfig:
    """The ``TrainConfig`` of a composed config: the policy preset's name and, as
    ``overrides``, the policy fields that differ from the preset's."""
    data = OmegaConf.to_container(cfg, resolve=True)
    node = dict(data.pop("policy"))
    name = node.pop("name")
    base = to_node(policy_config(name))
    unknown = set(node) - set(base)
    if unknown:
        raise ValueError(f"unknown policy config sections: {sorted(unknown)}")
    overrides = {
        section: {k: v for k, v in values.items() if v != base[section].get(k)}
        for section, values in node.items()
    }
    return TrainConfig(**data, policy=name, overrides={k: v for k, v in overrides.items() if v})
