"""Quick GPU probe: versions, ceilings, and the full-size policy's train step for remat policies.

  python bench/quick_step.py [--remat full,dots] [--batch 16] [--config full]
Prints a table last. (bench/train_step.py is the complete benchmark with sharded state.)
"""
import argparse, platform, subprocess, sys, time

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, ".")
from mw_jax.config import load_config  # noqa: E402
from mw_jax.policy import MotionWeavePolicy  # noqa: E402


def timeit(f, *a, n=10):
    out = f(*a); jax.block_until_ready(out)
    ts = []
    for _ in range(n):
        t = time.perf_counter(); out = f(*a); jax.block_until_ready(out); ts.append(time.perf_counter() - t)
    return float(np.median(ts)), out


def matmul_tflops():
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    a = jax.random.normal(k1, (8192, 8192), jnp.bfloat16); b = jax.random.normal(k2, (8192, 8192), jnp.bfloat16)
    f = jax.jit(lambda a, b: a @ b)
    t, _ = timeit(f, a, b, n=20)
    return 2 * 8192 ** 3 / t / 1e12


def copy_tbps():
    x = jnp.ones((1 << 30) // 2, jnp.bfloat16)  # 1 GiB
    f = jax.jit(lambda x: x + 1)
    t, _ = timeit(f, x, n=20)
    return 2 * x.nbytes / t / 1e12


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--remat", default="full,dots")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--config", default="full")
    args = ap.parse_args()
    dev = jax.devices()[0]
    print("device", dev.device_kind, "jax", jax.__version__, "python", platform.python_version(), flush=True)
    rows = []
    on_cpu = dev.platform == "cpu"
    mm, bw = (1.0, 1.0) if on_cpu else (matmul_tflops(), copy_tbps())
    print(f"bf16 matmul {mm:.0f} TFLOP/s, copy {bw:.2f} TB/s", flush=True)
    for remat in args.remat.split(","):
        cfg = load_config(args.config, [f"model.remat={remat}"])
        pol = MotionWeavePolicy(cfg)
        t0 = time.perf_counter()
        params = jax.jit(pol.init)(jax.random.PRNGKey(0))
        opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(1e-5, weight_decay=0.0))
        opt_state = jax.jit(opt.init)(params)
        batch = {k: jnp.asarray(v) for k, v in pol.fake_batch(args.batch).items()}

        def step(p, s, b, rng):
            (loss, m), g = jax.value_and_grad(pol.compute_loss, has_aux=True)(p, b, rng)
            u, s = opt.update(g, s, p)
            return optax.apply_updates(p, u), s, loss

        stepj = jax.jit(step, donate_argnums=(0, 1))
        lowered = stepj.lower(params, opt_state, batch, jax.random.PRNGKey(1))
        compiled = lowered.compile()
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        flops = float(ca.get("flops", 0.0)) if ca else 0.0
        t_compile = time.perf_counter() - t0
        print(f"remat={remat}: compiled in {t_compile:.0f}s, XLA flops/step {flops/1e12:.2f} T", flush=True)
        p, s = params, opt_state
        ts = []
        for i in range(12):
            t = time.perf_counter(); p, s, loss = compiled(p, s, batch, jax.random.PRNGKey(i)); loss.block_until_ready()
            ts.append(time.perf_counter() - t)
        st = float(np.median(ts[2:]))
        mem = dev.memory_stats() or {}
        peak = mem.get("peak_bytes_in_use", 0) / 2**30
        rows.append((remat, st, args.batch / st, flops / st / 1e12, 100 * flops / st / 1e12 / mm, peak, t_compile, float(loss)))
        del p, s, params, opt_state
    print("\n| remat | step s | samples/s | XLA TFLOP/s | MFU vs measured matmul % | peak GiB | compile s | loss |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print("| %s | %.3f | %.1f | %.0f | %.1f | %.1f | %.0f | %.3f |" % r)
    print(f"device {dev.device_kind}; matmul {mm:.0f} TFLOP/s; copy {bw:.2f} TB/s; batch {args.batch}; jax {jax.__version__}")


if __name__ == "__main__":
    main()
