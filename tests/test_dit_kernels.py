"""The DiT block's kernels, each a launch count of the GPU sampler (docs/PERFORMANCE.md, "The
DiT's launches") that must not change what the block computes:
- model.dit.attention_impl: the self-attention kernel is a setting that reaches
  jax.nn.dot_product_attention (cuDNN's fused attention on NVIDIA GPUs), with the same params;
- the self-attention's q/k/v as one product (MultiHeadAttention with x_kv=None);
- mw_jax.dit.layer_norm, the two-pass LayerNorm without params, against flax's.

The DiT is adaLN-Zero initialised (every gate and the output layer zero), so at init its
attention does not reach the velocity; the tests below draw every parameter at random first."""

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mw_jax.attention import MultiHeadAttention
from mw_jax.config import ConfigError, load_config
from mw_jax.dit import ActionDiT, layer_norm
from mw_jax.vision import CUDNN_ATTENTION_FWD, _sub_jaxprs

from bf16_error import assert_as_close_as_the_reference, relative_error  # noqa: E402

ON_GPU = jax.default_backend() == "gpu"
B, N_CTX = 2, 3  # 3 context tokens + the horizon's 4 action tokens: an odd sequence (7)


def _dit(impl, dtype=jnp.float32, scan=False):
    m = load_config("tiny").model
    cfg = dataclasses.replace(m.dit, attention_impl=impl)
    return ActionDiT(cfg, m.action_dim, m.action_horizon, dtype, "none", scan), m


def _inputs(m, seed=1):
    ks = jax.random.split(jax.random.key(seed), 4)
    return (jax.random.normal(ks[0], (B, m.action_horizon, m.action_dim)),
            jax.random.uniform(ks[1], (B,)),
            jax.random.normal(ks[2], (B, N_CTX, m.decoder.hidden_size)),
            jax.random.normal(ks[3], (B, m.proprio_dim)))


def _random_params(dit, args, seed=2):
    """Init, then every leaf redrawn N(0, 0.2): the gates and the output layer are non-zero."""
    params = dit.init(jax.random.key(0), *args)
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    return jax.tree_util.tree_unflatten(
        tree, [0.2 * jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves)])


@pytest.mark.parametrize("scan", [False, True])
def test_xla_kernel_matches_the_default_attention(scan):
    """"xla" (jax.nn.dot_product_attention) and None (attend) are the same function of the same
    params: velocities and parameter gradients agree in float32, scanned blocks or not."""
    ref, m = _dit(None, scan=scan)
    xla, _ = _dit("xla", scan=scan)
    args = _inputs(m)
    params = _random_params(ref, args)
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(
        jax.eval_shape(xla.init, jax.random.key(0), *args))

    def loss(dit, p):
        return jnp.mean(jnp.square(dit.apply(p, *args)))

    va, ga = jax.jit(jax.value_and_grad(lambda p: loss(ref, p)))(params)
    vb, gb = jax.jit(jax.value_and_grad(lambda p: loss(xla, p)))(params)
    assert float(va) > 1e-3  # the attention reaches the output
    np.testing.assert_allclose(float(vb), float(va), rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(ga), jax.tree_util.tree_leaves(gb)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-6)


def _count_eqns(jaxpr, name):
    return sum(eqn.primitive.name == name for eqn in jaxpr.eqns) + sum(
        _count_eqns(j, name) for eqn in jaxpr.eqns for j in _sub_jaxprs(eqn.params))


@pytest.mark.parametrize("scan", [False, True])
def test_cudnn_setting_reaches_every_block(monkeypatch, scan):
    """With "cudnn" each block's self-attention is cuDNN's fused forward (one per block; one in
    the scan's body when scanned); with None there is none. Traced only: on a CPU jax the
    cuDNN version check is answered for it."""
    from jax._src.cudnn import fused_attention_stablehlo as fa

    if not ON_GPU:
        monkeypatch.setattr(fa, "check_cudnn_version", lambda: 91000)
    counts = {}
    for impl in (None, "cudnn"):
        dit, m = _dit(impl, jnp.bfloat16, scan=scan)
        args = _inputs(m)
        params = jax.eval_shape(dit.init, jax.random.key(0), *args)
        counts[impl] = _count_eqns(jax.make_jaxpr(dit.apply)(params, *args).jaxpr, CUDNN_ATTENTION_FWD)
    assert counts == {None: 0, "cudnn": 1 if scan else m.dit.depth}, counts


