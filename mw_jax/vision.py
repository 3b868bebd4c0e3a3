"""InternViT vision encoder (the InternVL3 vision tower), Flax linen.

Matches ``transformers.models.internvl.modeling_internvl.InternVLVisionModel`` with
``norm_type="layer_norm"`` and ``use_mean_pooling=True`` (no final norm), which is what
InternVL3-2B ships:

  pixel_values (B, S, S, 3) NHWC, ImageNet-normalised, S = cfg.image_size
  -> patch conv (p x p, stride p, bias)                 (B, g*g, C)      g = S / p
  -> [CLS | patches] + absolute position embeddings      (B, 1 + g*g, C)
  -> num_layers x pre-norm block:
        x = x + ls1 * Attn(LN(x))       (qkv bias, optional qk RMSNorm over full width)
        x = x + ls2 * MLP(LN(x))        (fc1 -> erf GELU -> fc2)
  -> last hidden state (B, 1 + g*g, C), CLS included.

Parameters are float32; matmuls run in ``dtype``; LayerNorm/RMSNorm statistics and the
attention softmax are computed in float32.

Parameter tree (names follow transformers so that weight conversion is a rename):
  patch_embedding/{kernel (p,p,3,C), bias (C,)}, cls_token (1,1,C),
  position_embedding (1, 1+g*g, C),
  layers_<i>/{layernorm_before, layernorm_after}/{scale, bias} (C,),
  layers_<i>/attention/{q_proj,k_proj,v_proj,projection_layer}/{kernel (C,C), bias (C,)},
  layers_<i>/attention/{q_norm,k_norm}/scale (C,)  (only with use_qk_norm),
  layers_<i>/{lambda_1, lambda_2} (C,), layers_<i>/mlp/{fc1 (C,F), fc2 (F,C)}.
With ``scan=True`` (``model.scan_layers``) the blocks run under ``nn.scan`` and their
params are one ``layers/...`` subtree with a leading layer axis (mw_jax/scan.py converts).
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.extend
import jax.numpy as jnp

from mw_jax.activations import gelu_exact
from mw_jax.attention import ATTENTION_OUT, fused_projections, name_attention_out, self_attention
from mw_jax.config import NORM_BACKWARDS, REMAT_POLICIES, VisionConfig
from mw_jax.sharding import constrain

INIT_STD = 0.02


def as_dtype(dtype: Any):
    """``"bfloat16"`` / ``jnp.bfloat16`` / ``np.dtype`` -> jnp dtype."""
    return jnp.dtype(dtype)


# jax's cuDNN flash attention: the forward primitive whose outputs (the attention output and
# the softmax statistics) are the residuals of its custom VJP (jax._src.cudnn.fused_attention_stablehlo)
CUDNN_ATTENTION_FWD = "dot_product_attention_fwd_wrapper"
# the Pallas flash attention's forward kernel (jax.experimental.pallas.ops.gpu.attention.mha)
PALLAS_ATTENTION_FWD = "mha_forward"


def _sub_jaxprs(params):
    for v in params.values():
        for x in v if isinstance(v, (list, tuple)) else (v,):
            if isinstance(x, jax.extend.core.ClosedJaxpr):
                yield x.jaxpr
            elif isinstance(x, jax.extend.core.Jaxpr):
                yield x


def _calls_pallas_kernel(jaxpr, kernel: str) -> bool:
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "pallas_call":
            name = eqn.params.get("name", eqn.params.get("name_and_src_info"))
            if str(getattr(name, "name", name)) == kernel:
                return True
        if any(_calls_pallas_kernel(j, kernel) for j in _sub_jaxprs(eqn.params)):
            return True
    return False


def fused_attention_saveable(prim, *_, **params) -> bool:
    """Remat policy: save the outputs of the fused attention kernels' forward.

    A fused kernel's backward reads residuals made inside its custom VJP's forward rule (the
    output and the softmax statistics), so a ``checkpoint_name`` on the value it returns
    labels a copy that the backward never reads, and the kernel's forward would still run
    again under remat. Saved here by equation instead: cuDNN's forward primitive
    (:data:`CUDNN_ATTENTION_FWD`), and for Pallas the ``custom_vjp_call`` through which
    ``mha``'s forward rule calls its own forward kernel (:data:`PALLAS_ATTENTION_FWD`) with
    ``return_residuals=True``. Both names are jax internals (jax 0.10.2); the CPU tests
    (tests/test_remat_attention.py) fail if they stop matching.
    """
    if prim.name == CUDNN_ATTENTION_FWD:
        return True
    if prim.name == "custom_vjp_call" and "call_jaxpr" in params:
        return _calls_pallas_kernel(params["call_jaxpr"].jaxpr, PALLAS_ATTENTION_FWD)
    return False


def checkpoint_policy(remat: str):
    """The ``jax.checkpoint`` policy of remat "dots" or "dots_attn" (None for "none" / "full").

    "dots": save matmul outputs without batch dimensions
    (``jax.checkpoint_policies.dots_with_no_batch_dims_saveable``), recompute the rest.
    "dots_attn": "dots", plus every attention output named :data:`mw_jax.attention.ATTENTION_OUT`
    (the unfused attentions) and the fused kernels' forward outputs
    (:func:`fused_attention_saveable`), so the backward does not run the attention forward again
    (for the unfused ones: not P @ V again; the scores and softmax still are, see
    :func:`mw_jax.attention.name_attention_out`).
    """
    cp = jax.checkpoint_policies
    if remat == "dots":
        return cp.dots_with_no_batch_dims_saveable
    if remat == "dots_attn":
        return cp.save_from_both_policies(
            cp.dots_with_no_batch_dims_saveable,
            cp.save_from_both_policies(cp.save_only_these_names(ATTENTION_OUT), fused_attention_saveable))
    if remat in ("none", "full"):
        return None
    raise ValueError(f"remat must be one of {', '.join(map(repr, REMAT_POLICIES))}, got {remat!r}")


def remat_block(cls, remat: str, prevent_cse: bool = True):
    """Wrap a block class with nn.remat according to ``remat`` ("none" | "full" | "dots" |
    "dots_attn"; :data:`mw_jax.config.REMAT_POLICIES`, :func:`checkpoint_policy`).

    ``prevent_cse=False`` is for a block body under a rolled ``nn.scan`` (mw_jax/scan.py),
    where the loop already keeps XLA from merging the recomputation away; an unrolled scan
    keeps the barrier (mw_jax.scan.scanned_blocks).
    """
    policy = checkpoint_policy(remat)  # raises on an unknown name
    if remat == "none":
        return cls
    if remat == "full":
        return nn.remat(cls, prevent_cse=prevent_cse)
    return nn.remat(cls, policy=policy, prevent_cse=prevent_cse)


def dense(features: int, dtype, name: str, use_bias: bool = True) -> nn.Dense:
    return nn.Dense(features, use_bias=use_bias, dtype=dtype, param_dtype=jnp.float32,
                    kernel_init=nn.initializers.normal(INIT_STD), name=name)


class RMSNorm(nn.Module):
    """x * rsqrt(mean(x^2) + eps) in float32, cast back to the input dtype, times ``scale``.

    Same operation order as transformers' Qwen2RMSNorm / InternVLVisionRMSNorm.
    """

    eps: float = 1e-6

    @nn.compact
    def __call__(self, x):
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],), jnp.float32)
        in_dtype = x.dtype
        xf = x.astype(jnp.float32)
        xf = xf * jax.lax.rsqrt(jnp.mean(xf * xf, axis=-1, keepdims=True) + self.eps)
        return (scale.astype(in_dtype) * xf.astype(in_dtype)).astype(in_dtype)


class LayerNorm(nn.Module):
    """LayerNorm with float32 statistics (two-pass variance); params scale/bias; output in ``dtype``.

    ``backward``: "autodiff" (jax's gradient of :func:`layer_norm`) or "saved_stats"
    (:func:`layer_norm_saved_stats`, the same gradients to float32 rounding)."""

    eps: float = 1e-6
    dtype: Any = jnp.float32
    backward: str = "autodiff"

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        if self.backward == "saved_stats":
            return layer_norm_saved_stats(x, scale, bias, self.eps, jnp.dtype(self.dtype))
        if self.backward != "autodiff":
            raise ValueError(f"LayerNorm.backward must be one of {NORM_BACKWARDS}, got {self.backward!r}")
        return layer_norm(x, scale, bias, self.eps, self.dtype)


def _row_stats(x, eps: float):
    """x (..., C) -> (mean, rstd), each (..., 1) float32; the variance in two passes."""
    xf = x.astype(jnp.float32)
    mean = jnp.mean(xf, axis=-1, keepdims=True)
    xc = xf - mean
    return mean, jax.lax.rsqrt(jnp.mean(xc * xc, axis=-1, keepdims=True) + eps)


def _normalize(x, mean, rstd, scale, bias, dtype):
    return ((x.astype(jnp.float32) - mean) * rstd * scale + bias).astype(dtype)


def layer_norm(x, scale, bias, eps: float, dtype):
    """x (..., C), scale and bias (C,) -> (..., C) in ``dtype``: ``(x - mean) * rstd * scale + bias``
    over the last axis, in float32."""
    return _normalize(x, *_row_stats(x, eps), scale, bias, dtype)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def layer_norm_saved_stats(x, scale, bias, eps: float, dtype):
    """:func:`layer_norm` with a ``custom_vjp`` laid out for XLA's GPU fusions (``model.vision.
    norm_backward=saved_stats``); the same values and, to float32 rounding, the same gradients
    (tests/test_vision_options.py).

    The forward saves x and each row's mean and rstd. The backward reduces the scale and bias
    gradients, ``sum(dy * xhat)`` and ``sum(dy)`` over the rows, from operands passed through an
    ``optimization_barrier``, so they are computed apart from dx's row reductions. Under
    autodiff XLA computes ``dy * xhat`` once, in dx's row-wise fusion, writes it as a float32
    (..., C) tensor and reads it back to reduce it; for the ViT's LayerNorms at batch 16 that is
    ~134 MB written and read twice per norm. In the deviceless H200 compile of the unrolled step
    (docs/PERFORMANCE.md, "The ViT's LayerNorm and q/k/v") the tower's 48 norms move 6.6 GB a
    step less; the forward's statistics become separate kernels (47 launches more a step).
    """
    return layer_norm(x, scale, bias, eps, dtype)


def _layer_norm_fwd(x, scale, bias, eps, dtype):
    mean, rstd = _row_stats(x, eps)
    return _normalize(x, mean, rstd, scale, bias, dtype), (x, scale, bias, mean, rstd)


def _layer_norm_bwd(eps, dtype, res, dy):
    x, scale, bias, mean, rstd = res
    lead = tuple(range(x.ndim - 1))
    # the parameters' gradients from their own copies of the operands (see the docstring)
    xb, dyb, mean_b, rstd_b = jax.lax.optimization_barrier((x, dy, mean, rstd))
    dyb = dyb.astype(jnp.float32)
    dscale = jnp.sum(dyb * ((xb.astype(jnp.float32) - mean_b) * rstd_b), axis=lead)
    dbias = jnp.sum(dyb, axis=lead)
    g = dy.astype(jnp.float32) * scale
    xhat = (x.astype(jnp.float32) - mean) * rstd
    dx = rstd * (g - jnp.mean(g, axis=-1, keepdims=True) - xhat * jnp.mean(g * xhat, axis=-1, keepdims=True))
    return dx.astype(x.dtype), dscale.astype(scale.dtype), dbias.astype(bias.dtype)


layer_norm_saved_stats.defvjp(_layer_norm_fwd, _layer_norm_bwd)


class VisionAttention(nn.Module):
    """Bidirectional MHA. x (B, T, C) -> (B, T, C)."""

    cfg: VisionConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        c, h = self.cfg.hidden_size, self.cfg.num_heads
        b, t, _ = x.shape
        q, k, v = fused_projections(x, ("q_proj", "k_proj", "v_proj"), ((c,),) * 3, self.dtype, self.cfg.qkv_bias,
                                    nn.initializers.normal(INIT_STD),  # the params of dense(c, ...)
                                    separate=self.cfg.qkv_product == "separate")
        if self.cfg.use_qk_norm:
            q = RMSNorm(1e-6, name="q_norm")(q)
            k = RMSNorm(1e-6, name="k_norm")(k)
        q, k, v = (a.reshape(b, t, h, c // h) for a in (q, k, v))
        real = 1 + self.cfg.grid ** 2  # more rows than that: InternViT padded the tower's tokens
        o = self_attention(q, k, v, (c // h) ** -0.5, self.cfg.attention_impl,
                           valid_len=real if t > real else None)
        return dense(c, self.dtype, "projection_layer")(o.reshape(b, t, c))


class VisionMLP(nn.Module):
    cfg: VisionConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = dense(self.cfg.mlp_dim, self.dtype, "fc1")(x)
        x = gelu_exact(x)
        return dense(self.cfg.hidden_size, self.dtype, "fc2")(x)


class VisionBlock(nn.Module):
    """x + ls1 * Attn(LN(x)); x + ls2 * MLP(LN(x)). x (B, T, C) -> (B, T, C)."""

    cfg: VisionConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        c, eps = self.cfg.hidden_size, self.cfg.layer_norm_eps
        ls_init = nn.initializers.constant(self.cfg.layer_scale_init)
        lambda_1 = self.param("lambda_1", ls_init, (c,), jnp.float32)
        lambda_2 = self.param("lambda_2", ls_init, (c,), jnp.float32)
        norm = functools.partial(LayerNorm, eps, self.dtype, self.cfg.norm_backward)
        a = VisionAttention(self.cfg, self.dtype, name="attention")(norm(name="layernorm_before")(x))
        x = x + lambda_1.astype(self.dtype) * a
        m = VisionMLP(self.cfg, self.dtype, name="mlp")(norm(name="layernorm_after")(x))
        return x + lambda_2.astype(self.dtype) * m


class InternViT(nn.Module):
    """InternViT. ``__call__(pixel_values (B,S,S,3)) -> (B, 1 + (S/p)^2, C)`` incl. CLS.

    Attributes:
      cfg: VisionConfig.
      dtype: compute dtype (params stay float32).
      remat: "none" | "full" | "dots" | "dots_attn" (:func:`remat_block`), applied to every block.
      pad_odd: pad an odd token count (1 + g*g) by one row once, before the first block, and drop
        it after the last; every layer's attention masks the padded key (``valid_len``). Default
        (None): on for cuDNN attention, which cannot train on an odd length. Without it, each
        layer's :func:`self_attention` pads its q, k, v and drops its output row: copies of the
        (B, T, H, Dh) tensors in every layer's forward, recompute and backward. The padded row
        never reaches a real token (its key is masked, and it is dropped), so the output and the
        gradients are those of the unpadded tower (tests/test_attention_impl.py).
    """

    cfg: VisionConfig
    dtype: Any = jnp.float32
    remat: str = "none"
    scan: bool = False  # blocks under nn.scan (mw_jax.scan): params at layers/... with a layer axis
    pad_odd: bool | None = None
    scan_unroll: int = 1  # the scan's unroll factor (same params; mw_jax.scan.scanned_blocks)

    def setup(self):
        c, p, g = self.cfg.hidden_size, self.cfg.patch_size, self.cfg.grid
        self.patch_embedding = nn.Conv(c, kernel_size=(p, p), strides=(p, p), padding="VALID",
                                       dtype=self.dtype, param_dtype=jnp.float32,
                                       kernel_init=nn.initializers.normal(INIT_STD))
        self.cls_token = self.param("cls_token", nn.initializers.normal(INIT_STD), (1, 1, c), jnp.float32)
        self.position_embedding = self.param("position_embedding", nn.initializers.normal(INIT_STD),
                                             (1, 1 + g * g, c), jnp.float32)
        if self.scan:
            from mw_jax.scan import scanned_blocks

            self.layers = scanned_blocks(VisionBlock, self.remat, self.cfg.num_layers, 0,
                                         self.scan_unroll)(self.cfg, self.dtype)
        else:
            block = remat_block(VisionBlock, self.remat)
            self.layers = [block(self.cfg, self.dtype) for _ in range(self.cfg.num_layers)]

    def __call__(self, pixel_values):
        s = self.cfg.image_size
        if pixel_values.ndim != 4 or pixel_values.shape[1:] != (s, s, 3):
            raise ValueError(f"pixel_values must be (B, {s}, {s}, 3), got {pixel_values.shape}")
        x = self.patch_embedding(pixel_values.astype(self.dtype))  # (B, g, g, C)
        b = x.shape[0]
        x = x.reshape(b, -1, x.shape[-1])
        cls = jnp.broadcast_to(self.cls_token.astype(self.dtype), (b, 1, x.shape[-1]))
        x = jnp.concatenate([cls, x], axis=1) + self.position_embedding.astype(self.dtype)
        t = x.shape[1]
        rows = self.cfg.tower_tokens if self.pad_odd is None else t + int(self.pad_odd and t % 2)
        if rows > t:
            x = jnp.pad(x, ((0, 0), (0, rows - t), (0, 0)))
        if self.scan:
            x, _ = self.layers(x)
        else:
            for layer in self.layers:
                x = constrain(layer(x), ("batch", "seq", "embed"))
        return x[:, :t]
