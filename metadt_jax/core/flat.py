"""Parameters held as one flat vector, so the optimizer is a handful of fused kernels.

A transformer's parameters are ~50 small arrays. Kept as a pytree, every optimizer step runs
one sum-of-squares reduction per leaf (global-norm clipping) and one or more Adam update
kernels per leaf: on a GPU at the paper's shapes that is over a hundred microsecond-scale
launches per step (experiments/results/profiles_h200). Held flat, the same AdamW is one
reduction and one elementwise fusion over a [P] vector; the model reads its leaves as slices
of it (fused into their first consumer) and the gradient of those slices is one concatenate.
Elementwise optimizers (Adam, AdamW without a mask, global-norm clipping) give the same
updates as on the pytree, up to the summation order of the norm.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Tuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct


@dataclasses.dataclass(frozen=True)
class FlatLayout:
    """Where each leaf of a parameter pytree lives in the flat vector (static, hashable)."""
    treedef: Any
    shapes: Tuple[Tuple[int, ...], ...]

    def ravel(self, tree) -> jax.Array:
        """pytree of this layout -> [P] (leaf order of jax.tree.leaves)."""
        return jnp.concatenate([jnp.ravel(x) for x in jax.tree.leaves(tree)])

    def unravel(self, flat: jax.Array):
        """[..., P] -> pytree of [..., *leaf shape] (leading axes: e.g. stacked seeds).
        `jnp.split` (not one slice per leaf) so the gradient is a single concatenate."""
        cuts = np.cumsum([math.prod(s) for s in self.shapes])[:-1]
        parts = jnp.split(flat, cuts, axis=-1)
        lead = flat.shape[:-1]
        return self.treedef.unflatten([p.reshape(lead + s) for p, s in zip(parts, self.shapes)])


def flat_layout(tree) -> FlatLayout:
    """The layout of a pytree of arrays or jax.ShapeDtypeStructs. One dtype only, so that
    `ravel` never promotes a leaf."""
    leaves, treedef = jax.tree.flatten(tree)
    dtypes = {jnp.dtype(x.dtype) for x in leaves}
    if len(dtypes) != 1:
        raise ValueError(f"flat parameters need one dtype, got {sorted(map(str, dtypes))}")
    return FlatLayout(treedef, tuple(tuple(x.shape) for x in leaves))


@struct.dataclass
class FlatTrainState:
    """A trainer's state (Meta-DT, world model) with its parameters as one vector."""
    flat_params: jax.Array     # [P]
    opt_state: optax.OptState  # the optimizer's state of flat_params ([P] moments)
    key: jax.Array
    step: jax.Array
    layout: FlatLayout = struct.field(pytree_node=False)

    @classmethod
    def create(cls, params, tx: optax.GradientTransformation, key) -> "FlatTrainState":
        layout = flat_layout(params)
        flat = layout.ravel(params)
        return cls(flat, tx.init(flat), key, jnp.zeros((), jnp.int32), layout)

    @property
    def params(self):
        """The parameter pytree (flax variables)."""
        return self.layout.unravel(self.flat_params)

    def apply_gradients(self, tx: optax.GradientTransformation, grads: jax.Array,
                        key) -> "FlatTrainState":
        """One optimizer step from the gradient [P] of flat_params; `key` replaces the key."""
        updates, opt_state = tx.update(grads, self.opt_state, self.flat_params)
        return self.replace(flat_params=self.flat_params + updates, opt_state=opt_state,
                            key=key, step=self.step + 1)
