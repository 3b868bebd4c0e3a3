"""model.scan_layers: scanned towers (nn.scan) compute what the unrolled ones compute, their
stacked params shard without splitting the layer axis, and the layouts convert both ways."""

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from mw_jax import scan, training
from mw_jax import sharding as shd
from mw_jax.config import load_config
from mw_jax.policy import MotionWeavePolicy

from adam_gradients import assert_same_gradients, first_moment  # noqa: E402
from random_params import random_params  # noqa: E402

FAST_CPU_COMPILE = {"xla_backend_optimization_level": 0}
NORM_BARRIERS = 6  # the train step's three norms (training.global_sum_of_squares), two barriers each
RULES = shd.fsdp_rules(min_size=256)


def _pair(*overrides, scanned=()):
    """(unscanned, scanned) tiny policies; ``scanned`` overrides the second only."""
    # lr 1e-5 as in test_sharding: Adam's first step is ~lr * sign(g), so a larger rate
    # turns float noise in near-zero gradients into parameter differences
    cu = load_config("tiny", ["train.learning_rate=1e-5", *overrides])
    cs = load_config("tiny", ["train.learning_rate=1e-5", "model.scan_layers=true", *overrides, *scanned])
    return MotionWeavePolicy(cu), MotionWeavePolicy(cs)


def _host(tree):
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


def test_stack_and_unstack_layers():
    tree = {"vision": {"layers_1": {"w": np.ones((2, 3))}, "layers_0": {"w": np.zeros((2, 3))}, "emb": np.ones(4)},
            "dit": {"block_0": {"b": np.arange(2.0)}, "block_1": {"b": np.arange(2.0) + 5}, "out": np.ones(1)}}
    st = scan.stack_layers(tree)
    assert st["vision"]["layers"]["w"].shape == (2, 2, 3) and np.all(st["vision"]["layers"]["w"][1] == 1)
    assert st["dit"]["blocks"]["b"].tolist() == [[0, 1], [5, 6]] and "block_0" not in st["dit"]
    assert st["vision"]["emb"].shape == (4,)
    back = scan.unstack_layers(st)
    jax.tree_util.tree_map(np.testing.assert_array_equal, back, tree)
    with pytest.raises(ValueError, match="not 0..1"):
        scan.stack_layers({"layers_0": {"w": np.ones(1)}, "layers_2": {"w": np.ones(1)}})


def test_split_stacks_moves_the_large_leaves_to_layers_and_join_stacks_inverts_it():
    tree = {"vit": {"layers": {"mlp": {"kernel": np.arange(60.0).reshape(3, 4, 5), "bias": np.ones((3, 5))},
                               "norm": np.ones((3, 4))}, "emb": np.ones(4)},
            "dit": {"blocks": {"k": np.ones((2, 100))}, "block_adaln": {"x": np.ones((2, 2))}}}
    mixed = scan.split_stacks(tree, min_size=20)
    assert set(mixed["vit"]) == {"emb", "layers", "layers_0", "layers_1", "layers_2"}
    kept = {"mlp": {"bias": tree["vit"]["layers"]["mlp"]["bias"]}, "norm": tree["vit"]["layers"]["norm"]}
    assert jax.tree_util.tree_structure(mixed["vit"]["layers"]) == jax.tree_util.tree_structure(kept)
    jax.tree_util.tree_map(np.testing.assert_array_equal, mixed["vit"]["layers"], kept)
    np.testing.assert_array_equal(mixed["vit"]["layers_2"]["mlp"]["kernel"], tree["vit"]["layers"]["mlp"]["kernel"][2])
    assert set(mixed["dit"]) == {"block_0", "block_1", "block_adaln"}  # the adaLN is no block
    assert set(scan.split_stacks(tree, min_size=1000)["dit"]) == {"blocks", "block_adaln"}
    split_all = scan.split_stacks(tree)
    jax.tree_util.tree_map(np.testing.assert_array_equal, split_all, scan.unstack_layers(tree))
    for layout in (mixed, split_all, tree):
        back = scan.join_stacks(layout)
        assert jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(tree)
        jax.tree_util.tree_map(np.testing.assert_array_equal, back, tree)
    clash = {"layers": {"w": np.ones((2, 3))}, "layers_0": {"w": np.ones(3)}, "layers_1": {"w": np.ones(3)}}
    with pytest.raises(ValueError, match="both hold"):
        scan.join_stacks(clash)


