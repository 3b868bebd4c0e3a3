"""Action DiT: decodes the velocity of a noisy action chunk (flow matching).

  ActionDiT(cfg)(x_tau (B, H, action_dim), tau (B,), context (B, N_c, W_c), P (B, d_p))
    -> velocity (B, H, action_dim)

Each of the H noisy actions is one token: Linear(action_dim -> W) + a learned position.
The conditioning vector c = TimestepMLP(sinusoid(tau)) + Linear(P) drives every block
through adaLN-Zero (shift/scale/gate, zero-initialised, as in DiT). Everything that depends
on (tau, P) alone is :meth:`ActionDiT.condition`: c, then every block's and the final
layer's modulation, from one (W, depth, 6W) kernel. :meth:`ActionDiT.denoise` is the
rest. A sampler knows all its tau in advance, so it conditions once for all its steps
(``mw_jax.policy``) and each step only denoises. The context tokens
(A' from HRC, plus M when AIMG runs without HRC) enter as set by ``cfg.condition``:
  "prefix" (default) - projected to W, given a learned position, and prepended to the
                        action tokens; full (bidirectional) self-attention; only the
                        action tokens are read out.
  "add"              - projected and added to the action token of the same horizon.
  "cross"            - a cross-attention sub-layer in every block.
The final layer is an adaLN-modulated LayerNorm and a zero-initialised Linear.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from mw_jax.attention import MultiHeadAttention
from mw_jax.config import DiTConfig
from mw_jax.sharding import constrain
from mw_jax.vision import remat_block


def timestep_sinusoid(tau, dim: int = 256, scale: float = 1000.0):
    """tau (..., B) in [0, 1] -> (..., B, dim) sinusoidal features of ``scale * tau``."""
    half = dim // 2
    freqs = jnp.exp(-math.log(10_000.0) * jnp.arange(half, dtype=jnp.float32) / half)
    args = scale * tau.astype(jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)


def layer_norm(x, eps: float = 1e-6):
    """x (..., W) -> (..., W) float32: LayerNorm over the last axis without scale or bias
    (flax's ``nn.LayerNorm(use_scale=False, use_bias=False)``, which has no params either).

    Two-pass: the variance is that of the centred x, not flax's E[x^2] - E[x]^2. On a GPU XLA
    then fuses the statistics, the normalisation and the adaLN modulation that follows into one
    Triton normalisation kernel, where flax's form compiles to a reduction and an elementwise
    kernel: in the ten-step sampler at batch 1 (H200 deviceless compile, bench/gpu_aot.py) 3 of
    a block's ~17 launches, 360 a call (docs/PERFORMANCE.md, "The DiT's launches, and the
    GELU's forward")."""
    x = x.astype(jnp.float32)
    xc = x - jnp.mean(x, axis=-1, keepdims=True)
    return xc * jax.lax.rsqrt(jnp.mean(xc * xc, axis=-1, keepdims=True) + eps)


def modulate(x, shift, scale):
    return x * (1.0 + scale[:, None]) + shift[:, None]


class StackedDense(nn.Module):
    """``num`` independent zero-initialised Linear(W -> features) on one input, in one product:
    x (..., B, W) float32 -> (..., num, B, features) float32. kernel (W, num, features), the
    contracted axis first so that the product is one plain GEMM; bias (num, features)."""

    num: int
    features: int

    @nn.compact
    def __call__(self, x):
        kernel = self.param("kernel", nn.initializers.zeros, (x.shape[-1], self.num, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.num, self.features))
        y = jnp.einsum("...bw,wlf->...lbf", x.astype(jnp.float32), kernel.astype(jnp.float32))
        return y + bias.astype(jnp.float32)[:, None]


class DiTBlock(nn.Module):
    """(x (B, N, W) float32, mods (B, 6W) float32: this block's adaLN-Zero shift/scale/gate
    pairs, ctx (B, N_c, W) or None) -> x (B, N, W) float32."""

    width: int
    num_heads: int
    mlp_ratio: int
    cross: bool = False
    dtype: Any = jnp.float32
    attention_impl: str | None = None  # DiTConfig.attention_impl

    @nn.compact
    def __call__(self, x, mods, ctx=None):
        W = self.width
        shift1, scale1, gate1, shift2, scale2, gate2 = jnp.split(mods, 6, axis=-1)
        h = modulate(layer_norm(x), shift1, scale1).astype(self.dtype)
        h = MultiHeadAttention(W, self.num_heads, self.dtype, implementation=self.attention_impl,
                               name="attn")(h)
        x = x + gate1[:, None] * h.astype(jnp.float32)
        if self.cross:
            h = nn.LayerNorm(epsilon=1e-6, dtype=jnp.float32, name="norm_cross")(x).astype(self.dtype)
            x = x + MultiHeadAttention(W, self.num_heads, self.dtype, zero_init_out=True,
                                       name="cross_attn")(h, ctx).astype(jnp.float32)
        h = modulate(layer_norm(x), shift2, scale2).astype(self.dtype)
        h = nn.Dense(self.mlp_ratio * W, dtype=self.dtype, name="fc1")(h)
        h = nn.Dense(W, dtype=self.dtype, name="fc2")(nn.gelu(h, approximate=True))
        return x + gate2[:, None] * h.astype(jnp.float32)


class ActionDiT(nn.Module):
    """Methods (shapes in the module docstring):

      condition(tau (*S, B), P (B, d_p)) -> {"blocks": (*S, depth, B, 6W), "final": (*S, B, 2W)}
      denoise(x_tau (B, H, A), cond (one step's: no S axis), context (B, N_c, W_c)) -> (B, H, A)
      __call__(x_tau, tau (B,), context, P) = denoise(x_tau, condition(tau, P), context)
    """

    cfg: DiTConfig
    action_dim: int
    horizon: int
    dtype: Any = jnp.float32
    remat: str = "none"
    scan: bool = False  # blocks under nn.scan (mw_jax.scan): params at blocks/... with a layer axis

    def setup(self):
        W = self.cfg.width
        self.time_fc1 = nn.Dense(W, dtype=jnp.float32)
        self.time_fc2 = nn.Dense(W, dtype=jnp.float32)
        self.proprio_in = nn.Dense(W, dtype=jnp.float32)
        self.block_adaln = StackedDense(self.cfg.depth, 6 * W)
        self.final_adaln = nn.Dense(2 * W, dtype=jnp.float32, kernel_init=nn.initializers.zeros)

    def condition(self, tau, P):
        """The (tau, P)-only part: c = TimestepMLP(sinusoid(tau)) + Linear(P), then the blocks'
        and the final layer's adaLN modulations Linear(silu(c)). float32."""
        t = self.time_fc2(nn.silu(self.time_fc1(timestep_sinusoid(tau))))
        s = nn.silu(t + self.proprio_in(P.astype(jnp.float32)))
        return {"blocks": self.block_adaln(s), "final": self.final_adaln(s)}

    @nn.compact
    def denoise(self, x_tau, cond, context):
        c_ = self.cfg
        W = c_.width
        B, H, _ = x_tau.shape
        x = nn.Dense(W, dtype=self.dtype, name="action_in")(x_tau.astype(self.dtype)).astype(jnp.float32)
        x = x + self.param("action_pos", nn.initializers.normal(0.02), (self.horizon, W))[None, :H]
        ctx = nn.Dense(W, dtype=self.dtype, name="context_in")(context).astype(jnp.float32)

        n_ctx = ctx.shape[1]
        if c_.condition == "prefix":
            ctx = ctx + self.param("context_pos", nn.initializers.normal(0.02), (n_ctx, W))[None]
            x = jnp.concatenate([ctx, x], axis=1)
        elif c_.condition == "add":
            x = x + ctx.reshape(B, -1, H, W).sum(axis=1)  # [A'; M] both add per horizon

        cross_ctx = ctx.astype(self.dtype) if c_.condition == "cross" else None
        block_args = (W, c_.num_heads, c_.mlp_ratio, c_.condition == "cross", self.dtype, c_.attention_impl)
        mods = cond["blocks"]  # (depth, B, 6W)
        if self.scan:
            from mw_jax.scan import scanned_blocks

            blocks = scanned_blocks(DiTBlock, self.remat, c_.depth, (0, nn.broadcast),
                                    c_.scan_unroll)(*block_args, name="blocks")
            x, _ = blocks(x, mods, cross_ctx)
        else:
            block = remat_block(DiTBlock, self.remat)
            for i in range(c_.depth):
                x = block(*block_args, name=f"block_{i}")(x, mods[i], cross_ctx)
                x = constrain(x, ("batch", "seq", "embed"))

        x = x[:, -H:]
        shift, scale = jnp.split(cond["final"], 2, axis=-1)
        x = modulate(layer_norm(x), shift, scale)
        return nn.Dense(self.action_dim, dtype=jnp.float32, kernel_init=nn.initializers.zeros,
                        name="action_out")(x)

    def __call__(self, x_tau, tau, context, P):
        return self.denoise(x_tau, self.condition(tau, P), context)
