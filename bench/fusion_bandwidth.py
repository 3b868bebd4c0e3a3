"""Which of a profiled GPU program's kernels run below the card's memory bandwidth.

Joins a ``jax.profiler`` trace (the device time of each kernel) with the compiled HLO the trace
ran (the bytes each instruction reads and writes, bench/hlo_traffic.py) and prints, for the
kernels outside matmuls, attention and convolutions, the rate each achieved and its time over
what its bytes take at ``--bandwidth``. A fusion far below the rate its neighbours reach is
worth reading in the HLO: run 43's token-embedding update ran at ~1.6 TB/s, unvectorised, where
the other updates ran at ~2.8 (training.global_sum_of_squares). A third table counts the kernels
whose calls each move under ``--small-bytes`` (1 MB): their time is launch and tail, by group.

    python bench/fusion_bandwidth.py TRACE_DIR --steps 2 --bandwidth 2.84e12

TRACE_DIR is what bench/train_step.py --profile-steps writes (with compiled.hlo.txt.gz).

A GPU kernel is named after the first instruction that compiled it, and XLA reuses a kernel for
the instructions of the same fused computation: the bytes of a kernel's calls are its named
instruction's bytes times its calls (the same shapes; an in-place or sliced operand elsewhere
would differ).
"""

from __future__ import annotations

import argparse
import collections
import pathlib
import re
import sys

if __package__ in (None, ""):
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from bench.hlo_traffic import traffic  # noqa: E402

BANDWIDTH_BOUND = ("matmul", "attention", "conv")  # the classes left out: not bandwidth-bound


def kernel_rows(events, hlo_text: str, steps: int) -> list[dict]:
    """One row per kernel name of ``events`` ((start_ns, duration_ns, name, hlo_op) tuples, as
    bench/xprof_summary.kernel_events gives them) that names an instruction of ``hlo_text``:
    ``{"kernel", "class", "type", "op_name", "calls", "ms", "bytes"}``, per step."""
    by_kernel = {r["name"].replace(".", "_"): r for r in traffic(hlo_text)}
    ns, calls = collections.defaultdict(float), collections.Counter()
    for _, dur, name, _ in events:
        ns[name] += dur
        calls[name] += 1
    rows = []
    for name, total in ns.items():
        r = by_kernel.get(name)
        if r is None:
            continue
        n = calls[name] / steps
        rows.append({"kernel": name, "class": r["class"], "type": r["type"], "op_name": r["op_name"],
                     "calls": n, "ms": total / steps / 1e6, "bytes": (r["read"] + r["written"]) * n})
    return rows


def _without_jit(op_name: str) -> str:
    return re.sub(r"^jit\([^)]*\)/", "", op_name)


def op_group(op_name: str) -> str:
    """What a kernel does, for grouping: its op_name's last three scopes with the layer and
    stack indices dropped ("layers/mlp/fc1/reduce_sum" -> "mlp/fc1/reduce_sum")."""
    parts = [p for p in _without_jit(op_name).split("/") if p]
    parts = [p for p in parts if p not in ("layers", "blocks", "eval_jaxpr") and not re.fullmatch(r"\w+_\d+", p)]
    return "/".join(parts[-3:]) or "(no op_name)"


def _by_group(rows: list[dict]) -> dict[str, list]:
    """{op group: [calls, ms, bytes, excess]} summed over ``rows``."""
    groups = collections.defaultdict(lambda: [0, 0.0, 0.0, 0.0])
    for r in rows:
        g = groups[op_group(r["op_name"])]
        for i, k in enumerate(("calls", "ms", "bytes", "excess")):
            g[i] += r[k]
    return groups