def test_scanned_init_has_the_stacked_layout_of_the_unrolled_params():
    pu, ps = _pair()
    su = jax.eval_shape(pu.init, jax.random.PRNGKey(0))
    ss = jax.eval_shape(ps.init, jax.random.PRNGKey(0))
    m = ps.cfg.model
    assert ss["vlm"]["vision"]["layers"]["mlp"]["fc1"]["kernel"].shape[0] == m.vision.num_layers
    assert ss["vlm"]["decoder"]["layers"]["mlp"]["up_proj"]["kernel"].shape[0] == m.decoder.num_layers
    assert jax.tree_util.tree_leaves(ss["dit"]["blocks"])[0].shape[0] == m.dit.depth
    as_shapes = lambda t: jax.tree_util.tree_map(lambda x: tuple(x.shape), t)  # noqa: E731
    assert as_shapes(ss) == as_shapes(scan.stack_layers(jax.tree_util.tree_map(
        lambda x: np.zeros(x.shape, x.dtype), su)))


@pytest.mark.slow
@pytest.mark.parametrize("remat", ["full"])  # the full config's policy (none: the same code path without nn.remat)
# 64: no loop left, the gradients behind a barrier, or (per_layer) the state one array a layer
@pytest.mark.parametrize("scan_unroll,layout", [(1, "stacked"), (64, "stacked"), (64, "per_layer")])
def test_scanned_sharded_step_equals_the_unrolled_single_device_step(remat, scan_unroll, layout):
    """One AdamW step of the scanned model on a 2x4 mesh == the unrolled model's on 1 device
    (fp32, <= 1e-5), from the same random parameters (a real init zeroes the DiT's and HRC's
    gradients, tests/random_params.py); the layer axis of every stacked leaf is whole. With
    the scans unrolled too (scan_unroll=64), the sharded step's gradients pass the optimisation
    barrier of training.stacks_unrolled_grads; with train.state_layout=per_layer every leaf is
    one array a layer on the mesh, placed by the rules the unrolled layers' names get."""
    pu, ps = _pair(f"model.remat={remat}", scanned=[f"model.scan_unroll={scan_unroll}",
                                                      f"model.dit.scan_unroll={scan_unroll}",
                                                      f"train.state_layout={layout}", "train.per_layer_min_size=0"])
    batch = pu.fake_batch(pu.cfg.train.batch_size, seed=0)
    ts_u = training.make_train_step(pu, pu.cfg, shd.make_mesh(1, 1, jax.devices()[:1]), RULES, FAST_CPU_COMPILE)
    mesh = shd.make_mesh(2, 4)
    ts_s = training.make_train_step(ps, ps.cfg, mesh, RULES, FAST_CPU_COMPILE)
    params_u = random_params(pu)
    rng = jax.random.PRNGKey(1)
    state_u, met_u = ts_u.step(ts_u.init_from_params(params_u, rng), ts_u.shard(batch))
    state_s, met_s = ts_s.step(ts_s.init_from_params(scan.stack_layers(params_u), rng), ts_s.shard(batch))
    saved_s = ts_s.to_saved(state_s)  # the policy's stacked layout (state_s itself when stacked)
    for k in ("loss", "act_loss", "motion_loss", "grad_norm"):  # grad_norm ~30 here: relative
        assert abs(float(met_u[k]) - float(met_s[k])) <= 1e-5 * max(1.0, abs(float(met_u[k]))), k
    # the gradients themselves, leaf by leaf
    assert_same_gradients(scan.stack_layers(_host(first_moment(state_u))), _host(first_moment(saved_s)))
    want = scan.stack_layers(_host(state_u.params))
    got = _host(saved_s.params)
    diff = jax.tree_util.tree_map(lambda a, b: float(np.max(np.abs(a - b))), want, got)
    assert max(jax.tree_util.tree_leaves(diff)) <= 1e-5

    named = [(shd.path_name(p), x) for p, x in jax.tree_util.tree_flatten_with_path(state_s.params)[0]]
    if layout == "per_layer":
        per_layer = [x for n, x in named if "/layers_0/" in n or "/block_0/" in n]
        assert not [n for n, _ in named if shd.STACKED_NAME.search(n)] and len(per_layer) > 10
        assert sum(any(a is not None for a in x.sharding.spec) for x in per_layer) > 3  # FSDP
        return
    stacked = [(n, x) for n, x in named if shd.STACKED_NAME.search(n)]
    assert len(stacked) > 20
    assert all(x.sharding.spec == P() or x.sharding.spec[0] is None for _, x in stacked)
    assert sum(any(a is not None for a in x.sharding.spec) for _, x in stacked) > 10  # the rest is FSDP


