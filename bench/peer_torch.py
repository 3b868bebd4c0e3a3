"""PyTorch peer of the mw_jax policy: transformers' InternVL3-2B + a 1:1 port of our action head.

  python bench/peer_torch.py [--config full] [--mode train,latency] [--batch 16]
                             [--latency-batch 1,25] [--latency-sampler stepwise,hoisted]
                             [--steps 20] [--iters 30]
                             [--compile] [--no-eager] [--compile-budget 240]
                             [--compile-mode default] [--json PATH] [--tiny]

Model (random init, nothing downloaded):
  * ``transformers.InternVLForConditionalGeneration`` built from an ``InternVLConfig`` with
    the sizes of the mw_jax config (full = InternVL3-2B: InternViT-300M 1024 x 24 x 16 heads,
    MLP 4096, 448 px, patch 14, LN eps 1e-6, qkv bias, no qk-norm, layer scale; pixel
    shuffle 0.5; Qwen2 1536 x 28, 12 heads, 2 KV heads, MLP 8960, vocab 151674, RoPE theta
    1e6, untied lm_head; image token 151667). Built directly on the device: fp32 master
    weights for training (bf16 autocast), bf16 weights for latency (eval mode). The lm_head
    is replaced by Identity (the policy never computes logits; mw_jax drops it too) unless
    ``--keep-lm-head``.
  * The action side ported module by module from mw_jax (proprio.py, aimg.py, hrc.py,
    attention.py, dit.py, flow.py, losses.py): same widths, depths, dtypes per op
    (float32 where the linen module computes in float32), zero inits, adaLN-Zero.
Sequence layout as ``MotionWeavePolicy.fake_obs``: 2 left pads, template, 256 image
tokens at offset 3, text, i.e. N_v + max_text_tokens + 8 = 296 prompt tokens, then 4
appended learned action-query embeddings (300 decoder tokens). Image features replace
the image-token embeddings in order; A = last hidden state at the query positions,
V = at the image positions. Images are uint8 224 px resized to 448 (bicubic) on device.

Training step (global batch on one device): bf16 autocast, AdamW (lr 1e-5, wd 0, fused
on CUDA), grad-norm clip 1.0, activation checkpointing in the vision and decoder layers
(transformers) and in every DiT block (torch.utils.checkpoint, non-reentrant); loss =
flow matching (tau in {1..100}/100) + 0.05 * motion KL. Median step time over ``--steps``
after 3 warm-up steps, each step synchronised, then three windows of ``--steps`` more back to
back, one synchronisation at the end of each (``--back-to-back-windows``; "back to back ms", the
median of the windows' means, as bench/train_step.py's column of that name; one window until
run 44); model FLOPs from bench/flops.py (the same
formula as the mw_jax side); its own MFU column divides by the card's vendor bf16 peak, where
bench/train_step.py's divides by the matmul it measures (bench/suite.sh prints both against
both). ``--compile`` adds a ``torch.compile`` variant of the loss function (forward + AOT
backward; optimizer eager); if compiling takes longer than ``--compile-budget`` seconds the
variant is skipped with a note (results so far are kept).

Latency: torch.inference_mode, bf16 weights + autocast, VLM forward once (no KV cache),
AIMG, HRC, 10 Euler DiT steps; CUDA events; median / p90 over ``--iters`` after warm-up.

``--tiny`` = ``--config tiny`` on CPU-friendly sizes (smoke test).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import platform
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

from bench.flops import (decoder_tokens, inference_flops_per_sample, peak_for,  # noqa: E402
                         train_flops_per_sample, vision_tokens)
from mw_jax.config import Config, ModelConfig, load_config  # noqa: E402

BACK_TO_BACK_WINDOWS = 3  # "back to back ms" is the median of this many windows of --steps steps
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# ============================================================================ float32 islands

def _no_autocast(x: torch.Tensor):
    return torch.autocast(device_type=x.device.type, enabled=False)


class F32Linear(nn.Linear):
    """A Linear computed in float32 whatever the autocast / weight dtype (linen Dense(dtype=float32))."""

    def forward(self, x):
        with _no_autocast(x):
            b = None if self.bias is None else self.bias.float()
            return F.linear(x.float(), self.weight.float(), b)


class F32LayerNorm(nn.LayerNorm):
    """LayerNorm with float32 statistics and output (linen LayerNorm(dtype=float32))."""

    def forward(self, x):
        with _no_autocast(x):
            w = None if self.weight is None else self.weight.float()
            b = None if self.bias is None else self.bias.float()
            return F.layer_norm(x.float(), self.normalized_shape, w, b, self.eps)


def _zero(layer: nn.Linear) -> nn.Linear:
    nn.init.zeros_(layer.weight)
    if layer.bias is not None:
        nn.init.zeros_(layer.bias)
    return layer


# ============================================================================ the action side (1:1 port)

class ProprioEncoder(nn.Module):
    """mw_jax.proprio: Linear -> SiLU -> Linear, float32."""

    def __init__(self, d_in, width):
        super().__init__()
        self.fc1, self.fc2 = F32Linear(d_in, width), F32Linear(width, width)

    def forward(self, s):
        return self.fc2(F.silu(self.fc1(s)))


class LNLinear(nn.Module):
    """mw_jax.aimg.LNLinear: LayerNorm (eps 1e-5, float32) then Linear in the compute dtype."""

    def __init__(self, d_in, d_out):
        super().__init__()
        self.norm, self.linear = F32LayerNorm(d_in, eps=1e-5), nn.Linear(d_in, d_out)

    def forward(self, x):
        return self.linear(self.norm(x))


class MLP(nn.Module):
    def __init__(self, d_in, hidden, out, zero_out=False):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(d_in, hidden), nn.Linear(hidden, out)
        if zero_out:
            _zero(self.fc2)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class MultiHeadAttention(nn.Module):
    """mw_jax.attention: q/k/v/out Linear with bias; scores and softmax in float32, P V in compute dtype."""

    def __init__(self, d_q, d_kv, width, heads, out=None, zero_out=False):
        super().__init__()
        self.h, self.dh = heads, width // heads
        self.query, self.key, self.value = nn.Linear(d_q, width), nn.Linear(d_kv, width), nn.Linear(d_kv, width)
        self.out = nn.Linear(width, out or width)
        if zero_out:
            _zero(self.out)

    def forward(self, xq, xkv):
        B, Lq, _ = xq.shape
        Lk = xkv.shape[1]
        q = self.query(xq).view(B, Lq, self.h, self.dh)
        k = self.key(xkv).view(B, Lk, self.h, self.dh)
        v = self.value(xkv).view(B, Lk, self.h, self.dh)
        with _no_autocast(q):
            s = torch.einsum("bqhd,bkhd->bhqk", q.float(), k.float()) / math.sqrt(self.dh)
            p = torch.softmax(s, dim=-1).to(v.dtype)
        o = torch.einsum("bhqk,bkhd->bqhd", p, v).reshape(B, Lq, self.h * self.dh)
        return self.out(o)


class AIMG(nn.Module):
    """mw_jax.aimg.AIMG: horizon queries attend over V; returns (M, logits, alpha)."""

    def __init__(self, m: ModelConfig):
        super().__init__()
        c, D = m.aimg, m.decoder.hidden_size
        dm = c.motion_dim
        self.dm = dm
        self.horizon_embed = nn.Parameter(torch.randn(c.num_queries, dm) * 0.02)
        self.proj_a, self.proj_p, self.proj_v = LNLinear(D, dm), LNLinear(m.proprio_width, dm), LNLinear(D, dm)
        self.refine_norm = F32LayerNorm(dm, eps=1e-5)
        self.refine_mlp = MLP(dm, c.mlp_ratio * dm, dm)
        self.out_norm = F32LayerNorm(dm, eps=1e-5)

    def forward(self, A, V, P):
        a = self.proj_a(A).mean(dim=1)
        p = self.proj_p(P)
        q = self.horizon_embed.float()[None] + (a + p).float()[:, None, :]
        q = q + self.refine_mlp(self.refine_norm(q)).float()
        kv = self.proj_v(V).float()
        with _no_autocast(q):
            logits = torch.einsum("bhd,bnd->bhn", q, kv) / math.sqrt(self.dm)
            alpha = torch.softmax(logits, dim=-1)
            ctx = torch.einsum("bhn,bnd->bhd", alpha, kv)
        M = self.out_norm(q + ctx)
        return M, logits, alpha


class HRC(nn.Module):
    """mw_jax.hrc.HRC: A' = A - sigmoid(Proj_g(P)) * Proj_o(MHA(Proj_m(dM), Proj_a(A)))."""

    def __init__(self, m: ModelConfig):
        super().__init__()
        W, D = m.hrc.width, m.decoder.hidden_size
        self.proj_in = nn.Linear(m.aimg.motion_dim, W)
        self.proj_m = nn.Linear(W, W)
        self.proj_a = LNLinear(D, W)
        self.mha = MultiHeadAttention(W, W, W, m.hrc.num_heads)
        self.proj_o = _zero(nn.Linear(W, D))
        self.proj_g = F32Linear(m.proprio_width, D)

    def forward(self, M, A, P):
        mm = self.proj_in(M)
        dm = mm - torch.cat([mm[:, :1], mm[:, :-1]], dim=1)
        U = self.mha(self.proj_m(dm), self.proj_a(A))
        dA = self.proj_o(U)
        g = torch.sigmoid(self.proj_g(P))
        return (A.float() - g[:, None, :] * dA.float()).to(A.dtype)


