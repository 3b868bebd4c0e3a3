"""A lower bound on the policy's latency from a card's vendor peaks and its measured ceilings.

  python bench/latency_bound.py [--config full] [--batch 1,25] [--num-steps 10]
                                [--card h100|h200] [--param-bytes 2] [--l2-mib 50]
                                [--measured LABEL@BATCH=MS ...] [key=value ...]

One call (observation -> action chunk, as bench/policy_latency.py times it) must at least
  * do its model FLOPs (bench/flops.py ``inference_flops_per_sample`` x batch) on the matmul
    units:                          t_compute = FLOPs / matmul rate;
  * read every weight it multiplies by from device memory once, and the DiT's per-step weights
    once per Euler step, less what the L2 cache can hold between two steps:
                                    t_memory  = weight bytes / memory bandwidth.
The bound is max(t_compute, t_memory): the two overlapped perfectly. Activations, the KV of
attention and every non-matmul op are left out, so a real call is slower; by how much is the
"x bound" column. Two bounds per row: from the vendor's peaks (no program beats them) and from the
ceilings bench/ceilings.py measured on that card (the median rate of one large matmul and one
large copy there: a practical bound, which a program's matmuls may exceed by a few percent). The
weights, from the config's parameter shapes (``jax.eval_shape``, nothing allocated):
  once      every parameter of the policy except the token embedding (only the prompt's rows
            are gathered: batch x L x D) and the DiT's per-step weights;
  per step  the DiT's denoiser: its blocks' attention and MLP (``dit/blocks``), ``action_in``
            and ``action_out``. The modulation (``block_adaln``, ``final_adaln``), the timestep
            MLP, ``proprio_in`` and ``context_in`` depend on tau, P or the context only, so a
            sampler computes them once (the hoisted sampler does for the first four; XLA may
            hoist ``context_in`` out of the loop).
Pure arithmetic on CPU; prints a table last. Measured latencies to set beside the bound are
given with ``--measured`` (e.g. ``"mw_jax run C@1=19.11"``); their source is the caller's.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

import jax  # noqa: E402

from bench.flops import inference_flops_per_sample, peak_for  # noqa: E402
from mw_jax.config import Config, load_config  # noqa: E402
from mw_jax.policy import MotionWeavePolicy  # noqa: E402

# Ceilings bench/ceilings.py measured with jax (docs/PERFORMANCE.md, Ceilings): bf16 matmul
# TFLOP/s and copy TB/s (read + write of ``x + 1``). The H200's copy rate was never measured.
CARDS = {
    "h100": {"device": "NVIDIA H100 80GB HBM3", "matmul_tflops": 692.4, "copy_tbps": 2.77,
             "source": "run 10"},
    "h200": {"device": "NVIDIA H200", "matmul_tflops": 673.5, "copy_tbps": None,
             "source": "run 19, call 4; copy not measured, so the vendor HBM rate"},
}
L2_BYTES = 50 * 2 ** 20  # H100 / H200 SXM: 50 MB of L2, taken as 50 MiB, which lowers the bound a little
# the denoiser's weights under the DiT, which every Euler step multiplies by
PER_STEP = ("blocks", "action_in", "action_out")


def param_shapes(cfg: Config):
    """The policy's parameter shapes (a pytree of ShapeDtypeStruct), nothing allocated."""
    return jax.eval_shape(MotionWeavePolicy(cfg).init, jax.random.PRNGKey(0))


def weight_params(shapes) -> dict[str, int]:
    """Parameters by how often one call must read them: {"once", "per_step", "embedding"}.

    ``embedding`` is the token table, of which a call reads only its prompt's rows."""
    out = {"once": 0, "per_step": 0, "embedding": 0}
    for path, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0]:
        keys = [getattr(k, "key", str(k)) for k in path]
        n = math.prod(leaf.shape)
        if "embed_tokens" in keys:
            out["embedding"] += n
        elif keys[0] == "dit" and keys[1] in PER_STEP:
            out["per_step"] += n
        else:
            out["once"] += n
    return out


def weight_bytes(params: dict[str, int], cfg: Config, batch: int, num_steps: int,
                 param_bytes: int, l2_bytes: int) -> float:
    """Bytes of weights one call reads from device memory at least: the once-read weights, the
    prompt's embedding rows, and each step's denoiser weights less what L2 keeps between steps."""
    rows = min(batch * MotionWeavePolicy(cfg).prompt_length(), cfg.model.decoder.vocab_size)
    emb = rows * cfg.model.decoder.hidden_size * param_bytes
    step = params["per_step"] * param_bytes
    reread = max(0, num_steps - 1) * max(0, step - l2_bytes)
    return params["once"] * param_bytes + emb + step + reread


def bound(flops: float, nbytes: float, tflops: float, tbps: float) -> dict[str, float]:
    """Milliseconds: compute, memory and the bound max(compute, memory)."""
    t_c = flops / (tflops * 1e12) * 1e3
    t_m = nbytes / (tbps * 1e12) * 1e3
    return {"compute_ms": t_c, "memory_ms": t_m, "bound_ms": max(t_c, t_m)}


