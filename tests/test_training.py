"""Schedule and optimizer, train.py's refusals, its SIGTERM/SIGINT handling, and a SIGKILLed
train.py run that resumes from its last complete checkpoint to exactly the state of an
uninterrupted run."""

import functools
import importlib.util
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mw_jax import checkpoint as ck
from mw_jax import training
from mw_jax.config import ConfigError, apply_overrides, load_config

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent


def _train_module():
    spec = importlib.util.spec_from_file_location("mw_train_cli", REPO_ROOT / "train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ----------------------------------------------------------------------------- optimizer


def test_schedules():
    base = load_config("tiny").train
    tc = apply_overrides(load_config("tiny"), {"train.warmup_steps": 4, "train.steps": 14,
                                               "train.schedule": "cosine"}).train
    sched = training.make_schedule(tc)
    lrs = [float(sched(i)) for i in range(15)]
    np.testing.assert_allclose(lrs[:5], [base.learning_rate * (i + 1) / 5 for i in range(5)], rtol=1e-6)
    np.testing.assert_allclose(lrs[9], base.learning_rate * 0.5, rtol=1e-5)  # half-way through decay
    assert lrs[14] == pytest.approx(0.0, abs=1e-9) and all(a >= b for a, b in zip(lrs[4:], lrs[5:]))
    const = training.make_schedule(base)
    assert float(const(0)) == float(const(10_000)) == pytest.approx(base.learning_rate)
    bad = apply_overrides(load_config("tiny"), {"train.schedule": "linear"}).train
    with pytest.raises(ConfigError, match="train.schedule"):
        training.make_schedule(bad)


def test_optimizer_clips_global_norm_and_decays_matrices_only():
    cfg = apply_overrides(load_config("tiny"), {"train.grad_clip": 1.0, "train.weight_decay": 0.5,
                                                "train.learning_rate": 0.1})
    tx, _ = training.make_optimizer(cfg.train)
    params = {"w": jnp.ones((2, 2)), "b": jnp.ones((2,)),
              # a scanned tower's stack (mw_jax.scan): its leading axis is the layer's, so its
              # per-layer biases are not decayed and its per-layer matrices are
              "tower": {"layers": {"kernel": jnp.ones((3, 2, 2)), "bias": jnp.ones((3, 2))}}}
    state = tx.init(params)
    zero = jax.tree_util.tree_map(jnp.zeros_like, params)
    updates, _ = tx.update(zero, state, params)  # zero gradient: only weight decay moves params
    np.testing.assert_allclose(updates["w"], -0.1 * 0.5 * np.ones((2, 2)), rtol=1e-6)
    np.testing.assert_allclose(updates["b"], 0.0)
    np.testing.assert_allclose(updates["tower"]["layers"]["kernel"], -0.1 * 0.5, rtol=1e-6)
    np.testing.assert_allclose(updates["tower"]["layers"]["bias"], 0.0)
    params = {"w": jnp.ones((2, 2)), "b": jnp.ones((2,))}
    state = tx.init(params)
    big = {"w": jnp.full((2, 2), 100.0), "b": jnp.full((2,), 100.0)}
    assert float(training.global_norm(big)) == pytest.approx(100 * np.sqrt(6), rel=1e-6)
    clipped, new_state = tx.update(big, state, params)  # clip first: Adam sees g * clip / ||g||
    assert np.all(np.isfinite(np.asarray(clipped["w"])))
    # Adam's update after one step is ~lr * sign(g) either way; its first moment, (1 - b1) * g,
    # shows what it was given: each entry 100 / (100 sqrt 6), not 100
    mu = new_state[1][0].mu
    for leaf in (mu["w"], mu["b"]):
        np.testing.assert_allclose(leaf, (1 - 0.9) / np.sqrt(6), rtol=1e-5)


# ----------------------------------------------------------------------------- refusals


def _main_fails(capsys, argv, code=2):
    with pytest.raises(SystemExit) as e:
        _train_module().main(argv)
    assert e.value.code == code
    return capsys.readouterr().err


def _reduces(fn, tree):
    """The reduces of fn's compiled program (CPU), as (result type, dimensions)."""
    text = jax.jit(fn).lower(tree).compile().as_text()
    return re.findall(r"= (f32\[[0-9,]*\])[^ ]* reduce\([^)]*\), dimensions=\{([0-9,]*)\}", text)


def _whole_leaf_norm(tree):  # one sum over each leaf, then their sum
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in jax.tree_util.tree_leaves(tree)))