def test_implementation_is_refused_where_it_does_not_apply():
    mha = MultiHeadAttention(8, 2, implementation="xla")
    x = jnp.ones((1, 4, 8))
    with pytest.raises(ValueError, match="self-attention"):
        mha.init(jax.random.key(0), x, jnp.ones((1, 5, 8)))
    with pytest.raises(ValueError, match="without a mask"):
        mha.init(jax.random.key(0), x, None, jnp.ones((1, 4, 4), bool))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_fused_self_attention_projection_is_the_three_projections(dtype):
    """x_kv=None (one product with the q/k/v kernels side by side) has the params that
    x_kv=x_q (three nn.DenseGeneral) has, the same values from the same key, and the same output;
    with biases drawn non-zero and a mask."""
    mha = MultiHeadAttention(16, 4, dtype)
    x = jax.random.normal(jax.random.key(1), (2, 5, 12))
    mask = jax.random.bernoulli(jax.random.key(2), 0.7, (2, 5, 5)).at[:, :, 0].set(True)
    fused = mha.init(jax.random.key(0), x)
    three = mha.init(jax.random.key(0), x, x)
    jax.tree_util.tree_map(np.testing.assert_array_equal, fused, three)  # (same tree, or it raises)
    assert set(fused["params"]) == {"query", "key", "value", "out"}
    params = _random_params(mha, (x,), seed=3)
    a = mha.apply(params, x, None, mask)
    b = mha.apply(params, x, x, mask)
    np.testing.assert_allclose(np.asarray(a, np.float32), np.asarray(b, np.float32),
                               rtol=1e-6 if dtype == jnp.float32 else 2e-2, atol=1e-6)


def test_config_checks_the_dit_kernel():
    with pytest.raises(ConfigError, match="model.dit.attention_impl must be"):
        load_config("tiny", ["model.dit.attention_impl=flash"])
    with pytest.raises(ConfigError, match="model.dit.attention_impl='cudnn' needs model.dtype"):
        load_config("tiny", ["model.dit.attention_impl=cudnn"])  # tiny computes in float32
    assert load_config("full", ["model.dit.attention_impl=cudnn"]).model.dit.attention_impl == "cudnn"


def _check_bf16_kernel(impl, spoil=None):
    """The DiT with ``impl`` in bfloat16 against attend in bfloat16, both measured from attend in
    float32 on the same (random) params (tests/bf16_error.py): the loss and every gradient.
    ``spoil`` (params -> params) alters what the ``impl`` side is given (the check's own test)."""
    truth_dit, m = _dit(None, jnp.float32)
    args = _inputs(m)
    params = _random_params(truth_dit, args)

    def value_and_grad(dit, p=params):
        return jax.jit(jax.value_and_grad(lambda p: jnp.mean(jnp.square(dit.apply(p, *args)))))(p)

    truth = value_and_grad(truth_dit)
    ref = value_and_grad(_dit(None, jnp.bfloat16)[0])
    got = value_and_grad(_dit(impl, jnp.bfloat16)[0], params if spoil is None else spoil(params))
    assert relative_error(ref[0], truth[0]) > 0  # bfloat16 really rounds here
    assert_as_close_as_the_reference(got[0], ref[0], truth[0], f"{impl} loss")
    assert_as_close_as_the_reference(got[1], ref[1], truth[1], f"{impl} grad ")


def test_xla_kernel_in_bf16_is_as_close_to_float32_as_attend():
    """The bf16 check the cuDNN kernel gets on a GPU, with the "xla" kernel: it runs here."""
    _check_bf16_kernel("xla")


def test_bf16_check_fails_for_attention_that_ignores_its_scores():
    """The check can fail: with every query kernel and bias zeroed (uniform attention weights,
    as a kernel that dropped q.k would give) it is refused, the loss already (on CPU a relative
    error of 0.60 against a bound of 0.02; the gradients' reach 1.9)."""
    def zero_queries(params):
        return jax.tree_util.tree_map_with_path(
            lambda path, a: a * 0 if "query" in jax.tree_util.keystr(path) else a, params)

    with pytest.raises(AssertionError, match="xla loss: relative error"):
        _check_bf16_kernel("xla", zero_queries)


@pytest.mark.gpu
@pytest.mark.skipif(not ON_GPU, reason="needs a CUDA device")
def test_cudnn_kernel_matches_the_default_on_a_gpu():
    """bfloat16 compute: cuDNN's fused attention as close to float32 attend, loss and gradients,
    as bfloat16 attend is (a per-leaf bound of 5% of the bf16 reference's norm failed on an H200,
    run 34: a leaf of norm ~0.02 was 0.0012 apart)."""
    _check_bf16_kernel("cudnn")


def test_layer_norm_matches_flax():
    """Against flax's nn.LayerNorm(use_scale=False, use_bias=False) (epsilon 1e-6), on rows with
    a large mean (where E[x^2] - E[x]^2 and the centred variance part ways most) and in bf16."""
    x = 3.0 * jax.random.normal(jax.random.key(0), (2, 7, 96)) + 20.0
    ref = nn.LayerNorm(epsilon=1e-6, use_scale=False, use_bias=False, dtype=jnp.float32)
    assert ref.init(jax.random.key(0), x) == {}
    for inp in (x, x.astype(jnp.bfloat16)):
        got = layer_norm(inp)
        assert got.dtype == jnp.float32 and got.shape == x.shape
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref.apply({}, inp.astype(jnp.float32))),
                                   rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(jnp.mean(layer_norm(x), -1)), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(jnp.var(layer_norm(x), -1)), 1.0, rtol=1e-4)
