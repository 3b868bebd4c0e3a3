"""datagen: tiny dataset shapes/values, replay reproduces recorded states, resume."""

import hashlib
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from mw_jax import config as cfglib
from mw_jax import datagen, envs, masks

OVERRIDES = ["data.episode_length=12", "data.workers=2"]


def tiny_dataset_config():
    """The tiny config's data at a path keyed by the code that produces it (shared with
    test_dataset.py; datagen is resumable, so the second user reuses it)."""
    h = hashlib.sha1()
    for f in ("datagen.py", "masks.py", "envs.py", "seeds.py"):
        h.update((pathlib.Path(datagen.__file__).parent / f).read_bytes())
    h.update(repr(OVERRIDES).encode())
    path = pathlib.Path(tempfile.gettempdir()) / f"mw_jax_tiny_{h.hexdigest()[:12]}"
    return cfglib.load_config("tiny", OVERRIDES + [f"data.path={path}"])


@pytest.fixture(scope="module")
def tiny():
    cfg = tiny_dataset_config()
    manifest = datagen.generate(cfg, progress=False)
    return cfg, manifest


def _ep(cfg, e):
    d = datagen.episode_dir(cfg.data.path, e["task"], e["seed"])
    return d, np.load(d / "data.npz"), np.load(d / "images.npy"), json.loads((d / "meta.json").read_text())


def test_shapes_and_values(tiny):
    cfg, m = tiny
    d = cfg.data
    assert m["complete"] and m["camera"] == "corner4" and m["image_size"] == 56
    assert set(m["versions"]) >= {"mujoco", "metaworld", "mw_jax"}
    assert len(m["episodes"]) == len(d.tasks) * d.episodes_per_task
    T, S, R = d.episode_length, d.image_size, d.mask_resolution
    for e in m["episodes"]:
        path, z, img, meta = _ep(cfg, e)
        assert img.shape == (T + 1, S, S, 3) and img.dtype == np.uint8 and img.std() > 10
        assert z["proprio"].shape == (T + 1, 8) and z["proprio"].dtype == np.float32
        np.testing.assert_allclose(z["proprio"][:, :4], z["obs"][:, :4].astype(np.float32))
        assert z["actions"].shape == (T, 4) and np.abs(z["actions"]).max() <= 1.0
        assert z["qpos"].shape[0] == T + 1 and z["mocap_pos"].shape[0] == T + 1
        assert z["success"].shape == (T,) and meta["first_success"] >= 0
        assert meta["instruction"] == envs.instruction(e["task"])
        mk = masks.unpack_masks(np.load(path / "masks.npy"), R)
        assert mk.shape == (T + 1, R, R)
        frac = mk.mean(axis=(1, 2))
        assert (frac > 0.03).all() and (frac < 0.4).all(), frac  # the arm covers ~15%
    for task in d.tasks:
        tried = m["seeds"][task]
        assert sum(r["success"] for r in tried) == d.episodes_per_task
        assert all(r["seed"] >= 1_000_000 for r in tried)  # training seed range
    stats = json.loads((pathlib.Path(d.path) / "norm_stats.json").read_text())
    assert len(stats["proprio"]["mean"]) == 8 and min(stats["proprio"]["std"]) > 0


def test_replay_reproduces_states(tiny):
    cfg, m = tiny
    for e in m["episodes"][:: cfg.data.episodes_per_task]:  # one per task
        _, z, img, meta = _ep(cfg, e)
        env = envs.make_env(e["task"], e["seed"], cfg.data.image_size, cfg.data.camera)
        try:
            obs, _ = env.reset()
            np.testing.assert_array_equal(env.data.qpos, z["qpos"][0])
            np.testing.assert_array_equal(env.render_rgb(), img[0])
            for t, a in enumerate(z["actions"]):
                obs, *_ = env.step(a)
                np.testing.assert_allclose(env.data.qpos, z["qpos"][t + 1], atol=1e-10)
                np.testing.assert_allclose(env.data.mocap_pos, z["mocap_pos"][t + 1], atol=1e-10)
        finally:
            env.close()


def test_resume_does_not_redo(tiny, tmp_path):
    cfg, _ = tiny
    # a clean second run: nothing to do, and nothing written (readers never see it incomplete)
    mpath = pathlib.Path(cfg.data.path) / "manifest.json"
    before = mpath.stat().st_mtime_ns
    m2 = datagen.generate(cfg, progress=False)
    assert m2["ran_this_call"] == {"episodes": 0, "masks": 0}
    assert mpath.stat().st_mtime_ns == before
    # on a copy (other test files, in other workers, read the shared data): simulate an
    # interrupt, one episode (and its masks) missing, manifest incomplete
    shutil.copytree(cfg.data.path, tmp_path / "data")
    cfg = cfglib.apply_overrides(cfg, {"data.path": str(tmp_path / "data")})
    e = m2["episodes"][-1]
    d = datagen.episode_dir(cfg.data.path, e["task"], e["seed"])
    shutil.rmtree(d)
    mpath = pathlib.Path(cfg.data.path) / "manifest.json"
    mpath.write_text(json.dumps({**m2, "complete": False}))
    m3 = datagen.generate(cfg, progress=False)
    assert m3["ran_this_call"] == {"episodes": 1, "masks": 1}
    assert m3["episodes"] == m2["episodes"] and m3["seeds"] == m2["seeds"]


def test_two_processes_on_one_path_generate_it_once(tmp_path):
    """Two datagen processes on the same path (two hosts of a run, two test workers): the
    second waits for the first's lock, then finds the data complete and does nothing."""
    path = tmp_path / "data"
    cmd = [sys.executable, "-m", "mw_jax.datagen", "--config", "configs/tiny.py", "--no-progress",
           "data.episode_length=4", "data.episodes_per_task=1", "data.workers=1", f"data.path={path}"]
    root = pathlib.Path(datagen.__file__).resolve().parent.parent
    procs = [subprocess.Popen(cmd, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    lines = sorted(o[0].strip().splitlines()[-1] for o in outs)
    assert lines[0].startswith(f"{path}: 2 episodes, "), lines
    assert lines[1] == f"{path}: complete, 2 episodes; nothing to do", lines


def test_rollout_is_deterministic():
    a = datagen.rollout("pick-place", 1_000_000, 3, 32, "corner4", False)
    b = datagen.rollout("pick-place", 1_000_000, 3, 32, "corner4", False)
    np.testing.assert_array_equal(a["qpos"], b["qpos"])
    np.testing.assert_array_equal(a["images"], b["images"])
