import jax
import jax.numpy as jnp
import numpy as np

from metadt_jax.algos.meta_dt.prompt import (error_sums_to_episode_end,
                                             select_complementary_prompt, select_prompt_start,
                                             window_error_sums)


def test_window_sums_by_hand():
    e = jnp.array([1.0, 0.0, 3.0, 2.0, 0.5])
    np.testing.assert_allclose(window_error_sums(e, 2), [1.0, 3.0, 5.0, 2.5])
    np.testing.assert_allclose(window_error_sums(e, 3), [4.0, 5.0, 5.5])
    np.testing.assert_allclose(window_error_sums(e, 1), e)


def test_error_sums_to_episode_end_by_hand():
    """The original's test-time score of the window starting at j: errors j..T-1."""
    e = jnp.array([1.0, 0.0, 3.0, 2.0, 0.5])
    np.testing.assert_allclose(error_sums_to_episode_end(e, 2), [6.5, 5.5, 5.5, 2.5])
    np.testing.assert_allclose(error_sums_to_episode_end(e, 5), [6.5])


def test_complementary_window_is_argmax():
    # The largest k=3 window error is at steps 4..6 (0.1 + 9 + 0.2), not at the single
    # largest step alone neighbourhood 1..3 (4 + 0 + 0).
    e = jnp.array([0.0, 4.0, 0.0, 0.0, 0.1, 9.0, 0.2, 0.0])
    sums = window_error_sums(e, 3)
    assert int(select_complementary_prompt(sums)) == 4
    assert int(select_prompt_start(sums, jax.random.key(0), "argmax", 0)) == 4


def test_random_selection_is_not_the_argmax():
    sums = window_error_sums(jnp.array([0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 0.0]), 2)
    starts = jax.vmap(lambda k: select_prompt_start(sums, k, "random", 0))(
        jax.random.split(jax.random.key(0), 200))
    assert len(set(np.asarray(starts).tolist())) > 3
    assert np.mean(np.asarray(starts) == int(select_complementary_prompt(sums))) < 0.5


def test_proportional_selection_follows_error():
    sums = jnp.array([1.0, 0.0, 3.0])
    starts = np.asarray(jax.vmap(lambda k: select_prompt_start(sums, k, "proportional", 0))(
        jax.random.split(jax.random.key(1), 4000)))
    assert (starts == 1).sum() == 0
    np.testing.assert_allclose((starts == 2).mean(), 0.75, atol=0.03)


def test_windows_before_min_start_are_never_chosen():
    # The largest window (start 0, the episode's start-up) is excluded from step 2 on: argmax
    # takes the largest of the rest (start 4), proportional and random draw from starts 2..6
    # only, proportional in proportion to those windows' errors.
    sums = jnp.array([9.0, 8.0, 1.0, 0.0, 3.0, 1.0, 0.5])
    key = jax.random.key(0)
    assert int(select_prompt_start(sums, key, "argmax", 0)) == 0
    assert int(select_prompt_start(sums, key, "argmax", 2)) == 4
    keys = jax.random.split(jax.random.key(2), 4000)
    prop = np.asarray(jax.vmap(lambda k: select_prompt_start(sums, k, "proportional", 2))(keys))
    assert prop.min() >= 2 and (prop == 3).sum() == 0
    np.testing.assert_allclose((prop == 4).mean(), 3.0 / 5.5, atol=0.03)
    rand = np.asarray(jax.vmap(lambda k: select_prompt_start(sums, k, "random", 2))(keys))
    assert set(rand.tolist()) == {2, 3, 4, 5, 6}
