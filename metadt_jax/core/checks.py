"""Config value checks shared by the Meta-DT and TD-baseline configs: each raises one
ConfigError naming the field, what it accepts and the value it got."""
import dataclasses
import math
from typing import Any, Tuple

from metadt_jax.core.errors import ConfigError


def check(cond: bool, field: str, accepted: str, value: Any) -> None:
    if not cond:
        raise ConfigError(f"{field} must be {accepted}; got {value!r}")


def check_choice(field: str, value: Any, accepted) -> None:
    if value not in accepted:
        raise ConfigError(f"{field} must be one of {', '.join(map(str, accepted))}; got {value!r}")


# Field type name -> (what it accepts, in words; whether a value is of it). bool is not an int
# here, an int is a float, and a float must be finite.
_FIELD_TYPES = {
    "bool": ("true or false", lambda v: isinstance(v, bool)),
    "int": ("an integer", lambda v: isinstance(v, int) and not isinstance(v, bool)),
    "float": ("a finite number", lambda v: isinstance(v, (int, float))
              and not isinstance(v, bool) and math.isfinite(v)),
    "str": ("a string", lambda v: isinstance(v, str)),
    "Tuple[int, ...]": ("a list of integers", lambda v: isinstance(v, tuple) and all(
        isinstance(x, int) and not isinstance(x, bool) for x in v)),
}


def as_field_value(field: dataclasses.Field, value: Any) -> Any:
    """A `--set` or preset value in the form its field holds: a list (JSON has no tuples) or a
    single integer becomes the tuple of a `Tuple[int, ...]` field; other values are kept."""
    if _type_name(field) == "Tuple[int, ...]":
        if isinstance(value, list):
            return tuple(value)
        if isinstance(value, int) and not isinstance(value, bool):
            return (value,)
    return value


def _type_name(field: dataclasses.Field) -> str:
    return field.type if isinstance(field.type, str) else field.type.__name__


def check_field_types(stage_name: str, stage: Any) -> None:
    """Every field of the frozen config `stage` holds a value of its annotated type (a `--set`
    value is JSON: 8.0, "no" or null must not reach the range checks or the models)."""
    for field in dataclasses.fields(stage):
        kind = _type_name(field)
        if kind not in _FIELD_TYPES:
            raise TypeError(f"{stage_name}.{field.name}: no check for field type {kind!r}")
        accepted, holds = _FIELD_TYPES[kind]
        value = getattr(stage, field.name)
        check(holds(value), f"{stage_name}.{field.name}", accepted, value)


def check_positive_ints(*fields: Tuple[str, Any]) -> None:
    """Every (name, value) pair holds an integer >= 1 (sizes, step counts, layer counts)."""
    for name, value in fields:
        check(isinstance(value, int) and value >= 1, name, "an integer >= 1", value)


def check_positive(*fields: Tuple[str, Any]) -> None:
    """Every (name, value) pair holds a number > 0 (learning rates, temperatures)."""
    for name, value in fields:
        check(value > 0, name, "> 0", value)


def check_eval_every(eval_every: int, stage: str, log_every: int, steps: int) -> None:
    """eval.eval_every: 0 (evaluate at the end only) or a multiple of the training stage's log
    interval that divides its steps, so that the curve's points fall on logged steps."""
    check(eval_every >= 0 and (eval_every == 0 or (eval_every % log_every == 0 and
                                                   steps % eval_every == 0)),
          "eval.eval_every", f"0 or a multiple of {stage}.log_every dividing {stage}.steps",
          eval_every)
