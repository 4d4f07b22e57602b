"""The Meta-DT causal transformer (paper Sec. 4.3, App. D) and its variants by config.

Token layout of one sample, in order (paper): prompt (R̂*, s*, a*) x k, then (z, R̂, s, a) x K:
3k + 4K tokens under one causal mask. `z_layout="fused"` is the original code's layout, with z
concatenated into the state token: 3k + 3K tokens. Without context (`use_context=False`) the
main part is (R̂, s, a) x K as in DT. The prompt has its own embeddings; every token of a step
gets that step's timestep embedding (no position embedding, so masking the prompt out is the
same as removing it). Actions are read from the state tokens of the main part, which are the
only queries of the last block.
"""
from __future__ import annotations

from typing import Any, NamedTuple, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from metadt_jax.configs import MetaDTConfig

_MASKED = -1e9   # finite, so a query row with every key masked (padding) gives no NaN


class Segment(NamedTuple):
    """A sequence segment of L steps (L = K for the main part, k for the prompt)."""
    rtg: jax.Array        # [L] scaled return-to-go, or [L, bins] reward histograms
    obs: jax.Array        # [L, obs_dim] normalised states
    actions: jax.Array    # [L, act_dim] actions / action_high
    timesteps: jax.Array  # [L] int
    mask: jax.Array       # [L] 1 = real step
    z: Optional[jax.Array] = None   # [L, latent_dim] (main part with context)


def _per_step(returns: jax.Array) -> jax.Array:
    """The return slot as [L, features]: a scalar return-to-go or a histogram per step."""
    return returns[:, None] if returns.ndim == 1 else returns


def interleave(*streams: jax.Array) -> jax.Array:
    """[L, d] streams (x1, x2, ...) -> [L * n, d] as x1_0, x2_0, ..., x1_1, x2_1, ..."""
    return jnp.stack(streams, 1).reshape((-1,) + streams[0].shape[1:])


def attention_mask(key_mask: jax.Array) -> jax.Array:
    """Causal mask combined with key padding: [N] -> [N, N] bool, query i may see key j iff
    j <= i and key j is real."""
    n = key_mask.shape[0]
    causal = jnp.tril(jnp.ones((n, n), bool))
    return causal & (key_mask[None, :] > 0)


def compute_dtype(cfg: MetaDTConfig):
    """Matmul dtype (parameters stay float32): bfloat16 is mixed precision."""
    return jnp.bfloat16 if cfg.compute_dtype == "bfloat16" else jnp.float32


class Dropout(nn.Module):
    """Inverted dropout that takes two elements' random bits from each 32-bit random word.

    flax's Dropout draws a 32-bit uniform per element, and JAX's default threefry
    (partitionable) spends one hash per element whatever width is drawn: here one hash gives
    two neighbours on the last axis 16 bits each (element i takes the low half of word i // 2
    for even i, the high half for odd i). The words are drawn in the activation's shape with
    the last axis halved, so the split is elementwise (a broadcast and a shift, which XLA can
    fuse with the mask) rather than a concatenation of the halves and a reshape. An element
    is dropped when its 16 bits are below t = round(rate * 2^16), and the kept ones are scaled
    by 2^16 / (2^16 - t), so the output's expectation is the input exactly; the drop rate is
    t / 2^16 (0.1 -> 0.1000061)."""
    rate: float

    @nn.compact
    def __call__(self, x, deterministic: bool):
        if deterministic or self.rate == 0:
            return x
        threshold = min(round(self.rate * 2 ** 16), 2 ** 16 - 1)
        last = x.shape[-1]
        words = jax.random.bits(self.make_rng("dropout"), x.shape[:-1] + ((last + 1) // 2,),
                                jnp.uint32)                           # [..., ceil(last / 2)]
        shifts = jnp.arange(last, dtype=jnp.uint32) % 2 * 16        # 0, 16, 0, 16, ...
        bits16 = (jnp.repeat(words, 2, -1)[..., :last] >> shifts) & 0xFFFF   # x.shape
        scale = 2 ** 16 / (2 ** 16 - threshold)
        return jnp.where(bits16 >= threshold, x * scale, 0).astype(x.dtype)


class SelfAttention(nn.Module):
    d_model: int
    n_heads: int
    dropout: float
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, mask, deterministic, rows: slice = slice(None)):
        """x [n, d] (every token is a key) -> outputs of the query tokens x[rows] [r, d]."""
        n, d = x.shape
        hd = d // self.n_heads
        qkv = nn.Dense(3 * d, dtype=self.dtype, name="qkv")(x)
        # One split, not three slices: its gradient is one concatenate instead of three
        # zero-pads summed (one kernel less per pad on a GPU).
        q, k, v = (t.reshape(n, self.n_heads, hd) for t in jnp.split(qkv, 3, -1))  # [n, h, hd]
        q, mask = q[rows], mask[rows]                                # [r, h, hd], [r, n]
        logits = jnp.einsum("qhd,khd->hqk", q, k).astype(jnp.float32) / jnp.sqrt(hd)
        logits = jnp.where(mask[None], logits, _MASKED)              # softmax in float32
        weights = Dropout(self.dropout)(jax.nn.softmax(logits, -1), deterministic)
        out = jnp.einsum("hqk,khd->qhd", weights.astype(self.dtype), v).reshape(-1, d)
        return Dropout(self.dropout)(nn.Dense(d, dtype=self.dtype, name="proj")(out),
                                        deterministic)


