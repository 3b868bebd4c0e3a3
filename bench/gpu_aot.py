"""Compile for an NVIDIA GPU on a machine without one, and count what the compiled program runs.

    python bench/gpu_aot.py step --config full --remat dots_attn --batch 16 train.mu_dtype=bfloat16
    python bench/gpu_aot.py latency --config full --batch 1 model.euler_unroll=true model.dit.scan_unroll=12
    python bench/gpu_aot.py step --config tiny --batch 2 --target h200 --dump-dir /tmp/hlo
    python bench/gpu_aot.py probe --dump-dir tests/data      # the fixtures of tests/test_gpu_aot.py

XLA's deviceless ahead-of-time compile: jax's CUDA plugin builds a topology from a target
description (``--target``: the H100 SXM or the H200 written below, from their public
specifications) instead of a GPU, and ``jit(...).lower(...).compile()`` runs XLA's whole GPU
pipeline (fusion, layout, copy insertion, buffer assignment, scheduling, command buffers) for
that card. Nothing runs, so no figure here is a time. There is no autotuning either: GEMM tile
choices (and any fusion decision that depends on them) can differ from a compile on the card.
cuDNN attention (``attention_impl=cudnn``) stays a custom call in the compiled program; its
kernels are not built here.

What it prints, from the compiled HLO text, per call of the program (each while loop's body
counted as often as its trip count runs it): the instructions that launch work on the card
(fusions by kind, custom calls by target, copies, async fusions); the while loops; the copies,
by what their operand is (a parameter, a constant, a broadcast of zeros...); the async fusions,
by the computation they run in and what they fuse, with the bytes they write (a fusion of a
dynamic slice alone runs as a ``MemcpyD2D`` on the card; an in-place dynamic-update-slice writes
only its update); the fusions that concatenate 8 or more operands inside (with the scans
unrolled, a gradient stack that AdamW's fusion reads layer by layer; docs/PERFORMANCE.md, run
35); and XLA's buffer assignment (arguments, outputs, temporaries). That is the
CPU-side check of the GPU profiles' kernel and ``MemcpyD2D`` counts (docs/PERFORMANCE.md,
"The GPU compile without a GPU"). ``probe`` compiles a 4-layer tower scanned and unrolled, the
smallest case of the towers' weight-slice memcpys.

Needs jax's CUDA plugin of the same version as jax (``pip install "jax[cuda13]==<jax version>"``;
it loads its CUDA libraries from pip, and no driver is needed). ``main`` sets
``JAX_PLATFORMS=cpu`` (the tracing runs on the host) and ``JAX_SKIP_CUDA_CONSTRAINTS_CHECK=1``
(the plugin's start-up check asks a driver for versions) unless they are set.
"""

from __future__ import annotations

import argparse
import collections
import math
import os
import pathlib
import re
import sys

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from bench.hlo_copies import DTYPE_BYTES  # noqa: E402

# Target descriptions (xla's GpuTargetConfigProto, text format), from the cards' public figures:
# SM count, memory size and bandwidth, L2, clock, compute capability 9.0. XLA's cost models read
# the bandwidth and SM count; the fusion and layout passes read the compute capability.
_COMMON = """
  threads_per_block_limit: 1024
  threads_per_warp: 32
  shared_memory_per_block: 49152
  shared_memory_per_core: 233472
  shared_memory_per_block_optin: 232448
  threads_per_core_limit: 2048
  core_count: 132
  fpus_per_core: 128
  block_dim_limit_x: 2147483647
  block_dim_limit_y: 65535
  block_dim_limit_z: 65535
  l2_cache_size: 52428800
  clock_rate_ghz: 1.98
  registers_per_core_limit: 65536
  registers_per_block_limit: 65536
  cuda_compute_capability { major: 9 minor: 0 }
"""
TARGETS = {
    "h100": ("NVIDIA H100 80GB HBM3", 3_352_320_000_000, 84_942_979_072),
    "h200": ("NVIDIA H200", 4_800_000_000_000, 150_754_820_096),
}


