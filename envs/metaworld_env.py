"""Meta-World (v3) manipulation tasks behind the pure env API, stepped through a host callback
(paper App. F; Reach, Sweep, Door-Lock).

The simulators are CPU MuJoCo environments living in a pool of worker processes; JAX sees only
what it needs: the observation, reward, step count and a slot id naming the simulator. One
`jax.pure_callback` steps a whole batch (every vmapped task x episode at once, spread over the
workers), because `vmap_method="broadcast_all"` hands the callback the full batch.

Why pure_callback, not io_callback: an unordered io_callback under vmap becomes one host call
per element, and an ordered one cannot be vmapped. pure_callback promises a pure function,
which the compiler may re-run or drop; the host side is therefore made idempotent: a step is
keyed by (slot, t), and a repeated (slot, t) returns the stored result instead of stepping
again, while a gap (a dropped step) raises. Every step's result feeds the next step's policy
input, so none is dropped in practice. Resets are deterministic from the key: the same
(key, task) gives the same episode, whichever slot it lands in.

Each running episode holds its own simulator (about 22 MB): a pool holds at most
`simulator_cap()` of them, a batch of more episodes is refused (`PoolFull`) rather than given
shared simulators, and the data stage runs its rollouts in groups below the cap
(`Env.max_parallel_episodes`).

Tasks: `metaworld.ML1(<name>-v3, seed=TASK_SPLIT_SEED)` gives 50 train and 50 test goals; ids
0..14 are its first 15 train tasks, 15..19 its first 5 test tasks. The goal is hidden: the last
3 observation entries (the goal position) are zero, as in ML1's partially observable setting,
and are zeroed again here.
"""
from __future__ import annotations

import atexit
import os
import socket
import subprocess
import sys
from multiprocessing.connection import Connection
from typing import Dict, List, Optional

import jax
import jax.numpy as jnp
import numpy as np

from envs.base import TASK_SPLIT_SEED, Env, State, TaskSplit, check_task_count

from envs.metaworld_worker import ACT_DIM, HORIZON, N_TEST, N_TRAIN, OBS_DIM

REPLY_TIMEOUT_S = 120.0
WORKER_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "metaworld_worker.py")
# Simulators one pool holds at most: the most episodes that may run at once
# (MetaWorldEnv.max_parallel_episodes; the data stage keeps below it). One v3 simulator holds
# 20.6-21.8 MB (reach, sweep, door-lock), so 1,024 (64 for each of 16 workers, enough to keep
# every core busy) need about 22 GB; smaller machines hold what fits in half their memory.
MAX_SIMULATORS, SIMULATOR_MB = 1024, 22


def simulator_cap() -> int:
    total_mb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2 ** 20
    return max(1, min(MAX_SIMULATORS, int(0.5 * total_mb / SIMULATOR_MB)))


class WorkerDied(RuntimeError):
    """A Meta-World worker process exited; the message names it and its exit code."""


class PoolFull(RuntimeError):
    """More episodes asked to run at once than the pool has simulators."""


