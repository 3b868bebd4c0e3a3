"""Full-size MotionWeave: InternVL3-2B (InternViT-300M + Qwen2.5-1.5B) and the paper's heads.

DiT 12 layers x 768 x 12 heads, AIMG 4 queries x 512, HRC 768 x 8 heads; the paper's
training recipe (AdamW 1e-5, wd 0, clip 1.0, global batch 16, 20k steps).

The towers run under ``nn.scan`` (``model.scan_layers``, mw_jax/scan.py): the unrolled
train step did not finish compiling in 470 s on an H100; scanned, it compiles in 18.3 s on
2 CPU cores (91.9 s unrolled; docs/TRAINING.md) and in 47 s on the H100, where a step at batch
16 took 442 ms with XLA attention and remat full (docs/PERFORMANCE.md, run B). ``model.scan_layers=false`` gives the unrolled layout.
``model.vision.attention_impl=cudnn`` runs the ViT's attention through cuDNN's fused kernel on
NVIDIA GPUs: off by default because nothing else runs it (a CPU refuses it), and the setting of
every GPU figure since run 9 (the step 410 -> 269 ms on an H100, docs/PERFORMANCE.md).
``model.decoder.attention_impl=cudnn`` does the same for the decoder's causal attention (its
rows packed, mw_jax/decoder.py). The fastest step measured, 220.4 ms on an H200 (run 19), adds
both, ``model.remat=dots_attn`` and ``train.mu_dtype=bfloat16`` to this config.
``model.dit.attention_impl=cudnn`` puts the DiT blocks' attention on cuDNN too: one launch in
place of three per block and sampling step (240 launches fewer in the policy call at batch 1,
H200 deviceless compile; untimed on a GPU, so off; docs/PERFORMANCE.md).
"""

from mw_jax.config import Config, ModelConfig


def get_config() -> Config:
    return Config(name="full", model=ModelConfig(scan_layers=True))
