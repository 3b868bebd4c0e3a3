"""Train-step options, all off by default: model.remat="dots_attn", train.cast_params="bf16_kernels",
train.mu_dtype="bfloat16" (their structure: tests/test_remat_attention.py for dots_attn).

The numerics test compiles the tiny policy's loss and gradients twice (bf16 compute, scanned towers
as in configs/full.py; the baseline variant without AIMG and HRC, which are never remat'd, halves
the compile time): today's defaults (remat none, no cast) and both options at once (remat dots_attn,
cast_params bf16_kernels). They agree bit for bit, which neither option could reach by a compensating
error of the other: remat only changes what is recomputed, and the early cast produces the same
bfloat16 values the modules would make. (One compile per option on its own would add ~7 s on 2 CPU
cores; both comparisons were exact when run separately.) Both compile with XLA's
``xla_allow_excess_precision`` off: by default XLA may skip a bfloat16 rounding where it fuses,
and where it does depends on the program, so two programs of the same math need not round alike.
With the closed-form GELU backward (mw_jax.activations) remat dots_attn alone then differs in the
ViT's gradients at ~1e-11; with every rounding kept, remat dots_attn, the cast and the DiT's
full remat each match the defaults bit for bit (checked one at a time, twenty-fifth session).
"""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.sharding import PartitionSpec as P

from mw_jax import param_cast
from mw_jax import sharding as shd
from mw_jax import training
from mw_jax.config import ConfigError, load_config
from mw_jax.policy import MotionWeavePolicy
from mw_jax.sharding import path_name

FAST_CPU_COMPILE = {"xla_backend_optimization_level": 0}
EXACT_CPU_COMPILE = {**FAST_CPU_COMPILE, "xla_allow_excess_precision": False}  # every bf16 rounding kept
BF16_SCANNED = ["model.dtype=bfloat16", "model.scan_layers=true"]
BF16 = np.dtype(jnp.bfloat16)


