"""The most the train step could gain from MLP activations fused into their matmuls' epilogues.

  python bench/epilogue_bound.py [--config full] [--batch 16] [--bandwidth 2.84e12]
                                 [--step-ms 183.34 --peer-ms 260.14] [key=value ...]

XLA runs each MLP's activation in a kernel of its own beside the matmuls: the forward GEMM
writes its output to device memory and the activation's kernel reads it back; in the backward,
the GEMM that forms the gradient at the activation's output writes it and the activation's
derivative kernel reads it back. A GEMM kernel with the activation in its epilogue (what
cuBLASLt offers for ReLU and the tanh GELU, not for the erf GELU nor a gated SiLU, and what XLA
does not emit for these) would skip those round trips. Per MLP and step, with M = batch x the
rows the MLP runs on and F its hidden width, activations of ``--act-bytes`` (2, bfloat16):

  GELU MLP (fc1 -> GELU -> fc2)      forward: the read of fc1's output            M F
                                     backward: fc2's input gradient, written and read  2 M F
  gated MLP (gate, up -> silu(g) u)  forward: the reads of gate and up            2 M F
                                     backward: down's input gradient, written and read 2 M F

Everything else those kernels move stays: the saved pre-activations the backward reads, the
activation's output fc2 reads, and the gradients the next GEMMs read. So this is an upper bound
on the bytes such fusions save, and the time is those bytes at ``--bandwidth`` (the copy rate
bench/ceilings.py measured: 2.84 TB/s on run 43's H100), assuming the fused GEMMs run as fast as
the unfused ones. With ``--step-ms`` and ``--peer-ms`` the table ends with the step a 1.5x rate
needs and how much of the gap the bound covers. The rows each MLP runs on:

  vision      B x T_v  (1 + grid^2 tokens, padded to even under cuDNN attention as the tower is)
  projector   B x N_v
  decoder     B x s    (bench/flops.py ``decoder_tokens``)
  dit         B x T    (the DiT's tokens in one training call: horizon, plus the context under
                        the prefix condition)

Pure arithmetic on CPU; the table is printed last.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

from bench.flops import decoder_tokens, dit_tokens  # noqa: E402
from mw_jax.config import Config, load_config  # noqa: E402

COPY_TBPS_H100 = 2.84  # run 43's H100 (docs/PERFORMANCE.md, "What limits each figure")
TARGET_RATIO = 1.5  # issue #7: >= 1.5x the peer's step rate


def step_vision_tokens(cfg: Config) -> int:
    """T_v as the train step runs the ViT (``VisionConfig.tower_tokens``: padded under cuDNN)."""
    return cfg.model.vision.tower_tokens


def mlps(cfg: Config, batch: int) -> list[dict]:
    """One row per MLP: name, kind ("gelu" | "gated"), activation, layers, rows M, hidden width F."""
    m = cfg.model
    v, dec, d = m.vision, m.decoder, m.dit
    rows = [
        ("vision", "gelu", "erf GELU", v.num_layers, batch * step_vision_tokens(cfg), v.mlp_dim),
        ("projector", "gelu", "erf GELU", 1, batch * m.num_visual_tokens, dec.hidden_size),
        ("decoder", "gated", "silu(gate) x up", dec.num_layers, batch * decoder_tokens(cfg),
         dec.intermediate_size),
        ("dit", "gelu", "tanh GELU", d.depth, batch * dit_tokens(cfg), d.mlp_ratio * d.width),
    ]
    keys = ("name", "kind", "activation", "layers", "rows", "width")
    return [dict(zip(keys, r)) for r in rows]


def saved_bytes(mlp: dict, act_bytes: int = 2) -> dict[str, int]:
    """Bytes a step's epilogue fusions of this MLP would not move: forward, backward (all layers)."""
    mf = mlp["layers"] * mlp["rows"] * mlp["width"] * act_bytes
    forward = mf if mlp["kind"] == "gelu" else 2 * mf
    return {"forward": forward, "backward": 2 * mf}


def bound(cfg: Config, batch: int, bandwidth: float, act_bytes: int = 2) -> list[dict]:
    """The rows of the table: each MLP's saved bytes and their time at ``bandwidth`` (bytes/s)."""
    rows = []
    for mlp in mlps(cfg, batch):
        b = saved_bytes(mlp, act_bytes)
        rows.append({**mlp, **b, "ms": 1e3 * (b["forward"] + b["backward"]) / bandwidth})
    return rows


def gap_to_target(step_ms: float, peer_ms: float, ratio: float = TARGET_RATIO) -> dict[str, float]:
    """The step that runs ``ratio`` x the peer's rate, and how far the measured step is from it."""
    target = peer_ms / ratio
    return {"ratio": peer_ms / step_ms, "target_ms": target, "gap_ms": step_ms - target}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="full")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--bandwidth", type=float, default=COPY_TBPS_H100 * 1e12,
                    help="bytes/s the saved traffic would have moved at (default: run 43's H100 copy rate)")
    ap.add_argument("--act-bytes", type=int, default=2, help="bytes of an activation (2: bfloat16)")
    ap.add_argument("--step-ms", type=float, help="a measured mw_jax step (back to back)")
    ap.add_argument("--peer-ms", type=float, help="the peer's step on the same card and call")
    ap.add_argument("overrides", nargs="*", help="config overrides key=value (e.g. the step's options)")
    args = ap.parse_args(argv)
    if (args.step_ms is None) != (args.peer_ms is None):
        ap.error("--step-ms and --peer-ms go together")
    if args.bandwidth <= 0:
        ap.error(f"--bandwidth must be positive, got {args.bandwidth}")
    overrides = list(args.overrides)
    if not any(o.startswith("model.vision.attention_impl=") for o in overrides):
        overrides.append("model.vision.attention_impl=cudnn")  # the step every GPU figure times
    cfg = load_config(args.config, overrides)
    rows = bound(cfg, args.batch, args.bandwidth, args.act_bytes)
    total_ms = sum(r["ms"] for r in rows)
    print(f"config {cfg.name}, batch {args.batch}, activations {args.act_bytes} B, "
          f"bandwidth {args.bandwidth / 1e12:.2f} TB/s; vision attention {cfg.model.vision.attention_impl}")
    print("| MLP | activation | layers | rows M | width F | forward GB | backward GB | ms at the bandwidth |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['name']} | {r['activation']} | {r['layers']} | "
              f"{r['rows']} | {r['width']} | {r['forward'] / 1e9:.2f} | {r['backward'] / 1e9:.2f} | {r['ms']:.2f} |")
    print(f"| all | | | | | {sum(r['forward'] for r in rows) / 1e9:.2f} | "
          f"{sum(r['backward'] for r in rows) / 1e9:.2f} | **{total_ms:.2f}** |")
    if args.step_ms is not None:
        g = gap_to_target(args.step_ms, args.peer_ms)
        head = f"step {args.step_ms:.2f} ms against the peer's {args.peer_ms:.2f}: {g['ratio']:.3f}x"
        if g["gap_ms"] > 0:
            print(f"{head}; {TARGET_RATIO}x is a {g['target_ms']:.2f} ms step, {g['gap_ms']:.2f} ms away; "
                  f"the bound covers {100 * total_ms / g['gap_ms']:.0f}% of that")
        else:
            print(f"{head}, at or past {TARGET_RATIO}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
