"""Checkpoints and the training loop on one compiled tiny step (mesh 2x4): save/restore
continues exactly, written-on-8 restores on 1, keep-last-N, metrics/saves of the loop, a
non-finite loss stops the loop without saving the bad state, and a stop request saves the
step it stops at, which resumes exactly."""

import pathlib

import jax
import numpy as np
import pytest

from mw_jax import checkpoint as ck
from mw_jax import sharding as shd
from mw_jax import training
from mw_jax.config import apply_overrides, load_config, to_dict
from mw_jax.policy import MotionWeavePolicy

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
FAST_CPU_COMPILE = {"xla_backend_optimization_level": 0}
RULES = shd.fsdp_rules(min_size=256)


def _leaves_equal(a, b, atol=0.0):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=atol)


@pytest.fixture(scope="module")
def run():
    cfg = load_config("tiny")
    policy = MotionWeavePolicy(cfg)
    mesh = shd.make_mesh(2, 4)
    ts = training.make_train_step(policy, cfg, mesh, RULES, FAST_CPU_COMPILE)
    data = training.FakeData(policy, cfg.train.batch_size, seed=0)
    batches = [ts.shard(b) for b, _ in zip(data.iterate(0), range(4))]
    state = ts.init(jax.random.PRNGKey(0))
    states = [jax.device_get(state)]
    for b in batches:
        state, _ = ts.step(state, b)
        states.append(jax.device_get(state))
    return dict(cfg=cfg, policy=policy, ts=ts, batches=batches, states=states)


@pytest.mark.slow
def test_save_restore_continue_equals_uninterrupted(run, tmp_path):
    ts, states = run["ts"], run["states"]
    ckpt = ck.Checkpointer(tmp_path, save_every=2, keep=3)
    state2 = jax.device_put(states[2], ts.state_shardings)
    ckpt.save(2, state2, data_position=2, assets={"config": to_dict(run["cfg"]),
                                                  "norm_stats": {"proprio_mean": np.zeros(4)}})
    ckpt.wait()
    del state2
    assert ckpt.latest_step() == 2
    restored, pos = ckpt.restore(ts.abstract_state())
    assert pos == 2 and int(restored.step) == 2
    _leaves_equal(restored, states[2])  # bitwise
    jax.tree_util.tree_map(lambda x, s: x.sharding.is_equivalent_to(s, x.ndim) or pytest.fail(str(s)),
                           restored, ts.state_shardings)
    for b in run["batches"][2:]:
        restored, _ = ts.step(restored, b)
    _leaves_equal(jax.device_get(restored), states[4])  # == 4 uninterrupted steps, bitwise
    ckpt.close()

    # what evaluation loads: params (on one device) and assets
    params = ck.load_params(tmp_path)
    _leaves_equal(params, states[2].params)
    assert all(len(x.devices()) == 1 for x in jax.tree_util.tree_leaves(params))
    assets = ck.load_assets(tmp_path, step=2)
    assert assets["config"]["name"] == "tiny" and assets["norm_stats"]["proprio_mean"] == [0.0] * 4
    with pytest.raises(FileNotFoundError, match="no checkpoint for step 7"):
        ck.load_params(tmp_path, step=7)


def test_written_on_8_restores_on_1(run, tmp_path):
    ts, states = run["ts"], run["states"]
    ckpt = ck.Checkpointer(tmp_path, save_every=1, keep=2)
    ckpt.save(1, jax.device_put(states[1], ts.state_shardings), data_position=1)
    ckpt.close()
    mesh1 = shd.make_mesh(1, 1, jax.devices()[:1])
    shardings1 = shd.tree_shardings(ts.state_shapes, mesh1, RULES)
    abstract1 = jax.tree_util.tree_map(lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh),
                                       ts.state_shapes, shardings1)
    restored, pos = ck.Checkpointer(tmp_path, save_every=1, keep=2).restore(abstract1)
    assert pos == 1
    assert all(x.sharding.device_set == {jax.devices()[0]} for x in jax.tree_util.tree_leaves(restored))
    _leaves_equal(jax.device_get(restored), states[1])


