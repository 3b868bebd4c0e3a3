#!/usr/bin/env bash
# What the GPU runs so far still lack, for a short GPU lease, most wanted first, so a lease that
# ends early still returns the first parts (~800 s in all, by the parts' times so far; the part
# timeouts add up to 910 s, so one 10-minute call cuts the last parts: pick them with SHORT_PARTS):
#   1. masks: arm masks (bench/masks.py defaults: 64 and 224 rays against MuJoCo GL on the same
#      machine; the precomputed-triangle kernel, new since the 4-minute compile of session 6);
#      first because it is what issue #4 still lacks
#   2. cudnn: the full-size train step, remat=dots, with the ViT's attention through cuDNN
#      (model.vision.attention_impl=cudnn, odd length padded since session 6) and a 2-step profile
#   2b. pallas: the same step with JAX's Pallas (Triton) flash attention in the ViT
#      (model.vision.attention_impl=pallas, eighth session), the fallback should cuDNN refuse again
#   3. graphs: policy latency with cuDNN attention and XLA command buffers (CUDA graphs) also
#      around while loops (--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL), batch 1 and 25
#   4. unscanned: policy latency with cuDNN attention and the towers unrolled
#      (model.scan_layers=false): no while loop over layers, so XLA's default command buffers
#      capture each tower whole; the other candidate fix for the batch-1 gap to the compiled peer
#   4b. unrolled: policy latency with cuDNN attention, the ten Euler steps and the DiT's 12 blocks
#      unrolled (model.euler_unroll=true model.dit.scan_unroll=12; same params, towers still
#      scanned), with --breakdown and a 3-call profile: the DiT alone out of any loop, so XLA's
#      default command buffers can capture its ~1300 small kernels. Not in the default parts
#   4c. unrolled_all: as 4b, and the towers' scans unrolled too (model.scan_unroll=28): no while
#      loop left in the program at all, compiled with --xla_gpu_autotune_level=0 (the autotuner is
#      what kept the unscanned towers' compile over 120 s; SHORT_AUTOTUNE_LEVEL sets it). Not in
#      the default parts; compare its rows with the latency part's only at the same autotune level
#   5. step: the train step with XLA attention and a 2-step profile (the per-component split)
#   6. latency: policy latency with cuDNN attention, default command buffers, with --breakdown
#      (the encoder alone, so the ten DiT steps' share of the batch-1 time shows) and a 3-call
#      profile per row (device idle share = launch cost; time by component); both samplers:
#      the DiT conditioned once for all ten steps (hoisted, the default since the eleventh
#      session) and the whole velocity at every step (stepwise; its adaLN is one stacked product
#      a step, where the program measured before ran 12)
#   0. options: the step options of the tenth session (docs/TRAINING.md, "Step options"), each
#      against remat=dots in the same call. options_step: --remat
#      dots,dots+decoder=none,dots_attn,dots_attn+decoder=none (the thirteenth session's tower mix:
#      the decoder's activations kept; SHORT_OPTIONS_REMAT sets the list; four children of ~75 s,
#      cuDNN ViT attention). On a card of 120 GB or more (an H200) the list is
#      dots,none,dots+decoder=none,dots+vision=none instead: by XLA's CPU estimate scaled as the
#      H100 dots step measured (0.53x), no remat needs ~76 GiB of buffers and the ViT kept ~60,
#      plus the 22.3 GiB of parameters and moments, too much for 80 GB and not for 141.
#      options_cast: --remat dots,dots_attn with train.mu_dtype=bfloat16
#      train.cast_params=bf16_kernels. options_tests: tests/test_remat_attention.py,
#      test_attention_impl.py, test_decoder_attention.py, test_dit_kernels.py, test_bf16_error.py and
#      test_vision_options.py on the GPU's jax (GPU-only
#      cuDNN/Pallas checks cover the tower padding and the decoder's packed rows; the fused-kernel
#      policy matches jax internals by name). Not in the default parts: SHORT_PARTS=options
#   0b. decoder_cudnn: the train step (remat=dots, 2-step profile) and policy latency with the
#      decoder's attention through cuDNN's fused causal kernel as well as the ViT's
#      (model.decoder.attention_impl=cudnn, seventeenth session: the rows are packed so that
#      is_causal is the mask). The step's baseline is the cudnn part, so run
#      SHORT_PARTS="decoder_cudnn cudnn" (~400 s); the latency rows' is the latency part's
#      hoisted rows on the same machine. Not in the default parts
#   0c. best: the fastest train step of run 19 (H200, nineteenth session: 220.4 ms, remat=dots_attn,
#      cuDNN attention in both towers, train.mu_dtype=bfloat16; 20 steps, 2-step profile). ~90 s.
#      (Until the twenty-first session it had a second row with
#      --xla_gpu_enable_dynamic_slice_fusion=true; jaxlib 0.11.2 has that on by default, which its
#      dumped debug options show, so run 19 already ran with it and the row was a repeat)
#   0d. best_latency: the fastest policy of run 19 (14.36 / 95.59 ms at batch 1 / 25: cuDNN in both
#      towers, the Euler loop and the DiT's blocks unrolled; 3-call profile). ~80 s.
#      Not in the default parts: SHORT_PARTS="best_latency best"
#   0e. best_cast: part best with train.cast_params=bf16_kernels (the twenty-first
#      session): the kernels cast to bfloat16 once per step, before the towers' scans, so each
#      layer reads a bfloat16 slice instead of casting its float32 one in the forward and again
#      in the rematerialised forward. ~80 s. Not in the default parts. The deviceless GPU compile
#      (bench/gpu_aot.py) has XLA copy those bfloat16 slices out by memcpy: 2292 async memcpys a
#      step (24.4 GB) against part best's 800 (14.6 GB), for 1549 fewer cast fusions
#   0f. best_optax: part best with optax's own scale_by_adam (TRAIN_STEP_ADAM=optax), the A/B of
#      the twenty-second session's training.scale_by_adam_stored_mu, which part best now runs: its
#      update reads the stored bfloat16 moment, so XLA no longer copies the 4.0 GB of moments at
#      the step's entry (bench/hlo_copies.py on CPU: 182 -> 64 copies). ~80 s. Not in the default
#      parts: SHORT_PARTS="best best_optax"
#   0g. best_unrolled: part best with the towers' and the DiT's scans unrolled (model.scan_unroll=28
#      model.dit.scan_unroll=12: the same params, no while loop). The twenty-fourth session's
#      deviceless GPU compile of the step (bench/gpu_aot.py, jax 0.11.2, H200 target) has 4051
#      launches against the scanned step's 7425, none of its 800 async memcpys (13.4 GB a step of
#      remat residuals copied into their stacks), and 32.3 GiB of temporaries against 20.2 (the
#      scanned step's 20.2 + 18.6 GiB of arguments is run 19's measured 38.9 GiB peak). Its compile
#      took 249-367 s there against the scanned one's 90, so the part allows 330 s; no profile. By
#      bench/hlo_traffic.py on those compiles (twenty-fifth session) it moves 263.8 GB a step through
#      HBM against the scanned step's 379.2, with the closed-form GELU backward of 98d15cc, which
#      also brings its temporaries to 26.3 GiB. Not in the default parts; SHORT_PARTS="best
#      best_unrolled" is the A/B on one machine. Since run 35 it profiles 2 steps (its first
#      profile: AdamW 38.6 ms a step against the scanned step's 15.2, the gradient stacks'
#      concatenates fused into the update), and since 78f11b8 its gradients pass an
#      optimisation barrier first (training.stacks_unrolled_grads)
#   0g'. best_unrolled_nobarrier: part best_unrolled without that barrier
#      (TRAIN_STEP_GRADS_BARRIER=off; no profile): SHORT_PARTS="best_unrolled best_unrolled_nobarrier"
#      times what the barrier does on one machine. Not in the default parts
#   0g''. best_unrolled_per_layer: part best_unrolled with train.state_layout=per_layer (the
#      thirty-sixth session): the towers' parameters and moments held one array per layer, so the
#      gradients have no stack to concatenate and need no barrier (run 36's profile of
#      best_unrolled: those concatenates ~8 ms a step). 2-step profile. Not in the default parts:
#      SHORT_PARTS="best_unrolled best_unrolled_per_layer" is its A/B on one machine
#   0g'''. best_unrolled_bf16_grads: part best_unrolled with train.cast_params=bf16_kernels_and_grads
#      (the thirty-seventh session): the kernels cast once a step and their gradients kept bfloat16,
#      so the barrier's gradient stacks and AdamW's reads of them are half the bytes. No profile.
#      Not in the default parts. best_unrolled_per_layer_bf16_grads: the same with the per-layer
#      state (part best_unrolled_per_layer's), whose gradients need no stack at all.
#      best_unrolled_per_layer_kept (the thirty-eighth session): part best_unrolled_per_layer with
#      train.cast_params=bf16_kernels_kept, the bfloat16 copies kept in the state and written by
#      the update, so no step casts its masters (248.7 GB a step in the deviceless compile,
#      against 273.1 stacked and 254.4 per-layer). No profile. Not in the default parts.
#      best_unrolled_per_layer_kept_triton (the fortieth session): that part with
#      --xla_gpu_experimental_enable_fusion_block_level_rewriter=true, XLA's Triton emitter for
#      the loop and reduction fusions (norms, bias gradients, AdamW) in place of its native ones:
#      SHORT_PARTS="best_unrolled_per_layer_kept best_unrolled_per_layer_kept_triton" is its A/B
#      (run 42, one H200: 3.3 ms slower both ways, 183.2 against 179.9 ms back to back)
#      best_unrolled_per_layer_kept_vit (the forty-first session): that part with the ViT's
#      LayerNorm gradient from saved statistics and its q/k/v as three products
#      (model.vision.norm_backward=saved_stats model.vision.qkv_product=separate; the same params
#      and gradients): 13.8 GB a step less outside the matmuls in the deviceless compile, 335
#      launches more. SHORT_PARTS="best_unrolled_per_layer_kept best_unrolled_per_layer_kept_vit"
#      is its A/B (run 42, one H200: 179.9 -> 175.9 ms back to back, 198.1 -> 191.0 synchronised)
#      fastest_profiled (the forty-second session): that part, the README's fastest step, with a
#      2-step profile after its timed steps (where its device time goes, by kernel class and
#      kernel; SHORT_KEEP_TRACES=1 keeps the trace). Not in the default parts
#      fastest_whole_norm (the forty-third session): part best_unrolled_per_layer_kept_vit with
#      the step's norms each one sum over every leaf (TRAIN_STEP_NORMS=whole), the program
#      before training.global_sum_of_squares: run 43's profile had the token embedding's AdamW
#      fusion unvectorised (its norm's rows 13383 long), 3.54 ms a step on an H100, and ~970
#      launches a step that end each leaf's sum.
#      SHORT_PARTS="fastest_whole_norm fastest_profiled" is the A/B. Not in the default parts
#   0h. best_latency_unrolled: part best_latency with the towers unrolled too (model.scan_unroll=28)
#      at XLA's default autotuning (unrolled_all sets level 0): the deviceless compile has none of
#      the 540 async memcpys (3.2 GB a call at batch 1) that slice the towers' stacked weights, the
#      590 MemcpyD2D of run 19's profile. 3-call profile. Not in the default parts
#   0i. best_latency_dit_cudnn: part best_latency_unrolled with cuDNN's fused attention in the DiT's
#      blocks too (model.dit.attention_impl=cudnn, twenty-sixth session). With the DiT's two-pass
#      LayerNorm and one q/k/v product (both now the model's, no setting) the deviceless H200
#      compile of the ten DiT steps alone launches 1281 kernels a call at batch 1 against 2155
#      before, and the whole call 1964 against 2911 (docs/PERFORMANCE.md, "The DiT's launches, and
#      the GELU's forward"). 3-call profile. Not in the default parts;
#      SHORT_PARTS="best_latency_dit_cudnn best_latency" puts it beside the scanned-tower policy
# Ninth session (H100, 2026-12-16): masks, cudnn, pallas and graphs ran (docs/PERFORMANCE.md, run 9;
# docs/PERFORMANCE_LOG.md, ninth session);
# unscanned did not compile within 120 s, so its timeout is SHORT_UNSCANNED_TIMEOUT (default 300).
# No PyTorch peer (its rows are in docs/PERFORMANCE.md from the suite runs). Each part under
# its own timeout; the logs are packed into $OUT/short.tgz every 10 s, so a lease cut short
# still returns what had finished.
#
#   OUT=dir bash bench/short.sh          # SHORT_PARTS="masks cudnn pallas graphs unscanned step latency" picks parts
# and their order (first named, first run; "options" = options_step options_cast options_tests)
# CPU smoke test: SHORT_CONFIG=configs/tiny.py SHORT_BATCH=2 SHORT_LAT_BATCH=1,2 \
#   SHORT_MASKS_ARGS="--rays 16 --batch 8 --frames 8 --workers 1" bash bench/short.sh
# (on a CPU the cudnn parts refuse the float32 tiny config by name, as they should)
set -u
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export MUJOCO_GL=${MUJOCO_GL:-egl}
PY=${PYTHON:-python3}
S=$(mktemp -d /tmp/mw_short.XXXXXX)
OUT=${OUT:-$S}
PARTS=${SHORT_PARTS:-masks cudnn pallas graphs unscanned step latency}
CONFIG=${SHORT_CONFIG:-configs/full.py}
B=${SHORT_BATCH:-16}
# run 19's fastest settings (H200): the step at 220.4 ms, the policy at 14.36 / 95.59 ms (batch 1 / 25)
BEST_MODEL="model.vision.attention_impl=cudnn model.decoder.attention_impl=cudnn"
BEST_STEP="$BEST_MODEL train.mu_dtype=bfloat16"
# the unrolled parts' remat: none. Until 1654133 an unrolled tower's remat was merged away by
# XLA's CSE, so runs 33-40 timed the best_unrolled* parts with "dots_attn" and no recompute; the
# nearest program since is remat none (the deviceless H200 compile: 248.0 GB a step against
# 248.7; remat dots_attn, recomputing now, 267.1 GB and 8.3 GiB fewer temporaries; run 40)
UNROLLED_REMAT=none
# the kept-copies parts' step (best_unrolled_per_layer_kept and the parts built on it), and the
# ViT's two options (the README's fastest step is both)
KEPT_STEP="--remat $UNROLLED_REMAT --batch $B --steps 20 --timeout 325 $BEST_STEP model.scan_unroll=28
  model.dit.scan_unroll=12 train.state_layout=per_layer train.cast_params=bf16_kernels_kept"
