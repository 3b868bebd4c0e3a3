"""scripts/ablation.sh end to end at toy size: data -> concurrent training -> evaluation at
one common step, then PHASES=eval skips what is done and RESUME=1 continues training
(~2 min on 2 cores)."""

import json
import os
import pathlib
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parent.parent
VARIANTS = ("baseline", "aimg_hrc")


def _run(tmp_path, *extra_env, phases=None, steps=6):
    env = dict(os.environ, ROOT=str(tmp_path / "runs"), CONFIG="configs/tiny.py", VARIANTS=" ".join(VARIANTS),
               EVAL_EPISODES="1", PYTHON=sys.executable, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "").replace("--xla_force_host_platform_device_count=8", "")  # one device, as on a GPU host
    env["XLA_FLAGS"] += " --xla_backend_optimization_level=0"  # compile-bound toy runs: LLVM at level 0
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env["TMPDIR"] = str(tmp_path)
    env.update(dict(extra_env))
    if phases:
        env["PHASES"] = phases
    overrides = [f"data.path={tmp_path / 'data'}", "data.episodes_per_task=1", "data.episode_length=8",
                 "data.workers=1", "train.save_every=3", "train.log_every=3",
                 "eval.max_steps=4"]
    return subprocess.run(["bash", "scripts/ablation.sh", str(steps), *overrides], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_ablation_script_trains_and_evaluates_every_variant_at_one_step(tmp_path):
    r = _run(tmp_path, ("DEADLINE", "500"))
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "evaluating every variant at step 6" in r.stdout
    for v in VARIANTS:
        res = json.loads((tmp_path / "runs" / v / "eval" / "results.json").read_text())
        assert res["source"]["step"] == 6
        assert res["variant"]["use_hrc"] == (v == "aimg_hrc")
        assert set(res["summary"]["per_task"]) == {"pick-place", "hand-insert"}
        rows = [json.loads(line) for line in (tmp_path / "runs" / v / "metrics.jsonl").read_text().splitlines()]
        assert max(row.get("step", 0) for row in rows) == 6
    # every process shared one persistent XLA cache, so a later call on the machine compiles less
    assert any((tmp_path / "runs" / "xla_cache").iterdir())  # the script's default cache, beside the runs

    # a second lease with PHASES=eval evaluates only what is missing
    (tmp_path / "runs" / "aimg_hrc" / "eval" / "results.json").unlink()
    r = _run(tmp_path, phases="eval")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "baseline: evaluated at step 6 already" in r.stdout
    assert "aimg_hrc: evaluated" not in r.stdout
    assert (tmp_path / "runs" / "aimg_hrc" / "eval" / "results.json").exists()

    # RESUME=1 continues each run from its last checkpoint (a later lease), keeping its log
    r = _run(tmp_path, ("RESUME", "1"), phases="train", steps=9)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    for v in VARIANTS:
        log = (tmp_path / "runs" / f"{v}.train.log").read_text()
        assert "resumed from" in log and log.count("done: step") == 2, log[-2000:]
        rows = [json.loads(line) for line in (tmp_path / "runs" / v / "metrics.jsonl").read_text().splitlines()]
        assert [row["step"] for row in rows if "step" in row] == [3, 6, 9]


def test_ablation_script_refuses_a_deadline_too_short_for_training(tmp_path):
    r = _run(tmp_path, ("DEADLINE", "100"), ("EVAL_RESERVE", "100"), phases="train")
    assert r.returncode == 1 and "left for training" in r.stderr
