"""Pixel shuffle + MLP projector (InternVL ``multi_modal_projector`` / OpenGVLab ``mlp1``).

  vision hidden (B, 1 + g*g, C) -> drop CLS -> (B, g, g, C)
  -> pixel_shuffle(ratio r)      -> (B, g*r, g*r, C / r^2)
  -> flatten row-major           -> (B, N_v, C / r^2)        N_v = (g*r)^2
  -> LayerNorm(eps) -> Linear -> erf GELU -> Linear          -> (B, N_v, D)

Parameter tree: layer_norm/{scale, bias} (C/r^2,), linear_1/{kernel (C/r^2, D), bias},
linear_2/{kernel (D, D), bias}.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from mw_jax.activations import gelu_exact
from mw_jax.config import ModelConfig
from mw_jax.vision import LayerNorm, dense


def pixel_shuffle(x, ratio: float = 0.5):
    """Bit-identical port of transformers' ``InternVLModel.pixel_shuffle`` (v2).

    x (B, W, H, C) -> (B, W*r, H*r, C / r^2). Pure reshapes/transposes, no arithmetic.
    """
    b, w, h, c = x.shape
    if (h * ratio) % 1 or (w * ratio) % 1 or (c / ratio) % 1 or (c / ratio**2) % 1:
        raise ValueError(f"pixel_shuffle: shape {x.shape} is not divisible by ratio {ratio}")
    x = x.reshape(b, w, int(h * ratio), int(c / ratio))
    x = jnp.transpose(x, (0, 2, 1, 3))
    x = x.reshape(b, int(h * ratio), int(w * ratio), int(c / (ratio**2)))
    return jnp.transpose(x, (0, 2, 1, 3))


class Projector(nn.Module):
    """``__call__(vision_hidden (B, 1 + g*g, C)) -> (B, N_v, D)``, N_v = cfg.num_visual_tokens."""

    cfg: ModelConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, vision_hidden):
        b, t, c = vision_hidden.shape
        g = self.cfg.vision.grid
        if t != 1 + g * g:
            raise ValueError(f"Projector expects (B, {1 + g * g}, C) vision features, got {vision_hidden.shape}")
        x = vision_hidden[:, 1:, :].reshape(b, g, g, c)
        x = pixel_shuffle(x, self.cfg.projector.downsample_ratio)
        x = x.reshape(b, -1, x.shape[-1])
        d = self.cfg.decoder.hidden_size
        x = LayerNorm(self.cfg.projector.layer_norm_eps, self.dtype, name="layer_norm")(x)
        x = dense(d, self.dtype, "linear_1")(x)
        x = gelu_exact(x)
        return dense(d, self.dtype, "linear_2")(x)
