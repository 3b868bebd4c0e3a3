#!/usr/bin/env bash
# The mw_jax-only subset of bench/suite.sh for a short GPU lease (~330 s): ceilings, the
# full-size train step (remat=full), policy latency at batch 1 and 25, and the arm masks.
# No PyTorch peer. Each part under its own timeout; the logs are packed into
# $OUT/short.tgz every 10 s, so a lease cut short still returns what had finished.
#
#   OUT=dir bash bench/short.sh
set -u
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
PY=${PYTHON:-python3}
S=$(mktemp -d /tmp/mw_short.XXXXXX)
OUT=${OUT:-$S}
parts() {
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > $S/machine.txt 2>&1
  git rev-parse --short HEAD >> $S/machine.txt 2>/dev/null
  timeout 45 $PY bench/ceilings.py --json $S/ceilings.json > $S/ceilings.log 2>&1
  timeout 150 $PY bench/train_step.py --config configs/full.py --remat full --batch 16 --steps 10 \
    --timeout 140 > $S/train_step.log 2>&1
  timeout 80 $PY bench/policy_latency.py --config full --batch 1,25 --iters 30 --param-dtype bfloat16 \
    --json $S/jax_latency.json > $S/jax_latency.log 2>&1
  MUJOCO_GL=${MUJOCO_GL:-egl} timeout 60 $PY bench/masks.py > $S/masks.log 2>&1
}
parts & P=$!
while kill -0 $P 2>/dev/null; do sleep 10; tar czf "$OUT/short.tgz" -C "$S" . 2>/dev/null; done
tar czf "$OUT/short.tgz" -C "$S" .
for f in machine.txt ceilings.log train_step.log jax_latency.log masks.log; do
  echo "=== $f"; tail -n 25 "$S/$f" 2>/dev/null
done