def target_config(target: str, dnn_version: tuple[int, int, int] = (9, 19, 0)) -> str:
    """GpuTargetConfigProto text for ``target`` (a key of :data:`TARGETS`)."""
    if target not in TARGETS:
        raise ValueError(f"--target {target!r}: known targets are {sorted(TARGETS)}")
    name, bandwidth, memory = TARGETS[target]
    major, minor, patch = dnn_version
    return (f"gpu_device_info {{{_COMMON}  memory_bandwidth: {bandwidth}\n  device_memory_size: {memory}\n"
            f'  name: "{name}"\n}}\nplatform_name: "CUDA"\n'
            f"dnn_version_info {{ major: {major} minor: {minor} patch: {patch} }}\n"
            f'device_description_str: "{name}"\n')


def gpu_devices(target: str) -> list:
    """The devices of a one-GPU deviceless topology for ``target`` (jax's CUDA plugin, no GPU)."""
    os.environ.setdefault("JAX_SKIP_CUDA_CONSTRAINTS_CHECK", "1")
    from jax.experimental import topologies

    config = target_config(target)
    try:
        topo = topologies.get_topology_desc(platform="cuda", topology_name="cuda",
                                            target_config=config, topology="1x1x1")
    except Exception as e:  # no plugin, or one of another version
        import jax

        raise SystemExit(f"gpu_aot: no deviceless CUDA topology ({type(e).__name__}: {e}). Install jax's "
                         f"CUDA plugin of jax's version: pip install \"jax[cuda13]=={jax.__version__}\"") from e
    return list(topo.devices)


# ----------------------------------------------------------------------------- programs

def compile_step(config: str, overrides: list[str], remat: str, batch: int, devices: list):
    """The sharded train step (``mw_jax.training``) compiled on abstract inputs for ``devices``."""
    from bench.hlo_census import lower_step

    return lower_step(config, overrides, remat, batch, devices).compile()


def compile_latency(config: str, overrides: list[str], batch: int, num_steps: int, param_dtype: str, devices: list):
    """``MotionWeavePolicy.sample_actions`` (bench/policy_latency.py's program: bf16 compute,
    ``param_dtype`` parameters, the hoisted sampler) compiled on abstract inputs for ``devices[0]``."""
    import jax
    import jax.numpy as jnp

    from mw_jax.config import load_config
    from mw_jax.policy import OBS_KEYS, MotionWeavePolicy

    cfg = load_config(config, ["model.dtype=bfloat16", *overrides])
    pol = MotionWeavePolicy(cfg)
    one = jax.sharding.SingleDeviceSharding(devices[0])
    dtype = jnp.dtype(param_dtype)

    def spec(x, cast=False):
        dt = dtype if cast and jnp.issubdtype(x.dtype, jnp.floating) else x.dtype
        return jax.ShapeDtypeStruct(x.shape, dt, sharding=one)

    params = jax.tree_util.tree_map(lambda x: spec(x, cast=True), jax.eval_shape(pol.init, jax.random.PRNGKey(0)))
    obs = {k: spec(jnp.asarray(v)) for k, v in pol.fake_obs(batch).items() if k in OBS_KEYS}
    rng = spec(jax.random.PRNGKey(1))
    sample = jax.jit(pol.sample_actions, static_argnames=("num_steps", "hoist_conditioning"))
    return sample.lower(params, obs, rng, num_steps=num_steps, hoist_conditioning=True).compile()