def call_bound(cfg: Config, params: dict[str, int], batch: int, num_steps: int, tflops: float,
               tbps: float, param_bytes: int = 2, l2_bytes: int = L2_BYTES) -> dict[str, float]:
    """:func:`bound` of one call of ``batch`` observations: its model FLOPs and weight bytes,
    plus both as "flops" and "weight_bytes"."""
    flops = batch * inference_flops_per_sample(cfg, num_steps)
    nbytes = weight_bytes(params, cfg, batch, num_steps, param_bytes, l2_bytes)
    return {"flops": flops, "weight_bytes": nbytes, **bound(flops, nbytes, tflops, tbps)}


def rows_for(cfg: Config, batches, num_steps: int, card: dict, param_bytes: int = 2,
             l2_bytes: int = L2_BYTES, params: dict[str, int] | None = None) -> list[dict]:
    """One row per batch: FLOPs, weight bytes and the vendor and measured-ceiling bounds."""
    params = params if params is not None else weight_params(param_shapes(cfg))
    peak_tflops, peak_tbps = peak_for(card["device"])
    if peak_tflops is None:
        raise ValueError(f"no vendor peak known for device {card['device']!r} (bench/flops.py PEAKS)")
    out = []
    for b in batches:
        vendor = call_bound(cfg, params, b, num_steps, peak_tflops, peak_tbps, param_bytes, l2_bytes)
        measured = call_bound(cfg, params, b, num_steps, card["matmul_tflops"],
                              card["copy_tbps"] or peak_tbps, param_bytes, l2_bytes)
        out.append({"batch": b, "flops": vendor.pop("flops"), "weight_bytes": vendor.pop("weight_bytes"),
                    "vendor": vendor, "measured": {k: measured[k] for k in vendor}})
    return out


def parse_measured(items) -> list[tuple[str, int, float]]:
    """["LABEL@BATCH=MS", ...] -> [(label, batch, ms)]; a malformed item raises, naming it."""
    out = []
    for item in items:
        try:
            head, ms = item.rsplit("=", 1)
            label, b = head.rsplit("@", 1)
            out.append((label, int(b), float(ms)))
        except ValueError:
            raise SystemExit(f"--measured {item!r}: expected LABEL@BATCH=MS, e.g. 'mw_jax run C@1=19.11'")
    return out


def format_table(rows: list[dict], card: dict, measured: list[tuple[str, int, float]]) -> str:
    lines = [f"card {card['device']}: measured ceilings {card['matmul_tflops']} TFLOP/s matmul, "
             f"{card['copy_tbps'] or '-'} TB/s copy ({card['source']}); vendor {peak_for(card['device'])}",
             "| batch | TFLOP | weight GB | vendor: compute / memory / bound ms | measured ceilings: "
             "compute / memory / bound ms |",
             "|---:|---:|---:|---:|---:|"]
    by_batch = {}
    for r in rows:
        v, m = r["vendor"], r["measured"]
        by_batch[r["batch"]] = r
        lines.append(f"| {r['batch']} | {r['flops'] / 1e12:.3f} | {r['weight_bytes'] / 1e9:.2f} | "
                     f"{v['compute_ms']:.2f} / {v['memory_ms']:.2f} / **{v['bound_ms']:.2f}** | "
                     f"{m['compute_ms']:.2f} / {m['memory_ms']:.2f} / **{m['bound_ms']:.2f}** |")
    if measured:
        lines += ["", "| measured | batch | ms | x vendor bound | x measured-ceiling bound |",
                  "|---|---:|---:|---:|---:|"]
        for label, b, ms in measured:
            if b not in by_batch:
                raise SystemExit(f"--measured {label}@{b}: batch {b} is not in --batch")
            r = by_batch[b]
            lines.append(f"| {label} | {b} | {ms:.2f} | {ms / r['vendor']['bound_ms']:.2f} | "
                         f"{ms / r['measured']['bound_ms']:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="full")
    ap.add_argument("--batch", default="1,25")
    ap.add_argument("--num-steps", type=int, default=10)
    ap.add_argument("--card", choices=sorted(CARDS), default="h100")
    ap.add_argument("--param-bytes", type=int, default=2, help="2: bf16 weights, as the latency runs")
    ap.add_argument("--l2-mib", type=float, default=50.0, help="L2 cache in MiB (H100 / H200 SXM: 50 MB)")
    ap.add_argument("--measured", action="append", default=[], metavar="LABEL@BATCH=MS")
    ap.add_argument("overrides", nargs="*")
    a = ap.parse_args(argv)
    cfg = load_config(a.config, a.overrides)
    batches = [int(b) for b in a.batch.split(",")]
    measured = parse_measured(a.measured)
    params = weight_params(param_shapes(cfg))
    print(f"config {cfg.name}: weights read once {params['once'] / 1e6:.1f}M, per Euler step "
          f"{params['per_step'] / 1e6:.1f}M, token embedding {params['embedding'] / 1e6:.1f}M "
          f"(prompt rows only); {a.num_steps} steps, {a.param_bytes} B a weight, L2 {a.l2_mib} MiB")
    rows = rows_for(cfg, batches, a.num_steps, CARDS[a.card], a.param_bytes,
                    int(a.l2_mib * 2 ** 20), params)
    print(format_table(rows, CARDS[a.card], measured))
    return rows


if __name__ == "__main__":
    main()
