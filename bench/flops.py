"""Analytic FLOP counts of the MotionWeave policy, shared by the mw_jax and PyTorch benchmarks.

  from bench.flops import train_flops_per_sample, inference_flops_per_sample, forward_flops
  train_flops_per_sample(cfg)            # FLOPs of one training sample (forward + backward)
  inference_flops_per_sample(cfg, 10)    # observation -> action chunk with 10 Euler steps
  forward_flops(cfg)                     # {module: forward FLOPs per sample}
  peak_for(device_name)                  # vendor dense bf16 TFLOP/s and HBM TB/s, or (None, None)

Pure Python (imports only ``mw_jax.config``), so the PyTorch peer uses it without jax.
docs/PERFORMANCE.md writes the same formula out; keep the two in sync.

What is counted (per sample, multiply-add = 2 FLOPs):
  * every matmul of a Linear/Conv layer: 2 * d_in * d_out per token it is applied to
    (the patch conv as a Linear of 3 p^2 -> C on each patch);
  * attention score and value products: 4 * s_q * s_k * width per layer
    (2 s_q s_k w for Q K^T, 2 s_q s_k w for P V), with the FULL s_q * s_k also for the
    causal decoder (no halving for the mask; the convention of PaLM's MFU);
  * training = 3 x forward (backward = 2 x forward); the recomputation of gradient
    checkpointing is NOT counted (MFU counts model FLOPs, not hardware FLOPs).
Not counted: embedding gathers, norms, activations, softmax, RoPE, the optimizer,
image resizing, and the lm_head (the policy never computes logits).

Token counts are those of the benchmark batches (``MotionWeavePolicy.fake_obs``):
  vision      T_v = 1 + (S/p)^2              (CLS + patches; 1025 at 448 px / patch 14)
  projector   N_v = (S/p * r)^2              (256)
  decoder     s   = N_v + max_text_tokens + 8 + N_a     (256 + 32 + 8 + 4 = 300)
Padding tokens are computed by both implementations, so they are counted.
"""

from __future__ import annotations

import sys
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

from mw_jax.config import Config  # noqa: E402

TIMESTEP_FEATURES = 256  # mw_jax.dit.timestep_sinusoid dim

# Vendor dense (no sparsity) peaks: (substring of the device name, bf16 TFLOP/s, HBM TB/s).
# First match wins, so the more specific names come first.
PEAKS = (
    ("H100 PCIe", 756.0, 2.0),
    ("H100 NVL", 835.0, 3.9),
    ("H100", 989.4, 3.35),  # "NVIDIA H100 80GB HBM3" (SXM)
    ("GH200", 989.4, 4.0),  # before "H200", which its name contains
    ("H200", 989.4, 4.8),
    ("A100-SXM4-80GB", 312.0, 2.039),
    ("A100", 312.0, 1.555),
)


def peak_for(device_name: str) -> tuple[float | None, float | None]:
    """Vendor dense bf16 TFLOP/s and memory TB/s for a device name; (None, None) if unknown."""
    for key, tflops, tbps in PEAKS:
        if key.lower() in (device_name or "").lower():
            return tflops, tbps
    return None, None


def decoder_tokens(cfg: Config) -> int:
    """s: prompt (N_v image tokens + text + template, as fake_obs builds it) + N_a action queries."""
    m = cfg.model
    return m.num_visual_tokens + cfg.data.max_text_tokens + 8 + m.aimg.num_queries


def vision_tokens(cfg: Config) -> int:
    return 1 + cfg.model.vision.grid ** 2


def _lin(tokens: int, d_in: int, d_out: int) -> int:
    return 2 * tokens * d_in * d_out


def _attn(s_q: int, s_k: int, width: int) -> int:
    return 4 * s_q * s_k * width


def dit_context_tokens(cfg: Config) -> int:
    """The DiT's context tokens: the action tokens, and the motion tokens too without HRC."""
    m = cfg.model
    return m.aimg.num_queries + (m.aimg.num_queries if (m.use_aimg and not m.use_hrc) else 0)


def dit_tokens(cfg: Config) -> int:
    """T: the tokens the DiT's blocks run on (the horizon, plus the context under "prefix")."""
    m = cfg.model
    return m.action_horizon + (dit_context_tokens(cfg) if m.dit.condition == "prefix" else 0)


def dit_flops(cfg: Config) -> int:
    """One evaluation of the action DiT (one Euler step, or the one training call)."""
    m = cfg.model
    d = m.dit
    W, H, A, D, Wp = d.width, m.action_horizon, m.action_dim, m.decoder.hidden_size, m.proprio_width
    n_ctx = dit_context_tokens(cfg)
    f = _lin(H, A, W) + _lin(n_ctx, D, W)  # action_in, context_in
    f += _lin(1, TIMESTEP_FEATURES, W) + _lin(1, W, W) + _lin(1, Wp, W)  # time MLP, proprio_in
    T = dit_tokens(cfg)
    per_block = _lin(1, W, 6 * W)  # adaLN
    per_block += 4 * _lin(T, W, W) + _attn(T, T, W)  # self-attention q, k, v, out
    per_block += _lin(T, W, d.mlp_ratio * W) + _lin(T, d.mlp_ratio * W, W)  # MLP
    if d.condition == "cross":
        per_block += 2 * _lin(H, W, W) + 2 * _lin(n_ctx, W, W) + _attn(H, n_ctx, W)
    f += d.depth * per_block
    f += _lin(1, W, 2 * W) + _lin(H, W, A)  # final adaLN, action_out
    return f


