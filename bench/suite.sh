#!/usr/bin/env bash
# Benchmark suite for issue #7, in ONE GPU call (< 9 minutes on an H100):
#   ceilings -> mw_jax train step -> peer train (eager) -> mw_jax latency -> peer latency (eager)
#   -> masks (if bench/masks.py exists) -> mw_jax train step with cuDNN ViT attention
#   -> peer torch.compile train / latency (if time is left) -> the loader (bench/loader.py, on the
#   host's CPU, if >= 60 s are left)
# then one combined markdown table (card, versions) printed last, and the ratio of mw_jax's
# fastest row to each peer row of the same part, batch and timing (synchronised or back to back).
#
#   [OUT=dir] bash bench/suite.sh            # from the repo root
#
# Logs and JSON (about 20 files) go to a work directory; with OUT set, $OUT gets them packed as
# suite.tgz (rewritten every 10 s, renamed into place, so a call cut short keeps what had
# finished) plus summary.md and status.tsv: a device call returns 8 files at most, and writing
# the parts' files straight into $OUT lost the tenth session's summary.md and train_step.log.
# One GPU: CUDA_VISIBLE_DEVICES defaults to 0, since the peer uses one card and every ratio
# and MFU below divides by one card's rates (on a several-GPU host the mw_jax step would
# otherwise spread over all of them).
#
# Every part runs in its own process under `timeout`; a global deadline (SUITE_BUDGET s,
# default 520) bounds the whole suite, and each part keeps back the minimum time of the
# essential parts after it, so a slow compile cannot starve them. Knobs (env):
#   SUITE_BUDGET=520        whole-suite deadline in seconds
#   SUITE_CONFIG=full       mw_jax config for every part
#   SUITE_REMAT=full,dots   remat policies of the mw_jax train step, one child each, in order
#                           (full = the peer's checkpointing; a child cut off by the cap loses
#                           only itself: each child's result is logged as it finishes)
#   SUITE_TRAIN_STEP_ARGS   arguments for bench/train_step.py when it exists (default: none)
#   SUITE_TRAIN_CAP=240     seconds for the train_step part (all its remat children, profiles included)
#   SUITE_MASKS_ARGS        arguments for bench/masks.py when it exists (default: none)
#   SUITE_MASKS_CAP=150     seconds for the masks part
#   SUITE_LOADER_CAP=120    seconds for the loader part (last; runs only if >= 60 s are left)
#   SUITE_LOADER_ARGS       more arguments for bench/loader.py (e.g. --data DIR of a dataset)
#   SUITE_LAT_PARAM_DTYPES=bfloat16   mw_jax latency parameter dtypes (e.g. bfloat16,float32)
#   SUITE_LAT_ARGS=""                 config overrides for the mw_jax latency (e.g. model.vision.attention_impl=cudnn)
#   SUITE_JAX_SAMPLERS=stepwise,hoisted  mw_jax sampler forms (policy_latency.py --sampler)
#   SUITE_JAX_LAT_CAP=150   seconds for the jax_latency part (the unrolled towers' policy,
#                           model.scan_unroll=28, compiled in 92 s at batch 1 on an H100, run 33)
#   SUITE_PEER_SAMPLERS=stepwise,hoisted peer sampler forms (peer_torch.py --latency-sampler): both
#                                     sides run both forms by default, so each row has a like-for-like
#                                     partner (stepwise: the whole velocity, conditioning included,
#                                     every Euler step, as the paper's stack does; hoisted: the DiT's
#                                     conditioning once for all ten steps, mw_jax's default)
#   SUITE_PROFILE_STEPS=2   steps traced by jax.profiler after each mw_jax train-step measurement
#                           (bench/xprof_summary.py prints where the device time goes); 0: none
#   SUITE_SKIP=""           part names not to run, e.g. "peer_train peer_latency jax_latency" for a
#                           short lease that measures only what an earlier run lacks
#   SUITE_CUDNN=1           1: also the train step with model.vision.attention_impl=cudnn (last remat policy)
#   SUITE_COMPILE=auto      auto: compiled peer variants only if >= 150 s / 90 s are left; 0: never; 1: try
#   SUITE_XLA_CACHE=0       1: persistent XLA compilation cache in /tmp (faster reruns on a warm
#                           machine; the compile times reported are then cache hits)
#   SUITE_BATCH=16 SUITE_LAT_BATCH=1,25 SUITE_ITERS=30 SUITE_STEPS=20 SUITE_CEIL_ARGS=""
#                           sizes (the CPU smoke test: SUITE_CONFIG=tiny SUITE_BATCH=2 SUITE_LAT_BATCH=1,2
#                           SUITE_ITERS=3 SUITE_STEPS=2 SUITE_CEIL_ARGS="--n 256 --copy-mib 8")
#   PYTHON                  interpreter (default python3)
set -u -o pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
PY=${PYTHON:-$(command -v python3 || command -v python)}
export CUDA_VISIBLE_DEVICES=${CUDA_VISIBLE_DEVICES:-0}
OUTDIR=$(mktemp -d /tmp/mw_bench.XXXXXX)  # every part's log and JSON
RETURN=${OUT:-}                           # what a device call brings back (see the top)
pack() {
  [ -n "$RETURN" ] || return 0
  mkdir -p "$RETURN"
  tar czf "$RETURN/suite.tgz.part" -C "$OUTDIR" . 2>/dev/null && mv -f "$RETURN/suite.tgz.part" "$RETURN/suite.tgz"
  for f in summary.md status.tsv; do [ -f "$OUTDIR/$f" ] && cp -f "$OUTDIR/$f" "$RETURN/"; done
  return 0
}
if [ -n "$RETURN" ]; then
  # its stdio detached: a sleep left behind when the packer is killed would hold the caller's
  # pipe open for up to 10 s after the suite ends
  ( while sleep 10; do pack; done ) </dev/null >/dev/null 2>&1 & PACKER=$!
  trap 'kill $PACKER 2>/dev/null; pack' EXIT
