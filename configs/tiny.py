"""Tiny MotionWeave for CPU tests and the README demo (seconds per step on 2 cores).

56 px images, patch 7 -> 8x8 patches -> pixel shuffle -> 4x4 = 16 visual tokens; every
module present at width 32-64 and depth 1-2; float32 compute so tests compare exactly.
"""

from mw_jax.config import (AIMGConfig, Config, DataConfig, DecoderConfig, DiTConfig, EvalConfig,
                           HRCConfig, ModelConfig, TrainConfig, VisionConfig)


def get_config() -> Config:
    return Config(
        name="tiny",
        model=ModelConfig(
            vision=VisionConfig(image_size=56, patch_size=7, hidden_size=32, num_layers=2,
                                num_heads=2, mlp_dim=64),
            decoder=DecoderConfig(vocab_size=512, hidden_size=64, intermediate_size=128,
                                  num_layers=2, num_heads=4, num_kv_heads=2, head_dim=16,
                                  rope_theta=1e4, tie_word_embeddings=True, with_lm_head=False),
            aimg=AIMGConfig(num_queries=4, motion_dim=32, mlp_ratio=2),
            hrc=HRCConfig(width=32, num_heads=2),
            dit=DiTConfig(depth=2, width=32, num_heads=2, mlp_ratio=2),
            image_token_id=4,
            proprio_width=32,
            dtype="float32",
        ),
        data=DataConfig(path="data/metaworld_tiny", tasks=("pick-place", "hand-insert"),
                        episodes_per_task=2, episode_length=24, image_size=56,
                        mask_resolution=16, max_text_tokens=16, workers=2),
        train=TrainConfig(steps=300, batch_size=8, learning_rate=1e-3, log_every=25,
                          save_every=100, keep_checkpoints=2),
        eval=EvalConfig(episodes=1, max_steps=12, workers=1),
    )
