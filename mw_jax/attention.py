"""Multi-head attention shared by the action-side modules (HRC, DiT).

  MultiHeadAttention(width, num_heads)(x_q (B, Lq, Dq), x_kv (B, Lk, Dk) or None, mask=None)
    -> (B, Lq, width)
q/k/v/out are Linear layers with bias; scores are computed in float32. ``mask`` is a
bool (B, Lq, Lk) (True = attend) or None. ``x_kv=None`` is self-attention (x_kv = x_q): the
three projections are then one product with the kernels side by side (:func:`fused_projections`), which
on a GPU is one GEMM and one bias kernel where three projections leave three bias kernels
(the params are the same three, created as ``nn.DenseGeneral`` creates them).
``implementation`` ("xla" or "cudnn"; self-attention without a mask only) routes the product
through ``jax.nn.dot_product_attention`` (:func:`mw_jax.vision.self_attention`, which pads an
odd length for cuDNN); None is :func:`attend`.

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


class ProjectionParams(nn.Module):
    """The params of ``nn.DenseGeneral(features)`` (``nn.Dense`` when ``features`` has one entry)
    over a (..., width) input, created as flax creates them (same names, shapes and
    initialisers, so the same values from the same key), returned instead of applied:
    kernel (width, *features), bias (*features) or None."""

    features: tuple[int, ...]
    use_bias: bool = True
    kernel_init: Any = nn.initializers.lecun_normal()

    @nn.compact
    def __call__(self, width: int):
        f = math.prod(self.features)
        kernel = self.param("kernel", lambda k, s: self.kernel_init(k, (width, f), jnp.float32).reshape(s),
                            (width, *self.features))
        bias = self.param("bias", nn.initializers.zeros, self.features, jnp.float32) if self.use_bias else None
        return kernel, bias


def fused_projections(x, names, features, dtype, use_bias: bool = True, kernel_init=nn.initializers.lecun_normal()):
    """Several projections of one x (..., width) as one product with their kernels side by side:
    -> a tuple of (..., *features), one per name, each with the params
    ``nn.DenseGeneral(features, name=name)`` would have (:class:`ProjectionParams`). On a GPU
    the product is one GEMM and one bias kernel, where separate projections leave XLA's merged
    GEMM and a bias kernel each. Each leaf is cast to ``dtype`` before it is reshaped and
    concatenated, so it stays a leaf used only through its cast (``train.cast_params``,
    mw_jax.param_cast)."""
    features = tuple(features)
    w, f = x.shape[-1], math.prod(features)
    kb = [ProjectionParams(features, use_bias, kernel_init, name=n)(w) for n in names]
    y = x.astype(dtype) @ jnp.concatenate([k.astype(dtype).reshape(w, f) for k, _ in kb], axis=1)
    if use_bias:
        y = y + jnp.concatenate([b.astype(dtype).reshape(f) for _, b in kb])
    return tuple(part.reshape(*part.shape[:-1], *features) for part in jnp.split(y, len(names), axis=-1))


class MultiHeadAttention(nn.Module):
    width: int
    num_heads: int
    dtype: Any = jnp.float32
    out_features: int | None = None
    zero_init_out: bool = False
    implementation: str | None = None

    @nn.compact
    def __call__(self, x_q, x_kv=None, mask=None):
        h, dh = self.num_heads, self.width // self.num_heads
        if x_kv is None:  # self-attention: one product with the three kernels side by side
            q, k, v = fused_projections(x_q, ("query", "key", "value"), (h, dh), self.dtype)
        else:
            dense = lambda name: nn.DenseGeneral((h, dh), dtype=self.dtype, name=name)  # noqa: E731
            q = dense("query")(x_q)
            k = dense("key")(x_kv)
            v = dense("value")(x_kv)
        if self.implementation is None:
            o = attend(q, k, v, mask)
        else:
            if mask is not None or x_kv is not None:
                raise ValueError(f"MultiHeadAttention(implementation={self.implementation!r}) is for "
                                 "self-attention (x_kv=None) without a mask; got "
                                 f"x_kv {'set' if x_kv is not None else 'None'}, "
                                 f"mask {'set' if mask is not None else 'None'}")
            from mw_jax.vision import self_attention  # (vision imports this module)

            o = self_attention(q, k, v, 1.0 / math.sqrt(dh), self.implementation)
        init = nn.initializers.zeros if self.zero_init_out else nn.initializers.lecun_normal()
        return nn.DenseGeneral(self.out_features or self.width, axis=(-2, -1), dtype=self.dtype,
                               kernel_init=init, name="out")(o)