def compile_probe(devices: list, unrolled: bool, layers: int = 4, dim: int = 256):
    """A tower of ``layers`` blocks ``tanh(h @ a[i]) @ b[i]`` over bf16 weights stacked on a
    layer axis, scanned (``lax.scan``, as ``model.scan_layers`` runs the towers) or unrolled
    (static slices, as ``model.scan_unroll`` >= depth), compiled for ``devices[0]``. The
    scanned one's weight slices are what the full policy's are: dynamic slices that XLA runs as
    async memcpys, two a layer (tests/test_gpu_aot.py keeps both compiled texts)."""
    import jax
    import jax.numpy as jnp

    def scanned(a, b, x):
        return jax.lax.scan(lambda h, w: (jnp.tanh(h @ w[0]) @ w[1], None), x, (a, b))[0]

    def unrolled_(a, b, x):
        for i in range(layers):
            x = jnp.tanh(x @ a[i]) @ b[i]
        return x

    one = jax.sharding.SingleDeviceSharding(devices[0])
    w = jax.ShapeDtypeStruct((layers, dim, dim), jnp.bfloat16, sharding=one)
    x = jax.ShapeDtypeStruct((1, 8, dim), jnp.bfloat16, sharding=one)
    return jax.jit(unrolled_ if unrolled else scanned).lower(w, w, x).compile()


# ----------------------------------------------------------------------------- HLO text

