"""bench/fusion_bandwidth.py: kernel times from a trace joined with the bytes of the compiled HLO
(the probe tower of tests/test_hlo_traffic.py, compiled for an H100 with no GPU present)."""

import pathlib

import pytest

from bench import fusion_bandwidth as fb

HLO = (pathlib.Path(__file__).parent / "data" / "probe_scanned_h100.hlo.txt").read_text()
SLICE = 256 * 256 * 2  # one layer's bf16 [256, 256] weight


def test_kernel_rows_join_each_kernels_time_with_its_instructions_bytes_per_step():
    # two steps: the GEMM kernel 4 calls a step (one per layer) of 2 us, a loop fusion 4 calls
    # a step of 1 us, a kernel no instruction names (a library's), left out
    events = [(0.0, 2000.0, "gemm_fusion_dot", "")] * 8 + [(0.0, 1000.0, "loop_add_fusion", "")] * 8
    events += [(0.0, 5000.0, "nvjet_sm90_tst_128x128", "")]
    rows = {r["kernel"]: r for r in fb.kernel_rows(events, HLO, steps=2)}
    assert set(rows) == {"gemm_fusion_dot", "loop_add_fusion"}
    gemm = rows["gemm_fusion_dot"]
    assert gemm["class"] == "matmul" and gemm["calls"] == 4 and gemm["ms"] == pytest.approx(0.008)
    assert gemm["bytes"] == 4 * (135168 + 4096)  # each call: the activation and one layer's slice in, out
    assert rows["loop_add_fusion"]["bytes"] == 4 * (4 + 4)


def test_the_table_counts_only_the_bandwidth_bound_kernels_and_their_time_over_the_rate():
    # a step: 4 GEMM calls (left out) and 4 async memcpys of 1 ms, each moving 262148 bytes
    events = [(0.0, 1e6, "gemm_fusion_dot", "")] * 4 + [(0.0, 1e6, "fusion-start", "")] * 4
    rows = fb.kernel_rows(events, HLO, steps=1)
    at_rate = fb.format_rows(rows, bandwidth=262148 / 1e-3, top=5)  # those bytes in 1 ms
    head = at_rate.splitlines()[0]
    assert head.startswith("kernels outside matmuls, attention and convolutions: 1 names, 4.00 ms a step")
    assert head.endswith(": 0.00 ms")
    assert "`gemm_fusion_dot`" not in at_rate and "| `fusion-start` | async memcpy |" in at_rate
    twice = fb.format_rows(rows, bandwidth=262148 / 0.5e-3, top=5)  # at twice the rate, 2 ms over
    assert twice.splitlines()[0].endswith(": 2.00 ms")
    assert "| 4 | 4.000 | 0.001 | 0.00 | 2.000 |" in twice


def test_refusals_name_what_is_missing(tmp_path, capsys):
    with pytest.raises(SystemExit):
        fb.main([str(tmp_path), "--bandwidth", "3e12"])
    assert "compiled.hlo.txt.gz" in capsys.readouterr().err
    (tmp_path / "compiled.hlo.txt.gz").write_bytes(b"")
    with pytest.raises(SystemExit):
        fb.main([str(tmp_path), "--bandwidth", "3e12"])
    assert "xplane.pb" in capsys.readouterr().err


def test_kernels_are_grouped_by_what_their_op_names_say_they_do():
    assert fb.op_group("jit(step_fn)/transpose(jvp(MotionWeave.encode))/vlm/vision/eval_jaxpr/layers/"
                       "layers/mlp/fc1/reduce_sum") == "mlp/fc1/reduce_sum"
    assert fb.op_group("jit(step_fn)/vlm/decoder/layers_3/mlp/mul") == "decoder/mlp/mul"  # per-layer names
    assert fb.op_group("jit(step_fn)/convert_element_type") == "convert_element_type"
    assert fb.op_group("") == "(no op_name)"
    events = [(0.0, 1e6, "fusion-start", "")] * 4 + [(0.0, 1e6, "fusion-start_1", "")] * 4
    rows = fb.kernel_rows(events, HLO, steps=1)
    text = fb.format_rows(rows, bandwidth=262148 / 1e-3, top=5)
    # the probe's two async memcpys are one group: 8 calls, 8 ms, none of it over the rate
    group_rows = text.split("groups (the op_name's last scopes)")[1].split("\n\n")[0].splitlines()[3:]
    assert len(group_rows) == 1 and "| 8 | 8.000 |" in group_rows[0] and group_rows[0].endswith("| 0.000 |")


def test_kernels_under_the_small_size_are_counted_apart_as_launch_bound():
    # a step: the probe's loop_add_fusion (8 bytes a call) 3 calls of 2 us, its async memcpy
    # (262148 bytes a call) 1 call of 1 ms
    events = [(0.0, 2000.0, "loop_add_fusion", "")] * 6 + [(0.0, 1e6, "fusion-start", "")] * 2
    rows = fb.kernel_rows(events, HLO, steps=2)
    text = fb.format_rows(rows, bandwidth=1e12, top=5, small_bytes=1000)
    small = text.split("kernels under 0.001 MB a call: ")[1].splitlines()
    assert small[0] == "3 calls a step, 0.006 ms (2.00 us a call); top 5 groups by time"
    assert len(small) == 3 + 1 and small[3].endswith("| 3 | 0.006 |")  # one group, the add's
    # at the default 1 MB both are small
    assert "kernels under 1 MB a call: 4 calls a step, 1.006 ms" in fb.format_rows(rows, 1e12, 5)