def test_save_on_a_mesh_compiles_no_program_per_small_replicated_array(tmp_path):
    """Orbax's default cuts every replicated array into one slice per replica, each with a
    compiled program of its own shape (the tiny model's first save on 8 devices: 257 programs,
    17 s on 2 cores). Our handler copies small arrays whole: no program compiled, same values."""
    import types

    import orbax.checkpoint as ocp
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    mesh = shd.make_mesh(2, 4)
    tree = {f"a{i}": jax.device_put(np.arange(3 * (i + 7), dtype=np.float32).reshape(3, i + 7) + 0.5,
                                    NamedSharding(mesh, P()))  # 24 shapes no other test uses
            for i in range(24)}
    lowered = []

    def listener(event, duration, **kwargs):
        if event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
            lowered.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        saver = ck.Checkpointer(tmp_path / "ours", save_every=1, keep=1, async_save=False)
        saver.save(1, types.SimpleNamespace(step=np.int32(1), params=tree, opt_state={},
                                            rng=np.zeros(2, np.uint32)), data_position=1, assets={})
        saver.close()
        ours = len(lowered)
        ck.use_replica_parallel_for_large_arrays_only(min_slice_bytes=0)  # orbax's behaviour
        try:
            with ocp.StandardCheckpointer() as plain:
                plain.save(tmp_path / "orbax_default", tree)
        finally:
            ck.use_replica_parallel_for_large_arrays_only()
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert ours == 0, ours
    assert len(lowered) - ours >= len(tree), len(lowered)  # the test would see the old cost
    back = ck.load_params(tmp_path / "ours")
    for k, v in tree.items():
        np.testing.assert_array_equal(back[k], np.asarray(v))


def test_keeps_last_n_and_skips_existing(run, tmp_path):
    ts, states = run["ts"], run["states"]
    ckpt = ck.Checkpointer(tmp_path, save_every=1, keep=2)
    assert ckpt.should_save(3) and not ck.Checkpointer(tmp_path, save_every=2, keep=2).should_save(3)
    assert ckpt.should_save(3, end=3)
    for step in (1, 2, 3):
        ckpt.save(step, jax.device_put(states[step], ts.state_shardings), data_position=step)
    ckpt.save(3, jax.device_put(states[3], ts.state_shardings), data_position=3)  # no-op
    ckpt.close()
    assert ck.Checkpointer(tmp_path, save_every=1, keep=2).all_steps() == [2, 3]
    assert ck.latest_step(tmp_path) == 3 and ck.latest_step(tmp_path / "nothing") is None


# ----------------------------------------------------------------------------- the loop


class _Repeat:
    """DataSource: the same batch every step (the loss must fall); NaN proprio from ``nan_from``."""

    def __init__(self, batch, nan_from=None):
        self.batch, self.nan_from = batch, nan_from

    def iterate(self, start):
        i = start
        while True:
            b = dict(self.batch)
            if self.nan_from is not None and i >= self.nan_from:
                b["proprio"] = np.full_like(b["proprio"], np.nan)
            yield b
            i += 1


def test_loop_logs_saves_and_loss_falls(run, tmp_path):
    ts, cfg = run["ts"], run["cfg"]
    cfg = apply_overrides(cfg, {"train.steps": 12, "train.log_every": 4})
    ckpt = ck.Checkpointer(tmp_path, save_every=5, keep=5)
    state = jax.device_put(run["states"][0], ts.state_shardings)
    batch = run["policy"].fake_batch(cfg.train.batch_size, seed=123)
    state = training.train_loop(ts, state, _Repeat(batch), cfg, workdir=tmp_path, checkpointer=ckpt,
                                assets={"config": to_dict(cfg)}, progress=False)
    assert int(state.step) == 12
    assert ckpt.all_steps() == [5, 10, 12]  # every save_every and the last step
    records = training.read_metrics(tmp_path)
    assert [r["step"] for r in records] == [4, 8, 12]
    assert {"loss", "act_loss", "motion_loss", "grad_norm", "lr", "steps_per_sec"} <= set(records[0])
    # the flow-matching term is noisy (fresh tau and noise every step); the motion KL on a
    # repeated batch is not, and falls fast
    assert records[-1]["motion_loss"] < 0.8 * records[0]["motion_loss"], records
    assert (tmp_path / "tensorboard").is_dir()
    ckpt.close()


def test_nonfinite_loss_stops_naming_step_and_term(run, tmp_path):
    ts, cfg = run["ts"], run["cfg"]
    cfg = apply_overrides(cfg, {"train.steps": 8, "train.log_every": 100})
    ckpt = ck.Checkpointer(tmp_path, save_every=1, keep=10)
    state = jax.device_put(run["states"][0], ts.state_shardings)
    data = _Repeat(run["policy"].fake_batch(cfg.train.batch_size, seed=1), nan_from=2)
    with pytest.raises(training.NonFiniteError, match=r"at step 2: .*act_loss=nan") as err:
        training.train_loop(ts, state, data, cfg, workdir=tmp_path, checkpointer=ckpt, progress=False)
    assert err.value.step == 2 and not np.isfinite(err.value.terms["act_loss"])
    assert ckpt.all_steps() == [1, 2]  # the state after the NaN step was never saved
    params = ck.load_params(tmp_path)
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(params))
    ckpt.close()


