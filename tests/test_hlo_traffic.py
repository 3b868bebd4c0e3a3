"""bench/hlo_traffic.py: the HBM bytes each kernel of a compiled GPU program reads and writes.

The fixtures are the probe tower compiled for an H100 by XLA with no GPU present (see
tests/test_gpu_aot.py and tests/data/README.md): 4 layers of two bf16 [256, 256] matmuls on an
[8, 256] activation, scanned and unrolled.
"""

import pathlib

import pytest

from bench import hlo_traffic

DATA = pathlib.Path(__file__).parent / "data"
SLICE = 256 * 256 * 2  # one layer's bf16 [256, 256] weight
ACT = 8 * 256 * 2  # the bf16 [8, 256] activation


def _rows(variant):
    return hlo_traffic.traffic((DATA / f"probe_{variant}_h100.hlo.txt").read_text())


def test_unrolled_matmuls_read_one_layers_slice_of_the_stack_in_place():
    rows = _rows("unrolled")
    assert [r["class"] for r in rows] == ["matmul"] * 8
    # each GEMM fusion takes the whole bf16[4,256,256] stack as its operand and slices one layer
    assert {(r["read"], r["written"], r["runs"]) for r in rows} == {(ACT + SLICE, ACT, 1)}


def test_scanned_tower_copies_each_slice_out_once_per_layer():
    rows = _rows("scanned")
    memcpys = [r for r in rows if r["class"] == "async memcpy"]
    assert [(r["runs"], r["read"], r["written"]) for r in memcpys] == [(4, SLICE + 4, SLICE)] * 2  # + the s32 index
    matmuls = [r for r in rows if r["class"] == "matmul"]
    # the loop body's two GEMMs, 4 runs each, read the memcpy's slice: the same bytes as unrolled
    assert sum(r["runs"] for r in matmuls) == 8
    assert {(r["read"], r["written"]) for r in matmuls} == {(ACT + SLICE, ACT)}
    extra = sum(r["runs"] * (r["read"] + r["written"]) for r in rows) - sum(
        r["runs"] * (r["read"] + r["written"]) for r in _rows("unrolled"))
    assert extra >= 8 * 2 * SLICE  # the memcpys' read and write of every slice


FUSED = """
%fused (p0: f32[24,64], p1: f32[1,64], p2: s32[], p3: f32[24,64], p4: f32[8], p5: f32[1000,64], p6: s32[3,1], p7: f32[28,16], p8: f32[28,16]) -> (f32[24,64], f32[1,64]) {
  %p0 = f32[24,64]{1,0} parameter(0)
  %p1 = f32[1,64]{1,0} parameter(1)
  %p2 = s32[] parameter(2)
  %z = s32[] constant(0)
  %dus = f32[24,64]{1,0} dynamic-update-slice(%p0, %p1, %p2, %z)
  %p3 = f32[24,64]{1,0} parameter(3)
  %s = f32[2,64]{1,0} slice(%p3), slice={[0:2], [0:64]}
  %p4 = f32[8]{0} parameter(4)
  %n = f32[8]{0} negate(%p4)
  %p5 = f32[1000,64]{1,0} parameter(5)
  %p6 = s32[3,1]{1,0} parameter(6)
  %g = f32[3,64]{1,0} gather(%p5, %p6), offset_dims={1}, collapsed_slice_dims={0}, start_index_map={0}, index_vector_dim=1, slice_sizes={1,64}
  %p7 = f32[28,16]{1,0} parameter(7)
  %c7 = bf16[28,16]{1,0} convert(%p7)
  %s7 = bf16[1,16]{1,0} slice(%c7), slice={[3:4], [0:16]}
  %b7 = bf16[16]{0} bitcast(%s7)
  %p8 = f32[28,16]{1,0} parameter(8)
  %c8 = bf16[28,16]{1,0} convert(%p8)
  %s8 = bf16[1,16]{1,0} slice(%c8), slice={[3:4], [0:16]}
  %n8 = bf16[28,16]{1,0} negate(%c8)
  ROOT %t = (f32[24,64]{1,0}, f32[2,64]{1,0}) tuple(%dus, %s)
}
"""


def test_parameter_reads_count_slices_and_gathers_and_skip_an_in_place_update_buffer():
    comps, _ = hlo_traffic.parse_computations(FUSED + "ENTRY %e () -> f32[] {\n  %c = f32[] constant(0)\n}\n")
    reads = hlo_traffic._parameter_reads(comps["fused"])
    # p7: a layer's weights cast, then sliced from the stack: its 16 float32 elements, not the stack;
    # p8: the same cast also read whole (negated): all of it
    assert reads == {0: 0, 1: None, 2: 0, 3: 2 * 64 * 4, 4: None, 5: 3 * 64 * 4, 6: None, 7: 16 * 4, 8: None}


def test_operand_names_stop_at_the_operand_list():
    args = "%a, %b.1, /*index=2*/%c), kind=kLoop, calls=%fused_computation.3, metadata={op_name=\"x\"}"
    assert hlo_traffic.operand_names(args) == ["a", "b.1", "c"]
    assert hlo_traffic.operand_names("%t), index=0") == ["t"]


@pytest.mark.parametrize("op_name, expected", [
    ("jit(step_fn)/jvp(MotionWeave.encode)/vlm/vlm._prompt_embeds/vlm.image_features/vision/while/body/mlp/mul",
     ("vision", "forward")),
    ("jit(step_fn)/transpose(jvp(MotionWeave.encode))/vlm/decoder/while/body/mlp/jit(silu)/add_any",
     ("decoder", "backward")),
    ("jit(step_fn)/transpose(jvp(MotionWeave.velocity))/dit/dit.denoise/while/body/attn", ("dit", "backward")),
    ("jit(step_fn)/reduce_sum", ("other", "-")),
])
def test_component_and_pass_from_op_name(op_name, expected):
    assert hlo_traffic.component(op_name) == expected


def test_report_and_its_refusal(capsys, tmp_path):
    assert hlo_traffic.main([str(DATA / "probe_scanned_h100.hlo.txt"), "--bandwidth", "1e12"]) == 0
    out = capsys.readouterr().out
    assert "HBM traffic per call:" in out and "| async memcpy | 8 |" in out
    # the probe has no model component: every launch is "other", and the per-component table,
    # which counts every class, has them all
    total = int(out.split(" launches")[0].rsplit(" in ", 1)[1])
    assert f"| other | - | {total} |" in out
    missing = tmp_path / "nothing.hlo.txt"
    with pytest.raises(SystemExit):
        hlo_traffic.main([str(missing)])
    assert str(missing) in capsys.readouterr().err
