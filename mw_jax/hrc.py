"""Horizon Residual Composer (paper Sec. 2.3, eqs. delta / composer_attn / gate / residual).

Inputs (B = batch):
  M  (B, H_q, d_m)  interaction tokens from AIMG
  A  (B, N_a, D)    action tokens (N_a == H_q: one action query per horizon)
  P  (B, d_p)       proprio embedding
Output:
  A' (B, N_a, D) = A - g * dA

  M~       = Proj_in(M)                         M projected to the HRC width (768)
  dm_h     = m~_h - m~_{h-1},  m~_0 := m~_1     so dm_1 = 0                  (delta)
  U        = MHA(Proj_m(dM), Proj_a(A), Proj_a(A))   8 heads, width 768     (composer_attn)
  dA       = Proj_o(U)            768 -> D, zero-initialised so A' = A at step 0
  g        = sigmoid(Proj_g(P))   a D-vector shared by the horizons          (gate)

Choices (DESIGN.md): Proj_in is a Linear d_m -> width applied before differencing;
Proj_m is a Linear on dM; the HRC-side Proj_a is LayerNorm + Linear (D -> width) and
independent of AIMG's; the MHA is the standard one with its own q/k/v/out
projections, and Proj_o follows it.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from mw_jax.aimg import LNLinear
from mw_jax.attention import MultiHeadAttention
from mw_jax.config import HRCConfig


def horizon_differences(m):
    """(B, H, C) -> (B, H, C) with row h = m_h - m_{h-1} and row 0 = 0."""
    prev = jnp.concatenate([m[:, :1], m[:, :-1]], axis=1)
    return m - prev


class HRC(nn.Module):
    cfg: HRCConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, M, A, P):
        c = self.cfg
        D = A.shape[-1]
        m = nn.Dense(c.width, dtype=self.dtype, name="proj_in")(M)
        dm = horizon_differences(m)
        q = nn.Dense(c.width, dtype=self.dtype, name="proj_m")(dm)
        kv = LNLinear(c.width, self.dtype, name="proj_a")(A)
        U = MultiHeadAttention(c.width, c.num_heads, self.dtype, name="mha")(q, kv)
        dA = nn.Dense(D, dtype=self.dtype, kernel_init=nn.initializers.zeros, name="proj_o")(U)
        g = jax.nn.sigmoid(nn.Dense(D, dtype=jnp.float32, name="proj_g")(P.astype(jnp.float32)))
        return (A.astype(jnp.float32) - g[:, None, :] * dA.astype(jnp.float32)).astype(A.dtype)