# ----------------------------------------------------------------------------- stop on request


def _stop_after(n):
    """should_stop: true from its ``n``-th call on (a SIGTERM handler's flag, set then)."""
    calls = []

    def should_stop():
        calls.append(1)
        return len(calls) >= n

    should_stop.calls = calls
    return should_stop


def test_stop_on_request_saves_that_step_and_resumes_exactly(run, tmp_path, caplog):
    ts, policy = run["ts"], run["policy"]
    cfg = apply_overrides(run["cfg"], {"train.steps": 4, "train.log_every": 2})
    data = training.FakeData(policy, cfg.train.batch_size, seed=0)  # run["states"]' batches
    ckpt = ck.Checkpointer(tmp_path, save_every=2, keep=2)
    should_stop = _stop_after(3)
    with caplog.at_level("INFO", logger="mw_jax.training"):
        state = training.train_loop(ts, jax.device_put(run["states"][0], ts.state_shardings), data, cfg,
                                    workdir=tmp_path, checkpointer=ckpt, progress=False,
                                    should_stop=should_stop)
    assert int(state.step) == 3 and len(should_stop.calls) == 3
    assert ckpt.all_steps() == [2, 3]  # the periodic save and the stop step (not a multiple of 2)
    assert "stopped at step 3 on request (of 4); saved checkpoint 3" in caplog.text
    assert [r["step"] for r in training.read_metrics(tmp_path)] == [2, 3]  # step 3's partial window
    ckpt.close()
    del state

    # resumed like a periodic checkpoint: a fresh Checkpointer finds it and its data position
    ckpt = ck.Checkpointer(tmp_path, save_every=2, keep=2)
    assert ckpt.latest_step() == 3
    restored, pos = ckpt.restore(ts.abstract_state())
    assert pos == 3 and int(restored.step) == 3
    training.truncate_metrics(tmp_path, 3)
    resumed = training.train_loop(ts, restored, data, cfg, workdir=tmp_path, checkpointer=ckpt,
                                  data_position=pos, progress=False, should_stop=lambda: False)
    _leaves_equal(jax.device_get(resumed), run["states"][4])  # == 4 uninterrupted steps, bitwise
    assert ckpt.all_steps() == [3, 4]  # keep=2 counts the stop step like any other
    assert [r["step"] for r in training.read_metrics(tmp_path)] == [2, 3, 4]
    ckpt.close()


class _RecordingCheckpointer:
    """What train_loop uses of a Checkpointer, recording saves instead of writing them."""

    should_save = ck.Checkpointer.should_save

    def __init__(self, directory, save_every):
        self.directory, self.save_every, self.saved = directory, save_every, []

    def save(self, step, state, *, data_position, assets=None):
        self.saved.append((step, data_position, int(state.step)))

    def wait(self):
        pass


def test_stop_on_several_processes_is_agreed_every_few_steps(run, tmp_path, monkeypatch):
    """Several processes: should_stop is asked every stop_sync_every steps and all-gathered (the
    real process_allgather, over this one process); a stop at a save step saves once."""
    ts, policy = run["ts"], run["policy"]
    cfg = apply_overrides(run["cfg"], {"train.steps": 8, "train.log_every": 100})
    gathered = []
    real_any = training._any_process
    monkeypatch.setattr(training, "_multi_process", lambda: True)
    monkeypatch.setattr(training, "_any_process", lambda flag: gathered.append(flag) or real_any(flag))
    ckpt = _RecordingCheckpointer(tmp_path, save_every=2)
    should_stop = _stop_after(2)
    state = training.train_loop(ts, jax.device_put(run["states"][0], ts.state_shardings),
                                training.FakeData(policy, cfg.train.batch_size, seed=0), cfg,
                                checkpointer=ckpt, progress=False, should_stop=should_stop,
                                stop_sync_every=2, data_position=10)
    assert int(state.step) == 4
    assert gathered == [False, True]  # asked after steps 2 and 4 only
    assert ckpt.saved == [(2, 12, 2), (4, 14, 4)]  # step 4 is a periodic save: not saved twice
