"""Motion-grounding loss (paper eq. motion_loss) and the arm-mask target mu_h.

  L_motion = 1 / (H log N_v) * sum_h KL(mu_h || alpha_h),   averaged over the batch.

alpha_h = softmax(logits_h) over the N_v visual tokens; computing the KL from the
logits with log_softmax keeps it finite when alpha has tiny entries.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def mask_to_target(fractions, epsilon: float = 1e-3):
    """Arm-pixel fractions per token cell (..., N_v) -> mu (..., N_v): + epsilon, sum to 1."""
    f = fractions.astype(jnp.float32) + epsilon
    return f / f.sum(axis=-1, keepdims=True)


def motion_kl_loss(logits, mu):
    """logits, mu (B, H, N_v) -> scalar  mean_b sum_h KL(mu_bh || softmax(logits_bh)) / (H log N_v)."""
    _, H, n_v = logits.shape
    log_alpha = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    mu = mu.astype(jnp.float32)
    kl = jnp.sum(jax.scipy.special.xlogy(mu, mu) - mu * log_alpha, axis=-1)  # (B, H)
    return jnp.mean(jnp.sum(kl, axis=-1)) / (H * math.log(n_v))
