"""Remat policy "dots_attn": like "dots", but the backward does not run the attention forward again.

Structural checks on CPU, from shapes only (nothing is initialised or run):
* XLA attention (the ViT's default, the decoder's, the DiT's): the compiled value_and_grad of one
  remat'd block has exactly one dot fewer than under "dots" (P @ V is not recomputed; the scores
  and softmax still are, their VJP needs the probabilities).
* cuDNN and Pallas flash attention (the scanned ViT): the fused forward kernel appears once in the
  gradient's jaxpr instead of twice (forward + recompute). cuDNN's trace needs a cuDNN version,
  which a CPU-only jax lacks: the test supplies one (nothing is lowered for a GPU).
That loss and gradients are unchanged is checked in tests/test_step_options.py.
"""

import dataclasses
import re

import jax
import jax.numpy as jnp
import pytest

from mw_jax.config import load_config
from mw_jax.decoder import Qwen2Block, rope_cos_sin
from mw_jax.dit import DiTBlock
from mw_jax.vision import (CUDNN_ATTENTION_FWD, PALLAS_ATTENTION_FWD, InternViT, VisionBlock,
                           _sub_jaxprs, checkpoint_policy, remat_block)

M = load_config("tiny").model
# a matmul that XLA's GPU compile hands to cuBLAS(Lt) is a custom call, not a dot instruction
_LIBRARY_GEMM = r'custom_call_target="__cublas\$(?:lt\$matmul|gemm)'

KEY = jax.random.key(0)


def _grad_of_block(cls, remat, ctor, *args):
    """(jitted value_and_grad over params and inputs, abstract params) of one remat'd block."""
    blk = remat_block(cls, remat)(*ctor)
    params = jax.eval_shape(blk.init, KEY, *args)

    def loss(p, *a):
        return jnp.sum(jnp.square(blk.apply(p, *a).astype(jnp.float32)))

    return jax.jit(jax.value_and_grad(loss, argnums=tuple(range(1 + len(args))))), params


def _spec(*shape, dtype=jnp.float32):
    return jax.ShapeDtypeStruct(shape, dtype)


def test_unknown_policy_is_refused():
    with pytest.raises(ValueError, match="dots_attn"):
        checkpoint_policy("dots_attention")
    assert checkpoint_policy("none") is None and checkpoint_policy("full") is None


def test_vit_block_backward_skips_the_attention_output_recompute():
    x = _spec(2, 1 + M.vision.grid ** 2, M.vision.hidden_size)
    counts = {}
    for remat in ("none", "dots", "dots_attn"):
        f, params = _grad_of_block(VisionBlock, remat, (M.vision, jnp.float32), x)
        text = f.lower(params, x).compile().as_text()
        counts[remat] = len(re.findall(r"= \S+ dot\(", text)) + len(re.findall(_LIBRARY_GEMM, text))
    # "dots" recomputes QK^T and PV (+2 over no remat); "dots_attn" keeps PV's output and
    # recomputes QK^T only (+1)
    assert counts["dots"] - counts["none"] == 2 and counts["dots_attn"] - counts["none"] == 1, counts
    if jax.default_backend() == "cpu":
        # 4 projections (q/k/v as one product, mw_jax.attention.fused_projections; out; fc1; fc2;
        # +2 dots each backward) and QK^T, PV (+2 each): 18 without remat (24 when q, k and v
        # were three products). On a GPU, dot instructions alone counted 18, 20, 19 with the
        # three products (run 19: H200, jax 0.11.2), the other matmuls being library calls or
        # inside other kernels, so there only the differences count
        assert counts["none"] == 18, counts


def test_decoder_and_dit_blocks_name_their_attention_output():
    d, w = M.decoder, M.dit
    b, seq = 2, 12
    x = _spec(b, seq, d.hidden_size)
    mask = jnp.tril(jnp.ones((seq, seq), bool))[None, None].repeat(b, 0)
    cos, sin = rope_cos_sin(jnp.arange(seq)[None].repeat(b, 0), d.head_dim, d.rope_theta, jnp.float32)
    cases = {
        "decoder": (Qwen2Block, (d, jnp.float32), (x, mask, cos, sin)),
        "dit": (DiTBlock, (w.width, w.num_heads, w.mlp_ratio, False, jnp.float32), (_spec(b, 8, w.width), _spec(b, 6 * w.width))),
    }
    for name, (cls, ctor, args) in cases.items():
        n = {}
        for remat in ("dots", "dots_attn"):
            blk = remat_block(cls, remat)(*ctor)
            params = jax.eval_shape(blk.init, KEY, *args)
            f = jax.jit(jax.grad(lambda p, *a: jnp.sum(jnp.square(blk.apply(p, *a).astype(jnp.float32)))))
            n[remat] = f.lower(params, *args).as_text().count("stablehlo.dot_general")
        assert n["dots_attn"] == n["dots"] - 1, (name, n)


def _count_eqns(jaxpr, pred) -> int:
    n = 0
    for eqn in jaxpr.eqns:
        n += bool(pred(eqn))
        n += sum(_count_eqns(j, pred) for j in _sub_jaxprs(eqn.params))
    return n


def _fused_forward_count(impl, remat, dtype):
    cfg = dataclasses.replace(M.vision, attention_impl=impl)
    vit = InternViT(cfg, dtype, remat, scan=True)
    x = _spec(2, cfg.image_size, cfg.image_size, 3)
    params = jax.eval_shape(vit.init, KEY, x)
    grad = jax.grad(lambda p, x: jnp.sum(jnp.square(vit.apply(p, x).astype(jnp.float32))))
    jaxpr = jax.make_jaxpr(grad)(params, x).jaxpr

    def is_forward_kernel(eqn):
        if impl == "cudnn":
            return eqn.primitive.name == CUDNN_ATTENTION_FWD
        name = eqn.params.get("name", eqn.params.get("name_and_src_info"))
        return eqn.primitive.name == "pallas_call" and str(getattr(name, "name", name)) == PALLAS_ATTENTION_FWD

    return _count_eqns(jaxpr, is_forward_kernel)


@pytest.mark.parametrize("impl", ["cudnn", "pallas"])
def test_fused_attention_forward_runs_once_under_dots_attn(impl, monkeypatch):
    if impl == "cudnn":
        from jax._src.cudnn import fused_attention_stablehlo as fa

        if jax.default_backend() != "gpu":  # trace only: a CPU jax has no cuDNN version to report
            monkeypatch.setattr(fa, "check_cudnn_version", lambda: 91000)
    dtype = jnp.bfloat16 if impl == "cudnn" else jnp.float32
    counts = {remat: _fused_forward_count(impl, remat, dtype) for remat in ("dots", "dots_attn")}
    # the scanned tower's body: the forward, and under "dots" its recompute in the backward
    assert counts == {"dots": 2, "dots_attn": 1}, counts
