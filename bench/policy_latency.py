"""mw_jax policy latency: observation -> 4-action chunk (jitted MotionWeavePolicy.sample_actions).

  python bench/policy_latency.py [--config full] [--batch 1,25] [--iters 30] [--warmup 3]
                                 [--num-steps 10] [--dtype bfloat16] [--param-dtype bfloat16]
                                 [--breakdown] [--profile-calls N] [--profile-dir DIR]
                                 [--json PATH] [key=value ...]

One call = VLM forward once (InternViT on the 448 px resize, projector, Qwen2 over the
prompt + 4 action queries), AIMG, HRC, then ``--num-steps`` Euler steps of the DiT inside
one ``jax.lax.fori_loop``; everything is one XLA program. Parameters are created on the
device (``jax.jit(policy.init)``, cast to ``--param-dtype`` inside the same jit; comma
list: one set of rows per dtype; float32 = as trained, bfloat16 = as a bf16 export).
Peak memory is the process's high-water mark (parameters included) after each row. Inputs (fake_obs: uint8
224 px images, tokens, mask, proprio) are on the device before timing: host->device
copies, tokenisation and proprio normalisation are not in the numbers.

Timing: AOT-compiled (``.lower().compile()``, compile time reported separately), 3 warm-up
calls, then ``--iters`` calls each ended by ``block_until_ready``; median and p90.
``--breakdown`` also times the encoder alone (VLM + AIMG + HRC), so the DiT steps cost
about (total - encode). ``--profile-calls N`` then traces N more calls with jax.profiler and
prints where the device time goes (bench/xprof_summary.py, components by Flax scope): its
"idle" share of the window is the time the device waits between kernels, the launch cost.
"vendor bound ms" is the least time the call can take on the card by its vendor peaks
(bench/latency_bound.py), "x bound" the median over it; "-" on a card without known peaks.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from bench import latency_bound  # noqa: E402
from bench.flops import decoder_tokens, inference_flops_per_sample, peak_for, vision_tokens  # noqa: E402
from mw_jax.config import load_config  # noqa: E402
from mw_jax.policy import OBS_KEYS, MotionWeave, MotionWeavePolicy  # noqa: E402


from bench.ceilings import _pct  # noqa: E402


def versions() -> dict:
    import flax

    import jaxlib

    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "flax": flax.__version__,
            "python": platform.python_version()}


def time_calls(fn, args, iters, warmup):
    out = fn(*args)
    jax.block_until_ready(out)
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(iters):
        t = time.perf_counter()
        out = fn(*args)
        jax.block_until_ready(out)
        ts.append(time.perf_counter() - t)
    return ts, out


def cast_tree(params, dtype):
    """Floating leaves to ``dtype`` (inside the jitted init, so no float32 copy stays alive)."""
    dt = jnp.dtype(dtype)
    return jax.tree_util.tree_map(lambda x: x.astype(dt) if jnp.issubdtype(x.dtype, jnp.floating) else x, params)


def vendor_bound_ms(cfg, weights: dict, batch: int, num_steps: int, param_dtype: str,
                    device_kind: str) -> float | None:
    """The least time the call can take on this card by its vendor peaks (bench/latency_bound.py:
    model FLOPs at the bf16 matmul peak vs the weight bytes at the HBM peak), None if the card's
    peaks are unknown (a CPU)."""
    tflops, tbps = peak_for(device_kind)
    if tflops is None:
        return None
    return latency_bound.call_bound(cfg, weights, batch, num_steps, tflops, tbps,
                                    jnp.dtype(param_dtype).itemsize)["bound_ms"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="full")
    ap.add_argument("--batch", default="1,25")
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--num-steps", type=int, default=10)
    ap.add_argument("--dtype", default="bfloat16", help="compute dtype (model.dtype)")
    ap.add_argument("--param-dtype", default="bfloat16", help="comma list of float32, bfloat16")
    ap.add_argument("--breakdown", action="store_true", help="also time the encoder alone")
    ap.add_argument("--sampler", default="hoisted",
                    help="comma list: hoisted (the DiT conditioned once for all steps, the default) and/or "
                         "stepwise (the whole velocity at every step; its blocks' adaLN is one stacked product a step, "
                         "where before commit 4a1d1fc it was 12)")
    ap.add_argument("--profile-calls", type=int, default=0,
                    help="after timing each row, trace this many calls and summarise them; 0: no profile")
    ap.add_argument("--profile-dir", default=None, help="trace directory (default: a temporary one, removed)")
    ap.add_argument("--json", default=None)
    ap.add_argument("overrides", nargs="*", help="config overrides key=value")
    a = ap.parse_args(argv)
    cfg = load_config(a.config, [f"model.dtype={a.dtype}", *a.overrides])
    pol = MotionWeavePolicy(cfg)
    dev = jax.devices()[0]
    rep = {"script": "policy_latency", "device": dev.device_kind, "platform": dev.platform,
           "versions": versions(), "config": cfg.name, "command": " ".join(sys.argv), "rows": [], "notes": []}
    print(f"policy_latency: {dev.device_kind} ({dev.platform}); {json.dumps(rep['versions'])}; config {cfg.name}; "
          f"decoder tokens {decoder_tokens(cfg)}, vision tokens {vision_tokens(cfg)}; compute {a.dtype}", flush=True)
    sample = jax.jit(pol.sample_actions, static_argnames=("num_steps", "hoist_conditioning"))
    samplers = [x for x in a.sampler.split(",") if x]
    if not samplers or set(samplers) - {"hoisted", "stepwise"}:
        ap.error(f"--sampler takes hoisted and/or stepwise, got {a.sampler!r}")
    encode = jax.jit(lambda p, o: pol.model.apply({"params": p}, o, method=MotionWeave.encode))
    flops = inference_flops_per_sample(cfg, a.num_steps)
    batches = [int(b) for b in a.batch.split(",") if b]
    weights = latency_bound.weight_params(latency_bound.param_shapes(cfg))
    pdtypes = [d for d in a.param_dtype.split(",") if d]
    for pd in pdtypes:
        t0 = time.perf_counter()
        params = jax.jit(lambda r, pd=pd: cast_tree(pol.init(r), pd))(jax.random.PRNGKey(0))
        jax.block_until_ready(params)
        print(f"init on device ({pd} params): {time.perf_counter() - t0:.1f}s", flush=True)
        encode_ms = {}
        for B, sampler in [(b, smp) for b in batches for smp in samplers]:
            obs = {k: jnp.asarray(v) for k, v in pol.fake_obs(B).items() if k in OBS_KEYS}
            rng = jax.random.PRNGKey(1)
            t0 = time.perf_counter()
            compiled = sample.lower(params, obs, rng, num_steps=a.num_steps,
                                    hoist_conditioning=sampler == "hoisted").compile()
            t_compile = time.perf_counter() - t0
            ts, out = time_calls(compiled, (params, obs, rng), a.iters, a.warmup)
            assert out.shape == (B, cfg.model.action_horizon, cfg.model.action_dim)
            assert bool(jnp.isfinite(out).all())
            med = statistics.median(ts)
            mem = (dev.memory_stats() or {}) if dev.platform != "cpu" else {}
            row = {"part": "latency", "impl": "jax", "variant": f"jit, {sampler}", "batch": B,
                   "seq_len": decoder_tokens(cfg), "vision_tokens": vision_tokens(cfg),
                   "dtype": f"{a.dtype} compute, {pd} params", "median_ms": 1e3 * med,
                   "p90_ms": 1e3 * _pct(ts, 0.9), "min_ms": 1e3 * min(ts), "iters": a.iters,
                   "num_steps": a.num_steps, "compile_s": t_compile,
                   "infer_gflop_per_sample": flops / 1e9, "model_tflops": flops * B / med / 1e12,
                   "peak_mem_gib": mem.get("peak_bytes_in_use", 0) / 2 ** 30 if mem else None,
                   "program_gib": _program_gib(compiled),
                   "vendor_bound_ms": vendor_bound_ms(cfg, weights, B, a.num_steps, pd, dev.device_kind)}
            if row["vendor_bound_ms"]:
                row["x_vendor_bound"] = row["median_ms"] / row["vendor_bound_ms"]
            if a.breakdown:
                if B not in encode_ms:  # one encoder program per batch, whatever the sampler
                    enc = encode.lower(params, obs).compile()
                    encode_ms[B] = 1e3 * statistics.median(time_calls(enc, (params, obs), a.iters, a.warmup)[0])
                row["encode_ms"] = encode_ms[B]
                row["dit_step_ms"] = (row["median_ms"] - row["encode_ms"]) / a.num_steps
            if a.profile_calls > 0:
                prof = profile_calls(compiled, (params, obs, rng), a.profile_calls,
                                     a.profile_dir and f"{a.profile_dir}/{pd}_b{B}_{sampler}",
                                     f"{pd} params, batch {B}, {sampler}")
                row["profile"] = {k: v for k, v in prof.items() if k != "top_kernels"}
            rep["rows"].append(row)
            print("row:", json.dumps(row), flush=True)
            if a.json:
                Path(a.json).write_text(json.dumps(rep, indent=1))
        del params
    print(format_table(rep))
    if a.json:
        Path(a.json).write_text(json.dumps(rep, indent=1))
    return rep


def profile_calls(compiled, args, n: int, trace_dir: str | None, label: str) -> dict:
    """Trace ``n`` calls of ``compiled``; the summary of bench/xprof_summary.py (printed)."""
    from bench import xprof_summary

    summary = xprof_summary.trace_calls(lambda: compiled(*args), n, compiled.as_text(), trace_dir, train=False)
    if "error" in summary:
        print(f"profile ({label}) failed: {summary['error']}", flush=True)
    else:
        print(f"profile ({label}), per call: " + xprof_summary.format_summary(summary), flush=True)
    summary.pop("xspace", None)
    return summary


def _program_gib(compiled) -> float | None:
    """What the compiled sampling program itself needs (XLA's memory analysis: parameters +
    observation + output + temporaries, less aliasing), unlike the device's lifetime peak,
    which also holds the jitted init's float32 temporaries (the H100 run: 8.52 GiB at batch 1
    and 25 alike)."""
    try:
        ma = compiled.memory_analysis()
        return (ma.argument_size_in_bytes + ma.output_size_in_bytes + ma.temp_size_in_bytes
                - ma.alias_size_in_bytes) / 2 ** 30
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None


def format_table(rep) -> str:
    v = rep["versions"]
    lines = [f"device {rep['device']}; jax {v['jax']}, flax {v['flax']}, python {v['python']}; config {rep['config']}",
             "", "| mw_jax latency | batch | seq (dec/vis) | dtype | median ms | p90 ms | model TFLOP/s | peak GiB | program GiB | compile s | encode ms | DiT step ms | vendor bound ms | x bound |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rep["rows"]:
        f = lambda k, fmt=".2f": "-" if r.get(k) is None else format(r[k], fmt)  # noqa: E731
        lines.append(f"| {r['variant']} | {r['batch']} | {r['seq_len']}/{r['vision_tokens']} | {r['dtype']} | "
                     f"{r['median_ms']:.2f} | {r['p90_ms']:.2f} | {r['model_tflops']:.2f} | {f('peak_mem_gib')} | {f('program_gib')} | "
                     f"{r['compile_s']:.1f} | {f('encode_ms')} | {f('dit_step_ms', '.3f')} | "
                     f"{f('vendor_bound_ms')} | {f('x_vendor_bound')} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
