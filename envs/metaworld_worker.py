"""A Meta-World worker process (started by envs.metaworld_env.WorkerPool): owns the
simulators of its slots and serves batched resets and steps over a socket. Imports only numpy
and metaworld, so it starts fast and stays small.

    python envs/metaworld_worker.py <benchmark, e.g. reach-v3> <task seed> <socket fd>

(run as a file, not `-m envs....`, so that the `envs` package and JAX are not imported).
"""
from __future__ import annotations

import sys
from multiprocessing.connection import Connection
from typing import Dict

import numpy as np

OBS_DIM, ACT_DIM, HORIZON = 39, 4, 500
N_TRAIN, N_TEST = 15, 5
GOAL_SLICE = slice(36, 39)


def make_tasks(benchmark: str, seed: int):
    """The env class and the 20 tasks: ML1's first 15 train and first 5 test goals."""
    import metaworld
    ml1 = metaworld.ML1(benchmark, seed=seed)
    return ml1.train_classes[benchmark], ml1.train_tasks[:N_TRAIN] + ml1.test_tasks[:N_TEST]


def _hide_goal(obs) -> np.ndarray:
    obs = np.asarray(obs, np.float32).copy()
    obs[GOAL_SLICE] = 0.0
    return obs


def _worker(benchmark: str, seed: int, conn) -> None:
    """Serves ("reset", (slots, task_ids, seeds)) -> observations [n, 39] and
    ("step", (slots, t, actions [n, 4])) -> (observations [n, 39], rewards [n]) until None;
    every reply is ("ok", result) or ("error", message). Arrays travel whole, one message per
    batch, so the per-env cost is the simulator's own."""
    env_class, tasks = make_tasks(benchmark, seed)
    envs: Dict[int, object] = {}
    last: Dict[int, tuple] = {}       # slot -> (t, obs, reward) of its latest step
    while True:
        message = conn.recv()
        if message is None:
            return
        kind, (slots, second, third) = message
        obs_out = np.zeros((len(slots), OBS_DIM), np.float32)
        rewards_out = np.zeros(len(slots), np.float32)
        try:
            for i, slot in enumerate(slots.tolist()):
                if kind == "reset":
                    env = envs.get(slot)
                    if env is None:
                        env = envs[slot] = env_class()
                    env.set_task(tasks[int(second[i])])
                    obs, _ = env.reset(seed=int(third[i]))
                    last[slot] = (0, _hide_goal(obs), 0.0)
                else:
                    t = int(second[i])
                    done_t, obs, reward = last[slot]
                    if t != done_t and not t == done_t - 1:
                        raise RuntimeError(f"slot {slot} is at step {done_t}, asked for step "
                                           f"{t}: a step was skipped")
                    if t == done_t:   # (t == done_t - 1: a re-run; the stored result stands)
                        obs, reward, _, _, _ = envs[slot].step(third[i])
                        last[slot] = (t + 1, _hide_goal(obs), float(reward))
                obs_out[i], rewards_out[i] = last[slot][1], last[slot][2]
            conn.send(("ok", obs_out if kind == "reset" else (obs_out, rewards_out)))
        except Exception as err:   # reported to the caller, who raises it
            conn.send(("error", f"{type(err).__name__}: {err}"))


if __name__ == "__main__":
    _worker(sys.argv[1], int(sys.argv[2]), Connection(int(sys.argv[3])))
