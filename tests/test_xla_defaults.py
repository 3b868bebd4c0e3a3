"""bench/xla_defaults.py against flags whose defaults are long settled in XLA."""

from bench import xla_defaults


def test_reads_a_true_and_a_false_default_and_names_an_unknown_flag():
    assert xla_defaults.bool_default("xla_gpu_enable_triton_gemm") == "true"
    assert xla_defaults.bool_default("xla_gpu_enable_latency_hiding_scheduler") == "false"
    assert xla_defaults.bool_default("xla_gpu_enable_no_such_thing") == "unknown"