class Block(nn.Module):
    cfg: MetaDTConfig

    @nn.compact
    def __call__(self, x, mask, deterministic, rows: slice = slice(None)):
        """x [n, d] -> the block's outputs at the tokens x[rows] [r, d] (attending to all n)."""
        c = self.cfg
        dtype = compute_dtype(c)
        x = x[rows] + SelfAttention(c.d_model, c.n_heads, c.dropout, dtype, name="attn")(
            nn.LayerNorm(name="ln_attn")(x), mask, deterministic, rows)
        h = nn.relu(nn.Dense(c.mlp_dim, dtype=dtype, name="mlp_in")(
            nn.LayerNorm(name="ln_mlp")(x)))
        # The residual stream stays float32.
        return x + Dropout(c.dropout)(nn.Dense(c.d_model, dtype=dtype, name="mlp_out")(h),
                                         deterministic).astype(jnp.float32)


class MetaDecisionTransformer(nn.Module):
    cfg: MetaDTConfig
    act_dim: int
    max_timestep: int

    @nn.compact
    def __call__(self, main: Segment, prompt: Optional[Segment] = None,
                 prompt_on: jax.Array | float = 1.0, deterministic: bool = True) -> jax.Array:
        """One sample (vmap for a batch) -> predicted actions [K, act_dim] in [-1, 1].

        `prompt_on` (0 or 1) masks the whole prompt: 0 is exactly the prompt-free model.
        """
        c = self.cfg
        d = c.d_model
        time = nn.Embed(self.max_timestep, d, name="embed_timestep")(main.timesteps)
        rtg = nn.Dense(d, name="embed_rtg")(_per_step(main.rtg)) + time
        act = nn.Dense(d, name="embed_action")(main.actions) + time
        if c.use_context and c.z_layout == "fused":
            state_in = jnp.concatenate([nn.Dense(16, name="embed_obs_small")(main.obs), main.z],
                                       -1)
            streams = [rtg, nn.Dense(d, name="embed_obs")(state_in) + time, act]
        else:
            obs = nn.Dense(d, name="embed_obs")(main.obs) + time
            streams = [rtg, obs, act]
            if c.use_context:
                streams = [nn.Dense(d, name="embed_z")(main.z) + time] + streams
        state_slot = len(streams) - 2
        tokens = interleave(*streams)                                # [tps * K, d]
        key_mask = jnp.repeat(main.mask, len(streams))
        n_prompt_tokens = 0
        if c.use_prompt:
            if prompt is None:
                raise ValueError("this model was built with use_prompt=True: pass a prompt "
                                 "(masked with prompt_on=0 when there is none)")
            ptime = nn.Embed(self.max_timestep, d, name="prompt_embed_timestep")(
                prompt.timesteps)
            ptokens = interleave(nn.Dense(d, name="prompt_embed_rtg")(_per_step(prompt.rtg)) +
                                 ptime,
                                 nn.Dense(d, name="prompt_embed_obs")(prompt.obs) + ptime,
                                 nn.Dense(d, name="prompt_embed_action")(prompt.actions) + ptime)
            n_prompt_tokens = ptokens.shape[0]
            tokens = jnp.concatenate([ptokens, tokens], 0)
            key_mask = jnp.concatenate([jnp.repeat(prompt.mask * prompt_on, 3), key_mask])
        x = Dropout(c.dropout)(nn.LayerNorm(name="ln_embed")(tokens), deterministic)
        mask = attention_mask(key_mask)
        # Actions are read from the K state tokens alone, so the last block computes its
        # queries, residual and MLP at those tokens only (keys and values at all of them): the
        # same outputs as the full block for about 1/5 less work per step.
        state_rows = slice(n_prompt_tokens + state_slot, None, len(streams))
        for i in range(c.n_layers):
            last = i == c.n_layers - 1
            x = Block(c, name=f"block_{i}")(x, mask, deterministic,
                                            state_rows if last else slice(None))
        x = nn.LayerNorm(name="ln_final")(x)                         # [K, d]
        return jnp.tanh(nn.Dense(self.act_dim, name="action_head")(x))