def format_rows(rows: list[dict], bandwidth: float, top: int, small_bytes: float = 1e6) -> str:
    other = [{**r, "excess": r["ms"] - r["bytes"] / bandwidth * 1e3}
             for r in rows if r["class"] not in BANDWIDTH_BOUND]
    ms = sum(r["ms"] for r in other)
    gb = sum(r["bytes"] for r in other) / 1e9
    excess = sum(r["excess"] for r in other)
    out = [f"kernels outside matmuls, attention and convolutions: {len(other)} names, {ms:.2f} ms a step, "
           f"{gb:.1f} GB ({gb / ms if ms else 0:.2f} TB/s); over what the bytes take at "
           f"{bandwidth / 1e12:.2f} TB/s: {excess:.2f} ms", "",
           f"top {top} by time over the bandwidth",
           "| kernel | class | type | calls / step | ms / step | GB / step | TB/s | over ms | op_name (tail) |",
           "|---|---|---|---:|---:|---:|---:|---:|---|"]
    for r in sorted(other, key=lambda r: -r["excess"])[:top]:
        rate = r["bytes"] / r["ms"] / 1e9 if r["ms"] else 0.0
        name = _without_jit(r["op_name"])
        out.append(f"| `{r['kernel']}` | {r['class']} | `{r['type'][:40]}` | {r['calls']:.0f} | {r['ms']:.3f} | "
                   f"{r['bytes'] / 1e9:.3f} | {rate:.2f} | {r['excess']:.3f} | `{name[-70:]}` |")
    groups = _by_group(other)
    out += ["", f"top {top} groups (the op_name's last scopes) by time over the bandwidth",
            "| op group | calls / step | ms / step | GB / step | TB/s | over ms |", "|---|---:|---:|---:|---:|---:|"]
    for name, (n, ms_, b, ex) in sorted(groups.items(), key=lambda kv: -kv[1][3])[:top]:
        out.append(f"| `{name}` | {n:.0f} | {ms_:.3f} | {b / 1e9:.3f} | {b / ms_ / 1e9 if ms_ else 0:.2f} | {ex:.3f} |")
    # kernels whose calls each move under small_bytes: their time is the launch and the tail, not
    # the bytes (run 43's call 4: ~1000 a step of ~2 us, the second passes of column sums)
    small = [r for r in other if r["calls"] and r["bytes"] / r["calls"] < small_bytes]
    n_small = sum(r["calls"] for r in small)
    ms_small = sum(r["ms"] for r in small)
    out += ["", f"kernels under {small_bytes / 1e6:g} MB a call: {n_small:.0f} calls a step, {ms_small:.3f} ms"
            + (f" ({1e3 * ms_small / n_small:.2f} us a call)" if n_small else "")
            + f"; top {top} groups by time", "| op group | calls / step | ms / step |", "|---|---:|---:|"]
    for name, (n, ms_, _, _) in sorted(_by_group(small).items(), key=lambda kv: -kv[1][1])[:top]:
        out.append(f"| `{name}` | {n:.0f} | {ms_:.3f} |")
    return "\n".join(out)


def main(argv=None) -> int:
    from bench.xprof_summary import HLO_FILE, kernel_events, newest_xspace, read_hlo

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("trace_dir")
    p.add_argument("--hlo", help=f"the compiled module's text (plain or .gz); default: TRACE_DIR/{HLO_FILE}")
    p.add_argument("--steps", type=int, default=1, help="steps inside the trace")
    p.add_argument("--bandwidth", type=float, required=True,
                   help="bytes/s to compare with: the card's measured copy rate (the suite's ceilings)")
    p.add_argument("--top", type=int, default=30)
    p.add_argument("--small-bytes", type=float, default=1e6,
                   help="a kernel whose calls each move fewer bytes is counted as launch-bound")
    a = p.parse_args(argv)
    hlo = pathlib.Path(a.hlo) if a.hlo else pathlib.Path(a.trace_dir) / HLO_FILE
    if not hlo.is_file():
        p.error(f"no compiled HLO at {hlo} (pass --hlo)")
    try:
        xspace = newest_xspace(a.trace_dir)
    except FileNotFoundError as e:
        p.error(str(e))
    events, on_device, _ = kernel_events(xspace)
    if not on_device:
        p.error(f"{xspace} has no device plane: a GPU trace is needed")
    print(f"fusion_bandwidth: {xspace}, {a.steps} step(s)")
    print(format_rows(kernel_rows(events, read_hlo(str(hlo)), a.steps), a.bandwidth, a.top, a.small_bytes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
