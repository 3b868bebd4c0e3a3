"""Schedule and optimizer, train.py's refusals, and a SIGKILLed train.py run that resumes
from its last complete checkpoint to exactly the state of an uninterrupted run."""

import importlib.util
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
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
    params = {"w": jnp.ones((2, 2)), "b": jnp.ones((2,))}
    state = tx.init(params)
    zero = jax.tree_util.tree_map(jnp.zeros_like, params)
    updates, _ = tx.update(zero, state, params)  # zero gradient: only weight decay moves params
    np.testing.assert_allclose(updates["w"], -0.1 * 0.5 * np.ones((2, 2)), rtol=1e-6)
    np.testing.assert_allclose(updates["b"], 0.0)
    big = {"w": jnp.full((2, 2), 100.0), "b": jnp.full((2,), 100.0)}
    assert float(training.global_norm(big)) == pytest.approx(100 * np.sqrt(6), rel=1e-6)
    clipped, _ = tx.update(big, state, params)  # clip first: Adam sees the gradient / ||g||
    assert np.all(np.isfinite(np.asarray(clipped["w"])))


# ----------------------------------------------------------------------------- refusals


def _main_fails(capsys, argv, code=2):
    with pytest.raises(SystemExit) as e:
        _train_module().main(argv)
    assert e.value.code == code
    return capsys.readouterr().err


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