fi
BUDGET=${SUITE_BUDGET:-520}
JAX_SAMPLERS=${SUITE_JAX_SAMPLERS:-stepwise,hoisted}
PEER_SAMPLERS=${SUITE_PEER_SAMPLERS:-stepwise,hoisted}
CONFIG=${SUITE_CONFIG:-full}
REMAT=${SUITE_REMAT:-full,dots}
REMAT1=${REMAT%%,*}  # the first policy, for the single-policy fallbacks
COMPILE=${SUITE_COMPILE:-auto}
export SUITE_BATCH=${SUITE_BATCH:-16}
LAT_BATCH=${SUITE_LAT_BATCH:-1,25}
ITERS=${SUITE_ITERS:-30}
STEPS=${SUITE_STEPS:-20}
START=$(date +%s)
STATUS="$OUTDIR/status.tsv"
: > "$STATUS"
if [ "${SUITE_XLA_CACHE:-0}" = 1 ]; then
  export JAX_COMPILATION_CACHE_DIR=/tmp/mw_jax_xla_cache
  export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0
fi

# minimum seconds of the essential parts, kept back by the parts before them (see res)
declare -A MIN_S=([train_step]=120 [peer_train]=60 [jax_latency]=90 [peer_latency]=45 [masks]=40)
skipped() { [[ " ${SUITE_SKIP:-} " == *" $1 "* ]]; }  # skipped PART: is it in SUITE_SKIP?
# res PART... -> the summed minimum times of those parts that SUITE_SKIP does not skip
res() {
  local t=0 p
  for p in "$@"; do skipped "$p" || t=$(( t + ${MIN_S[$p]:-0} )); done
  echo $t
}

left() { echo $(( BUDGET - ($(date +%s) - START) )); }

# run_part NAME CAP RESERVE CMD...   (RESERVE: seconds kept back for the parts after this one)
run_part() {
  local name=$1 cap=$2 reserve=$3; shift 3
  if skipped "$name"; then
    printf '%s\tskipped\t0\tSUITE_SKIP\n' "$name" >> "$STATUS"
    echo "=== $name: skipped (SUITE_SKIP)"
    return 0
  fi
  local avail=$(( $(left) - reserve - 12 ))
  local t=$(( cap < avail ? cap : avail ))
  if [ "$t" -lt 20 ]; then
    printf '%s\tskipped\t0\tno time left (%ss)\n' "$name" "$(left)" >> "$STATUS"
    echo "=== $name: skipped, $(left)s left"
    return 0
  fi
  echo "=== $name (timeout ${t}s, $(left)s left): $*"
  local t0=$(date +%s)
  timeout -k 10 "$t" "$@" 2>&1 | tee "$OUTDIR/$name.log"
  local rc=${PIPESTATUS[0]}
  local dt=$(( $(date +%s) - t0 ))
  local note=""
  [ "$rc" = 124 ] || [ "$rc" = 137 ] && note="timed out after ${t}s"
  printf '%s\t%s\t%s\t%s\n' "$name" "$rc" "$dt" "$note" >> "$STATUS"
  echo "=== $name: rc=$rc in ${dt}s"
  return 0
}