class WorkerPool:
    """Worker processes for one benchmark; slot s lives in worker s % n_workers. Workers are
    fresh interpreters running envs/metaworld_worker.py, never forks of this process (fork
    is unsafe once JAX runs threads, and multiprocessing's spawn re-imports the caller's
    main script)."""

    def __init__(self, benchmark: str, n_workers: int, max_slots: Optional[int] = None):
        self.benchmark = benchmark
        self.conns, self.procs = [], []
        for _ in range(n_workers):
            parent, child = socket.socketpair()
            proc = subprocess.Popen([sys.executable, WORKER_FILE, benchmark,
                                     str(TASK_SPLIT_SEED), str(child.fileno())],
                                    pass_fds=[child.fileno()])
            child.close()
            self.conns.append(Connection(parent.detach()))
            self.procs.append(proc)
        self.next_slot = 0
        self.free_slots: set = set()             # slots whose episode has ended
        # (task, seed) of each slot's current episode, and the slots reset to each pair
        # (several when one batch repeats it): a re-run reset finds its slots again.
        self.slots_of_reset: Dict[tuple, List[int]] = {}
        self.reset_of_slot: Dict[int, tuple] = {}
        self.reset_tick: Dict[int, int] = {}     # when each slot was last reset
        self.steps_taken: Dict[int, int] = {}    # steps of each slot's current episode
        self.tick = 0
        self.max_slots = max_slots or simulator_cap()

    def _call(self, kind: str, slots: np.ndarray, second: np.ndarray, third: np.ndarray
              ) -> Dict[int, tuple]:
        """Sends each worker its slots' share of the batch at once; returns, per worker, the
        batch positions it served and its reply."""
        owner = slots % len(self.procs)
        shares = {int(w): np.flatnonzero(owner == w) for w in np.unique(owner)}
        for w, ids in shares.items():
            self._check_alive(w)
            self.conns[w].send((kind, (slots[ids], second[ids], third[ids])))
        replies = {}
        for w, ids in shares.items():
            if not self.conns[w].poll(REPLY_TIMEOUT_S):
                self._check_alive(w)
                raise WorkerDied(f"Meta-World worker {w} (pid {self.procs[w].pid}) did not "
                                 f"answer within {REPLY_TIMEOUT_S:.0f} s")
            try:
                status, payload = self.conns[w].recv()
            except (EOFError, OSError):
                self._check_alive(w)
                raise WorkerDied(f"Meta-World worker {w} closed its pipe") from None
            if status == "error":
                raise RuntimeError(f"Meta-World worker {w}: {payload}")
            replies[w] = (ids, payload)
        return replies

    def _check_alive(self, w: int) -> None:
        proc = self.procs[w]
        if proc.poll() is not None:
            raise WorkerDied(f"Meta-World worker {w} (pid {proc.pid}) died with exit code "
                             f"{proc.returncode}; the simulators it held are lost")

    def reset(self, task_ids: np.ndarray, seeds: np.ndarray) -> tuple:
        """[B] task ids and seeds -> ([B] slots, [B, 39] observations). The B episodes get B
        different simulators; more than `max_slots` at once is an error, never a shared
        simulator (which would hand one episode's steps to another)."""
        if len(task_ids) > self.max_slots:
            raise PoolFull(f"Meta-World: {len(task_ids)} episodes reset at once, more than the "
                           f"{self.max_slots} simulators of the pool; run at most "
                           f"{self.max_slots} episodes at once")
        claimed: set = set()
        abandoned = None   # unfinished episodes of earlier batches, oldest first (on demand)
        slots = []
        for task_id, seed in zip(task_ids.tolist(), seeds.tolist()):
            key = (int(task_id), int(seed))
            # The same reset again (the compiler re-ran it): a simulator reset to this pair
            # that has not stepped since and that no other episode of this batch holds.
            slot = next((s for s in self.slots_of_reset.get(key, ())
                         if s not in claimed and self.steps_taken[s] == 0), None)
            if slot is None:
                if not self.free_slots and self.next_slot >= self.max_slots:
                    # Every simulator is taken: recycle the longest-running one of an earlier
                    # batch (an episode abandoned before its end; were it still running, its
                    # next step fails).
                    if abandoned is None:
                        abandoned = iter(sorted(set(self.reset_of_slot) - self.free_slots,
                                                key=self.reset_tick.get))
                    self.free_slots.add(next(s for s in abandoned if s not in claimed))
                if self.free_slots:
                    slot = self.free_slots.pop()
                    previous = self.reset_of_slot.pop(slot, None)
                    if previous is not None:
                        self.slots_of_reset[previous].remove(slot)
                        if not self.slots_of_reset[previous]:
                            del self.slots_of_reset[previous]
                else:
                    slot, self.next_slot = self.next_slot, self.next_slot + 1
                self.slots_of_reset.setdefault(key, []).append(slot)
                self.reset_of_slot[slot] = key
            claimed.add(slot)
            self.tick += 1
            self.reset_tick[slot], self.steps_taken[slot] = self.tick, 0
            slots.append(slot)
        slots = np.asarray(slots, np.int64)
        obs = np.zeros((len(slots), OBS_DIM), np.float32)
        for w, (ids, reply) in self._call("reset", slots, task_ids, seeds).items():
            obs[ids] = reply
        return slots.astype(np.int32), obs

    def step(self, slots: np.ndarray, t: np.ndarray, actions: np.ndarray) -> tuple:
        """[B] slots, [B] step counts, [B, 4] actions -> ([B, 39] obs, [B] rewards)."""
        obs = np.zeros((len(slots), OBS_DIM), np.float32)
        rewards = np.zeros(len(slots), np.float32)
        for w, (ids, (o, r)) in self._call("step", slots, t, actions).items():
            obs[ids], rewards[ids] = o, r
        for slot, step in zip(slots.tolist(), t.tolist()):
            self.steps_taken[slot] = max(self.steps_taken[slot], step + 1)
            if step + 1 == HORIZON:
                self.free_slots.add(slot)
        return obs, rewards

    def close(self) -> None:
        for conn, proc in zip(self.conns, self.procs):
            try:
                conn.send(None)
            except (OSError, BrokenPipeError):
                pass
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()


