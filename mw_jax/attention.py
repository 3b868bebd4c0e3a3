"""Multi-head attention shared by the action-side modules (HRC, DiT).

  MultiHeadAttention(width, num_heads)(x_q (B, Lq, Dq), x_kv (B, Lk, Dk) or None, mask=None)
    -> (B, Lq, width)
q/k/v/out are Linear layers with bias; scores are computed in float32. ``mask`` is a
bool (B, Lq, Lk) (True = attend) or None. ``x_kv=None`` is self-attention (x_kv = x_q): the
three projections are then one product with the kernels side by side (:func:`fused_projections`), which
on a GPU is one GEMM and one bias kernel where three projections leave three bias kernels
(the params are the same three, created as ``nn.DenseGeneral`` creates them).
``implementation`` ("xla" or "cudnn"; self-attention without a mask only) routes the product
through ``jax.nn.dot_product_attention`` (:func:`self_attention`, which pads an
odd length for cuDNN); None is :func:`attend`.

Also :data:`ATTENTION_OUT`, the ``checkpoint_name`` of the output of every unfused attention
in the model (``attend`` here, i.e. the DiT's and HRC's; the decoder's; the ViT's XLA path),
which remat policy "dots_attn" saves (mw_jax.vision.remat_block), and the bidirectional
attention of the ViT and of the DiT's fused path: :func:`self_attention` (XLA / cuDNN, an odd
length padded for cuDNN) and :func:`pallas_self_attention` (Pallas' flash kernel).
"""

from __future__ import annotations

import itertools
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


def self_attention(q, k, v, scale: float, implementation: str | None = None, pad_odd: bool | None = None,
                   valid_len: int | None = None):
    """Bidirectional attention; q, k, v (B, T, H, Dh) -> (B, T, H, Dh).

    ``jax.nn.dot_product_attention`` with ``implementation``. cuDNN's fused attention refuses
    to train on an odd sequence length (jax 0.11.2's forward rule checks it as if a bias were
    present: "Unsupported sequence length Q 1025, KV 1025", H100, 2026-12-15), and the ViT's
    1 + g*g tokens are odd for every even grid (1025 at 448 px). So with ``pad_odd`` (default:
    on for cuDNN) an odd T is padded by one query/key/value row, the padded key is masked out
    through ``key_value_seq_lengths`` and the padded query row dropped: the result equals the
    unpadded attention (tests/test_attention_impl.py checks values and gradients).

    ``valid_len`` < T: the sequence is already padded (:class:`mw_jax.vision.InternViT` pads its tokens once
    for the whole tower, not in every layer); keys from ``valid_len`` on are masked out and
    nothing is padded or dropped here (the padded query rows come out as well, finite).

    The XLA path's output is named for remat "dots_attn" (:func:`name_attention_out`);
    the fused kernels' residuals are saved by :func:`mw_jax.vision.fused_attention_saveable` instead.
    """
    b, t = q.shape[:2]
    if valid_len is not None and not 0 < valid_len <= t:
        raise ValueError(f"valid_len must be in 1..{t} (the sequence length), got {valid_len}")
    if implementation == "pallas":
        return pallas_self_attention(q, k, v, scale, valid_len=valid_len)
    if pad_odd is None:
        pad_odd = implementation == "cudnn"
    name = (lambda o: o) if implementation == "cudnn" else name_attention_out  # noqa: E731
    if valid_len is not None and valid_len < t:
        lengths = jnp.full((b,), valid_len, jnp.int32)
        return name(jax.nn.dot_product_attention(q, k, v, scale=scale, key_value_seq_lengths=lengths,
                                                 implementation=implementation))
    if not (pad_odd and t % 2):
        return name(jax.nn.dot_product_attention(q, k, v, scale=scale, implementation=implementation))
    pad = ((0, 0), (0, 1), (0, 0), (0, 0))
    o = self_attention(*(jnp.pad(a, pad) for a in (q, k, v)), scale, implementation, valid_len=t)
    return o[:, :t]  # (an XLA output is named inside, before the slice; cuDNN names nothing)


# Block sizes of the Pallas (Triton) flash attention: forward 64 x 64, backward 32 x 32 tiles;
# the sequence is padded to a multiple of PALLAS_BLOCK (1025 -> 1088 at 448 px).
PALLAS_BLOCK = 64


