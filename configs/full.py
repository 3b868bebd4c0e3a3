"""Full-size MotionWeave: InternVL3-2B (InternViT-300M + Qwen2.5-1.5B) and the paper's heads.

DiT 12 layers x 768 x 12 heads, AIMG 4 queries x 512, HRC 768 x 8 heads; the paper's
training recipe (AdamW 1e-5, wd 0, clip 1.0, global batch 16, 20k steps).
"""

from mw_jax.config import Config


def get_config() -> Config:
    return Config(name="full")
