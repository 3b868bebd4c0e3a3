"""bench/epilogue_bound.py: the bytes MLP epilogue fusions would save, and the gap they face."""

import pytest

from bench import epilogue_bound as eb
from mw_jax.config import load_config


@pytest.fixture(scope="module")
def full():
    return load_config("full", ["model.vision.attention_impl=cudnn"])


def test_each_mlp_saves_one_forward_read_per_input_and_a_gradient_round_trip(full):
    rows = {r["name"]: r for r in eb.bound(full, 16, 1e12)}
    v = rows["vision"]
    # 1025 tokens padded to 1026 under cuDNN, as the tower runs them; fc1 4096 wide, 24 layers
    assert (v["rows"], v["width"], v["layers"]) == (16 * 1026, 4096, 24)
    mf = 24 * 16 * 1026 * 4096 * 2
    assert (v["forward"], v["backward"]) == (mf, 2 * mf)  # GELU reads fc1's output; fc2's dX round trip
    d = rows["decoder"]
    mf = 28 * 16 * 300 * 8960 * 2
    assert (d["forward"], d["backward"]) == (2 * mf, 2 * mf)  # the gated MLP reads gate AND up
    assert rows["vision"]["ms"] == pytest.approx(1e3 * 3 * 24 * 16 * 1026 * 4096 * 2 / 1e12)


def test_the_vision_rows_are_padded_only_under_cudnn_attention():
    xla = load_config("full", ["model.vision.attention_impl=xla"])
    assert eb.step_vision_tokens(xla) == 1025
    assert eb.step_vision_tokens(load_config("full", ["model.vision.attention_impl=cudnn"])) == 1026


def test_the_gap_is_measured_from_the_step_that_runs_one_and_a_half_times_the_peer():
    g = eb.gap_to_target(183.34, 260.14)
    assert g["target_ms"] == pytest.approx(260.14 / 1.5)
    assert g["gap_ms"] == pytest.approx(183.34 - 260.14 / 1.5)
    assert g["ratio"] == pytest.approx(260.14 / 183.34)


def test_the_table_ends_with_the_total_and_the_gap(capsys):
    assert eb.main(["--step-ms", "183.34", "--peer-ms", "260.14"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    total = out[-2]
    assert total.startswith("| all |") and "**6.8" in total  # ~6.8 ms at run 43's 2.84 TB/s
    assert "9.91 ms away" in out[-1] and "covers 69%" in out[-1]
    with pytest.raises(SystemExit):
        eb.main(["--step-ms", "183.34"])  # the peer's step is needed for a gap
