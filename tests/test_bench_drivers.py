"""bench/suite.sh and bench/short.sh as a GPU lease runs them, with every benchmark replaced by a
stub interpreter that records its command line and XLA_FLAGS: which parts run, in what order,
with which flags, and what comes back in $OUT (a device call returns at most 8 files from it).
The summary step, which the suite runs as ``$PYTHON -``, runs in the real interpreter."""

import os
import pathlib
import subprocess
import sys
import tarfile

REPO = pathlib.Path(__file__).resolve().parent.parent


def _stub(tmp_path):
    log = tmp_path / "calls.log"
    stub = tmp_path / "python"
    stub.write_text("#!/usr/bin/env bash\n"
                    f'if [ "$1" = "-" ]; then exec "{sys.executable}" "$@"; fi\n'
                    f'echo "$*	XLA_FLAGS=${{XLA_FLAGS:-}}" >> "{log}"\n'
                    f'echo "TRAIN_STEP_ADAM=${{TRAIN_STEP_ADAM:-}}" >> "{tmp_path / "env.log"}"\n'
                    f'echo "TRAIN_STEP_GRADS_BARRIER=${{TRAIN_STEP_GRADS_BARRIER:-}}" >> "{tmp_path / "barrier.log"}"\n'
                    f'echo "TRAIN_STEP_NORMS=${{TRAIN_STEP_NORMS:-}}" >> "{tmp_path / "norm.log"}"\n'
                    # a train_step.py result for the summary, where a test gives one
                    f'if [ "$1" = bench/train_step.py ] && [ -n "${{STUB_TRAIN_RESULT:-}}" ]; then cat "$STUB_TRAIN_RESULT"; fi\n'
                    # a peer_torch.py report, written where its --json names, where a test gives one
                    'if [ "$1" = bench/peer_torch.py ] && [ -n "${STUB_PEER_RESULT:-}" ]; then\n'
                    '  prev=; for a in "$@"; do [ "$prev" = --json ] && cp "$STUB_PEER_RESULT" "$a"; prev=$a; done\n'
                    'fi\n'
                    # a loader.py result, likewise, and the platform it was given
                    'if [ "$1" = bench/loader.py ]; then echo "JAX_PLATFORMS=${JAX_PLATFORMS:-}" >> "$(dirname "$0")/loader_env.log"\n'
                    '  if [ -n "${STUB_LOADER_RESULT:-}" ]; then\n'
                    '    prev=; for a in "$@"; do [ "$prev" = --json ] && cp "$STUB_LOADER_RESULT" "$a"; prev=$a; done\n'
                    '  fi\n'
                    'fi\n'
                    'echo "stub ran $1"\n')  # into the part's log
    stub.chmod(0o755)
    return stub, log