def timestep_sinusoid(tau, dim=256, scale=1000.0):
    half = dim // 2
    freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, device=tau.device, dtype=torch.float32) / half)
    args = scale * tau.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def modulate(x, shift, scale):
    return x * (1.0 + scale[:, None]) + shift[:, None]


class DiTBlock(nn.Module):
    """mw_jax.dit.DiTBlock: adaLN-Zero self-attention + MLP (tanh GELU), residual stream in float32."""

    def __init__(self, W, heads, mlp_ratio, cross=False):
        super().__init__()
        self.adaln = _zero(F32Linear(W, 6 * W))
        self.norm1 = F32LayerNorm(W, eps=1e-6, elementwise_affine=False)
        self.attn = MultiHeadAttention(W, W, W, heads)
        self.cross = cross
        if cross:
            self.norm_cross = F32LayerNorm(W, eps=1e-6)
            self.cross_attn = MultiHeadAttention(W, W, W, heads, zero_out=True)
        self.norm2 = F32LayerNorm(W, eps=1e-6, elementwise_affine=False)
        self.fc1, self.fc2 = nn.Linear(W, mlp_ratio * W), nn.Linear(mlp_ratio * W, W)

    def forward(self, x, mods, ctx=None):
        """mods (B, 6W): this block's adaLN output, ``self.adaln(silu(c))`` (ActionDiT.condition)."""
        shift1, scale1, gate1, shift2, scale2, gate2 = mods.chunk(6, dim=-1)
        h = modulate(self.norm1(x), shift1, scale1)
        x = x + gate1[:, None] * self.attn(h, h).float()
        if self.cross:
            x = x + self.cross_attn(self.norm_cross(x), ctx).float()
        h = modulate(self.norm2(x), shift2, scale2)
        h = self.fc2(F.gelu(self.fc1(h), approximate="tanh"))
        return x + gate2[:, None] * h.float()


