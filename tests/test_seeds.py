"""seeds.side_by_side: S seeds stepped as S subgraphs of one scan give what each seed trained
alone gives (the vmapped program is the reference), with or without per-seed data; and
seed_program's choice per backend."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from metadt_jax.core.seeds import seed_program, seed_program_name, side_by_side


def _sgd_run(state, data, n):
    """One seed's toy trainer: n SGD steps of least squares on a random minibatch per step."""
    def step(carry, _):
        w, key = carry
        key, k = jax.random.split(key)
        idx = jax.random.randint(k, (4,), 0, data["x"].shape[0])
        x, y = data["x"][idx], data["y"][idx]
        loss, g = jax.value_and_grad(lambda w: jnp.mean((x @ w - y) ** 2))(w)
        return (w - 0.1 * g, key), loss
    (w, key), losses = jax.lax.scan(step, state, None, n)
    return (w, key), losses.mean()


@pytest.mark.parametrize("data_per_seed", [False, True])
def test_side_by_side_equals_vmapped_seeds(data_per_seed):
    r = np.random.default_rng(0)
    n_seeds = 3
    lead = (n_seeds,) if data_per_seed else ()
    data = {"x": jnp.asarray(r.normal(size=lead + (16, 5)), jnp.float32),
            "y": jnp.asarray(r.normal(size=lead + (16,)), jnp.float32)}
    state = (jnp.asarray(r.normal(size=(n_seeds, 5)), jnp.float32),
             jax.random.split(jax.random.key(0), n_seeds))
    reference = jax.jit(jax.vmap(_sgd_run, in_axes=(0, 0 if data_per_seed else None, None)),
                        static_argnums=2)(state, data, 7)
    got = jax.jit(side_by_side(_sgd_run, data_per_seed), static_argnums=2)(state, data, 7)
    np.testing.assert_allclose(got[0][0], reference[0][0], rtol=1e-6)
    np.testing.assert_array_equal(jax.random.key_data(got[0][1]),
                                  jax.random.key_data(reference[0][1]))
    assert got[1].shape == (n_seeds,)
    np.testing.assert_allclose(got[1], reference[1], rtol=1e-6)
    # Seed 1 alone, in a program of its own.
    alone = jax.jit(_sgd_run, static_argnums=2)(
        jax.tree.map(lambda x: x[1], state),
        jax.tree.map(lambda x: x[1], data) if data_per_seed else data, 7)
    np.testing.assert_allclose(got[0][0][1], alone[0][0], rtol=1e-6)
    np.testing.assert_allclose(got[1][1], alone[1], rtol=1e-6)


def test_seed_program_is_side_by_side_on_cpu_and_vmapped_elsewhere():
    assert seed_program_name("cpu") == "side_by_side"
    assert seed_program_name("gpu") == seed_program_name("tpu") == "vmap"
    assert seed_program_name() == "side_by_side"       # the suite runs on CPU
    r = np.random.default_rng(1)
    data = {"x": jnp.asarray(r.normal(size=(16, 5)), jnp.float32),
            "y": jnp.asarray(r.normal(size=(16,)), jnp.float32)}
    state = (jnp.zeros((2, 5)), jax.random.split(jax.random.key(1), 2))
    on_cpu, on_gpu = (jax.jit(seed_program(_sgd_run, False, backend), static_argnums=2)(
        state, data, 5) for backend in ("cpu", "gpu"))
    np.testing.assert_allclose(on_cpu[0][0], on_gpu[0][0], rtol=1e-6)
    np.testing.assert_allclose(on_cpu[1], on_gpu[1], rtol=1e-6)
