"""Memory traffic of a compiled GPU program, kernel by kernel: where the time outside the matmuls goes.

    python bench/hlo_traffic.py /tmp/hlo/step_h200_b16.hlo.txt --bandwidth 4.8e12
    python bench/gpu_aot.py step --target h200 --dump-dir /tmp/hlo train.mu_dtype=bfloat16   # writes the HLO

Reads the compiled HLO text that ``bench/gpu_aot.py --dump-dir`` writes (or any compiled GPU
module's text) and, for every instruction that launches work on the card, counts the bytes it
reads and writes in HBM per call of the program (each while loop's body counted as often as its
trip count runs it):

- reads: each operand's bytes, except where the fused computation only slices the operand
  (``dynamic-slice``, ``slice``, ``gather``: the bytes taken, also when an element-wise
  ``convert``/``bitcast``/``copy``/``reshape`` comes between: a layer's weights cast and taken
  from the stack) or only updates it in place
  (the buffer of a ``dynamic-update-slice`` or ``scatter``: nothing read);
- writes: the output's bytes, except for an in-place dynamic-update-slice or scatter (the
  update's bytes).

It groups them by class (matmul, attention, Triton normalisation/softmax fusions, other fusions,
async memcpys, copies); by model component and pass, every class (the launches each part of the
model makes, e.g. the DiT's in the sampler); and by component, pass and class outside the
matmuls. Components and passes come from each instruction's ``op_name``: the vision tower, the
decoder, the DiT, AIMG, HRC, the loss; forward ``jvp(...)``, backward ``transpose(jvp(...))``;
the rest is the optimizer and the gradient norm. Last, the largest kernels. ``ms at bandwidth`` is bytes / bandwidth: the least time a kernel that only streams its
bytes can take. For the non-matmul kernels that is the bound that matters; matmuls and attention
are bound by their FLOPs instead (bench/flops.py). Operands that a fusion reads more than once,
or caches in L2, make the real traffic differ; this counts each operand once.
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

from bench.gpu_aot import (  # noqa: E402
    _ARRAY, _OPERAND, _async_output, _attr, _bytes, _launch_kind, _written_bytes, loop_multipliers, parse_computations)

# a component is the first of these found in an instruction's op_name
COMPONENTS = (("vision", "/vision"), ("projector", "projector"), ("decoder", "/decoder"), ("aimg", "/aimg"),
              ("hrc", "/hrc"), ("dit", "/dit"), ("loss", "flow_matching_loss"), ("loss", "motion_loss"))
_OP_NAME = re.compile(r'op_name="([^"]*)"')


def operand_names(args: str) -> list[str]:
    """The operand names of an instruction's argument text (what follows ``op(``), up to the
    parenthesis that closes the operand list (attributes such as ``calls=%f`` are not operands)."""
    depth = 0
    for i, ch in enumerate(args):
        if ch == "(":
            depth += 1
        elif ch == ")":
            if depth == 0:
                return _OPERAND.findall(args[:i])
            depth -= 1
    return _OPERAND.findall(args)


_PASSTHROUGH = ("convert", "bitcast", "copy", "reshape")  # one operand, each output element from one input element


def _elements(type_text: str) -> int:
    return sum(math.prod(int(d) for d in dims.split(",") if d) for _, dims in _ARRAY.findall(type_text))


def _parameter_reads(fused: list[dict]) -> dict[int, int | None]:
    """For a fused computation: parameter index -> bytes it reads of that operand when every use
    of the parameter slices or gathers from it (the slices' bytes), directly or through
    element-wise :data:`_PASSTHROUGH` ops (``convert`` then ``slice``: a layer's weights cast and
    taken from the stack; the elements taken, at the parameter's bytes each), or is the buffer
    of an in-place dynamic-update-slice or scatter (0); None where some use reads it whole."""
    params = {}
    for ins in fused:
        if ins["op"] == "parameter":
            m = re.match(r"\s*(\d+)\)", ins["args"])
            if m:
                params[ins["name"]] = int(m.group(1))
    uses = collections.defaultdict(list)
    for ins in fused:
        for pos, o in enumerate(operand_names(ins["args"])):
            uses[o].append((ins, pos))

    def sliced(name: str, direct: bool) -> int | None:  # elements read of value ``name``; None: all
        total = 0
        for ins, pos in uses.get(name, []):
            if ins["op"] in ("dynamic-slice", "slice", "gather") and pos == 0:
                total += _elements(ins["type"])  # the rows it takes
            elif direct and ins["op"] in ("dynamic-update-slice", "scatter") and pos == 0:
                pass  # the buffer updated in place
            elif ins["op"] in ("dynamic-slice", "dynamic-update-slice") and pos >= 2:
                pass  # an index scalar
            elif ins["op"] in _PASSTHROUGH and not ins["line"].lstrip().startswith("ROOT"):
                inner = sliced(ins["name"], False)
                if inner is None:
                    return None
                total += inner
            else:
                return None
        return total

    out = {}
    types = {ins["name"]: ins["type"] for ins in fused}
    for name, idx in params.items():
        n = sliced(name, True)
        full_bytes, full_elements = _bytes(types[name]), _elements(types[name])
        out[idx] = None if n is None else (n * full_bytes // full_elements if full_elements else 0)
    return out


def classify(ins: dict, kind: str) -> str:
    """A launched instruction's class: matmul, attention, conv, triton (normalisation and softmax
    fusions), fusion, async memcpy, copy, or its launch kind."""
    line = ins["line"]
    if "gemm" in kind or "cublas" in kind:
        return "matmul"
    if "fmha" in kind:
        return "attention"
    if "cudnn$conv" in kind:
        return "conv"
    if kind == "fusion __triton":
        return "triton"
    if kind == "async fusion":
        return "async memcpy" if "dynamic_slice" in line or "dynamic-slice" in line else "async fusion"
    if kind.startswith("fusion"):
        return "fusion"
    return kind


def component(op_name: str) -> tuple[str, str]:
    """(component, pass) of an op_name: the component is the first of COMPONENTS it names
    ("other": the optimizer and the gradient norm); the pass is backward for ``transpose(jvp(``,
    forward for ``jvp(``, else "-"."""
    comp = next((c for c, key in COMPONENTS if key in op_name), "other")
    phase = "backward" if "transpose(jvp(" in op_name else "forward" if "jvp(" in op_name else "-"
    return comp, phase


def traffic(hlo_text: str) -> list[dict]:
    """Every launched instruction of a compiled GPU module: ``{"computation", "name", "class",
    "component", "pass", "read", "written", "runs", "type", "op_name"}`` (bytes per run)."""
    comps, entry = parse_computations(hlo_text)
    mult = loop_multipliers(comps, entry)
    rows = []
    for c, n in mult.items():
        types = {ins["name"]: ins["type"] for ins in comps[c]}
        for ins in comps[c]:
            kind = _launch_kind(ins)
            if not kind:
                continue
            ops = operand_names(ins["args"])
            called = _attr(ins["line"], "calls")
            fused = comps.get(called, []) if called else []
            out_type = _async_output(ins["type"]) if ins["op"] == "fusion-start" else ins["type"]
            written = _written_bytes(fused, out_type) if fused else _bytes(out_type)
            scatters = [i for i in fused if i["op"] == "scatter"]
            if scatters:  # in place: it writes its updates (operand 2)
                ftypes = {i["name"]: i["type"] for i in fused}
                written = sum(_bytes(ftypes.get((operand_names(i["args"]) + ["", "", ""])[2], "")) for i in scatters)
            reads = _parameter_reads(fused) if fused else {}
            read = 0
            for i, o in enumerate(ops):
                full = _bytes(types.get(o, ""))
                r = reads.get(i)
                read += full if r is None else min(r, full)
            m = _OP_NAME.search(ins["line"])
            op_name = m.group(1) if m else ""
            comp, phase = component(op_name)
            rows.append({"computation": c, "name": ins["name"], "class": classify(ins, kind), "component": comp,
                         "pass": phase, "read": read, "written": written, "runs": n,
                         "type": out_type.split("{")[0], "op_name": op_name})
    return rows


def _table(rows: list[dict], key, bandwidth: float, title: str) -> list[str]:
    by = collections.defaultdict(lambda: [0, 0.0])
    for r in rows:
        k = key(r)
        by[k][0] += r["runs"]
        by[k][1] += r["runs"] * (r["read"] + r["written"])
    heads = title.split(" | ")
    out = [f"| {title} | launches | GB | ms at bandwidth |", "|" + "---|" * len(heads) + "---:|---:|---:|"]
    for k, (n, b) in sorted(by.items(), key=lambda kv: -kv[1][1]):
        out.append(f"| {' | '.join(k)} | {n} | {b / 1e9:.2f} | {b / bandwidth * 1e3:.2f} |")
    return out


def format_traffic(rows: list[dict], bandwidth: float, top: int) -> str:
    total = sum(r["runs"] * (r["read"] + r["written"]) for r in rows)
    other = [r for r in rows if r["class"] not in ("matmul", "attention", "conv")]
    other_b = sum(r["runs"] * (r["read"] + r["written"]) for r in other)
    out = [f"HBM traffic per call: {total / 1e9:.1f} GB in {sum(r['runs'] for r in rows)} launches "
           f"({total / bandwidth * 1e3:.1f} ms at {bandwidth / 1e12:.2f} TB/s); outside matmuls, attention "
           f"and convolutions: {other_b / 1e9:.1f} GB, {other_b / bandwidth * 1e3:.1f} ms", ""]
    out += _table(rows, lambda r: (r["class"],), bandwidth, "class")
    out.append("")
    out += _table(rows, lambda r: (r["component"], r["pass"]), bandwidth, "component | pass (every class)")
    out.append("")
    out += _table(other, lambda r: (r["component"], r["pass"], r["class"]), bandwidth, "component | pass | class")
    out.append(f"\nlargest kernels outside matmuls, attention and convolutions (bytes x runs), top {top}")
    out.append("| class | type | runs | GB read | GB written | ms | op_name |\n|---|---|---:|---:|---:|---:|---|")
    for r in sorted(other, key=lambda r: -r["runs"] * (r["read"] + r["written"]))[:top]:
        b = r["runs"] * (r["read"] + r["written"])
        name = re.sub(r"^jit\([^)]*\)/", "", r["op_name"])
        out.append(f"| {r['class']} | {r['type'][:48]} | {r['runs']} | {r['runs'] * r['read'] / 1e9:.2f} | "
                   f"{r['runs'] * r['written'] / 1e9:.2f} | {b / bandwidth * 1e3:.2f} | {name[-110:]} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("hlo", help="compiled HLO text (bench/gpu_aot.py --dump-dir writes it)")
    p.add_argument("--bandwidth", type=float, default=4.8e12, help="HBM bytes/s for the ms column (H200: 4.8e12)")
    p.add_argument("--top", type=int, default=25)
    a = p.parse_args(argv)
    path = pathlib.Path(a.hlo)
    if not path.is_file():
        p.error(f"no HLO text at {path}")
    print(f"hlo_traffic: {path}")
    print(format_traffic(traffic(path.read_text()), a.bandwidth, a.top))
    return 0


if __name__ == "__main__":
    sys.exit(main())
