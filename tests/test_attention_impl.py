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


@pytest.fixture(autouse=True)
def _float32_products_on_a_gpu(request):
    """The float32 checks here (every test not marked gpu) compare programs that must agree to
    ~1e-5, as they do on a CPU. A GPU computes float32 products in TF32 by default, XLA's and
    Triton's alike, ~1e-3 apart: run 34 found the Pallas check 0.3% off on an H200. So on a GPU
    they run with full float32 products; the bf16 checks marked gpu keep the default."""
    if ON_GPU and request.node.get_closest_marker("gpu") is None:
        with jax.default_matmul_precision("highest"):
            yield
    else:
        yield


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
@pytest.mark.parametrize("impl", ["cudnn", "pallas"])
def test_fused_attention_matches_xla_forward_and_grads(impl, scan):
    xla, cfg = _vit("xla", scan=scan)
    cud, _ = _vit(impl, scan=scan)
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


@pytest.mark.parametrize("t", [17, 16])
def test_odd_length_padding_is_exact(t):
    """The padding that lets cuDNN train on the ViT's odd token count (1 + g*g) changes nothing:
    padded + masked XLA attention equals plain XLA attention in values and gradients (on the
    GPU the same code runs with implementation='cudnn')."""
    from mw_jax.attention import self_attention

    keys = jax.random.split(jax.random.key(3), 4)
    q, k, v = (jax.random.normal(kk, (2, t, 2, 8), jnp.float32) for kk in keys[:3])
    w = jax.random.normal(keys[3], (2, t, 2, 8), jnp.float32)

    def loss(pad, q, k, v):
        return jnp.sum(self_attention(q, k, v, 8 ** -0.5, "xla", pad_odd=pad) * w)

    plain = jax.value_and_grad(lambda *a: loss(False, *a), argnums=(0, 1, 2))(q, k, v)
    padded = jax.value_and_grad(lambda *a: loss(True, *a), argnums=(0, 1, 2))(q, k, v)
    np.testing.assert_allclose(float(padded[0]), float(plain[0]), rtol=1e-5)
    for a, b in zip(plain[1], padded[1]):
        assert a.shape == b.shape == (2, t, 2, 8)
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)
    out = self_attention(q, k, v, 8 ** -0.5, "xla", pad_odd=True)
    assert out.shape == q.shape


def test_padding_without_the_mask_would_differ():
    """The check above can fail: an unmasked padded key (zeros) changes the softmax."""
    q, k, v = (jax.random.normal(kk, (1, 17, 2, 8)) for kk in jax.random.split(jax.random.key(4), 3))
    pad = ((0, 0), (0, 1), (0, 0), (0, 0))
    unmasked = jax.nn.dot_product_attention(*(jnp.pad(a, pad) for a in (q, k, v)), scale=8 ** -0.5)[:, :17]
    plain = jax.nn.dot_product_attention(q, k, v, scale=8 ** -0.5)
    assert float(jnp.max(jnp.abs(unmasked - plain))) > 1e-3


