"""bench/latency_bound.py: the weights a policy call must read, and the bound from them."""

import math

import pytest

from bench import latency_bound as lb
from bench.flops import inference_flops_per_sample, peak_for
from mw_jax.config import load_config
from mw_jax.param_count import policy_counts


@pytest.fixture(scope="module")
def full():
    cfg = load_config("full")
    return cfg, lb.weight_params(lb.param_shapes(cfg))


def test_weights_split_into_once_per_step_and_embedding_without_loss(full):
    cfg, params = full
    assert sum(params.values()) == sum(policy_counts(cfg).values())
    d, dec = cfg.model.dit, cfg.model.decoder
    W, F = d.width, d.mlp_ratio * d.width
    block = 4 * (W * W + W) + (W * F + F) + (F * W + W)  # q, k, v, out; fc1; fc2
    A = cfg.model.action_dim
    assert params["per_step"] == d.depth * block + (A * W + W) + (W * A + A)  # + action_in, action_out
    assert params["embedding"] == dec.vocab_size * dec.hidden_size


def test_weight_bytes_count_the_prompt_rows_and_each_step_less_the_l2(full):
    cfg, params = full
    L = cfg.model.num_visual_tokens + cfg.data.max_text_tokens + 8
    emb = L * cfg.model.decoder.hidden_size * 2
    base = (params["once"] + params["per_step"]) * 2 + emb
    assert lb.weight_bytes(params, cfg, 1, 1, 2, 0) == base
    step = params["per_step"] * 2
    assert lb.weight_bytes(params, cfg, 1, 10, 2, 0) == base + 9 * step
    assert lb.weight_bytes(params, cfg, 1, 10, 2, 2 ** 20) == base + 9 * (step - 2 ** 20)
    assert lb.weight_bytes(params, cfg, 1, 10, 2, 10 * step) == base  # the step fits in L2
    assert lb.weight_bytes(params, cfg, 2, 1, 2, 0) == base + emb  # two prompts' rows


def test_bound_is_the_slower_of_compute_and_memory_and_batch_moves_it_to_compute(full):
    cfg, params = full
    rows = lb.rows_for(cfg, [1, 25], 10, lb.CARDS["h100"], params=params)
    peak_tflops, peak_tbps = peak_for(lb.CARDS["h100"]["device"])
    for r in rows:
        assert r["flops"] == r["batch"] * inference_flops_per_sample(cfg, 10)
        v = r["vendor"]
        assert v["compute_ms"] == pytest.approx(r["flops"] / peak_tflops / 1e9)
        assert v["memory_ms"] == pytest.approx(r["weight_bytes"] / peak_tbps / 1e9)
        assert v["bound_ms"] == max(v["compute_ms"], v["memory_ms"])
        assert r["measured"]["bound_ms"] > v["bound_ms"]  # measured ceilings are below the peaks
    one, many = rows
    assert many["vendor"]["compute_ms"] == pytest.approx(25 * one["vendor"]["compute_ms"])
    assert many["vendor"]["memory_ms"] < 1.01 * one["vendor"]["memory_ms"]  # weights, read once
    assert many["vendor"]["bound_ms"] == many["vendor"]["compute_ms"]


def test_an_unmeasured_copy_rate_falls_back_to_the_vendor_bandwidth(full):
    cfg, params = full
    (r,) = lb.rows_for(cfg, [1], 10, lb.CARDS["h200"], params=params)
    assert lb.CARDS["h200"]["copy_tbps"] is None
    assert r["measured"]["memory_ms"] == pytest.approx(r["vendor"]["memory_ms"])


def test_cli_prints_the_bound_beside_a_measured_latency(capsys):
    rows = lb.main(["--config", "tiny", "--batch", "1,4", "--measured", "run x@4=2.5"])
    out = capsys.readouterr().out
    assert [r["batch"] for r in rows] == [1, 4]
    ratio = 2.5 / rows[1]["vendor"]["bound_ms"]
    assert f"| run x | 4 | 2.50 | {ratio:.2f} |" in out
    assert math.isfinite(ratio)


@pytest.mark.parametrize("bad", ["no-batch=3", "x@one=3", "x@1=fast"])
def test_a_malformed_measured_item_is_refused_by_name(bad):
    with pytest.raises(SystemExit, match=bad):
        lb.parse_measured([bad])


def test_a_measured_batch_missing_from_the_table_is_refused():
    with pytest.raises(SystemExit, match="batch 25 is not in --batch"):
        lb.main(["--config", "tiny", "--batch", "1", "--measured", "x@25=3"])


def test_vendor_peaks_match_the_most_specific_name():
    assert peak_for("NVIDIA GH200 480GB") == (989.4, 4.0)
    assert peak_for("NVIDIA H200") == (989.4, 4.8)
    assert peak_for("NVIDIA H100 80GB HBM3") == (989.4, 3.35)


def test_policy_latency_prints_the_vendor_bound_of_a_known_card_and_none_on_cpu(capsys):
    from bench import policy_latency

    cfg = load_config("tiny")
    weights = lb.weight_params(lb.param_shapes(cfg))
    h100 = lb.CARDS["h100"]["device"]
    (row,) = lb.rows_for(cfg, [3], 10, lb.CARDS["h100"], param_bytes=4, params=weights)
    assert policy_latency.vendor_bound_ms(cfg, weights, 3, 10, "float32", h100) == row["vendor"]["bound_ms"]
    assert policy_latency.vendor_bound_ms(cfg, weights, 3, 10, "float32", "cpu") is None
    rep = policy_latency.main(["--config", "tiny", "--batch", "1", "--iters", "2", "--warmup", "1"])
    assert rep["rows"][0]["vendor_bound_ms"] is None  # this CPU's peaks are unknown
    assert "| vendor bound ms | x bound |" in capsys.readouterr().out