def _run(script, tmp_path, **env):
    stub, log = _stub(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    full_env = dict(os.environ, PYTHON=str(stub), OUT=str(out), **env)
    r = subprocess.run(["bash", f"bench/{script}"], cwd=REPO, env=full_env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    (tmp_path / "stdout.txt").write_text(r.stdout)
    scripts = [line.split()[0] for line in log.read_text().splitlines()] if log.exists() else []
    return out, scripts


def test_suite_latency_only_call_runs_only_the_latency_parts_and_returns_few_files(tmp_path):
    # the next lease's "latency beside the peer" call (docs/PERFORMANCE.md, "Where it stands")
    out, scripts = _run("suite.sh", tmp_path, SUITE_SKIP="train_step peer_train peer_train_compile masks",
                        SUITE_CUDNN="0", SUITE_COMPILE="0")
    # and no bench/quick_step.py: a skipped train_step must not pull in its fallback (a full-size
    # step of up to 180 s)
    # then the loader, last, in the time left (on the host's CPU)
    assert scripts == ["bench/ceilings.py", "bench/policy_latency.py", "bench/peer_torch.py", "bench/loader.py"]
    returned = sorted(p.name for p in out.iterdir())
    assert returned == ["status.tsv", "suite.tgz", "summary.md"]  # a device call returns 8 at most
    with tarfile.open(out / "suite.tgz") as tar:
        names = {pathlib.PurePath(n).name for n in tar.getnames()}
    assert {"ceilings.log", "jax_latency.log", "peer_latency.log", "status.tsv", "summary.md"} <= names
    status = dict(line.split("\t")[:2] for line in (out / "status.tsv").read_text().splitlines())
    assert status["train_step"] == "skipped" and status["masks"] == "skipped"
    assert status["jax_latency"] == "0"


def test_suite_gives_the_eager_peer_one_back_to_back_window_and_the_compiled_peer_three(tmp_path):
    # the eager peer's two more windows (~22 s on an H100) would come out of the compiled peer's
    # compile budget, which one of run 44's H100s already ran past
    _run("suite.sh", tmp_path, SUITE_SKIP="train_step masks jax_latency peer_latency peer_latency_compile",
         SUITE_CUDNN="0", SUITE_COMPILE="1")
    calls = [line.split("\t")[0].split() for line in (tmp_path / "calls.log").read_text().splitlines()]
    peers = [c for c in calls if c[0] == "bench/peer_torch.py"]
    assert len(peers) == 2 and "--compile" not in peers[0] and "--compile" in peers[1]
    assert peers[0][peers[0].index("--back-to-back-windows") + 1] == "1"
    assert "--back-to-back-windows" not in peers[1]  # the default, 3
    from bench import train_step
    assert train_step.BACK_TO_BACK_WINDOWS == 3


def test_suite_runs_the_loader_last_on_the_cpu_and_puts_its_multiple_of_the_step_in_the_table(tmp_path):
    import json

    result = tmp_path / "result.txt"
    step = {**PARTIAL_STEP, "partial": False, "step_s_pipelined": 0.1801, "dispatch_s": 0.0093}
    result.write_text("BENCH_RESULT " + json.dumps(step) + "\n")
    loader = tmp_path / "loader.json"
    loader.write_text(json.dumps({"samples_per_s": 17800.0, "samples_per_s_all": [17000.0, 17800.0, 18100.0],
                                  "batch": 16, "image_size": 224, "cpus": 16, "generate_s": 41.2}))
    out, scripts = _run("suite.sh", tmp_path, SUITE_SKIP="peer_train peer_train_compile masks jax_latency peer_latency",
                        SUITE_CUDNN="0", SUITE_COMPILE="0", STUB_TRAIN_RESULT=str(result),
                        STUB_LOADER_RESULT=str(loader))
    assert scripts[-1] == "bench/loader.py"
    assert (tmp_path / "loader_env.log").read_text().split() == ["JAX_PLATFORMS=cpu"]  # not the GPU
    row = next(ln for ln in (out / "summary.md").read_text().splitlines() if ln.startswith("| loader |"))
    # the fastest mw_jax row is the back-to-back one: 16 / 0.1801 s = 88.8 samples/s
    assert "| bench/loader.py, 16 CPUs | 16 | uint8 224 px |" in row and "| 17800 |" in row
    assert "median of 17000, 17800, 18100 samples/s; 200x the fastest mw_jax step's 88.8 samples/s" in row
    # skipped, it leaves a status line and no row
    skip = tmp_path / "skip"
    skip.mkdir()
    out, scripts = _run("suite.sh", skip, SUITE_CUDNN="0", SUITE_COMPILE="0",
                        SUITE_SKIP="train_step peer_train peer_train_compile masks jax_latency peer_latency loader")
    assert "bench/loader.py" not in scripts
    status = dict(line.split("\t")[:2] for line in (out / "status.tsv").read_text().splitlines())
    assert status["loader"] == "skipped"


def test_suite_falls_back_to_quick_step_when_the_train_step_measured_nothing(tmp_path):
    # the stub prints no BENCH_RESULT line, as a train_step.py that failed in every child would
    _, scripts = _run("suite.sh", tmp_path, SUITE_SKIP="peer_train peer_train_compile masks jax_latency peer_latency loader",
                      SUITE_CUDNN="0", SUITE_COMPILE="0")
    assert scripts == ["bench/ceilings.py", "bench/train_step.py", "bench/quick_step.py"]


def test_short_runs_its_parts_in_the_order_named(tmp_path):
    out, scripts = _run("short.sh", tmp_path, SHORT_PARTS="options_step latency")
    assert scripts == ["bench/train_step.py", "bench/policy_latency.py"]
    assert sorted(p.name for p in out.iterdir()) == ["short.tgz"]
    with tarfile.open(out / "short.tgz") as tar:
        names = {pathlib.PurePath(n).name for n in tar.getnames()}
    assert {"machine.txt", "train_step_options.log", "latency_cudnn.log"} <= names


def _fake_nvidia_smi(tmp_path, mib):
    """An nvidia-smi on PATH that reports one card of ``mib`` MiB, as the query asks for it."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    smi = bin_dir / "nvidia-smi"
    smi.write_text("#!/usr/bin/env bash\n"
                   f'case "$*" in *nounits*) echo {mib} ;; *) echo "FAKE GPU, 0.0, {mib} MiB" ;; esac\n')
    smi.chmod(0o755)
    return f"{bin_dir}:{os.environ['PATH']}"


def _options_remat(tmp_path, **env):
    _run("short.sh", tmp_path, SHORT_PARTS="options_step", **env)
    (line,) = (tmp_path / "calls.log").read_text().splitlines()
    args = line.split()
    return args[args.index("--remat") + 1]


def test_short_options_step_keeps_activations_only_on_a_card_that_holds_them(tmp_path):
    # 80 GB (an H100): no policy that keeps the ViT's activations, nor remat "none"
    (tmp_path / "h100").mkdir()
    h100 = _options_remat(tmp_path / "h100", PATH=_fake_nvidia_smi(tmp_path / "h100", 81559))
    assert h100.split(",") == ["dots", "dots+decoder=none", "dots_attn", "dots_attn+decoder=none"]
    # 141 GB (an H200): dots first, as the baseline, then no remat and each tower kept alone
    (tmp_path / "h200").mkdir()
    h200 = _options_remat(tmp_path / "h200", PATH=_fake_nvidia_smi(tmp_path / "h200", 143771))
    assert h200.split(",") == ["dots", "none", "dots+decoder=none", "dots+vision=none"]
    # SHORT_OPTIONS_REMAT wins over the card
    (tmp_path / "set").mkdir()
    assert _options_remat(tmp_path / "set", PATH=_fake_nvidia_smi(tmp_path / "set", 143771),
                          SHORT_OPTIONS_REMAT="dots,full") == "dots,full"


def test_short_decoder_cudnn_sets_both_attentions_and_runs_before_its_baseline(tmp_path):
    _, scripts = _run("short.sh", tmp_path, SHORT_PARTS="decoder_cudnn cudnn")
    assert scripts == ["bench/train_step.py", "bench/policy_latency.py", "bench/train_step.py"]
    calls = (tmp_path / "calls.log").read_text().splitlines()
    for line in calls[:2]:
        assert "model.decoder.attention_impl=cudnn" in line.split()
        assert "model.vision.attention_impl=cudnn" in line.split()
    assert "model.decoder.attention_impl=cudnn" not in calls[2]  # the baseline


def test_short_best_parts_time_run_19s_settings_and_keep_the_callers_flags(tmp_path):
    _, scripts = _run("short.sh", tmp_path, SHORT_PARTS="best best_latency", XLA_FLAGS="--xla_keep=1")
    assert scripts == ["bench/train_step.py", "bench/policy_latency.py"]
    calls = [line.split("\t") for line in (tmp_path / "calls.log").read_text().splitlines()]
    for i, (args, flags) in enumerate(calls):
        args, flags = args.split(), flags.removeprefix("XLA_FLAGS=")
        assert {"model.vision.attention_impl=cudnn", "model.decoder.attention_impl=cudnn"} <= set(args)
        assert ("train.mu_dtype=bfloat16" in args) == (i == 0)  # a training setting, not the policy's
        assert ("model.euler_unroll=true" in args) == (i == 1)
        assert flags.split() == ["--xla_keep=1"]  # the caller's flags, and no others


def test_short_best_cast_is_the_best_step_with_the_kernels_cast_once(tmp_path):
    _, scripts = _run("short.sh", tmp_path, SHORT_PARTS="best best_cast")
    assert scripts == ["bench/train_step.py"] * 2
    calls = [line.split("\t")[0].split() for line in (tmp_path / "calls.log").read_text().splitlines()]
    assert ["train.cast_params=bf16_kernels" in args for args in calls] == [False, True]
    assert set(calls[0]) - set(calls[1]) == {"--profile-steps", "2"}  # otherwise the best step's args
    assert set(calls[1]) - set(calls[0]) == {"train.cast_params=bf16_kernels"}


def test_short_best_optax_is_the_best_step_with_optaxs_own_adam(tmp_path):
    _, scripts = _run("short.sh", tmp_path, SHORT_PARTS="best best_optax")
    assert scripts == ["bench/train_step.py"] * 2
    calls = [line.split("\t")[0].split() for line in (tmp_path / "calls.log").read_text().splitlines()]
    assert set(calls[0]) - set(calls[1]) == {"--profile-steps", "2"}  # otherwise the best step's args
    assert set(calls[1]) <= set(calls[0])
    assert (tmp_path / "env.log").read_text().splitlines() == ["TRAIN_STEP_ADAM=", "TRAIN_STEP_ADAM=optax"]


def test_short_best_unrolled_nobarrier_is_best_unrolled_without_the_barrier(tmp_path):
    _, scripts = _run("short.sh", tmp_path, SHORT_PARTS="best_unrolled best_unrolled_nobarrier")
    assert scripts == ["bench/train_step.py"] * 2
    calls = [line.split("\t")[0].split() for line in (tmp_path / "calls.log").read_text().splitlines()]
    assert set(calls[0]) - set(calls[1]) == {"--profile-steps", "2"}  # otherwise the same args
    assert set(calls[1]) <= set(calls[0])
    assert (tmp_path / "barrier.log").read_text().splitlines() == [
        "TRAIN_STEP_GRADS_BARRIER=", "TRAIN_STEP_GRADS_BARRIER=off"]


def test_short_best_unrolled_per_layer_is_best_unrolled_with_a_per_layer_state(tmp_path):
    _, scripts = _run("short.sh", tmp_path, SHORT_PARTS="best_unrolled best_unrolled_per_layer")
    assert scripts == ["bench/train_step.py"] * 2
    calls = [line.split("\t")[0].split() for line in (tmp_path / "calls.log").read_text().splitlines()]
    assert set(calls[1]) - set(calls[0]) == {"train.state_layout=per_layer"}
    assert set(calls[0]) <= set(calls[1])  # its 2-step profile too (each part its own trace dir)


def test_short_best_unrolled_bf16_grads_is_best_unrolled_with_bf16_kernel_gradients(tmp_path):
    _, scripts = _run("short.sh", tmp_path, SHORT_PARTS="best_unrolled best_unrolled_bf16_grads")
    assert scripts == ["bench/train_step.py"] * 2
    calls = [line.split("\t")[0].split() for line in (tmp_path / "calls.log").read_text().splitlines()]
    assert set(calls[1]) - set(calls[0]) == {"train.cast_params=bf16_kernels_and_grads"}
    assert "--profile-steps" not in calls[1]


def test_short_best_unrolled_per_layer_kept_keeps_the_bf16_copies(tmp_path):
    _, scripts = _run("short.sh", tmp_path,
                      SHORT_PARTS="best_unrolled_per_layer_bf16_grads best_unrolled_per_layer_kept")
    assert scripts == ["bench/train_step.py"] * 2
    calls = [line.split("\t")[0].split() for line in (tmp_path / "calls.log").read_text().splitlines()]
    assert set(calls[1]) - set(calls[0]) == {"train.cast_params=bf16_kernels_kept"}
    assert set(calls[0]) - set(calls[1]) == {"train.cast_params=bf16_kernels_and_grads"}


def test_short_vit_part_is_the_kept_part_with_the_vits_norm_vjp_and_three_products(tmp_path):
    _, scripts = _run("short.sh", tmp_path,
                      SHORT_PARTS="best_unrolled_per_layer_kept best_unrolled_per_layer_kept_vit")
    assert scripts == ["bench/train_step.py"] * 2
    calls = [line.split("\t")[0].split() for line in (tmp_path / "calls.log").read_text().splitlines()]
    assert calls[1][:len(calls[0])] == calls[0]
    assert calls[1][len(calls[0]):] == ["model.vision.norm_backward=saved_stats", "model.vision.qkv_product=separate"]


def test_short_fastest_whole_norm_is_the_fastest_step_with_whole_leaf_norms(tmp_path):
    _, scripts = _run("short.sh", tmp_path,
                      SHORT_PARTS="best_unrolled_per_layer_kept_vit fastest_whole_norm")
    assert scripts == ["bench/train_step.py"] * 2
    calls = [line.split("\t")[0].split() for line in (tmp_path / "calls.log").read_text().splitlines()]
    assert calls[1] == calls[0]
    assert (tmp_path / "norm.log").read_text().splitlines() == [
        "TRAIN_STEP_NORMS=", "TRAIN_STEP_NORMS=whole"]


def test_short_options_tests_runs_the_gpu_only_test_files_into_its_own_log(tmp_path):
    out, _ = _run("short.sh", tmp_path, SHORT_PARTS="options_tests")
    (call,) = [line.split("\t")[0].split() for line in (tmp_path / "calls.log").read_text().splitlines()]
    assert call[:4] == ["-m", "pytest", "-q", "-rf"]
    files = call[4:]
    assert "tests/test_vision_options.py" in files and len(files) == 6
    assert all((REPO / f).is_file() for f in files)
    with tarfile.open(out / "short.tgz") as tar:
        names = {pathlib.PurePath(n).name for n in tar.getnames()}
    assert "options_tests.log" in names


def test_short_fastest_profiled_is_the_vit_part_with_a_two_step_profile(tmp_path):
    _, scripts = _run("short.sh", tmp_path, SHORT_PARTS="best_unrolled_per_layer_kept_vit fastest_profiled")
    assert scripts == ["bench/train_step.py"] * 2
    calls = [line.split("\t")[0].split() for line in (tmp_path / "calls.log").read_text().splitlines()]
    assert calls[1][:len(calls[0])] == calls[0]
    assert calls[1][len(calls[0]):] == ["--profile-steps", "2"]


def test_short_unrolled_parts_are_the_best_ones_with_no_while_loop(tmp_path):
    _, scripts = _run("short.sh", tmp_path, SHORT_PARTS="best best_unrolled best_latency best_latency_unrolled",
                      XLA_FLAGS="--xla_keep=1")
    assert scripts == ["bench/train_step.py"] * 2 + ["bench/policy_latency.py"] * 2
    calls = [line.split("\t") for line in (tmp_path / "calls.log").read_text().splitlines()]
    args = [c[0].split() for c in calls]
    # the step: the best step's args (its 2-step profile too, since run 35), the towers' and the
    # DiT's scans unrolled, and remat none: unrolled, dots_attn recomputes since 1654133, and none
    # is the program the unrolled rows of runs 33-40 timed
    assert set(args[1]) - set(args[0]) == {"model.scan_unroll=28", "model.dit.scan_unroll=12", "325", "none"}
    assert set(args[0]) - set(args[1]) == {"145", "dots_attn"}  # and its child's longer timeout
    assert args[1][args[1].index("--remat") + 1] == "none"
    assert args[1][args[1].index("--profile-steps") + 1] == "2"
    # the policy: the best policy's args (the DiT already unrolled) with the towers unrolled too
    json_less = [{a for a in x if not a.endswith(".json")} for x in args[2:]]  # each part its own --json
    assert json_less[1] - json_less[0] == {"model.scan_unroll=28"} and json_less[0] <= json_less[1]
    assert [c[1] for c in calls] == ["XLA_FLAGS=--xla_keep=1"] * 4  # default autotuning: no level added


def test_short_prints_the_log_of_every_part_it_ran(tmp_path):
    # the call's output is all a refused file transfer leaves: each part's log tail must be in it,
    # the parts added since the list of names was written (best_unrolled, ...) included
    _run("short.sh", tmp_path, SHORT_PARTS="best best_unrolled best_latency_dit_cudnn")
    printed = (tmp_path / "stdout.txt").read_text()
    for name, script in [("train_step_best", "train_step"), ("train_step_best_unrolled", "train_step"),
                         ("latency_best_dit_cudnn", "policy_latency")]:
        assert f"{name} rc=0" in printed  # machine.txt
        section = printed.split(f"=== {name}\n", 1)[1]
        assert section.startswith(f"stub ran bench/{script}.py")


def test_short_dit_cudnn_part_is_the_unrolled_policy_with_the_dits_cudnn_attention(tmp_path):
    _, scripts = _run("short.sh", tmp_path, SHORT_PARTS="best_latency_unrolled best_latency_dit_cudnn")
    assert scripts == ["bench/policy_latency.py"] * 2
    args = [{a for a in line.split("\t")[0].split() if not a.endswith(".json")}
            for line in (tmp_path / "calls.log").read_text().splitlines()]
    assert args[1] - args[0] == {"model.dit.attention_impl=cudnn"} and args[0] <= args[1]


def test_short_keeps_the_best_parts_traces_only_when_asked(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    _run("short.sh", tmp_path / "a", SHORT_PARTS="best_latency")
    assert "--profile-dir" not in (tmp_path / "a" / "calls.log").read_text()
    _run("short.sh", tmp_path / "b", SHORT_PARTS="best best_latency", SHORT_KEEP_TRACES="1")
    for line in (tmp_path / "b" / "calls.log").read_text().splitlines():
        args = line.split("\t")[0].split()
        name = args[args.index("--profile-dir") + 1].rsplit("/", 1)[1]
        assert name in {"train_step_best", "latency_best"}


PARTIAL_STEP = {"remat": "dots_attn", "config": "full", "batch": 16, "device": "FAKE GPU", "platform": "gpu",
                "num_devices": 1, "dtype": "bfloat16", "mesh": {"data": 1, "fsdp": 1}, "params": 2e9,
                "init_s": 21.8, "compile_s": 109.2, "loss": 1.237, "step_s": 0.1898, "step_s_min": 0.1863,
                "peak_bytes": 48.5e9, "model_flops": 7.35e13, "samples_per_s": 84.29, "decoder_tokens": 300,
                "tokens_per_s": 25288.0, "xla_flops": None, "partial": True}


def test_train_step_keeps_a_timing_its_child_printed_before_the_timeout(monkeypatch, capsys):
    """Run 36's suite call 2: the unrolled step's child timed its steps (189.9 ms) and was cut
    while measuring the matmul ceiling; the parent reported only the timeout. Now it keeps the
    partial result, with the cut named and no MFU of its own."""
    import json

    from bench import train_step

    def cut_child(cmd, timeout, env):
        run = train_step.ChildRun()
        run.stdout = train_step.RESULT_TAG + json.dumps(PARTIAL_STEP) + "\n"
        run.last_phase = "146.9s measuring the matmul ceiling"
        return run  # returncode None: killed at the timeout

    monkeypatch.setattr(train_step, "run_streaming", cut_child)
    monkeypatch.setattr(train_step, "versions", lambda: {})
    assert train_step.main(["--remat", "dots_attn", "--timeout", "150"]) == 0
    out = capsys.readouterr().out
    kept = [json.loads(ln[len(train_step.RESULT_TAG):]) for ln in out.splitlines() if ln.startswith(train_step.RESULT_TAG)]
    assert len(kept) == 1 and kept[0]["step_s"] == PARTIAL_STEP["step_s"]
    assert kept[0]["cut"] == "timeout after 150 s, at: 146.9s measuring the matmul ceiling"
    row = next(ln for ln in out.splitlines() if ln.startswith("dots_attn"))
    # step ms, back to back ms, its windows and dispatch ms (not measured before the cut),
    # samples/s; no MFU
    assert row.split()[1:6] == ["189.8", "-", "-", "-", "84.29"] and row.split()[7] == "-"
    assert "matmul not measured (cut)" in out and "cut after its timing" in out


def test_suite_summary_reports_a_cut_train_step_without_its_own_mfu(tmp_path):
    import json

    result = tmp_path / "result.txt"
    result.write_text("BENCH_RESULT " + json.dumps({**PARTIAL_STEP, "cut": "timeout after 190 s, at: x"}) + "\n")
    out, _ = _run("suite.sh", tmp_path, SUITE_SKIP="peer_train peer_train_compile masks jax_latency peer_latency",
                  SUITE_CUDNN="0", SUITE_COMPILE="0", STUB_TRAIN_RESULT=str(result))
    row = next(ln for ln in (out / "summary.md").read_text().splitlines() if "remat=dots_attn" in ln)
    assert "| 189.80 |" in row and "its own matmul not measured (timeout after 190 s, at: x)" in row


def test_suite_summary_puts_the_back_to_back_rate_beside_the_synchronised_one(tmp_path):
    import json

    result = tmp_path / "result.txt"
    windows = [0.1890, 0.1801, 0.1795]  # the median is the figure
    step = {**PARTIAL_STEP, "partial": False, "step_s_pipelined": 0.1801, "dispatch_s": 0.0093,
            "step_s_pipelined_windows": windows}
    result.write_text("BENCH_RESULT " + json.dumps(step) + "\n")
    out, _ = _run("suite.sh", tmp_path, SUITE_SKIP="peer_train peer_train_compile masks jax_latency peer_latency",
                  SUITE_CUDNN="0", SUITE_COMPILE="0", STUB_TRAIN_RESULT=str(result))
    rows = [ln for ln in (out / "summary.md").read_text().splitlines() if "remat=dots_attn" in ln]
    assert len(rows) == 2 and "| 189.80 |" in rows[0]
    assert "back to back" in rows[1] and "| 180.10 |" in rows[1] and "| 88.84 |" in rows[1]  # 16 / 0.1801
    assert ("median of 3 windows of back-to-back steps, each one synchronisation (189.00, 180.10, 179.50 ms);"
            " one step's dispatch 9.3 ms") in rows[1]
    # a result of before the windows (run 44's JSON): the first mean and its repeat
    del step["step_s_pipelined_windows"]
    old = tmp_path / "old"
    old.mkdir()
    result.write_text("BENCH_RESULT " + json.dumps({**step, "step_s_pipelined_repeat": 0.1795}) + "\n")
    out, _ = _run("suite.sh", old, SUITE_SKIP="peer_train peer_train_compile masks jax_latency peer_latency",
                  SUITE_CUDNN="0", SUITE_COMPILE="0", STUB_TRAIN_RESULT=str(result))
    row = [ln for ln in (out / "summary.md").read_text().splitlines() if "remat=dots_attn" in ln][1]
    assert "mean of the steps dispatched back to back; repeated 179.50 ms; one step's dispatch 9.3 ms" in row


def test_back_to_back_timing_runs_every_step_and_returns_the_last_state():
    import jax
    import jax.numpy as jnp

    from bench import train_step

    calls = []

    def step(state, batch):
        calls.append(1)  # counted at trace time only: the jitted step below is traced once
        return state + batch, {"loss": state}

    compiled = jax.jit(step, donate_argnums=0).lower(jnp.zeros(()), jnp.ones(())).compile()
    state, seconds = train_step.time_back_to_back(compiled, jnp.zeros(()), jnp.ones(()), 7)
    assert float(state) == 7.0 and seconds > 0 and len(calls) == 1


def test_train_step_takes_an_option_after_the_overrides():
    # run 39's call 5 lost its step to "unrecognized arguments": SUITE_TRAIN_STEP_ARGS had
    # `--timeout 115` between two overrides
    from bench import train_step

    args = train_step.parse_args(["--config", "full", "model.scan_unroll=28", "--timeout", "115",
                                  "train.state_layout=per_layer"])
    assert args.overrides == ["model.scan_unroll=28", "train.state_layout=per_layer"]
    assert args.timeout == 115 and args.config == "full"


def test_suite_summary_gives_the_ratio_to_each_peer_row_of_the_same_timing(tmp_path):
    import json

    result = tmp_path / "result.txt"
    step = {**PARTIAL_STEP, "partial": False, "step_s_pipelined": 0.1909, "dispatch_s": 0.0575}
    result.write_text("BENCH_RESULT " + json.dumps(step) + "\n")
    row = {"part": "train", "impl": "torch", "batch": 16, "seq_len": 300, "vision_tokens": 1025,
           "dtype": "bfloat16 autocast, fp32 master", "p90_ms": 264.3, "model_tflops": 278.6,
           "mfu_pct": 28.2, "peak_mem_gib": 31.2, "first_step_s": 170.5, "loss": 1.41}
    peer = {"device": "FAKE GPU", "versions": {}, "notes": [], "rows": [
        {**row, "variant": "torch.compile", "step_ms": 263.85, "samples_per_s": 60.64, "back_to_back_ms": 260.34,
         "back_to_back_windows_ms": [262.0, 260.34, 260.1]}]}
    (tmp_path / "peer.json").write_text(json.dumps(peer))
    out, _ = _run("suite.sh", tmp_path, SUITE_SKIP="peer_train masks jax_latency peer_latency peer_latency_compile",
                  SUITE_CUDNN="0", SUITE_COMPILE="1", STUB_TRAIN_RESULT=str(result),
                  STUB_PEER_RESULT=str(tmp_path / "peer.json"))
    text = (out / "summary.md").read_text()
    ratios = text[text.index("| part | batch | mw_jax | ms | peer | ms | ratio |"):].splitlines()[2:]
    assert ratios == [  # synchronised against synchronised (189.8 ms), back to back against back to back
        "| train step | 16 | train_step.py, remat=dots_attn | 189.80 | torch.compile | 263.85 | 1.39x |",
        "| train step, back to back | 16 | train_step.py, remat=dots_attn, back to back | 190.90 | "
        "torch.compile, back to back | 260.34 | 1.36x |"]
    peer_b2b = next(ln for ln in text.splitlines() if "| torch.compile, back to back |" in ln and "| torch |" in ln)
    assert "median of 3 windows of back-to-back steps, each one synchronisation (262.00, 260.34, 260.10 ms)" in peer_b2b


def test_short_triton_part_is_the_kept_part_with_the_block_level_rewriter(tmp_path):
    _, scripts = _run("short.sh", tmp_path,
                      SHORT_PARTS="best_unrolled_per_layer_kept best_unrolled_per_layer_kept_triton",
                      XLA_FLAGS="--xla_keep=1")
    assert scripts == ["bench/train_step.py"] * 2
    calls = [line.split("\t") for line in (tmp_path / "calls.log").read_text().splitlines()]
    assert calls[0][0] == calls[1][0]  # the same command line
    assert calls[0][1] == "XLA_FLAGS=--xla_keep=1"
    assert calls[1][1].split() == ["XLA_FLAGS=--xla_keep=1",
                                   "--xla_gpu_experimental_enable_fusion_block_level_rewriter=true"]
