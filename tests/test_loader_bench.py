"""bench/loader.py: the loader's throughput on a dataset datagen wrote (the tests' tiny one)."""

import json

import pytest

from bench import loader as lb
from mw_jax import datagen
from test_datagen import OVERRIDES, tiny_dataset_config  # noqa: E402  (tests/ is on sys.path under pytest)


def test_times_the_loader_and_gives_its_multiple_of_the_steps_consumption(tmp_path, capsys):
    cfg = tiny_dataset_config()
    datagen.generate(cfg, progress=False)  # shared with test_datagen.py and test_dataset.py
    # the same data settings as that dataset, so the bench reuses it rather than generating
    mine = lb.dataset_config("tiny", cfg.data.path, 2, cfg.data.episodes_per_task, cfg.data.episode_length, OVERRIDES)
    assert mine.data.tasks == cfg.data.tasks and mine.data.path == cfg.data.path
    out = tmp_path / "loader.json"
    assert lb.main(["--config", "tiny", "--data", cfg.data.path, "--episodes-per-task",
                    str(cfg.data.episodes_per_task), "--episode-length", str(cfg.data.episode_length),
                    "--batch", "4", "--batches", "3", "--repeats", "2", "--step-ms", "100",
                    "--json", str(out), *OVERRIDES]) == 0
    r = json.loads(out.read_text())
    assert len(r["samples_per_s_all"]) == 2 and r["samples_per_s"] > 0
    assert r["consumption_samples_per_s"] == pytest.approx(40.0)  # 4 samples in 0.1 s
    assert r["multiple_of_consumption"] == pytest.approx(r["samples_per_s"] / 40.0)
    assert r["image_size"] == cfg.data.image_size and r["episodes"] == 4 and r["batch_bytes"] > 0
    text = capsys.readouterr().out
    assert "reused" in text and "| 4 |" in text and "| 100.0 | 40.0 |" in text


def test_refuses_more_tasks_than_the_config_has():
    with pytest.raises(SystemExit, match="--tasks 3: the config 'tiny' has 2 tasks"):
        lb.dataset_config("tiny", "/tmp/x", 3, 1, 12, [])
