"""export.py: run dir -> export round trip (f32 and bf16), CLI, and one clear error per bad input."""

import json
import pathlib
import shutil
import types

import jax
import numpy as np
import pytest

from mw_jax import checkpoint, envs, export
from mw_jax.config import load_config, to_dict
from mw_jax.export import ExportError, LoadedPolicy, load_policy
from mw_jax.policy import MotionWeavePolicy

from random_params import random_params  # noqa: E402

# as mw_jax.datagen writes them: 8 dims (current + previous frame); the tiny model reads 4
NORM = {"proprio": {"mean": [0.0, 0.6, 0.15, 0.5] * 2, "std": [0.1, 0.1, 0.05, 0.3] * 2,
                    "dims": ["hand_x", "hand_y", "hand_z", "gripper"] * 2}, "count": 10}
MANIFEST = {"camera": "corner4", "image_size": 56, "tasks": ["pick-place", "hand-insert"], "episodes": 4}


def make_run(run_dir: pathlib.Path, cfg, params, step: int = 3) -> pathlib.Path:
    """A minimal train.py-style run dir written through mw_jax.checkpoint."""
    ck = checkpoint.Checkpointer(run_dir, save_every=1, keep=2, async_save=False)
    state = types.SimpleNamespace(step=np.int32(step), params=params, opt_state={"mu": np.zeros(2, np.float32)},
                                  rng=np.zeros(2, np.uint32))
    ck.save(step, state, data_position=step,
            assets={"config": to_dict(cfg), "norm_stats": NORM, "dataset": MANIFEST})
    ck.close()
    return run_dir


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    cfg = load_config("tiny")
    params = random_params(MotionWeavePolicy(cfg))
    root = tmp_path_factory.mktemp("export")
    run = make_run(root / "run", cfg, params)
    exp = export.export_checkpoint(run, root / "exp")
    return types.SimpleNamespace(cfg=cfg, params=params, root=root, run=run, exp=exp)


def _obs(B=2, seed=0):
    rng = np.random.default_rng(seed)
    return {"image": rng.integers(0, 256, (B, 56, 56, 3)).astype(np.uint8),
            "instruction": ["pick up the puck and place it at the goal position", "push the puck into the hole"][:B],
            "proprio": (rng.normal(size=(B, 4)) * 0.1 + [0, 0.6, 0.15, 0.5]).astype(np.float32)}


def test_export_layout(tiny):
    names = {p.name for p in tiny.exp.iterdir()}
    assert set(export.REQUIRED_FILES) <= names
    meta = json.loads((tiny.exp / "metadata.json").read_text())
    assert meta["step"] == 3 and meta["source_run"] == str(tiny.run.absolute()) and meta["dtype"] == "float32"
    assert meta["format"] == export.EXPORT_FORMAT and meta["mw_jax_version"]
    man = json.loads((tiny.exp / "manifest.json").read_text())
    assert (man["camera"], man["image_size"], man["tasks"], man["rotate_180"]) == (
        "corner4", 56, ["pick-place", "hand-insert"], True)
    norm = json.loads((tiny.exp / "norm_stats.json").read_text())
    assert norm["proprio"]["std"] == pytest.approx(NORM["proprio"]["std"][:4]) and not norm["identity"]
    assert norm["raw"] == NORM
    assert json.loads((tiny.exp / "config.json").read_text()) == to_dict(tiny.cfg)
    assert not list(tiny.root.glob(".*partial*"))  # no leftover temp dir


def test_roundtrip_identical_actions(tiny):
    obs = _obs()
    ref = LoadedPolicy(tiny.cfg, tiny.params, export.parse_norm_stats(NORM, 4),
                       export.make_manifest(tiny.cfg, MANIFEST), {"step": 3})
    a_ref, att_ref = ref.act(obs, rng=7)
    from_export = load_policy(tiny.exp)
    from_run = load_policy(tiny.run)
    for pol in (from_export, from_run):
        a, att = pol.act(obs, rng=7)
        np.testing.assert_array_equal(a, a_ref)
        np.testing.assert_array_equal(att, att_ref)
    assert a_ref.shape == (2, 4, 4) and att_ref.shape == (2, 4, 16)
    np.testing.assert_allclose(att_ref.sum(-1), 1.0, rtol=1e-5)
    # another rng -> other actions; padding the batch does not change the rows
    assert not np.array_equal(from_export.act(obs, rng=8)[0], a_ref)
    a_pad, _ = from_export.act_raw(obs["image"][:1], obs["instruction"][:1], obs["proprio"][:1], rng=7, pad_to=2)
    assert a_pad.shape == (1, 4, 4)
    np.testing.assert_allclose(a_pad[0], a_ref[0], atol=1e-5)  # same noise row, same inputs
    # tasks resolve to their instruction
    tasks = ["pick-place", "hand-insert"]
    a_task, _ = from_export.act({"image": obs["image"], "proprio": obs["proprio"], "task": tasks}, rng=7)
    a_instr, _ = from_export.act({"image": obs["image"], "proprio": obs["proprio"],
                                  "instruction": [envs.instruction(t) for t in tasks]}, rng=7)
    np.testing.assert_array_equal(a_task, a_instr)
    # row 0's instruction is _obs()'s; row 1's adds "with the gripper" to it: the text reaches the actions
    np.testing.assert_allclose(a_task[0], a_ref[0], atol=1e-5)
    assert not np.allclose(a_task[1], a_ref[1], atol=1e-4)


