"""model.vision.attention_impl: the ViT's attention kernel is a setting that reaches
jax.nn.dot_product_attention (cuDNN's fused flash attention on NVIDIA GPUs)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mw_jax.config import load_config
from mw_jax.vision import InternViT

ON_GPU = jax.default_backend() == "gpu"


def _vit(impl, dtype=jnp.bfloat16, scan=False):
    cfg = load_config("tiny").model.vision
    return InternViT(dataclasses.replace(cfg, attention_impl=impl), dtype=dtype, remat="full", scan=scan), cfg


@pytest.mark.skipif(ON_GPU, reason="checks the CPU refusal")
def test_cudnn_setting_reaches_jax():
    """On a CPU-only jax, asking for cuDNN attention fails inside dot_product_attention
    (so the setting is not silently dropped); JAX's default and "xla" agree exactly."""
    vit, cfg = _vit("cudnn")
    x = jnp.zeros((1, cfg.image_size, cfg.image_size, 3), jnp.float32)
    with pytest.raises(RuntimeError, match="cuDNN"):
        vit.init(jax.random.key(0), x)
    ref, _ = _vit(None)
    params = ref.init(jax.random.key(0), x)
    xla, _ = _vit("xla")
    np.testing.assert_array_equal(np.asarray(ref.apply(params, x + 0.3), np.float32),
                                  np.asarray(xla.apply(params, x + 0.3), np.float32))


@pytest.mark.gpu
@pytest.mark.skipif(not ON_GPU, reason="needs a CUDA device")
@pytest.mark.parametrize("scan", [False, True])
def test_cudnn_attention_matches_xla_forward_and_grads(scan):
    xla, cfg = _vit("xla", scan=scan)
    cud, _ = _vit("cudnn", scan=scan)
    x = jax.random.uniform(jax.random.key(1), (2, cfg.image_size, cfg.image_size, 3))
    params = xla.init(jax.random.key(0), x)

    def loss(vit, p):
        return jnp.mean(jnp.square(vit.apply(p, x).astype(jnp.float32)))

    a, ga = jax.jit(jax.value_and_grad(lambda p: loss(xla, p)))(params)
    b, gb = jax.jit(jax.value_and_grad(lambda p: loss(cud, p)))(params)
    np.testing.assert_allclose(float(b), float(a), rtol=2e-2)
    for u, v in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
        np.testing.assert_allclose(np.asarray(v), np.asarray(u), rtol=0.1, atol=2e-3 * float(np.abs(u).max()) + 1e-6)


def test_converted_checkpoint_config_keeps_the_attention_setting():
    """--init-from derives the architecture from the checkpoint's config.json; the kernel
    choice is the run's, not the checkpoint's."""
    from mw_jax import weights

    base = load_config("full", ["model.vision.attention_impl=cudnn"]).model
    derived = weights.derive_model_config(weights.hf_config_dict(load_config("tiny").model), base=base)
    assert derived.vision.hidden_size == load_config("tiny").model.vision.hidden_size
    assert derived.vision.attention_impl == "cudnn"
