"""mw_jax.activations.gelu_exact: the erf GELU in float32, a closed-form backward."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mw_jax.activations import gelu_exact


def _autodiff_gelu(x):
    return jax.nn.gelu(x, approximate=False)


def _gelu_float64(x):
    x = np.asarray(x, np.float64)
    return x * 0.5 * (1.0 + np.vectorize(math.erf)(x / math.sqrt(2.0)))


def test_forward_matches_jax_gelu_and_float64_in_float32():
    x = jnp.linspace(-9.0, 9.0, 4001, dtype=jnp.float32)
    ours = np.asarray(jax.jit(gelu_exact)(x))
    assert ours.dtype == np.float32
    # 1 + erf loses the tail's relative accuracy (x < -4: |gelu| < 1e-4), not its absolute
    np.testing.assert_allclose(ours, _gelu_float64(x), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ours, np.asarray(jax.jit(_autodiff_gelu)(x)), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(gelu_exact(jnp.array([0.0, 9.0, -9.0])), [0.0, 9.0, 0.0])  # in float32


def test_bfloat16_forward_rounds_once_and_is_closer_than_jax_gelu():
    """In bfloat16 the output is the float32 GELU of the bf16 input rounded once: within half a
    bf16 step of float64 (and the float32 error), and no further from it on average than
    jax.nn.gelu's bf16 output (which rounds inside its erfc)."""
    x = (jax.random.normal(jax.random.key(0), (4, 33, 64), jnp.float32) * 3).astype(jnp.bfloat16)
    ours = jax.jit(gelu_exact)(x)
    assert ours.dtype == jnp.bfloat16
    ref = np.asarray(jax.jit(_autodiff_gelu)(x), np.float32)
    exact = _gelu_float64(np.asarray(x, np.float32))
    np.testing.assert_array_equal(np.asarray(ours, np.float32),
                                  np.asarray(gelu_exact(x.astype(jnp.float32)).astype(jnp.bfloat16), np.float32))
    half_ulp = 2.0 ** (np.floor(np.log2(np.maximum(np.abs(exact), 1e-30))) - 8)
    assert np.all(np.abs(np.asarray(ours, np.float32) - exact) <= half_ulp * 1.01 + 1e-6)
    assert np.mean(np.abs(np.asarray(ours, np.float32) - exact)) <= np.mean(np.abs(ref - exact))


def test_gradient_matches_autodiff_in_float32():
    # a wide range, tails included, and a weighted sum so each element's gradient is scaled
    x = jnp.linspace(-9.0, 9.0, 4001, dtype=jnp.float32)
    w = jax.random.normal(jax.random.key(1), x.shape)
    ours = jax.jit(jax.grad(lambda x: jnp.sum(w * gelu_exact(x))))(x)
    ref = jax.jit(jax.grad(lambda x: jnp.sum(w * _autodiff_gelu(x))))(x)
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-6)
    # and the closed form itself at a few points: Phi(x) + x phi(x)
    d = jax.grad(lambda x: jnp.sum(gelu_exact(x)))(jnp.array([0.0, 1.0, -1.0]))
    np.testing.assert_allclose(d, [0.5, 0.8413447 + 0.2419707, 0.1586553 - 0.2419707], rtol=1e-6)


def test_bfloat16_gradient_is_closer_to_float32_than_autodiffs():
    x32 = jax.random.normal(jax.random.key(2), (8192,), jnp.float32) * 2
    x16 = x32.astype(jnp.bfloat16)
    exact = jax.grad(lambda x: jnp.sum(_autodiff_gelu(x)))(x16.astype(jnp.float32))
    ours = jax.grad(lambda x: jnp.sum(gelu_exact(x).astype(jnp.float32)))(x16)
    ref = jax.grad(lambda x: jnp.sum(_autodiff_gelu(x).astype(jnp.float32)))(x16)
    assert ours.dtype == jnp.bfloat16
    err_ours = float(jnp.mean(jnp.abs(ours.astype(jnp.float32) - exact)))
    err_ref = float(jnp.mean(jnp.abs(ref.astype(jnp.float32) - exact)))
    assert err_ours < err_ref, (err_ours, err_ref)


def test_under_remat_vmap_and_jit():
    w = jax.random.normal(jax.random.key(3), (16, 32)) * 0.3
    x = jax.random.normal(jax.random.key(4), (5, 7, 16))

    def loss(act, policy):
        f = jax.checkpoint(lambda x: act(x @ w) @ w.T, policy=policy)
        return lambda x: jnp.sum(jax.vmap(f)(x) ** 2)

    for policy in (None, jax.checkpoint_policies.dots_with_no_batch_dims_saveable):
        ours = jax.jit(jax.grad(loss(gelu_exact, policy)))(x)
        ref = jax.jit(jax.grad(loss(_autodiff_gelu, policy)))(x)
        # float32 rounding of sums of magnitude ~100
        np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-6 * float(jnp.max(jnp.abs(ref))))
