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
    """Serves ("reset", [(slot, task_id, seed)]) and ("step", [(slot, t, action)]) until
    None; each reply is ("ok", results) or ("error", message)."""
    env_class, tasks = make_tasks(benchmark, seed)
    envs: Dict[int, object] = {}
    last: Dict[int, tuple] = {}       # slot -> (t, obs, reward) of its latest step
    while True:
        message = conn.recv()
        if message is None:
            return
        kind, items = message
        replies = []
        try:
            for item in items:
                if kind == "reset":
                    slot, task_id, seed = item
                    env = envs.get(slot)
                    if env is None:
                        env = envs[slot] = env_class()
                    env.set_task(tasks[task_id])
                    obs, _ = env.reset(seed=seed)
                    last[slot] = (0, _hide_goal(obs), 0.0)
                    replies.append(last[slot][1])
                else:
                    slot, t, action = item
                    done_t, obs, reward = last[slot]
                    if t == done_t - 1 and slot in envs:   # a re-run of the same step
                        replies.append((obs, reward))
                        continue
                    if t != done_t:
                        raise RuntimeError(f"slot {slot} is at step {done_t}, asked for step "
                                           f"{t}: a step was skipped")
                    obs, reward, _, _, _ = envs[slot].step(np.asarray(action, np.float32))
                    last[slot] = (t + 1, _hide_goal(obs), float(reward))
                    replies.append(last[slot][1:])
            conn.send(("ok", replies))
        except Exception as err:   # reported to the caller, who raises it
            conn.send(("error", f"{type(err).__name__}: {err}"))


if __name__ == "__main__":
    _worker(sys.argv[1], int(sys.argv[2]), Connection(int(sys.argv[3])))