class ActionDiT(nn.Module):
    """mw_jax.dit.ActionDiT: (x_tau (B,H,A), tau (B,), context (B,N_c,D), P) -> velocity (B,H,A) float32."""

    def __init__(self, m: ModelConfig, n_ctx: int):
        super().__init__()
        d = m.dit
        W, H = d.width, m.action_horizon
        self.cfg, self.H = d, H
        self.action_in = nn.Linear(m.action_dim, W)
        self.action_pos = nn.Parameter(torch.randn(H, W) * 0.02)
        self.context_in = nn.Linear(m.decoder.hidden_size, W)
        self.time_fc1, self.time_fc2 = F32Linear(256, W), F32Linear(W, W)
        self.proprio_in = F32Linear(m.proprio_width, W)
        if d.condition == "prefix":
            self.context_pos = nn.Parameter(torch.randn(n_ctx, W) * 0.02)
        self.blocks = nn.ModuleList(DiTBlock(W, d.num_heads, d.mlp_ratio, d.condition == "cross")
                                    for _ in range(d.depth))
        self.final_adaln = _zero(F32Linear(W, 2 * W))
        self.final_norm = F32LayerNorm(W, eps=1e-6, elementwise_affine=False)
        self.action_out = _zero(F32Linear(W, m.action_dim))
        self.checkpoint_blocks = False

    def condition(self, tau, P):
        """The (tau, P)-only part, as mw_jax.dit.ActionDiT.condition: tau (N,), P (N, d_p) ->
        (blocks' adaLN outputs (depth, N, 6W), final adaLN output (N, 2W)), float32."""
        s = F.silu(self.time_fc2(F.silu(self.time_fc1(timestep_sinusoid(tau)))) + self.proprio_in(P))
        return torch.stack([blk.adaln(s) for blk in self.blocks]), self.final_adaln(s)

    def forward(self, x_tau, tau, context, P, cond=None):
        """``cond``: this step's ``condition(tau, P)`` when the sampler computed it in advance."""
        B, H, _ = x_tau.shape
        x = self.action_in(x_tau).float() + self.action_pos[None, :H].float()
        ctx = self.context_in(context).float()
        mods, final = self.condition(tau, P) if cond is None else cond
        if self.cfg.condition == "prefix":
            x = torch.cat([ctx + self.context_pos.float()[None], x], dim=1)
        elif self.cfg.condition == "add":
            x = x + ctx.reshape(B, -1, H, ctx.shape[-1]).sum(dim=1)
        cross = ctx if self.cfg.condition == "cross" else None
        for i, blk in enumerate(self.blocks):
            if self.checkpoint_blocks and self.training and torch.is_grad_enabled():
                x = checkpoint(blk, x, mods[i], cross, use_reentrant=False)
            else:
                x = blk(x, mods[i], cross)
        x = x[:, -H:]
        shift, scale = final.chunk(2, dim=-1)
        return self.action_out(modulate(self.final_norm(x), shift, scale))


# ============================================================================ the VLM

def internvl_config(m: ModelConfig, attn: str | None = None):
    """transformers InternVLConfig with the sizes of ``m`` (mirrors mw_jax.weights.hf_config_dict)."""
    from transformers import InternVLConfig

    v, d = m.vision, m.decoder
    vision = dict(model_type="internvl_vision", hidden_act="gelu", hidden_size=v.hidden_size,
                  num_hidden_layers=v.num_layers, num_attention_heads=v.num_heads,
                  intermediate_size=v.mlp_dim, image_size=[v.image_size, v.image_size],
                  patch_size=[v.patch_size, v.patch_size], num_channels=3, layer_norm_eps=v.layer_norm_eps,
                  attention_bias=v.qkv_bias, use_qk_norm=v.use_qk_norm,
                  layer_scale_init_value=v.layer_scale_init, norm_type="layer_norm",
                  use_mean_pooling=True, use_absolute_position_embeddings=True, use_mask_token=False)
    text = dict(model_type="qwen2", hidden_act="silu", hidden_size=d.hidden_size,
                intermediate_size=d.intermediate_size, num_hidden_layers=d.num_layers,
                num_attention_heads=d.num_heads, num_key_value_heads=d.num_kv_heads, head_dim=d.head_dim,
                vocab_size=d.vocab_size, rms_norm_eps=d.rms_norm_eps, max_position_embeddings=32768,
                rope_parameters={"rope_theta": d.rope_theta, "rope_type": "default"},
                tie_word_embeddings=d.tie_word_embeddings, use_sliding_window=False, sliding_window=None,
                attention_dropout=0.0)
    kw = {} if attn is None else {"attn_implementation": attn}
    cfg = InternVLConfig(vision_config=vision, text_config=text, image_token_id=m.image_token_id,
                         image_seq_length=m.num_visual_tokens, downsample_ratio=m.projector.downsample_ratio,
                         projector_hidden_act="gelu", vision_feature_layer=-1,
                         vision_feature_select_strategy="default",
                         tie_word_embeddings=d.tie_word_embeddings, **kw)
    return cfg