def test_global_norm_sums_each_leaf_along_its_last_axis_then_all_at_once():
    """training.global_norm (the step's grad_norm, its clip's norm and param_norm) is the norm,
    and in the compiled program each leaf of two or more axes is reduced along its last axis
    (rows the leaf's own, not rows XLA factors out of its size) and there is one scalar sum in
    all: what XLA makes of the same sums without the barriers is one sum per leaf."""
    rng = np.random.default_rng(0)
    tree = {"kernel": jnp.asarray(rng.normal(size=(64, 48)), jnp.float32),
            "stack": jnp.asarray(rng.normal(size=(3, 4, 7)), jnp.bfloat16),
            "bias": jnp.asarray(rng.normal(size=(5,)), jnp.float32), "scale": jnp.float32(2.0)}
    expected = np.sqrt(sum(np.sum(np.square(np.asarray(x, np.float64))) for x in jax.tree_util.tree_leaves(tree)))
    assert float(training.global_norm(tree)) == pytest.approx(expected, rel=1e-6)
    assert float(training.global_norm({})) == 0.0
    two_pass = _reduces(training.global_norm, tree)
    assert {("f32[64]", "1"), ("f32[3,4]", "2")} <= set(two_pass), two_pass
    assert [r for r in two_pass if r[0] == "f32[]"] == [("f32[]", "0")], two_pass  # of the concatenate
    whole = _reduces(_whole_leaf_norm, tree)
    assert ("f32[]", "0,1") in whole and ("f32[64]", "1") not in whole, whole
    assert len([r for r in whole if r[0] == "f32[]"]) == 3, whole  # one a leaf with an axis


def test_clip_by_global_norm_is_optaxs_with_the_same_state():
    rng = np.random.default_rng(1)
    grads = {"w": jnp.asarray(rng.normal(size=(16, 8)), jnp.float32), "b": jnp.asarray(rng.normal(size=(8,)))}
    for max_norm in (0.5, 100.0):  # clipped, and left as it is
        ours, ref = training.clip_by_global_norm(max_norm), optax.clip_by_global_norm(max_norm)
        s_ours, s_ref = ours.init(grads), ref.init(grads)
        assert jax.tree_util.tree_structure(s_ours) == jax.tree_util.tree_structure(s_ref)
        u_ours, _ = jax.jit(ours.update)(grads, s_ours)
        u_ref, _ = jax.jit(ref.update)(grads, s_ref)
        for a, b in zip(jax.tree_util.tree_leaves(u_ours), jax.tree_util.tree_leaves(u_ref)):
            np.testing.assert_allclose(a, b, rtol=1e-6)
        clipped = max_norm < float(training.global_norm(grads))
        assert clipped == (max_norm == 0.5)
        if clipped:
            assert float(training.global_norm(u_ours)) == pytest.approx(max_norm, rel=1e-6)


def test_refuses_existing_run_dir(tmp_path, capsys):
    (tmp_path / "config.json").write_text("{}")
    err = _main_fails(capsys, ["--config", "configs/tiny.py", "--workdir", str(tmp_path), "--fake-data"])
    assert "already exists" in err and "--resume" in err and "--overwrite" in err
    other = tmp_path / "not_a_run"
    other.mkdir()
    (other / "precious.txt").write_text("x")
    err = _main_fails(capsys, ["--config", "configs/tiny.py", "--workdir", str(other), "--overwrite",
                               "--fake-data"])
    assert "does not look like a run directory" in err and (other / "precious.txt").exists()


