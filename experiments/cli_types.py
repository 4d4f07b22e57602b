"""argparse value types shared by the experiment CLIs. A bad value ends in argparse's usage
line plus one `error: argument --flag: ...` line naming what is accepted, and exit code 2."""
from __future__ import annotations

import argparse
import os

# The paper's five MuJoCo benchmarks: the default env list of the benchmark CLIs.
PAPER_MJX_ENVS = ("cheetah_vel", "cheetah_dir", "ant_dir", "hopper_param", "walker_param")


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1; got {text!r}")
    return value


def non_negative_seconds(text: str) -> float:
    """A finite number of seconds >= 0 (--checkpoint-every: 0 = save after every chunk)."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a number of seconds >= 0; got {text!r}")
    return value


def appendable_file(text: str) -> str:
    """A file path that rows can be appended to: an existing writable file, or a new file in an
    existing writable folder (checked before any work, and nothing is created here)."""
    folder = os.path.dirname(text) or "."
    if os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"must be a file to append to; {text!r} is a folder")
    if os.path.exists(text) and not os.access(text, os.W_OK):
        raise argparse.ArgumentTypeError(f"must be a writable file; {text!r} is not writable")
    if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
        raise argparse.ArgumentTypeError(f"must be a file in an existing writable folder; "
                                         f"got {text!r}")
    return text


def positive_int_list(text: str) -> tuple:
    """'1024,8192' -> (1024, 8192)."""
    try:
        return tuple(positive_int(part) for part in text.split(","))
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(
            f"must be comma-separated integers >= 1; got {text!r}") from None


def choice(text: str, valid, kind: str) -> str:
    """One name of `valid`."""
    if text not in valid:
        raise argparse.ArgumentTypeError(f"unknown {kind} {text!r}; valid: {', '.join(valid)}")
    return text


def choice_list(text: str, valid, kind: str) -> tuple:
    """Comma-separated names, each one of `valid`."""
    names = tuple(text.split(","))
    unknown = [n for n in names if n not in valid]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown {kind} {', '.join(map(repr, unknown))}; "
                                         f"valid: {', '.join(valid)}")
    return names


def mjx_env_list(text: str) -> tuple:
    """Comma-separated names of MJX envs (envs.MJX_ENVS)."""
    from envs import MJX_ENVS
    return choice_list(text, MJX_ENVS, "MJX env")


def mjx_env(text: str) -> str:
    """One MJX env name."""
    from envs import MJX_ENVS
    return choice(text, MJX_ENVS, "MJX env")


def env_name(text: str) -> str:
    """One registered env name."""
    from envs import registered_names
    return choice(text, registered_names(), "env")


def jax_platform_error() -> str | None:
    """None if JAX starts its backends here, else the one line saying why not: a
    JAX_PLATFORMS that names a platform this machine lacks makes JAX fail with a bare
    AssertionError at its first computation."""
    import jax
    try:
        jax.devices()
    except Exception as err:   # JAX's backend start raises whatever its plugin raises
        named = os.environ.get("JAX_PLATFORMS")
        what = f"JAX_PLATFORMS={named!r}" if named else "JAX"
        return (f"{what}: JAX cannot start its backend here ({type(err).__name__}"
                f"{': ' + str(err)[:120] if str(err) else ''}); unset JAX_PLATFORMS, or set it "
                "to cpu or to an accelerator this machine has")
    return None


def add_trained_run_arguments(p: argparse.ArgumentParser) -> None:
    """The flags that name a run trained in a cache (the probes that read one): --env,
    --cache, --preset, --num-seeds, --dataset and --set (`experiments.run.parse_overrides`
    reads the last)."""
    p.add_argument("--env", required=True, type=env_name)
    p.add_argument("--cache", required=True)
    p.add_argument("--preset", default="paper")
    p.add_argument("--num-seeds", type=positive_int, default=5)
    p.add_argument("--dataset", default="medium")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.FIELD=VALUE")

