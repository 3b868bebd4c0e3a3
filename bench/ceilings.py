"""Measured ceilings of the accelerator: bf16 matmul TFLOP/s and device-memory copy TB/s, in jax and torch.

  python bench/ceilings.py [--backend both|jax|torch] [--n 8192] [--copy-mib 1024]
                           [--iters 20] [--inner 10] [--json PATH]

  from bench.ceilings import measure, jax_ceilings, torch_ceilings
  measure()            -> {"jax": {...}, "torch": {...}}   (each backend in its own subprocess)
  jax_ceilings()       -> {"matmul_tflops", "matmul_tflops_p10", "matmul_tflops_p90", "copy_tbps", ...}

Method:
  matmul  C = A @ B, A and B (n, n) bf16 drawn from N(0, 1) (random data: zeros would run
          cooler and faster), 2 n^3 FLOPs per product. One sample = ``inner`` products
          issued back to back, then one synchronisation (block_until_ready / CUDA events);
          ``iters`` samples after 3 warm-up samples; the table gives the median.
  copy    a 1 GiB bf16 buffer: jax ``x + 1`` (one read and one write pass, an XLA fusion;
          a bare copy could be elided), torch ``dst.copy_(src)`` (device-to-device memcpy)
          and ``x + 1``. Bytes = read + write = 2 x buffer size.
Both backends run in separate subprocesses by default (no two CUDA runtimes in one
process, and jax's preallocation does not starve torch); ``--backend jax`` runs inline.
The vendor peak of the card (bench/flops.py ``peak_for``) is printed beside the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

from bench.flops import peak_for  # noqa: E402


def _pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, max(0, int(round(q * (len(xs) - 1)))))]


def _summary(times_s, work, unit_scale):
    """times (s per unit of work) -> median/p10/p90 rates (work / time / unit_scale)."""
    rates = [work / t / unit_scale for t in times_s]
    return statistics.median(rates), _pct(rates, 0.1), _pct(rates, 0.9)


def _jax_times(f, args, iters: int, inner: int, warmup: int) -> list:
    """Seconds per call of jitted ``f(*args)``: each sample issues ``inner`` calls back to back
    and synchronises once; ``iters`` samples after one compile call and ``warmup`` samples."""
    import jax

    def sample():
        t = time.perf_counter()
        outs = [f(*args) for _ in range(inner)]
        jax.block_until_ready(outs)
        return (time.perf_counter() - t) / inner

    jax.block_until_ready(f(*args))
    for _ in range(warmup):
        sample()
    return [sample() for _ in range(iters)]


def jax_matmul_times(n: int = 8192, iters: int = 20, inner: int = 10, warmup: int = 3) -> list:
    """Seconds per bf16 (n, n) @ (n, n) product (A, B ~ N(0, 1)), by :func:`_jax_times`."""
    import jax
    import jax.numpy as jnp

    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    a = jax.random.normal(k1, (n, n), jnp.bfloat16)
    b = jax.random.normal(k2, (n, n), jnp.bfloat16)
    return _jax_times(jax.jit(lambda a, b: a @ b), (a, b), iters, inner, warmup)


def jax_ceilings(n: int = 8192, copy_mib: int = 1024, iters: int = 20, inner: int = 10,
                 warmup: int = 3) -> dict:
    """bf16 matmul and copy ceilings measured with jax on its default device."""
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    import jax
    import jax.numpy as jnp

    dev = jax.devices()[0]
    mm_times = jax_matmul_times(n, iters, inner, warmup)

    x = jnp.ones((copy_mib * 2 ** 20 // 2,), jnp.bfloat16)
    inc = jax.jit(lambda x: x + jnp.bfloat16(1))
    cp_times = _jax_times(inc, (x,), iters, inner, warmup)
    nbytes = 2 * x.nbytes
    del x

    mmr = _summary(mm_times, 2 * n ** 3, 1e12)
    cpr = _summary(cp_times, nbytes, 1e12)
    return {
        "backend": "jax", "device": dev.device_kind, "platform": dev.platform,
        "versions": {"jax": jax.__version__, "python": platform.python_version()},
        "n": n, "copy_bytes": nbytes, "iters": iters, "inner": inner,
        "matmul_tflops": mmr[0], "matmul_tflops_p10": mmr[1], "matmul_tflops_p90": mmr[2],
        "copy_tbps": cpr[0], "copy_tbps_p10": cpr[1], "copy_tbps_p90": cpr[2],
        "copy_kind": "x + 1 (XLA fusion)",
    }


def torch_ceilings(n: int = 8192, copy_mib: int = 1024, iters: int = 20, inner: int = 10,
                   warmup: int = 3) -> dict:
    """bf16 matmul and copy ceilings measured with torch (CUDA events; CPU: perf_counter)."""
    import torch

    cuda = torch.cuda.is_available()
    dev = torch.device("cuda" if cuda else "cpu")
    g = torch.Generator(device=dev).manual_seed(0)
    a = torch.randn((n, n), generator=g, device=dev, dtype=torch.bfloat16)
    b = torch.randn((n, n), generator=g, device=dev, dtype=torch.bfloat16)
    out = torch.empty((n, n), device=dev, dtype=torch.bfloat16)

    def sample(fn):
        if cuda:
            s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            s.record()
            for _ in range(inner):
                fn()
            e.record()
            e.synchronize()
            return s.elapsed_time(e) / 1e3 / inner
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        return (time.perf_counter() - t) / inner

    def run(fn):
        fn()
        if cuda:
            torch.cuda.synchronize()
        for _ in range(warmup):
            sample(fn)
        return [sample(fn) for _ in range(iters)]

    mm_times = run(lambda: torch.matmul(a, b, out=out))
    del a, b, out
    numel = copy_mib * 2 ** 20 // 2
    src = torch.ones(numel, device=dev, dtype=torch.bfloat16)
    dst = torch.empty_like(src)
    cp_times = run(lambda: dst.copy_(src))
    inc_times = run(lambda: torch.add(src, 1, out=dst))
    nbytes = 2 * src.numel() * src.element_size()
    del src, dst
    mmr = _summary(mm_times, 2 * n ** 3, 1e12)
    cpr = _summary(cp_times, nbytes, 1e12)
    incr = _summary(inc_times, nbytes, 1e12)
    name = torch.cuda.get_device_name(0) if cuda else platform.processor() or "cpu"
    return {
        "backend": "torch", "device": name, "platform": dev.type,
        "versions": {"torch": torch.__version__, "cuda": torch.version.cuda,
                     "python": platform.python_version()},
        "n": n, "copy_bytes": nbytes, "iters": iters, "inner": inner,
        "matmul_tflops": mmr[0], "matmul_tflops_p10": mmr[1], "matmul_tflops_p90": mmr[2],
        "copy_tbps": cpr[0], "copy_tbps_p10": cpr[1], "copy_tbps_p90": cpr[2],
        "copy_kind": "copy_ (memcpy D2D)", "add1_tbps": incr[0],
    }


BACKENDS = {"jax": jax_ceilings, "torch": torch_ceilings}


def measure(backends=("jax", "torch"), subprocesses: bool = True, **kw) -> dict:
    """{backend: result dict}; each backend in a fresh subprocess unless ``subprocesses`` is False.

    A backend that fails gives {"backend": name, "error": "..."} instead of raising.
    """
    out = {}
    for name in backends:
        if not subprocesses:
            try:
                out[name] = BACKENDS[name](**kw)
            except Exception as e:  # noqa: BLE001 - report, do not abort the other backend
                out[name] = {"backend": name, "error": f"{type(e).__name__}: {e}"}
            continue
        code = ("import json, sys; sys.path.insert(0, %r); from bench.ceilings import BACKENDS; "
                "print('@@JSON@@' + json.dumps(BACKENDS[%r](**%r)))" % (str(_ROOT), name, kw))
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        line = [ln for ln in p.stdout.splitlines() if ln.startswith("@@JSON@@")]
        if p.returncode or not line:
            tail = (p.stderr or p.stdout).strip().splitlines()[-3:]
            out[name] = {"backend": name, "error": f"rc={p.returncode}: " + " | ".join(tail)}
        else:
            out[name] = json.loads(line[-1][len("@@JSON@@"):])
    return out


def format_table(results: dict) -> str:
    rows = ["| backend | device | bf16 matmul TFLOP/s (p10-p90) | vendor peak | % of peak | copy TB/s (p10-p90) | copy kind | vendor HBM TB/s |",
            "|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        if "error" in r:
            rows.append(f"| {name} | error: {r['error']} | | | | | | |")
            continue
        pk, bw = peak_for(r["device"])
        pct = f"{100 * r['matmul_tflops'] / pk:.0f}" if pk else "-"
        rows.append(
            f"| {name} | {r['device']} | {r['matmul_tflops']:.4g} ({r['matmul_tflops_p10']:.4g}-"
            f"{r['matmul_tflops_p90']:.4g}) | {pk or '-'} | {pct} | {r['copy_tbps']:.2f} "
            f"({r['copy_tbps_p10']:.2f}-{r['copy_tbps_p90']:.2f}) | {r['copy_kind']} | {bw or '-'} |")
        if "add1_tbps" in r:
            rows.append(f"| {name} | {r['device']} | | | | {r['add1_tbps']:.2f} | x + 1 | |")
    return "\n".join(rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backend", default="both", choices=("both", "jax", "torch"))
    ap.add_argument("--n", type=int, default=8192)
    ap.add_argument("--copy-mib", type=int, default=1024)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--inner", type=int, default=10)
    ap.add_argument("--inline", action="store_true", help="no subprocesses")
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args(argv)
    backends = ("jax", "torch") if a.backend == "both" else (a.backend,)
    kw = dict(n=a.n, copy_mib=a.copy_mib, iters=a.iters, inner=a.inner)
    res = measure(backends, subprocesses=not a.inline and len(backends) > 1, **kw)
    print(f"ceilings: n={a.n} bf16, {a.iters} samples x {a.inner} ops after warm-up, medians; "
          f"copy buffer {a.copy_mib} MiB, read+write bytes")
    print(format_table(res))
    if a.json:
        Path(a.json).write_text(json.dumps({"script": "ceilings", "results": res}, indent=1))
    return res


if __name__ == "__main__":
    main()
