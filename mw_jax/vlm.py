"""InternVL3 vision-language backbone with appended action queries, Flax linen.

  VLM(cfg: ModelConfig, num_action_queries N_a); each tower's remat is cfg.tower_remat(tower)
  __call__(pixel_values (B,S,S,3) float, tokens (B,L) int32, token_mask (B,L) bool) -> dict
      A      (B, N_a, D)  decoder last hidden state at the appended action-query positions
      V      (B, N_v, D)  decoder last hidden state at the image (<IMG_CONTEXT>) positions
      V_proj (B, N_v, D)  projector output (what replaced the <IMG_CONTEXT> embeddings)
  encode_logits(pixel_values, tokens, token_mask) -> (logits (B,L,V) f32, last_hidden (B,L,D))
  image_features(pixel_values) -> (vision_hidden (B,1+g*g,C), V_proj (B,N_v,D))

Sequence layout: ``tokens`` is the full prompt, left padded (token_mask False on pads),
containing exactly N_v = cfg.num_visual_tokens copies of cfg.image_token_id among the
unpadded positions. The k-th such position gets the k-th projector output (row-major
grid). The N_a action-query embeddings (param ``action_queries`` (N_a, D), normal std
0.02) are appended after the prompt with mask True, so every prompt token is visible to
them under the causal mask. position_ids = cumsum(mask) - 1 (pads: 0).

Submodules: ``vision`` (InternViT), ``projector`` (Projector), ``decoder`` (Qwen2Decoder).

Also ``preprocess_images(images_uint8 (B,H,W,3), size) -> float32 (B,size,size,3)``:
bicubic resize (jax.image.resize, Keys a=-0.5 like PIL, antialiased when shrinking) to
``size`` when H, W != size, then ImageNet mean/std.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from mw_jax.config import ModelConfig
from mw_jax.decoder import Qwen2Decoder
from mw_jax.projector import Projector
from mw_jax.vision import InternViT, as_dtype

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def preprocess_images(images, size: int):
    """images uint8 (B, H, W, 3) (or float in [0, 255]) -> float32 (B, size, size, 3), normalised."""
    x = jnp.asarray(images).astype(jnp.float32) / 255.0
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"images must be (B, H, W, 3), got {x.shape}")
    if x.shape[1] != size or x.shape[2] != size:
        x = jax.image.resize(x, (x.shape[0], size, size, 3), method="bicubic")
        x = jnp.clip(x, 0.0, 1.0)
    mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
    std = jnp.asarray(IMAGENET_STD, jnp.float32)
    return (x - mean) / std


def image_positions(tokens, token_mask, image_token_id: int, num: int):
    """Indices (B, num) of the first ``num`` image-token positions per row (jit-safe)."""
    is_img = (tokens == image_token_id) & token_mask.astype(bool)
    return jax.vmap(lambda m: jnp.nonzero(m, size=num, fill_value=0)[0])(is_img)


def merge_image_embeddings(embeds, tokens, token_mask, image_embeds, image_token_id: int):
    """Replace the embeddings at image-token positions by ``image_embeds`` in order.

    embeds (B, L, D), tokens/token_mask (B, L), image_embeds (B, N_v, D) -> (B, L, D).
    """
    is_img = (tokens == image_token_id) & token_mask.astype(bool)
    rank = jnp.cumsum(is_img, axis=1) - 1
    rank = jnp.clip(rank, 0, image_embeds.shape[1] - 1)
    gathered = jnp.take_along_axis(image_embeds.astype(embeds.dtype), rank[..., None], axis=1)
    return jnp.where(is_img[..., None], gathered, embeds)


def position_ids_from_mask(mask):
    """mask (B, L) bool -> cumsum(mask) - 1, with padded positions set to 0."""
    mask = mask.astype(bool)
    return jnp.where(mask, jnp.cumsum(mask.astype(jnp.int32), axis=1) - 1, 0).astype(jnp.int32)


class VLM(nn.Module):
    """InternVL3 + N_a appended action queries; see the module docstring."""

    cfg: ModelConfig
    num_action_queries: int = 4

    def setup(self):
        dtype = as_dtype(self.cfg.dtype)
        self.vision = InternViT(self.cfg.vision, dtype, self.cfg.tower_remat("vision"), self.cfg.scan_layers,
                                scan_unroll=self.cfg.scan_unroll)
        self.projector = Projector(self.cfg, dtype)
        self.decoder = Qwen2Decoder(self.cfg.decoder, dtype, self.cfg.tower_remat("decoder"), self.cfg.scan_layers,
                                    self.cfg.scan_unroll)
        self.action_queries = self.param("action_queries", nn.initializers.normal(0.02),
                                         (self.num_action_queries, self.cfg.decoder.hidden_size), jnp.float32)

    def image_features(self, pixel_values):
        """pixel_values (B,S,S,3) -> (vision_hidden (B, 1+g*g, C), V_proj (B, N_v, D))."""
        vis = self.vision(pixel_values)
        return vis, self.projector(vis)

    def _prompt_embeds(self, pixel_values, tokens, token_mask):
        _, v_proj = self.image_features(pixel_values)
        emb = self.decoder.embed(tokens)
        emb = merge_image_embeddings(emb, tokens, token_mask, v_proj, self.cfg.image_token_id)
        return emb, v_proj

    def __call__(self, pixel_values, tokens, token_mask):
        b, l = tokens.shape
        n_v = self.cfg.num_visual_tokens
        token_mask = token_mask.astype(bool)
        emb, v_proj = self._prompt_embeds(pixel_values, tokens, token_mask)
        aq = jnp.broadcast_to(self.action_queries.astype(emb.dtype)[None], (b,) + self.action_queries.shape)
        emb = jnp.concatenate([emb, aq], axis=1)
        mask = jnp.concatenate([token_mask, jnp.ones((b, self.num_action_queries), bool)], axis=1)
        h = self.decoder(emb, mask, position_ids_from_mask(mask))
        idx = image_positions(tokens, token_mask, self.cfg.image_token_id, n_v)
        v = jnp.take_along_axis(h[:, :l], idx[..., None], axis=1)
        return {"A": h[:, l:], "V": v, "V_proj": v_proj}

    def encode_logits(self, pixel_values, tokens, token_mask):
        """Prompt only (no action queries): -> (logits (B, L, V) float32, last_hidden (B, L, D))."""
        token_mask = token_mask.astype(bool)
        emb, _ = self._prompt_embeds(pixel_values, tokens, token_mask)
        h = self.decoder(emb, token_mask, position_ids_from_mask(token_mask))
        return self.decoder.logits(h), h
