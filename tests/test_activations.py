"""mw_jax.activations.gelu_exact: jax.nn.gelu's forward, a closed-form backward."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mw_jax.activations import gelu_exact


def _autodiff_gelu(x):
    return jax.nn.gelu(x, approximate=False)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_forward_is_jax_gelu_bit_for_bit(dtype):
    x = jax.random.normal(jax.random.key(0), (4, 33, 64), jnp.float32).astype(dtype) * 3
    np.testing.assert_array_equal(np.asarray(jax.jit(gelu_exact)(x), np.float32),
                                  np.asarray(jax.jit(_autodiff_gelu)(x), np.float32))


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