def pallas_self_attention(q, k, v, scale: float, block: int = PALLAS_BLOCK, interpret: bool | None = None,
                          valid_len: int | None = None):
    """Bidirectional flash attention through JAX's Pallas GPU kernel (Triton); q, k, v
    (B, T, H, Dh) -> (B, T, H, Dh).

    The fallback to cuDNN for the ViT's long sequence (``model.vision.attention_impl=pallas``):
    it fuses QK^T, the softmax and PV without materialising the T x T scores, forward and
    backward (``jax.experimental.pallas.ops.gpu.attention.mha``, a custom VJP). The kernel tiles
    the sequence in blocks, so T is padded to a multiple of ``block`` and the padding is kept
    out of every real query's softmax by segment ids (real tokens 1, padding 0); the padded
    query rows are dropped. ``valid_len`` < T: T is already padded; the keys from ``valid_len``
    on get segment id 0 too. ``interpret`` (default: on a CPU backend) runs the same kernel
    through the Pallas interpreter, which is how the CPU tests check it. On a GPU the kernel
    is a custom call with no SPMD partitioning rule (mw_jax registers none), so under a mesh
    that shards the batch XLA may replicate its operands; it is meant for one device per model
    replica (not measured on several GPUs).
    """
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # jax points to tokamax, not a dependency here
        from jax.experimental.pallas.ops.gpu import attention as pallas_attention

    if interpret is None:
        interpret = jax.default_backend() == "cpu"
    b, t = q.shape[:2]
    tp = -(-t // block) * block
    pad = ((0, 0), (0, tp - t), (0, 0), (0, 0))
    qp, kp, vp = (jnp.pad(a, pad) for a in (q, k, v))
    valid = t if valid_len is None else valid_len
    segments = jnp.broadcast_to((jnp.arange(tp) < valid).astype(jnp.int32), (b, tp))
    bwd = min(32, block)
    sizes = pallas_attention.BlockSizes(block_q=block, block_k=block, block_q_dkv=bwd, block_kv_dkv=bwd,
                                        block_q_dq=bwd, block_kv_dq=bwd)
    o = pallas_attention.mha(qp, kp, vp, segments, sm_scale=scale, block_sizes=sizes, interpret=interpret)
    return o[:, :t]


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


def fused_projections(x, names, features, dtype, use_bias: bool = True, kernel_init=nn.initializers.lecun_normal(),
                      separate: bool = False):
    """Several projections of one x (..., width) as one product with their kernels side by side:
    ``features`` holds one tuple per name (widths may differ: the decoder's grouped-query k and v
    are narrower than q) -> a tuple of (..., *features[i]), each with the params
    ``nn.DenseGeneral(features[i], name=names[i])`` would have (:class:`ProjectionParams`). On a
    GPU the product is one GEMM and one bias kernel, where separate projections leave XLA's
    merged GEMM and a bias kernel each. Each leaf is cast to ``dtype`` before it is reshaped and
    concatenated, so it stays a leaf used only through its cast (``train.cast_params``,
    mw_jax.param_cast).

    ``separate=True`` (``model.vision.qkv_product=separate``): the same params and values, one
    product per name, each with its bias add. At the ViT's widths XLA keeps the three GEMMs
    (their bias in cuBLAS's epilogue) and writes q, k and v where cuDNN's attention reads them:
    no split of the product's output, and in the backward no concatenate of the three
    gradients, for three GEMMs in place of one each way (docs/PERFORMANCE.md, "The ViT's
    LayerNorm and q/k/v")."""
    features = [tuple(f) for f in features]
    if len(features) != len(names):
        raise ValueError(f"fused_projections: {len(features)} feature tuples for {len(names)} names {names}")
    w = x.shape[-1]
    sizes = [math.prod(f) for f in features]
    kb = [ProjectionParams(f, use_bias, kernel_init, name=n)(w) for n, f in zip(names, features)]
    kernels = [k.astype(dtype).reshape(w, s) for (k, _), s in zip(kb, sizes)]
    biases = [b.astype(dtype).reshape(s) for (_, b), s in zip(kb, sizes)] if use_bias else None
    x = x.astype(dtype)
    if separate:
        parts = [x @ k for k in kernels]
        if use_bias:
            parts = [part + b for part, b in zip(parts, biases)]
    else:
        y = x @ jnp.concatenate(kernels, axis=1)
        if use_bias:
            y = y + jnp.concatenate(biases)
        parts = jnp.split(y, list(itertools.accumulate(sizes))[:-1], axis=-1)
    return tuple(part.reshape(*part.shape[:-1], *f) for part, f in zip(parts, features))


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
            q, k, v = fused_projections(x_q, ("query", "key", "value"), ((h, dh),) * 3, self.dtype)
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
            o = self_attention(q, k, v, 1.0 / math.sqrt(dh), self.implementation)
        init = nn.initializers.zeros if self.zero_init_out else nn.initializers.lecun_normal()
        return nn.DenseGeneral(self.out_features or self.width, axis=(-2, -1), dtype=self.dtype,
                               kernel_init=init, name="out")(o)
