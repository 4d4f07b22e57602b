import jax.numpy as jnp
import numpy as np

from metadt_jax.data.sampling import (context_window, gather_window, return_to_go,
                                      state_normalizer, target_return, top_return_episodes,
                                      window_indices)


def test_return_to_go_by_hand():
    r = jnp.array([1.0, 2.0, 3.0, -1.0])
    np.testing.assert_allclose(return_to_go(r), [5.0, 4.0, 2.0, -1.0])
    batched = jnp.stack([r, 2 * r])
    np.testing.assert_allclose(return_to_go(batched)[1], [10.0, 8.0, 4.0, -2.0])


def _episode(T=6):
    obs = jnp.arange(T, dtype=jnp.float32)[:, None] * jnp.array([1.0, 10.0])     # s_t
    act = jnp.arange(T, dtype=jnp.float32)[:, None] + 100.0
    rew = -jnp.arange(T, dtype=jnp.float32) - 1.0
    nxt = obs + 1.0
    return obs, act, rew, nxt


def test_context_window_zero_padded_at_episode_start():
    obs, act, rew, nxt = _episode()
    ctx = context_window(obs, act, rew, nxt, 0, 4)          # nothing before t=0
    assert all(float(jnp.abs(x).sum()) == 0 for x in ctx)
    ctx = context_window(obs, act, rew, nxt, 2, 4)          # steps -2, -1 padded; 0, 1 real
    np.testing.assert_allclose(ctx.rewards, [0, 0, -1, -2])
    np.testing.assert_allclose(ctx.obs[:, 1], [0, 0, 0, 10])
    np.testing.assert_allclose(ctx.actions[:, 0], [0, 0, 100, 101])
    np.testing.assert_allclose(ctx.next_obs[-1], nxt[1])   # s_t closes mu_t (paper Eq. 2)
    ctx = context_window(obs, act, rew, nxt, 5, 4)          # steps 1..4
    np.testing.assert_allclose(ctx.rewards, [-2, -3, -4, -5])


def test_context_window_reads_only_the_past():
    obs, act, rew, nxt = _episode()
    a = context_window(obs, act, rew, nxt, 3, 4)
    b = context_window(obs.at[3:].set(99.0), act.at[3:].set(99.0), rew.at[3:].set(99.0),
                       nxt.at[3:].set(99.0), 3, 4)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_window_left_padding():
    w = window_indices(1, 4)
    np.testing.assert_array_equal(w.mask, [0, 0, 1, 1])
    np.testing.assert_array_equal(w.index, [0, 0, 0, 1])
    x = jnp.arange(5.0) + 1
    np.testing.assert_allclose(gather_window(x, w), [0, 0, 1, 2])
    w = window_indices(4, 3)
    np.testing.assert_array_equal(w.mask, [1, 1, 1])
    np.testing.assert_allclose(gather_window(x, w), [3, 4, 5])


def test_statistics_use_training_tasks_only():
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=(6, 4, 5)).astype(np.float32)
    obs = rng.normal(size=(6, 4, 5, 2)).astype(np.float32)
    train = np.arange(4)
    # Poison the held-out tasks: nothing computed from the training view may change.
    poisoned_r, poisoned_o = rewards.copy(), obs.copy()
    poisoned_r[4:] = 1e6
    poisoned_o[4:] = -1e6
    assert target_return(rewards[train], "train_task_best_mean") == \
        target_return(poisoned_r[train], "train_task_best_mean")
    expected = rewards[train].sum(-1).max(1).mean()
    np.testing.assert_allclose(target_return(rewards[train], "train_task_best_mean"), expected,
                               rtol=1e-6)
    np.testing.assert_allclose(target_return(rewards[train], "train_task_best_max"),
                               rewards[train].sum(-1).max(), rtol=1e-6)
    n1, n2 = state_normalizer(obs[train]), state_normalizer(poisoned_o[train])
    np.testing.assert_array_equal(n1.mean, n2.mean)
    np.testing.assert_allclose(n1.mean, obs[train].reshape(-1, 2).mean(0), rtol=1e-5)


def test_top_return_episodes():
    rewards = jnp.array([[[1.0, 1.0], [5.0, 0.0], [0.0, 0.0]]])   # returns 2, 5, 0
    np.testing.assert_array_equal(top_return_episodes(rewards, 2), [[1, 0]])
