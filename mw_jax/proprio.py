"""Proprio encoder: S_t (B, proprio_dim) -> P (B, width) with Linear -> SiLU -> Linear.

S_t is the robot's own state only (hand xyz and gripper opening, optionally the previous
frame's), normalised by the dataset statistics before it reaches the model.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp


class ProprioEncoder(nn.Module):
    width: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, s):
        x = nn.Dense(self.width, dtype=jnp.float32, name="fc1")(s.astype(jnp.float32))
        return nn.Dense(self.width, dtype=jnp.float32, name="fc2")(nn.silu(x))