def test_refuses_unknown_config_key(tmp_path, capsys):
    err = _main_fails(capsys, ["--config", "configs/tiny.py", "train.stepz=3", "--workdir",
                               str(tmp_path / "r"), "--fake-data"])
    assert "unknown config key 'train.stepz'" in err
    err = _main_fails(capsys, ["--config", "configs/tiny.py:nope", "--workdir", str(tmp_path / "r")])
    assert "unknown variant 'nope'" in err


def test_refuses_missing_dataset(tmp_path, capsys):
    err = _main_fails(capsys, ["--config", "configs/tiny.py", f"data.path={tmp_path / 'no_data'}",
                               "--workdir", str(tmp_path / "r"), "--no-datagen"])
    assert "dataset not found at" in err and "mw_jax.datagen" in err
    assert not (tmp_path / "r").exists()


def test_refuses_a_mesh_or_batch_the_devices_do_not_fit(tmp_path, capsys):
    """The suite runs on 8 fake CPU devices: a data axis of 3 does not divide them, and a
    global batch of 4 cannot be split 8 ways. Refused before the run directory is made."""
    base = ["--config", "configs/tiny.py", "--workdir", str(tmp_path / "r"), "--fake-data"]
    err = _main_fails(capsys, [*base, "train.mesh_data=3"])
    assert "train.mesh_data=3 does not divide the 8 devices" in err
    err = _main_fails(capsys, [*base, "train.batch_size=4"])
    assert "train.batch_size must be a multiple of 8" in err
    assert not (tmp_path / "r").exists()


# ----------------------------------------------------------------------------- SIGTERM / SIGINT


def _foreground_sigint():
    """SIGINT as a foreground process has it. A job started in the background by a
    non-interactive shell inherits SIGINT ignored, which GracefulStop rightly leaves alone;
    the tests below want the usual case whatever shell started pytest."""
    return signal.signal(signal.SIGINT, signal.default_int_handler)


def test_graceful_stop_first_signal_requests_a_stop_and_restores_on_exit(capfd):
    mod = _train_module()
    inherited = _foreground_sigint()
    try:
        _first_signal_requests_a_stop_and_restores_on_exit(mod, capfd)
    finally:
        signal.signal(signal.SIGINT, inherited)