def _noise(policy, batch, rng):
    """The sampler's starting noise: what ``infer`` returns when the velocity is zero."""
    shapes = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    zero = jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype), shapes)
    return np.asarray(jax.jit(policy.infer)(zero, batch, rng)["actions"])


def test_scanned_policy_samples_what_the_unrolled_one_samples():
    """From random parameters (a real init's velocity is 0, so the sampler would return its
    noise on both sides), the scanned towers and DiT sample the unrolled ones' actions."""
    pu, ps = _pair()
    params_u = random_params(pu)
    obs = pu.fake_batch(2, seed=3)
    iu = jax.jit(pu.infer)(params_u, obs, jax.random.PRNGKey(5))
    is_ = jax.jit(ps.infer)(scan.stack_layers(params_u), obs, jax.random.PRNGKey(5))
    assert np.max(np.abs(np.asarray(iu["actions"]) - _noise(pu, obs, jax.random.PRNGKey(5)))) > 1e-2
    np.testing.assert_allclose(np.asarray(is_["actions"]), np.asarray(iu["actions"]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(is_["attention"]), np.asarray(iu["attention"]), atol=1e-6)


def test_unrolled_scans_and_euler_loop_sample_the_same_with_no_loop_left():
    """The latency knobs (model.scan_unroll, model.dit.scan_unroll, model.euler_unroll) keep the
    scanned parameter layout and the values, and leave no while loop in the sampling program
    (the loop is what keeps XLA's default CUDA-graph capture out); partial unrolling keeps one."""
    pu, ps = _pair()
    params = scan.stack_layers(random_params(pu))  # a real init's velocity is 0: see random_params.py
    obs = ps.fake_batch(2, seed=3)
    knobs = ["model.scan_layers=true", "model.euler_unroll=true"]
    cfg = load_config("tiny", [*knobs, "model.scan_unroll=64", "model.dit.scan_unroll=64"])
    half = load_config("tiny", [*knobs, "model.scan_unroll=1", "model.dit.scan_unroll=64"])
    pr, ph = MotionWeavePolicy(cfg), MotionWeavePolicy(half)
    assert jax.tree_util.tree_structure(jax.eval_shape(pr.init, jax.random.PRNGKey(0))) == \
        jax.tree_util.tree_structure(params)

    lowered = {}

    def hlo(pol):
        lowered[pol] = jax.jit(pol.infer).lower(params, obs, jax.random.PRNGKey(5))
        return lowered[pol].as_text()

    def loops(text):
        return text.count("stablehlo.while")

    # the noise draw's own loop (threefry's rounds) is all that is left when everything unrolls
    rng_loops = loops(jax.jit(lambda r: jax.random.normal(r, (2, 4, 4))).lower(jax.random.PRNGKey(5)).as_text())
    assert loops(hlo(pr)) == rng_loops
    assert loops(hlo(ph)) == rng_loops + 2  # the ViT's and the decoder's scans
    assert loops(hlo(ps)) == rng_loops + 4  # + the DiT's scan and the Euler loop
    ref = lowered[ps].compile(FAST_CPU_COMPILE)(params, obs, jax.random.PRNGKey(5))
    out = lowered[pr].compile(FAST_CPU_COMPILE)(params, obs, jax.random.PRNGKey(5))
    assert np.max(np.abs(np.asarray(ref["actions"]) - _noise(pu, obs, jax.random.PRNGKey(5)))) > 1e-2
    np.testing.assert_allclose(np.asarray(out["actions"]), np.asarray(ref["actions"]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(out["attention"]), np.asarray(ref["attention"]), atol=1e-6)
    with pytest.raises(Exception, match="model.dit.scan_unroll must be an integer >= 1"):
        load_config("tiny", ["model.dit.scan_unroll=0"])


def test_unrolled_config_initialises_with_the_scanned_program_and_values():
    """policy.init ignores the unroll knobs: an unrolled config's init program is the scanned
    one, loops and all (on an H100 the unrolled init took 112.8 s against 11.2 s, run 33), and
    its params are what the unrolled module's own init draws (<= 1e-6: the same random draws,
    rounded in other fusions), so nothing but time changes."""
    knobs = ["model.scan_layers=true", "model.euler_unroll=true"]
    ps = MotionWeavePolicy(load_config("tiny", knobs[:1]))
    pr = MotionWeavePolicy(load_config("tiny", [*knobs, "model.scan_unroll=64", "model.dit.scan_unroll=64"]))
    rng = jax.random.PRNGKey(7)
    text_s, text_r = (jax.jit(p.init).lower(rng).as_text() for p in (ps, pr))
    assert text_s.count("stablehlo.while") >= 3  # the ViT's, the decoder's and the DiT's scans
    assert text_r == text_s
    obs = {k: jax.numpy.asarray(v) for k, v in pr.fake_obs(1).items()}
    m = pr.cfg.model
    x = jax.numpy.zeros((1, m.action_horizon, m.action_dim))
    direct = jax.jit(lambda r: pr.model.init(r, obs, x, jax.numpy.ones((1,)))["params"])
    assert direct.lower(rng).as_text().count("stablehlo.while") < text_s.count("stablehlo.while")
    diff = jax.tree_util.tree_map(lambda a, b: float(np.max(np.abs(np.asarray(a) - np.asarray(b)))),
                                  direct(rng), pr.init(rng))
    assert max(jax.tree_util.tree_leaves(diff)) <= 1e-6  # the same draws (float rounding aside)


@pytest.mark.slow
def test_unrolled_scans_train_the_same_step_with_no_layer_loop():
    """The train step with the towers' and the DiT's scans unrolled (model.scan_unroll and
    model.dit.scan_unroll >= depth, bench/short.sh's best_unrolled) is the scanned step: same
    parameter layout, one AdamW step to the same parameters and metrics (fp32, <= 1e-5), and
    no while loop over layers in its program. Only the unrolled step puts its gradients behind
    an optimisation barrier (training.stacks_unrolled_grads), and the values show it is one."""
    base = ["train.learning_rate=1e-5", "model.scan_layers=true", "model.remat=dots_attn"]
    ps = MotionWeavePolicy(load_config("tiny", base))
    pr = MotionWeavePolicy(load_config("tiny", [*base, "model.scan_unroll=64", "model.dit.scan_unroll=64"]))
    params = scan.stack_layers(random_params(MotionWeavePolicy(load_config("tiny", base[:1]))))
    batch = ps.fake_batch(ps.cfg.train.batch_size, seed=0)
    mesh = shd.make_mesh(1, 1, jax.devices()[:1])
    rng = jax.random.PRNGKey(1)
    out = {}
    for name, pol in (("scanned", ps), ("unrolled", pr)):
        ts = training.make_train_step(pol, pol.cfg, mesh, RULES, FAST_CPU_COMPILE)
        state = ts.init_from_params(params, rng)
        text = ts.step.lower(state, ts.shard(batch)).as_text()
        counts = text.count("stablehlo.while"), text.count("stablehlo.optimization_barrier")
        new_state, metrics = ts.step(state, ts.shard(batch))
        out[name] = counts, _host(new_state.params), {k: float(v) for k, v in metrics.items()}
    ((loops_s, barriers_s), params_s, met_s), ((loops_r, barriers_r), params_r, met_r) = out["scanned"], out["unrolled"]
    assert loops_s - loops_r == 6  # the ViT's, the decoder's and the DiT's scans, forward and backward
    # the gradients' barrier, in the unrolled step only: one more than with it off (the unrolled
    # remat bodies keep their CSE barriers, mw_jax.scan.scanned_blocks, which the rolled ones drop)
    off = training.make_train_step(pr, pr.cfg, mesh, RULES, FAST_CPU_COMPILE, grads_barrier=False)
    state = off.init_from_params(params, rng)
    barriers_off = off.step.lower(state, off.shard(batch)).as_text().count("stablehlo.optimization_barrier")
    assert barriers_r == barriers_off + 1, (barriers_r, barriers_off)
    # the scanned step's barriers are its norms': grad_norm, the clip's and param_norm, two each
    # (training.global_sum_of_squares; XLA computes the gradients' once)
    assert barriers_s == NORM_BARRIERS and barriers_off > NORM_BARRIERS, (barriers_s, barriers_off)
    for k in ("loss", "act_loss", "motion_loss", "grad_norm"):
        assert abs(met_s[k] - met_r[k]) <= 1e-5 * max(1.0, abs(met_s[k])), k
    assert jax.tree_util.tree_structure(params_s) == jax.tree_util.tree_structure(params_r)
    moved = jax.tree_util.tree_map(lambda a, b: float(np.max(np.abs(a - b))), params_s, _host(params))
    assert max(jax.tree_util.tree_leaves(moved)) > 1e-7  # the step moved the parameters
    diff = jax.tree_util.tree_map(lambda a, b: float(np.max(np.abs(a - b))), params_s, params_r)
    assert max(jax.tree_util.tree_leaves(diff)) <= 1e-5


def _stacks_concatenated(hlo_text: str, stacked_params) -> list[str]:
    """The result types of the concatenates in an HLO module's text that build an array of a
    stacked parameter's float32 shape (a stack's gradient assembled from its layers')."""
    import re

    shapes = {"f32[" + ",".join(map(str, x.shape)) + "]"
              for path, x in jax.tree_util.tree_leaves_with_path(stacked_params)
              if shd.STACKED_NAME.search(jax.tree_util.keystr(path, simple=True, separator="/"))}
    found = re.findall(r"= (f32\[[\d,]*\])\{[^}]*\} concatenate\(", hlo_text)
    return [t for t in found if t in shapes]


@pytest.mark.slow
def test_per_layer_state_trains_the_stacked_step_and_saves_the_stacked_layout(tmp_path):
    """train.state_layout=per_layer: the scanned towers' parameters and Adam moments held one
    array per layer between steps. Two steps (weight decay on) reach the stacked state's
    parameters, moments and metrics (fp32, <= 1e-6); the state has no stacked leaf; with the
    scans unrolled the compiled step concatenates no layer stack, where the stacked step's
    gradients do (one operand a layer), and needs no barrier; and a checkpoint written through
    ``to_saved`` holds the policy's stacked layout, which restores into the step's."""
    from mw_jax import checkpoint
    from mw_jax.export import check_params_match, param_shapes

    # lr 1e-5 as in _pair; weight decay 1.0 moves each decayed leaf by ~2e-5 of itself in the
    # two steps, which the 1e-6 tolerance sees, should the two layouts decay different leaves
    base = ["train.learning_rate=1e-5", "train.weight_decay=1.0", "model.scan_layers=true",
            "model.scan_unroll=64", "model.dit.scan_unroll=64"]
    cfg_s = load_config("tiny", base)
    # every leaf one array a layer (the tiny config's leaves are all under the default 65536)
    cfg_p = load_config("tiny", [*base, "train.state_layout=per_layer", "train.per_layer_min_size=0"])
    # the large leaves per layer, the small ones (norms, biases) stacked
    cfg_m = load_config("tiny", [*base, "train.state_layout=per_layer", "train.per_layer_min_size=1024"])
    pol = MotionWeavePolicy(cfg_s)
    params = scan.stack_layers(random_params(MotionWeavePolicy(load_config("tiny", base[:2]))))
    mesh = shd.make_mesh(1, 1, jax.devices()[:1])
    rng = jax.random.PRNGKey(3)
    batches = [pol.fake_batch(cfg_s.train.batch_size, seed=s) for s in (0, 1)]
    out = {}
    for name, cfg in (("stacked", cfg_s), ("per_layer", cfg_p), ("mixed", cfg_m)):
        ts = training.make_train_step(MotionWeavePolicy(cfg), cfg, mesh, RULES, FAST_CPU_COMPILE)
        state = ts.init_from_params(params, rng)
        lowered = ts.step.lower(state, ts.shard(batches[0]))
        barriers = lowered.as_text().count("stablehlo.optimization_barrier")
        compiled = lowered.compile()  # one compile: its text and the two steps
        hlo = compiled.as_text()
        metrics = []
        for b in batches:
            state, m = compiled(state, ts.shard(b))
            metrics.append({k: float(v) for k, v in m.items()})
        out[name] = ts, state, metrics, hlo, barriers
    ts_s, state_s, met_s, hlo_s, barriers_s = out["stacked"]
    ts_p, state_p, met_p, hlo_p, barriers_p = out["per_layer"]
    names = [jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_leaves_with_path(state_p)]
    assert not [n for n in names if "'layers'" in n or "'blocks'" in n]
    assert any("'layers_0'" in n for n in names) and any("'block_0'" in n for n in names)
    assert _stacks_concatenated(hlo_s, state_s.params)  # the stacks' gradients, concatenated
    assert not _stacks_concatenated(hlo_p, state_s.params)
    assert barriers_p == barriers_s - 1  # the stacked step's gradients' barrier (remat has its own)
    ts_m, state_m, met_m, _, _ = out["mixed"]
    mixed = [jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_leaves_with_path(state_m.params)]
    assert any("'layers']['mlp']" in n for n in mixed) and any("'layers_0']['mlp']" in n for n in mixed)
    for met, ts, state in ((met_p, ts_p, state_p), (met_m, ts_m, state_m)):
        for a, b in zip(met_s, met):
            for k in ("loss", "act_loss", "motion_loss", "grad_norm", "param_norm"):
                assert abs(a[k] - b[k]) <= 1e-6 * max(1.0, abs(a[k])), k
        saved = ts.to_saved(state)
        assert jax.tree_util.tree_structure(saved) == jax.tree_util.tree_structure(state_s)
        diff = jax.tree_util.tree_map(lambda a, b: float(np.max(np.abs(np.asarray(a, np.float32)
                                                                        - np.asarray(b, np.float32)))),
                                      _host(saved), _host(state_s))
        assert max(jax.tree_util.tree_leaves(diff)) <= 1e-6  # params, both moments, step, rng
    saved = ts_p.to_saved(state_p)
    ckpt = checkpoint.Checkpointer(tmp_path, save_every=1, keep=1, async_save=False)
    ckpt.save(2, saved, data_position=2)
    ckpt.wait()
    check_params_match(cfg_p, param_shapes(checkpoint.load_param_metadata(tmp_path)), "the checkpoint")
    restored, pos = ckpt.restore(ts_p.abstract_saved_state())
    ckpt.close()
    back = ts_p.from_saved(restored)
    assert pos == 2 and jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(state_p)
    jax.tree_util.tree_map(np.testing.assert_array_equal, _host(back), _host(state_p))