@pytest.mark.parametrize("t", [17, 64])
def test_pallas_flash_attention_equals_xla(t):
    """The Pallas flash-attention path (model.vision.attention_impl=pallas; on CPU through the
    Pallas interpreter, on a GPU compiled by Triton) pads T to its block multiple and masks the
    padding by segment ids: values and gradients equal XLA's attention. Block 16 keeps the
    interpreter fast; the padding logic is the same at the default 64."""
    from mw_jax.attention import pallas_self_attention

    keys = jax.random.split(jax.random.key(5), 4)
    q, k, v = (jax.random.normal(kk, (2, t, 2, 16), jnp.float32) for kk in keys[:3])
    w = jax.random.normal(keys[3], (2, t, 2, 16), jnp.float32)
    scale = 16 ** -0.5

    def loss(fn, q, k, v):
        return jnp.sum(fn(q, k, v) * w)

    xla = lambda q, k, v: jax.nn.dot_product_attention(q, k, v, scale=scale)  # noqa: E731
    pal = lambda q, k, v: pallas_self_attention(q, k, v, scale, block=16)  # noqa: E731
    ref = jax.value_and_grad(lambda *a: loss(xla, *a), argnums=(0, 1, 2))(q, k, v)
    got = jax.jit(jax.value_and_grad(lambda *a: loss(pal, *a), argnums=(0, 1, 2)))(q, k, v)
    np.testing.assert_allclose(float(got[0]), float(ref[0]), rtol=1e-5, atol=1e-5)
    for a, b in zip(ref[1], got[1]):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-5)
    if t % 16:  # the check can fail: without the segment mask the padded keys enter the softmax
        from jax.experimental.pallas.ops.gpu import attention as pa

        tp = 32
        padded = [jnp.pad(a, ((0, 0), (0, tp - t), (0, 0), (0, 0))) for a in (q, k, v)]
        sizes = pa.BlockSizes(block_q=16, block_k=16, block_q_dkv=16, block_kv_dkv=16, block_q_dq=16, block_kv_dq=16)
        unmasked = pa.mha(*padded, None, sm_scale=scale, block_sizes=sizes, interpret=True)[:, :t]
        assert float(jnp.max(jnp.abs(unmasked - xla(q, k, v)))) > 1e-3


def test_pallas_setting_runs_the_scanned_rematerialised_vit():
    """attention_impl='pallas' reaches the ViT inside nn.scan and remat: the tower's output equals
    the XLA tower's on the same parameters (float32, tiny config)."""
    xla, cfg = _vit("xla", dtype=jnp.float32, scan=True)
    pal, _ = _vit("pallas", dtype=jnp.float32, scan=True)
    x = jax.random.uniform(jax.random.key(2), (2, cfg.image_size, cfg.image_size, 3))
    params = xla.init(jax.random.key(0), x)
    np.testing.assert_allclose(np.asarray(jax.jit(pal.apply)(params, x)), np.asarray(xla.apply(params, x)),
                               rtol=1e-4, atol=1e-5)
    with pytest.raises(Exception, match="attention_impl must be"):
        load_config("tiny", ["model.vision.attention_impl=flash"])


def test_tower_padding_is_exact(monkeypatch):
    """InternViT's pad_odd (the default for cuDNN): one padded token for the whole tower, masked
    in every layer's attention and dropped at the end, gives the unpadded tower's output and
    parameter gradients (here with XLA attention, which takes the same key_value_seq_lengths;
    the scanned, rematerialised tower of the training configs)."""
    cfg = dataclasses.replace(load_config("tiny").model.vision, attention_impl="xla")
    assert (1 + cfg.grid ** 2) % 2 == 1  # an odd token count, so pad_odd pads
    x = jax.random.uniform(jax.random.key(6), (2, cfg.image_size, cfg.image_size, 3), jnp.float32)
    w = jax.random.normal(jax.random.key(7), (2, 1 + cfg.grid ** 2, cfg.hidden_size), jnp.float32)
    params = InternViT(cfg, jnp.float32, "dots", scan=True, pad_odd=False).init(jax.random.key(0), x)

    def value_and_grad(pad_odd):
        vit = InternViT(cfg, jnp.float32, "dots", scan=True, pad_odd=pad_odd)
        return jax.jit(jax.value_and_grad(lambda p: jnp.sum(vit.apply(p, x) * w)))(params)

    plain, padded = value_and_grad(False), value_and_grad(True)
    np.testing.assert_allclose(float(padded[0]), float(plain[0]), rtol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(plain[1]), jax.tree_util.tree_leaves(padded[1])):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)
    # the check can fail: the same padded tower without the key mask is off by far more than
    # the tolerance above (the padded key enters every real token's softmax)
    import mw_jax.vision as vision  # VisionAttention calls the name vision imports from mw_jax.attention

    real = vision.self_attention
    monkeypatch.setattr(vision, "self_attention",
                        lambda q, k, v, scale, impl=None, pad_odd=None, valid_len=None: real(q, k, v, scale, impl))
    leaked = value_and_grad(True)[0]
    assert abs(float(leaked) - float(plain[0])) > 1e-5 * abs(float(plain[0])), (float(leaked), float(plain[0]))


