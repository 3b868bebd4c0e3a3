"""A CPU-sized MotionWeave on the paper's full dataset: the CPU fallback of the Table 2 ablation.

The paper's data and protocol (six tasks, 25 expert demonstrations of 175 steps each, 25
evaluation episodes per task, replan every 2 steps) with a model small enough to train on
two CPU cores in minutes: 112 px images, patch 14 -> 8x8 patches -> pixel shuffle -> 4x4 =
16 visual tokens, towers of width 64 and depth 2. Not the `small` config of issue #8 (that
needs a GPU); docs/RESULTS.md reports the two apart.

    CONFIG=configs/tiny_six.py ROOT=runs/ablation_cpu bash scripts/ablation.sh 2000
"""

from mw_jax.config import (AIMGConfig, Config, DataConfig, DecoderConfig, DiTConfig, HRCConfig,
                           ModelConfig, TrainConfig, VisionConfig)


def get_config() -> Config:
    return Config(
        name="tiny_six",
        model=ModelConfig(
            vision=VisionConfig(image_size=112, patch_size=14, hidden_size=64, num_layers=2,
                                num_heads=2, mlp_dim=128),
            decoder=DecoderConfig(vocab_size=512, hidden_size=64, intermediate_size=128,
                                  num_layers=2, num_heads=4, num_kv_heads=2, head_dim=16,
                                  rope_theta=1e4, tie_word_embeddings=True, with_lm_head=False),
            aimg=AIMGConfig(num_queries=4, motion_dim=32, mlp_ratio=2),
            hrc=HRCConfig(width=64, num_heads=2),
            dit=DiTConfig(depth=2, width=64, num_heads=2, mlp_ratio=2),
            image_token_id=4,
            proprio_width=64,
            dtype="float32",
        ),
        data=DataConfig(path="data/metaworld_tiny_six", image_size=112, mask_resolution=32,
                        max_text_tokens=16, workers=2),
        train=TrainConfig(steps=2000, batch_size=32, learning_rate=1e-3, warmup_steps=100,
                          schedule="cosine", log_every=50, save_every=500, keep_checkpoints=2),
    )
