"""Config value checks shared by the Meta-DT and TD-baseline configs: each raises one
ConfigError naming the field, what it accepts and the value it got."""
from typing import Any, Tuple

from metadt_jax.errors import ConfigError


def check(cond: bool, field: str, accepted: str, value: Any) -> None:
    if not cond:
        raise ConfigError(f"{field} must be {accepted}; got {value!r}")


def check_choice(field: str, value: Any, accepted) -> None:
    if value not in accepted:
        raise ConfigError(f"{field} must be one of {', '.join(map(str, accepted))}; got {value!r}")


def check_positive_ints(*fields: Tuple[str, Any]) -> None:
    """Every (name, value) pair holds an integer >= 1 (sizes, step counts, layer counts)."""
    for name, value in fields:
        check(isinstance(value, int) and value >= 1, name, "an integer >= 1", value)


def check_positive(*fields: Tuple[str, Any]) -> None:
    """Every (name, value) pair holds a number > 0 (learning rates, temperatures)."""
    for name, value in fields:
        check(value > 0, name, "> 0", value)
