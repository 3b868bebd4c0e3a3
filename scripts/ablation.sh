#!/usr/bin/env bash
# Table 2 at small scale: the four variants on identical data, seeds, steps and batch.
#
#   bash scripts/ablation.sh [STEPS] [extra key=value overrides...]
#
# 1. generates the paper's dataset for configs/small.py if absent (6 tasks x 25 demos x 175 steps);
# 2. trains baseline, aimg_no_lmotion, aimg, aimg_hrc concurrently on one GPU (each process
#    gets a quarter of its memory; a small model leaves most of the card idle when alone);
# 3. evaluates each on the paper's protocol (25 episodes per task on the shared eval seeds,
#    175-step limit, replan every 2 steps) and prints the tables.
# Outputs: runs/ablation/<variant>/ (checkpoints, metrics.jsonl, eval/results.json, eval/table.md).
# VARIANTS="aimg aimg_hrc" limits the variants; EVAL_EPISODES overrides the 25 episodes;
# TRAIN_TIMEOUT / EVAL_TIMEOUT (seconds) bound each phase to fit a fixed lease: timeout's
# SIGTERM makes train.py finish its current step, save it and exit (timeout still returns 124,
# which is not a failure here), so RESUME=1 continues from exactly there; evaluation uses the
# newest step that every variant saved (they stop at different steps, so usually their last
# periodic train.save_every checkpoint, kept when train.keep_checkpoints >= 2; the tables
# name the step);
# one stopped by EVAL_TIMEOUT keeps the tasks it finished in eval/results.partial.json.
# DEADLINE=S sizes both phases to end S seconds after the start (after datagen, training gets
# what is left minus EVAL_RESERVE, default 150 s; evaluation the rest), for one fixed lease.
# PHASES="eval" evaluates existing runs only, resuming each from its results.partial.json
# (a second lease finishes what the first one's deadline cut off).
# RESUME=1 continues each variant's training from its last checkpoint (train.py --resume)
# instead of starting over: 3000 steps of four variants take ~580 s on an H100, so they need
# two calls, e.g. PHASES="data train" then, warm, RESUME=1 PHASES="train eval".
# Evaluation processes allocate GPU memory on demand (XLA_PYTHON_CLIENT_PREALLOCATE=false):
# four preallocating a quarter each, next to their workers' EGL renderers, left the fourth
# without memory for cuBLAS (H100, 2026-12-15: "failed to create cublas handle").
set -euo pipefail
cd "$(dirname "$0")/.."
steps=${1:-3000}; shift || true
variants=${VARIANTS:-"baseline aimg_no_lmotion aimg aimg_hrc"}
episodes=${EVAL_EPISODES:-25}
py=${PYTHON:-python3}
config=${CONFIG:-configs/small.py}
root=${ROOT:-runs/ablation}
# one persistent XLA cache for every process, beside the runs it serves: a resumed run (RESUME=1,
# a second call on the same machine) and a later evaluation call reuse what earlier processes
# compiled. H100, tenth session: the first 100 steps of four concurrent runs took ~140-200 s
# (0.5-0.7 steps/s) against ~19 s at the steady rate; resumed with this cache, ~10-20 s
case $root in /*) cache_default=$root/xla_cache ;; *) cache_default=$PWD/$root/xla_cache ;; esac
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$cache_default}
mkdir -p "$root"
n=$(echo $variants | wc -w)
cores=$(nproc)

phases=${PHASES:-"data train eval"}
frac=$(python3 -c "print(round(0.9 / $n, 3))")
t0=$(date +%s)
# phase_timeout EXPLICIT RESERVE MIN WHAT -> seconds for a phase: EXPLICIT if set; else what
# DEADLINE leaves minus RESERVE (refused below MIN); else 0 (no bound)
phase_timeout() {
  if [ -n "$1" ]; then echo "$1"
  elif [ -n "${DEADLINE:-}" ]; then
    local t=$(( DEADLINE - ($(date +%s) - t0) - $2 ))
    [ "$t" -ge "$3" ] || { echo "only ${t}s left for $4 before DEADLINE" >&2; return 1; }
    echo "$t"
  else echo 0; fi
}
fail=0

if [[ " $phases " == *" data "* ]]; then
  $py -m mw_jax.datagen --config $config data.workers=$(( cores > 2 ? cores - 1 : 1 )) "$@"
fi
t1=$(date +%s)
echo "datagen: $((t1 - t0)) s"

if [[ " $phases " == *" train "* ]]; then
  # the evaluation reserve (default 150 s) applies only when this call also evaluates, unless set
  reserve=${EVAL_RESERVE:-150}; [[ -n "${EVAL_RESERVE:-}" || " $phases " == *" eval "* ]] || reserve=10
  train_timeout=$(phase_timeout "${TRAIN_TIMEOUT:-}" "$reserve" 30 training) || exit 1
  echo "training: timeout ${train_timeout}s (0: none)"
  start_flag=--overwrite; [ "${RESUME:-0}" = 1 ] && start_flag=--resume
  pids=()
  for v in $variants; do
    [ $start_flag = --resume ] || : > $root/$v.train.log  # a fresh run starts a fresh log
    XLA_PYTHON_CLIENT_MEM_FRACTION=$frac timeout $train_timeout $py train.py --config $config:$v --workdir $root/$v \
      $start_flag --no-progress --no-datagen train.steps=$steps "$@" >> $root/$v.train.log 2>&1 &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait $p || { rc=$?; [ $rc -eq 124 ] || fail=1; }; done
  for v in $variants; do tail -n 3 $root/$v.train.log; done
  [ $fail -eq 0 ] || { echo "a training run failed; logs in $root/*.train.log" >&2; exit 1; }
fi
t2=$(date +%s)
echo "training ($n variants concurrently, $steps steps each): $((t2 - t1)) s"
[[ " $phases " == *" eval "* ]] || exit 0

# every variant is evaluated at the same step: the newest one all runs saved (the last
# step unless TRAIN_TIMEOUT stopped one of them between saves)
step=$($py - $root $variants <<'PYEOF'
import sys
from mw_jax.checkpoint import saved_steps
root, variants = sys.argv[1], sys.argv[2:]
common = set.intersection(*(set(saved_steps(f"{root}/{v}")) for v in variants))
if not common:
    sys.exit(f"no checkpoint step saved by all of {variants} under {root}")
print(max(common))
PYEOF
)
echo "evaluating every variant at step $step"
workers=$(( cores / n > 1 ? cores / n : 1 ))
eval_timeout=$(phase_timeout "${EVAL_TIMEOUT:-}" 10 20 evaluation) || exit 1
echo "evaluation: timeout ${eval_timeout}s (0: none), resuming finished tasks"
pids=()
for v in $variants; do
  done_step=$($py -c "import json,sys; print(json.load(open(sys.argv[1]))['source']['step'])" $root/$v/eval/results.json 2>/dev/null || true)
  if [ "$done_step" = "$step" ]; then echo "$v: evaluated at step $step already"; continue; fi
  XLA_PYTHON_CLIENT_PREALLOCATE=false XLA_PYTHON_CLIENT_MEM_FRACTION=$frac timeout $eval_timeout $py evaluate.py --checkpoint $root/$v --step $step --episodes $episodes \
    --workers $workers --video 1 --no-progress --resume --out $root/$v/eval >> $root/$v.eval.log 2>&1 &
  pids+=($!)
done
for p in "${pids[@]}"; do wait $p || { rc=$?; [ $rc -eq 124 ] || fail=1; }; done  # 124: EVAL_TIMEOUT, partial kept
t3=$(date +%s)
echo "evaluation: $((t3 - t2)) s"
for v in $variants; do
  echo "## $v"
  if [ -f $root/$v/eval/results.md ]; then cat $root/$v/eval/results.md
  elif [ -f $root/$v/eval/results.partial.json ]; then
    echo "(stopped by EVAL_TIMEOUT; finished tasks only)"
    $py -c "import json,sys; s=json.load(open(sys.argv[1]))['summary']; print({t: r['success_rate'] for t, r in s['per_task'].items()})" $root/$v/eval/results.partial.json
  else tail -n 20 $root/$v.eval.log; fi
done
[ $fail -eq 0 ] || { echo "an evaluation failed; logs in $root/*.eval.log" >&2; exit 1; }
echo "total: $((t3 - t0)) s"
