"""Time the ViT MLP's GELU kernels alone, in the forms XLA could be given, on one GPU.

    python bench/gelu_backward.py [--rows 16416] [--width 4096] [--iters 7] [--inner 20]

The full config's ViT MLP at global batch 16 (16 x 1026 tokens, 4096 wide, bfloat16) has two
kernels around its erf GELU that run below the card's copy rate (docs/PERFORMANCE.md, run 43):
the forward (fc1's bias add and the GELU) and the backward (the GELU's derivative times the
incoming gradient, fused with fc1's bias gradient, a column sum). This script times each form on
its own so that what costs the time (the erf's arithmetic or the column sum) can be read off:

  fwd erf          y = a + b; ``activations.gelu_exact(y)``, x Phi(x) with Phi through erf
  fwd shared-exp   the same with Phi from one exp and a rational in t = 1 / (1 + p |x| / sqrt 2)
                   (Abramowitz and Stegun 7.1.26, |error of erf| <= 1.5e-7)
  bwd erf + db     gelu_exact's backward, g (Phi(x) + x phi(x)), and its column sum (the step's)
  bwd erf          the same without the column sum
  bwd erf + db as a product with ones    the column sum as a (1, rows) x (rows, width) product
  bwd shared-exp + db / bwd shared-exp   with Phi and phi from one exp (phi needs it anyway)
  copy floor       a + g (two reads, one write: the bytes of the backward), and a + 1 (forward)

Each form is one jitted function; a sample issues ``inner`` calls back to back and
synchronises once; the table gives the median over ``iters`` samples after warm-up, as
milliseconds a call, GB a call (bytes read and written, from the shapes) and TB/s. The largest
error of each form against float64 is printed too. Last: a table with the card's name.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time

import numpy as np

INV_SQRT2 = 1.0 / math.sqrt(2.0)
INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
AS_P = 0.3275911
AS_A = (0.254829592, -0.284496736, 1.421413741, -1.453152027, 1.061405429)


def cdf_erf(xf):
    """Phi(x) of a float32 x as the model computes it (``mw_jax.activations``)."""
    from mw_jax.activations import _cdf
    return _cdf(xf)


def cdf_and_pdf_shared_exp(xf):
    """(Phi(x), phi(x)) of a float32 x from one exp: Phi(-|x|) = P(t) exp(-x^2/2) / 2."""
    import jax.numpy as jnp
    e = jnp.exp(-0.5 * xf * xf)
    t = 1.0 / (1.0 + (AS_P * INV_SQRT2) * jnp.abs(xf))
    poly = AS_A[4]
    for a in AS_A[3::-1]:
        poly = poly * t + a
    tail = 0.5 * (poly * t) * e
    return jnp.where(xf >= 0, 1.0 - tail, tail), e * INV_SQRT_2PI


def forms():
    import jax
    import jax.numpy as jnp

    f32, bf16 = jnp.float32, jnp.bfloat16

    def pre(a, b):
        return (a + b[None, :]).astype(f32)

    from mw_jax.activations import gelu_exact  # the model's, so the timed form cannot drift from it

    def fwd_erf(a, b, g):
        return gelu_exact(a + b[None, :])

    def fwd_shared(a, b, g):
        x = pre(a, b)
        return (x * cdf_and_pdf_shared_exp(x)[0]).astype(bf16)

    def bwd_erf(a, b, g):
        return jax.vjp(gelu_exact, a + b[None, :])[1](g)[0]

    def bwd_shared(a, b, g):
        x = pre(a, b)
        cdf, pdf = cdf_and_pdf_shared_exp(x)
        return (g.astype(f32) * (cdf + x * pdf)).astype(bf16)

    def with_db(f):
        def h(a, b, g, ones):
            d = f(a, b, g)
            return d, jnp.sum(d, axis=0)
        return h

    def with_db_matmul(f):
        def h(a, b, g, ones):
            d = f(a, b, g)
            return d, jnp.dot(ones, d, preferred_element_type=f32)
        return h

    def plain(f):
        return lambda a, b, g, ones: f(a, b, g)

    return {
        "fwd erf": (plain(fwd_erf), 2),
        "fwd shared-exp": (plain(fwd_shared), 2),
        "bwd erf + db": (with_db(bwd_erf), 3),
        "bwd erf + db as a product with ones": (with_db_matmul(bwd_erf), 3),
        "bwd erf": (plain(bwd_erf), 3),
        "bwd shared-exp + db": (with_db(bwd_shared), 3),
        "bwd shared-exp": (plain(bwd_shared), 3),
        "copy floor, fwd (a + 1)": (plain(lambda a, b, g: a + jnp.ones((), bf16)), 2),
        "copy floor, bwd (a + g)": (plain(lambda a, b, g: a + g), 3),
    }, jax


def max_errors(n: int = 1 << 16) -> dict:
    """Largest |error| of Phi and of the derivative, each form against float64, on [-8, 8]."""
    import jax.numpy as jnp

    x64 = np.linspace(-8.0, 8.0, n)
    phi64 = 0.5 * (1.0 + np.vectorize(math.erf)(x64 / math.sqrt(2.0)))
    pdf64 = np.exp(-0.5 * x64 * x64) / math.sqrt(2.0 * math.pi)
    xf = jnp.asarray(x64, jnp.float32)
    out = {}
    c_erf = np.asarray(cdf_erf(xf), np.float64)
    c_sh, p_sh = (np.asarray(v, np.float64) for v in cdf_and_pdf_shared_exp(xf))
    out["Phi, erf"] = float(np.max(np.abs(c_erf - phi64)))
    out["Phi, shared-exp"] = float(np.max(np.abs(c_sh - phi64)))
    d64 = phi64 + x64 * pdf64
    out["d gelu, shared-exp"] = float(np.max(np.abs(c_sh + x64 * p_sh - d64)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=16 * 1026)
    ap.add_argument("--width", type=int, default=4096)
    ap.add_argument("--iters", type=int, default=7)
    ap.add_argument("--inner", type=int, default=20)
    args = ap.parse_args(argv)

    table, jax = forms()
    import jax.numpy as jnp

    dev = jax.devices()[0]
    key = jax.random.PRNGKey(0)
    ka, kb, kg = jax.random.split(key, 3)
    shape = (args.rows, args.width)
    a = jax.random.normal(ka, shape, jnp.bfloat16)
    b = jax.random.normal(kb, (args.width,), jnp.bfloat16) * 0.1
    g = jax.random.normal(kg, shape, jnp.bfloat16)
    ones = jnp.ones((args.rows,), jnp.bfloat16)  # an argument, so XLA cannot fold the product
    elem_bytes = args.rows * args.width * 2

    rows = []
    for name, (f, n_big) in table.items():
        fj = jax.jit(f)
        jax.block_until_ready(fj(a, b, g, ones))
        for _ in range(2):
            jax.block_until_ready([fj(a, b, g, ones) for _ in range(args.inner)])
        samples = []
        for _ in range(args.iters):
            t = time.perf_counter()
            jax.block_until_ready([fj(a, b, g, ones) for _ in range(args.inner)])
            samples.append((time.perf_counter() - t) / args.inner)
        ms = statistics.median(samples) * 1e3
        gb = n_big * elem_bytes / 1e9
        rows.append((name, ms, gb, gb / ms))
        print(f"{name}: {ms:.4f} ms", flush=True)

    try:
        errs = max_errors()
    except Exception as e:  # pragma: no cover - reported, not fatal
        errs = {"(not computed)": f"{type(e).__name__}: {e}"}

    print()
    print(f"card: {dev.device_kind}; jax {jax.__version__}; a, g bf16{list(shape)}, b bf16[{args.width}];"
          f" median of {args.iters} samples of {args.inner} calls")
    print("| form | ms a call | GB a call | TB/s |")
    print("|---|---:|---:|---:|")
    for name, ms, gb, rate in rows:
        print(f"| {name} | {ms:.4f} | {gb:.3f} | {rate:.2f} |")
    print()
    print("| largest error against float64 on [-8, 8] | value |")
    print("|---|---:|")
    for k, v in errs.items():
        print(f"| {k} | {v if isinstance(v, str) else f'{v:.2e}'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
