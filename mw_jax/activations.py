"""Activations with a hand-written backward, where jax's own costs memory traffic on a GPU.

``gelu_exact(x)`` is ``jax.nn.gelu(x, approximate=False)`` (the erf GELU of InternViT's MLP, the
projector and AIMG): the same forward, bit for bit, and a ``custom_vjp`` whose backward is the
closed form

    d/dx [x Phi(x)] = Phi(x) + x phi(x),    Phi(x) = erfc(-x / sqrt 2) / 2,  phi(x) = exp(-x^2 / 2) / sqrt(2 pi)

computed in float32 from the saved input and cast back to its dtype. Autodiff of
``jax.nn.gelu`` instead differentiates ``x * erfc(-x / sqrt 2) / 2`` term by term in the input's
dtype. Compiled for an H200 (``bench/gpu_aot.py``), that backward has XLA keep the ``erfc`` term
and the scaled input as two extra (B, T, F) tensors between two fusions; the closed form is one
fusion that reads the input and the incoming gradient and writes the input's gradient (and the
recomputed activation the next matmul's weight gradient reads), which saves ~0.4 GB of HBM
traffic per ViT layer at the full config's batch 16 (docs/PERFORMANCE.md, "HBM traffic of the
step"). The gradient agrees with autodiff's to float32 rounding (tests/test_activations.py);
in bfloat16 it is the more accurate of the two, as it rounds once.

A ``custom_vjp`` function has no forward-mode derivative: ``jax.jvp`` through it raises. Nothing
in mw_jax takes one (training is reverse mode; sampling takes none).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


@jax.custom_vjp
def gelu_exact(x: jax.Array) -> jax.Array:
    """erf GELU, ``x * Phi(x)``, elementwise; any shape and floating dtype."""
    return jax.nn.gelu(x, approximate=False)


def _gelu_exact_fwd(x):
    return gelu_exact(x), x


def _gelu_exact_bwd(x, g):
    xf = x.astype(jnp.float32)
    cdf = 0.5 * jax.lax.erfc(-xf * _INV_SQRT2)
    pdf = jnp.exp(-0.5 * xf * xf) * _INV_SQRT_2PI
    return ((g.astype(jnp.float32) * (cdf + xf * pdf)).astype(x.dtype),)


gelu_exact.defvjp(_gelu_exact_fwd, _gelu_exact_bwd)
