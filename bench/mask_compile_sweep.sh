#!/usr/bin/env bash
# Which setting the GPU compile time of the arm-mask render follows (docs/DATA.md): variants of
# bench/mask_compile.py in parallel, each under its own timeout (MASK_SWEEP_TIMEOUT, 150 s),
# logs and the optimised HLO of the default variant packed into $OUT/mask_sweep.tgz.
# It found the cause (H100, 2026-12-16; docs/DATA.md): with XLA's defaults every 64-ray,
# batch-256 variant passed 150 s, autotuning off compiled in 2.7 s. The renderer now turns
# autotuning off itself, so the variants below pass --xla-defaults to show XLA's behaviour,
# and "renderer" runs the renderer's own options.
#   OUT=dir bash bench/mask_compile_sweep.sh
set -u
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" MUJOCO_GL=${MUJOCO_GL:-egl}
export XLA_PYTHON_CLIENT_PREALLOCATE=false
PY=${PYTHON:-python3}
T=${MASK_SWEEP_TIMEOUT:-150}
S=$(mktemp -d /tmp/mw_masksweep.XXXXXX)
OUT=${OUT:-$S}
v() {  # v LABEL "XLA_FLAGS" ARGS...
  local label=$1 flags=$2; shift 2
  ( t0=$(date +%s); XLA_FLAGS="$flags" timeout -k 5 "$T" "$PY" bench/mask_compile.py --label "$label" "$@" \
      > "$S/$label.log" 2>&1; echo "$label rc=$? $(( $(date +%s) - t0 ))s" >> "$S/summary.txt" ) &
}
X=--xla-defaults
v renderer "" --rays 64 --batch 256
v default "--xla_dump_to=$S/dump_default --xla_dump_hlo_as_text" --rays 64 --batch 256 $X
v chunk8192 "" --rays 64 --batch 256 --max-elements 1099511627776 $X
v small "" --rays 16 --batch 8 $X
v batch1 "" --rays 64 --batch 1 $X
v fused "" --rays 64 --batch 256 --precompute 0 $X
v noopt "--xla_backend_optimization_level=0" --rays 64 --batch 256 $X
v autotune0 "--xla_gpu_autotune_level=0" --rays 64 --batch 256 $X
v rays224 "" --rays 224 --batch 32 $X
( while sleep 10; do tar czf "$OUT/mask_sweep.tgz" -C "$S" . 2>/dev/null; done ) & TP=$!
wait $(jobs -p | grep -v "^$TP$") 2>/dev/null
sleep 1; kill $TP 2>/dev/null
find "$S" -name '*.txt' -path '*dump*' ! -name '*after_optimizations*' -delete 2>/dev/null
tar czf "$OUT/mask_sweep.tgz" -C "$S" .
cat "$S/summary.txt"
grep -h '^MASK_COMPILE' "$S"/*.log
for f in "$S"/*.log; do echo "=== $f"; grep -v '^MASK_COMPILE' "$f" | tail -n 6; done