def test_bf16_export_via_cli(tiny, capsys):
    out = tiny.root / "exp_bf16"
    assert export.main(["--run", str(tiny.run), "--out", str(out), "--bf16"]) == 0
    assert "exported" in capsys.readouterr().out
    pol = load_policy(out)
    assert pol.metadata["dtype"] == "bfloat16"
    assert {x.dtype for x in jax.tree_util.tree_leaves(pol.params)} == {jax.numpy.dtype("bfloat16")}
    a, att = pol.act(_obs(), rng=7)
    a32, _ = load_policy(tiny.exp).act(_obs(), rng=7)
    assert a.shape == (2, 4, 4) and np.isfinite(a).all() and np.isfinite(att).all()
    assert np.abs(a - a32).max() < 0.3
    # existing --out is refused without --force
    assert export.main(["--run", str(tiny.run), "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err


@pytest.mark.parametrize("remove", ["norm_stats.json", "params", "metadata.json", "config.json", "manifest.json"])
def test_missing_file_named(tiny, tmp_path, remove):
    bad = tmp_path / "exp"
    shutil.copytree(tiny.exp, bad)
    target = bad / remove
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    with pytest.raises(ExportError, match=f"missing {remove}"):
        load_policy(bad)


def test_partial_export(tiny, tmp_path):
    bad = tmp_path / "exp"
    shutil.copytree(tiny.exp, bad)
    shutil.rmtree(bad / "params")
    (bad / "params").mkdir()
    with pytest.raises(ExportError, match="params/ is empty"):
        load_policy(bad)
    shutil.rmtree(bad)
    shutil.copytree(tiny.exp, bad)
    text = (bad / "metadata.json").read_text()
    (bad / "metadata.json").write_text(text[: len(text) // 2])  # truncated write
    with pytest.raises(ExportError, match="metadata.json is not valid JSON"):
        load_policy(bad)


def test_not_a_checkpoint(tmp_path):
    with pytest.raises(ExportError, match="does not exist"):
        load_policy(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ExportError, match="neither an export"):
        load_policy(tmp_path / "empty")
    (tmp_path / "fresh_run").mkdir()
    (tmp_path / "fresh_run" / "config.json").write_text("{}")
    with pytest.raises(ExportError, match="neither checkpoints/"):
        load_policy(tmp_path / "fresh_run")
    with pytest.raises(ExportError, match="no checkpoints"):
        export.export_checkpoint(tmp_path / "empty", tmp_path / "out")


def test_config_params_mismatch_lists_keys(tiny, tmp_path):
    bad = tmp_path / "exp"
    shutil.copytree(tiny.exp, bad)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["model"]["dit"]["width"] = 48  # DiT kernels change shape
    cfg["model"]["use_hrc"] = False  # HRC params become unexpected, m_to_context missing
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ExportError) as e:
        load_policy(bad)
    msg = str(e.value)
    assert "does not match" in msg and "shape mismatch" in msg and "dit/" in msg
    assert "unexpected in the params" in msg and "hrc/" in msg
    assert "missing from the params" in msg and "m_to_context" in msg


def test_pre_stacked_adaln_checkpoint_is_named_as_such():
    """A checkpoint with the DiT's per-block adaLN layout (before dit/block_adaln) is refused
    with the keys listed and the reason given."""
    cfg = load_config("tiny")
    shapes = export.expected_param_shapes(cfg)
    kernel, bias = shapes.pop("dit/block_adaln/kernel"), shapes.pop("dit/block_adaln/bias")
    width, depth, six_w = kernel[0]
    for i in range(depth):
        shapes[f"dit/block_{i}/adaln/kernel"] = ((width, six_w), kernel[1])
        shapes[f"dit/block_{i}/adaln/bias"] = ((six_w,), bias[1])
    with pytest.raises(ExportError) as e:
        export.check_params_match(cfg, shapes, "old_run")
    msg = str(e.value)
    assert "dit/block_adaln/kernel" in msg and "dit/block_1/adaln/kernel" in msg
    assert "moved into one dit/block_adaln" in msg
    shapes = {k: v for k, v in shapes.items() if "/adaln/" not in k}
    with pytest.raises(ExportError) as e:  # an ordinary mismatch gets no such note
        export.check_params_match(cfg, shapes, "old_run")
    assert "moved into" not in str(e.value)


def test_unknown_task_and_bad_inputs(tiny):
    pol = load_policy(tiny.exp)
    with pytest.raises(ExportError, match="unknown task 'reach'"):
        pol.check_task("reach")
    with pytest.raises(ExportError, match="not one this policy was trained on"):
        pol.check_task("assembly")
    pol.check_task("assembly", allow_untrained=True)
    with pytest.raises(ExportError, match="unknown task"):
        pol.act({"image": _obs()["image"], "proprio": _obs()["proprio"], "task": "reach"})
    obs = _obs()
    with pytest.raises(ExportError, match=r"shape \(B, 56, 56, 3\)"):
        pol.act_raw(obs["image"][:, :32], obs["instruction"], obs["proprio"])
    with pytest.raises(ExportError, match="proprio must have shape"):
        pol.act_raw(obs["image"], obs["instruction"], obs["proprio"][:, :3])
    with pytest.raises(ExportError, match="instructions for 2 images"):
        pol.act_raw(obs["image"], ["one"], obs["proprio"])
