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

from bf16_error import assert_as_close_as_the_reference, relative_error  # noqa: E402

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


def _valid_loss(dec, params, x, mask, pos, attend_mask=None):
    """A loss of the valid positions' outputs; the attention sees ``attend_mask`` (default: mask)."""
    h = dec.apply(params, x, mask if attend_mask is None else attend_mask, pos).astype(jnp.float32)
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


def _bf16_results(dec, params, x, mask, pos, m, attend_mask=None):
    """(h at the valid positions, grads of _valid_loss) of ``dec`` in float32 numpy; the
    attention sees ``attend_mask`` (default: the real mask), the loss the real one."""
    seen = mask if attend_mask is None else attend_mask
    h = np.asarray(jax.jit(dec.apply)(params, x, seen, pos), np.float32)[m]
    return h, jax.jit(jax.grad(lambda p: _valid_loss(dec, p, x, mask, pos, seen)))(params)


def _check_bf16_kernel(impl, scan, length, attend_mask=None):
    """The decoder with ``impl`` in bfloat16 against the masked bfloat16 decoder, both measured
    from the masked float32 one (tests/bf16_error.py): outputs at the valid positions and every
    parameter gradient."""
    x, mask, pos, m = _inputs(length)
    truth_dec = _decoder(None, scan)
    params = truth_dec.init(jax.random.key(0), x, mask, pos)
    truth = _bf16_results(truth_dec, params, x, mask, pos, m)
    ref = _bf16_results(_decoder(None, scan, jnp.bfloat16), params, x, mask, pos, m)
    got = _bf16_results(_decoder(impl, scan, jnp.bfloat16), params, x, mask, pos, m, attend_mask)
    assert relative_error(ref[0], truth[0]) > 0  # bfloat16 really rounds here
    assert_as_close_as_the_reference(got[0], ref[0], truth[0], f"{impl} output")
    assert_as_close_as_the_reference(got[1], ref[1], truth[1], f"{impl} grad ")


@pytest.mark.parametrize("scan,length", [(False, 9), (True, 10)])
def test_packed_bf16_decoder_is_as_close_to_float32_as_the_masked_one(scan, length):
    """The bf16 check the cuDNN kernel gets on a GPU, with the packed XLA path: it runs here."""
    _check_bf16_kernel("xla", scan, length)


def test_bf16_check_fails_for_a_wrong_mask():
    """The bound of _check_bf16_kernel is tight enough to catch the pads seen: the plain causal
    mask on the unpacked rows (everything valid) is refused, by the gradients (a relative error
    of ~0.50 against a bound of ~0.04; the outputs, mostly the residual stream, move ~1.2%,
    inside their bound)."""
    with pytest.raises(AssertionError, match="None grad .*relative error"):
        _check_bf16_kernel(None, False, MASK.shape[1], attend_mask=jnp.ones(MASK.shape, bool))


@pytest.mark.gpu
@pytest.mark.skipif(not ON_GPU, reason="needs a CUDA device")
@pytest.mark.parametrize("length", [10, 9])
@pytest.mark.parametrize("scan", [False, True])
def test_cudnn_decoder_matches_the_masked_one(scan, length):
    """cuDNN's fused causal kernel on the packed rows, bfloat16: as close to the float32 masked
    decoder as XLA's bfloat16 masked attention is (an elementwise bound failed on an H200 for
    every parametrisation, run 34: the two bf16 kernels round differently)."""
    _check_bf16_kernel("cudnn", scan, length)
