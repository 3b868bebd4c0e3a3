"""Trace, lower and compile time of the sharded train step (and its init), and XLA's estimate of
the step's memory, per layout (unrolled vs scanned) and remat policy.

    python bench/compile_time.py                          # full config, remat full, batch 16
    python bench/compile_time.py --config configs/small.py --scan true
    python bench/compile_time.py --scan true --remat dots,dots+decoder=none,none --skip-init

Compiles from abstract shapes (``jax.ShapeDtypeStruct``): no parameter is allocated, so the
full 2B-parameter step compiles on a 2-core CPU host as well as on a GPU. Each variant runs
in its own process (no cache shared between them). ``--remat`` items are bench/train_step.py's
(a policy, optionally with ``+tower=policy`` parts). The memory columns are the compiled step's
``memory_analysis()``: its arguments (parameters, optimizer state, batch) and its temporary
buffers, as the backend that compiled it plans them (a CPU plan is not a GPU's). Positional
``key=value`` overrides go to every variant. Prints a table last, with the device.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import time

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from bench.train_step import remat_items, remat_overrides  # noqa: E402  (stdlib-only at import)

TAG = "COMPILE_RESULT "


def child(config: str, scan: str, remat: str, batch: int, overrides=(), skip_init: bool = False) -> dict:
    import jax
    import jax.numpy as jnp

    from mw_jax import sharding as shd
    from mw_jax import training
    from mw_jax.config import load_config
    from mw_jax.policy import MotionWeavePolicy

    cfg = load_config(config, [*overrides, f"model.scan_layers={scan}", *remat_overrides(remat),
                               f"train.batch_size={batch}"])
    policy = MotionWeavePolicy(cfg)
    out = {"config": cfg.name, "scan_layers": cfg.model.scan_layers, "remat": remat, "batch": batch,
           "device": jax.devices()[0].device_kind, "jax": jax.__version__}
    t = time.perf_counter()
    ts = training.make_train_step(policy, cfg, shd.mesh_from_config(cfg.train))
    out["trace_shapes_s"] = time.perf_counter() - t
    if not skip_init:
        t = time.perf_counter()
        init_lowered = ts.init.lower(jax.ShapeDtypeStruct((2,), jnp.uint32))
        out["init_lower_s"] = time.perf_counter() - t
        t = time.perf_counter()
        init_lowered.compile()
        out["init_compile_s"] = time.perf_counter() - t
    host_batch = policy.fake_batch(batch, seed=0)
    batch_shapes = {k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=ts.batch_sharding) for k, v in host_batch.items()}
    t = time.perf_counter()
    lowered = ts.step.lower(ts.abstract_state(), batch_shapes)
    out["step_lower_s"] = time.perf_counter() - t
    out["step_stablehlo_chars"] = len(lowered.as_text())
    t = time.perf_counter()
    compiled = lowered.compile()
    out["step_compile_s"] = time.perf_counter() - t
    try:
        ma = compiled.memory_analysis()
        out["argument_bytes"] = int(ma.argument_size_in_bytes)
        out["temp_bytes"] = int(ma.temp_size_in_bytes)
    except Exception:  # noqa: BLE001 - not every backend reports it
        pass
    return out


def _f(r, key, fmt="{:.1f}"):
    return fmt.format(r[key]) if key in r else "-"


def _gib(r, key):
    return f"{r[key] / 2**30:.1f}" if key in r else "-"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/full.py")
    ap.add_argument("overrides", nargs="*", help="config overrides key=value, for every variant")
    ap.add_argument("--scan", default="false,true", help="model.scan_layers values to compare")
    ap.add_argument("--remat", default="full", help="comma-separated remat items (bench/train_step.py's --remat)")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--skip-init", action="store_true", help="compile the step only, not the init")
    ap.add_argument("--timeout", type=int, default=1200, help="seconds per variant")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        print(TAG + json.dumps(child(args.config, args.child, args.remat, args.batch, args.overrides,
                                     args.skip_init)), flush=True)
        return 0
    rows = []
    for scan in [s.strip() for s in args.scan.split(",") if s.strip()]:
        for remat in remat_items(args.remat):
            cmd = [sys.executable, __file__, "--config", args.config, "--remat", remat, "--batch", str(args.batch),
                   *(["--skip-init"] if args.skip_init else []), "--child", scan, *args.overrides]
            print(f"== scan_layers={scan} remat={remat}", file=sys.stderr, flush=True)
            try:
                p = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
                lines = [ln for ln in p.stdout.splitlines() if ln.startswith(TAG)]
                rows.append(json.loads(lines[-1][len(TAG):]) if lines else
                            {"scan_layers": scan, "remat": remat,
                             "error": (p.stderr.strip().splitlines() or ["?"])[-1]})
            except subprocess.TimeoutExpired:
                rows.append({"scan_layers": scan, "remat": remat, "error": f"timeout after {args.timeout} s"})
    ok = [r for r in rows if "error" not in r]
    head = ok[0] if ok else {}
    print(f"\nconfig {args.config} {' '.join(args.overrides)}, global batch {args.batch}; "
          f"device {head.get('device')}; jax {head.get('jax')}")
    print("| scan_layers | remat | trace shapes s | init lower s | init compile s | step lower s | "
          "step StableHLO chars | step compile s | step arguments GiB | step temp GiB (XLA plan) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['scan_layers']} | {r['remat']} | error: {r['error']} | | | | | | | |")
            continue
        print(f"| {r['scan_layers']} | {r['remat']} | {_f(r, 'trace_shapes_s')} | {_f(r, 'init_lower_s')} | "
              f"{_f(r, 'init_compile_s')} | {_f(r, 'step_lower_s')} | {r['step_stablehlo_chars'] / 1e6:.2f}M | "
              f"{_f(r, 'step_compile_s')} | {_gib(r, 'argument_bytes')} | {_gib(r, 'temp_bytes')} |")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
