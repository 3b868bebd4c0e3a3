"""Whole-buffer copies in the compiled train step: which large buffers XLA copies outside its loops.

    python bench/hlo_copies.py --config full --remat dots_attn --batch 16 train.mu_dtype=bfloat16
    python bench/hlo_copies.py --config tiny --remat dots --batch 2 --top 5

Compiles (does not run) the sharded train step of ``mw_jax.training`` on abstract inputs for
this machine's backend (on a CPU in ~30 s for the full config; no accelerator needed) and lists
the ``copy`` instructions of the entry computation, i.e. copies of whole buffers made once per
step rather than per layer, with the bytes each writes, and whether its operand is a
``broadcast`` (a buffer of zeros). The scanned towers' stacked outputs (the residuals remat
saves, the stacked gradients) start as such a broadcast (jax's scan lowering,
``_empty_array``); where one broadcast is the initial value of several loop buffers, XLA must
copy it into each but the first. A CPU compile shows what the program asks for; the GPU build's
fusion and copy decisions are its own. ``bench/gpu_aot.py`` compiles the same step for a GPU
without one: that build makes none of these copies (docs/PERFORMANCE.md, "The GPU compile
without a GPU"), so the figures here describe the CPU build only.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import re
import sys

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "bf16": 2, "f16": 2, "s16": 2, "u16": 2, "s32": 4, "u32": 4,
               "f32": 4, "s64": 8, "u64": 8, "f64": 8}  # bytes per element of an HLO element type
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+) = (\w+)\[([\d,]*)\]\S* (\w[\w\-]*)\(([^)]*)\)")


def entry_copies(hlo_text: str) -> list[dict]:
    """Copies in the ENTRY computation of a compiled module's text, largest first:
    ``{"name", "type", "bytes", "operand", "of_broadcast"}``."""
    start = hlo_text.find("\nENTRY")
    if start < 0:
        raise ValueError("no ENTRY computation in the HLO text")
    body = hlo_text[start + 1:]
    body = body[:body.find("\n}")] if "\n}" in body else body
    produced_by = {}  # name -> (opcode, name mentions "broadcast")
    rows = []
    for line in body.splitlines()[1:]:
        m = _INSTR.match(line)
        if not m:
            continue
        name, dtype, dims, opcode, args = m.groups()
        produced_by[name] = opcode, "broadcast" in name
        if opcode != "copy":
            continue
        operand = args.strip().lstrip("%")
        op_code, named_broadcast = produced_by.get(operand, ("", False))
        rows.append({
            "name": name, "type": f"{dtype}[{dims}]", "operand": operand,
            "bytes": DTYPE_BYTES.get(dtype, 4) * math.prod(int(d) for d in dims.split(",") if d),
            "of_broadcast": op_code == "broadcast" or named_broadcast,
        })
    return sorted(rows, key=lambda r: -r["bytes"])


def compile_step_text(config: str, overrides: list[str], remat: str, batch: int) -> str:
    """The compiled train step's HLO text (scanned towers, abstract inputs) on this backend."""
    from bench.hlo_census import lower_step

    return lower_step(config, overrides, remat, batch).compile().as_text()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="full", help="config name or path")
    p.add_argument("overrides", nargs="*", help="config overrides key=value")
    p.add_argument("--remat", default="dots_attn")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--top", type=int, default=12)
    a = p.parse_args(argv)
    import jax

    rows = entry_copies(compile_step_text(a.config, a.overrides, a.remat, a.batch))
    zeros = [r for r in rows if r["of_broadcast"]]
    gb = lambda rs: sum(r["bytes"] for r in rs) / 1e9  # noqa: E731
    print(f"backend {jax.default_backend()}, jax {jax.__version__}; config {a.config} {' '.join(a.overrides)}, "
          f"remat {a.remat}, batch {a.batch}")
    print(f"entry-computation copies: {len(rows)}, {gb(rows):.2f} GB written; of a broadcast: {len(zeros)}, "
          f"{gb(zeros):.2f} GB")
    print("| copy | result | GB | operand | of a broadcast |\n|---|---|---:|---|---|")
    for r in rows[:a.top]:
        print(f"| `{r['name']}` | `{r['type']}` | {r['bytes'] / 1e9:.3f} | `{r['operand']}` | "
              f"{'yes' if r['of_broadcast'] else 'no'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