{
  echo "suite start $(date -u +%FT%TZ); budget ${BUDGET}s; config $CONFIG; out $OUTDIR"
  nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv,noheader 2>/dev/null || echo "no nvidia-smi"
  git -C "$ROOT" rev-parse --short HEAD 2>/dev/null
} | tee "$OUTDIR/machine.txt"

# Reserves = the minimum times (MIN_S) of the essential parts still to come, less skipped ones.
# shellcheck disable=SC2086
run_part ceilings 75 "$(res train_step peer_train jax_latency peer_latency masks)" "$PY" bench/ceilings.py ${SUITE_CEIL_ARGS:-} --json "$OUTDIR/ceilings.json"

if [ -f bench/train_step.py ]; then
  # the other engineer's sharded step; one child per remat policy (--timeout is per child)
  if [ -n "${SUITE_TRAIN_STEP_ARGS:-}" ]; then
    read -r -a TS_ARGS <<< "$SUITE_TRAIN_STEP_ARGS"
  else
    TS_ARGS=(--config "$CONFIG" --remat "$REMAT" --batch "$SUITE_BATCH" --steps 10 --timeout 150
             --profile-steps "${SUITE_PROFILE_STEPS:-2}")
  fi
  run_part train_step "${SUITE_TRAIN_CAP:-240}" "$(res peer_train jax_latency peer_latency masks)" "$PY" bench/train_step.py "${TS_ARGS[@]}"
  # the fallback stands in for a train_step that ran and measured no policy, not for a skipped one
  if ! skipped train_step && ! grep -q '^BENCH_RESULT ' "$OUTDIR/train_step.log" 2>/dev/null; then
    run_part quick_step 180 "$(res peer_train jax_latency peer_latency masks)" "$PY" bench/quick_step.py --remat "$REMAT1" --batch "$SUITE_BATCH" --config "$CONFIG"
  fi
else
  run_part quick_step 210 "$(res peer_train jax_latency peer_latency masks)" "$PY" bench/quick_step.py --remat "$REMAT1" --batch "$SUITE_BATCH" --config "$CONFIG"
fi

# one back-to-back window for the eager peer (~0.5 s a step on an H100): two more would take
# ~22 s from the compiled peer's compile budget, and the 1.5x target is against the compiled one
run_part peer_train 100 "$(res jax_latency peer_latency masks)" "$PY" bench/peer_torch.py --config "$CONFIG" --mode train --batch "$SUITE_BATCH" \
  --steps "$STEPS" --back-to-back-windows 1 --json "$OUTDIR/peer_train.json"

run_part jax_latency "${SUITE_JAX_LAT_CAP:-150}" "$(res peer_latency masks)" "$PY" bench/policy_latency.py --config "$CONFIG" --batch "$LAT_BATCH" --iters "$ITERS" \
  --param-dtype "${SUITE_LAT_PARAM_DTYPES:-bfloat16}" --sampler "$JAX_SAMPLERS" --json "$OUTDIR/jax_latency.json" \
  ${SUITE_LAT_ARGS:-}

run_part peer_latency 75 "$(res masks)" "$PY" bench/peer_torch.py --config "$CONFIG" --mode latency --latency-batch "$LAT_BATCH" \
  --iters "$ITERS" --latency-sampler "$PEER_SAMPLERS" --json "$OUTDIR/peer_latency.json"

if [ -f bench/masks.py ]; then
  # its defaults are its GPU-host command (--rays 64,224 --batch 256,32); EGL for the GL reference
  export MUJOCO_GL=${MUJOCO_GL:-egl}
  # shellcheck disable=SC2086
  run_part masks "${SUITE_MASKS_CAP:-150}" 0 "$PY" bench/masks.py ${SUITE_MASKS_ARGS:-}
fi

