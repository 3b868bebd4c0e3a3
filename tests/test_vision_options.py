"""model.vision.norm_backward and model.vision.qkv_product: two ways to lay out the ViT's
gradient for XLA's GPU fusions that keep the tower's params, values and gradients."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mw_jax.config import ConfigError, load_config
from mw_jax.vision import InternViT, layer_norm, layer_norm_saved_stats

ON_GPU = jax.default_backend() == "gpu"


@pytest.fixture(autouse=True)
def _float32_products():
    """Full float32 products on a GPU (TF32 by default there), as the CPU computes them."""
    with jax.default_matmul_precision("highest"):
        yield


def _ln_inputs(dtype):
    k = jax.random.split(jax.random.key(0), 4)
    # rows with a large mean and unequal spreads, where a wrong centring shows
    x = (3.0 + jax.random.normal(k[0], (3, 7, 64)) * jnp.linspace(0.2, 4.0, 7)[:, None]).astype(dtype)
    scale = 1.0 + 0.5 * jax.random.normal(k[1], (64,))
    bias = jax.random.normal(k[2], (64,))
    w = jax.random.normal(k[3], (3, 7, 64))
    return x, scale, bias, w


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_layer_norm_saved_stats_has_autodiffs_values_and_gradients(dtype):
    x, scale, bias, w = _ln_inputs(dtype)

    def loss(fn, out_dtype):
        return lambda x, s, b: jnp.sum(fn(x, s, b, 1e-6, out_dtype).astype(jnp.float32) * w)

    for out_dtype in (jnp.dtype(jnp.float32), jnp.dtype(jnp.bfloat16)):
        ref = jax.jit(jax.value_and_grad(loss(layer_norm, out_dtype), argnums=(0, 1, 2)))(x, scale, bias)
        got = jax.jit(jax.value_and_grad(loss(layer_norm_saved_stats, out_dtype), argnums=(0, 1, 2)))(x, scale, bias)
        # the same forward, to float32 rounding: on an H200 XLA fuses the bfloat16 rows' sum
        # differently around the custom VJP (1.4e-6 apart in run 42); bit-equal on the CPU
        np.testing.assert_allclose(np.asarray(got[0]), np.asarray(ref[0]), rtol=1e-5, atol=0)
        for g, r, primal in zip(got[1], ref[1], (x, scale, bias)):
            assert g.dtype == r.dtype == primal.dtype
            g, r = np.asarray(g, np.float32), np.asarray(r, np.float32)
            # dx is rounded to x's dtype: one bfloat16 ulp apart at most
            tol = (2.0 ** -7 if (g.shape == x.shape and dtype == jnp.bfloat16) else 2e-5) * np.abs(r).max()
            np.testing.assert_allclose(g, r, rtol=0, atol=tol)


def _vit(scan, **options):
    cfg = dataclasses.replace(load_config("tiny").model.vision, **options)
    return InternViT(cfg, dtype=jnp.float32, remat="none", scan=scan), cfg


@pytest.mark.parametrize("scan", [False, True], ids=["unscanned", "scanned"])
@pytest.mark.parametrize("options", [dict(norm_backward="saved_stats"), dict(qkv_product="separate"),
                                     dict(norm_backward="saved_stats", qkv_product="separate")],
                         ids=["norm", "qkv", "both"])
def test_vit_options_keep_the_params_outputs_and_gradients(scan, options):
    ref, cfg = _vit(scan)
    vit, _ = _vit(scan, **options)
    x = jax.random.uniform(jax.random.key(1), (2, cfg.image_size, cfg.image_size, 3))
    params = ref.init(jax.random.key(0), x)
    # the same tree and values from the same key (to an ulp: XLA's CPU build of the scanned init
    # rounds the normal draws as the surrounding program lets it)
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=0),
                           vit.init(jax.random.key(0), x), params)
    # non-trivial LayerNorm scales and biases (init has ones and zeros) and biases
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.key(2), len(leaves))
    params = jax.tree_util.tree_unflatten(tree, [a + 0.05 * jax.random.normal(k, a.shape) for a, k in zip(leaves, keys)])
    w = jax.random.normal(jax.random.key(3), ref.apply(params, x).shape)

    def loss(model):
        return jax.jit(jax.value_and_grad(lambda p: jnp.sum(model.apply(p, x) * w)))

    (a, ga), (b, gb) = loss(ref)(params), loss(vit)(params)
    np.testing.assert_allclose(float(b), float(a), rtol=1e-5)
    flat_a, flat_b = jax.tree_util.tree_leaves_with_path(ga), jax.tree_util.tree_leaves(gb)
    for (path, u), v in zip(flat_a, flat_b):
        u, v = np.asarray(u), np.asarray(v)
        np.testing.assert_allclose(v, u, rtol=0, atol=1e-4 * np.abs(u).max() + 1e-7,
                                   err_msg=jax.tree_util.keystr(path))


@pytest.mark.parametrize("key,value", [("model.vision.norm_backward", "fused"),
                                       ("model.vision.qkv_product", "saved_stats")])
def test_unknown_vision_options_are_refused_by_name(key, value):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.") + ".*" + value):
        load_config("tiny", [f"{key}={value}"])


@pytest.mark.gpu
@pytest.mark.skipif(not ON_GPU, reason="needs a CUDA device")
def test_vit_options_in_bfloat16_with_cudnn_attention_match_the_default():
    """The programs the benchmarks time (bfloat16, cuDNN's attention, XLA's GPU fusions of the
    custom VJP and the three products) against the default tower's: equal to bfloat16 rounding."""
    cfg = dataclasses.replace(load_config("tiny").model.vision, attention_impl="cudnn")
    ref = InternViT(cfg, dtype=jnp.bfloat16, remat="none", scan=True)
    vit = InternViT(dataclasses.replace(cfg, norm_backward="saved_stats", qkv_product="separate"),
                    dtype=jnp.bfloat16, remat="none", scan=True)
    x = jax.random.uniform(jax.random.key(1), (2, cfg.image_size, cfg.image_size, 3))
    params = ref.init(jax.random.key(0), x)

    def loss(model):
        return jax.jit(jax.value_and_grad(lambda p: jnp.mean(jnp.square(model.apply(p, x).astype(jnp.float32)))))

    with jax.default_matmul_precision("default"):
        (a, ga), (b, gb) = loss(ref)(params), loss(vit)(params)
    np.testing.assert_allclose(float(b), float(a), rtol=2e-2)
    for u, v in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
        np.testing.assert_allclose(np.asarray(v), np.asarray(u), rtol=0.1, atol=2e-3 * float(np.abs(u).max()) + 1e-6)
