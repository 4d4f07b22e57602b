import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from metadt_jax.configs import MetaDTConfig
from metadt_jax.models.transformer import (Dropout, MetaDecisionTransformer, Segment,
                                           attention_mask, interleave)
from metadt_jax.algos.meta_dt.inputs import dummy_inputs
from metadt_jax.algos.meta_dt.train_transformer import masked_action_mse

OBS, ACT, LATENT, T = 3, 2, 4, 20
TINY = MetaDTConfig(seq_len=4, prompt_len=2, n_layers=2, d_model=16, mlp_dim=32, dropout=0.0)


def _inputs(key, cfg):
    ks = jax.random.split(key, 8)
    K, k = cfg.seq_len, cfg.prompt_len
    main = Segment(jax.random.normal(ks[0], (K,)), jax.random.normal(ks[1], (K, OBS)),
                   jax.random.normal(ks[2], (K, ACT)), jnp.arange(K) + 3, jnp.ones(K),
                   jax.random.normal(ks[3], (K, LATENT)))
    prompt = Segment(jax.random.normal(ks[4], (k,)), jax.random.normal(ks[5], (k, OBS)),
                     jax.random.normal(ks[6], (k, ACT)), jnp.arange(k) + 7, jnp.ones(k))
    return main, prompt


def _model(cfg):
    model = MetaDecisionTransformer(cfg, ACT, T)
    main, prompt = dummy_inputs(cfg, OBS, ACT, LATENT)
    params = model.init(jax.random.key(0), main, prompt if cfg.use_prompt else None)
    return model, params


def test_interleave_order():
    z, r, s, a = (jnp.full((3, 1), v) + jnp.arange(3)[:, None] * 10 for v in (1, 2, 3, 4))
    out = interleave(z, r, s, a)[:, 0]
    np.testing.assert_array_equal(out, [1, 2, 3, 4, 11, 12, 13, 14, 21, 22, 23, 24])


def test_dropout_mask_by_hand(monkeypatch):
    """On the last axis, element i takes the low 16 bits of word i // 2 for even i and the high
    16 bits for odd i; it is dropped when they are below t = round(0.1 * 2^16) = 6554. The
    words are drawn per row, [rows, ceil(n / 2)]."""
    lo = np.array([[0, 6554, 65535], [6554, 1, 2]], np.uint32)
    hi = np.array([[6553, 7, 0], [65535, 6554, 9]], np.uint32)
    shapes = []

    def bits(key, shape, dtype):
        shapes.append(shape)
        return jnp.asarray((hi << 16) | lo, dtype)
    monkeypatch.setattr(jax.random, "bits", bits)
    x = jnp.arange(1.0, 11.0).reshape(2, 5)          # an odd last axis: word 2's high half unused
    out = Dropout(0.1).apply({}, x, False, rngs={"dropout": jax.random.key(0)})
    assert shapes == [(2, 3)]
    s = 2 ** 16 / (2 ** 16 - 6554)
    np.testing.assert_allclose(out, [[0, 0, 3 * s, 0, 5 * s], [6 * s, 7 * s, 0, 9 * s, 0]],
                               rtol=1e-6)


def test_dropout_rate_scale_and_keys():
    x = jnp.arange(1.0, 1 + 7 * 3001).reshape(7, 3001)         # an odd number of elements
    drop = lambda key, rate=0.1, deterministic=False: Dropout(rate).apply(
        {}, x, deterministic, rngs={"dropout": key})
    out = np.asarray(drop(jax.random.key(3)))
    kept = out != 0
    # Kept elements are x / keep probability exactly; the drop rate is 6554 / 2^16.
    np.testing.assert_allclose(out[kept], np.asarray(x)[kept] * 2 ** 16 / (2 ** 16 - 6554),
                               rtol=1e-6)
    p = 6554 / 2 ** 16
    assert abs((1 - kept.mean()) - p) < 5 * np.sqrt(p * (1 - p) / x.size)
    np.testing.assert_array_equal(out, drop(jax.random.key(3)))          # same key, same mask
    assert (kept != (np.asarray(drop(jax.random.key(4))) != 0)).mean() > 0.1
    np.testing.assert_array_equal(drop(jax.random.key(3), deterministic=True), x)
    np.testing.assert_array_equal(drop(jax.random.key(3), rate=0.0), x)


def test_attention_mask_by_hand():
    m = attention_mask(jnp.array([0.0, 1.0, 1.0]))
    np.testing.assert_array_equal(m, [[False, False, False], [False, True, False],
                                      [False, True, True]])


def test_token_count_3k_plus_4K():
    cfg = TINY
    model, params = _model(cfg)
    main, prompt = _inputs(jax.random.key(1), cfg)
    _, state = model.apply(params, main, prompt, capture_intermediates=True,
                           mutable=["intermediates"])
    ln = state["intermediates"]["ln_embed"]["__call__"][0]
    assert ln.shape == (3 * cfg.prompt_len + 4 * cfg.seq_len, cfg.d_model)
    fused = dataclasses.replace(cfg, z_layout="fused")
    model_f, params_f = _model(fused)
    _, state = model_f.apply(params_f, main, prompt, capture_intermediates=True,
                             mutable=["intermediates"])
    assert state["intermediates"]["ln_embed"]["__call__"][0].shape == (
        3 * cfg.prompt_len + 3 * cfg.seq_len, cfg.d_model)


