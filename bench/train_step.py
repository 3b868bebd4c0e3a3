"""Benchmark one sharded train step: step time, throughput, MFU and peak memory per remat policy.

    python bench/train_step.py                                   # full config, batch 16, remat none,dots,full
    python bench/train_step.py --config configs/tiny.py --remat none,full --steps 5
    python bench/train_step.py --remat dots train.mesh_fsdp=1 model.dtype=bfloat16
    python bench/train_step.py --remat dots,dots_attn train.mu_dtype=bfloat16 train.cast_params=bf16_kernels
    python bench/train_step.py --remat dots,dots+decoder=none,dots+decoder=none+dit=none

A ``--remat`` item is a policy (``model.remat``), optionally followed by ``+tower=policy``
parts for a tower's own policy (``model.<tower>.remat``, tower = vision | decoder | dit):
``dots+decoder=none`` recomputes the ViT's and the DiT's activations but keeps the decoder's.

Each --remat item runs in its own child process (so ``peak_bytes_in_use`` is that
item's peak and one OOM does not end the sweep). A child: builds the config with
the item's remat settings and ``train.batch_size=--batch``; creates the parameters and
optimizer state directly on device (``jax.jit(init, out_shardings=...)``); compiles the
step (timed); runs ``--warmup`` steps, then ``--steps`` timed steps, each ended by
``block_until_ready`` ("step ms", the median, and "dispatch ms", the median time until the call
returned), then three windows of ``--steps`` steps each dispatched back to back with one
``block_until_ready`` at the end (the rate of train.py's loop, which keeps one step in flight,
so the host's dispatch overlaps the device's work): "back to back ms" is the median of the
three windows' means, "b2b windows ms" the three (until run 44 the figure was the first window
alone, then the first and a repeat: the first window after the synchronised steps ran 5.8 and
13.3 ms above the second in two of run 44's four steps, within 0.6 ms in the other two, and run
43's call 4 had a first mean 7.7 ms above its profile's window); reads the device's peak memory;
frees the state and times an ``--matmul``^3 bf16 matmul (the achievable peak of this device,
measured in the same run).

FLOPs (per train step, "model FLOPs", no recompute) with B the batch, T_v = (448/14)^2 + 1
vision tokens, N_v visual tokens after pixel shuffle, S = L + N_a decoder tokens (prompt
incl. image placeholders, then the action queries), H the action horizon:

    fwd = sum over weight matrices W ("kernel" leaves) of 2 * |W| * tokens(W)
          tokens = T_v for vlm/vision, N_v for vlm/projector, S for vlm/decoder,
                   H + N_a for the heads (proprio/AIMG/HRC/DiT, < 1% of the total)
        + sum over vision layers of 4 * T_v^2 * d_vision     (QK^T and AV)
        + sum over decoder layers of 4 * S^2 * n_heads * head_dim  (full square: the causal
          mask is applied, not skipped)
    model FLOPs = 3 * B * fwd   (backward = 2 x forward); embeddings lookups count 0.

MFU = model FLOPs / step time ("step ms") / measured bf16 matmul rate. "HFU (XLA)" uses the compiled
step's own ``cost_analysis()['flops']`` instead, which includes remat recomputation; it is
left out ("-") under ``model.scan_layers``, where XLA counts each scanned tower's body once.
tokens/s counts decoder tokens (B * S per step). The table is printed last.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import time

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

RESULT_TAG = "BENCH_RESULT "
BACK_TO_BACK_WINDOWS = 3  # "back to back ms" is the median of this many windows of --steps steps


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="configs/full.py")
    p.add_argument("overrides", nargs="*", help="config overrides key=value")
    p.add_argument("--batch", type=int, default=16, help="global batch size")
    p.add_argument("--remat", default="none,dots,full",
                   help="comma-separated remat policies (mw_jax.config.REMAT_POLICIES: none, full, dots, "
                        "dots_attn), each optionally with +tower=policy parts (tower: vision, decoder, dit)")
    p.add_argument("--steps", type=int, default=10, help="timed steps")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps after compilation")
    p.add_argument("--matmul", type=int, default=None, help="matmul size (default 8192 on GPU, 1024 on CPU)")
    p.add_argument("--timeout", type=int, default=1800, help="seconds per child")
    p.add_argument("--profile-steps", type=int, default=0,
                   help="after the timed steps, trace this many more with jax.profiler and print where "
                        "the device time goes (bench/xprof_summary.py); 0: no profile")
    p.add_argument("--profile-dir", default=None, help="trace directory (default: a temporary one)")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    # intermixed: an option after an override (`... train.x=1 --timeout 190 train.y=2`, as a
    # suite's SUITE_TRAIN_STEP_ARGS plus an appended override) is parsed, not refused
    args = p.parse_intermixed_args(argv)
    try:  # the tower keys the items set (the child appends them, so they would silently win too)
        item_keys = {o.split("=", 1)[0] for item in remat_items(args.remat) for o in remat_overrides(item)[1:]}
    except ValueError as e:
        p.error(str(e))
    for item in args.overrides:
        key = item.split("=", 1)[0].strip()
        if key in OWN_FLAGS:  # the child appends its own value, which would silently win
            p.error(f"{item!r}: set {key} with {OWN_FLAGS[key]}, not as an override")
        if key in item_keys:
            p.error(f"{item!r}: {key} is also set by a --remat item's +{key.split('.')[1]}= part")
    return args


def remat_items(spec: str) -> list[str]:
    """``--remat`` "dots, dots+decoder=none" -> ["dots", "dots+decoder=none"]."""
    return [r.strip() for r in spec.split(",") if r.strip()]


def remat_overrides(item: str) -> list[str]:
    """A --remat item -> its config overrides: ``"dots+decoder=none"`` ->
    ``["model.remat=dots", "model.decoder.remat=none"]`` (the values are checked by the config).
    ValueError, naming the part, for a part that is not ``tower=policy`` with a known tower."""
    from mw_jax.config import REMAT_TOWERS

    base, *parts = item.split("+")
    out = [f"model.remat={base}"]
    for part in parts:
        tower, eq, policy = part.partition("=")
        if not eq or tower not in REMAT_TOWERS or not policy:
            raise ValueError(f"--remat item {item!r}: part {part!r} is not tower=policy "
                             f"with tower one of {', '.join(REMAT_TOWERS)}")
        out.append(f"model.{tower}.remat={policy}")
    return out


# config keys this script sets from its own flags (after the positional overrides)
OWN_FLAGS = {"model.remat": "--remat (a comma-separated list; each policy runs in its own child)",
             "train.batch_size": "--batch"}


# ----------------------------------------------------------------------------- FLOPs


def model_flops_per_sample(cfg, param_shapes, decoder_tokens: int) -> dict[str, float]:
    """Forward FLOPs per sample by component (see the module docstring)."""
    import jax

    from mw_jax.sharding import path_name

    m = cfg.model
    t_vision = m.vision.grid ** 2 + 1
    n_heads_tokens = m.action_horizon + m.aimg.num_queries
    out = {"vision": 0.0, "projector": 0.0, "decoder": 0.0, "heads": 0.0}
    for path, leaf in jax.tree_util.tree_flatten_with_path(param_shapes)[0]:
        name = path_name(path)
        if not name.endswith("kernel"):
            continue
        n = float(leaf.size)
        if name.startswith("vlm/vision/"):
            out["vision"] += 2 * n * t_vision
        elif name.startswith("vlm/projector/"):
            out["projector"] += 2 * n * m.num_visual_tokens
        elif name.startswith("vlm/decoder/"):
            out["decoder"] += 2 * n * decoder_tokens
        else:
            out["heads"] += 2 * n * n_heads_tokens
    out["vision_attention"] = m.vision.num_layers * 4.0 * t_vision ** 2 * m.vision.hidden_size
    d = m.decoder
    out["decoder_attention"] = d.num_layers * 4.0 * decoder_tokens ** 2 * d.num_heads * d.head_dim
    return out


# ----------------------------------------------------------------------------- child


def _cost_flops(compiled) -> float | None:
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        return float(ca["flops"]) if ca and "flops" in ca else None
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None


def _peak_bytes(device) -> int | None:
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001
        return None
    return int(stats["peak_bytes_in_use"]) if stats and "peak_bytes_in_use" in stats else None


def measure_matmul(n: int) -> float:
    """bf16 (n x n) @ (n x n) FLOP/s by bench/ceilings.py's method (``jax_matmul_times``: 10
    products back to back per sample, median of 20 samples).

    One synchronised product per sample (the method before 2026-12-16) counted dispatch and
    the sync in every 1.7 ms product: on one H100 it read 477-626 TFLOP/s across processes
    while bench/ceilings.py read 679-694 in the same lease, so MFUs over it ran high and noisy."""
    from bench.ceilings import jax_matmul_times

    return 2.0 * n ** 3 / statistics.median(jax_matmul_times(n))


_T0 = time.perf_counter()
PHASE_TAG = "[train_step child] "


def use_optax_adam() -> None:
    """The A/B of bench/short.sh's part best_optax: ``train.mu_dtype`` other than float32 builds
    optax's own ``scale_by_adam``, whose update reads the float32 moment, in place of
    ``training.scale_by_adam_stored_mu`` (which reads the stored one), for this process."""
    import optax

    from mw_jax import training

    training.scale_by_adam_stored_mu = lambda mu_dtype: optax.scale_by_adam(mu_dtype=mu_dtype)


def use_whole_leaf_norms() -> None:
    """The A/B of bench/short.sh's part fastest_whole_norm: the step's norms (``grad_norm``, the
    clip's and ``param_norm``) each one sum over every leaf, as before run 43
    (``optax.clip_by_global_norm`` and a whole-leaf ``training.global_norm``), in place of
    ``training.global_sum_of_squares``'s two passes, for this process."""
    import jax
    import jax.numpy as jnp
    import optax

    from mw_jax import training

    training.global_norm = lambda tree: jnp.sqrt(sum(
        jnp.sum(jnp.square(x.astype(jnp.float32))) for x in jax.tree_util.tree_leaves(tree)))
    training.clip_by_global_norm = optax.clip_by_global_norm


def phase(msg: str) -> None:
    """One progress line on stderr (the parent streams it live and names the last one on a timeout)."""
    print(f"{PHASE_TAG}{time.perf_counter() - _T0:7.1f}s {msg}", file=sys.stderr, flush=True)


def run_child(args) -> dict:
    phase("importing jax")
    import jax

    from mw_jax import sharding as shd
    from mw_jax import training
    from mw_jax.config import load_config
    from mw_jax.policy import MotionWeavePolicy

    remat = args.remat
    cfg = load_config(args.config, [*args.overrides, *remat_overrides(remat),
                                    f"train.batch_size={args.batch}"])
    device = jax.devices()[0]
    phase(f"device {device.device_kind} ({device.platform}); building the train step")
    result = {"remat": remat, "config": cfg.name, "batch": args.batch, "device": device.device_kind,
              "platform": device.platform, "num_devices": jax.device_count(), "dtype": cfg.model.dtype,
              "mu_dtype": cfg.train.mu_dtype, "cast_params": cfg.train.cast_params}
    if cfg.train.mu_dtype != "float32" and os.environ.get("TRAIN_STEP_ADAM") == "optax":
        use_optax_adam()
        result["adam"] = "optax.scale_by_adam"
    if os.environ.get("TRAIN_STEP_NORMS") == "whole":
        use_whole_leaf_norms()
        result["norms"] = "whole"
    # TRAIN_STEP_GRADS_BARRIER=off: the unrolled step without its gradients' barrier, the A/B
    # of bench/short.sh's part best_unrolled_nobarrier (training.stacks_unrolled_grads)
    barrier = None
    if os.environ.get("TRAIN_STEP_GRADS_BARRIER") == "off":
        barrier = False
        result["grads_barrier"] = "off"
    policy = MotionWeavePolicy(cfg)
    mesh = shd.mesh_from_config(cfg.train)
    result["mesh"] = dict(mesh.shape)
    ts = training.make_train_step(policy, cfg, mesh, grads_barrier=barrier)
    n_params = sum(int(x.size) for x in jax.tree_util.tree_leaves(ts.state_shapes.params))
    result["params"] = n_params
    phase(f"{n_params / 1e6:.1f}M parameters; initialising the state on device")

    t = time.perf_counter()
    state = ts.init(jax.random.PRNGKey(0))  # created sharded on device, never on the host
    jax.block_until_ready(state)
    result["init_s"] = time.perf_counter() - t
    phase(f"state initialised in {result['init_s']:.1f}s; lowering and compiling the step")
    host_batch = policy.fake_batch(args.batch, seed=0)
    batch = ts.shard(host_batch)
    decoder_tokens = host_batch["tokens"].shape[1] + cfg.model.aimg.num_queries

    t = time.perf_counter()
    lowered = ts.step.lower(state, batch)
    result["lower_s"] = time.perf_counter() - t
    phase(f"lowered in {result['lower_s']:.1f}s (StableHLO {len(lowered.as_text()) / 1e6:.1f}M chars); compiling")
    t = time.perf_counter()
    compiled = lowered.compile()
    result["compile_s"] = time.perf_counter() - t
    phase(f"compiled in {result['compile_s']:.1f}s; {args.warmup} warm-up + {args.steps} timed steps")
    # XLA's cost analysis counts a while loop's body once, so under model.scan_layers it misses
    # all but one block per tower (the H100 run of 2026-12-15 showed "HFU 0.1%"): not reported
    result["xla_flops"] = None if cfg.model.scan_layers else _cost_flops(compiled)
    try:
        ma = compiled.memory_analysis()
        result["xla_temp_bytes"] = int(ma.temp_size_in_bytes)
    except Exception:  # noqa: BLE001
        result["xla_temp_bytes"] = None

    for _ in range(args.warmup):
        state, metrics = compiled(state, batch)
    jax.block_until_ready(state)
    times, dispatch = [], []
    for _ in range(args.steps):
        t = time.perf_counter()
        state, metrics = compiled(state, batch)
        dispatch.append(time.perf_counter() - t)
        jax.block_until_ready((state, metrics))
        times.append(time.perf_counter() - t)
    result["loss"] = float(metrics["loss"])
    result["step_s"] = statistics.median(times)
    result["step_s_min"] = min(times)
    result["dispatch_s"] = statistics.median(dispatch)
    windows = []
    for _ in range(BACK_TO_BACK_WINDOWS):
        state, s = time_back_to_back(compiled, state, batch, args.steps)
        windows.append(s)
    result["step_s_pipelined_windows"] = windows
    result["step_s_pipelined"] = statistics.median(windows)
    result["peak_bytes"] = _peak_bytes(device)
    phase(f"median step {result['step_s'] * 1e3:.1f} ms (its dispatch {result['dispatch_s'] * 1e3:.1f} ms); "
          f"back to back {result['step_s_pipelined'] * 1e3:.1f} ms a step, the median of "
          + ", ".join(f"{w * 1e3:.1f}" for w in windows))
    fl = model_flops_per_sample(cfg, ts.saved_shapes.params, decoder_tokens)
    result["model_flops"] = 3.0 * args.batch * sum(fl.values())
    result["flops_by_component"] = {k: 3.0 * args.batch * v for k, v in fl.items()}
    result["samples_per_s"] = args.batch / result["step_s"]
    result["decoder_tokens"] = decoder_tokens
    result["tokens_per_s"] = args.batch * decoder_tokens / result["step_s"]
    # the timing so far, should the profile or the matmul ceiling run past the parent's timeout
    print(RESULT_TAG + json.dumps({**result, "partial": True}), flush=True)
    if args.profile_steps > 0:
        result["profile"], state = profile_steps(args, compiled, state, batch)
    phase("measuring the matmul ceiling")

    del state, metrics, compiled, batch
    n = args.matmul or (8192 if device.platform == "gpu" else 1024)
    result["matmul_n"] = n
    result["matmul_flops_per_s"] = measure_matmul(n)
    result["mfu"] = result["model_flops"] / result["step_s"] / result["matmul_flops_per_s"]
    if result["xla_flops"]:
        result["hfu_xla"] = result["xla_flops"] / result["step_s"] / result["matmul_flops_per_s"]
    return result


def time_back_to_back(compiled, state, batch, steps: int) -> tuple[object, float]:
    """(the new state, seconds per step) over ``steps`` steps dispatched back to back, one
    ``block_until_ready`` at the end: the host prepares the next step while the device runs
    this one, as in train.py's loop (``training.train_loop`` keeps one step in flight), so a
    step's host-side dispatch (``dispatch_s``, which grows with the state's number of arrays)
    is hidden unless it is longer than the step itself."""
    import jax

    jax.block_until_ready(state)
    t = time.perf_counter()
    for _ in range(steps):
        state, metrics = compiled(state, batch)
    jax.block_until_ready((state, metrics))
    return state, (time.perf_counter() - t) / steps


def profile_steps(args, compiled, state, batch) -> tuple[dict, object]:
    """Trace ``--profile-steps`` steps; (the summary of bench/xprof_summary.py, the new state)."""
    from bench import xprof_summary

    phase(f"tracing {args.profile_steps} steps into {args.profile_dir or 'a temporary directory'}")
    box = [state]

    def step():
        box[0], metrics = compiled(box[0], batch)
        return box[0], metrics

    summary = xprof_summary.trace_calls(step, args.profile_steps, compiled.as_text(), args.profile_dir, top=20)
    if "error" in summary:
        phase(f"profile failed: {summary['error']}")
    else:
        print(f"[remat={args.remat}] " + xprof_summary.format_summary(summary), file=sys.stderr, flush=True)
        phase("profile summarised")
    return summary, box[0]


# ----------------------------------------------------------------------------- parent


def versions() -> dict:
    import importlib.metadata as md

    out = {}
    for pkg in ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "-"
    for pkg in ("jax-cuda12-plugin", "jax-cuda13-plugin", "nvidia-cudnn-cu12"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def _ms(seconds):
    return "-" if seconds is None else f"{seconds * 1e3:.1f}"


def _fmt_bytes(b):
    return "-" if b is None else f"{b / 2**30:.2f} GiB"


def print_table(results: list[dict], args) -> None:
    ok = [r for r in results if "error" not in r]
    head = ok[0] if ok else {}
    print()
    print(f"device: {head.get('device', '?')} x{head.get('num_devices', '?')} ({head.get('platform', '?')}), "
          f"mesh {head.get('mesh')}, config {args.config} {' '.join(args.overrides)}, "
          f"global batch {args.batch}, dtype {head.get('dtype')}, params {head.get('params', 0) / 1e6:.1f} M"
          + (f", adam {head['adam']} (TRAIN_STEP_ADAM)" if head.get("adam") else "")
          + (", no gradient barrier (TRAIN_STEP_GRADS_BARRIER=off)" if head.get("grads_barrier") else "")
          + (", the norms by whole leaves (TRAIN_STEP_NORMS=whole)" if head.get("norms") else ""))
    print("versions: " + ", ".join(f"{k} {v}" for k, v in versions().items()) + f", python {sys.version.split()[0]}")
    if ok:
        r0 = ok[0]
        matmul = (f"matmul bf16 {r0['matmul_n']}^3: {r0['matmul_flops_per_s'] / 1e12:.1f} TFLOP/s (measured)"
                  if "matmul_flops_per_s" in r0 else "matmul not measured (cut)")
        print(f"{matmul}; model FLOPs/step {r0['model_flops'] / 1e9:.1f} GFLOP "
              f"(decoder tokens/sample {r0['decoder_tokens']})")
    # MFU here divides by the matmul measured in this process; peer_torch.py's by the vendor peak
    cols = ["remat", "step ms", "back to back ms", "b2b windows ms", "dispatch ms", "samples/s", "tokens/s", "MFU vs matmul", "HFU(XLA)", "peak mem", "init s", "compile s"]
    rows = []
    errors = []
    for r in results:
        if "error" in r:
            rows.append([r["remat"], "error (below)", "", "", "", "", "", "", "", "", "", ""])
            errors.append(f"remat={r['remat']} error: {r['error']}")
            continue
        rows.append([r["remat"], f"{r['step_s'] * 1e3:.1f}", _ms(r.get("step_s_pipelined")),
                     "/".join(f"{w * 1e3:.1f}" for w in r.get("step_s_pipelined_windows") or []) or "-",
                     _ms(r.get("dispatch_s")), f"{r['samples_per_s']:.2f}",
                     f"{r['tokens_per_s']:.0f}", f"{100 * r['mfu']:.1f}%" if "mfu" in r else "-",
                     f"{100 * r['hfu_xla']:.1f}%" if r.get("hfu_xla") else "-",
                     _fmt_bytes(r["peak_bytes"]), f"{r.get('init_s', float('nan')):.1f}", f"{r['compile_s']:.1f}"])
    widths = [max(len(str(x)) for x in col) for col in zip(cols, *rows)]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths)))
    for row in rows:
        print("  ".join(str(x).ljust(w) for x, w in zip(row, widths)))
    for e in errors:
        print(e)
    for r in results:
        if "cut" in r:
            print(f"remat={r['remat']} cut after its timing: {r['cut']}")


