"""AIMG, HRC, the motion loss and flow matching against plain numpy versions of the paper's equations."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mw_jax.aimg import AIMG
from mw_jax.config import AIMGConfig, DiTConfig, HRCConfig
from mw_jax.dit import ActionDiT
from mw_jax.flow import euler_sample, flow_matching_loss, interpolate, sample_tau
from mw_jax.hrc import HRC
from mw_jax.losses import mask_to_target, motion_kl_loss

B, NA, D, NV, DP = 3, 4, 24, 16, 10


def _np(tree):
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), tree)


def _perturb(params, seed=0, scale=0.1):
    """Give every leaf (zero-initialised ones too) random values so the test checks each."""
    rng = np.random.default_rng(seed)  # numpy: no small program compiled per leaf
    return jax.tree_util.tree_map(lambda x: np.asarray(x) + np.asarray(scale * rng.standard_normal(x.shape), x.dtype),
                                  params)


def ln(x, p, eps=1e-5):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def dense(x, p):
    return x @ p["kernel"] + p["bias"]


def gelu(x):
    from scipy.special import erf
    return 0.5 * x * (1 + erf(x / math.sqrt(2)))


def softmax(x):
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


@pytest.fixture(scope="module")
def inputs():
    rng = np.random.default_rng(0)
    return (rng.normal(size=(B, NA, D)).astype(np.float32), rng.normal(size=(B, NV, D)).astype(np.float32),
            rng.normal(size=(B, DP)).astype(np.float32))


def aimg_reference(p, A, V, P):
    d_m = p["horizon_embed"].shape[-1]
    lnlin = lambda x, q: dense(ln(x, q["norm"]), q["linear"])  # noqa: E731
    q = p["horizon_embed"][None] + lnlin(A, p["proj_a"]).mean(1)[:, None] + lnlin(P, p["proj_p"])[:, None]
    q = q + dense(gelu(dense(ln(q, p["refine_norm"]), p["refine_mlp"]["fc1"])), p["refine_mlp"]["fc2"])
    k = lnlin(V, p["proj_v"])
    alpha = softmax(np.einsum("bhd,bnd->bhn", q, k) / math.sqrt(d_m))
    m = ln(q + np.einsum("bhn,bnd->bhd", alpha, k), p["out_norm"])
    return m, alpha


def test_aimg_matches_paper_equations(inputs):
    A, V, P = inputs
    mod = AIMG(AIMGConfig(num_queries=4, motion_dim=8, mlp_ratio=2))
    params = _perturb(mod.init(jax.random.PRNGKey(0), A, V, P)["params"])
    M, logits, alpha = jax.jit(lambda p: mod.apply({"params": p}, A, V, P))(params)
    m_ref, a_ref = aimg_reference(_np(params), A.astype(np.float64), V.astype(np.float64), P.astype(np.float64))
    np.testing.assert_allclose(alpha, a_ref, atol=1e-5)
    np.testing.assert_allclose(M, m_ref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(alpha).sum(-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(jax.nn.softmax(logits), alpha, atol=1e-6)
    # horizons differ only through e_h: distinct queries give distinct attention
    assert np.abs(np.asarray(alpha[:, 0] - alpha[:, 1])).max() > 1e-4


def hrc_reference(p, M, A, P, heads):
    m = dense(M, p["proj_in"])
    dm = m - np.concatenate([m[:, :1], m[:, :-1]], 1)
    q = dense(dm, p["proj_m"])
    kv = dense(ln(A, p["proj_a"]["norm"]), p["proj_a"]["linear"])
    mha = p["mha"]
    proj = lambda x, w: np.einsum("bld,dhk->blhk", x, w["kernel"]) + w["bias"]  # noqa: E731
    qh, kh, vh = proj(q, mha["query"]), proj(kv, mha["key"]), proj(kv, mha["value"])
    w = softmax(np.einsum("bqhd,bkhd->bhqk", qh, kh) / math.sqrt(qh.shape[-1]))
    o = np.einsum("bhqk,bkhd->bqhd", w, vh)
    U = np.einsum("bqhd,hdo->bqo", o, mha["out"]["kernel"]) + mha["out"]["bias"]
    dA = dense(U, p["proj_o"])
    g = 1 / (1 + np.exp(-dense(P, p["proj_g"])))
    return A - g[:, None] * dA, dm


def test_hrc_matches_paper_equations(inputs):
    A, _, P = inputs
    M = np.random.default_rng(1).normal(size=(B, NA, 8)).astype(np.float32)
    mod = HRC(HRCConfig(width=12, num_heads=3))
    params = mod.init(jax.random.PRNGKey(0), M, A, P)["params"]
    # zero-initialised Proj_o: A' = A at init
    np.testing.assert_array_equal(jax.jit(lambda p: mod.apply({"params": p}, M, A, P))(params), A)
    params = _perturb(params)
    out = jax.jit(lambda p: mod.apply({"params": p}, M, A, P))(params)
    ref, dm = hrc_reference(_np(params), M.astype(np.float64), A.astype(np.float64), P.astype(np.float64), 3)
    np.testing.assert_allclose(out, ref, atol=1e-5)
    np.testing.assert_array_equal(dm[:, 0], 0.0)  # dm_1 = 0
    assert np.abs(np.asarray(out) - A).max() > 1e-3


def test_motion_loss_matches_kl_and_bounds():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(B, 4, NV)).astype(np.float32)
    mu = np.asarray(mask_to_target(rng.uniform(size=(B, 4, NV)) * (rng.uniform(size=(B, 4, NV)) > 0.6)))
    np.testing.assert_allclose(mu.sum(-1), 1.0, atol=1e-6)
    alpha = softmax(logits.astype(np.float64))
    ref = np.mean(np.sum(np.sum(mu * (np.log(mu) - np.log(alpha)), -1), -1)) / (4 * math.log(NV))
    got = jax.jit(motion_kl_loss)(logits, mu)
    np.testing.assert_allclose(got, ref, atol=1e-5)
    assert float(got) > 0
    # alpha == mu gives zero loss (logits = log mu)
    np.testing.assert_allclose(jax.jit(motion_kl_loss)(jnp.log(mu), mu), 0.0, atol=1e-6)
    # a one-hot target (exact zeros in mu) stays finite
    onehot = np.zeros((B, 4, NV), np.float32)
    onehot[..., 0] = 1.0
    assert np.isfinite(float(motion_kl_loss(logits, onehot)))


def test_euler_sampler_integrates_analytic_field():
    # dx/dtau = x  ->  x(0) = x(1) * exp(-1); Euler with dt: x(0) = x(1) * (1 - dt)^n
    x1 = jnp.array(np.random.default_rng(0).normal(size=(2, 4, 3)), jnp.float32)
    for n in (1, 10, 100):
        x0 = jax.jit(lambda x: euler_sample(lambda x, t: x, x, n))(x1)
        np.testing.assert_allclose(x0, x1 * (1 - 1 / n) ** n, rtol=1e-5)
    # the straight path of a known pair: v = noise - a integrates exactly from noise to a
    a = jnp.ones((2, 4, 3)) * 0.3
    x0 = jax.jit(lambda x: euler_sample(lambda x, t: x1 - a, x, 10))(x1)
    np.testing.assert_allclose(x0, a, atol=1e-5)
    # a field that depends on tau: v = 2 tau -> x(0) = x(1) - 1 (exact: Euler left sums 2*sum tau_k dt = 1.1)
    x0 = jax.jit(lambda x: euler_sample(lambda x, t: 2 * t[:, None, None] * jnp.ones_like(x), x, 10))(x1)
    np.testing.assert_allclose(x0, x1 - 1.1, atol=1e-5)


def test_flow_matching_targets():
    tau = sample_tau(jax.random.PRNGKey(0), 4096, 100)
    k = np.asarray(tau) * 100
    np.testing.assert_allclose(k, np.round(k), atol=1e-4)
    assert k.min() >= 1 and k.max() <= 100 and len(np.unique(np.round(k))) > 90
    a = jnp.ones((2, 4, 3)); n = jnp.zeros((2, 4, 3))
    x, u = interpolate(a, n, jnp.array([1.0, 0.0]))
    np.testing.assert_array_equal(x[0], n[0]); np.testing.assert_array_equal(x[1], a[1])
    np.testing.assert_array_equal(u, n - a)
    # one deterministic target a: the true field (x_tau - a) / tau (= noise - a) gives zero loss;
    # the zero field gives E[(noise - a)^2] = 1 + a^2
    a = jnp.full((256, 4, 3), 0.5)
    rng = jax.random.PRNGKey(0)
    true = flow_matching_loss(lambda x, t: (x - a) / t[:, None, None], a, rng)
    assert float(true) < 1e-9
    zero = flow_matching_loss(lambda x, t: jnp.zeros_like(x), a, rng)
    assert float(zero) == pytest.approx(1.25, abs=0.1)


@pytest.mark.parametrize("condition", ["prefix", "add", "cross"])
def test_dit_shapes_and_zero_init(condition):
    cfg = DiTConfig(depth=2, width=16, num_heads=2, mlp_ratio=2, condition=condition)
    dit = ActionDiT(cfg, action_dim=4, horizon=4)
    x = jnp.ones((2, 4, 4)); tau = jnp.array([0.3, 0.9]); ctx = jnp.ones((2, 8, 24)); P = jnp.ones((2, 10))
    params = jax.jit(dit.init)(jax.random.PRNGKey(0), x, tau, ctx, P)["params"]
    apply = jax.jit(lambda p: dit.apply({"params": p}, x, tau, ctx, P))
    v = apply(params)
    assert v.shape == (2, 4, 4)
    np.testing.assert_array_equal(v, 0.0)  # adaLN-Zero + zero output layer
    v = apply(_perturb(params))
    assert np.abs(np.asarray(v)).max() > 1e-3


def test_dit_conditions_every_step_at_once_as_it_would_step_by_step():
    """ActionDiT.condition on (S, B) taus gives, at each step, what (tau_k, P) alone gives, and
    denoise with that step's conditioning is the velocity __call__ computes (the sampler's
    hoisting, mw_jax.policy.infer, relies on both)."""
    cfg = DiTConfig(depth=3, width=16, num_heads=2, mlp_ratio=2)
    dit = ActionDiT(cfg, action_dim=4, horizon=4)
    x = jax.random.normal(jax.random.PRNGKey(1), (2, 4, 4))
    ctx = jax.random.normal(jax.random.PRNGKey(2), (2, 8, 24))
    P = jax.random.normal(jax.random.PRNGKey(3), (2, 10))
    taus = jnp.array([[1.0, 1.0], [0.7, 0.7], [0.2, 0.4]])  # (S=3, B=2)
    params = _perturb(jax.jit(dit.init)(jax.random.PRNGKey(0), x, taus[0], ctx, P)["params"])
    apply = jax.jit(lambda *a, method: dit.apply({"params": params}, *a, method=method), static_argnames="method")
    cond = apply(taus, P, method=ActionDiT.condition)
    assert cond["blocks"].shape == (3, 3, 2, 6 * 16) and cond["final"].shape == (3, 2, 2 * 16)
    for k in range(3):
        one = apply(taus[k], P, method=ActionDiT.condition)
        for name in ("blocks", "final"):
            np.testing.assert_allclose(cond[name][k], one[name], rtol=1e-6, atol=1e-6)
        v = apply(x, jax.tree_util.tree_map(lambda a: a[k], cond), ctx, method=ActionDiT.denoise)
        np.testing.assert_allclose(v, apply(x, taus[k], ctx, P, method=ActionDiT.__call__), rtol=1e-6, atol=1e-6)
    assert np.abs(np.asarray(cond["blocks"][0] - cond["blocks"][2])).max() > 1e-3  # tau matters
