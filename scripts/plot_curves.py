"""Plot training curves of several runs from their metrics.jsonl (docs/RESULTS.md's figure).

    python scripts/plot_curves.py runs/ablation --out docs/img/ablation_curves.png

Each sub-directory of the root with a metrics.jsonl is one run (named by the directory).
Panels: L_act (flow-matching loss) and L_motion (the KL term; absent for runs without it).
Needs matplotlib (``pip install matplotlib``), which the package itself does not.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from mw_jax.training import read_metrics  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root", help="directory whose sub-directories hold metrics.jsonl")
    ap.add_argument("--out", required=True, help="output image (.png)")
    ap.add_argument("--title", default=None)
    args = ap.parse_args(argv)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SystemExit("scripts/plot_curves.py needs matplotlib: pip install matplotlib")

    root = pathlib.Path(args.root)
    runs = sorted(p.parent for p in root.glob("*/metrics.jsonl"))
    if not runs:
        raise SystemExit(f"no */metrics.jsonl under {root}")
    fig, (ax_act, ax_mot) = plt.subplots(1, 2, figsize=(11, 4))
    for run in runs:
        rows = read_metrics(run)
        steps = [r["step"] for r in rows if "act_loss" in r]
        ax_act.plot(steps, [r["act_loss"] for r in rows if "act_loss" in r], label=run.name)
        mot = [(r["step"], r["motion_loss"]) for r in rows if r.get("motion_loss")]
        if mot:
            ax_mot.plot(*zip(*mot), label=run.name)
    ax_act.set(xlabel="step", ylabel="L_act (flow matching)", yscale="log", title="action loss")
    ax_mot.set(xlabel="step", ylabel="L_motion (KL)", title="motion grounding loss")
    for ax in (ax_act, ax_mot):
        ax.grid(alpha=0.3)
        ax.legend()
    if args.title:
        fig.suptitle(args.title)
    fig.tight_layout()
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out} ({len(runs)} runs: {', '.join(r.name for r in runs)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
