"""Mesh construction, placement rules, and: one sharded train step == the single-device step.

The model is the real MotionWeavePolicy on configs/tiny.py (float32). The learning rate is
the paper's 1e-5 rather than tiny's 1e-3: Adam's first update is lr * g / (|g| + eps), so a
parameter whose gradient is ~eps moves by up to lr whatever the numerics; at 1e-5 any such
reduction-order effect stays far below the 1e-5 tolerance while real sharding bugs (wrong
gradients, missing all-reduce) would not.
"""

import concurrent.futures

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from mw_jax import sharding as shd
from mw_jax import training
from mw_jax.config import load_config
from mw_jax.policy import MotionWeavePolicy

from adam_gradients import assert_same_gradients, first_moment  # noqa: E402
from random_params import random_params  # noqa: E402

FAST_CPU_COMPILE = {"xla_backend_optimization_level": 0}
RULES = shd.fsdp_rules(min_size=256)  # tiny arrays: shard anything >= 256 elements


# ----------------------------------------------------------------------------- cheap unit tests


def test_mesh_shapes():
    assert shd.mesh_shape(1, -1, 8) == (1, 8)
    assert shd.mesh_shape(-1, 4, 8) == (2, 4)
    assert shd.mesh_shape(8, 1, 8) == (8, 1)
    mesh = shd.make_mesh(2, 4)
    assert mesh.axis_names == ("data", "fsdp") and dict(mesh.shape) == {"data": 2, "fsdp": 4}
    with pytest.raises(shd.ShardingError, match=r"3 x 2 = 6 does not match the 8 devices"):
        shd.make_mesh(3, 2)
    with pytest.raises(shd.ShardingError, match="does not divide the 8 devices"):
        shd.make_mesh(3, -1)
    with pytest.raises(shd.ShardingError, match="cannot both be -1"):
        shd.make_mesh(-1, -1)


def test_rules_first_match_and_fsdp_tactic():
    mesh = shd.make_mesh(2, 4)
    tree = {
        "enc": {"kernel": np.zeros((64, 32)), "bias": np.zeros((32,))},
        "odd": {"kernel": np.zeros((63, 33))},  # no dimension divisible by 4
        "wide": {"kernel": np.zeros((8, 512))},
        "tie": {"kernel": np.zeros((64, 64))},
        "small": np.zeros((4, 4)),
        "count": np.zeros(()),
    }
    rules = (
        (r"^enc/kernel$", shd.replicate()),  # first match wins over the catch-all
        (r".*", shd.fsdp("fsdp", min_size=64)),
    )
    specs = shd.partition_specs(tree, mesh, rules)
    assert specs["enc"]["kernel"] == P()
    assert specs["enc"]["bias"] == P()  # 32 < min_size
    assert specs["odd"]["kernel"] == P()
    assert specs["wide"]["kernel"] == P(None, "fsdp")  # the largest dimension
    assert specs["tie"]["kernel"] == P(None, "fsdp")  # ties: the later dimension
    assert specs["small"] == P() and specs["count"] == P()
    with pytest.raises(shd.ShardingError, match="no sharding rule matches 'small'"):
        shd.partition_specs(tree, mesh, ((r"kernel|bias|count", shd.replicate()),))
    # default rules: scales and biases replicated by name
    specs = shd.partition_specs({"ln": {"scale": np.zeros((2**20,))}}, mesh, shd.DEFAULT_RULES)
    assert specs["ln"]["scale"] == P()


def test_constrain_by_logical_names():
    mesh = shd.make_mesh(2, 4)
    x = np.ones((8, 3), np.float32)
    assert shd.constrain(x, ("batch", None)) is x  # no activation mesh: no-op
    assert shd.logical_spec(("batch", None, "embed")) == P(("data", "fsdp"), None, None)

    @jax.jit
    def f(x):
        with shd.activation_mesh(mesh):
            return shd.constrain(x * 2, ("batch", None))

    y = f(x)
    assert _norm(y.sharding.spec) == (("data", "fsdp"),)
    with pytest.raises(shd.ShardingError, match="unknown logical axis"):
        shd.logical_spec(("nope",))


def test_batch_sharding():
    mesh = shd.make_mesh(2, 4)
    batch = shd.shard_batch({"a": np.arange(16).reshape(8, 2), "b": np.arange(8)}, mesh)
    assert batch["a"].sharding.spec == P(("data", "fsdp"))
    assert len(batch["a"].addressable_shards) == 8
    assert batch["a"].addressable_shards[0].data.shape == (1, 2)
    np.testing.assert_array_equal(np.asarray(batch["a"]), np.arange(16).reshape(8, 2))
    with pytest.raises(shd.ShardingError, match="not divisible by the 8 devices"):
        shd.check_batch_size(12, mesh)


# ----------------------------------------------------------------------------- one real step


MESHES = [(1, 8), (2, 4), (8, 1)]


