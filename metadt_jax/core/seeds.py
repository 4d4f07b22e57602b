"""Several seeds' training in one compiled program: vmapped, or each seed its own subgraph.

`jax.vmap` over seeds turns every matmul of a trainer step into a batched matmul over the seed
axis and adds the transposes that lay the seed axis out for it. `side_by_side` instead steps
every seed once per iteration of one `lax.scan`, as S independent copies of the one-seed step
in the same loop body: each copy is the one-seed program, and independent copies can run at
the same time (a CPU's thread pool; on a GPU the concurrent schedule overlapped them too
little to beat vmap's batched matmuls). The state keeps its leading seed axis outside the
program, so checkpoints and resumes are those of the vmapped program, and every seed's numbers
are those of that seed trained alone, up to float error.

`seed_program` picks one per backend, the faster where measured: side by side on CPU, vmapped
on accelerators (`experiments.bench --what train --seeds S` times both).
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


def take_seed(tree, s: int):
    return jax.tree.map(lambda x: x[s], tree)


def stack_seeds(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def side_by_side(run: Callable, data_per_seed: bool) -> Callable:
    """run(state, data, n) -> (state, mean loss) of one seed (n steps in a lax.scan) ->
    run_all(state [S, ...], data ([S, ...] if data_per_seed), n) -> (state [S, ...],
    mean loss [S])."""
    def run_all(state, data, n: int):
        n_seeds = jax.tree.leaves(state)[0].shape[0]
        states = tuple(take_seed(state, s) for s in range(n_seeds))
        datas = (tuple(take_seed(data, s) for s in range(n_seeds)) if data_per_seed
                 else (data,) * n_seeds)

        def every_seed_one_step(states, _):
            stepped = [run(st, d, 1) for st, d in zip(states, datas)]
            return tuple(st for st, _ in stepped), jnp.stack([loss for _, loss in stepped])

        states, losses = jax.lax.scan(every_seed_one_step, states, None, n)   # losses [n, S]
        return stack_seeds(states), losses.mean(0)

    return run_all


def vmapped(run: Callable, data_per_seed: bool) -> Callable:
    """The same contract as `side_by_side`, through `jax.vmap` over the seed axis."""
    return jax.vmap(run, in_axes=(0, 0 if data_per_seed else None, None))


SEED_PROGRAMS = {"side_by_side": side_by_side, "vmap": vmapped}


def seed_program_name(backend: str | None = None) -> str:
    """The program the pipeline runs seeds with on `backend` (default: JAX's default one): the
    faster of the two where measured, side by side on CPU and vmapped on GPU
    (docs/performance.md)."""
    return "side_by_side" if (backend or jax.default_backend()) == "cpu" else "vmap"


def seed_program(run: Callable, data_per_seed: bool, backend: str | None = None) -> Callable:
    return SEED_PROGRAMS[seed_program_name(backend)](run, data_per_seed)
