"""Benchmark load_internvl on a full-size random InternVL3-2B checkpoint (not a test).

  python bench/convert_weights.py DIR [--shard-gb 2] [--keep]

1. Writes a random InternVL3-2B checkpoint in transformers' on-disk format to DIR (bf16
   safetensors, sharded with model.safetensors.index.json like the Hub's), generating one
   tensor at a time through ``export_internvl(get=...)``. Skipped if DIR already holds one.
2. Times ``load_internvl`` in fresh subprocesses (so each peak RSS is its own):
     convert-bf16   use_cache=False, dtype=bfloat16
     convert-fp32   use_cache=False, dtype=float32
     cache-write    first load with the default (safetensors) cache, bf16: convert + write
     cache-hit      second load, bf16: read the cache only
     orbax-write / orbax-hit   the same with cache_format="orbax" (with --orbax)
   and prints a table with the machine and the command. Peak RSS is the
   loading process's VmHWM (includes the Python/jax/numpy baseline, printed as "baseline").
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import resource
import shutil
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _rss_gb(field: str = "VmHWM") -> float:
    """Peak (VmHWM) or current (VmRSS) resident set of this process in GiB.

    /proc's VmHWM is per address space; ru_maxrss would also report the parent's peak, which
    Linux carries across fork+exec.
    """
    try:
        for line in open("/proc/self/status"):
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB


def write_checkpoint(out: pathlib.Path, shard_gb: float):
    import numpy as np

    from mw_jax.config import ModelConfig
    from mw_jax.weights import export_internvl

    from mw_jax.weights import expected_param_shapes

    m = ModelConfig()  # InternVL3-2B
    rng = np.random.default_rng(0)
    shapes = expected_param_shapes(m)

    def get(path):
        node = shapes
        for k in path:
            node = node[k]
        a = rng.standard_normal(node, dtype=np.float32)
        a *= 0.02
        return a

    t = time.perf_counter()
    export_internvl(None, m, out, dtype="bfloat16", max_shard_bytes=int(shard_gb * 2**30), get=get)
    return time.perf_counter() - t


def _child(mode: str, path: str, cache: str):
    import jax.numpy as jnp

    from mw_jax import weights as W

    base = _rss_gb("VmRSS")

    dtype = jnp.float32 if mode == "convert-fp32" else jnp.bfloat16
    t = time.perf_counter()
    if mode.startswith("convert"):
        cfg, params = W.load_internvl(path, dtype=dtype, use_cache=False)
    else:
        fmt = "orbax" if mode.startswith("orbax") else "safetensors"
        cfg, params = W.load_internvl(path, dtype=dtype, cache_dir=cache + "-" + fmt, cache_format=fmt)
    dt = time.perf_counter() - t
    import jax

    nbytes = sum(x.nbytes for x in jax.tree.leaves(params))
    print(json.dumps({"mode": mode, "seconds": dt, "peak_rss_gb": _rss_gb(), "baseline_rss_gb": base,
                      "params_gb": nbytes / 2**30, "stats": W.STATS}))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--shard-gb", type=float, default=2.0)
    ap.add_argument("--keep", action="store_true", help="keep the checkpoint and cache afterwards")
    ap.add_argument("--orbax", action="store_true", help="also time the orbax cache format")
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        return _child(*a.child)
    out = pathlib.Path(a.dir)
    if not (out / "model.safetensors.index.json").exists():
        print(f"writing random InternVL3-2B to {out} ...", flush=True)
        wt = write_checkpoint(out, a.shard_gb)
        print(f"  written in {wt:.1f} s", flush=True)
    files = sorted(out.glob("*.safetensors"))
    ckpt_gb = sum(f.stat().st_size for f in files) / 2**30
    cache = out / ".bench_cache"
    for fmt in ("safetensors", "orbax"):
        shutil.rmtree(f"{cache}-{fmt}", ignore_errors=True)
    rows = []
    modes = ["convert-bf16", "convert-fp32", "cache-write", "cache-hit"]
    if a.orbax:
        modes += ["orbax-write", "orbax-hit"]
    for mode in modes:
        r = subprocess.run([sys.executable, __file__, a.dir, "--child", mode, str(out), str(cache)],
                           capture_output=True, text=True, cwd=ROOT)
        if r.returncode:
            print(r.stdout, r.stderr)
            raise SystemExit(f"{mode} failed")
        rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    print(f"\nmachine: {cpu}, {os.cpu_count()} cores, {mem:.0f} GiB RAM, {platform.platform()}")
    print(f"command: {sys.executable} {' '.join(sys.argv)}  (cwd {ROOT})")
    print(f"checkpoint: {len(files)} bf16 shards, {ckpt_gb:.2f} GiB")
    print(f"\n| mode | seconds | peak RSS GiB | baseline RSS GiB | params GiB | peak RSS / checkpoint |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['mode']} | {r['seconds']:.1f} | {r['peak_rss_gb']:.2f} | {r['baseline_rss_gb']:.2f} | "
              f"{r['params_gb']:.2f} | {r['peak_rss_gb'] / ckpt_gb:.2f}x |")
    if not a.keep:
        for fmt in ("safetensors", "orbax"):
            shutil.rmtree(f"{cache}-{fmt}", ignore_errors=True)


if __name__ == "__main__":
    main()