@pytest.fixture(scope="module")
def setup():
    """State once (1 device, random parameters); compile the 1x1 reference and the three
    meshes' steps, 2 at a time."""
    cfg = load_config("tiny", ["train.learning_rate=1e-5"])
    policy = MotionWeavePolicy(cfg)
    batch = policy.fake_batch(cfg.train.batch_size, seed=0)
    meshes = {(1, 1): shd.make_mesh(1, 1, jax.devices()[:1])}
    meshes.update({shape: shd.make_mesh(*shape) for shape in MESHES})
    steps = {k: training.make_train_step(policy, cfg, m, RULES, FAST_CPU_COMPILE) for k, m in meshes.items()}
    # random parameters: a real init's zero action_out leaves the DiT's and HRC's gradients at 0
    state0 = jax.device_get(steps[(1, 1)].init_from_params(random_params(policy), jax.random.PRNGKey(0)))
    lowered = {k: ts.step.lower(jax.device_put(state0, ts.state_shardings), ts.shard(batch))
               for k, ts in steps.items()}
    with concurrent.futures.ThreadPoolExecutor(2) as pool:  # XLA compiles without the GIL
        compiled = dict(zip(lowered, pool.map(lambda lo: lo.compile(), lowered.values())))
    ts1 = steps[(1, 1)]
    ref_state, ref_metrics = compiled[(1, 1)](jax.device_put(state0, ts1.state_shardings), ts1.shard(batch))
    return dict(cfg=cfg, policy=policy, batch=batch, state0=state0, steps=steps, compiled=compiled,
                ref_params=jax.device_get(ref_state.params), ref_metrics=jax.device_get(ref_metrics),
                ref_mu=jax.device_get(first_moment(ref_state)))


def _norm(spec):
    """PartitionSpec without trailing Nones (P('fsdp', None) == P('fsdp'))."""
    spec = tuple(spec)
    while spec and spec[-1] is None:
        spec = spec[:-1]
    return spec


def _max_abs_diff(a, b):
    return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def _assert_equals_the_reference_step(setup, new_state, metrics):
    """The step's metrics, update and gradients equal the single-device step's (relative for the
    metrics: grad_norm is ~30 from random parameters)."""
    metrics = jax.device_get(metrics)
    for k in ("loss", "act_loss", "motion_loss", "grad_norm"):
        ref = float(setup["ref_metrics"][k])
        assert abs(float(metrics[k]) - ref) <= 1e-5 * max(1.0, abs(ref)), k
    assert _max_abs_diff(jax.device_get(new_state.params), setup["ref_params"]) <= 1e-5
    # the gradients leaf by leaf, from Adam's first moment (tests/adam_gradients.py)
    assert_same_gradients(setup["ref_mu"], jax.device_get(first_moment(new_state)))


@pytest.mark.slow
@pytest.mark.parametrize("mesh_data,mesh_fsdp", MESHES)
def test_sharded_step_matches_single_device(setup, mesh_data, mesh_fsdp):
    ts = setup["steps"][(mesh_data, mesh_fsdp)]
    mesh = ts.mesh
    state = jax.device_put(setup["state0"], ts.state_shardings)
    new_state, metrics = setup["compiled"][(mesh_data, mesh_fsdp)](state, ts.shard(setup["batch"]))

    # placement is what the rules say, for params and for Adam's moments
    expected = shd.partition_specs(ts.state_shapes, mesh, RULES)
    actual = [_norm(x.sharding.spec) for x in jax.tree_util.tree_leaves(new_state)]
    assert actual == [_norm(s) for s in jax.tree_util.tree_leaves(expected, is_leaf=lambda x: isinstance(x, P))]
    emb = new_state.params["vlm"]["decoder"]["embed_tokens"]["embedding"]  # (512, 64)
    mu = first_moment(new_state)["vlm"]["decoder"]["embed_tokens"]["embedding"]
    ln = new_state.params["vlm"]["decoder"]["norm"]["scale"]
    if mesh_fsdp > 1:
        assert _norm(emb.sharding.spec) == ("fsdp",) and _norm(mu.sharding.spec) == ("fsdp",)
        assert emb.addressable_shards[0].data.shape == (512 // mesh_fsdp, 64)
        n_split = sum(any(a is not None for a in x.sharding.spec)
                      for x in jax.tree_util.tree_leaves(new_state.params))
        assert n_split > 50, n_split
    else:
        assert all(_norm(x.sharding.spec) == () for x in jax.tree_util.tree_leaves(new_state.params))
    assert _norm(ln.sharding.spec) == ()

    _assert_equals_the_reference_step(setup, new_state, metrics)
    assert int(new_state.step) == 1


@pytest.mark.slow
def test_sharded_step_with_the_vits_gradient_options_matches_the_default(setup):
    """model.vision.norm_backward=saved_stats (a custom VJP with an optimization barrier) and
    qkv_product=separate, on a 2x4 mesh: the single-device default step's loss, update and
    gradients (tests/test_vision_options.py checks the tower alone)."""
    cfg = load_config("tiny", ["train.learning_rate=1e-5", "model.vision.norm_backward=saved_stats",
                               "model.vision.qkv_product=separate"])
    ts = training.make_train_step(MotionWeavePolicy(cfg), cfg, shd.make_mesh(2, 4), RULES, FAST_CPU_COMPILE)
    new_state, metrics = ts.step(jax.device_put(setup["state0"], ts.state_shardings), ts.shard(setup["batch"]))
    _assert_equals_the_reference_step(setup, new_state, metrics)


def test_model_constrains_activations_to_the_batch_axes():
    """Inside the train step's activation mesh the residual streams of the ViT, decoder and
    DiT and the head inputs carry batch-sharding constraints; outside it, none."""
    policy = MotionWeavePolicy(load_config("tiny"))
    params = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    batch = policy.fake_batch(8)
    trace = lambda: str(jax.make_jaxpr(policy.compute_loss)(params, batch, jax.random.PRNGKey(0)))  # noqa: E731
    assert "sharding_constraint" not in trace()
    mesh = shd.make_mesh(2, 4)
    with shd.activation_mesh(mesh):
        jaxpr = trace()
    cfg = policy.cfg.model
    blocks = cfg.vision.num_layers + cfg.decoder.num_layers + cfg.dit.depth
    assert jaxpr.count("sharding_constraint") >= blocks + 3
    assert "('data', 'fsdp')" in jaxpr
