"""bench/gpu_aot.py: what XLA's GPU compiler makes of a program, counted from its compiled text.

The fixtures in tests/data are XLA's own output: the probe tower (``gpu_aot.compile_probe``)
compiled for an H100 by jax 0.11.2's CUDA plugin with no GPU present, written by
``python bench/gpu_aot.py probe --dump-dir tests/data`` (tests/data/README.md). The live test
recompiles the probe where the plugin is installed (not in CI) and checks the same counts.
"""

import importlib.util
import pathlib

import pytest

from bench import gpu_aot

DATA = pathlib.Path(__file__).parent / "data"
SLICE_BYTES = 256 * 256 * 2  # one bf16 [256, 256] layer weight


def _probe_text(variant: str) -> str:
    return (DATA / f"probe_{variant}_h100.hlo.txt").read_text()


def _check_scanned(c: dict) -> None:
    assert [(lp["trips"], lp["runs"]) for lp in c["loops"]] == [(4, 1)]
    body = c["loops"][0]["body"]
    assert c["multipliers"][body] == 4
    # two weights a layer, each sliced by an async dynamic-slice fusion (a MemcpyD2D) per iteration
    assert [(s["computation"], s["fused"], s["bytes"], s["runs"]) for s in c["async"]] == [
        (body, "dynamic-slice", SLICE_BYTES, 4)] * 2
    assert c["launches"]["async fusion"] == 8
    assert c["launches"]["fusion __triton_nested_gemm_fusion"] == 8  # the 8 matmuls, 2 a layer


def _check_unrolled(c: dict) -> None:
    assert c["loops"] == [] and c["async"] == [] and c["copies"] == []
    assert dict(c["launches"]) == {"fusion __triton_nested_gemm_fusion": 8}  # static slices read in place


def test_scanned_probe_slices_its_weights_by_memcpy_per_layer():
    _check_scanned(gpu_aot.census(_probe_text("scanned")))


def test_unrolled_probe_reads_its_weights_in_place():
    _check_unrolled(gpu_aot.census(_probe_text("unrolled")))


def test_report_names_the_memcpys_and_their_bytes():
    out = gpu_aot.format_census(gpu_aot.census(_probe_text("scanned")), top=3)
    assert "async fusions per call (each a MemcpyD2D where it fuses only a slice): 8, 1.0 MB written" in out
    assert "| dynamic-slice | 8 | 1.0 |" in out


NESTED = "\n".join([
    "%inner_body (a: (s32[], bf16[1,8])) -> (s32[], bf16[1,8]) {",
    "  %w = ((bf16[12,64]{1,0}, s32[]), bf16[1,64]{1,0}, u32[]) fusion-start(%p, %i), kind=kLoop, calls=%ds",
    "  %k = bf16[1,8]{1,0} fusion(%x), kind=kLoop, calls=%f1",
    "}",
    "%ds (p0: bf16[12,64], p1: s32[]) -> bf16[1,64] {",
    "  %p0 = bf16[12,64]{1,0} parameter(0)",
    "  ROOT %d = bf16[1,64]{1,0} dynamic-slice(%p0, %p1, %c), dynamic_slice_sizes={1,64}",
    "}",
    "%outer_body (a: (s32[], bf16[1,8])) -> (s32[], bf16[1,8]) {",
    '  %in = (s32[], bf16[1,8]) while(%t), condition=%c2, body=%inner_body, backend_config={"known_trip_count":{"n":"12"}}',
    "  %u = ((bf16[10,4,8]{2,1,0}, bf16[1,4,8]{2,1,0}, s32[]), bf16[10,4,8]{2,1,0}, u32[]) fusion-start(%s, %v, %i), "
    "kind=kLoop, calls=%dus",
    "}",
    "%dus (p0: bf16[10,4,8], p1: bf16[1,4,8], p2: s32[]) -> bf16[10,4,8] {",
    "  %p0 = bf16[10,4,8]{2,1,0} parameter(0)",
    "  %p1 = bf16[1,4,8]{2,1,0} parameter(1)",
    "  ROOT %r = bf16[10,4,8]{2,1,0} dynamic-update-slice(%p0, %p1, %p2, %z, %z)",
    "}",
    "ENTRY %main.1 (x: bf16[1,8]) -> bf16[1,8] {",
    '  %out = (s32[], bf16[1,8]) while(%t0), condition=%c1, body=%outer_body, backend_config={"known_trip_count":{"n":"10"}}',
    "  %c = bf16[1,8]{1,0} copy(%x)",
    "}",
])