def _check_internvl(hf, m: ModelConfig):
    """The built config really has the sizes asked for (guards against renamed kwargs)."""
    tc, vc = hf.text_config, hf.vision_config
    theta = getattr(tc, "rope_theta", None)
    rp = getattr(tc, "rope_parameters", None) or {}
    theta = rp.get("rope_theta", theta) if isinstance(rp, dict) else theta
    want = {
        "vision hidden": (vc.hidden_size, m.vision.hidden_size), "vision layers": (vc.num_hidden_layers, m.vision.num_layers),
        "vision heads": (vc.num_attention_heads, m.vision.num_heads), "vision mlp": (vc.intermediate_size, m.vision.mlp_dim),
        "vision qkv bias": (bool(vc.attention_bias), m.vision.qkv_bias), "qk norm": (bool(vc.use_qk_norm), m.vision.use_qk_norm),
        "text hidden": (tc.hidden_size, m.decoder.hidden_size), "text layers": (tc.num_hidden_layers, m.decoder.num_layers),
        "text heads": (tc.num_attention_heads, m.decoder.num_heads), "kv heads": (tc.num_key_value_heads, m.decoder.num_kv_heads),
        "text mlp": (tc.intermediate_size, m.decoder.intermediate_size), "vocab": (tc.vocab_size, m.decoder.vocab_size),
        "rope theta": (float(theta) if theta is not None else None, float(m.decoder.rope_theta)),
    }
    bad = {k: v for k, v in want.items() if v[0] != v[1]}
    if bad:
        raise RuntimeError(f"InternVLConfig does not have the requested sizes (got, want): {bad}")


