"""Several hosts: train.py as two processes (jax.distributed on localhost, 4 CPU devices each)
trains, stops on a signal to one host, saves and resumes like one process with all 8 devices.

What it exercises that the in-process sharding tests cannot: ``maybe_initialize_distributed``
from the launcher's variables, each host loading only its rows of the global batch from the
real dataset (``host_data_shard`` -> the loader's shard), ``make_array_from_process_local_data``,
the cross-process collectives of the step (gloo on CPU), orbax saving and restoring from two
processes, the hosts' agreement on the step to stop at, and the metrics written once (process 0).
"""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import jax
import numpy as np
import pytest

from mw_jax import checkpoint as ck
from mw_jax import datagen, training

from conftest import REPO_ROOT
from test_datagen import OVERRIDES, tiny_dataset_config  # noqa: E402

DEVICES = "--xla_force_host_platform_device_count="


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(devices: int, **extra) -> dict:
    env = dict(os.environ)  # conftest's compile flags and cache; the device count replaced
    flags = re.sub(DEVICES + r"\d+", "", env.get("XLA_FLAGS", ""))
    env["XLA_FLAGS"] = f"{flags} {DEVICES}{devices}".strip()
    for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        env.pop(k, None)
    env.update(extra)
    return env


def _cmd(cfg, workdir, steps, *extra):
    return [sys.executable, str(REPO_ROOT / "train.py"), "--config", "configs/tiny.py", *OVERRIDES,
            f"data.path={cfg.data.path}", f"train.steps={steps}", "train.batch_size=8",
            "train.mesh_data=2", "train.mesh_fsdp=4", "train.save_every=2", "train.log_every=1",
            "--workdir", str(workdir), "--no-datagen", "--no-progress", *extra]


def _start_two_hosts(cmd) -> list[subprocess.Popen]:
    """Start ``cmd`` as processes 0 and 1 of a 2-process job on localhost."""
    address = f"127.0.0.1:{_free_port()}"
    return [subprocess.Popen(cmd, cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                             env=_env(4, JAX_COORDINATOR_ADDRESS=address, JAX_NUM_PROCESSES="2",
                                      JAX_PROCESS_ID=str(i)))
            for i in range(2)]


def _wait(procs, code=0) -> list[str]:
    """Wait for the processes; each must exit ``code``. Their stderr."""
    try:
        errs = [p.communicate(timeout=300)[1] for p in procs]
    finally:
        for p in procs:
            p.kill()
    for i, (p, err) in enumerate(zip(procs, errs)):
        assert p.returncode == code, f"process {i} exited {p.returncode}, not {code}:\n{err[-3000:]}"
    return errs


@pytest.mark.slow
def test_two_hosts_train_stop_and_resume_like_one(tmp_path):
    """SIGTERM to host 0 alone: both hosts stop together at step 10 (the stop check's all-gather
    every 10 steps), save it and exit 143; --resume on both finishes the run; the result is one
    8-device process's uninterrupted run."""
    cfg = tiny_dataset_config()
    datagen.generate(cfg, progress=False)
    hosts, one = tmp_path / "two_hosts", tmp_path / "one_host"

    procs = _start_two_hosts(_cmd(cfg, hosts, 12, "--overwrite"))
    deadline = time.time() + 240
    while not any(m["step"] >= 1 for m in _metrics_so_far(hosts)):  # training, far from step 10
        assert all(p.poll() is None for p in procs), procs[0].stderr.read()[-3000:]
        assert time.time() < deadline, "no step within 240 s"
        time.sleep(0.05)
    procs[0].send_signal(signal.SIGTERM)
    errs = _wait(procs, code=128 + signal.SIGTERM)
    assert "host data shard 0/2" in errs[0] and "host data shard 1/2" in errs[1], errs[1][-3000:]
    assert "stopped: SIGTERM at step 10 of 12" in errs[0], errs[0][-3000:]
    assert "stopped: another process's stop request at step 10 of 12" in errs[1], errs[1][-3000:]
    assert ck.latest_step(hosts) == 10

    errs = _wait(_start_two_hosts(_cmd(cfg, hosts, 12, "--resume")))
    assert all("at step 10 (data position 10)" in err for err in errs), errs[0][-3000:]
    r = subprocess.run(_cmd(cfg, one, 12), cwd=REPO_ROOT, env=_env(8), capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "host data shard 0/1" in r.stderr

    assert ck.saved_steps(hosts) == ck.saved_steps(one) == [10, 12]
    ma, mb = training.read_metrics(hosts), training.read_metrics(one)
    assert [m["step"] for m in ma] == [m["step"] for m in mb] == list(range(1, 13))  # written once
    for x, y in zip(ma, mb):  # 2e-7 measured; the old loader's batches: 4e-2 at step 1
        assert x["loss"] == pytest.approx(y["loss"], rel=1e-5), (x, y)
    a, b = ck.load_params(hosts), ck.load_params(one)
    paths_a, paths_b = (jax.tree_util.tree_flatten_with_path(t)[0] for t in (a, b))
    assert [p for p, _ in paths_a] == [p for p, _ in paths_b]
    # fp32; only the reduction order differs (gloo across processes, XLA within one). Adam's
    # m / sqrt(v) turns that noise in a near-zero gradient into steps of up to lr (1e-3): two
    # AIMG biases differed by 5.3e-5 after 12 steps, every other leaf by < 1e-6. Batches drawn
    # other than the 1-host run's (the loader before 2026-12-19) gave 3e-2 after 20 steps.
    for (path, x), (_, y) in zip(paths_a, paths_b):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=2e-4,
                                   err_msg=jax.tree_util.keystr(path))


def _metrics_so_far(workdir) -> list[dict]:
    """The metrics lines written so far (a line being written is skipped)."""
    path = workdir / "metrics.jsonl"
    out = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    return out
