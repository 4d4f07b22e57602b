"""Flat parameter vector (metadt_jax/core/flat.py): layout, round trip, and the same AdamW
steps as on the pytree."""
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from metadt_jax.configs import MetaDTConfig
from metadt_jax.core.flat import FlatTrainState, flat_layout
from metadt_jax.algos.meta_dt.train_transformer import make_optimizer


def _tree():
    return {"b": jnp.arange(3.0), "a": {"k": jnp.arange(6.0).reshape(2, 3) + 10,
                                        "s": jnp.full((), 7.0)}}


def test_layout_order_and_round_trip():
    tree = _tree()
    layout = flat_layout(tree)
    flat = layout.ravel(tree)
    # jax.tree.leaves order (sorted dict keys): a.k (6), a.s (1), b (3).
    np.testing.assert_array_equal(flat, [10, 11, 12, 13, 14, 15, 7, 0, 1, 2])
    assert layout.shapes == ((2, 3), (), (3,))
    back = layout.unravel(flat)
    assert jax.tree.structure(back) == jax.tree.structure(tree)
    for x, y in zip(jax.tree.leaves(back), jax.tree.leaves(tree)):
        np.testing.assert_array_equal(x, y)
    # Stacked vectors (seeds) unravel to stacked leaves.
    stacked = layout.unravel(jnp.stack([flat, 2 * flat]))
    np.testing.assert_array_equal(stacked["a"]["k"][1], 2 * tree["a"]["k"])
    assert stacked["b"].shape == (2, 3)
    # A layout built from shapes alone equals one from arrays (it is a static jit argument).
    assert flat_layout(jax.eval_shape(lambda: tree)) == layout


def test_gradient_of_unravel_is_the_flat_gradient():
    tree = _tree()
    layout = flat_layout(tree)
    loss = lambda t: jnp.sum(t["a"]["k"] ** 2) + 3 * t["a"]["s"] + jnp.sum(t["b"])
    g_tree = layout.ravel(jax.grad(loss)(tree))
    g_flat = jax.grad(lambda f: loss(layout.unravel(f)))(layout.ravel(tree))
    np.testing.assert_array_equal(g_flat, g_tree)
    np.testing.assert_array_equal(g_flat, [20, 22, 24, 26, 28, 30, 3, 1, 1, 1])


def test_flat_adamw_steps_match_the_pytree_optimizer():
    """Meta-DT's optimizer (clip by global norm, warm-up AdamW) for 5 steps on a pytree and on
    its flat vector (FlatTrainState.apply_gradients): the same parameters up to float error."""
    cfg = MetaDTConfig(lr=1e-2, warmup_steps=3, grad_clip=0.5, weight_decay=1e-2)
    tx = make_optimizer(cfg)
    tree = _tree()
    layout = flat_layout(tree)
    loss = lambda t: jnp.sum(jnp.sin(t["a"]["k"])) + t["a"]["s"] ** 2 + jnp.sum(t["b"] ** 3)

    p_tree, s_tree = tree, tx.init(tree)
    state = FlatTrainState.create(tree, tx, jax.random.key(0))
    for _ in range(5):
        u, s_tree = tx.update(jax.grad(loss)(p_tree), s_tree, p_tree)
        p_tree = optax.apply_updates(p_tree, u)
        grads = jax.grad(lambda f: loss(layout.unravel(f)))(state.flat_params)
        state = state.apply_gradients(tx, grads, state.key)
    p_flat = state.flat_params
    assert int(state.step) == 5
    np.testing.assert_allclose(p_flat, layout.ravel(p_tree), rtol=1e-6, atol=1e-6)
    assert np.abs(p_flat - layout.ravel(tree)).max() > 1e-3   # the steps did move them


def test_mixed_dtypes_are_refused():
    with pytest.raises(ValueError, match="one dtype"):
        flat_layout({"a": jnp.zeros(2), "b": jnp.zeros(2, jnp.int32)})