def _random_params(policy, seed=0):
    """Random float32 values of the policy's parameter shapes (no init compile; unlike the
    zero-initialised adaLN and output layers of a real init, every gradient is non-zero)."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    return jax.tree_util.tree_map(lambda s: jnp.asarray(rng.normal(size=s.shape) * 0.1, jnp.float32), shapes)


def _batch(policy):
    return {k: jnp.asarray(v) for k, v in policy.fake_batch(2, seed=0).items()}


# ----------------------------------------------------------------------------- config


def test_options_are_validated_by_name():
    cfg = load_config("tiny")
    assert (cfg.model.remat, cfg.train.mu_dtype, cfg.train.cast_params) == ("none", "float32", "none")
    ok = load_config("tiny", ["model.remat=dots_attn", "train.mu_dtype=bfloat16", "train.cast_params=bf16_kernels"])
    assert (ok.model.remat, ok.train.mu_dtype, ok.train.cast_params) == ("dots_attn", "bfloat16", "bf16_kernels")
    for item, match in (("model.remat=dots_attention", r"model.remat .*'dots_attn'.*got 'dots_attention'"),
                        ("train.mu_dtype=float16", r"train.mu_dtype must be 'float32' or 'bfloat16', got 'float16'"),
                        ("train.cast_params=all", r"train.cast_params must be 'none', 'bf16_kernels', "
                                                  r"'bf16_kernels_and_grads' or 'bf16_kernels_kept', got 'all'")):
        with pytest.raises(ConfigError, match=match):
            load_config("tiny", [item])
    with pytest.raises(ConfigError, match=r"train.state_layout='per_layer' needs model.scan_layers=true"):
        load_config("tiny", ["model.scan_layers=false", "train.state_layout=per_layer"])


def test_bench_refuses_overrides_its_own_flags_set():
    from bench import train_step

    assert train_step.parse_args(["--remat", "dots,dots_attn", "train.mu_dtype=bfloat16"]).remat == "dots,dots_attn"
    for item in ("model.remat=dots_attn", "train.batch_size=4"):
        with pytest.raises(SystemExit):
            train_step.parse_args([item])


# ----------------------------------------------------------------------------- mu_dtype


def test_bf16_first_moment_is_sharded_by_the_rules():
    cfg = load_config("tiny", ["train.mu_dtype=bfloat16"])
    policy = MotionWeavePolicy(cfg)
    rules = shd.fsdp_rules(min_size=256)  # as tests/test_sharding.py: tiny arrays are split too
    ts = training.make_train_step(policy, cfg, shd.make_mesh(2, 4), rules, FAST_CPU_COMPILE)
    rng = np.random.default_rng(0)
    params = jax.tree_util.tree_map(lambda s: rng.normal(size=s.shape).astype(np.float32), ts.state_shapes.params)
    state = ts.init_from_params(params, jax.random.PRNGKey(0))
    expected = shd.partition_specs(ts.state_shapes, ts.mesh, rules)
    expected = [_norm(s) for s in jax.tree_util.tree_leaves(expected.opt_state, is_leaf=lambda x: isinstance(x, P))]
    # what the step's update returns (abstractly: the step's out_shardings place it as the rules say)
    after = jax.eval_shape(ts.optimizer.update, state.params, state.opt_state, state.params)[1]
    for opt in (state.opt_state, ts.state_shapes.opt_state, after):
        adam = opt[1][0]  # chain(clip, adamw): adamw's scale_by_adam state
        assert {x.dtype for x in jax.tree_util.tree_leaves(adam.mu)} == {BF16}
        assert {x.dtype for x in jax.tree_util.tree_leaves(adam.nu)} == {np.dtype(np.float32)}
    # placement is what the rules say, for the bfloat16 moment as for the rest
    assert [_norm(x.sharding.spec) for x in jax.tree_util.tree_leaves(state.opt_state)] == expected
    assert _norm(state.opt_state[1][0].mu["vlm"]["decoder"]["embed_tokens"]["embedding"].sharding.spec) == ("fsdp",)
    default = jax.eval_shape(training.make_optimizer(load_config("tiny").train)[0].init, params)[1][0]
    assert {x.dtype for x in jax.tree_util.tree_leaves(default.mu)} == {np.dtype(np.float32)}


def test_bf16_first_moment_state_matches_optax_and_the_update_reads_it_rounded():
    """make_optimizer's bfloat16 first moment keeps optax.adamw(mu_dtype=bfloat16)'s state tree and
    stored values; its update is computed from the rounded moment (within bfloat16 rounding of
    optax's, not equal to it)."""
    cfg = load_config("tiny", ["train.mu_dtype=bfloat16", "train.weight_decay=0.1", "train.warmup_steps=0"])
    ours, schedule = training.make_optimizer(cfg.train)
    decay_mask = lambda params: jax.tree_util.tree_map(lambda x: x.ndim >= 2, params)  # noqa: E731
    ref = optax.chain(optax.clip_by_global_norm(cfg.train.grad_clip),
                      optax.adamw(schedule, weight_decay=0.1, mask=decay_mask, mu_dtype=jnp.bfloat16))
    rng = np.random.default_rng(0)
    params = {"w": jnp.asarray(rng.normal(size=(16, 8)), jnp.float32), "b": jnp.zeros((8,), jnp.float32)}
    s_ours, s_ref = ours.init(params), ref.init(params)
    assert jax.tree_util.tree_structure(s_ours) == jax.tree_util.tree_structure(s_ref)
    differs = False
    for _ in range(3):
        grads = jax.tree_util.tree_map(lambda p: jnp.asarray(rng.normal(size=p.shape) * 0.01, jnp.float32), params)
        u_ours, s_ours = jax.jit(ours.update)(grads, s_ours, params)
        u_ref, s_ref = jax.jit(ref.update)(grads, s_ref, params)
        for a, b in zip(jax.tree_util.tree_leaves(s_ours), jax.tree_util.tree_leaves(s_ref)):
            assert a.dtype == b.dtype
            np.testing.assert_allclose(np.asarray(a, np.float32), np.asarray(b, np.float32), rtol=1e-6)
        for a, b in zip(jax.tree_util.tree_leaves(u_ours), jax.tree_util.tree_leaves(u_ref)):
            # bfloat16 rounding of the moment (<= 2^-8 of it), on an update that weight decay can
            # cancel towards 0: bounded by the update's scale, not each element's
            np.testing.assert_allclose(a, b, rtol=0, atol=4e-3 * float(np.abs(b).max()))
            differs |= not np.array_equal(a, b)
    assert {x.dtype for x in jax.tree_util.tree_leaves(s_ours[1][0].mu)} == {BF16}
    assert differs  # the update reads the bfloat16 moment, not optax's float32 one


def test_bf16_first_moment_is_not_copied_at_the_step_entry():
    """The donated bfloat16 moment is overwritten in place: the compiled optimizer step has no
    entry-level copy of it. (optax's scale_by_adam, whose update reads the float32 moment while the
    cast overwrites the stored one, gets a copy of every moment from XLA on CPU: jax 0.10.2.)"""
    from bench.hlo_copies import entry_copies

    tx, _ = training.make_optimizer(load_config("tiny", ["train.mu_dtype=bfloat16"]).train)
    params = {"w": jnp.ones((64, 32)), "b": jnp.ones((32,))}

    def step(p, s, g):
        u, s = tx.update(g, s, p)
        return optax.apply_updates(p, u), s

    text = jax.jit(step, donate_argnums=(0, 1)).lower(params, jax.eval_shape(tx.init, params), params)
    copies = [c["operand"] for c in entry_copies(text.compile().as_text())]
    assert not [c for c in copies if "mu" in c], copies


def _norm(spec):
    spec = tuple(spec)
    while spec and spec[-1] is None:
        spec = spec[:-1]
    return spec


# ----------------------------------------------------------------------------- cast_params


def test_cast_on_use_mask_rules():
    bf = jnp.bfloat16

    def f(p, x):
        y = x @ p["once"].astype(bf)
        y = y + x @ p["twice"].astype(bf) + x @ p["twice"].astype(bf)  # cotangents summed: stays f32
        y = y + (x.astype(jnp.float32) @ p["f32"]).astype(bf)
        y = y + jax.checkpoint(lambda w: x @ w.astype(bf))(p["remat"])
        y = y + jax.jit(lambda w: x @ w.astype(bf))(p["jit"])
        y, _ = jax.lax.scan(lambda c, w: (c + x @ w.astype(bf), None), y, p["xs"])
        y, _ = jax.lax.scan(lambda c, _: (c + x @ p["const"].astype(bf), None), y, None, length=2)
        return y.sum(), p["returned"].astype(bf)

    w = jnp.zeros((4, 4), jnp.float32)
    p = {k: w for k in ("once", "twice", "f32", "remat", "jit", "const", "returned")}
    p.update(xs=jnp.zeros((3, 4, 4), jnp.float32), unused=w, int=jnp.zeros((4,), jnp.int32))
    mask = param_cast.cast_on_use_mask(f, p, jnp.zeros((2, 4), bf))
    cast = {k for k, m in mask.items() if m}
    assert cast == {"once", "remat", "jit", "xs", "returned"}, cast


def _scan_xs_dtypes(jaxpr):
    out = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan":
            first = param_cast.scan_loop_operands(eqn)
            out += [v.aval.dtype for v in eqn.invars[first:]]
    return out


def test_kept_copies_hold_the_masked_leaves_only():
    params = {"a": {"kernel": jnp.ones((2, 3)), "scale": jnp.ones(3)}, "b": {"bias": jnp.ones(2)}}
    mask = {"a": {"kernel": True, "scale": False}, "b": {"bias": False}}
    copies = param_cast.kept_copies(params, mask)
    assert jax.tree_util.tree_structure(copies) == jax.tree_util.tree_structure({"a": {"kernel": 0}})
    assert copies["a"]["kernel"].dtype == jnp.bfloat16
    merged = param_cast.with_kept_copies(params, copies)
    assert merged["a"]["kernel"].dtype == jnp.bfloat16 and merged["a"]["scale"].dtype == jnp.float32
    assert merged["b"]["bias"] is params["b"]["bias"]
    assert param_cast.kept_copies(params, jax.tree_util.tree_map(lambda _: False, mask)) is None
    with pytest.raises(KeyError, match="'c'"):
        param_cast.with_kept_copies(params, {"c": {"kernel": jnp.ones(1)}})
    with pytest.raises(ValueError, match=r"shape \(3, 2\) for a parameter of shape \(2, 3\)"):
        param_cast.with_kept_copies(params, {"a": {"kernel": jnp.ones((3, 2))}})


def test_cast_params_mask_of_the_tiny_policy():
    """What the model casts itself (kernels, embeddings, bf16 Dense biases, RMSNorm and layer scales)
    is cast; what it computes in float32 is not; and the cast happens before the scans."""
    policy = MotionWeavePolicy(load_config("tiny", [*BF16_SCANNED, "model.remat=dots_attn"]))
    params = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    batch = _batch(policy)
    key = jax.random.PRNGKey(0)
    mask = param_cast.cast_on_use_mask(policy.compute_loss, params, batch, key)
    by_name = {path_name(p): m for p, m in jax.tree_util.tree_flatten_with_path(mask)[0]}
    cast = ["vlm/vision/layers/attention/q_proj/kernel", "vlm/vision/layers/attention/q_proj/bias",
            "vlm/vision/layers/mlp/fc2/kernel", "vlm/vision/layers/lambda_1", "vlm/vision/patch_embedding/kernel",
            "vlm/vision/position_embedding", "vlm/projector/linear_1/kernel", "vlm/decoder/embed_tokens/embedding",
            "vlm/decoder/layers/self_attn/o_proj/kernel", "vlm/decoder/layers/mlp/down_proj/kernel",
            "vlm/decoder/layers/input_layernorm/scale", "vlm/decoder/norm/scale", "vlm/action_queries",
            "dit/blocks/attn/query/kernel", "dit/blocks/fc1/kernel", "hrc/mha/out/kernel", "aimg/proj_v/linear/kernel"]
    f32 = ["vlm/vision/layers/layernorm_before/scale", "vlm/vision/layers/layernorm_after/bias",
           "vlm/projector/layer_norm/scale", "proprio/fc1/kernel", "dit/block_adaln/kernel", "dit/time_fc1/kernel",
           "dit/action_out/kernel", "dit/action_pos", "hrc/proj_g/kernel", "aimg/horizon_embed"]
    assert {k: by_name[k] for k in cast + f32} == {**{k: True for k in cast}, **{k: False for k in f32}}

    def fwd(p):
        return policy.compute_loss(param_cast.cast_leaves(p, mask), batch, key)

    stacked_cast = sum(m for n, m in by_name.items() if "/layers/" in n or "/blocks/" in n)
    assert BF16 not in _scan_xs_dtypes(jax.make_jaxpr(lambda p: policy.compute_loss(p, batch, key))(params).jaxpr)
    assert _scan_xs_dtypes(jax.make_jaxpr(fwd)(params).jaxpr).count(BF16) == stacked_cast > 30

    f32_policy = MotionWeavePolicy(load_config("tiny", ["model.scan_layers=true"]))
    f32_mask = param_cast.cast_on_use_mask(f32_policy.compute_loss, params, batch, key)
    assert not any(jax.tree_util.tree_leaves(f32_mask))  # float32 compute: nothing to cast


def test_dots_attn_and_cast_params_keep_loss_and_gradients():
    base = [*BF16_SCANNED, "model.use_aimg=false", "model.use_hrc=false"]
    # the second variant also mixes policies by tower (model.dit.remat: tests/test_tower_remat.py)
    variants = {"defaults": [], "dots_attn+cast": ["model.remat=dots_attn", "model.dit.remat=full",
                                                   "train.cast_params=bf16_kernels"]}
    results = {}
    params = batch = None
    for name, overrides in variants.items():
        cfg = load_config("tiny", base + overrides)
        policy = MotionWeavePolicy(cfg)
        if params is None:
            params, batch = _random_params(policy), _batch(policy)
        grad_fn = jax.jit(training.make_grad_fn(policy, cfg), compiler_options=EXACT_CPU_COMPILE)
        results[name] = jax.device_get(grad_fn(params, batch, jax.random.PRNGKey(3)))
    (loss, _), grads = results["defaults"]
    (loss2, _), grads2 = results["dots_attn+cast"]
    assert np.isfinite(loss) and loss > 0
    assert float(loss2) == float(loss)
    assert jax.tree_util.tree_structure(grads2) == jax.tree_util.tree_structure(params)
    for p, a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(grads),
                       jax.tree_util.tree_leaves(grads2)):
        assert b.dtype == np.float32 and b.shape == p.shape
        assert np.abs(a).max() > 0  # random params: every leaf gets a gradient
        np.testing.assert_array_equal(b, a)


