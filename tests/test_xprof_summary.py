"""bench/xprof_summary.py on a real jax.profiler trace of a CPU program."""

import jax
import jax.numpy as jnp
import pytest

from bench import xprof_summary as xs


def test_union_of_overlapping_intervals():
    assert xs.union_ns([(0, 10), (5, 15), (20, 30), (21, 22)]) == 25
    assert xs.union_ns([]) == 0


def test_kernel_classes_of_typical_gpu_kernel_names():
    assert xs.kernel_class("nvjet_tst_128x256_64x4_2x1_v_bz_coopA_TNT") == "matmul"
    assert xs.kernel_class("sm90_xmma_gemm_bf16bf16_bf16f32_f32_tn_n") == "matmul"
    assert xs.kernel_class("cudnn_generated_fort_native_sdpa_sm90_flash_fprop") == "attention"
    assert xs.kernel_class("loop_transpose_fusion_3") == "copy/transpose"
    assert xs.kernel_class("input_reduce_fusion_12") == "fusion/other"
    assert xs.kernel_class("some_kernel", hlo_op="cublas-gemm.3") == "matmul"


def test_summary_of_a_trace_maps_kernels_to_named_scopes(tmp_path):
    def f(x, w):
        with jax.named_scope("vision"):
            h = jnp.tanh(x @ w)
        with jax.named_scope("dit"):
            return jnp.sin(h @ w.T).sum()

    x = jnp.ones((256, 256))
    w = jnp.ones((256, 256)) * 0.01
    step = jax.jit(jax.grad(f, argnums=1))  # differentiated, like the loss of a train step
    compiled = step.lower(x, w).compile()
    compiled(x, w).block_until_ready()
    with jax.profiler.trace(str(tmp_path)):
        for _ in range(3):
            compiled(x, w).block_until_ready()
    s = xs.summarize(xs.newest_xspace(str(tmp_path)), compiled.as_text(), steps=3)
    assert s["kernels"] >= 1 and 0 < s["busy_ms"] <= s["window_ms"] + 1e-9
    assert s["kernel_sum_ms"] == pytest.approx(sum(s["by_class_ms"].values()))
    assert {"vision", "dit"} <= set(s["by_component_ms"]), s["by_component_ms"]
    assert "| class |" in xs.format_summary(s)


def test_trace_calls_summarises_keeps_the_hlo_and_reports_failure_without_raising(tmp_path, capsys):
    f = jax.jit(lambda x: jnp.tanh(x @ x))
    x = jnp.ones((128, 128))
    f(x).block_until_ready()
    s = xs.trace_calls(lambda: f(x), 2, f.lower(x).compile().as_text(), str(tmp_path), train=False)
    assert "error" not in s and s["steps"] == 2 and s["kernels"] >= 1 and s["xspace"].startswith(str(tmp_path))

    # a kept trace holds the compiled text, so main re-summarises it later with the split
    assert (tmp_path / xs.HLO_FILE).exists()
    assert xs.read_hlo(str(tmp_path / xs.HLO_FILE)) == f.lower(x).compile().as_text()
    assert xs.main([str(tmp_path), "--steps", "2", "--inference"]) == 0
    assert "mapped to an op_name" in capsys.readouterr().out

    def broken():
        raise RuntimeError("no CUPTI")

    assert xs.trace_calls(broken, 1, None) == {"error": "RuntimeError: no CUPTI"}


def test_a_directory_without_a_trace_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match=str(tmp_path)):
        xs.newest_xspace(str(tmp_path))


def test_component_of_op_names():
    assert xs.component_of("jit(step_fn)/reduce_sum") == "optimizer"  # outside the loss: AdamW/clip
    assert xs.component_of("jit(step_fn)/jvp(MotionWeave.encode)/vlm/vision/layers/attention/dot_general") == "vision"
    assert xs.component_of("jit(step_fn)/transpose(jvp(MotionWeave))/dit/block_0/mul") == "dit"
    assert xs.component_of("jit(step_fn)/jvp(MotionWeave.encode)/proprio/fc1/dot_general") == "proprio"
    assert xs.component_of(None) == "unmapped"
    # an inference program has no jvp anywhere: its ops are the model's, not the optimizer's
    assert xs.component_of("jit(sample_actions)/while/body/dit/block_3/dot_general", train=False) == "dit"
    assert xs.component_of("jit(sample_actions)/vlm/vision/layers/mul", train=False) == "vision"
    assert xs.component_of("jit(sample_actions)/while/body/add", train=False) == "other"


def test_gpu_style_kernels_map_by_name_and_by_enclosing_xla_op():
    """On the H100 (2026-12-15) the Stream kernels carried no hlo_op: 99.8% of the time came out
    "unmapped". Fusion kernels are named after their instruction ("fusion.1000" -> "fusion_1000"),
    and library GEMMs ("nvjet_...") sit inside an "XLA Ops" event naming their custom-call."""
    hlo = "\n".join([
        '  %fusion.1000 = f32[8]{0} fusion(%p), kind=kLoop, calls=%fc, '
        'metadata={op_name="jit(step_fn)/jvp(MotionWeave.encode)/vlm/vision/layers/mul"}',
        '  %custom-call.7 = bf16[8,8]{1,0} custom-call(%a, %b), custom_call_target="__cublas$gemm", '
        'metadata={op_name="jit(step_fn)/transpose(jvp(MotionWeave))/dit/block_0/dot_general"}',
        '  ROOT %add.3 = f32[8]{0} add(%x, %y), metadata={op_name="jit(step_fn)/add"}',
    ])
    kernels = [(0.0, 4e6, "fusion_1000", ""),                     # by its own (sanitised) name
               (5e6, 2e6, "nvjet_sm90_tst_128x160_NNT", ""),       # by the enclosing XLA op
               (8e6, 1e6, "add_3", "add.3"),                       # by hlo_op: outside the loss
               (9.5e6, 1e6, "mystery_kernel", "")]                 # nothing names it
    ops = [(0.0, 4e6, "fusion.1000"), (4.9e6, 2.2e6, "%custom-call.7 = bf16[8,8] custom-call()")]
    s = xs.summarize_events(kernels, True, ops, hlo, steps=1)
    assert s["by_component_ms"] == pytest.approx({"vision": 4.0, "dit": 2.0, "optimizer": 1.0, "unmapped": 1.0})
    assert s["mapped_frac"] == pytest.approx(7 / 8)
    assert s["by_class_ms"]["matmul"] == pytest.approx(2.0)
    assert "87.5% of kernel time mapped" in xs.format_summary(s)