if [ "${SUITE_CUDNN:-1}" = 1 ] && [ -f bench/train_step.py ]; then
  # the ViT's attention through cuDNN's fused kernel (model.vision.attention_impl=cudnn), the
  # suspect for the 17-18% MFU of the first scanned H100 run; the last SUITE_REMAT policy
  REMATN=${REMAT##*,}
  run_part train_step_cudnn 130 0 "$PY" bench/train_step.py --config "$CONFIG" --remat "$REMATN" \
    --batch "$SUITE_BATCH" --steps 10 --timeout 120 --profile-steps "${SUITE_PROFILE_STEPS:-2}" \
    model.vision.attention_impl=cudnn
fi

if [ "$COMPILE" != 0 ]; then
  L=$(left)
  if [ "$COMPILE" = 1 ] || [ "$L" -ge 150 ]; then
    run_part peer_train_compile $(( L - 20 )) 0 "$PY" bench/peer_torch.py --config "$CONFIG" --mode train \
      --batch "$SUITE_BATCH" --steps "$STEPS" --compile --no-eager --compile-budget $(( L - 80 > 30 ? L - 80 : 30 )) \
      --json "$OUTDIR/peer_train_compile.json"
  else
    printf 'peer_train_compile\tskipped\t0\tonly %ss left (needs 150)\n' "$L" >> "$STATUS"
  fi
  L=$(left)
  if [ "$COMPILE" = 1 ] || [ "$L" -ge 90 ]; then
    run_part peer_latency_compile $(( L - 15 )) 0 "$PY" bench/peer_torch.py --config "$CONFIG" --mode latency \
      --latency-batch "$LAT_BATCH" --iters "$ITERS" --latency-sampler "$PEER_SAMPLERS" \
      --compile --no-eager --compile-mode reduce-overhead \
      --compile-budget $(( L - 60 > 20 ? L - 60 : 20 )) --json "$OUTDIR/peer_latency_compile.json"
  else
    printf 'peer_latency_compile\tskipped\t0\tonly %ss left (needs 90)\n' "$L" >> "$STATUS"
  fi
fi

# last, so that it takes nothing from the parts above: the loader on this host's CPU (a small
# dataset generated first, masks on the CPU too), issue #7's "loader >= 3x the step's consumption"
L=$(left)
if [ -f bench/loader.py ] && { skipped loader || [ "$L" -ge 60 ]; }; then
  export MUJOCO_GL=${MUJOCO_GL:-egl}
  JAX_PLATFORMS=cpu run_part loader "${SUITE_LOADER_CAP:-120}" 0 "$PY" bench/loader.py --config "$CONFIG" \
    --batch "$SUITE_BATCH" --json "$OUTDIR/loader.json" ${SUITE_LOADER_ARGS:-}
elif [ -f bench/loader.py ]; then
  printf 'loader\tskipped\t0\tonly %ss left (needs 60)\n' "$L" >> "$STATUS"
fi

echo "suite parts done in $(( $(date +%s) - START ))s"
"$PY" - "$OUTDIR" "$CONFIG" <<'PYEOF' | tee "$OUTDIR/summary.md"
import json, os, re, sys
from pathlib import Path
out, config = Path(sys.argv[1]), sys.argv[2]
sys.path.insert(0, ".")
from bench.flops import decoder_tokens, peak_for, train_flops_per_sample, vision_tokens
from mw_jax.config import load_config

cfg = load_config(config)
def load(name):
    p = out / f"{name}.json"
    try:
        return json.loads(p.read_text())
    except Exception:
        return None
status = {}
for line in (out / "status.tsv").read_text().splitlines():
    parts = line.split("\t") + ["", "", ""]
    status[parts[0]] = (parts[1], parts[2], parts[3])
def st(name):
    if name not in status:
        return "not run"
    rc, dt, note = status[name]
    s = "ok" if rc == "0" else ("skipped" if rc == "skipped" else f"rc={rc}")
    return f"{s} {dt}s" + (f" ({note})" if note else "")
def f(x, fmt=".1f"):
    return "-" if x is None else format(x, fmt)
def _b2b_note(windows_s=None, repeat_s=None):
    """The back-to-back row's note: the windows whose median it is (or, from a JSON of before
    run 44's change, the one repeat after the figure)."""
    if windows_s and len(windows_s) == 1:
        return "one window of back-to-back steps, one synchronisation"
    if windows_s:
        return (f"median of {len(windows_s)} windows of back-to-back steps, each one synchronisation ("
                + ", ".join(f"{1e3 * w:.2f}" for w in windows_s) + " ms)")
    return "mean of the steps dispatched back to back" + (f"; repeated {1e3 * repeat_s:.2f} ms" if repeat_s else "")

ceil = (load("ceilings") or {}).get("results", {})
device, versions = None, {}
for name in ("jax_latency", "peer_train", "peer_latency"):
    d = load(name)
    if d:
        device = device or d.get("device")
        versions.update(d.get("versions", {}))
for r in ceil.values():
    device = device or r.get("device")
    versions.update(r.get("versions", {}))
peak, hbm = peak_for(device or "")
mm = {k: v.get("matmul_tflops") for k, v in ceil.items() if "error" not in v}

rows = []
timed = []  # (part, impl, variant, batch, median ms) of every timed row, for the ratios below
def add(part, impl, variant, batch, dtype, med, p90, sps, tflops, peak_gib, comp, stat):
    if med:
        timed.append((part, impl, variant, batch, med))
    mfu = f(100 * tflops / peak) if (tflops and peak) else "-"
    ref = mm.get(impl)
    mfu_m = f(100 * tflops / ref) if (tflops and ref) else "-"
    rows.append(f"| {part} | {impl} | {variant} | {batch} | {dtype} | {f(med, '.2f')} | {f(p90, '.2f')} | "
                f"{f(sps, '.2f')} | {f(tflops)} | {mfu} | {mfu_m} | {f(peak_gib, '.2f')} | {f(comp)} | {stat} |")

for k, r in ceil.items():
    if "error" in r:
        rows.append(f"| ceiling | {k} | | | | | | | | | | | | error: {r['error'][:120]} |")
        continue
    pct = f"{100 * r['matmul_tflops'] / peak:.0f}% of vendor peak; " if peak else ""
    rows.append(f"| ceiling: bf16 matmul {r['n']}^3 | {k} | | | bf16 | | | | {r['matmul_tflops']:.1f} | | | | | "
                f"{st('ceilings')}; {pct}copy {r['copy_tbps']:.2f} TB/s ({r['copy_kind']}"
                + (f"; {100 * r['copy_tbps'] / hbm:.0f}% of {hbm} TB/s" if hbm else "") + ") |")

tflop = train_flops_per_sample(cfg)
# mw_jax train step: quick_step's table (| remat | step s | samples/s | XLA TFLOP/s | MFU % | peak GiB | compile s | loss |)
for name in ("train_step", "train_step_cudnn", "quick_step"):
    log = out / f"{name}.log"
    if not log.exists():
        continue
    found = False
    if name == "quick_step":
        for line in log.read_text().splitlines():
            m = re.match(r"^\|\s*(none|full|dots)\s*\|(.*)\|\s*$", line)
            if m:
                c = [x.strip() for x in m.group(2).split("|")]
                step_s, sps = float(c[0]), float(c[1])
                add("train step", "jax", f"jit, remat={m.group(1)}", int(os.environ.get("SUITE_BATCH", 16)), "bf16 compute, fp32 params",
                    1e3 * step_s, None, sps, tflop * sps / 1e12, float(c[4]), float(c[5]),
                    f"{st(name)}; XLA-counted {c[2]} TFLOP/s; loss {c[6]}")
                found = True
    else:
        for line in log.read_text().splitlines():
            if not line.startswith("BENCH_RESULT "):
                continue
            r = json.loads(line[len("BENCH_RESULT "):])
            sps = r["samples_per_s"]
            label = f"train_step.py, remat={r['remat']}" + (", ViT attention cudnn" if name.endswith("cudnn") else "")
            dtype = r.get("dtype", "") + " compute, fp32 params"
            peak_gib = (r["peak_bytes"] / 2 ** 30) if r.get("peak_bytes") else None
            add("train step", "jax", label, r["batch"], dtype,
                1e3 * r["step_s"], None, sps, tflop * sps / 1e12, peak_gib, r["compile_s"],
                f"{st(name)}; " + (f"its MFU {100 * r['mfu']:.1f}% of its matmul {r['matmul_flops_per_s'] / 1e12:.0f} TFLOP/s"
                                   if "mfu" in r else f"its own matmul not measured ({r.get('cut', 'cut')})")
                + (f", HFU(XLA) {100 * r['hfu_xla']:.1f}%" if r.get("hfu_xla") else "") + f"; loss {r['loss']:.3f}")
            found = True
            if r.get("step_s_pipelined"):  # one block_until_ready after all the steps (train.py's rate)
                b2b = r["step_s_pipelined"]
                add("train step", "jax", label + ", back to back", r["batch"], dtype,
                    1e3 * b2b, None, r["batch"] / b2b, tflop * r["batch"] / b2b / 1e12, peak_gib, r["compile_s"],
                    _b2b_note(r.get("step_s_pipelined_windows"), r.get("step_s_pipelined_repeat"))
                    + f"; one step's dispatch {1e3 * r['dispatch_s']:.1f} ms")
            pr = r.get("profile") or {}
            if "busy_ms" in pr:  # --profile-steps: where the device time went (bench/xprof_summary.py)
                tot = pr["kernel_sum_ms"] or 1.0
                cls = ", ".join(f"{k} {100 * v / tot:.0f}%" for k, v in pr["by_class_ms"].items())
                comp = ", ".join(f"{k} {100 * v / tot:.0f}%" for k, v in list(pr["by_component_ms"].items())[:6])
                rows.append(f"| profile | jax | {label} | | | | | | | | | | | device busy {pr['busy_ms']:.1f} of "
                            f"{pr['window_ms']:.1f} ms/step (idle {100 * pr['idle_frac']:.1f}%); kernels: {cls}; "
                            f"components: {comp} |")
            elif pr:
                rows.append(f"| profile | jax | {label} | | | | | | | | | | | {str(pr.get('error'))[:200]} |")
        for line in log.read_text().splitlines():
            if "error:" in line and not line.startswith("BENCH_RESULT") and "error (below)" not in line:
                rows.append(f"| train step | jax | train_step.py | | | | | | | | | | | {line.strip()[:200]} |")
    if not found:
        rows.append(f"| train step | jax | {name} | | | | | | | | | | | {st(name)} |")

for name in ("peer_train", "peer_train_compile"):
    d = load(name)
    if not d:
        if name in status:
            rows.append(f"| train step | torch | {name} | | | | | | | | | | | {st(name)} |")
        continue
    for r in d["rows"]:
        add("train step", "torch", r["variant"], r["batch"], r["dtype"], r["step_ms"], r["p90_ms"],
            r["samples_per_s"], r["model_tflops"], r["peak_mem_gib"], r["first_step_s"],
            f"{st(name)}; loss {r['loss']:.3f}")
        if r.get("back_to_back_ms"):
            b2b = r["back_to_back_ms"]
            add("train step", "torch", r["variant"] + ", back to back", r["batch"], r["dtype"], b2b, None,
                r["batch"] / (b2b / 1e3), tflop * r["batch"] / (b2b / 1e3) / 1e12, r["peak_mem_gib"],
                r["first_step_s"], _b2b_note([w / 1e3 for w in r.get("back_to_back_windows_ms") or []]))
    for n in d.get("notes", []):
        rows.append(f"| train step | torch | note | | | | | | | | | | | {n[:200]} |")

for name, impl in (("jax_latency", "jax"), ("peer_latency", "torch"), ("peer_latency_compile", "torch")):
    d = load(name)
    if not d:
        if name in status:
            rows.append(f"| latency | {impl} | {name} | | | | | | | | | | | {st(name)} |")
        continue
    for r in d["rows"]:
        # mw_jax: the sampling program's own memory (XLA's analysis); the device's lifetime peak
        # also holds the jitted init's float32 temporaries, where the peer resets its peak per row
        mem, note = r["peak_mem_gib"], st(name)
        if impl == "jax" and r.get("program_gib") is not None:
            mem, note = r["program_gib"], note + "; memory: the program's (XLA memory analysis)"
        add("latency obs->chunk", impl, r["variant"], r["batch"], r["dtype"], r["median_ms"], r["p90_ms"],
            r["batch"] / (r["median_ms"] / 1e3), r["model_tflops"], mem,
            r.get("compile_s", r.get("first_call_s")), note)
    for n in d.get("notes", []):
        rows.append(f"| latency | {impl} | note | | | | | | | | | | | {n[:200]} |")

if "masks" in status:
    log = out / "masks.log"
    last = [l for l in log.read_text().splitlines() if l.strip()][-1:] if log.exists() else []
    text = log.read_text().splitlines() if log.exists() else []
    hdr = next((i for i, l in enumerate(text) if l.startswith("| device | rays")), None)
    cols = [c.strip() for c in text[hdr].strip("|").split("|")] if hdr is not None else []
    body = [l for l in text[hdr + 2:] if l.startswith("|")] if hdr is not None else []
    for l in body:  # its own table, folded into the status column
        vals = [c.strip() for c in l.strip("|").split("|")]
        rows.append(f"| masks | jax | bench/masks.py | | | | | | | | | | | {st('masks')}; "
                    + "; ".join(f"{c} {v}" for c, v in zip(cols, vals)) + " |")
    if not body:
        tail = (last[0] if last else "").replace("|", "/")[:150]
        rows.append(f"| masks | jax | bench/masks.py | | | | | | | | | | | {st('masks')}; see masks.log; {tail} |")

ld = load("loader")
if ld:  # its samples/s against the fastest mw_jax train step's consumption (batch / step time)
    steps = [(med, b) for part, impl, _, b, med in timed if part == "train step" and impl == "jax"]
    ratio = ""
    if steps:
        med, b = min(steps)
        use = b / (med / 1e3)
        ratio = f"; {ld['samples_per_s'] / use:.0f}x the fastest mw_jax step's {use:.1f} samples/s"
    rows.append(f"| loader | numpy | bench/loader.py, {ld.get('cpus')} CPUs | {ld['batch']} | uint8 "
                f"{ld['image_size']} px | | | {ld['samples_per_s']:.0f} | | | | | {f(ld.get('generate_s'))} | "
                f"{st('loader')}; median of " + ", ".join(f"{x:.0f}" for x in ld["samples_per_s_all"])
                + f" samples/s{ratio} |")
elif "loader" in status:
    rows.append(f"| loader | numpy | bench/loader.py | | | | | | | | | | | {st('loader')}; see loader.log |")

print()
print(f"## mw_jax vs PyTorch peer — {device}")
print()
print("versions: " + ", ".join(f"{k} {v}" for k, v in sorted(versions.items())))
mt = (out / "machine.txt").read_text().strip().splitlines() if (out / "machine.txt").exists() else []
if len(mt) > 1:
    print("card (nvidia-smi): " + mt[1] + (f"; commit {mt[2]}" if len(mt) > 2 else ""))
print(f"config {config}: decoder tokens {decoder_tokens(cfg)}, vision tokens {vision_tokens(cfg)}; "
      f"train {tflop / 1e9:.0f} GFLOP/sample (bench/flops.py); vendor peak {peak} TFLOP/s bf16 dense, {hbm} TB/s")
print("MFU = analytic model FLOP/s / vendor dense bf16 peak; 'vs matmul' = / the measured bf16 matmul (ceilings) of the same framework.")
print("Latency samples/s = batch / median. compile s: mw_jax XLA compile; torch: first call (eager warm-up or torch.compile).")
print()
print("| part | impl | variant | batch | dtype | median ms | p90 ms | samples/s | model TFLOP/s | MFU % | MFU % vs matmul | peak GiB | compile / first s | status |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
print("\n".join(rows))

# mw_jax's fastest row against each peer row of the same part, batch and timing (a train step
# synchronised, or back to back): the peer's time over mw_jax's, > 1 where mw_jax is faster
ratios = []
for part in ("train step", "latency obs->chunk"):
    for b2b in (False, True):
        for batch in sorted({t[3] for t in timed if t[0] == part}, key=str):
            same = [t for t in timed if t[0] == part and t[3] == batch and t[2].endswith(", back to back") == b2b]
            ours = min((t for t in same if t[1] == "jax"), key=lambda t: t[4], default=None)
            if ours is None:
                continue
            for t in (t for t in same if t[1] == "torch"):
                ratios.append(f"| {part}{', back to back' if b2b else ''} | {batch} | {ours[2]} | {ours[4]:.2f} | "
                              f"{t[2]} | {t[4]:.2f} | {t[4] / ours[4]:.2f}x |")
if ratios:
    print()
    print("mw_jax's fastest row against each peer row (same part, batch and timing; the ratio is the peer's time over mw_jax's):")
    print()
    print("| part | batch | mw_jax | ms | peer | ms | ratio |")
    print("|---|---|---|---|---|---|---|")
    print("\n".join(ratios))
PYEOF
echo "logs and JSON in $OUTDIR${RETURN:+ (packed into $RETURN/suite.tgz)}; total $(( $(date +%s) - START ))s"
