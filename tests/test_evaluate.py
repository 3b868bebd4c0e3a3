"""evaluation.py / evaluate.py: protocol run on a tiny export, results schema, table, video, seeds."""

import json
import os
import pathlib
import types

os.environ.setdefault("MUJOCO_GL", "egl")

import jax
import numpy as np
import pytest

import evaluate as evaluate_cli
from mw_jax import checkpoint, envs, evaluation, export, seeds
from mw_jax.config import load_config, to_dict
from mw_jax.policy import MotionWeavePolicy

from random_params import random_params  # noqa: E402

TABLE_HEADER = "| Method | Pick Place | Disassemble | Stick Pull | Assembly | Shelf Place | Hand Insert | Avg. |"
EPISODE_KEYS = {"task", "episode", "seed", "success", "first_success_step", "steps"}


def _random_params(cfg, seed=0):
    return random_params(MotionWeavePolicy(cfg), seed)


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory):
    cfg = load_config("tiny")
    root = tmp_path_factory.mktemp("evaluate")
    ck = checkpoint.Checkpointer(root / "run", save_every=1, keep=1, async_save=False)
    state = types.SimpleNamespace(step=np.int32(1), params=_random_params(cfg), opt_state={},
                                  rng=np.zeros(2, np.uint32))
    ck.save(1, state, data_position=1, assets={
        "config": to_dict(cfg),
        "norm_stats": {"proprio": {"mean": [0.0, 0.6, 0.15, 0.5], "std": [0.1, 0.1, 0.05, 0.3]}},
        "dataset": {"camera": "corner4", "image_size": 56, "tasks": ["pick-place", "hand-insert"]}})
    ck.close()
    return export.export_checkpoint(root / "run", root / "exp")


def test_train_and_eval_seeds_disjoint():
    all_eval, all_train = set(), set()
    for task in envs.TASKS:
        ev = seeds.eval_seeds(task, 25)
        assert len(set(ev)) == 25 and ev == seeds.eval_seeds(task, 25)  # fixed
        tr = set(seeds.train_seed_list(task, 5000))
        assert not set(ev) & tr, task
        assert not set(ev) & all_eval and not tr & all_train  # tasks do not share seeds either
        all_eval |= set(ev)
        all_train |= tr
    assert not all_eval & all_train
    seeds.assert_disjoint(envs.TASKS, n_eval=25, n_train=5000)