@pytest.mark.slow
def test_bf16_kernel_gradients_train_like_the_float32_ones():
    """train.cast_params=bf16_kernels_and_grads: the cast kernels' gradients are bfloat16 (in
    the stacked layout and, through the stacked loss's mask, in the per-layer one), and two
    steps reach bf16_kernels's state bit for bit (the float32 gradients there are those bfloat16
    values converted; the step converts them before the norm and AdamW, whose second moment
    would otherwise square them in bfloat16).

    bf16_kernels_kept, stacked and per-layer, reaches the same state through a save between
    the steps (to_saved drops the kept copies, from_saved casts them again), and its state's
    copies are the new masters cast, one for each leaf the mask casts, which the forward reads
    (zeroed, they change the loss)."""
    base = [*BF16_SCANNED, "model.use_aimg=false", "model.use_hrc=false", "model.scan_unroll=2",
            "train.weight_decay=1.0"]
    variants = {"cast": ["train.cast_params=bf16_kernels"],
                "grads": ["train.cast_params=bf16_kernels_and_grads"],
                "grads_per_layer": ["train.cast_params=bf16_kernels_and_grads", "train.state_layout=per_layer",
                                    "train.per_layer_min_size=1024"],
                "kept": ["train.cast_params=bf16_kernels_kept"],
                "kept_per_layer": ["train.cast_params=bf16_kernels_kept", "train.state_layout=per_layer",
                                   "train.per_layer_min_size=1024"]}
    mesh = shd.make_mesh(1, 1, jax.devices()[:1])
    rng = jax.random.PRNGKey(3)
    params = batches = None
    states, bf16_grads = {}, {}
    for name, overrides in variants.items():
        cfg = load_config("tiny", base + overrides)
        policy = MotionWeavePolicy(cfg)
        if params is None:
            params = _random_params(policy)
            batches = [policy.fake_batch(cfg.train.batch_size, seed=s) for s in (0, 1)]
        ts = training.make_train_step(policy, cfg, mesh, compiler_options=EXACT_CPU_COMPILE)
        state = ts.init_from_params(params, rng)
        fwd = training._StackedForward(policy, 1024) if "per_layer" in name else policy
        grads = jax.eval_shape(training.make_grad_fn(fwd, cfg), state.params, ts.shard(batches[0]), rng)[1]
        bf16_grads[name] = sum(g.dtype == BF16 for g in jax.tree_util.tree_leaves(grads))
        for i, b in enumerate(batches):
            if i and name.startswith("kept"):  # a save and a restore between the steps
                state = ts.from_saved(jax.device_put(jax.device_get(ts.to_saved(state)), ts.saved_shardings))
            state, _ = ts.step(state, ts.shard(b))
        if name.startswith("kept"):
            copies = jax.device_get(state.compute_params)
            leaves = jax.tree_util.tree_leaves(copies)
            assert len(leaves) == bf16_grads[name.replace("kept", "grads")]
            assert all(c.dtype == BF16 for c in leaves)
            params_now = jax.device_get(state.params)
            jax.tree_util.tree_map(np.testing.assert_array_equal, copies,
                                   param_cast.kept_copies(params_now, _kept_mask(params_now, copies)))
        else:
            assert state.compute_params is None
        states[name] = jax.device_get(ts.to_saved(state))
        if name == "kept":  # the forward reads the kept copies, not the masters
            losses = []
            for zeroed in (False, True):
                s = ts.from_saved(jax.device_put(states[name], ts.saved_shardings))
                if zeroed:
                    s = s.replace(compute_params=jax.tree_util.tree_map(jnp.zeros_like, s.compute_params))
                losses.append(float(ts.step(s, ts.shard(batches[0]))[1]["loss"]))
            assert losses[0] != losses[1]
    assert bf16_grads["cast"] == 0 and bf16_grads["grads"] > 30
    assert bf16_grads["grads_per_layer"] > bf16_grads["grads"]  # a layer's array each, for the large leaves
    assert bf16_grads["kept"] == bf16_grads["grads"] and bf16_grads["kept_per_layer"] == bf16_grads["grads_per_layer"]
    for name in ("grads", "grads_per_layer", "kept", "kept_per_layer"):
        assert states[name].compute_params is None
        jax.tree_util.tree_map(np.testing.assert_array_equal, states[name], states["cast"])


def _kept_mask(params, copies):
    """The bool tree shaped like ``params`` that is True where ``copies`` holds a leaf."""
    if isinstance(params, dict):
        return {k: _kept_mask(v, (copies or {}).get(k)) for k, v in params.items()}
    return copies is not None