def _pads_in_scan_bodies(jaxpr, inside=False) -> int:
    from mw_jax.vision import _sub_jaxprs

    n = 0
    for eqn in jaxpr.eqns:
        n += int(inside and eqn.primitive.name == "pad")
        n += sum(_pads_in_scan_bodies(j, inside or eqn.primitive.name == "scan") for j in _sub_jaxprs(eqn.params))
    return n


def test_cudnn_tower_is_padded_once_not_in_every_layer(monkeypatch):
    """With cuDNN attention the scanned, rematerialised tower's gradient has no pad inside the
    layer scan (forward, recompute or backward): the tower pads once. With pad_odd=False each
    layer pads its q, k, v instead. Traced only (a CPU jax gets a cuDNN version to report)."""
    from jax._src.cudnn import fused_attention_stablehlo as fa

    if not ON_GPU:
        monkeypatch.setattr(fa, "check_cudnn_version", lambda: 91000)
    cfg = dataclasses.replace(load_config("tiny").model.vision, attention_impl="cudnn")
    x = jax.ShapeDtypeStruct((2, cfg.image_size, cfg.image_size, 3), jnp.float32)
    counts = {}
    for pad_odd in (None, False):
        vit = InternViT(cfg, jnp.bfloat16, "dots", scan=True, pad_odd=pad_odd)
        params = jax.eval_shape(vit.init, jax.random.key(0), x)
        grad = jax.grad(lambda p, x: jnp.sum(jnp.square(vit.apply(p, x).astype(jnp.float32))))
        counts[pad_odd] = _pads_in_scan_bodies(jax.make_jaxpr(grad)(params, x).jaxpr)
    assert counts[None] == 0 and counts[False] >= 3, counts


@pytest.mark.parametrize("use_bias", [True, False])
@pytest.mark.parametrize("widths", [(24, 24, 24), (24, 8, 8)], ids=["vit", "grouped_query"])
def test_fused_qkv_projection_has_the_three_denses_params_and_output(use_bias, widths):
    """The ViT's q/k/v (one width) and the decoder's (grouped-query: k, v narrower) as one product
    (mw_jax.attention.fused_projections): the params nn.Dense would create (names, shapes, the
    same values from the same key) and its outputs, with non-zero biases."""
    import flax.linen as nn

    from mw_jax.attention import fused_projections
    from mw_jax.vision import INIT_STD, dense

    class Fused(nn.Module):
        @nn.compact
        def __call__(self, x):
            return fused_projections(x, ("q_proj", "k_proj", "v_proj"), [(w,) for w in widths], jnp.float32, use_bias,
                                     nn.initializers.normal(INIT_STD))

    class Three(nn.Module):
        @nn.compact
        def __call__(self, x):
            return tuple(dense(w, jnp.float32, n, use_bias)(x) for w, n in zip(widths, ("q_proj", "k_proj", "v_proj")))

    x = jax.random.normal(jax.random.key(1), (2, 5, 16))
    pf, p3 = Fused().init(jax.random.key(0), x), Three().init(jax.random.key(0), x)
    jax.tree_util.tree_map(np.testing.assert_array_equal, pf, p3)  # same tree and values, or it raises
    assert set(pf["params"]) == {"q_proj", "k_proj", "v_proj"}
    assert ("bias" in pf["params"]["q_proj"]) == use_bias
    params = jax.tree_util.tree_map(lambda a: a + 0.1 * jax.random.normal(jax.random.key(2), a.shape), pf)
    outs = Fused().apply(params, x), Three().apply(params, x)
    assert [o.shape for o in outs[0]] == [(2, 5, w) for w in widths]
    for a, b in zip(*outs):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
