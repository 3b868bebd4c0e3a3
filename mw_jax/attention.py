"""Multi-head attention shared by the action-side modules (HRC, DiT).

  MultiHeadAttention(width, num_heads)(x_q (B, Lq, Dq), x_kv (B, Lk, Dk), mask=None)
    -> (B, Lq, width)
q/k/v/out are Linear layers with bias; scores are computed in float32. ``mask`` is a
bool (B, Lq, Lk) (True = attend) or None.

Also :data:`ATTENTION_OUT`, the ``checkpoint_name`` of the output of every unfused attention
in the model (``attend`` here, i.e. the DiT's and HRC's; the decoder's; the ViT's XLA path),
which remat policy "dots_attn" saves (mw_jax.vision.remat_block).
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

# checkpoint_name of an attention output (B, Lq, H, Dh): saved by remat policy "dots_attn"
ATTENTION_OUT = "attention_out"


def name_attention_out(o):
    """``checkpoint_name(o, ATTENTION_OUT)``: an identity that remat policy "dots_attn" saves.

    For an unfused (XLA) attention this keeps the backward from recomputing the P @ V product
    (the output is what the output projection's weight gradient reads); the scores and the
    softmax are still recomputed, since their VJP needs the probabilities (B * H * Lq * Lk per
    layer), which no policy here saves. Not for the fused kernels' outputs: their residuals
    are saved by primitive (mw_jax.vision.fused_attention_saveable), and a name would keep a
    second copy."""
    return checkpoint_name(o, ATTENTION_OUT)


def attend(q, k, v, mask=None):
    """q (B,Lq,H,Dh), k/v (B,Lk,H,Dh) -> (B,Lq,H,Dh); softmax in float32."""
    scores = jnp.einsum("bqhd,bkhd->bhqk", q.astype(jnp.float32), k.astype(jnp.float32))
    scores = scores / math.sqrt(q.shape[-1])
    if mask is not None:
        scores = jnp.where(mask[:, None], scores, jnp.finfo(jnp.float32).min)
    probs = jax.nn.softmax(scores, axis=-1).astype(v.dtype)
    return name_attention_out(jnp.einsum("bhqk,bkhd->bqhd", probs, v))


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
