"""scripts/open_loop.py: chunk targets line up with frame t, references and the CLI."""

import importlib.util
import json
import os
import types

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from mw_jax import checkpoint, datagen, export
from mw_jax.config import to_dict
from mw_jax.dataset import MetaWorldDataset

from test_datagen import tiny_dataset_config  # noqa: E402
from test_evaluate import _random_params  # noqa: E402

_spec = importlib.util.spec_from_file_location("open_loop", os.path.join(os.path.dirname(__file__), "..", "scripts",
                                                                         "open_loop.py"))
open_loop = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(open_loop)


@pytest.fixture(scope="module")
def tiny():
    cfg = tiny_dataset_config()
    datagen.generate(cfg, progress=False)
    return cfg, MetaWorldDataset(cfg.data.path)


def test_targets_and_references():
    a = np.arange(12, dtype=np.float32).reshape(6, 2)  # T = 6 actions of 2 dims
    np.testing.assert_array_equal(open_loop.chunk_targets(a, 0, 4), a[:4])
    np.testing.assert_array_equal(open_loop.chunk_targets(a, 4, 4), a[[4, 5, 5, 5]])  # last action repeats
    np.testing.assert_array_equal(open_loop.hold_previous(a, 0, 3), np.zeros((3, 2)))
    np.testing.assert_array_equal(open_loop.hold_previous(a, 2, 3), a[[1, 1, 1]])
    p, t = np.zeros((2, 4, 4)), np.zeros((2, 4, 4))
    p[..., 3] = 2.0  # gripper off by 2 everywhere
    p[:, 0, 0] = 4.0  # x of the first action off by 4
    e = open_loop.errors(p, t)
    assert e["mse_gripper"] == pytest.approx(4.0)
    assert e["mse_xyz"] == pytest.approx(16.0 / 12)
    assert e["mse_first"] == pytest.approx((16.0 + 4.0) / 4)
    assert e["mse"] == pytest.approx((4.0 * 4 + 16.0) / 16)


class _Oracle:
    """Answers each recorded frame with the recorded chunk starting ``shift`` steps later;
    frames are recognised by their image and raw proprio (the hand starts at the same place in
    every episode, so the proprio alone repeats)."""

    def __init__(self, cfg, dataset, shift=0):
        self.cfg, self.table = cfg, {}
        for ep in range(len(dataset.episodes)):
            arr = dataset.arrays(ep)
            for t in range(len(arr["actions"])):
                key = dataset.image(ep, t).tobytes() + arr["proprio"][t, :cfg.model.proprio_dim].tobytes()
                self.table[key] = open_loop.chunk_targets(arr["actions"], t + shift, cfg.model.action_horizon)

    def act_raw(self, images, instructions, proprios, rng=None, pad_to=None):
        keys = [np.asarray(i).tobytes() + np.asarray(p, np.float32).tobytes() for i, p in zip(images, proprios)]
        return np.stack([self.table[k] for k in keys]), None


def test_oracle_scores_zero_and_a_shifted_one_does_not(tiny):
    cfg, ds = tiny
    frames = open_loop.pick_frames(ds, ["pick-place", "hand-insert"], per_task=8, seed=0)
    assert all(len(v) == 8 for v in frames.values())
    exact = open_loop.evaluate_open_loop(_Oracle(cfg, ds), ds, frames, batch=5, samples=2)
    assert exact["all"]["policy"]["mse"] == 0.0 == exact["all"]["policy, mean of 2"]["mse"]
    shifted = open_loop.evaluate_open_loop(_Oracle(cfg, ds, shift=1), ds, frames, batch=5)
    assert shifted["all"]["policy"]["mse"] > 0.0
    # the references do not depend on the predictor
    assert shifted["all"]["hold a_{t-1}"] == exact["all"]["hold a_{t-1}"]
    assert exact["all"]["task mean"]["mse"] > 0.0


def test_cli_on_a_real_checkpoint(tiny, tmp_path, capsys):
    cfg, ds = tiny
    run = tmp_path / "run"
    ck = checkpoint.Checkpointer(run, save_every=1, keep=1, async_save=False)
    state = types.SimpleNamespace(step=np.int32(1), params=_random_params(cfg), opt_state={},
                                  rng=np.zeros(2, np.uint32))
    ck.save(1, state, data_position=1, assets={
        "config": to_dict(cfg), "norm_stats": json.loads((ds.path / "norm_stats.json").read_text()),
        "dataset": {"path": str(ds.path), "manifest": ds.manifest}})
    ck.close()
    out = tmp_path / "ol.json"
    assert open_loop.main([str(run), "--frames", "4", "--batch", "4", "--samples", "3", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| all | policy |" in printed and "hold a_{t-1}" in printed
    res = json.loads(out.read_text())["result"]
    assert set(res) == {"pick-place", "hand-insert", "all"}
    one, mean3 = res["all"]["policy"]["mse"], res["all"]["policy, mean of 3"]["mse"]
    assert np.isfinite(one) and np.isfinite(mean3) and one != mean3  # the draws differ: the noise is not reused
    assert open_loop.main([str(run), "--samples", "0"]) == 2
    assert "--samples must be >= 1" in capsys.readouterr().err
    assert open_loop.main([str(run), "--data", str(tmp_path / "none")]) == 2
    assert "missing manifest.json" in capsys.readouterr().err
