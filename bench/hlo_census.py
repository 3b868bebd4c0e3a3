"""Census of the matmul work in the lowered train step: dot FLOPs by operand dtypes.

    python bench/hlo_census.py --config full --remat none,dots,full --batch 16
    python bench/hlo_census.py --config tiny --remat full --top 5

Lowers (does not compile or run) the sharded train step of ``mw_jax.training`` for each
remat policy on abstract inputs, with ``model.scan_layers=False`` so that every block's
dots appear in the program (XLA's ``cost_analysis`` counts a scanned body once), and counts
every ``stablehlo.dot_general`` and ``stablehlo.convolution``:

    FLOPs of a dot = 2 * prod(output shape) * prod(contracted dimensions of the lhs)
    FLOPs of a conv = 2 * prod(output shape) * prod(kernel window) * input features

grouped by (lhs, rhs, result) element types. Rematerialisation is already expanded in the
lowered program, so the total is the step's hardware matmul FLOPs (model FLOPs plus the
recomputed forward dots): the numerator of an HFU for the scanned step, and a check that
the bf16 policy really puts the matmuls in bf16. Runs on CPU in seconds per policy; needs
no accelerator. Prints a table per policy, then the totals.
"""

from __future__ import annotations

import argparse
import collections
import math
import pathlib
import re
import sys

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

_TENSOR = r"tensor<((?:\d+x)*)([A-Za-z]\w*)>"  # shape "16x1025x" (may be empty), element type
_DOT = re.compile(
    r"stablehlo\.dot_general %\S+, %\S+,(?: batching_dims = \[[\d, ]*\] x \[[\d, ]*\],)?"
    r" contracting_dims = \[([\d, ]*)\] x \[[\d, ]*\][^\n]*?: \(" + _TENSOR + ", " + _TENSOR
    + r"\) -> " + _TENSOR)
_CONV = re.compile(
    r"stablehlo\.convolution\(%\S+, %\S+\) dim_numbers = \[([^\]]*)\]x\[([^\]]*)\]->\[[^\]]*\][^\n]*?: \("
    + _TENSOR + ", " + _TENSOR + r"\) -> " + _TENSOR)


def _shape(s: str) -> list[int]:
    return [int(x) for x in s.split("x") if x]


def census(hlo_text: str) -> dict:
    """{'by_dtype': {(lhs, rhs, out): {'count', 'flops'}}, 'top': [(flops*count, count, signature)],
    'flops': total} of the dots and convolutions in a StableHLO module's text."""
    by = collections.defaultdict(lambda: {"count": 0, "flops": 0.0})
    sig = collections.Counter()
    sig_flops = {}

    def record(kind, fl, ls, lt, rs, rt, os_, ot):
        by[(lt, rt, ot)]["count"] += 1
        by[(lt, rt, ot)]["flops"] += fl
        s = f"{kind} ({ls}{lt}, {rs}{rt}) -> {os_}{ot}"
        sig[s] += 1
        sig_flops[s] = fl

    for m in _DOT.finditer(hlo_text):
        cdims, ls, lt, rs, rt, os_, ot = m.groups()
        lshape = _shape(ls)
        contracted = math.prod(lshape[int(d)] for d in cdims.split(",") if d.strip())
        record("dot", 2.0 * math.prod(_shape(os_)) * contracted, ls, lt, rs, rt, os_, ot)
    for m in _CONV.finditer(hlo_text):
        _lhs_dims, rhs_dims, ls, lt, rs, rt, os_, ot = m.groups()
        rshape = _shape(rs)
        labels = [x.strip() for x in rhs_dims.split(",")]
        # kernel layout labels: spatial dims are digits, "i" input features, "o" output features
        window = math.prod(rshape[j] for j, x in enumerate(labels) if x not in ("i", "o"))
        record("conv", 2.0 * math.prod(_shape(os_)) * window * rshape[labels.index("i")],
               ls, lt, rs, rt, os_, ot)
    top = sorted(((sig_flops[s] * c, c, s) for s, c in sig.items()), reverse=True)
    return {"by_dtype": dict(by), "top": top, "flops": sum(v["flops"] for v in by.values())}


def lower_step_text(config: str, overrides: list[str], remat: str, batch: int) -> str:
    """StableHLO text of the train step (unscanned, abstract inputs) for one remat policy."""
    return lower_step(config, [*overrides, "model.scan_layers=False"], remat, batch).as_text()


def lower_step(config: str, overrides: list[str], remat: str, batch: int, devices=None):
    """The sharded train step of ``mw_jax.training`` lowered on abstract inputs (``jax.stages.Lowered``)
    for one remat policy and global batch, on ``devices`` (default: this process's); nothing is
    allocated."""
    import jax

    from mw_jax import sharding as shd
    from mw_jax import training
    from mw_jax.config import load_config
    from mw_jax.policy import MotionWeavePolicy

    cfg = load_config(config, [*overrides, f"model.remat={remat}", f"train.batch_size={batch}"])
    policy = MotionWeavePolicy(cfg)
    ts = training.make_train_step(policy, cfg, shd.mesh_from_config(cfg.train, devices))
    batch_shapes = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype),
                                          policy.fake_batch(batch, seed=0))
    return ts.step.lower(ts.abstract_state(), batch_shapes)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="full", help="config name or path")
    p.add_argument("overrides", nargs="*", help="config overrides key=value")
    p.add_argument("--remat", default="none,dots,full", help="comma-separated remat policies")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--top", type=int, default=8, help="largest dot signatures to list per policy")
    args = p.parse_args(argv)

    totals = []
    unit, scale = "TFLOP", 1e12
    for remat in args.remat.split(","):
        c = census(lower_step_text(args.config, args.overrides, remat, args.batch))
        if not totals and c["flops"] < 1e12:  # small configs: GFLOP (the unit is fixed after the first)
            unit, scale = "GFLOP", 1e9
        print(f"\n## remat={remat}: {c['flops'] / scale:.2f} {unit} of dots per step (batch {args.batch})")
        print(f"| lhs, rhs -> out | ops | {unit} | share |\n|---|---:|---:|---:|")
        for key, v in sorted(c["by_dtype"].items(), key=lambda kv: -kv[1]["flops"]):
            print(f"| {key[0]}, {key[1]} -> {key[2]} | {v['count']} | {v['flops'] / scale:.3f} | "
                  f"{100 * v['flops'] / max(c['flops'], 1):.1f}% |")
        print(f"| largest signatures (count x FLOPs) | ops | {unit} | |\n|---|---:|---:|---:|")
        for total, count, s in c["top"][:args.top]:
            print(f"| `{s}` | {count} | {total / scale:.3f} | |")
        totals.append((remat, c["flops"]))
    print(f"\n| remat | dot {unit} per step |\n|---|---:|")
    for remat, fl in totals:
        print(f"| {remat} | {fl / scale:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