class PeerPolicy(nn.Module):
    """InternVL (transformers) + action queries + ProprioEncoder/AIMG/HRC/DiT (ports of mw_jax)."""

    def __init__(self, cfg: Config, attn: str | None = None, keep_lm_head: bool = False):
        super().__init__()
        from transformers import InternVLForConditionalGeneration

        m = cfg.model
        self.cfg, self.m = cfg, m
        hf = internvl_config(m, attn)
        self.vlm = InternVLForConditionalGeneration(hf)
        _check_internvl(self.vlm.config, m)
        if not keep_lm_head:
            self.vlm.lm_head = nn.Identity()
        D = m.decoder.hidden_size
        self.action_queries = nn.Parameter(torch.randn(m.aimg.num_queries, D) * 0.02)
        self.proprio = ProprioEncoder(m.proprio_dim, m.proprio_width)
        n_ctx = m.aimg.num_queries
        self.aimg = AIMG(m) if m.use_aimg else None
        self.hrc = HRC(m) if m.use_hrc else None
        self.m_to_context = nn.Linear(m.aimg.motion_dim, D) if (m.use_aimg and not m.use_hrc) else None
        if self.m_to_context is not None:
            n_ctx += m.aimg.num_queries
        self.dit = ActionDiT(m, n_ctx)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def enable_checkpointing(self):
        kw = {"use_reentrant": False}
        if hasattr(self.vlm, "activation_checkpointing_enable"):
            self.vlm.activation_checkpointing_enable(activation_checkpointing_kwargs=kw)
        else:
            self.vlm.gradient_checkpointing_enable(gradient_checkpointing_kwargs=kw)
        self.dit.checkpoint_blocks = True
        try:
            from transformers.modeling_layers import GradientCheckpointingLayer as Layer
        except ImportError:  # older transformers: count every flagged module
            Layer = nn.Module
        return sum(1 for mod in self.vlm.modules()
                   if isinstance(mod, Layer) and getattr(mod, "gradient_checkpointing", False) is True)

    # ---------------------------------------------------------------- forward pieces
    def pixels(self, images):
        """uint8 (B,S,S,3) -> float32 (B,3,448,448): bicubic resize on device, ImageNet mean/std."""
        x = images.permute(0, 3, 1, 2).float() / 255.0
        size = self.m.vision.image_size
        if x.shape[-1] != size or x.shape[-2] != size:
            x = F.interpolate(x, size=(size, size), mode="bicubic", align_corners=False,
                              antialias=x.shape[-1] > size).clamp(0.0, 1.0)
        return (x - self.mean) / self.std

    def encode(self, images, tokens, token_mask, proprio):
        """-> (context (B,N_c,D), P (B,d_p) float32, logits (B,H_q,N_v) float32 or None)."""
        m = self.m
        B, L = tokens.shape
        base = self.vlm.model
        w_dtype = next(base.vision_tower.parameters()).dtype
        vis = base.vision_tower(pixel_values=self.pixels(images).to(w_dtype)).last_hidden_state
        feats = vis[:, 1:]
        g = int(round(feats.shape[1] ** 0.5))
        feats = base.pixel_shuffle(feats.reshape(B, g, g, -1), scale_factor=m.projector.downsample_ratio)
        v_proj = base.multi_modal_projector(feats.reshape(B, -1, feats.shape[-1]))  # (B, N_v, D)
        emb = base.get_input_embeddings()(tokens)
        # merge exactly like mw_jax.vlm.merge_image_embeddings (gather, static shapes)
        is_img = (tokens == m.image_token_id) & token_mask
        rank = (torch.cumsum(is_img.long(), dim=1) - 1).clamp(0, v_proj.shape[1] - 1)
        gathered = torch.gather(v_proj.to(emb.dtype), 1, rank[..., None].expand(-1, -1, emb.shape[-1]))
        emb = torch.where(is_img[..., None], gathered, emb)
        aq = self.action_queries.to(emb.dtype)[None].expand(B, -1, -1)
        emb = torch.cat([emb, aq], dim=1)
        mask = torch.cat([token_mask, torch.ones(B, aq.shape[1], dtype=torch.bool, device=tokens.device)], dim=1)
        pos = torch.where(mask, torch.cumsum(mask.long(), dim=1) - 1, torch.zeros_like(mask, dtype=torch.long))
        h = base.language_model(inputs_embeds=emb, attention_mask=mask.long(), position_ids=pos,
                                use_cache=False).last_hidden_state
        A = h[:, L:]
        img_idx = torch.sort((~is_img).to(torch.int8), dim=1, stable=True).indices[:, :m.num_visual_tokens]
        V = torch.gather(h[:, :L], 1, img_idx[..., None].expand(-1, -1, h.shape[-1]))
        if m.visual_source == "projector":
            V = v_proj
        P = self.proprio(proprio)
        if self.aimg is None:
            return A, P, None
        M, logits, _ = self.aimg(A, V, P)
        if self.hrc is not None:
            return self.hrc(M, A, P), P, logits
        return torch.cat([A, self.m_to_context(M).to(A.dtype)], dim=1), P, logits

    def loss(self, batch, noise, k):
        """Flow matching + lambda * motion KL (mw_jax.policy.compute_loss). noise (B,H,A), k ints in 1..T."""
        ctx, P, logits = self.encode(batch["image"], batch["tokens"], batch["token_mask"], batch["proprio"])
        a = batch["actions"].float()
        tau = k.float() / self.cfg.loss.num_train_timesteps
        t = tau[:, None, None]
        x_tau, u = t * noise + (1.0 - t) * a, noise - a
        v = self.dit(x_tau, tau, ctx, P)
        act = torch.mean((v.float() - u) ** 2)
        if logits is None:
            motion = torch.zeros((), device=a.device)
        else:
            with _no_autocast(logits):
                mu = batch["motion_target"].float()
                log_alpha = torch.log_softmax(logits.float(), dim=-1)
                kl = torch.sum(torch.xlogy(mu, mu) - mu * log_alpha, dim=-1)
                Hq, n_v = logits.shape[1], logits.shape[2]
                motion = torch.mean(kl.sum(-1)) / (Hq * math.log(n_v))
        return act + self.cfg.loss.motion_weight * motion, act, motion

    def sample_actions(self, obs, noise, num_steps=10, encode=None, velocity=None, condition=None,
                       hoist=False):
        """Euler from tau = 1 to 0 (mw_jax.flow.euler_sample); ``encode``/``velocity``/``condition``
        may be compiled. ``hoist``: condition the DiT once for all the steps' taus, as mw_jax's
        sampler does, so each step only denoises (same values); default: the whole velocity at
        every step, as the paper's stack would run it."""
        encode = self.encode if encode is None else encode  # not `or`: a compiled module has no truth value
        velocity = self.dit if velocity is None else velocity
        ctx, P, _ = encode(obs["image"], obs["tokens"], obs["token_mask"], obs["proprio"])
        x = noise.float()
        B, dt = x.shape[0], 1.0 / num_steps
        taus = [torch.full((B,), 1.0 - i * dt, device=x.device) for i in range(num_steps)]
        if hoist:
            condition = self.dit.condition if condition is None else condition
            mods, final = condition(torch.cat(taus), P.repeat(num_steps, 1))
            mods = mods.unflatten(1, (num_steps, B))  # (depth, S, B, 6W)
            final = final.unflatten(0, (num_steps, B))
        for i in range(num_steps):
            cond = (mods[:, i], final[i]) if hoist else None
            x = x - dt * velocity(x, taus[i], ctx, P, cond).float()
        return x


# ============================================================================ fake data (MotionWeavePolicy.fake_obs)