def test_nested_loops_multiply_and_an_in_place_update_writes_only_its_slice():
    c = gpu_aot.census(NESTED)
    assert c["multipliers"] == {"main.1": 1, "outer_body": 10, "inner_body": 120}
    by_name = {s["name"]: s for s in c["async"]}
    assert (by_name["w"]["runs"], by_name["w"]["bytes"]) == (120, 64 * 2)
    assert (by_name["u"]["runs"], by_name["u"]["bytes"], by_name["u"]["fused"]) == (10, 4 * 8 * 2,
                                                                                    "dynamic-update-slice")
    assert c["launches"]["fusion kLoop"] == 120 and c["launches"]["copy"] == 1


def test_target_config_text_and_an_unknown_target():
    text = gpu_aot.target_config("h200")
    assert "memory_bandwidth: 4800000000000" in text and 'name: "NVIDIA H200"' in text
    assert "cuda_compute_capability { major: 9 minor: 0 }" in text
    with pytest.raises(ValueError, match=r"--target 'a100'.*\['h100', 'h200'\]"):
        gpu_aot.target_config("a100")


def _has_cuda_plugin() -> bool:
    try:
        return any(importlib.util.find_spec(f"jax_plugins.{m}") for m in ("xla_cuda13", "xla_cuda12"))
    except ModuleNotFoundError:  # no jax_plugins package at all
        return False


@pytest.mark.skipif(not _has_cuda_plugin(), reason="jax's CUDA plugin is not installed (pip install 'jax[cuda13]')")
def test_live_deviceless_compile_of_the_probe_matches_the_fixtures():
    devices = gpu_aot.gpu_devices("h100")
    _check_scanned(gpu_aot.census(gpu_aot.compile_probe(devices, unrolled=False).as_text()))
    _check_unrolled(gpu_aot.census(gpu_aot.compile_probe(devices, unrolled=True).as_text()))


_CONCAT_HLO = """HloModule m

%fused_update (p0: f32[9,4], p1: bf16[4], p2: bf16[4], p3: bf16[4], p4: bf16[4], p5: bf16[4], p6: bf16[4], p7: bf16[4], p8: bf16[4], p9: bf16[4]) -> (f32[9], f32[9,4]) {
  %p0 = f32[9,4]{1,0} parameter(0)
  %p1 = bf16[4]{0} parameter(1)
  %b1 = bf16[1,4]{1,0} bitcast(%p1)
  %concatenate.1 = bf16[9,4]{1,0} concatenate(%b1, %b1, %b1, %b1, %b1, %b1, %b1, %b1, %b1), dimensions={0}
  %convert.1 = f32[9,4]{1,0} convert(%concatenate.1)
  %add.1 = f32[9,4]{1,0} add(%p0, %convert.1)
  %c = f32[] constant(0)
  %reduce.1 = f32[9]{0} reduce(%add.1, %c), dimensions={1}, to_apply=%sum
  ROOT %tuple.1 = (f32[9]{0}, f32[9,4]{1,0}) tuple(%reduce.1, %add.1)
}

%fused_small (q0: bf16[4], q1: bf16[4]) -> bf16[2,4] {
  %q0 = bf16[4]{0} parameter(0)
  %q1 = bf16[4]{0} parameter(1)
  %e0 = bf16[1,4]{1,0} bitcast(%q0)
  %e1 = bf16[1,4]{1,0} bitcast(%q1)
  ROOT %concatenate.2 = bf16[2,4]{1,0} concatenate(%e0, %e1), dimensions={0}
}

ENTRY %main (a: f32[9,4], g: bf16[4]) -> (f32[9], f32[9,4]) {
  %a = f32[9,4]{1,0} parameter(0)
  %g = bf16[4]{0} parameter(1)
  %small = bf16[2,4]{1,0} fusion(%g, %g), kind=kLoop, calls=%fused_small
  ROOT %update = (f32[9]{0}, f32[9,4]{1,0}) fusion(%a, %g, %g, %g, %g, %g, %g, %g, %g, %g), kind=kInput, calls=%fused_update
}
"""


def test_census_lists_fusions_that_read_a_stack_piecewise():
    """The unrolled step's symptom (docs/PERFORMANCE.md, run 35): an AdamW-and-norm fusion that
    concatenates a stack's per-layer gradients inside. A 9-operand concatenate with a reduce is
    listed; a 2-operand one is not."""
    c = gpu_aot.census(_CONCAT_HLO)
    assert c["concats"] == [{"name": "update", "kind": "kInput", "operands": 9, "reduces": True, "runs": 1}]
    assert "| kInput | 9 | yes | 1 |" in gpu_aot.format_census(c, 3)
