"""Where a traced XLA program spends its device time: a table from a ``jax.profiler`` trace.

    python bench/xprof_summary.py TRACE_DIR [--hlo compiled.txt[.gz]] [--steps N] [--top 25]

A trace kept by ``--profile-dir`` (bench/train_step.py, bench/policy_latency.py) holds the
compiled module's text as TRACE_DIR/compiled.hlo.txt.gz, which ``--hlo`` defaults to.

Reads the newest ``*.xplane.pb`` under TRACE_DIR with ``jax.profiler.ProfileData`` (no
TensorBoard needed). The executed kernels are, on a GPU, every event on the device plane's
"Stream #..." lines (not its derived "XLA Ops"/"XLA Modules" lines, which repeat them), with
their ``hlo_op`` stat where present; on a CPU, the host threads' events that carry ``hlo_op``.
Reported, per traced step (``--steps``, the number of steps inside the trace):

- busy: the union of kernel intervals on the device (a stream may overlap another), and
  idle = window - busy, where window = first kernel start .. last kernel end. High idle
  means launch overhead or host-side waits.
- by class: the kernel's name classified as matmul (cuBLAS/cuBLASLt/CUTLASS/nvjet kernels),
  attention (cuDNN / flash / fmha fused attention), copy/transpose, collective (NCCL) or
  elementwise/reduction fusion (everything else XLA emitted). Matmul-class time against the
  matmul-class FLOPs says whether the GEMMs themselves run near the card's rate.
- by component: with ``--hlo`` (the compiled module's text, ``compiled.as_text()``), each
  ``hlo_op`` is mapped to its ``metadata={op_name=...}`` and that to the model part whose
  Flax scope it names (vision, projector, decoder, aimg, hrc, dit, proprio, ...); ops outside
  the differentiated loss (no ``jvp(``/``transpose(`` in their op_name) count as "optimizer"
  (gradient clipping and the AdamW update). A GPU kernel without ``hlo_op`` is looked up by
  its own name (a fusion's kernel is the instruction's name, sanitised) and then by the
  "XLA Ops" event enclosing it (library GEMMs); the share of time mapped is printed.
- the top kernels by total time.
"""

from __future__ import annotations

import argparse
import bisect
import collections
import glob
import os
import re
import sys

KERNEL_CLASSES = (
    ("attention", re.compile(r"fmha|flash|cudnn|sdpa|attention", re.I)),
    ("matmul", re.compile(r"gemm|cublas|cutlass|nvjet|xmma|triton_gemm|\bdot\b|^dot", re.I)),
    ("collective", re.compile(r"nccl|all.?reduce|all.?gather|reduce.?scatter", re.I)),
    ("copy/transpose", re.compile(r"copy|transpose|memcpy|memset|dynamic.update.slice", re.I)),
)
# the first component whose pattern occurs in an HLO instruction's op_name wins
COMPONENTS = (
    ("optimizer", re.compile(r"adam|optax|clip_by_global_norm|global_norm|scale_by|apply_updates", re.I)),
    ("vision", re.compile(r"vision|InternViT|ViT", re.I)),
    ("projector", re.compile(r"projector|pixel_shuffle", re.I)),
    ("decoder", re.compile(r"decoder|Qwen", re.I)),
    ("aimg", re.compile(r"aimg|MotionGrounder", re.I)),
    ("hrc", re.compile(r"hrc|HorizonResidual", re.I)),
    ("dit", re.compile(r"\bdit\b|/dit|DiT", re.I)),
    ("proprio", re.compile(r"proprio", re.I)),
    ("loss", re.compile(r"loss|flow|kl", re.I)),
)


def kernel_class(name: str, hlo_op: str = "") -> str:
    for cls, pat in KERNEL_CLASSES:
        if pat.search(name) or (cls in ("matmul", "attention") and pat.search(hlo_op)):
            return cls
    return "fusion/other"