_HEADER = re.compile(r"^(ENTRY\s+)?%?([\w.\-]+)\s*(?:\(.*\))?\s*->.*\{\s*$")
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+) = (.+?) (\w[\w\-]*)\((.*)$")
_ARRAY = re.compile(r"\b(pred|[sufb]f?\d+|bf16)\[([\d,]*)\]")
_OPERAND = re.compile(r"%([\w.\-]+)")


def _bytes(type_text: str) -> int:
    """Bytes of an HLO result type (a tuple's: the sum of its arrays)."""
    return sum(DTYPE_BYTES.get(dt, 4) * math.prod(int(d) for d in dims.split(",") if d)
               for dt, dims in _ARRAY.findall(type_text))


def parse_computations(hlo_text: str) -> tuple[dict[str, list[dict]], str]:
    """Computations of a compiled module's text -> their instructions
    (``{"name", "type", "op", "args", "line"}``), and the entry computation's name."""
    comps, entry, cur = {}, None, None
    for line in hlo_text.splitlines():
        if cur is None:
            m = _HEADER.match(line)
            if m:
                cur = m.group(2)
                comps[cur] = []
                if m.group(1):
                    entry = cur
            continue
        if line.startswith("}"):
            cur = None
            continue
        m = _INSTR.match(line)
        if m:
            name, type_text, op, rest = m.groups()
            comps[cur].append({"name": name, "type": type_text, "op": op, "args": rest, "line": line})
    if entry is None:
        raise ValueError("no ENTRY computation in the HLO text")
    return comps, entry


def _attr(line: str, key: str) -> str | None:
    m = re.search(rf"\b{key}=%?([\w.\-]+)", line)
    return m.group(1) if m else None


def _trip_count(line: str) -> int | None:
    m = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
    return int(m.group(1)) if m else None


def _async_output(type_text: str) -> str:
    """The output of a ``fusion-start``'s type ``((operands...), output, u32[])``."""
    depth = 0
    for i, ch in enumerate(type_text):
        depth += ch == "("
        depth -= ch == ")"
        if depth == 1 and ch == ")":  # the operand tuple closed
            rest = type_text[i + 1:].lstrip(", ")
            return rest.rsplit(", u32[]", 1)[0].split("{")[0]
    return "?"


def _written_bytes(fused: list[dict], out_type: str) -> int:
    """Bytes a fusion writes: its output's, except for an in-place dynamic-update-slice, which
    writes only its update (the fused computation's ``dynamic-update-slice`` operand 1)."""
    types = {i["name"]: i["type"] for i in fused}
    updates = [i for i in fused if i["op"] == "dynamic-update-slice"]
    if not updates:
        return _bytes(out_type)
    total = 0
    for u in updates:
        ops = _OPERAND.findall(u["args"])
        total += _bytes(types.get(ops[1], "")) if len(ops) > 1 else 0
    return total


def _launch_kind(ins: dict) -> str | None:
    """What a top-level instruction of a GPU computation runs on the card, or None (tuples,
    parameters, bitcasts, control flow...)."""
    op = ins["op"]
    if op == "fusion":
        kind = _attr(ins["line"], "kind") or "?"
        m = re.search(r'"kind":"([\w$]+)"', ins["line"])
        return f"fusion {m.group(1) if m else kind}"
    if op == "custom-call":
        m = re.search(r'custom_call_target="([^"]+)"', ins["line"])
        return f"custom-call {m.group(1) if m else '?'}"
    if op in ("copy", "copy-start"):
        return "copy"
    if op == "fusion-start":  # an async fusion on another stream; a dynamic slice of a loop's
        return "async fusion"  # stacked operand runs as a device-to-device memcpy (MemcpyD2D)
    if op in ("all-reduce", "all-gather", "reduce-scatter", "all-to-all", "collective-permute",
              "all-reduce-start", "all-gather-start", "collective-permute-start"):
        return op
    if op in ("dynamic-update-slice", "dynamic-slice", "slice", "concatenate", "pad", "transpose",
              "reduce", "broadcast", "convert", "select", "iota", "sort", "gather", "scatter",
              "add", "multiply", "dot", "convolution", "rng-bit-generator", "cholesky", "triangular-solve"):
        return f"op {op}"  # an unfused op: a kernel of its own
    return None


def loop_multipliers(comps: dict[str, list[dict]], entry: str) -> dict[str, int]:
    """How many times each computation reached from ``entry`` through while loops, conditionals,
    calls and command buffers runs per call of the program (trip counts multiplied; a loop of
    unknown trip count counts once)."""
    mult = {entry: 1}
    order = [entry]
    while order:
        c = order.pop()
        for ins in comps.get(c, []):
            subs = []
            if ins["op"] == "while":
                n = _trip_count(ins["line"]) or 1
                subs = [(_attr(ins["line"], "body"), n), (_attr(ins["line"], "condition"), n + 1)]
            elif ins["op"] in ("call", "conditional") or (
                    ins["op"] == "custom-call" and "command_buffer" in ins["line"]):
                for key in ("to_apply", "calls", "true_computation", "false_computation"):
                    if _attr(ins["line"], key):
                        subs.append((_attr(ins["line"], key), 1))
                m = re.search(r"branch_computations=\{([^}]*)\}", ins["line"])
                if m:
                    subs += [(b.strip().lstrip("%"), 1) for b in m.group(1).split(",")]
            for s, n in subs:
                if s and s in comps and s not in mult:
                    mult[s] = mult[c] * n
                    order.append(s)
    return mult


CONCAT_MIN = 8  # operands of a fused concatenate worth listing (an unrolled tower's stack)


def _widest_concat(fused: list[dict]) -> int:
    """The most operands any ``concatenate`` of a fused computation joins (0: none)."""
    return max((len(_OPERAND.findall(i["args"].split(")")[0])) for i in fused if i["op"] == "concatenate"),
               default=0)


def census(hlo_text: str) -> dict:
    """Launches and copies per call of a compiled GPU program (see the module docstring)."""
    comps, entry = parse_computations(hlo_text)
    mult = loop_multipliers(comps, entry)
    launches = collections.Counter()
    concats = []  # fusions that concatenate >= CONCAT_MIN operands
    copies = []
    slices = []  # async fusions: what they fuse, the bytes they write
    loops = []
    for c, n in mult.items():
        produced = {ins["name"]: ins for ins in comps[c]}
        for ins in comps[c]:
            kind = _launch_kind(ins)
            if kind:
                launches[kind] += n
            if ins["op"] == "while":
                loops.append({"in": c, "body": _attr(ins["line"], "body"), "trips": _trip_count(ins["line"]),
                              "runs": n})
            if ins["op"] == "fusion":
                fused = comps.get(_attr(ins["line"], "calls") or "", [])
                width = _widest_concat(fused)
                if width >= CONCAT_MIN:
                    concats.append({"name": ins["name"], "kind": _attr(ins["line"], "kind") or "?",
                                    "operands": width, "reduces": any(i["op"] == "reduce" for i in fused),
                                    "runs": n})
            if kind == "async fusion":
                called = _attr(ins["line"], "calls") or ""
                root_ops = {i["op"] for i in comps.get(called, [])} - {"parameter", "constant", "bitcast", "tuple"}
                out = _async_output(ins["type"])
                slices.append({"computation": c, "name": ins["name"], "fused": "+".join(sorted(root_ops)),
                               "type": out, "bytes": _written_bytes(comps.get(called, []), out), "runs": n})
            if kind == "copy":
                ops = _OPERAND.findall(ins["args"])
                src = produced.get(ops[0]) if ops else None
                what = src["op"] if src else "?"
                if src and src["op"] == "fusion" and "broadcast" in src["name"]:
                    what = "fusion (broadcast)"
                copies.append({"computation": c, "name": ins["name"], "type": ins["type"].split("{")[0],
                               "bytes": _bytes(ins["type"]), "operand": what, "runs": n})
    return {"entry": entry, "launches": launches, "copies": copies, "async": slices, "loops": loops,
            "multipliers": mult, "concats": concats}


def _grouped(items: list[dict], key) -> tuple[int, float, list[str]]:
    """Runs and MB written per call of ``items`` (``{"runs", "bytes"}``) in all, and a table row
    ``| key... | runs | MB |`` per ``key(item)``, most bytes first."""
    by = collections.defaultdict(lambda: [0, 0])
    for it in items:
        by[key(it)][0] += it["runs"]
        by[key(it)][1] += it["runs"] * it["bytes"]
    rows = [f"| {' | '.join(k)} | {n} | {b / 1e6:.1f} |" for k, (n, b) in sorted(by.items(), key=lambda kv: -kv[1][1])]
    return sum(it["runs"] for it in items), sum(it["runs"] * it["bytes"] for it in items) / 1e6, rows


def format_census(c: dict, top: int) -> str:
    out = []
    total = sum(c["launches"].values())
    out.append(f"launches per call: {total} (instructions that run work on the card; trip counts applied)")
    out.append("| what | per call |\n|---|---:|")
    for k, v in c["launches"].most_common():
        out.append(f"| {k} | {v} |")
    out.append(f"\nwhile loops: {len(c['loops'])}")
    out.append("| body | in | trips | runs of the loop per call |\n|---|---|---:|---:|")
    for lp in c["loops"]:
        out.append(f"| {lp['body']} | {lp['in']} | {lp['trips']} | {lp['runs']} |")
    entry = c["entry"]
    n, mb, rows = _grouped(c["copies"], lambda cp: ("entry" if cp["computation"] == entry else "loop body",
                                                   cp["operand"]))
    out.append(f"\ncopies per call: {n}, {mb:.1f} MB written")
    out.append("| where | operand | copies per call | MB |\n|---|---|---:|---:|")
    out += rows
    n, mb, rows = _grouped(c["async"], lambda sl: (sl["computation"], sl["fused"]))
    out.append(f"\nasync fusions per call (each a MemcpyD2D where it fuses only a slice): {n}, {mb:.1f} MB written")
    out.append("| computation | fused ops | per call | MB |\n|---|---|---:|---:|")
    out += rows
    by = collections.Counter((cc["kind"], cc["operands"], cc["reduces"]) for cc in c["concats"]
                             for _ in range(cc["runs"]))
    out.append(f"\nfusions that concatenate >= {CONCAT_MIN} operands, per call: {sum(by.values())} (with the "
               f"scans unrolled, a gradient stack read piecewise by its consumer; a reduce inside: AdamW's)")
    out.append("| fusion kind | operands | reduces | per call |\n|---|---:|---|---:|")
    for (kind, width, red), v in sorted(by.items()):
        out.append(f"| {kind} | {width} | {'yes' if red else 'no'} | {v} |")
    out.append(f"\nlargest copies (bytes x runs), top {top}")
    out.append("| computation | copy | type | operand | runs | MB per call |\n|---|---|---|---|---:|---:|")
    for cp in sorted(c["copies"], key=lambda r: -r["bytes"] * r["runs"])[:top]:
        out.append(f"| {cp['computation']} | {cp['name']} | {cp['type']} | {cp['operand']} | {cp['runs']} | "
                   f"{cp['bytes'] * cp['runs'] / 1e6:.1f} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("program", choices=("step", "latency", "probe"),
                   help="the train step, the policy call, or a 4-layer probe tower scanned and unrolled")
    p.add_argument("overrides", nargs="*", help="config overrides key=value")
    p.add_argument("--config", default="full", help="config name or path")
    p.add_argument("--target", default="h100", choices=sorted(TARGETS), help="the card to compile for")
    p.add_argument("--remat", default="dots_attn", help="step: the remat policy")
    p.add_argument("--batch", type=int, default=None, help="global batch (default: 16 for step, 1 for latency)")
    p.add_argument("--num-steps", type=int, default=10, help="latency: Euler steps")
    p.add_argument("--param-dtype", default="bfloat16", help="latency: parameter dtype")
    p.add_argument("--adam", default="mw_jax", choices=("mw_jax", "optax"),
                   help="step with train.mu_dtype=bfloat16: mw_jax's update from the stored moment "
                        "(training.scale_by_adam_stored_mu) or optax's scale_by_adam (bench/train_step.py's "
                        "TRAIN_STEP_ADAM=optax)")
    p.add_argument("--top", type=int, default=15)
    p.add_argument("--dump-dir", default=None, help="write the compiled HLO text here")
    a = p.parse_intermixed_args(argv)
    # before jax starts its backends: the host runs the program's tracing, and the CUDA plugin,
    # which has no GPU to check its libraries against, compiles
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    os.environ.setdefault("JAX_SKIP_CUDA_CONSTRAINTS_CHECK", "1")
    import jax

    devices = gpu_devices(a.target)
    batch = a.batch or (16 if a.program == "step" else 1)
    if a.adam == "optax":
        from bench.train_step import use_optax_adam

        use_optax_adam()
    header = (f"target {TARGETS[a.target][0]} (deviceless, no autotuning); jax {jax.__version__}")
    if a.program == "probe":
        for variant in ("scanned", "unrolled"):
            text = compile_probe(devices, unrolled=variant == "unrolled").as_text()
            if a.dump_dir:
                pathlib.Path(a.dump_dir).mkdir(parents=True, exist_ok=True)
                (pathlib.Path(a.dump_dir) / f"probe_{variant}_{a.target}.hlo.txt").write_text(text)
            print(f"gpu_aot: probe tower, {variant}, {header}")
            print(format_census(census(text), a.top) + "\n")
        return 0
    if a.program == "step":
        compiled = compile_step(a.config, a.overrides, a.remat, batch, devices)
    else:
        compiled = compile_latency(a.config, a.overrides, batch, a.num_steps, a.param_dtype, devices)
    text = compiled.as_text()
    if a.dump_dir:
        d = pathlib.Path(a.dump_dir)
        d.mkdir(parents=True, exist_ok=True)
        (d / f"{a.program}_{a.target}_b{batch}.hlo.txt").write_text(text)
    c = census(text)
    print(f"gpu_aot: {a.program}, config {a.config}, batch {batch}, {header}; overrides {' '.join(a.overrides) or '-'}"
          + (f"; remat {a.remat}, adam {a.adam}" if a.program == "step" else f"; {a.num_steps} steps, {a.param_dtype} params"))
    print(format_census(c, a.top))
    mem = compiled.memory_analysis()
    if mem is not None:
        gib = lambda b: f"{b / 2 ** 30:.2f}"  # noqa: E731
        print(f"\nbuffers (XLA's buffer assignment, GiB): arguments {gib(mem.argument_size_in_bytes)}, outputs "
              f"{gib(mem.output_size_in_bytes)}, aliased {gib(mem.alias_size_in_bytes)}, temporaries "
              f"{gib(mem.temp_size_in_bytes)}, code {gib(mem.generated_code_size_in_bytes)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