def fake_obs(cfg: Config, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Same layout as mw_jax.policy.MotionWeavePolicy.fake_obs (kept in sync by hand)."""
    m, d = cfg.model, cfg.data
    rng = np.random.default_rng(seed)
    L, n_v = m.num_visual_tokens + d.max_text_tokens + 8, m.num_visual_tokens
    tokens = rng.integers(7, m.decoder.vocab_size, size=(batch, L)).astype(np.int64)
    tokens[:, 3:3 + n_v] = m.image_token_id
    mask = np.ones((batch, L), bool)
    mask[:, :2] = False
    tokens[:, :2] = 0
    return {
        "image": rng.integers(0, 256, size=(batch, d.image_size, d.image_size, 3)).astype(np.uint8),
        "tokens": tokens, "token_mask": mask,
        "proprio": rng.normal(size=(batch, m.proprio_dim)).astype(np.float32),
    }


def fake_batch(cfg: Config, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    m = cfg.model
    rng = np.random.default_rng(seed + 1)
    frac = rng.uniform(size=(batch, m.aimg.num_queries, m.num_visual_tokens)) ** 4
    eps = cfg.loss.mask_epsilon
    mu = (frac + eps) / (frac + eps).sum(-1, keepdims=True)
    return {**fake_obs(cfg, batch, seed),
            "actions": rng.uniform(-1, 1, size=(batch, m.action_horizon, m.action_dim)).astype(np.float32),
            "motion_target": mu.astype(np.float32)}


def to_device(batch, device):
    return {k: torch.from_numpy(v).to(device) for k, v in batch.items()}


# ============================================================================ benchmark helpers

def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, max(0, int(round(q * (len(xs) - 1)))))]


def versions() -> dict:
    import transformers

    v = {"torch": torch.__version__, "transformers": transformers.__version__,
         "python": platform.python_version(), "cuda": torch.version.cuda}
    if torch.cuda.is_available():
        v["cudnn"] = torch.backends.cudnn.version()
    return v


def device_name(device) -> str:
    return torch.cuda.get_device_name(device) if device.type == "cuda" else (platform.processor() or "cpu")


def build(cfg: Config, device, dtype, attn=None, keep_lm_head=False) -> PeerPolicy:
    """Construct directly on ``device`` with ``dtype`` weights (random init)."""
    prev = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        with torch.device(device):
            model = PeerPolicy(cfg, attn, keep_lm_head)
    finally:
        torch.set_default_dtype(prev)
    return model


def n_params(model) -> int:
    return sum(p.numel() for p in model.parameters())


class Watchdog:
    """Calls ``on_timeout`` (then exits the process) if not cancelled within ``seconds``."""

    def __init__(self, seconds, on_timeout):
        self.t = threading.Timer(seconds, self._fire)
        self.t.daemon = True
        self.on_timeout = on_timeout

    def _fire(self):
        try:
            self.on_timeout()
        finally:
            sys.stdout.flush()
            os._exit(0)

    def __enter__(self):
        self.t.start()
        return self

    def __exit__(self, *exc):
        self.t.cancel()


# ============================================================================ train / latency

def bench_train(cfg, device, args, report, compiled: bool):
    m = cfg.model
    B = args.batch
    torch.manual_seed(0)
    t0 = time.perf_counter()
    model = build(cfg, device, torch.float32, args.attn, args.keep_lm_head).train()
    n_ckpt = model.enable_checkpointing() if not args.no_checkpointing else 0
    params = [p for p in model.parameters() if p.requires_grad]
    fused = device.type == "cuda"
    opt = torch.optim.AdamW(params, lr=cfg.train.learning_rate, weight_decay=cfg.train.weight_decay,
                            fused=fused)
    batch = to_device(fake_batch(cfg, B), device)
    gen = torch.Generator(device=device).manual_seed(1)
    _sync(device)
    t_build = time.perf_counter() - t0
    amp = torch.bfloat16 if args.dtype == "bfloat16" else None
    loss_fn = model.loss
    if compiled:
        loss_fn = torch.compile(model.loss, mode=args.compile_mode, dynamic=False)

    def step():
        noise = torch.randn((B, m.action_horizon, m.action_dim), device=device, generator=gen)
        k = torch.randint(1, cfg.loss.num_train_timesteps + 1, (B,), device=device, generator=gen)
        opt.zero_grad(set_to_none=True)
        ac = torch.autocast(device.type, dtype=amp) if amp else contextlib.nullcontext()
        with ac:
            loss, act, mot = loss_fn(batch, noise, k)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip, foreach=fused or None)
        opt.step()
        return loss

    variant = "torch.compile" + ("" if args.compile_mode == "default" else f"({args.compile_mode})") if compiled else "eager"
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    t0 = time.perf_counter()

    def skip():
        report["notes"].append(f"train {variant}: first step (compile) exceeded {args.compile_budget}s; skipped")
        print(report["notes"][-1], flush=True)
        report.finish()

    with (Watchdog(args.compile_budget, skip) if compiled else contextlib.nullcontext()):
        loss = step()
        _sync(device)
    t_first = time.perf_counter() - t0
    for _ in range(args.warmup - 1):
        step()
    _sync(device)
    times = []
    for _ in range(args.steps):
        t = time.perf_counter()
        loss = step()
        _sync(device)
        times.append(time.perf_counter() - t)
    # back to back: as bench/train_step.py's "back to back" (one synchronisation after all the
    # steps of a window), so the host's launches of a step overlap the device's work on the one
    # before; the median of --back-to-back-windows windows' means
    windows = []
    for _ in range(max(1, args.back_to_back_windows)):
        t = time.perf_counter()
        for _ in range(args.steps):
            loss = step()
        _sync(device)
        windows.append((time.perf_counter() - t) / args.steps)
    back_to_back = statistics.median(windows)
    med = statistics.median(times)
    flops = train_flops_per_sample(cfg)
    peak, _ = peak_for(device_name(device))
    row = {"part": "train", "impl": "torch", "variant": variant, "batch": B,
           "seq_len": decoder_tokens(cfg), "vision_tokens": vision_tokens(cfg), "dtype": f"{args.dtype} autocast, fp32 master",
           "step_ms": 1e3 * med, "p90_ms": 1e3 * _pct(times, 0.9), "samples_per_s": B / med,
           "back_to_back_ms": 1e3 * back_to_back, "back_to_back_windows_ms": [1e3 * w for w in windows],
           "train_gflop_per_sample": flops / 1e9, "model_tflops": flops * B / med / 1e12,
           "mfu_pct": (100 * flops * B / med / 1e12 / peak) if peak else None,
           "peak_mem_gib": (torch.cuda.max_memory_allocated(device) / 2 ** 30) if device.type == "cuda" else None,
           "peak_reserved_gib": (torch.cuda.max_memory_reserved(device) / 2 ** 30) if device.type == "cuda" else None,
           "first_step_s": t_first, "build_s": t_build, "loss": float(loss.detach()),
           "params": n_params(model), "checkpointed_layers": n_ckpt, "steps": args.steps}
    report.add(row)
    del model, opt, params
    if device.type == "cuda":
        torch.cuda.empty_cache()


def bench_latency(cfg, device, args, report, compiled: bool):
    m = cfg.model
    torch.manual_seed(0)
    w_dtype = torch.bfloat16 if args.dtype == "bfloat16" else torch.float32
    t0 = time.perf_counter()
    model = build(cfg, device, w_dtype, args.attn, args.keep_lm_head).eval()
    _sync(device)
    t_build = time.perf_counter() - t0
    amp = torch.bfloat16 if args.dtype == "bfloat16" else None
    encode, velocity, condition = model.encode, model.dit, model.dit.condition
    base_variant = "eager"
    if compiled:
        encode = torch.compile(model.encode, mode=args.compile_mode, dynamic=False)
        velocity = torch.compile(model.dit, mode=args.compile_mode, dynamic=False)
        condition = torch.compile(model.dit.condition, mode=args.compile_mode, dynamic=False)
        base_variant = "torch.compile" + ("" if args.compile_mode == "default" else f"({args.compile_mode})")
    cudagraphs = compiled and "reduce-overhead" in args.compile_mode
    flops = inference_flops_per_sample(cfg, args.num_steps)
    for B, sampler in [(b, smp) for b in args.latency_batch for smp in args.latency_sampler]:
        hoist = sampler == "hoisted"
        variant = base_variant + (", hoisted" if hoist else "")
        obs = to_device(fake_obs(cfg, B), device)
        gen = torch.Generator(device=device).manual_seed(0)

        @torch.inference_mode()
        def run():
            if cudagraphs:
                torch.compiler.cudagraph_mark_step_begin()
            noise = torch.randn((B, m.action_horizon, m.action_dim), device=device, generator=gen)
            ac = torch.autocast(device.type, dtype=amp) if amp else contextlib.nullcontext()
            with ac:
                return model.sample_actions(obs, noise, args.num_steps, encode, velocity, condition, hoist).clone()

        def timed():
            if device.type == "cuda":
                s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                s.record()
                out = run()
                e.record()
                e.synchronize()
                return s.elapsed_time(e) / 1e3, out
            t = time.perf_counter()
            out = run()
            return time.perf_counter() - t, out

        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)

        def skip(B=B):
            report["notes"].append(f"latency {variant} batch {B}: compile exceeded {args.compile_budget}s; skipped")
            print(report["notes"][-1], flush=True)
            report.finish()

        t0 = time.perf_counter()
        with (Watchdog(args.compile_budget, skip) if compiled else contextlib.nullcontext()):
            run()
            _sync(device)
        t_first = time.perf_counter() - t0
        for _ in range(args.warmup):
            run()
        _sync(device)
        times = []
        for _ in range(args.iters):
            dt, out = timed()
            times.append(dt)
        assert out.shape == (B, m.action_horizon, m.action_dim) and torch.isfinite(out).all()
        med = statistics.median(times)
        report.add({"part": "latency", "impl": "torch", "variant": variant, "batch": B,
                    "seq_len": decoder_tokens(cfg), "vision_tokens": vision_tokens(cfg),
                    "dtype": f"{args.dtype} weights" + (" + autocast" if amp else ""),
                    "median_ms": 1e3 * med, "p90_ms": 1e3 * _pct(times, 0.9),
                    "min_ms": 1e3 * min(times), "iters": args.iters, "num_steps": args.num_steps,
                    "first_call_s": t_first, "build_s": t_build,
                    "infer_gflop_per_sample": flops / 1e9, "model_tflops": flops * B / med / 1e12,
                    "peak_mem_gib": (torch.cuda.max_memory_allocated(device) / 2 ** 30) if device.type == "cuda" else None})
    del model


class Report(dict):
    """Rows + notes; prints a table and writes JSON on finish (also when a watchdog fires)."""

    def __init__(self, args, device):
        super().__init__(script="peer_torch", device=device_name(device), versions=versions(),
                         config=args.config, rows=[], notes=[], command=" ".join(sys.argv))
        self.path = args.json

    def add(self, row):
        self["rows"].append(row)
        print("row:", json.dumps(row), flush=True)
        self.write()

    def write(self):
        if self.path:
            Path(self.path).write_text(json.dumps(self, indent=1))

    def finish(self):
        self.write()
        print(format_table(self), flush=True)


def _f(x, fmt):
    return "-" if x is None else format(x, fmt)


def format_table(rep) -> str:
    v = rep["versions"]
    lines = [f"device {rep['device']}; torch {v['torch']}, transformers {v['transformers']}, "
             f"CUDA {v.get('cuda')}, python {v['python']}; config {rep['config']}"]
    tr = [r for r in rep["rows"] if r["part"] == "train"]
    if tr:
        lines += ["", "| peer train | batch | seq (dec/vis) | dtype | step ms (p90) | back to back ms | samples/s | model TFLOP/s | MFU % vs vendor peak | peak GiB | first step s | loss |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in tr:
            lines.append(f"| {r['variant']} | {r['batch']} | {r['seq_len']}/{r['vision_tokens']} | {r['dtype']} | "
                         f"{r['step_ms']:.1f} ({r['p90_ms']:.1f}) | {_f(r.get('back_to_back_ms'), '.1f')} | "
                         f"{r['samples_per_s']:.2f} | {r['model_tflops']:.1f} | "
                         f"{_f(r['mfu_pct'], '.1f')} | {_f(r['peak_mem_gib'], '.2f')} | {r['first_step_s']:.1f} | {r['loss']:.4f} |")
    la = [r for r in rep["rows"] if r["part"] == "latency"]
    if la:
        lines += ["", "| peer latency | batch | seq (dec/vis) | dtype | median ms | p90 ms | model TFLOP/s | peak GiB | first call s |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in la:
            lines.append(f"| {r['variant']} | {r['batch']} | {r['seq_len']}/{r['vision_tokens']} | {r['dtype']} | "
                         f"{r['median_ms']:.2f} | {r['p90_ms']:.2f} | {r['model_tflops']:.2f} | "
                         f"{_f(r['peak_mem_gib'], '.2f')} | {r['first_call_s']:.1f} |")
    for n in rep["notes"]:
        lines.append(f"note: {n}")
    return "\n".join(lines)


def _samplers(text: str) -> list[str]:
    out = [x for x in text.split(",") if x]
    if not out or set(out) - {"stepwise", "hoisted"}:
        raise argparse.ArgumentTypeError(f"takes stepwise and/or hoisted, got {text!r}")
    return out


def _ints(s):
    return [int(x) for x in str(s).split(",") if x]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="full", help="mw_jax config name or path (sizes of the peer)")
    ap.add_argument("--tiny", action="store_true", help="= --config tiny (CPU smoke test)")
    ap.add_argument("--mode", default="train,latency", help="comma list of train, latency")
    ap.add_argument("--batch", type=int, default=16, help="training batch (global, one device)")
    ap.add_argument("--latency-batch", type=_ints, default=[1, 25])
    ap.add_argument("--latency-sampler", type=_samplers, default=["stepwise"],
                    help="comma list: stepwise (the whole DiT velocity every step, the default) and/or "
                         "hoisted (the DiT conditioned once for all steps, as mw_jax's sampler)")
    ap.add_argument("--steps", type=int, default=20, help="timed training steps")
    ap.add_argument("--back-to-back-windows", type=int, default=BACK_TO_BACK_WINDOWS,
                    help="windows of --steps back-to-back steps; 'back to back ms' is their median")
    ap.add_argument("--iters", type=int, default=30, help="timed latency calls")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--num-steps", type=int, default=10, help="Euler steps at inference")
    ap.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float32"),
                    help="training: autocast dtype (float32 = no autocast); latency: weight dtype")
    ap.add_argument("--attn", default=None, help="attn_implementation for transformers (default: its own, sdpa)")
    ap.add_argument("--compile", action="store_true", help="add torch.compile variants")
    ap.add_argument("--no-eager", action="store_true", help="only the compiled variants")
    ap.add_argument("--compile-mode", default="default")
    ap.add_argument("--compile-budget", type=float, default=240.0, help="seconds allowed for the first (compiling) call")
    ap.add_argument("--no-checkpointing", action="store_true")
    ap.add_argument("--keep-lm-head", action="store_true")
    ap.add_argument("--device", default=None, help="default: cuda if available else cpu")
    ap.add_argument("--json", default=None)
    ap.add_argument("overrides", nargs="*", help="mw_jax config overrides key=value")
    args = ap.parse_args(argv)
    if args.tiny:
        args.config = "tiny"
    cfg = load_config(args.config, args.overrides)
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    modes = [x for x in args.mode.split(",") if x]
    report = Report(args, device)
    print(f"peer_torch: {report['device']}; {json.dumps(report['versions'])}; config {cfg.name}; "
          f"decoder tokens {decoder_tokens(cfg)}, vision tokens {vision_tokens(cfg)}", flush=True)
    variants = ([] if args.no_eager else [False]) + ([True] if args.compile else [])
    for mode in modes:
        for compiled in variants:
            fn = {"train": bench_train, "latency": bench_latency}[mode]
            try:
                fn(cfg, device, args, report, compiled)
            except Exception as e:  # noqa: BLE001 - keep the other variants
                import traceback

                traceback.print_exc()
                report["notes"].append(f"{mode} {'compile' if compiled else 'eager'} failed: {type(e).__name__}: {e}"[:500])
                if device.type == "cuda":
                    torch.cuda.empty_cache()
    report.finish()
    return report


if __name__ == "__main__":
    main()
