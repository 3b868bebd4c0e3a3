"""Action-Induced Motion Grounder (paper Sec. 2.2, eqs. query / attention / interaction).

Inputs (B = batch):
  A  (B, N_a, D)   action tokens from the VLM at the A_0 positions
  V  (B, N_v, D)   visual tokens (16x16 grid, row-major, N_v = 256 at full size)
  P  (B, d_p)      proprio embedding
Outputs:
  M      (B, H_q, d_m)  interaction tokens m_h
  logits (B, H_q, N_v)  attention logits; alpha = softmax(logits) over N_v
  alpha  (B, H_q, N_v)

  q_h     = e_h + Mean_a(Proj_a(A)) + Proj_p(P)                  (query)
  q_h    <- q_h + MLP(LN(q_h))              "lightweight residual transformation"
  k_n=v_n = Proj_v(v_n)                     shared visual-value projection
  alpha_h = softmax_n(q_h . k_n / sqrt(d_m))                         (attention)
  m_h     = LN(q_h + sum_n alpha_{h,n} Proj_v(v_n))                  (interaction)

Choices where the paper is silent (DESIGN.md): Proj_a, Proj_p and Proj_v are
LayerNorm + Linear into d_m (the LN on Proj_v keeps the decoder's large-norm hidden
states from saturating the softmax); e_h is learnable with std 0.02; the MLP has
``mlp_ratio * d_m`` hidden units with exact GELU.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from mw_jax.activations import gelu_exact
from mw_jax.config import AIMGConfig


class LNLinear(nn.Module):
    """LayerNorm (eps 1e-5) followed by a Linear: (..., D_in) -> (..., features)."""

    features: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        x = nn.LayerNorm(epsilon=1e-5, dtype=jnp.float32, name="norm")(x.astype(jnp.float32))
        return nn.Dense(self.features, dtype=self.dtype, name="linear")(x.astype(self.dtype))


class MLP(nn.Module):
    """Linear -> GELU(erf) -> Linear: (..., D) -> (..., out)."""

    hidden: int
    out: int
    dtype: Any = jnp.float32
    zero_init_out: bool = False

    @nn.compact
    def __call__(self, x):
        x = nn.Dense(self.hidden, dtype=self.dtype, name="fc1")(x)
        x = gelu_exact(x)
        init = nn.initializers.zeros if self.zero_init_out else nn.initializers.lecun_normal()
        return nn.Dense(self.out, dtype=self.dtype, kernel_init=init, name="fc2")(x)


class AIMG(nn.Module):
    cfg: AIMGConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, A, V, P):
        c = self.cfg
        d_m = c.motion_dim
        e = self.param("horizon_embed", nn.initializers.normal(0.02), (c.num_queries, d_m))
        a = LNLinear(d_m, self.dtype, name="proj_a")(A).mean(axis=1)  # (B, d_m)
        p = LNLinear(d_m, self.dtype, name="proj_p")(P)  # (B, d_m)
        q = e[None].astype(jnp.float32) + (a + p)[:, None, :].astype(jnp.float32)  # (B, Hq, d_m)
        h = nn.LayerNorm(epsilon=1e-5, dtype=jnp.float32, name="refine_norm")(q)
        q = q + MLP(c.mlp_ratio * d_m, d_m, self.dtype, name="refine_mlp")(h.astype(self.dtype)).astype(jnp.float32)
        kv = LNLinear(d_m, self.dtype, name="proj_v")(V).astype(jnp.float32)  # (B, Nv, d_m)
        logits = jnp.einsum("bhd,bnd->bhn", q, kv) / math.sqrt(d_m)
        alpha = jax.nn.softmax(logits, axis=-1)
        ctx = jnp.einsum("bhn,bnd->bhd", alpha, kv)
        M = nn.LayerNorm(epsilon=1e-5, dtype=jnp.float32, name="out_norm")(q + ctx)
        return M.astype(self.dtype), logits, alpha
