"""The algorithms a run can name, as data: each one's family (the package that trains and
evaluates it, `metadt_jax.algos.common.FAMILIES`), how it changes the Meta-DT backbone's config,
the config stages of its own with their presets, and the value checks of its stages. The
families register their algorithms here when `metadt_jax.algos` is imported (the package
`metadt_jax` does so), so this module, low in the layers, knows none of them by name."""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, Tuple

from envs.registry import Registry
from metadt_jax.configs.stages import MetaDTConfig

# env -> preset name -> stage (or "stage@qualifier") -> field values.
Presets = Callable[[str], Dict[str, Dict[str, Dict[str, Any]]]]


def _unchanged(cfg: MetaDTConfig) -> MetaDTConfig:
    return cfg


def _no_presets(env: str) -> Dict[str, Dict[str, Dict[str, Any]]]:
    return {}


def _no_checks(cfg: Any) -> None:
    return None


@dataclasses.dataclass(frozen=True)
class Algorithm:
    family: str                                            # a FAMILIES name
    # The DT family's variants are configs of one backbone: MetaDTConfig -> the variant's.
    transform: Callable[[MetaDTConfig], MetaDTConfig] = _unchanged
    # Stages of its own, as (name, frozen dataclass), carried by its RunConfig (`cfg.stage`).
    stages: Tuple[Tuple[str, type], ...] = ()
    presets: Presets = _no_presets                         # of its own stages
    validate: Callable[[Any], None] = _no_checks           # RunConfig -> None or ConfigError


ALGORITHMS = Registry("algo")


def own_stage_classes() -> Dict[str, type]:
    """Every registered algorithm's own stages by name: the stages `--set` may name besides
    those every run carries. Two algorithms that name a stage alike share its class."""
    classes: Dict[str, type] = {}
    for name in ALGORITHMS.names():
        for stage, cls in ALGORITHMS.get(name).stages:
            if classes.setdefault(stage, cls) is not cls:
                raise TypeError(f"stage {stage!r} has two config classes: "
                                f"{classes[stage].__name__} and {cls.__name__}")
    return classes