VIT_OPTIONS="model.vision.norm_backward=saved_stats model.vision.qkv_product=separate"
BEST_LATENCY="$BEST_MODEL model.euler_unroll=true model.dit.scan_unroll=12"
# SHORT_KEEP_TRACES=1: the best parts keep their traces and compiled HLO (--profile-dir) under
# $S/traces, each packed as its part ends into $OUT/trace_NAME.tgz, for bench/xprof_summary.py offline
trace_args() {  # trace_args NAME: --profile-dir for part NAME when traces are kept
  [ "${SHORT_KEEP_TRACES:-0}" = 1 ] && echo "--profile-dir $S/traces/$1"
}
part() {  # part NAME TIMEOUT CMD...: run, log to $S/NAME.log, record rc and seconds
  local name=$1 t=$2; shift 2
  local t0=$(date +%s)
  timeout -k 10 "$t" "$@" > "$S/$name.log" 2>&1
  echo "$name rc=$? $(( $(date +%s) - t0 ))s" >> "$S/machine.txt"
  if [ -d "$S/traces/$name" ]; then  # its own archive, packed as the part ends: each returned file is capped
    tar czf "$OUT/trace_$name.tgz" -C "$S/traces" "$name" 2>/dev/null
    echo "trace $name: $(du -sh "$OUT/trace_$name.tgz" 2>/dev/null | cut -f1)" >> "$S/machine.txt"
  fi
}
options_remat() {  # options_step's --remat list: SHORT_OPTIONS_REMAT, else by the card's memory
  if [ -n "${SHORT_OPTIONS_REMAT:-}" ]; then echo "$SHORT_OPTIONS_REMAT"; return; fi
  local mib
  mib=$(nvidia-smi --query-gpu=memory.total --format=csv,noheader,nounits 2>/dev/null | head -n 1)
  if [ "${mib:-0}" -ge 120000 ] 2>/dev/null; then  # an H200 (141 GB): no remat fits there
    echo "dots,none,dots+decoder=none,dots+vision=none"
  else
    echo "dots,dots+decoder=none,dots_attn,dots_attn+decoder=none"
  fi
}
profiled_step() {  # profiled_step NAME OVERRIDE...: the train step, remat=dots, with a 2-step profile
  local name=$1; shift
  part "$name" 150 "$PY" bench/train_step.py --config "$CONFIG" --remat dots \
    --batch "$B" --steps 10 --profile-steps 2 --timeout 145 "$@"
}
run_part() {  # one part by name (the parts are run in the order SHORT_PARTS gives them)
  case $1 in
    options_step)
      part train_step_options 340 "$PY" bench/train_step.py --config "$CONFIG" \
        --remat "$(options_remat)" \
        --batch "$B" --steps 10 --timeout 160 model.vision.attention_impl=cudnn ;;
    options_cast)
      part train_step_options_cast 330 "$PY" bench/train_step.py --config "$CONFIG" --remat dots,dots_attn \
        --batch "$B" --steps 10 --timeout 160 model.vision.attention_impl=cudnn train.mu_dtype=bfloat16 train.cast_params=bf16_kernels ;;
    options_tests)
      # no -x, and -rf: run 34's -x stopped at the first failure and hid five more. 480 s: the
      # 47 tests took 216 s of pytest on one H200 (run 35) and did not finish in 240 s on another
      # (its log was test_remat_attention.log until run 42, after the first file); the 61 took
      # 316.8 s on run 43's H100, ran past 330 s, one test short, on run 44's, and took 394.9 s
      # on run 45's H200
      part options_tests 480 "$PY" -m pytest -q -rf tests/test_remat_attention.py tests/test_attention_impl.py \
        tests/test_decoder_attention.py tests/test_dit_kernels.py tests/test_bf16_error.py tests/test_vision_options.py ;;
    decoder_cudnn)
      profiled_step train_step_decoder_cudnn model.vision.attention_impl=cudnn model.decoder.attention_impl=cudnn
      part latency_decoder_cudnn 110 "$PY" bench/policy_latency.py --config "$CONFIG" --batch "${SHORT_LAT_BATCH:-1,25}" \
        --iters 30 --param-dtype bfloat16 --json "$S/latency_decoder_cudnn.json" model.vision.attention_impl=cudnn \
        model.decoder.attention_impl=cudnn ;;
    masks)
      part masks 140 "$PY" bench/masks.py ${SHORT_MASKS_ARGS:-} ;;
    cudnn)
      profiled_step train_step_cudnn model.vision.attention_impl=cudnn ;;
    pallas)
      profiled_step train_step_pallas model.vision.attention_impl=pallas ;;
    graphs)
      XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL" \
        part latency_graphs 100 "$PY" bench/policy_latency.py --config "$CONFIG" --batch "${SHORT_LAT_BATCH:-1,25}" \
        --iters 30 --param-dtype bfloat16 --json "$S/latency_graphs.json" model.vision.attention_impl=cudnn ;;
    unscanned)
      part latency_unscanned "${SHORT_UNSCANNED_TIMEOUT:-300}" "$PY" bench/policy_latency.py --config "$CONFIG" \
        --batch "${SHORT_LAT_BATCH:-1,25}" --iters 30 --param-dtype bfloat16 --json "$S/latency_unscanned.json" \
        model.vision.attention_impl=cudnn model.scan_layers=false ;;
    unrolled)
      part latency_unrolled "${SHORT_UNROLLED_TIMEOUT:-240}" "$PY" bench/policy_latency.py --config "$CONFIG" \
        --batch "${SHORT_LAT_BATCH:-1,25}" --iters 30 --param-dtype bfloat16 --breakdown --profile-calls 3 \
        --json "$S/latency_unrolled.json" model.vision.attention_impl=cudnn model.euler_unroll=true model.dit.scan_unroll=12 ;;
    unrolled_all)
      XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_autotune_level=${SHORT_AUTOTUNE_LEVEL:-0}" \
        part latency_unrolled_all "${SHORT_UNROLLED_TIMEOUT:-240}" "$PY" bench/policy_latency.py --config "$CONFIG" \
        --batch "${SHORT_LAT_BATCH:-1,25}" --iters 30 --param-dtype bfloat16 --breakdown \
        --json "$S/latency_unrolled_all.json" model.vision.attention_impl=cudnn model.euler_unroll=true \
        model.dit.scan_unroll=12 model.scan_unroll=28 ;;
    step)
      profiled_step train_step ;;
    latency)
      part latency_cudnn 240 "$PY" bench/policy_latency.py --config "$CONFIG" --batch "${SHORT_LAT_BATCH:-1,25}" --iters 30 \
        --param-dtype bfloat16 --breakdown --profile-calls 3 --sampler hoisted,stepwise --json "$S/latency_cudnn.json" model.vision.attention_impl=cudnn ;;
    best)  # the fastest step of run 19
      part train_step_best 150 "$PY" bench/train_step.py --config "$CONFIG" --remat dots_attn --batch "$B" \
        --steps 20 --profile-steps 2 --timeout 145 $(trace_args train_step_best) $BEST_STEP ;;
    best_optax)  # part best with optax's own scale_by_adam: the A/B of scale_by_adam_stored_mu
      TRAIN_STEP_ADAM=optax part train_step_best_optax 150 "$PY" bench/train_step.py --config "$CONFIG" \
        --remat dots_attn --batch "$B" --steps 20 --timeout 145 $BEST_STEP ;;
    best_unrolled)  # part best, no while loop: the towers' and the DiT's scans unrolled (same params)
      part train_step_best_unrolled 330 "$PY" bench/train_step.py --config "$CONFIG" --remat $UNROLLED_REMAT --batch "$B" \
        --steps 20 --profile-steps 2 --timeout 325 $(trace_args train_step_best_unrolled) $BEST_STEP model.scan_unroll=28 model.dit.scan_unroll=12 ;;
    best_unrolled_nobarrier)  # part best_unrolled without its gradients' optimisation barrier: its A/B
      TRAIN_STEP_GRADS_BARRIER=off part train_step_best_unrolled_nobarrier 330 "$PY" bench/train_step.py \
        --config "$CONFIG" --remat $UNROLLED_REMAT --batch "$B" --steps 20 --timeout 325 \
        $BEST_STEP model.scan_unroll=28 model.dit.scan_unroll=12 ;;
    best_unrolled_per_layer)  # part best_unrolled with the state one array per layer: no gradient stacks
      part train_step_best_unrolled_per_layer 330 "$PY" bench/train_step.py --config "$CONFIG" --remat $UNROLLED_REMAT \
        --batch "$B" --steps 20 --profile-steps 2 --timeout 325 $(trace_args train_step_best_unrolled_per_layer) \
        $BEST_STEP model.scan_unroll=28 model.dit.scan_unroll=12 train.state_layout=per_layer ;;
    best_unrolled_bf16_grads)  # part best_unrolled with bfloat16 kernel gradients
      part train_step_best_unrolled_bf16_grads 330 "$PY" bench/train_step.py --config "$CONFIG" --remat $UNROLLED_REMAT \
        --batch "$B" --steps 20 --timeout 325 $BEST_STEP model.scan_unroll=28 model.dit.scan_unroll=12 \
        train.cast_params=bf16_kernels_and_grads ;;
    best_unrolled_per_layer_bf16_grads)  # both: per-layer state, bfloat16 kernel gradients
      part train_step_best_unrolled_per_layer_bf16_grads 330 "$PY" bench/train_step.py --config "$CONFIG" \
        --remat $UNROLLED_REMAT --batch "$B" --steps 20 --timeout 325 $BEST_STEP model.scan_unroll=28 \
        model.dit.scan_unroll=12 train.state_layout=per_layer train.cast_params=bf16_kernels_and_grads ;;
    best_unrolled_per_layer_kept)  # per-layer state, the bfloat16 copies kept between steps
      part train_step_best_unrolled_per_layer_kept 330 "$PY" bench/train_step.py --config "$CONFIG" $KEPT_STEP ;;
    best_unrolled_per_layer_kept_triton)  # that part with XLA's Triton block-level fusions
      # (fortieth session: in the deviceless H200 compile, jax 0.10.2, 2206 of the step's native
      # loop and reduction fusions become Triton fusions; the same 5073 launches and 248.0 GB)
      XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_experimental_enable_fusion_block_level_rewriter=true" \
        part train_step_best_unrolled_per_layer_kept_triton 330 "$PY" bench/train_step.py --config "$CONFIG" $KEPT_STEP ;;
    best_unrolled_per_layer_kept_vit)  # that part with the ViT's LayerNorm VJP and three q/k/v products
      part train_step_best_unrolled_per_layer_kept_vit 330 "$PY" bench/train_step.py --config "$CONFIG" \
        $KEPT_STEP $VIT_OPTIONS ;;
    fastest_profiled)  # the README's fastest step (part best_unrolled_per_layer_kept_vit), a 2-step profile
      part train_step_fastest_profiled 330 "$PY" bench/train_step.py --config "$CONFIG" \
        $KEPT_STEP $VIT_OPTIONS --profile-steps 2 $(trace_args train_step_fastest_profiled) ;;
    fastest_whole_norm)  # part best_unrolled_per_layer_kept_vit, the norms by whole leaves: the A/B
      # of training.global_sum_of_squares (run 43: the embedding's update unvectorised, 3.54 ms)
      TRAIN_STEP_NORMS=whole part train_step_fastest_whole_norm 330 "$PY" bench/train_step.py \
        --config "$CONFIG" $KEPT_STEP $VIT_OPTIONS ;;
    best_latency_unrolled)  # part best_latency with the towers unrolled too, default autotuning
      part latency_best_unrolled 300 "$PY" bench/policy_latency.py --config "$CONFIG" --batch "${SHORT_LAT_BATCH:-1,25}" \
        --iters 30 --param-dtype bfloat16 --profile-calls 3 --json "$S/latency_best_unrolled.json" \
        $(trace_args latency_best_unrolled) $BEST_LATENCY model.scan_unroll=28 ;;
    best_latency_dit_cudnn)  # part best_latency_unrolled with the DiT's attention on cuDNN too
      part latency_best_dit_cudnn 300 "$PY" bench/policy_latency.py --config "$CONFIG" --batch "${SHORT_LAT_BATCH:-1,25}" \
        --iters 30 --param-dtype bfloat16 --profile-calls 3 --json "$S/latency_best_dit_cudnn.json" \
        $(trace_args latency_best_dit_cudnn) $BEST_LATENCY model.scan_unroll=28 model.dit.attention_impl=cudnn ;;
    best_cast)  # the fastest step of run 19 with the kernels cast to bfloat16 once per step, outside the scans
      part train_step_best_cast 150 "$PY" bench/train_step.py --config "$CONFIG" --remat dots_attn --batch "$B" \
        --steps 20 --timeout 145 $BEST_STEP train.cast_params=bf16_kernels ;;
    best_latency)  # the fastest policy of run 19
      part latency_best 140 "$PY" bench/policy_latency.py --config "$CONFIG" --batch "${SHORT_LAT_BATCH:-1,25}" \
        --iters 30 --param-dtype bfloat16 --profile-calls 3 --json "$S/latency_best.json" $(trace_args latency_best) \
        $BEST_LATENCY ;;
    options) run_part options_step; run_part options_cast; run_part options_tests ;;
    *) echo "short.sh: unknown part $1" >> "$S/machine.txt" ;;
  esac
}
parts() {
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$S/machine.txt" 2>&1
  git rev-parse --short HEAD >> "$S/machine.txt" 2>/dev/null
  date -u +%FT%TZ >> "$S/machine.txt"
  for p in $PARTS; do run_part "$p"; done
}
pack() {  # into a side file, then renamed: a call killed mid-write keeps the last whole archive
  tar czf "$OUT/short.tgz.part" -C "$S" --exclude ./traces . 2>/dev/null && mv -f "$OUT/short.tgz.part" "$OUT/short.tgz"
}
parts & P=$!
n=0  # polled every second, packed every 10: the call ends within a second of its last part
while kill -0 $P 2>/dev/null; do sleep 1; n=$(( n + 1 )); [ $(( n % 10 )) -ne 0 ] || pack; done
pack
cat "$S/machine.txt"
for log in "$S"/*.log; do  # every part's log, the same order as machine.txt's lines
  [ -f "$log" ] || continue
  echo "=== $(basename "$log" .log)"; grep -v '^BENCH_RESULT' "$log" | tail -n 40
done