_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(\S+)")
_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")  # unindented, ends with "{"
_OP_NAME = re.compile(r"metadata=\{[^}]*?op_name=\"([^\"]+)\"")
_CALLS = re.compile(r"calls=%?([\w.\-]+)")


def hlo_instructions(text: str) -> dict[str, tuple[str | None, str]]:
    """{instruction name: (op_name metadata or None, result type)} of an HLO module's text.

    An instruction without metadata of its own (a fusion XLA built without it) takes the op_name
    of the computation it calls: its ROOT's, else the first one inside. Each name is also entered
    sanitised ('.' and '-' -> '_'), the form a GPU kernel is named in ("fusion.1000" runs as
    kernel "fusion_1000")."""
    own, calls, in_comp = {}, {}, {}  # name -> (op_name, type); name -> callee; comp -> op_name
    comp, first, root = None, None, None
    for line in text.splitlines():
        m = _COMPUTATION.match(line)
        if m and not line[:1].isspace():
            comp, first, root = m.group(1), None, None
            continue
        if line.startswith("}"):
            if comp is not None:
                in_comp[comp] = root or first
            comp = None
            continue
        m = _INSTRUCTION.match(line)
        if not m:
            continue
        op = _OP_NAME.search(line)
        op = op.group(1) if op else None
        own[m.group(1)] = (op, m.group(2))
        first = first or op
        if line.lstrip().startswith("ROOT") and op:
            root = op
        c = _CALLS.search(line)
        if c:
            calls[m.group(1)] = c.group(1)
    out = {}
    for name, (op, typ) in own.items():
        entry = (op or in_comp.get(calls.get(name, "")), typ)
        out[name] = entry
        out.setdefault(sanitize(name), entry)
    return out


def sanitize(name: str) -> str:
    return re.sub(r"[.\-]", "_", name)


def op_label(name: str) -> str:
    """An XLA Ops event's HLO instruction name: "%fusion.3 = f32[..] fusion(..)" -> "fusion.3"."""
    return name.strip().lstrip("%").split(" ")[0].split("=")[0]


def component_of(op_name: str | None, train: bool = True) -> str:
    """The model part an op_name belongs to. ``train=False`` (an inference program, where no op
    is under ``jvp``) skips the rule that counts ops outside the loss as the optimizer."""
    if not op_name:
        return "unmapped"
    if train and "jvp(" not in op_name and "transpose(" not in op_name and op_name.startswith("jit("):
        # outside the differentiated loss: gradient clipping and the AdamW update (optax
        # names no scopes), e.g. jit(step_fn)/reduce_sum
        return "optimizer"
    for comp, pat in COMPONENTS:
        if pat.search(op_name):
            return comp
    return "other"


def newest_xspace(trace_dir: str) -> str:
    files = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True),
                   key=os.path.getmtime)
    if not files:
        raise FileNotFoundError(f"no *.xplane.pb under {trace_dir!r} (was jax.profiler.trace used?)")
    return files[-1]


def kernel_events(path: str):
    """(kernels, on_device, ops): (start_ns, duration_ns, kernel name, hlo_op) of every executed
    kernel; whether a device plane held them; and (start_ns, duration_ns, HLO op event name) of the
    device's derived "XLA Ops" line (empty on a CPU), which names the op a library kernel
    (cuBLAS "nvjet_...", cuDNN) ran for when the kernel event carries no ``hlo_op``.

    Device planes (``/device:...``) when the trace has any, else the host planes (CPU runs).
    """
    from jax.profiler import ProfileData

    pd = ProfileData.from_file(path)
    planes = list(pd.planes)
    device = [p for p in planes if p.name.startswith("/device:")]
    out, ops = [], []
    for plane in device or planes:
        lines = list(plane.lines)
        for line in lines:
            if device and line.name == "XLA Ops":
                for ev in line.events:
                    label = dict(ev.stats).get("hlo_op") or ev.name
                    ops.append((float(ev.start_ns), float(ev.duration_ns), str(label)))
        # a GPU plane holds the kernels on its "Stream #..." lines, and derived lines ("XLA Ops",
        # "XLA Modules", "Steps") that repeat them: only the streams, so nothing counts twice
        streams = [ln for ln in lines if ln.name.startswith("Stream")]
        for line in streams or lines:
            for ev in line.events:
                hlo_op = dict(ev.stats).get("hlo_op")
                if hlo_op is None and not streams:
                    continue
                out.append((float(ev.start_ns), float(ev.duration_ns), ev.name,
                            "" if hlo_op is None else str(hlo_op)))
    return out, bool(device), ops


def union_ns(intervals) -> float:
    total, end = 0.0, -float("inf")
    for s, e in sorted(intervals):
        if s > end:
            total += e - s
            end = e
        elif e > end:
            total += e - end
            end = e
    return total


def summarize(path: str, hlo_text: str | None = None, steps: int = 1, top: int = 25,
              train: bool = True) -> dict:
    events, on_device, ops = kernel_events(path)
    if not events:
        raise ValueError(f"{path}: no events with an hlo_op stat (empty trace?)")
    out = summarize_events(events, on_device, ops, hlo_text, steps, top, train)
    out["xspace"] = path
    return out


class _OpAt:
    """The XLA Ops event (HLO op name) whose interval holds a time: bisection over starts."""

    def __init__(self, ops):
        self.ops = sorted((s, d, op_label(name)) for s, d, name in ops)
        self.starts = [o[0] for o in self.ops]

    def __call__(self, t: float) -> str | None:
        i = bisect.bisect_right(self.starts, t) - 1
        if i >= 0 and t <= self.ops[i][0] + self.ops[i][1]:
            return self.ops[i][2]
        return None