def test_evaluate_cli_results_table_video(tiny_export, tmp_path, capsys):
    out = tmp_path / "eval"
    rc = evaluate_cli.main(["--checkpoint", str(tiny_export), "--tasks", "pick-place", "--episodes", "2",
                            "--max-steps", "6", "--video", "1", "--workers", "1", "--out", str(out),
                            "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert TABLE_HEADER in printed

    res = json.loads((out / "results.json").read_text())
    assert res["schema_version"] == evaluation.RESULTS_SCHEMA_VERSION
    assert {"checkpoint", "protocol", "episodes", "summary", "source", "videos", "timing"} <= set(res)
    p = res["protocol"]
    assert (p["episodes"], p["max_steps"], p["execute_steps"], p["action_horizon"]) == (2, 6, 2, 4)
    assert (p["camera"], p["image_size"], p["rotate_180"], p["paper_protocol"]) == ("corner4", 56, True, False)
    eps = res["episodes"]
    assert len(eps) == 2 and all(set(e) >= EPISODE_KEYS for e in eps)
    assert [e["seed"] for e in eps] == seeds.eval_seeds("pick-place", 2)
    for e in eps:
        assert e["task"] == "pick-place" and isinstance(e["success"], bool)
        assert 1 <= e["steps"] <= 6 and (e["success"] or e["steps"] == 6)
        assert (e["first_success_step"] is None) == (not e["success"])
    s = res["summary"]
    assert s["per_task"]["pick-place"]["episodes"] == 2 and s["num_tasks"] == 1 and not s["all_six_tasks"]
    assert s["average"] == pytest.approx(s["per_task"]["pick-place"]["success_rate"])
    assert res["source"]["step"] == 1

    md = (out / "results.md").read_text()
    rows = [ln for ln in md.splitlines() if ln.startswith("|")]
    assert rows[0] == TABLE_HEADER and len(rows) == 3
    cells = [c.strip() for c in rows[2].strip("|").split("|")]
    assert len(cells) == 8 and cells[2:7] == ["-"] * 5
    assert float(cells[1]) == pytest.approx(s["per_task"]["pick-place"]["success_rate"])

    assert len(res["videos"]) == 1
    from PIL import Image

    vid = pathlib.Path(res["videos"][0])
    assert vid.exists() and vid.suffix == ".gif" and vid.name.startswith("pick-place_ep00_seed")
    with Image.open(vid) as im:
        # 3 decisions (6 steps / 2) + the final frame; obs + 4 horizon panels of 224 px
        assert im.n_frames == 4
        assert im.size[0] == 5 * 224 and im.size[1] > 224
        for k in range(im.n_frames):
            im.seek(k)
            assert np.asarray(im.convert("RGB")).std() > 1  # not blank


def test_unknown_task_is_one_error(tiny_export, tmp_path, capsys):
    rc = evaluate_cli.main(["--checkpoint", str(tiny_export), "--tasks", "reach", "--out", str(tmp_path)])
    assert rc == 2
    assert "unknown task 'reach'" in capsys.readouterr().err
    rc = evaluate_cli.main(["--checkpoint", str(tmp_path / "missing"), "--out", str(tmp_path)])
    assert rc == 2
    assert "does not exist" in capsys.readouterr().err


def test_summary_and_table_all_tasks():
    recs = []
    for k, task in enumerate(envs.TASKS):
        for i in range(4):
            ok = i < k % 5  # 0, 1, 2, 3, 4(->all 4), 0 successes
            recs.append({"task": task, "episode": i, "seed": i, "success": ok,
                         "first_success_step": 10 if ok else None, "steps": 10 if ok else 175})
    s = evaluation.summarize(recs, envs.TASKS)
    rates = [0.0, 25.0, 50.0, 75.0, 100.0, 0.0]
    assert [s["per_task"][t]["success_rate"] for t in envs.TASKS] == rates
    assert s["average"] == pytest.approx(np.mean(rates)) and s["all_six_tasks"]
    table = evaluation.markdown_table(s, "ours")
    assert table.splitlines()[0] == TABLE_HEADER
    assert table.splitlines()[2] == "| ours | 0.0 | 25.0 | 50.0 | 75.0 | 100.0 | 0.0 | 41.7 |"


def test_attention_overlay_is_row_major_and_baseline_plain():
    img = np.full((56, 56, 3), 128, np.uint8)
    alpha = np.zeros(16, np.float32)
    alpha[1] = 1.0  # row 0, column 1 of the 4x4 grid
    over = evaluation.attention_overlay(img, alpha, grid=4, size=56).astype(int)
    diff = np.abs(over - 128).sum(-1)
    y, x = np.unravel_index(diff.argmax(), diff.shape)
    assert y < 14 and 14 <= x < 28
    assert diff[50, 50] == 0  # far cells untouched
    plain = evaluation.video_frame(img, None, grid=4)
    heat = evaluation.video_frame(img, np.stack([alpha] * 4), grid=4)
    end = evaluation.video_frame(img, None, grid=4, num_horizons=4)  # final frame of an AIMG episode
    assert plain.shape[1] == 224 and heat.shape[1] == 5 * 224 and plain.shape[0] == heat.shape[0]
    assert end.shape == heat.shape
    with pytest.raises(ValueError, match="share one shape"):
        evaluation.write_video(pathlib.Path("/nonexistent/x"), [plain, heat])


def test_baseline_in_process_plain_frames(tmp_path):
    """Baseline variant (no AIMG): attention is None, frames are the observation alone;
    workers=0 steps the envs in this process."""
    cfg = load_config("tiny:baseline")
    params = _random_params(cfg, seed=1)
    norm = export.parse_norm_stats(None, cfg.model.proprio_dim)
    pol = export.LoadedPolicy(cfg, params, norm, export.make_manifest(cfg, None), {"step": 0},
                              source=tmp_path / "baseline")
    assert not pol.has_attention and norm["identity"]
    res = evaluation.evaluate(pol, tasks=["hand-insert"], episodes=1, max_steps=3, execute_steps=1,
                              workers=0, video=1, out_dir=tmp_path / "out", progress=False, print_table=False)
    (e,) = res["episodes"]
    assert e["seed"] == seeds.eval_seeds("hand-insert", 1)[0] and 1 <= e["steps"] <= 3
    from PIL import Image

    with Image.open(res["videos"][0]) as im:
        assert im.size[0] == 224 and im.n_frames == e["steps"] + 1


def test_interrupted_evaluation_keeps_finished_tasks(tiny_export, tmp_path, monkeypatch):
    """A run that dies in its second task leaves the first task's episodes on disk
    (results.partial.json); a run that finishes removes the partial file."""
    out = tmp_path / "eval"
    real_run_task = evaluation.run_task

    def dies_on_second_task(policy, pool, task, **kw):
        if task == "hand-insert":
            raise KeyboardInterrupt("stopped")  # what a timeout's SIGINT or a crash looks like here
        return real_run_task(policy, pool, task, **kw)

    monkeypatch.setattr(evaluation, "run_task", dies_on_second_task)
    with pytest.raises(KeyboardInterrupt):
        evaluation.evaluate(str(tiny_export), tasks=["pick-place", "hand-insert"], episodes=1, max_steps=2,
                            workers=0, out_dir=out, progress=False, print_table=False)
    part = json.loads((out / evaluation.PARTIAL_RESULTS).read_text())
    assert part["tasks_done"] == ["pick-place"] and not (out / "results.json").exists()
    assert [e["task"] for e in part["episodes"]] == ["pick-place"]
    assert part["summary"]["per_task"]["pick-place"]["episodes"] == 1

    # --resume with another protocol is refused, naming the key
    monkeypatch.setattr(evaluation, "run_task", real_run_task)
    with pytest.raises(export.ExportError, match="max_steps=2, this run max_steps=3"):
        evaluation.evaluate(str(tiny_export), tasks=["pick-place", "hand-insert"], episodes=1, max_steps=3,
                            workers=0, out_dir=out, progress=False, print_table=False, resume=True)

    # --resume runs only the unfinished task and gives what an uninterrupted run gives
    ran = []

    def counting(policy, pool, task, **kw):
        ran.append(task)
        return real_run_task(policy, pool, task, **kw)

    monkeypatch.setattr(evaluation, "run_task", counting)
    resumed = evaluation.evaluate(str(tiny_export), tasks=["pick-place", "hand-insert"], episodes=1, max_steps=2,
                                  workers=0, out_dir=out, progress=False, print_table=False, resume=True)
    assert ran == ["hand-insert"]
    assert (out / "results.json").exists() and not (out / evaluation.PARTIAL_RESULTS).exists()
    whole = evaluation.evaluate(str(tiny_export), tasks=["pick-place", "hand-insert"], episodes=1, max_steps=2,
                                workers=0, out_dir=tmp_path / "whole", progress=False, print_table=False)
    assert resumed["episodes"] == whole["episodes"] and resumed["summary"] == whole["summary"]
    assert list(resumed["timing"]["per_task_s"]) == ["pick-place", "hand-insert"]


def test_seed_set_train_replays_the_demonstrations_layouts(tmp_path):
    """seed_set='train' runs episodes on the training demonstrations' seeds, read from the
    dataset manifest train.py saves in the checkpoint assets; it is marked as not the protocol,
    and asking for more episodes than demonstrations names the task and the count."""
    cfg = load_config("tiny:baseline")
    demo = seeds.train_seed_list("hand-insert", 3)
    dataset = {"path": "data/x", "num_samples": 10, "manifest": {
        "camera": "corner4", "image_size": 56, "tasks": ["hand-insert"],
        "episodes": [{"task": "pick-place", "seed": 7}] + [{"task": "hand-insert", "seed": s} for s in demo[1:]]}}
    params, norm = _random_params(cfg, seed=2), export.parse_norm_stats(None, cfg.model.proprio_dim)
    pol = export.LoadedPolicy(cfg, params, norm, export.make_manifest(cfg, dataset), {"step": 0}, source=tmp_path / "run")
    res = evaluation.evaluate(pol, tasks=["hand-insert"], episodes=2, max_steps=2, execute_steps=1, workers=0,
                              out_dir=tmp_path / "out", progress=False, print_table=False, seed_set="train")
    assert [e["seed"] for e in res["episodes"]] == demo[1:]
    assert res["protocol"]["seed_set"] == "train" and not res["protocol"]["paper_protocol"]
    assert "fit check" in (tmp_path / "out" / "results.md").read_text()
    with pytest.raises(export.ExportError, match="2 demonstrations of hand-insert, fewer than episodes=3"):
        evaluation.evaluate(pol, tasks=["hand-insert"], episodes=3, workers=0, out_dir=tmp_path / "o3",
                            progress=False, print_table=False, seed_set="train")
    bare = export.LoadedPolicy(cfg, params, norm, export.make_manifest(cfg, None), {"step": 0}, source=tmp_path / "bare")
    with pytest.raises(export.ExportError, match="seed_set must be one of"):
        evaluation.evaluate(pol, tasks=["hand-insert"], episodes=1, workers=0, out_dir=tmp_path / "o5",
                            progress=False, print_table=False, seed_set="test")
    with pytest.raises(export.ExportError, match="dataset.manifest.episodes"):
        evaluation.evaluate(bare, tasks=["hand-insert"], episodes=1, workers=0, out_dir=tmp_path / "o4",
                            progress=False, print_table=False, seed_set="train")
