"""Activations with a hand-written backward, where jax's own costs memory traffic on a GPU.

``gelu_exact(x)`` is the erf GELU of InternViT's MLP, the projector and AIMG (torch's
``nn.GELU()``): ``x Phi(x)`` with ``Phi(x) = (1 + erf(x / sqrt 2)) / 2``, computed in float32 and
rounded once to x's dtype, with a ``custom_vjp`` whose backward is the closed form

    d/dx [x Phi(x)] = Phi(x) + x phi(x),    phi(x) = exp(-x^2 / 2) / sqrt(2 pi)

computed in float32 from the saved input and cast back to its dtype.

- The forward is ``jax.nn.gelu(x, approximate=False)`` to float32 rounding, not bit for bit:
  jax writes ``x * erfc(-x / sqrt 2) / 2`` in x's dtype, and XLA expands ``erfc`` into two
  polynomial branches, an exp and divisions. Compiled for an H200 (``bench/gpu_aot.py``), the
  ViT's bias add and that GELU are two kernels and a (B, T, F) tensor between them; ``erf`` is
  one rational polynomial, and the bias add and the GELU become one kernel (one launch and one
  (B, T, F) round trip less per ViT layer, forward and rematerialised forward alike;
  docs/PERFORMANCE.md, "The DiT's launches, and the GELU's forward"). In bfloat16 it is the
  more accurate of the two, as it rounds once (tests/test_activations.py).
- Autodiff of ``jax.nn.gelu`` differentiates ``x * erfc(-x / sqrt 2) / 2`` term by term in the
  input's dtype; on an H200 that backward keeps the ``erfc`` term and the scaled input as two
  extra (B, T, F) tensors between two fusions. The closed form is one fusion that reads the
  input and the incoming gradient and writes the input's gradient, which saves ~0.4 GB of HBM
  traffic per ViT layer at the full config's batch 16 (docs/PERFORMANCE.md, "HBM traffic of the
  step"). It agrees with autodiff's gradient to float32 rounding.

``1 + erf`` loses relative accuracy where Phi is tiny (x < -4): there the GELU is below 1e-4 in
magnitude and its float32 error below 1e-6, as in torch's erf form.

A ``custom_vjp`` function has no forward-mode derivative: ``jax.jvp`` through it raises. Nothing
in mw_jax takes one (training is reverse mode; sampling takes none).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


def _cdf(xf):
    """Phi(x) of a float32 x, through erf (one rational polynomial on a GPU, not erfc's two)."""
    return 0.5 + 0.5 * jax.lax.erf(xf * _INV_SQRT2)


@jax.custom_vjp
def gelu_exact(x: jax.Array) -> jax.Array:
    """erf GELU, ``x * Phi(x)``, elementwise in float32; any shape and floating dtype (returned)."""
    xf = x.astype(jnp.float32)
    return (xf * _cdf(xf)).astype(x.dtype)


def _gelu_exact_fwd(x):
    return gelu_exact(x), x


def _gelu_exact_bwd(x, g):
    xf = x.astype(jnp.float32)
    pdf = jnp.exp(-0.5 * xf * xf) * _INV_SQRT_2PI
    return ((g.astype(jnp.float32) * (_cdf(xf) + xf * pdf)).astype(x.dtype),)


gelu_exact.defvjp(_gelu_exact_fwd, _gelu_exact_bwd)
