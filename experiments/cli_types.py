"""argparse value types shared by the experiment CLIs. A bad value ends in argparse's usage
line plus one `error: argument --flag: ...` line naming what is accepted, and exit code 2."""
from __future__ import annotations

import argparse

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