def _first_signal_requests_a_stop_and_restores_on_exit(mod, capfd):
    before = {s: signal.getsignal(s) for s in mod.GracefulStop.SIGNALS}
    for sig in (signal.SIGTERM, signal.SIGINT):
        with mod.GracefulStop() as stop:
            assert signal.getsignal(sig) == stop._handle  # else raising it would end pytest
            assert not stop()
            signal.raise_signal(sig)
            assert stop() and stop.signum == sig
            # a second signal takes the default action (terminate): see the next test
            assert all(signal.getsignal(s) is signal.SIG_DFL for s in before)
        assert {s: signal.getsignal(s) for s in before} == before
        err = capfd.readouterr().err
        assert err.startswith(f"train.py: {sig.name}: saving a checkpoint after the current step") \
            and err.count("\n") == 1, err
    # a signal inherited as ignored (e.g. SIGINT of a background job) stays ignored
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with mod.GracefulStop() as stop:
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            signal.raise_signal(signal.SIGINT)
            assert not stop()
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before[signal.SIGINT])


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_graceful_stop_second_signal_kills_at_once(sig):
    code = (f"import signal, sys; sys.path.insert(0, {str(REPO_ROOT)!r}); import train\n"
            "signal.signal(signal.SIGINT, signal.default_int_handler)  # as in the foreground\n"
            "stop = train.GracefulStop().__enter__()\n"
            f"signal.raise_signal({int(sig)}); assert stop(); print('stop requested', flush=True)\n"
            f"signal.raise_signal({int(sig)}); print('still alive')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == -sig and r.stdout == "stop requested\n", (r.returncode, r.stdout, r.stderr)


def test_train_py_stopped_by_sigterm_exits_143_not_done(tmp_path, capfd, monkeypatch):
    """main's wiring: train_loop gets the handler's flag as should_stop; a loop that returns
    early (as train_loop does on a stop) makes train.py report the stop and exit 128 + 15."""
    mod = _train_module()
    before = signal.getsignal(signal.SIGTERM)
    seen = {}

    def stopping_loop(ts, state, data, cfg, *, should_stop, **kwargs):
        seen["before"] = should_stop()
        if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, before):
            pytest.fail("no SIGTERM handler installed during training")
        signal.raise_signal(signal.SIGTERM)  # as `timeout` or a preemption would, mid-run
        seen["after"] = should_stop()
        return state.replace(step=jnp.asarray(3, jnp.int32))  # what train_loop returns when stopped at 3

    monkeypatch.setattr(training, "train_loop", stopping_loop)
    monkeypatch.setattr(training, "make_train_step", functools.partial(  # compiles init only: make it quick
        training.make_train_step, compiler_options={"xla_backend_optimization_level": 0}))
    code = mod.main(["--config", "configs/tiny.py", "train.steps=8", "--workdir", str(tmp_path / "r"),
                     "--fake-data", "--no-progress"])
    out, err = capfd.readouterr()
    assert code == 143 and seen == {"before": False, "after": True}
    assert "train.py: SIGTERM: saving a checkpoint after the current step" in err
    assert "stopped: SIGTERM at step 3 of 8, not finished; saved checkpoint 3" in err and "--resume" in err
    assert "done:" not in out
    assert signal.getsignal(signal.SIGTERM) == before  # handlers restored after training


# ----------------------------------------------------------------------------- SIGKILL + resume


def _train_cmd(workdir, *extra):
    return [sys.executable, str(REPO_ROOT / "train.py"), "--config", "configs/tiny.py",
            "train.steps=30", "train.save_every=10", "train.log_every=5", "train.keep_checkpoints=5",
            "--workdir", str(workdir), "--fake-data", "--no-progress", *extra]


def _env(cache_dir):
    env = dict(os.environ)  # 8 fake CPU devices from conftest
    # identical compiles in the three runs: the 2nd and 3rd load them from this cache
    env["JAX_COMPILATION_CACHE_DIR"] = str(cache_dir)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
    return env


@pytest.mark.slow
def test_sigkill_between_saves_then_resume(tmp_path):
    env = _env(tmp_path / "jax_cache")
    killed, full = tmp_path / "killed", tmp_path / "full"
    proc = subprocess.Popen(_train_cmd(killed), cwd=REPO_ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    ckdir = killed / "checkpoints"
    deadline = time.time() + 240
    try:
        while not (ckdir / "10").is_dir():  # orbax renames a step directory into place when complete
            assert proc.poll() is None, proc.stderr.read()[-3000:]
            assert time.time() < deadline, "no checkpoint 10 within 240 s"
            time.sleep(0.02)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
    last = ck.latest_step(killed)
    assert last is not None and last < 30, f"the run finished before it was killed (latest {last})"

    # the resumed and the uninterrupted run are independent processes: run them side by side
    procs = [subprocess.Popen(cmd, cwd=REPO_ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True) for cmd in (_train_cmd(killed, "--resume"), _train_cmd(full))]
    (_, resumed_err), (_, full_err) = (p.communicate(timeout=300) for p in procs)
    assert procs[0].returncode == 0, resumed_err[-3000:]
    assert f"at step {last} (data position {last})" in resumed_err, resumed_err[-3000:]
    assert procs[1].returncode == 0, full_err[-3000:]

    assert ck.latest_step(killed) == ck.latest_step(full) == 30
    a, b = ck.load_params(killed), ck.load_params(full)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # bitwise
    mk, mf = training.read_metrics(killed), training.read_metrics(full)
    assert [m["step"] for m in mk] == [m["step"] for m in mf] == [5, 10, 15, 20, 25, 30]
    for x, y in zip(mk, mf):
        assert (x["loss"], x["grad_norm"]) == (y["loss"], y["grad_norm"]), (x, y)
    assert json.loads((killed / "config.json").read_text())["train"]["steps"] == 30
    # the run records the commit it trained at, and a loaded run reports it
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True)
    if head.returncode == 0:
        assert ck.load_assets(full)["git_commit"] == head.stdout.strip()


