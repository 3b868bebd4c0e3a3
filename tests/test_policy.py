"""The assembled policy on the tiny config: ablation variants, causality, gradients, bf16."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mw_jax.config import VARIANTS, apply_overrides, load_config
from mw_jax.policy import OBS_KEYS, MotionWeave, MotionWeavePolicy
from mw_jax.vlm import VLM, preprocess_images


def _policy(variant="aimg_hrc", **overrides):
    return MotionWeavePolicy(load_config(f"tiny:{variant}", overrides))


def _obs(batch):
    return {k: batch[k] for k in OBS_KEYS}


def _perturbed(params, scale=0.05):
    """Every leaf plus seeded noise. Drawn with numpy: a jax.random.normal per leaf compiled
    ~150 small programs, 8 s on 2 CPU cores the first time."""
    rng = np.random.default_rng(7)
    return jax.tree_util.tree_map(lambda x: np.asarray(x) + np.asarray(scale * rng.standard_normal(x.shape), x.dtype),
                                  params)


@pytest.mark.slow
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_parameter_learns_and_tiny_model_overfits(variant):
    """Each variant: (1) every parameter it builds gets a non-zero gradient; (2) on a fixed
    batch with fixed noise/tau the loss falls by >= 10x in 150 Adam steps."""
    pol = _policy(variant)
    params = jax.jit(pol.init)(jax.random.PRNGKey(0))
    batch = pol.fake_batch(4)
    rng = jax.random.PRNGKey(1)
    opt = optax.adam(3e-3)

    @jax.jit
    def step(p, s):
        (loss, m), g = jax.value_and_grad(pol.compute_loss, has_aux=True)(p, batch, rng)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, m, g

    state = opt.init(params)
    # zero-initialised layers (adaLN-Zero, Proj_o, the output layer) block gradients at init
    # by design; perturbed parameters make (1) check connectivity, not initial values
    grads = step(_perturbed(params), state)[3]
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    dead = [jax.tree_util.keystr(k) for k, g in flat if not np.any(np.asarray(g) != 0)]
    assert not dead, f"parameters with zero gradient: {dead}"

    params, state, first, _ = step(params, state)
    for _ in range(150):
        params, state, last, _ = step(params, state)
    assert float(last["loss"]) < float(first["loss"]) / 10, (first, last)
    if pol.cfg.model.use_aimg and pol.cfg.loss.motion_weight > 0:
        assert float(last["motion_loss"]) < float(first["motion_loss"]) / 2
    if not pol.cfg.model.use_aimg:
        assert float(last["motion_loss"]) == 0.0


def test_variants_switch_modules():
    keys = {v: set(jax.eval_shape(_policy(v).init, jax.random.PRNGKey(0))) for v in VARIANTS}
    assert keys["baseline"] == {"vlm", "proprio", "dit"}
    assert keys["aimg"] == {"vlm", "proprio", "dit", "aimg", "m_to_context"}
    assert keys["aimg_hrc"] == {"vlm", "proprio", "dit", "aimg", "hrc"}
    assert load_config("tiny:aimg_no_lmotion").loss.motion_weight == 0.0
    # horizon-query sweep: N_a = H_q queries, the chunk stays H = 4
    pol = _policy("aimg_hrc", **{"model.aimg.num_queries": 6})
    params = jax.jit(pol.init)(jax.random.PRNGKey(0))
    assert params["vlm"]["action_queries"].shape[0] == 6
    b = pol.fake_batch(2)
    assert b["motion_target"].shape == (2, 6, 16)
    out = jax.jit(pol.infer)(params, _obs(b), jax.random.PRNGKey(0))
    assert out["actions"].shape == (2, 4, 4) and out["attention"].shape == (2, 6, 16)


def test_causality_of_the_action_queries():
    """A sees every image and text token; nothing after a position changes its hidden state."""
    cfg = load_config("tiny")
    pol = MotionWeavePolicy(cfg)
    vlm = VLM(cfg.model, num_action_queries=4)
    b = pol.fake_obs(1, seed=3)
    pix = preprocess_images(b["image"], cfg.model.vision.image_size)
    params = vlm.init(jax.random.PRNGKey(0), pix, b["tokens"], b["token_mask"])["params"]
    run = jax.jit(lambda p, pix, t, m: vlm.apply({"params": p}, pix, t, m))
    base = run(params, pix, b["tokens"], b["token_mask"])
    L = b["tokens"].shape[1]
    text_positions = np.nonzero(b["token_mask"][0] & (b["tokens"][0] != cfg.model.image_token_id))[0]
    assert len(text_positions) > 2
    # every unpadded text token (before and after the image) reaches A
    for j in text_positions:
        t = b["tokens"].copy()
        t[0, j] = 7 + (t[0, j] - 6) % (cfg.model.decoder.vocab_size - 7)
        out = run(params, pix, t, b["token_mask"])
        assert np.abs(np.asarray(out["A"] - base["A"])).max() > 1e-6, f"A ignores text token {j}"
        later_image = j < 3  # image block sits at positions 3 .. 3 + N_v
        diff_v = np.abs(np.asarray(out["V"] - base["V"])).max()
        assert (diff_v > 1e-6) == later_image, f"token {j}: V changed={diff_v > 1e-6}"
    # every image patch reaches A: change one image quadrant at a time
    for sl in [(slice(0, 28), slice(0, 28)), (slice(28, 56), slice(28, 56))]:
        img = b["image"].copy()
        img[0, sl[0], sl[1]] = 255 - img[0, sl[0], sl[1]]
        out = run(params, preprocess_images(img, 56), b["tokens"], b["token_mask"])
        assert np.abs(np.asarray(out["A"] - base["A"])).max() > 1e-6
    # padded tokens are invisible
    t = b["tokens"].copy(); t[0, 0] = 99
    np.testing.assert_allclose(run(params, pix, t, b["token_mask"])["A"], base["A"], atol=1e-6)
    # the action queries come last: changing them leaves every earlier state (V) unchanged
    p2 = dict(params, action_queries=params["action_queries"] + 1.0)
    out = run(p2, pix, b["tokens"], b["token_mask"])
    np.testing.assert_array_equal(out["V"], base["V"])
    assert np.abs(np.asarray(out["A"] - base["A"])).max() > 1e-4
    # and query k never sees query k+1
    p3 = dict(params, action_queries=params["action_queries"].at[3].add(1.0))
    out = run(p3, pix, b["tokens"], b["token_mask"])
    np.testing.assert_array_equal(out["A"][:, :3], base["A"][:, :3])


def test_bf16_compute_with_fp32_params_is_finite():
    pol = _policy("aimg_hrc", **{"model.dtype": "bfloat16"})
    params = jax.jit(pol.init)(jax.random.PRNGKey(0))
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(params))
    batch = pol.fake_batch(2)
    loss_fn = jax.jit(jax.value_and_grad(pol.compute_loss, has_aux=True))
    (loss, m), g = loss_fn(_perturbed(params), batch, jax.random.PRNGKey(0))
    assert np.isfinite(float(loss)) and all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(g))
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(g))
    # bf16 really is used inside: the jaxpr of the loss contains bf16 dot products
    jaxpr = str(jax.make_jaxpr(pol.compute_loss)(params, batch, jax.random.PRNGKey(0)))
    assert "bf16" in jaxpr
    a = jax.jit(pol.sample_actions)(params, _obs(batch), jax.random.PRNGKey(0))
    assert a.dtype == jnp.float32 and np.isfinite(np.asarray(a)).all()


def test_sampling_is_deterministic_given_rng_and_uses_num_steps():
    pol = _policy()
    params = _perturbed(jax.jit(pol.init)(jax.random.PRNGKey(0)))
    obs = _obs(pol.fake_batch(3))
    f = jax.jit(pol.sample_actions, static_argnums=3)
    a1, a2 = f(params, obs, jax.random.PRNGKey(5), 10), f(params, obs, jax.random.PRNGKey(5), 10)
    np.testing.assert_array_equal(a1, a2)
    assert np.abs(np.asarray(f(params, obs, jax.random.PRNGKey(5), 2) - a1)).max() > 1e-6


def test_sampler_with_the_conditioning_hoisted_equals_stepping_the_velocity():
    """infer conditions the DiT once for all ten taus; the chunk is what ten calls of the
    training-time velocity (MotionWeave.velocity) give."""
    pol = _policy()
    params = _perturbed(jax.jit(pol.init)(jax.random.PRNGKey(0)))
    obs = _obs(pol.fake_batch(2))
    m = pol.cfg.model

    def stepped(params, obs, rng):
        context, P, _ = pol.model.apply({"params": params}, obs, method=MotionWeave.encode)
        x = jax.random.normal(rng, (2, m.action_horizon, m.action_dim), jnp.float32)
        for k in range(10):
            tau = jnp.full((2,), 1.0 - k * 0.1, jnp.float32)
            x = x - 0.1 * pol.model.apply({"params": params}, x, tau, context, P, method=MotionWeave.velocity)
        return x

    ref = jax.jit(stepped)(params, obs, jax.random.PRNGKey(5))
    out = jax.jit(pol.sample_actions)(params, obs, jax.random.PRNGKey(5))
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)
    stepwise = jax.jit(pol.sample_actions, static_argnums=(3, 4))(params, obs, jax.random.PRNGKey(5), 10, False)
    np.testing.assert_allclose(stepwise, ref, rtol=1e-5, atol=1e-5)
    assert np.abs(np.asarray(ref)).max() > 1e-2