def forward_flops(cfg: Config) -> dict[str, int]:
    """Forward FLOPs per sample by module: vision, projector, decoder, proprio, aimg, hrc, dit (1 call)."""
    m = cfg.model
    v, dec = m.vision, m.decoder
    C, F, p, g = v.hidden_size, v.mlp_dim, v.patch_size, v.grid
    Tv = vision_tokens(cfg)
    out = {}
    out["vision"] = _lin(g * g, 3 * p * p, C) + v.num_layers * (
        4 * _lin(Tv, C, C) + _lin(Tv, C, F) + _lin(Tv, F, C) + _attn(Tv, Tv, C))
    r = m.projector.downsample_ratio
    c_in = int(round(C / (r * r)))
    N_v, D = m.num_visual_tokens, dec.hidden_size
    out["projector"] = _lin(N_v, c_in, D) + _lin(N_v, D, D)
    s = decoder_tokens(cfg)
    q_w, kv_w = dec.num_heads * dec.head_dim, dec.num_kv_heads * dec.head_dim
    out["decoder"] = dec.num_layers * (
        _lin(s, D, q_w) + 2 * _lin(s, D, kv_w) + _lin(s, q_w, D)
        + 3 * _lin(s, D, dec.intermediate_size) + _attn(s, s, q_w))
    Wp, P_in = m.proprio_width, m.proprio_dim
    out["proprio"] = _lin(1, P_in, Wp) + _lin(1, Wp, Wp)
    Hq, Na = m.aimg.num_queries, m.aimg.num_queries
    if m.use_aimg:
        dm = m.aimg.motion_dim
        out["aimg"] = (_lin(Na, D, dm) + _lin(1, Wp, dm)  # proj_a, proj_p
                       + _lin(Hq, dm, m.aimg.mlp_ratio * dm) + _lin(Hq, m.aimg.mlp_ratio * dm, dm)
                       + _lin(N_v, D, dm)  # proj_v
                       + _attn(Hq, N_v, dm))  # logits and the attention-weighted sum
        if m.use_hrc:
            Wh = m.hrc.width
            out["hrc"] = (_lin(Hq, dm, Wh) + _lin(Hq, Wh, Wh) + _lin(Na, D, Wh)  # proj_in, proj_m, proj_a
                          + 2 * _lin(Hq, Wh, Wh) + 2 * _lin(Na, Wh, Wh) + _attn(Hq, Na, Wh)  # MHA
                          + _lin(Hq, Wh, D) + _lin(1, Wp, D))  # proj_o, proj_g
        else:
            out["m_to_context"] = _lin(Hq, dm, D)
    out["dit"] = dit_flops(cfg)
    return out


def train_flops_per_sample(cfg: Config) -> int:
    """3 x the forward FLOPs of one training sample (towers, heads and ONE DiT call)."""
    return 3 * sum(forward_flops(cfg).values())


def inference_flops_per_sample(cfg: Config, num_steps: int = 10) -> int:
    """Observation -> action chunk: towers and heads once, ``num_steps`` DiT calls."""
    f = forward_flops(cfg)
    return sum(v for k, v in f.items() if k != "dit") + num_steps * f["dit"]


def matmul_params(cfg: Config) -> dict[str, int]:
    """Weights that multiply activations (no embeddings, norms, biases, lm_head), by tower."""
    m = cfg.model
    v, dec = m.vision, m.decoder
    C, F = v.hidden_size, v.mlp_dim
    D = dec.hidden_size
    q_w, kv_w = dec.num_heads * dec.head_dim, dec.num_kv_heads * dec.head_dim
    return {
        "vision": 3 * v.patch_size ** 2 * C + v.num_layers * (4 * C * C + 2 * C * F),
        "decoder": dec.num_layers * (D * q_w + 2 * D * kv_w + q_w * D + 3 * D * dec.intermediate_size),
    }


def describe(cfg: Config) -> str:
    """A few lines with the counts (used by the benchmarks' headers and docs)."""
    f = forward_flops(cfg)
    lines = [f"decoder tokens s={decoder_tokens(cfg)}, vision tokens T_v={vision_tokens(cfg)}, "
             f"N_v={cfg.model.num_visual_tokens}"]
    lines.append("forward GFLOP/sample: " + ", ".join(f"{k} {v / 1e9:.2f}" for k, v in f.items()))
    lines.append(f"train GFLOP/sample {train_flops_per_sample(cfg) / 1e9:.1f}; "
                 f"inference (10 steps) GFLOP/sample {inference_flops_per_sample(cfg) / 1e9:.1f}")
    return "\n".join(lines)


if __name__ == "__main__":
    import argparse

    from mw_jax.config import load_config

    ap = argparse.ArgumentParser(description="Print the analytic FLOP counts of a config.")
    ap.add_argument("--config", default="full")
    ap.add_argument("overrides", nargs="*")
    a = ap.parse_args()
    c = load_config(a.config, a.overrides)
    print(describe(c))
    print("matmul params:", {k: f"{v / 1e6:.1f}M" for k, v in matmul_params(c).items()})