# ----------------------------------------------------------------------------- resume checks


def test_resume_config_check_allows_newer_and_param_neutral_settings(tmp_path, caplog, capsys):
    """A run's config.json from before a setting existed resumes (with a warning naming it);
    the unroll knobs, which keep the parameters, may change; a model change is still refused."""
    from mw_jax.config import to_dict

    mod = _train_module()
    new = to_dict(load_config("tiny"))
    old = json.loads(json.dumps(new))
    del old["model"]["euler_unroll"], old["model"]["dit"]["scan_unroll"]
    (tmp_path / "config.json").write_text(json.dumps(old))
    with caplog.at_level("WARNING"):
        mod.check_resume_config(tmp_path, new)
    assert "predates these settings" in caplog.text and "model.euler_unroll=False" in caplog.text
    unrolled = to_dict(load_config("tiny", ["model.scan_unroll=4", "model.euler_unroll=true"]))
    mod.check_resume_config(tmp_path, unrolled)
    with pytest.raises(SystemExit) as e:
        mod.check_resume_config(tmp_path, to_dict(load_config("tiny", ["model.dit.width=48"])))
    assert e.value.code == 2 and "model.dit.width: 32 -> 48" in capsys.readouterr().err


def test_resume_from_a_checkpoint_of_other_parameters_names_the_keys(tmp_path):
    """A checkpoint whose parameter tree is not the config's (here: the DiT's per-block adaLN
    of before dit/block_adaln) is refused with the keys, not with orbax's tree dump."""
    import types

    from mw_jax.policy import MotionWeavePolicy

    mod = _train_module()
    cfg = load_config("tiny")
    params = jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype),
                                    jax.eval_shape(MotionWeavePolicy(cfg).init, jax.random.PRNGKey(0)))
    stacked = params["dit"].pop("block_adaln")
    for i in range(cfg.model.dit.depth):
        params["dit"][f"block_{i}"]["adaln"] = {"kernel": stacked["kernel"][:, i], "bias": stacked["bias"][i]}
    def save(run_dir):
        saver = ck.Checkpointer(run_dir, save_every=1, keep=1, async_save=False)
        saver.save(5, types.SimpleNamespace(step=np.int32(5), params=params, opt_state={},
                                            rng=np.zeros(2, np.uint32)), data_position=5, assets={})
        saver.close()

    save(tmp_path)
    msg = mod.restore_mismatch(tmp_path, 5, cfg, ValueError("orbax: tree mismatch\n(dump)"))
    assert msg.startswith("cannot resume: config 'tiny' does not match the parameters in") and "step 5" in msg
    assert "dit/block_adaln/kernel" in msg and "dit/block_0/adaln/kernel" in msg and "moved into" in msg
    # the parameters match, so the mismatch is elsewhere (the optimizer state): orbax's first line
    params["dit"]["block_adaln"] = stacked
    for i in range(cfg.model.dit.depth):
        del params["dit"][f"block_{i}"]["adaln"]
    save(tmp_path / "b")
    assert mod.restore_mismatch(tmp_path / "b", 5, cfg, ValueError("orbax: tree mismatch\n(dump)")) \
        == f"cannot resume from {ck.checkpoint_dir(tmp_path / 'b')} step 5: orbax: tree mismatch"
