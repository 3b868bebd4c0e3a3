"""Full-size MotionWeave: InternVL3-2B (InternViT-300M + Qwen2.5-1.5B) and the paper's heads.

DiT 12 layers x 768 x 12 heads, AIMG 4 queries x 512, HRC 768 x 8 heads; the paper's
training recipe (AdamW 1e-5, wd 0, clip 1.0, global batch 16, 20k steps).

The towers run under ``nn.scan`` (``model.scan_layers``, mw_jax/scan.py): the unrolled
train step did not finish compiling in 470 s on an H100; scanned, it compiles in 15.5 s on
2 CPU cores (85 s unrolled) and in 47 s on the H100, where a step at batch 16 takes 442 ms
(docs/PERFORMANCE.md). ``model.scan_layers=false`` gives the unrolled layout.
``model.vision.attention_impl=cudnn`` runs the ViT's attention through cuDNN's fused kernel on
NVIDIA GPUs (off by default until measured).
"""

from mw_jax.config import Config, ModelConfig


def get_config() -> Config:
    return Config(name="full", model=ModelConfig(scan_layers=True))
