"""Every `--set` field, described from the config dataclasses themselves (`--list-config`): its
stage, type, default, a preset's value and its meaning, read from the comment on the field's
line or the comment block above it in the dataclass's source."""
from __future__ import annotations

import dataclasses
import inspect
import io
import re
import tokenize
from typing import Any, Dict, List, NamedTuple, Optional

from metadt_jax.configs.algorithms import ALGORITHMS, own_stage_classes


class ConfigField(NamedTuple):
    stage: str
    name: str
    type: str
    default: Any
    value: Any          # the resolved preset's (None without an env)
    meaning: str


def field_meanings(cls: type) -> Dict[str, str]:
    """Field name -> its comment in `cls`'s source, joined into one line: the comment after
    the field on its line, else the comment lines right above it."""
    source = inspect.getsource(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    comments: Dict[int, str] = {}       # line number -> comment text
    code_lines = set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
        elif tok.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT):
            code_lines.add(tok.start[0])
    meanings = {}
    for number, line in enumerate(source.splitlines(), 1):
        match = re.match(r"\s+(\w+)\s*:", line)
        if not match or match.group(1) not in names or match.group(1) in meanings:
            continue
        if number in comments and number in code_lines:
            meanings[match.group(1)] = comments[number]
            continue
        above, k = [], number - 1
        while k in comments and k not in code_lines:
            above.insert(0, comments[k])
            k -= 1
        if above:
            meanings[match.group(1)] = " ".join(above)
    return meanings


def _stage_owner(stage: str) -> Optional[str]:
    """The first algorithm (by name) carrying `stage` as its own."""
    for name in ALGORITHMS.names():
        if stage in dict(ALGORITHMS.get(name).stages):
            return name
    return None


def config_fields(env: Optional[str] = None, preset: str = "default", algo: str = "meta_dt",
                  dataset: str = "medium") -> List[ConfigField]:
    """Every stage's every field. With `env`, `value` is that of resolve(env, preset, algo,
    dataset) (an algorithm's own stage not carried by `algo`: its first owner's). Raises
    UnknownNameError / ConfigError as `resolve` does."""
    from metadt_jax.configs import SHARED_STAGES, resolve
    stages = {**SHARED_STAGES, **own_stage_classes()}
    resolved: Dict[str, Any] = {}
    if env is not None:
        main = resolve(env, preset, algo=algo, dataset=dataset)
        resolved.update(main.stages())
        for stage in stages:
            if stage not in resolved:
                resolved.update(resolve(env, preset, algo=_stage_owner(stage),
                                        dataset=dataset).stages())
    rows = []
    for stage, cls in stages.items():
        meanings = field_meanings(cls)
        for f in dataclasses.fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            rows.append(ConfigField(stage, f.name, str(f.type), default,
                                    getattr(resolved[stage], f.name) if resolved else None,
                                    meanings.get(f.name, "")))
    return rows
