"""Multi-head attention shared by the action-side modules (HRC, DiT).

  MultiHeadAttention(width, num_heads)(x_q (B, Lq, Dq), x_kv (B, Lk, Dk), mask=None)
    -> (B, Lq, width)
q/k/v/out are Linear layers with bias; scores are computed in float32. ``mask`` is a
bool (B, Lq, Lk) (True = attend) or None.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


def attend(q, k, v, mask=None):
    """q (B,Lq,H,Dh), k/v (B,Lk,H,Dh) -> (B,Lq,H,Dh); softmax in float32."""
    scores = jnp.einsum("bqhd,bkhd->bhqk", q.astype(jnp.float32), k.astype(jnp.float32))
    scores = scores / math.sqrt(q.shape[-1])
    if mask is not None:
        scores = jnp.where(mask[:, None], scores, jnp.finfo(jnp.float32).min)
    probs = jax.nn.softmax(scores, axis=-1).astype(v.dtype)
    return jnp.einsum("bhqk,bkhd->bqhd", probs, v)


class MultiHeadAttention(nn.Module):
    width: int
    num_heads: int
    dtype: Any = jnp.float32
    out_features: int | None = None
    zero_init_out: bool = False

    @nn.compact
    def __call__(self, x_q, x_kv, mask=None):
        h, dh = self.num_heads, self.width // self.num_heads
        dense = lambda name: nn.DenseGeneral((h, dh), dtype=self.dtype, name=name)  # noqa: E731
        q = dense("query")(x_q)
        k = dense("key")(x_kv)
        v = dense("value")(x_kv)
        o = attend(q, k, v, mask)
        init = nn.initializers.zeros if self.zero_init_out else nn.initializers.lecun_normal()
        return nn.DenseGeneral(self.out_features or self.width, axis=(-2, -1), dtype=self.dtype,
                               kernel_init=init, name="out")(o)
