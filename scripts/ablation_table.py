"""Table 2 from an ablation root: per-task and average success with binomial standard errors.

    python scripts/ablation_table.py runs/ablation

Reads <root>/<variant>/eval/results.json (or results.partial.json when a run was stopped)
for the variants of scripts/ablation.sh, in Table 2's order. s.e. = sqrt(p (1 - p) / n),
n = episodes per task (per task) or all episodes (average over the six tasks).
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
from mw_jax.config import PAPER_TASKS  # noqa: E402

VARIANTS = [("baseline", "Baseline", 58.0), ("aimg_no_lmotion", "+ AIMG w/o L_mot", 62.0),
            ("aimg", "+ AIMG", 70.0), ("aimg_hrc", "+ AIMG + HRC", 75.3)]
TASKS = PAPER_TASKS


def se(p_percent: float, n: int) -> float:
    p = p_percent / 100.0
    return 100.0 * math.sqrt(p * (1 - p) / n) if n else float("nan")


def load(root: pathlib.Path, variant: str):
    for name in ("results.json", "results.partial.json"):
        path = root / variant / "eval" / name
        if path.exists():
            return json.loads(path.read_text()), name
    return None, None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root")
    args = ap.parse_args(argv)
    root = pathlib.Path(args.root)
    head = "| variant | step | " + " | ".join(TASKS) + " | avg. ± s.e. | paper avg. |"
    print(head)
    print("|" + "---|" * (len(TASKS) + 4))
    found = 0
    for key, label, paper in VARIANTS:
        res, name = load(root, key)
        if res is None:
            print(f"| {label} | not run | " + " | ".join("" for _ in TASKS) + f" | | {paper} |")
            continue
        found += 1
        per = res["summary"]["per_task"]
        eps = res["episodes"]
        cells = []
        for t in TASKS:
            if t in per:
                p, n = per[t]["success_rate"], per[t]["episodes"]
                cells.append(f"{p:.1f} ± {se(p, n):.1f}")
            else:
                cells.append("-")
        n_all = len(eps)
        p_all = 100.0 * sum(e["success"] for e in eps) / n_all if n_all else float("nan")
        step = res.get("source", {}).get("step", "?")
        note = "" if name == "results.json" else " (partial)"
        print(f"| {label}{note} | {step} | " + " | ".join(cells) + f" | {p_all:.1f} ± {se(p_all, n_all):.1f} | {paper} |")
    if not found:
        print(f"no eval/results.json under {root}/<variant>", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