class ChildRun:
    def __init__(self):
        self.returncode = None  # None: killed at the timeout
        self.stdout = ""
        self.stderr = ""
        self.last_phase = ""


def run_streaming(cmd: list[str], timeout: float, env: dict) -> ChildRun:
    """Run a child, echoing its stderr live (so a cut-off run still shows how far it got);
    kill it after ``timeout`` seconds (``returncode`` None, ``last_phase`` its last progress line)."""
    import threading

    out = ChildRun()
    err_lines: list[str] = []
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)

    def pump_stderr():
        for line in proc.stderr:
            sys.stderr.write(line)
            sys.stderr.flush()
            err_lines.append(line)
            if line.startswith(PHASE_TAG):
                out.last_phase = line[len(PHASE_TAG):].strip()

    stdout_chunks: list[str] = []
    readers = [threading.Thread(target=pump_stderr, daemon=True),
               threading.Thread(target=lambda: stdout_chunks.append(proc.stdout.read()), daemon=True)]
    for r in readers:
        r.start()
    try:
        out.returncode = proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    for r in readers:
        r.join(timeout=10)
    out.stdout = "".join(stdout_chunks)
    out.stderr = "".join(err_lines[-200:])
    return out


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.child:
        print(RESULT_TAG + json.dumps(run_child(args)), flush=True)
        return 0
    results = []
    for remat in remat_items(args.remat):
        cmd = [sys.executable, __file__, "--child", "--config", args.config, "--batch", str(args.batch),
               "--remat", remat, "--steps", str(args.steps), "--warmup", str(args.warmup),
               *(["--matmul", str(args.matmul)] if args.matmul else []),
               *(["--profile-steps", str(args.profile_steps)] if args.profile_steps else []),
               *(["--profile-dir", f"{args.profile_dir}/{remat}"] if args.profile_dir else []),
               *args.overrides]
        print(f"== remat={remat}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
        proc = run_streaming(cmd, args.timeout, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(RESULT_TAG)]
        if proc.returncode is None:
            last = proc.last_phase or "before its first progress line"
            cut = f"timeout after {args.timeout} s, at: {last}"
            if lines:  # timed before the cut: the step's figures without what came after
                r = {**json.loads(lines[-1][len(RESULT_TAG):]), "cut": cut}
                print(RESULT_TAG + json.dumps(r), flush=True)
                results.append(r)
            else:
                results.append({"remat": remat, "error": cut})
            continue
        if proc.returncode != 0 or not lines:
            err = proc.stderr.strip().splitlines()
            msg = next((ln for ln in reversed(err) if "RESOURCE_EXHAUSTED" in ln or "Error" in ln),
                       err[-1] if err else f"exit {proc.returncode}")
            results.append({"remat": remat, "error": msg.strip()})
            continue
        r = json.loads(lines[-1][len(RESULT_TAG):])
        print(RESULT_TAG + json.dumps(r), flush=True)
        results.append(r)
    print_table(results, args)
    return 0 if any("error" not in r for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