def worker_failure(err: BaseException) -> Optional[str]:
    """The one-line cause when `err` is a host-callback failure of the Meta-World pool (JAX
    wraps it in a JaxRuntimeError carrying the traceback text), else None."""
    for line in str(err).splitlines():
        for marker in ("WorkerDied: ", "PoolFull: ", "RuntimeError: Meta-World worker"):
            if marker in line:
                return line[line.index(marker):].replace("RuntimeError: ", "", 1)
    return None


_POOLS: Dict[str, WorkerPool] = {}


def pool_for(benchmark: str, n_workers: Optional[int] = None) -> WorkerPool:
    if benchmark not in _POOLS:
        n = n_workers or min(os.cpu_count() or 1, 16)
        _POOLS[benchmark] = WorkerPool(benchmark, n)
    return _POOLS[benchmark]


@atexit.register
def _close_pools() -> None:
    for pool in _POOLS.values():
        pool.close()
    _POOLS.clear()


def episode_seed(key: jax.Array) -> jax.Array:
    """The simulator seed of an episode: a 31-bit integer drawn from its reset key."""
    return jax.random.randint(key, (), 0, 2 ** 31 - 1)


class MetaWorldEnv(Env):
    benchmark: str
    obs_dim, act_dim, episode_len = OBS_DIM, ACT_DIM, HORIZON
    n_train_tasks, n_test_tasks = N_TRAIN, N_TEST
    action_high = 1.0

    @property
    def max_parallel_episodes(self) -> int:
        return self.pool.max_slots if self.benchmark in _POOLS else simulator_cap()

    def __init__(self, n_workers: Optional[int] = None):
        self.n_workers = n_workers

    @property
    def pool(self) -> WorkerPool:
        return pool_for(self.benchmark, self.n_workers)

    def sample_tasks(self, key, n):
        del key   # Meta-World's own sampler fixed them (module docstring)
        if check_task_count(n) > N_TRAIN + N_TEST:
            raise ValueError(f"{self.name} has {N_TRAIN + N_TEST} tasks; asked for {n}")
        return {"task_id": jnp.arange(n, dtype=jnp.int32)}

    def task_split(self, seed: int = TASK_SPLIT_SEED) -> TaskSplit:
        tasks = {"task_id": np.arange(N_TRAIN + N_TEST, dtype=np.int32)}
        return TaskSplit(tasks, np.arange(N_TRAIN), np.arange(N_TRAIN, N_TRAIN + N_TEST), seed)

    def _host_reset(self, task_ids, seeds):
        shape = np.shape(task_ids)
        slots, obs = self.pool.reset(np.asarray(task_ids).reshape(-1),
                                     np.asarray(seeds).reshape(-1))
        return slots.reshape(shape), obs.reshape(shape + (OBS_DIM,))

    def _host_step(self, slots, t, actions):
        shape = np.shape(slots)
        obs, rewards = self.pool.step(np.asarray(slots).reshape(-1), np.asarray(t).reshape(-1),
                                      np.asarray(actions, np.float32).reshape(-1, ACT_DIM))
        return obs.reshape(shape + (OBS_DIM,)), rewards.reshape(shape)

    def reset(self, key, task):
        self.check_task(task)
        seed = episode_seed(key)
        slot, obs = jax.pure_callback(
            self._host_reset, (jax.ShapeDtypeStruct((), jnp.int32),
                               jax.ShapeDtypeStruct((OBS_DIM,), jnp.float32)),
            task["task_id"], seed, vmap_method="broadcast_all")
        return State(obs=obs, reward=jnp.zeros(()), done=jnp.array(False),
                     t=jnp.zeros((), jnp.int32), physics={"slot": slot}, task=task)

    def step(self, state, action):
        self.check_action(action)
        action = jnp.clip(action, -self.action_high, self.action_high)
        obs, reward = jax.pure_callback(
            self._host_step, (jax.ShapeDtypeStruct((OBS_DIM,), jnp.float32),
                              jax.ShapeDtypeStruct((), jnp.float32)),
            state.physics["slot"], state.t, action, vmap_method="broadcast_all")
        t = state.t + 1
        return State(obs=obs, reward=reward, done=t >= HORIZON, t=t, physics=state.physics,
                     task=state.task)

    def trace(self, observations, task):
        del task   # the goal is hidden (module docstring)
        return {"hand x-y": np.asarray(observations)[:, :2]}   # obs[0:3] is the hand's xyz


class Reach(MetaWorldEnv):
    name, benchmark = "reach", "reach-v3"


class Sweep(MetaWorldEnv):
    name, benchmark = "sweep", "sweep-v3"


class DoorLock(MetaWorldEnv):
    name, benchmark = "door_lock", "door-lock-v3"
