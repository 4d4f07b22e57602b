import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from metadt_jax.configs import WorldModelConfig
from metadt_jax.data.sampling import all_contexts
from metadt_jax.models.world_model import Prediction, prediction_error
from metadt_jax.algos.meta_dt.train_world_model import make_world_model_train

CFG = WorldModelConfig(gru_hidden=16, decoder_hidden=32, batch_size=64, steps=200,
                       valid_every=100, lr=3e-3)


def _data(n_tasks=4, n_episodes=5, T=10, seed=0):
    """Tiny reward-varying tasks: r = -|s' - g_task|."""
    rng = np.random.default_rng(seed)
    goals = rng.uniform(-1, 1, size=(n_tasks, 1, 1, 2))
    act = rng.uniform(-0.1, 0.1, size=(n_tasks, n_episodes, T, 2))
    nxt = np.cumsum(act, 2)
    obs = nxt - act
    rew = -np.linalg.norm(nxt - goals, axis=-1)
    return {k: jnp.asarray(v, jnp.float32) for k, v in
            dict(observations=obs, actions=act, rewards=rew, next_observations=nxt).items()}


def test_prediction_error_by_hand():
    pred = Prediction(jnp.array([1.0]), jnp.array([[1.0, 2.0]]), jnp.array(1.0),
                      jnp.array([1.0, 1.0]))
    err = prediction_error(CFG, pred, jnp.array([3.0]), jnp.array([[0.0, 0.0]]))
    np.testing.assert_allclose(err, [4.0 + 1.0 + 4.0])
    only_r = prediction_error(dataclasses.replace(CFG, decoders="reward"), pred, jnp.array([3.0]),
                              jnp.array([[0.0, 0.0]]))
    np.testing.assert_allclose(only_r, [4.0])
    # In standard units: reward std 2, state stds (1, 4): (2/2)^2 + (1/1)^2 + (2/4)^2.
    scaled = pred._replace(reward_scale=jnp.array(2.0), obs_scale=jnp.array([1.0, 4.0]))
    np.testing.assert_allclose(prediction_error(CFG, scaled, jnp.array([3.0]),
                                                jnp.array([[0.0, 0.0]])), [1.0 + 1.0 + 0.25])


def test_normalizer_uses_given_statistics_and_keeps_padding_zero():
    data = _data()
    trainer = make_world_model_train(CFG, 2)
    params = trainer.init(jax.random.key(0), data).params
    stats = params["normalizer"]
    np.testing.assert_allclose(stats["obs_mean"], data["observations"].reshape(-1, 2).mean(0),
                               rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(stats["reward_std"], data["rewards"].std(), rtol=1e-4)
    # A context that is all padding encodes the same whatever the statistics; a real one not.
    wm = trainer.model
    ctx = all_contexts(data["observations"][0, 0], data["actions"][0, 0],
                       data["rewards"][0, 0], data["next_observations"][0, 0], 4)
    identity = {**params, "normalizer": {"obs_mean": jnp.zeros(2), "obs_std": jnp.ones(2),
                                         "reward_mean": jnp.zeros(()),
                                         "reward_std": jnp.ones(())}}
    z_norm = wm.apply(params, ctx, method=wm.encode)
    z_id = wm.apply(identity, ctx, method=wm.encode)
    np.testing.assert_allclose(z_norm[0], z_id[0], rtol=1e-6)    # t = 0: no history
    assert not np.allclose(z_norm[3], z_id[3])


def test_training_lowers_loss_and_scan_matches_loop():
    data = _data()
    trainer = make_world_model_train(CFG, 2)
    state = trainer.init(jax.random.key(0), data)
    indices = trainer.valid_indices(data)
    before = float(trainer.valid_loss(state.params, data, indices))
    run = jax.jit(trainer.run, static_argnums=2)
    trained, _ = run(state, data, 200)
    assert float(trainer.valid_loss(trained.params, data, indices)) < before
    # The normaliser's statistics share the flat parameter vector but are never trained.
    for x, y in zip(jax.tree.leaves(trained.params["normalizer"]),
                    jax.tree.leaves(state.params["normalizer"])):
        np.testing.assert_array_equal(x, y)
    # One scan of 4 steps equals 4 scans of 1 step (the same pure step, the same keys).
    a, _ = run(state, data, 4)
    b = state
    for _ in range(4):
        b, _ = run(b, data, 1)
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)


def test_validation_uses_held_out_episodes_of_given_tasks_only():
    data = _data(n_episodes=10)
    trainer = make_world_model_train(CFG, 2)
    tasks, episodes, steps = (np.asarray(x) for x in trainer.valid_indices(data))
    assert tasks.max() < 4 and episodes.min() == 9       # last 10% of the episodes
    assert steps.max() < 10


def test_encoder_sees_only_zero_context_at_episode_start():
    """z_0 comes from an all-padding context, so it is the same for every episode of every
    task; z_1 sees one real transition, so it differs between tasks."""
    from metadt_jax.models.world_model import ContextEncoder
    data = _data()
    contexts = [all_contexts(*(data[k][task, 0] for k in ("observations", "actions", "rewards",
                                                           "next_observations")), 4)
                for task in (0, 1)]
    encoder = ContextEncoder(CFG)
    params = encoder.init(jax.random.key(0), contexts[0])
    z = [encoder.apply(params, ctx) for ctx in contexts]               # [T, latent] each
    zero = jax.tree.map(lambda x: jnp.zeros_like(x[:1]), contexts[0])
    np.testing.assert_array_equal(z[0][0], z[1][0])
    np.testing.assert_allclose(z[0][:1], encoder.apply(params, zero), rtol=1e-6)
    assert np.abs(np.asarray(z[0][1] - z[1][1])).max() > 1e-4


def test_context_encoder_is_the_gru_loop_without_a_device_loop():
    """E_psi: the GRU over the h context tokens, oldest first, z from its last state; unrolled,
    so the program holds no while loop (each loop iteration is a host round trip on a GPU)."""
    import flax.linen as nn
    from metadt_jax.models.world_model import ContextEncoder
    data = _data()
    ctx = all_contexts(data["observations"][0, 0], data["actions"][0, 0],
                       data["rewards"][0, 0], data["next_observations"][0, 0], 4)   # [T, h, ..]
    encoder = ContextEncoder(CFG)
    params = encoder.init(jax.random.key(0), ctx)
    p = params["params"]
    dense = lambda name, x: x @ p[name]["kernel"] + p[name]["bias"]
    tokens = jnp.concatenate([nn.relu(dense("embed_obs", ctx.obs)),
                              nn.relu(dense("embed_action", ctx.actions)),
                              nn.relu(dense("embed_reward", ctx.rewards[..., None])),
                              nn.relu(dense("embed_next_obs", ctx.next_obs))], -1)
    cell = nn.GRUCell(CFG.gru_hidden)
    hidden = jnp.zeros((tokens.shape[0], CFG.gru_hidden))
    for i in range(tokens.shape[1]):
        hidden, _ = cell.apply({"params": p["gru"]}, hidden, tokens[:, i])
    np.testing.assert_allclose(encoder.apply(params, ctx), dense("to_latent", hidden),
                               rtol=1e-5, atol=1e-6)
    assert "while" not in jax.jit(encoder.apply).lower(params, ctx).as_text()
