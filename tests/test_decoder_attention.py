"""model.decoder.attention_impl: the decoder's rows are packed (valid tokens first) so that
jax.nn.dot_product_attention's plain causal mask, and so cuDNN's fused causal kernel, computes
what the masked attention does at every valid position."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mw_jax.config import ConfigError, load_config
from mw_jax.decoder import Qwen2Decoder
from mw_jax.vlm import position_ids_from_mask

ON_GPU = jax.default_backend() == "gpu"
# left padding of different lengths, no padding, and a hole in the middle (the packing must
# keep the valid tokens' order for any mask, not only for left padding)
MASK = np.array([[0, 0, 0, 1, 1, 1, 1, 1, 1, 1],
                 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
                 [0, 1, 1, 0, 0, 1, 1, 1, 0, 1]], bool)


def _decoder(impl, scan, dtype=jnp.float32):
    cfg = dataclasses.replace(load_config("tiny").model.decoder, attention_impl=impl)
    return Qwen2Decoder(cfg, dtype, remat="dots", scan=scan)


def _inputs(length=MASK.shape[1]):
    """The last ``length`` columns of MASK (an odd length is padded by the packed path)."""
    m = MASK[:, -length:]
    x = jax.random.normal(jax.random.key(1), m.shape + (load_config("tiny").model.decoder.hidden_size,))
    mask = jnp.asarray(m)
    return x, mask, position_ids_from_mask(mask), m


def _valid_loss(dec, params, x, mask, pos):
    h = dec.apply(params, x, mask, pos).astype(jnp.float32)
    return jnp.sum(jnp.where(mask[..., None], jnp.sin(h), 0.0))


@pytest.mark.parametrize("scan,length", [(False, 9), (True, 10)])  # odd: the appended row
def test_packed_causal_attention_equals_the_masked_one(scan, length):
    x, mask, pos, m = _inputs(length)
    ref, packed = _decoder(None, scan), _decoder("xla", scan)
    params = ref.init(jax.random.key(0), x, mask, pos)
    h_ref = np.asarray(jax.jit(ref.apply)(params, x, mask, pos))
    h_pk = np.asarray(jax.jit(packed.apply)(params, x, mask, pos))
    assert h_pk.shape == h_ref.shape
    np.testing.assert_allclose(h_pk[m], h_ref[m], rtol=1e-5, atol=1e-5)
    assert np.isfinite(h_pk).all()
    g_ref = jax.jit(jax.grad(lambda p, x: _valid_loss(ref, p, x, mask, pos), argnums=(0, 1)))(params, x)
    g_pk = jax.jit(jax.grad(lambda p, x: _valid_loss(packed, p, x, mask, pos), argnums=(0, 1)))(params, x)
    for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g_pk)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-5)


def test_causal_mask_without_the_packing_would_differ():
    """The check above can fail: on the unpacked rows a plain causal mask lets valid queries
    see the pads before them."""
    x, mask, pos, _ = _inputs()
    ref = _decoder(None, False)
    params = ref.init(jax.random.key(0), x, mask, pos)
    h_ref = np.asarray(ref.apply(params, x, mask, pos))
    everything_valid = jnp.ones_like(mask)  # the masked path with no key masked = plain causal
    h_causal = np.asarray(ref.apply(params, x, everything_valid, pos))
    assert not np.allclose(h_causal[MASK], h_ref[MASK], atol=1e-3)


def test_config_refuses_unknown_and_float32_cudnn():
    with pytest.raises(ConfigError, match="model.decoder.attention_impl"):
        load_config("tiny", ["model.decoder.attention_impl=flash"])
    with pytest.raises(ConfigError, match="needs model.dtype bfloat16"):
        load_config("tiny", ["model.decoder.attention_impl=cudnn"])
    assert load_config("tiny", ["model.decoder.attention_impl=xla"]).model.decoder.attention_impl == "xla"


@pytest.mark.skipif(ON_GPU, reason="checks the CPU refusal")
def test_cudnn_setting_reaches_jax():
    x, mask, pos, _ = _inputs()
    params = _decoder(None, False).init(jax.random.key(0), x, mask, pos)
    with pytest.raises(RuntimeError, match="cuDNN"):
        _decoder("cudnn", False, jnp.bfloat16).apply(params, x, mask, pos)


@pytest.mark.gpu
@pytest.mark.skipif(not ON_GPU, reason="needs a CUDA device")
@pytest.mark.parametrize("length", [10, 9])
@pytest.mark.parametrize("scan", [False, True])
def test_cudnn_decoder_matches_the_masked_one(scan, length):
    x, mask, pos, m = _inputs(length)
    ref, cud = _decoder(None, scan, jnp.bfloat16), _decoder("cudnn", scan, jnp.bfloat16)
    params = ref.init(jax.random.key(0), x, mask, pos)
    h_ref = np.asarray(jax.jit(ref.apply)(params, x, mask, pos), np.float32)
    h_cud = np.asarray(jax.jit(cud.apply)(params, x, mask, pos), np.float32)
    np.testing.assert_allclose(h_cud[m], h_ref[m], rtol=5e-2, atol=5e-2)
    g_ref = jax.jit(jax.grad(lambda p: _valid_loss(ref, p, x, mask, pos)))(params)
    g_cud = jax.jit(jax.grad(lambda p: _valid_loss(cud, p, x, mask, pos)))(params)
    for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g_cud)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0.1, atol=2e-3 * float(np.abs(a).max()) + 1e-6)