def test_an_empty_trace_is_named(tmp_path):
    """A real trace in which nothing ran: the error names the file."""
    with jax.profiler.trace(str(tmp_path)):
        pass
    path = xs.newest_xspace(str(tmp_path))
    with pytest.raises(ValueError, match="no events"):
        xs.summarize(path)
    with pytest.raises(ValueError, match=path.rsplit("/", 1)[-1].replace(".", r"\.")):
        xs.summarize(path)


def test_a_fusion_without_metadata_takes_its_computations_op_name_and_rows_show_it():
    hlo = "\n".join([
        "%fused_computation.9 (param_0: f32[16,1025,4096]) -> bf16[16,1025,4096] {",
        "  %param_0 = f32[16,1025,4096]{2,1,0} parameter(0)",
        '  %m = f32[16,1025,4096]{2,1,0} multiply(%param_0, %param_0), metadata={op_name="jit(step_fn)/x/mul"}',
        '  ROOT %c = bf16[16,1025,4096]{2,1,0} convert(%m), '
        'metadata={op_name="jit(step_fn)/transpose(jvp(MotionWeave))/vlm/vision/layers/mlp/convert_element_type"}',
        "}",
        "",
        "ENTRY %main (p: f32[16,1025,4096]) -> bf16[16,1025,4096] {",
        "  %p = f32[16,1025,4096]{2,1,0} parameter(0)",
        "  ROOT %loop_convert_multiply_fusion = bf16[16,1025,4096]{2,1,0} fusion(%p), kind=kLoop, "
        "calls=%fused_computation.9",
        "}",
    ])
    ins = xs.hlo_instructions(hlo)
    assert ins["loop_convert_multiply_fusion"] == (
        "jit(step_fn)/transpose(jvp(MotionWeave))/vlm/vision/layers/mlp/convert_element_type",
        "bf16[16,1025,4096]{2,1,0}")
    s = xs.summarize_events([(0.0, 2e6, "loop_convert_multiply_fusion", "")], True, (), hlo)
    assert s["by_component_ms"] == {"vision": 2.0}
    row = s["top_kernels"][0]
    assert row["type"].startswith("bf16[16,1025,4096]") and row["op_name"].endswith("convert_element_type")
    table = xs.format_summary(s)
    assert "`bf16[16,1025,4096]{2,1,0}` | `vision/layers/mlp/convert_element_type` |" in table


def test_computation_headers_with_tuple_index_comments_are_read_as_headers():
    """A while body's header carries "/*index=5*/" comments: an "=" that is not an instruction."""
    hlo = "\n".join([
        "%body.3 (t: (s32[], f32[8], /*index=2*/f32[8])) -> (s32[], f32[8], /*index=2*/f32[8]) {",
        '  ROOT %r = f32[8]{0} add(%a, %b), metadata={op_name="jit(step_fn)/jvp(x)/vision/add"}',
        "}",
        "  %w = f32[8]{0} fusion(%p), kind=kLoop, calls=%body.3",
    ])
    assert xs.hlo_instructions(hlo)["w"][0] == "jit(step_fn)/jvp(x)/vision/add"


def test_copies_are_grouped_by_the_hlo_instruction_they_ran_for():
    """Run 19's 1283 MemcpyD2D a call all share one kernel name; the enclosing XLA op tells them apart."""
    hlo = "\n".join([
        "ENTRY %main (p: bf16[28,1536,8960]) -> bf16[1536,8960] {",
        "  %dynamic-slice.4 = bf16[1,1536,8960]{2,1,0} dynamic-slice(%p, %i, %z, %z), "
        'dynamic_slice_sizes={1,1536,8960}, metadata={op_name="jit(policy)/vlm/decoder/while/body/dynamic_slice"}',
        '  %copy.9 = bf16[1536,8960]{1,0} copy(%q), metadata={op_name="jit(policy)/dit/transpose"}',
        "}"])
    kernels = [(0.0, 1e6, "MemcpyD2D", ""), (2e6, 1e6, "MemcpyD2D", ""), (4e6, 3e6, "MemcpyD2D", ""),
               (8e6, 1e6, "fusion_3", "")]
    ops = [(0.0, 1.5e6, "dynamic-slice.4"), (1.9e6, 1.5e6, "dynamic-slice.4"), (3.9e6, 3.5e6, "copy.9")]
    s = xs.summarize_events(kernels, True, ops, hlo, steps=1, train=False)
    assert [(r["instruction"], r["calls"], r["ms"]) for r in s["top_copies"]] == [
        ("copy.9", 1, 3.0), ("dynamic-slice.4", 2, 2.0)]
    assert s["top_copies"][1]["type"].startswith("bf16[1,1536,8960]")
    assert "| `dynamic-slice.4` | 2 | 2.000 | `bf16[1,1536,8960]{2,1,0}` | `decoder/while/body/dynamic_slice` |" \
        in xs.format_summary(s)
