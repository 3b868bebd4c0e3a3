"""Qwen2 causal decoder (the InternVL3-2B language model), Flax linen.

Matches ``transformers.Qwen2Model`` (+ ``lm_head``): GQA self-attention with qkv bias and
no o_proj bias, RoPE (theta = cfg.rope_theta) in the rotate_half layout, SiLU-gated MLP,
pre-norm RMSNorm computed in float32, a final RMSNorm.

Methods (params shared through setup()):
  embed(ids (B, L) int)                                    -> (B, L, D)
  __call__(inputs_embeds (B, L, D), attention_mask (B, L) bool, position_ids (B, L) int)
                                                           -> (B, L, D) after the final norm
  logits(h (B, L, D))                                      -> (B, L, V) float32

Parameter tree (names follow transformers):
  embed_tokens/embedding (V, D), norm/scale (D,), lm_head/kernel (D, V) (only if untied and
  cfg.with_lm_head), layers_<i>/{input_layernorm, post_attention_layernorm}/scale (D,),
  layers_<i>/self_attn/{q_proj (D, Hq*hd) +bias, k_proj, v_proj (D, Hkv*hd) +bias,
  o_proj (Hq*hd, D)}, layers_<i>/mlp/{gate_proj, up_proj (D, F), down_proj (F, D)}.
With ``scan=True`` (``model.scan_layers``) the blocks run under ``nn.scan`` and their
params are one ``layers/...`` subtree with a leading layer axis (mw_jax/scan.py converts).

Attention: by default one (B, 1, L, L) mask (causal and valid keys) for JAX's default kernel.
With ``cfg.attention_impl`` ("xla" or "cudnn") each row is packed first (valid tokens first,
in their order; an odd length gets one row appended), the attention is plain causal through
that implementation, and the outputs are put back in the caller's order: the same values at
valid positions (tests/test_decoder_attention.py).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from mw_jax.attention import fused_projections, name_attention_out
from mw_jax.config import DecoderConfig
from mw_jax.vision import INIT_STD, RMSNorm, dense, remat_block
from mw_jax.sharding import constrain


def rope_cos_sin(position_ids, head_dim: int, theta: float, dtype):
    """position_ids (B, L) -> cos, sin (B, L, head_dim) in ``dtype`` (rotate_half layout)."""
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
    freqs = position_ids.astype(jnp.float32)[..., None] * inv_freq
    emb = jnp.concatenate([freqs, freqs], axis=-1)
    return jnp.cos(emb).astype(dtype), jnp.sin(emb).astype(dtype)


def rotate_half(x):
    h = x.shape[-1] // 2
    return jnp.concatenate([-x[..., h:], x[..., :h]], axis=-1)


def apply_rope(x, cos, sin):
    """x (B, L, H, hd); cos/sin (B, L, hd)."""
    cos, sin = cos[:, :, None, :], sin[:, :, None, :]
    return x * cos + rotate_half(x) * sin


class Qwen2Attention(nn.Module):
    """x (B, L, D), mask (B, 1, L, L) bool or None, cos/sin (B, L, hd) -> (B, L, D).

    ``mask=None``: the rows are packed (Qwen2Decoder, ``cfg.attention_impl`` set), so the
    attention is plain causal, through ``jax.nn.dot_product_attention(is_causal=True,
    implementation=cfg.attention_impl)``."""

    cfg: DecoderConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, mask, cos, sin):
        c = self.cfg
        b, l, _ = x.shape
        hd = c.head_dim
        # one product over the three kernels side by side (grouped-query: k and v are narrower);
        # the params are the three nn.Dense's (mw_jax.attention.fused_projections)
        q, k, v = fused_projections(x, ("q_proj", "k_proj", "v_proj"),
                                    ((c.num_heads * hd,), (c.num_kv_heads * hd,), (c.num_kv_heads * hd,)),
                                    self.dtype, True, nn.initializers.normal(INIT_STD))
        q = q.reshape(b, l, c.num_heads, hd)
        k, v = (a.reshape(b, l, c.num_kv_heads, hd) for a in (k, v))
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        if mask is None:
            o = jax.nn.dot_product_attention(q, k, v, scale=hd ** -0.5, is_causal=True,
                                             implementation=c.attention_impl)
        else:
            o = jax.nn.dot_product_attention(q, k, v, mask=mask, scale=hd ** -0.5)
        if c.attention_impl != "cudnn":  # the fused kernel's residuals are saved by primitive
            o = name_attention_out(o)  # (mw_jax.vision.fused_attention_saveable), not by name
        return dense(c.hidden_size, self.dtype, "o_proj", use_bias=False)(o.reshape(b, l, -1))


class Qwen2MLP(nn.Module):
    cfg: DecoderConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        f = self.cfg.intermediate_size
        g = dense(f, self.dtype, "gate_proj", use_bias=False)(x)
        u = dense(f, self.dtype, "up_proj", use_bias=False)(x)
        return dense(self.cfg.hidden_size, self.dtype, "down_proj", use_bias=False)(jax.nn.silu(g) * u)


class Qwen2Block(nn.Module):
    """Pre-norm decoder layer. x (B, L, D) -> (B, L, D)."""

    cfg: DecoderConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, mask, cos, sin):
        eps = self.cfg.rms_norm_eps
        x = x + Qwen2Attention(self.cfg, self.dtype, name="self_attn")(
            RMSNorm(eps, name="input_layernorm")(x), mask, cos, sin)
        return x + Qwen2MLP(self.cfg, self.dtype, name="mlp")(RMSNorm(eps, name="post_attention_layernorm")(x))


class Qwen2Decoder(nn.Module):
    """Qwen2 decoder; see the module docstring for the methods and shapes.

    Attributes:
      cfg: DecoderConfig.
      dtype: compute dtype (params stay float32; logits are returned in float32).
      remat: "none" | "full" | "dots" | "dots_attn" (mw_jax.vision.remat_block), applied to every block.
    """

    cfg: DecoderConfig
    dtype: Any = jnp.float32
    remat: str = "none"
    scan: bool = False  # blocks under nn.scan (mw_jax.scan): params at layers/... with a layer axis
    scan_unroll: int = 1  # the scan's unroll factor (same params; mw_jax.scan.scanned_blocks)

    def setup(self):
        c = self.cfg
        self.embed_tokens = nn.Embed(c.vocab_size, c.hidden_size, dtype=self.dtype, param_dtype=jnp.float32,
                                     embedding_init=nn.initializers.normal(INIT_STD))
        if self.scan:
            from mw_jax.scan import scanned_blocks

            self.layers = scanned_blocks(Qwen2Block, self.remat, c.num_layers, 3, self.scan_unroll)(c, self.dtype)
        else:
            block = remat_block(Qwen2Block, self.remat)
            self.layers = [block(c, self.dtype) for _ in range(c.num_layers)]
        self.norm = RMSNorm(c.rms_norm_eps)
        if c.with_lm_head and not c.tie_word_embeddings:
            self.lm_head = nn.Dense(c.vocab_size, use_bias=False, dtype=self.dtype, param_dtype=jnp.float32,
                                    kernel_init=nn.initializers.normal(INIT_STD))

    def embed(self, ids):
        """ids (B, L) int -> (B, L, D) in ``dtype``."""
        return self.embed_tokens(ids)

    def __call__(self, inputs_embeds, attention_mask, position_ids):
        """inputs_embeds (B, L, D), attention_mask (B, L) bool (False = padding), position_ids (B, L).

        Returns the last hidden state after the final RMSNorm, (B, L, D). Rows at padded
        query positions are defined (finite) but meaningless.
        """
        b, l, _ = inputs_embeds.shape
        attention_mask = attention_mask.astype(bool)
        x = inputs_embeds.astype(self.dtype)
        packed = self.cfg.attention_impl is not None
        if packed:
            # Valid tokens first, in their order, pads after them: a valid query's causal keys
            # are then exactly the valid keys at or before it, so is_causal is the mask below
            # (a pad query sees the valid tokens and the pads before it: finite, meaningless).
            order = jnp.argsort(~attention_mask, axis=1, stable=True)  # (B, L)
            x = jnp.take_along_axis(x, order[..., None], axis=1)
            position_ids = jnp.take_along_axis(position_ids, order, axis=1)
            mask = None
            if l % 2:
                # cuDNN's fused attention cannot train on an odd length (mw_jax.vision.
                # self_attention); a row appended at the end is a key no earlier query sees
                # (done for "xla" too, so the CPU tests run this path)
                x = jnp.pad(x, ((0, 0), (0, 1), (0, 0)))
                position_ids = jnp.pad(position_ids, ((0, 0), (0, 1)))
        else:
            causal = jnp.tril(jnp.ones((l, l), dtype=bool))
            # Keys: valid positions only. A padded query also sees itself, so no row is fully
            # masked (a fully masked row can give NaN in fused kernels); valid rows are unchanged.
            keys = attention_mask[:, None, :] | jnp.eye(l, dtype=bool)[None]
            mask = (causal[None] & keys)[:, None]  # (B, 1, L, L)
        cos, sin = rope_cos_sin(position_ids, self.cfg.head_dim, self.cfg.rope_theta, self.dtype)
        if self.scan:
            x, _ = self.layers(x, mask, cos, sin)
        else:
            for layer in self.layers:
                x = constrain(layer(x, mask, cos, sin), ("batch", "seq", "embed"))
        x = self.norm(x)
        if packed:  # back to the caller's order (and without an appended row)
            x = jnp.take_along_axis(x[:, :l], jnp.argsort(order, axis=1)[..., None], axis=1)
        if self.is_initializing():  # create every param when initialised through __call__ alone
            self.embed_tokens(jnp.zeros((1, 1), jnp.int32))
            if self.cfg.with_lm_head and not self.cfg.tie_word_embeddings:
                self.lm_head(x[:, :1])
        return x

    def logits(self, h):
        """h (B, L, D) -> (B, L, V) float32 (tied to embed_tokens when cfg.tie_word_embeddings)."""
        if self.cfg.tie_word_embeddings:
            return self.embed_tokens.attend(h.astype(self.dtype)).astype(jnp.float32)
        if not self.cfg.with_lm_head:
            raise ValueError("Qwen2Decoder.logits: the config has with_lm_head=False and untied embeddings, "
                             "so there is no output head")
        return self.lm_head(h).astype(jnp.float32)
