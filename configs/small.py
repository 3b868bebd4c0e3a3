"""Small MotionWeave trained from scratch on one GPU in minutes.

Keeps the 16x16 = 256 visual-token grid of the full model (224 px images, patch 7 ->
32x32 patches -> pixel shuffle -> 16x16) with narrow, shallow towers; the heads keep
their structure at reduced width. The learning rate is raised for from-scratch training.
"""

from mw_jax.config import (AIMGConfig, Config, DataConfig, DecoderConfig, DiTConfig, HRCConfig,
                           ModelConfig, TrainConfig, VisionConfig)


def get_config() -> Config:
    return Config(
        name="small",
        model=ModelConfig(
            vision=VisionConfig(image_size=224, patch_size=7, hidden_size=256, num_layers=4,
                                num_heads=4, mlp_dim=1024),
            decoder=DecoderConfig(vocab_size=512, hidden_size=256, intermediate_size=1024,
                                  num_layers=4, num_heads=4, num_kv_heads=2, head_dim=64,
                                  rope_theta=1e4, tie_word_embeddings=True, with_lm_head=False),
            aimg=AIMGConfig(num_queries=4, motion_dim=128),
            hrc=HRCConfig(width=256, num_heads=4),
            dit=DiTConfig(depth=4, width=256, num_heads=4),
            image_token_id=4,
            proprio_width=256,
        ),
        data=DataConfig(path="data/metaworld_small", image_size=224, mask_resolution=64),
        train=TrainConfig(steps=3000, batch_size=64, learning_rate=3e-4, warmup_steps=200,
                          schedule="cosine", log_every=100, save_every=1000),
    )