@pytest.mark.parametrize("layout", ["token", "fused"])
def test_causal_prediction_cannot_see_later_tokens(layout):
    cfg = dataclasses.replace(TINY, z_layout=layout)
    model, params = _model(cfg)
    main, prompt = _inputs(jax.random.key(2), cfg)
    out = model.apply(params, main, prompt)
    # Change everything from step 2 on, and the action of step 1 (its token follows the state
    # token that predicts it): predictions at steps 0 and 1 must not move.
    changed = main._replace(obs=main.obs.at[2:].add(5.0), rtg=main.rtg.at[2:].add(5.0),
                            actions=main.actions.at[1:].add(5.0), z=main.z.at[2:].add(5.0))
    out2 = model.apply(params, changed, prompt)
    np.testing.assert_allclose(out[:2], out2[:2], atol=1e-6)
    assert not np.allclose(out[2:], out2[2:])


def test_prompt_off_is_the_prompt_free_model():
    model, params = _model(TINY)
    main, prompt = _inputs(jax.random.key(3), TINY)
    other = jax.tree.map(lambda x: x + 3.0 if x.dtype == jnp.float32 else x, prompt)
    off1 = model.apply(params, main, prompt, 0.0)
    off2 = model.apply(params, main, other, 0.0)
    np.testing.assert_allclose(off1, off2, atol=1e-6)
    on1, on2 = model.apply(params, main, prompt, 1.0), model.apply(params, main, other, 1.0)
    assert not np.allclose(on1, on2)


def test_without_context_z_is_ignored():
    cfg = dataclasses.replace(TINY, use_context=False, use_prompt=False)
    model, params = _model(cfg)
    assert "embed_z" not in params["params"] and "prompt_embed_rtg" not in params["params"]
    main, _ = _inputs(jax.random.key(4), cfg)
    a = model.apply(params, main)
    b = model.apply(params, main._replace(z=main.z + 10.0))
    np.testing.assert_array_equal(a, b)


def test_padding_gives_finite_outputs_and_masked_loss():
    model, params = _model(TINY)
    main, prompt = _inputs(jax.random.key(5), TINY)
    padded = main._replace(mask=jnp.array([0.0, 0.0, 1.0, 1.0]))
    out = model.apply(params, padded, prompt, 0.0)
    assert np.isfinite(np.asarray(out)).all()
    target = jnp.zeros((1, 4, ACT))
    pred = jnp.ones((1, 4, ACT)).at[0, :2].set(100.0)       # padded steps carry huge errors
    np.testing.assert_allclose(masked_action_mse(pred, target, padded.mask[None]), 1.0)



def _reference_forward(params, cfg, main, prompt, prompt_on):
    """Every block at every token, written out in numpy (token layout, float32, one head or
    more): the model's last block computes only the state tokens' rows and must match this."""
    p = jax.tree.map(np.asarray, params["params"])
    dense = lambda q, x: np.asarray(x) @ q["kernel"] + q["bias"]

    def layer_norm(q, x):
        mu = x.mean(-1, keepdims=True)
        var = np.square(x - mu).mean(-1, keepdims=True)
        return (x - mu) / np.sqrt(var + 1e-6) * q["scale"] + q["bias"]

    time = p["embed_timestep"]["embedding"][np.asarray(main.timesteps)]
    ptime = p["prompt_embed_timestep"]["embedding"][np.asarray(prompt.timesteps)]
    main_streams = [dense(p["embed_z"], main.z), dense(p["embed_rtg"], main.rtg[:, None]),
                    dense(p["embed_obs"], main.obs), dense(p["embed_action"], main.actions)]
    prompt_streams = [dense(p["prompt_embed_rtg"], prompt.rtg[:, None]),
                      dense(p["prompt_embed_obs"], prompt.obs),
                      dense(p["prompt_embed_action"], prompt.actions)]
    step_major = lambda streams: np.stack(streams, 1).reshape(-1, cfg.d_model)
    x = np.concatenate([step_major([s + ptime for s in prompt_streams]),
                        step_major([s + time for s in main_streams])])
    key_mask = np.concatenate([np.repeat(np.asarray(prompt.mask) * prompt_on, 3),
                               np.repeat(np.asarray(main.mask), 4)])
    n, d, heads = x.shape[0], cfg.d_model, cfg.n_heads
    visible = np.tril(np.ones((n, n), bool)) & (key_mask[None] > 0)
    x = layer_norm(p["ln_embed"], x)
    for i in range(cfg.n_layers):
        blk = p[f"block_{i}"]
        qkv = dense(blk["attn"]["qkv"], layer_norm(blk["ln_attn"], x))
        q, k, v = (t.reshape(n, heads, d // heads) for t in np.split(qkv, 3, -1))
        logits = np.where(visible[None], np.einsum("qhd,khd->hqk", q, k) / np.sqrt(d // heads),
                          -1e9)
        w = np.exp(logits - logits.max(-1, keepdims=True))
        w = w / w.sum(-1, keepdims=True)
        x = x + dense(blk["attn"]["proj"], np.einsum("hqk,khd->qhd", w, v).reshape(n, d))
        h = np.maximum(dense(blk["mlp_in"], layer_norm(blk["ln_mlp"], x)), 0.0)
        x = x + dense(blk["mlp_out"], h)
    states = layer_norm(p["ln_final"], x)[3 * cfg.prompt_len:].reshape(cfg.seq_len, 4, d)[:, 2]
    return np.tanh(dense(p["action_head"], states))


@pytest.mark.parametrize("heads", [1, 2])
def test_outputs_match_every_block_at_every_token(heads):
    cfg = dataclasses.replace(TINY, n_layers=3, n_heads=heads)
    model, params = _model(cfg)
    main, prompt = _inputs(jax.random.key(6), cfg)
    main = main._replace(mask=jnp.array([0.0, 1.0, 1.0, 1.0]))      # a padded first step
    for prompt_on in (1.0, 0.0):
        np.testing.assert_allclose(model.apply(params, main, prompt, prompt_on),
                                   _reference_forward(params, cfg, main, prompt, prompt_on),
                                   atol=2e-5)
