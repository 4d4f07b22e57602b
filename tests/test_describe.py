"""`--list-config` and `metadt_jax.configs.describe`: every field of every stage, read from the
dataclasses (meanings from their comments, by hand on a small class), and one error line for
an unknown env or preset."""
import dataclasses

import pytest

import metadt_jax  # noqa: F401  (registers the algorithms and their stages)
from experiments.run import main
from metadt_jax.configs import SHARED_STAGES, resolve
from metadt_jax.configs.algorithms import own_stage_classes
from metadt_jax.configs.describe import config_fields, field_meanings


@dataclasses.dataclass(frozen=True)
class _Example:
    plain: int = 1                 # on its line
    # Above it, over
    # two lines.
    above: float = 2.0
    bare: str = "x"
    # A block above the next field only.

    after_blank: int = 3           # its own


def test_field_meanings_by_hand():
    assert field_meanings(_Example) == {"plain": "on its line",
                                        "above": "Above it, over two lines.",
                                        "after_blank": "its own"}


def _every_field():
    stages = {**SHARED_STAGES, **own_stage_classes()}
    return [(stage, f.name) for stage, cls in stages.items() for f in dataclasses.fields(cls)]


def test_every_field_of_every_stage_is_listed_with_a_meaning():
    rows = config_fields("hopper_param", "paper")
    assert [(r.stage, r.name) for r in rows] == _every_field()
    assert all(r.meaning for r in rows), [f"{r.stage}.{r.name}" for r in rows if not r.meaning]
    cfg = resolve("hopper_param", "paper")
    for r in rows:
        if r.stage in SHARED_STAGES:
            assert r.value == getattr(getattr(cfg, r.stage), r.name)
    # An algorithm's own stage: its owner's resolved value.
    td = {r.name: r.value for r in rows if r.stage == "td"}
    assert td == dataclasses.asdict(resolve("hopper_param", "paper", algo="corro").td)
    assert all(r.value is None for r in config_fields())


def test_list_config_cli(capsys):
    assert main(["--list-config", "--env", "hopper_param", "--preset", "paper"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:4] == ["field", "type", "default", "hopper_param"]
    assert [line.split()[0] for line in lines[1:]] == [f"{s}.{n}" for s, n in _every_field()]
    steps = next(line for line in lines if line.startswith("data.medium_checkpoint_steps "))
    assert "[]" in steps and "(50 values)" in steps
    assert main(["--list-config"]) == 0
    assert capsys.readouterr().out.splitlines()[0].split() == ["field", "type", "default",
                                                               "meaning"]


@pytest.mark.parametrize("args, message", [
    (["--env", "nope"], "error: unknown env 'nope'; valid envs: ant_dir, "),
    (["--env", "point_robot", "--preset", "nope"],
     "error: unknown preset 'nope'; valid presets: default, paper, smoke"),
])
def test_list_config_bad_names(capsys, args, message):
    assert main(["--list-config"] + args) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(message) and not captured.out
