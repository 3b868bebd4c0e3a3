"""Several hosts: train.py as two processes (jax.distributed on localhost, 4 CPU devices each)
trains, saves and resumes exactly like one process with all 8 devices.

What it exercises that the in-process sharding tests cannot: ``maybe_initialize_distributed``
from the launcher's variables, each host loading only its rows of the global batch from the
real dataset (``host_data_shard`` -> the loader's shard), ``make_array_from_process_local_data``,
the cross-process collectives of the step (gloo on CPU), orbax saving and restoring from two
processes, and the metrics written once (process 0).
"""

import os
import re
import socket
import subprocess
import sys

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


def _two_hosts(cmd) -> list[str]:
    """Run ``cmd`` as processes 0 and 1 of a 2-process job; their stderr."""
    address = f"127.0.0.1:{_free_port()}"
    procs = [subprocess.Popen(cmd, cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                              env=_env(4, JAX_COORDINATOR_ADDRESS=address, JAX_NUM_PROCESSES="2",
                                       JAX_PROCESS_ID=str(i)))
             for i in range(2)]
    try:
        errs = [p.communicate(timeout=300)[1] for p in procs]
    finally:
        for p in procs:
            p.kill()
    for i, (p, err) in enumerate(zip(procs, errs)):
        assert p.returncode == 0, f"process {i}:\n{err[-3000:]}"
    return errs


@pytest.mark.slow
def test_two_hosts_train_and_resume_like_one(tmp_path):
    cfg = tiny_dataset_config()
    datagen.generate(cfg, progress=False)
    hosts, one = tmp_path / "two_hosts", tmp_path / "one_host"

    errs = _two_hosts(_cmd(cfg, hosts, 2, "--overwrite"))
    for i, err in enumerate(errs):
        assert f"on 8 devices (cpu); host data shard {i}/2" in err, err[-3000:]
    errs = _two_hosts(_cmd(cfg, hosts, 4, "--resume"))
    assert all("at step 2 (data position 2)" in err for err in errs), errs[0][-3000:]
    r = subprocess.run(_cmd(cfg, one, 4), cwd=REPO_ROOT, env=_env(8), capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "host data shard 0/1" in r.stderr

    assert ck.saved_steps(hosts) == ck.saved_steps(one) == [2, 4]
    a, b = ck.load_params(hosts), ck.load_params(one)
    paths_a, paths_b = (jax.tree_util.tree_flatten_with_path(t)[0] for t in (a, b))
    assert [p for p, _ in paths_a] == [p for p, _ in paths_b]
    for (path, x), (_, y) in zip(paths_a, paths_b):  # fp32; only the reduction order differs
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=5e-5,
                                   err_msg=jax.tree_util.keystr(path))
    ma, mb = training.read_metrics(hosts), training.read_metrics(one)
    assert [m["step"] for m in ma] == [m["step"] for m in mb] == [1, 2, 3, 4]  # written once
    for x, y in zip(ma, mb):
        assert x["loss"] == pytest.approx(y["loss"], rel=1e-5), (x, y)