def summarize_events(events, on_device: bool, ops=(), hlo_text: str | None = None, steps: int = 1,
                     top: int = 25, train: bool = True) -> dict:
    """The summary of :func:`summarize` from :func:`kernel_events`' lists.

    A kernel's component comes from its op_name, looked up by, in turn: its ``hlo_op`` stat,
    its own name (XLA names a fusion's kernel after the instruction, sanitised), and the
    "XLA Ops" event enclosing its start. ``mapped_frac`` is the share of kernel time mapped."""
    if not events:
        raise ValueError("no kernel events (empty trace?)")
    steps = max(1, steps)
    start = min(e[0] for e in events)
    end = max(e[0] + e[1] for e in events)
    busy = union_ns((e[0], e[0] + e[1]) for e in events)
    kernel_sum = sum(e[1] for e in events)
    by_class = collections.Counter()
    by_kernel = collections.Counter()
    count = collections.Counter()
    class_of = {}  # kernel name -> its class (as counted in by_class)
    by_comp = collections.Counter()
    instructions = hlo_instructions(hlo_text) if hlo_text else {}
    names = {k: v for k, v in instructions.items() if v[0]}  # those with an op_name
    op_at = _OpAt(ops)
    where = {}  # kernel name -> (op_name, result type) of its first mapped event

    def lookup(instruction: str | None):  # HLO (or kernel) name -> (op_name, type)
        return (names.get(instruction) or names.get(sanitize(instruction))) if instruction else None

    mapped = 0.0
    copies = collections.Counter()  # copy-class time by the HLO instruction it ran for
    copy_calls = collections.Counter()
    for t0, dur, name, hlo_op in events:
        cls = class_of.setdefault(name, kernel_class(name, hlo_op))
        by_class[cls] += dur
        by_kernel[name] += dur
        count[name] += 1
        if cls == "copy/transpose":
            instr = hlo_op or (op_at(t0) if ops else None) or name
            copies[instr] += dur
            copy_calls[instr] += 1
        if names:
            found = lookup(hlo_op) or lookup(name) or (lookup(op_at(t0)) if ops else None)
            if found:
                where.setdefault(name, found)
            mapped += dur if found else 0.0
            by_comp[component_of(found[0] if found else None, train)] += dur
    ms = lambda ns: ns / 1e6 / steps  # noqa: E731 - per step, in ms
    return {
        "on_device": on_device, "steps": steps, "kernels": len(events) // steps,
        "mapped_frac": mapped / kernel_sum if names and kernel_sum else None,
        "window_ms": ms(end - start), "busy_ms": ms(busy), "kernel_sum_ms": ms(kernel_sum),
        "idle_frac": 1.0 - busy / (end - start) if end > start else 0.0,
        "by_class_ms": {k: ms(v) for k, v in by_class.most_common()},
        "by_component_ms": {k: ms(v) for k, v in by_comp.most_common()},
        "top_kernels": [{"name": k, "ms": ms(v), "calls": count[k] // steps, "class": class_of[k],
                         **_op_and_type(where.get(k))} for k, v in by_kernel.most_common(top)],
        "top_copies": [{"instruction": k, "ms": ms(v), "calls": copy_calls[k] // steps, **_op_and_type(lookup(k))}
                       for k, v in copies.most_common(min(top, 15))],
    }


def trace_calls(call, n: int, hlo_text: str | None, trace_dir: str | None = None, top: int = 25,
                train: bool = True) -> dict:
    """Trace ``n`` runs of ``call()`` (each returns what to wait for) with jax.profiler and
    :func:`summarize` them. Never raises: a profiler failure (e.g. no CUPTI) is the summary's
    ``"error"``, so the timings it follows stand. A temporary trace directory (no
    ``trace_dir``) is removed once summarised, and ``"xspace"`` dropped with it."""
    import shutil
    import tempfile

    import jax

    tmp = trace_dir is None
    trace_dir = trace_dir or tempfile.mkdtemp(prefix="mw_profile_")
    if not tmp and hlo_text:  # kept beside the trace, for `xprof_summary.py TRACE_DIR` later
        save_hlo(trace_dir, hlo_text)
    try:
        with jax.profiler.trace(trace_dir):
            for _ in range(n):
                out = call()
            jax.block_until_ready(out)
        summary = summarize(newest_xspace(trace_dir), hlo_text, steps=n, top=top, train=train)
    except Exception as e:  # noqa: BLE001 - the profile is extra; the timings must survive it
        summary = {"error": f"{type(e).__name__}: {e}"}
    finally:
        if tmp:
            shutil.rmtree(trace_dir, ignore_errors=True)
    if tmp:
        summary.pop("xspace", None)
    return summary


def _op_and_type(found) -> dict:
    """{"op_name", "type"} of a :func:`hlo_instructions` entry, both None where nothing was found."""
    op_name, typ = found or (None, None)
    return {"op_name": op_name, "type": typ}


def format_summary(s: dict) -> str:
    where = "device" if s["on_device"] else "host (no device plane in the trace)"
    lines = [f"profile of {s['steps']} step(s) on the {where}: {s['kernels']} kernels per step; per step: "
             f"window {s['window_ms']:.2f} ms, busy {s['busy_ms']:.2f} ms "
             f"(idle {100 * s['idle_frac']:.1f}%), kernel time summed {s['kernel_sum_ms']:.2f} ms",
             "", "| class | ms / step | % of kernel time |", "|---|---:|---:|"]
    tot = s["kernel_sum_ms"] or 1.0
    for k, v in s["by_class_ms"].items():
        lines.append(f"| {k} | {v:.2f} | {100 * v / tot:.1f} |")
    if s["by_component_ms"]:
        frac = s.get("mapped_frac")
        if frac is not None:
            lines += ["", f"{100 * frac:.1f}% of kernel time mapped to an op_name"]
        lines += ["", "| component | ms / step | % of kernel time |", "|---|---:|---:|"]
        for k, v in s["by_component_ms"].items():
            lines.append(f"| {k} | {v:.2f} | {100 * v / tot:.1f} |")
    detail = any(r.get("op_name") for r in s["top_kernels"])
    lines += ["", "| kernel | class | calls / step | ms / step | %" + (" | result | op_name (tail)" if detail else "")
              + " |", "|---|---|---:|---:|---:|" + ("---|---|" if detail else "")]
    for r in s["top_kernels"]:
        name = r["name"] if len(r["name"]) <= 90 else r["name"][:87] + "..."
        row = f"| `{name}` | {r['class']} | {r['calls']} | {r['ms']:.3f} | {100 * r['ms'] / tot:.1f} |"
        if detail:
            typ = (r.get("type") or "")[:60]
            row += f" `{typ}` | `{op_tail(r.get('op_name'))}` |"
        lines.append(row)
    if s.get("top_copies"):
        lines += ["", "| copy/transpose, by HLO instruction | calls / step | ms / step | result | op_name (tail) |",
                  "|---|---:|---:|---|---|"]
        for r in s["top_copies"]:
            lines.append(f"| `{r['instruction'][:60]}` | {r['calls']} | {r['ms']:.3f} | `{(r.get('type') or '')[:60]}` "
                         f"| `{op_tail(r.get('op_name'))}` |")
    return "\n".join(lines)


def op_tail(op_name: str | None, parts: int = 4) -> str:
    """The last ``parts`` '/'-separated scopes of an op_name, which name the layer and the op."""
    return "/".join(op_name.split("/")[-parts:]) if op_name else ""


HLO_FILE = "compiled.hlo.txt.gz"


def save_hlo(trace_dir: str, hlo_text: str) -> str:
    """Write the compiled module's text, gzipped, as TRACE_DIR/compiled.hlo.txt.gz; its path."""
    import gzip

    os.makedirs(trace_dir, exist_ok=True)
    path = os.path.join(trace_dir, HLO_FILE)
    with gzip.open(path, "wt") as f:
        f.write(hlo_text)
    return path


def read_hlo(path: str) -> str:
    """An HLO module's text from a plain or gzipped file."""
    import gzip

    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        return f.read()


def kept_hlo(xspace: str, trace_dir: str) -> str | None:
    """The compiled.hlo.txt.gz nearest above a trace file, up to TRACE_DIR; None if none."""
    d, top = os.path.dirname(os.path.abspath(xspace)), os.path.abspath(trace_dir)
    while True:
        if os.path.exists(os.path.join(d, HLO_FILE)):
            return os.path.join(d, HLO_FILE)
        if d == top or os.path.dirname(d) == d:
            return None
        d = os.path.dirname(d)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("trace_dir")
    p.add_argument("--hlo", help="the compiled module's text (plain or .gz), for the per-component "
                                 f"split; default: TRACE_DIR/{HLO_FILE} where it exists")
    p.add_argument("--steps", type=int, default=1, help="steps inside the trace")
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--inference", action="store_true",
                   help="an inference program: no optimizer component (nothing is under jvp)")
    a = p.parse_args(argv)
    xspace = newest_xspace(a.trace_dir)
    hlo_path = a.hlo or kept_hlo(xspace, a.trace_dir)
    hlo = read_hlo(hlo_path) if hlo_path else None
    print(format_summary(summarize(xspace, hlo, a.steps, a.top, train=not a.inference)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
