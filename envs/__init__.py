"""Benchmark environments behind one pure, jit- and vmap-able API (see envs/base.py)."""
from envs.base import TASK_SPLIT_SEED, Env, State, TaskSplit
from envs.registry import Registry, UnknownNameError

ENVS = Registry("env")
ENVS.register("point_robot", "envs.point_robot:PointRobot")
_MJX_CLASSES = (("cheetah_vel", "CheetahVel"), ("cheetah_dir", "CheetahDir"),
                ("ant_dir", "AntDir"), ("ant_dir_ood", "AntDirOOD"),
                ("hopper_param", "HopperParam"), ("walker_param", "WalkerParam"))
# The envs simulated on MJX (the ones with an mjx.Model, a `physics` setting and raw
# mjx.step figures to compare against).
MJX_ENVS = tuple(name for name, _ in _MJX_CLASSES)
for _name, _cls in _MJX_CLASSES:
    ENVS.register(_name, f"envs.mjx_locomotion:{_cls}")
for _name, _cls in (("reach", "Reach"), ("sweep", "Sweep"), ("door_lock", "DoorLock")):
    ENVS.register(_name, f"envs.metaworld_env:{_cls}")


def make(name: str, **kwargs) -> Env:
    """Build a registered env; an unknown name raises UnknownNameError listing the valid ones."""
    return ENVS.get(name)(**kwargs)


def registered_names() -> list:
    return ENVS.names()


__all__ = ["ENVS", "MJX_ENVS", "Env", "State", "TaskSplit", "TASK_SPLIT_SEED", "UnknownNameError",
           "make", "registered_names"]
