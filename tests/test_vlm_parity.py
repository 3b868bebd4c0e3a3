"""VLM port: shapes/jit smoke tests and parity with transformers' InternVL (CPU, fp32)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mw_jax.config import load_config
from mw_jax.projector import pixel_shuffle
from mw_jax.vlm import VLM, preprocess_images


def _tiny_inputs(m, b=2, l=24, pad=2):
    nv = m.num_visual_tokens
    tok = np.full((b, l), 7, np.int32)
    tok[:, pad + 1:pad + 1 + nv] = m.image_token_id
    mask = np.ones((b, l), bool)
    mask[0, :pad] = False
    tok[0, :pad] = 0
    rng = np.random.default_rng(0)
    px = preprocess_images(rng.integers(0, 255, (b, 40, 40, 3), dtype=np.uint8), m.vision.image_size)
    return px, jnp.asarray(tok), jnp.asarray(mask)


def test_vlm_shapes_jit():
    m = load_config("tiny").model
    vlm = VLM(m, 4)
    px, tok, mask = _tiny_inputs(m)
    assert px.shape == (2, 56, 56, 3) and px.dtype == jnp.float32
    shapes = jax.eval_shape(vlm.init, jax.random.PRNGKey(0), px, tok, mask)  # (a jit compile of init is slow)
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda s: (0.05 * rng.standard_normal(s.shape)).astype(s.dtype), shapes)
    p = params["params"]
    assert set(p) == {"vision", "projector", "decoder", "action_queries"}
    assert p["action_queries"].shape == (4, m.decoder.hidden_size)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(p))
    out = jax.jit(vlm.apply)(params, px, tok, mask)
    d, nv = m.decoder.hidden_size, m.num_visual_tokens
    assert out["A"].shape == (2, 4, d) and out["V"].shape == (2, nv, d) and out["V_proj"].shape == (2, nv, d)
    assert all(np.isfinite(np.asarray(v)).all() for v in out.values())
    logits, h = jax.jit(lambda q, *a: vlm.apply(q, *a, method=VLM.encode_logits))(params, px, tok, mask)
    assert logits.shape == (2, 24, m.decoder.vocab_size) and h.shape == (2, 24, d)
    # V is the decoder hidden state at the image positions of the prompt.
    idx = np.nonzero(np.asarray(tok[1]) == m.image_token_id)[0]
    # (action queries come after the prompt, so the causal prefix is identical)
    np.testing.assert_allclose(np.asarray(out["V"][1]), np.asarray(h[1, idx]), atol=1e-5)
    # remat wraps every block and still differentiates
    from mw_jax.vision import InternViT

    vit = InternViT(m.vision, jnp.float32, remat="dots")
    g = jax.jit(jax.grad(lambda q: vit.apply({"params": q}, px).sum()))(p["vision"])
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(g))


def test_pixel_shuffle_matches_torch():
    torch = pytest.importorskip("torch")
    from transformers.models.internvl.modeling_internvl import InternVLModel

    x = np.random.default_rng(0).standard_normal((2, 8, 8, 12)).astype(np.float32)
    ref = InternVLModel.pixel_shuffle(None, torch.from_numpy(x), 0.5).numpy()
    out = np.asarray(jax.jit(pixel_shuffle, static_argnums=1)(x, 0.5))
    assert out.shape == (2, 4, 4, 48)
    np.testing.assert_array_equal(out, ref)


# ----------------------------------------------------------------------------- parity with transformers

N_V = 16  # 56 px, patch 7 -> 8x8 -> pixel shuffle -> 4x4


def _hf_model(qk_norm: bool, tie: bool, seed: int = 0):
    torch = pytest.importorskip("torch")
    from transformers import InternVLConfig, InternVLForConditionalGeneration

    torch.manual_seed(seed)
    cfg = InternVLConfig(
        vision_config=dict(hidden_size=64, num_hidden_layers=2, num_attention_heads=4, intermediate_size=128,
                           image_size=56, patch_size=7, attention_bias=True, use_qk_norm=qk_norm),
        text_config=dict(model_type="qwen2", hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                         num_attention_heads=4, num_key_value_heads=2, head_dim=16, vocab_size=512,
                         rope_theta=1e4, tie_word_embeddings=tie),
        image_token_id=4, image_seq_length=N_V, downsample_ratio=0.5, tie_word_embeddings=tie)
    model = InternVLForConditionalGeneration(cfg).eval()
    with torch.no_grad():  # zero/one-initialised tensors would make the comparison blind
        for name, p in model.named_parameters():
            if any(s in name for s in ("lambda_", "position_embeddings", "cls_token")):
                p.copy_(torch.randn_like(p) * 0.5)
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.3 * torch.randn_like(p))
            elif "norm" in name and name.endswith("bias"):
                p.copy_(0.3 * torch.randn_like(p))
    return model


def _write_in_memory(model, out):
    """transformers' in-memory names (model.vision_tower.*, lm_head.*) in a safetensors dir."""
    from safetensors.torch import save_file

    out.mkdir()
    (out / "config.json").write_text(model.config.to_json_string())
    save_file({k: v.detach().clone().contiguous() for k, v in model.state_dict().items()},
              str(out / "model.safetensors"))


def _write_opengvlab(model, out, drop_head: bool):
    """OpenGVLab's original layout: fused qkv, ls1/ls2, mlp1.{0,1,3}, InternVLChatConfig."""
    import torch
    from safetensors.torch import save_file

    sd = {k: v.detach().clone() for k, v in model.state_dict().items()}
    new = {}
    vren = [("embeddings.cls_token", "embeddings.class_embedding"),
            ("embeddings.position_embeddings", "embeddings.position_embedding"),
            ("embeddings.patch_embeddings.projection", "embeddings.patch_embedding"),
            ("encoder.layer.", "encoder.layers."), (".lambda_1", ".ls1"), (".lambda_2", ".ls2"),
            ("attention.projection_layer", "attn.proj"), ("attention.q_norm", "attn.q_norm"),
            ("attention.k_norm", "attn.k_norm"), ("layernorm_before", "norm1"), ("layernorm_after", "norm2")]
    for k, v in sd.items():
        if k.startswith("model.vision_tower."):
            if any(f"attention.{n}_proj" in k for n in "qkv"):
                continue
            nk = "vision_model." + k[len("model.vision_tower."):]
            for a, b in vren:
                nk = nk.replace(a, b)
        elif k.startswith("model.multi_modal_projector."):
            nk = k.replace("model.multi_modal_projector.", "mlp1.").replace("layer_norm", "0") \
                  .replace("linear_1", "1").replace("linear_2", "3")
        elif k.startswith("model.language_model."):
            nk = "language_model.model." + k[len("model.language_model."):]
        elif k == "lm_head.weight":
            if drop_head:
                continue
            nk = "language_model.lm_head.weight"
        else:
            raise AssertionError(k)
        new[nk] = v.contiguous()
    for i in range(model.config.vision_config.num_hidden_layers):
        s = f"model.vision_tower.encoder.layer.{i}.attention."
        for t in ("weight", "bias"):
            new[f"vision_model.encoder.layers.{i}.attn.qkv.{t}"] = torch.cat(
                [sd[f"{s}{n}_proj.{t}"] for n in "qkv"], 0).contiguous()
    vc, tc = model.config.vision_config, model.config.text_config
    import json

    cfg = {
        "architectures": ["InternVLChatModel"], "model_type": "internvl_chat", "downsample_ratio": 0.5,
        "ps_version": "v2", "select_layer": -1, "force_image_size": 56, "template": "internvl2_5",
        "vision_config": {"model_type": "intern_vit_6b", "hidden_size": vc.hidden_size, "image_size": 56,
                          "patch_size": 7, "num_hidden_layers": vc.num_hidden_layers,
                          "num_attention_heads": vc.num_attention_heads,
                          "intermediate_size": vc.intermediate_size, "qkv_bias": True,
                          "qk_normalization": vc.use_qk_norm, "layer_norm_eps": 1e-6, "norm_type": "layer_norm",
                          "initializer_factor": 0.1, "hidden_act": "gelu"},
        "llm_config": {"architectures": ["Qwen2ForCausalLM"], "model_type": "qwen2", "hidden_size": tc.hidden_size,
                       "intermediate_size": tc.intermediate_size, "num_hidden_layers": tc.num_hidden_layers,
                       "num_attention_heads": tc.num_attention_heads, "num_key_value_heads": tc.num_key_value_heads,
                       "rms_norm_eps": tc.rms_norm_eps, "rope_theta": 1e4, "vocab_size": tc.vocab_size,
                       "tie_word_embeddings": bool(model.config.tie_word_embeddings), "hidden_act": "silu"},
    }
    out.mkdir()
    (out / "config.json").write_text(json.dumps(cfg))
    (out / "added_tokens.json").write_text(json.dumps({"<img>": 2, "</img>": 3, "<IMG_CONTEXT>": 4}))
    save_file(new, str(out / "model.safetensors"))


def _inputs(b=2, l=26, pad=3):
    tok = np.arange(b * l).reshape(b, l) % 500 + 10
    tok[:, pad + 2:pad + 2 + N_V] = 4
    mask = np.ones((b, l), bool)
    mask[0, :pad] = False
    tok[0, :pad] = 0
    px = np.random.default_rng(1).standard_normal((b, 3, 56, 56)).astype(np.float32)
    return px, tok.astype(np.int32), mask


def _all_outputs(module, px, tok, mask):
    vis, v_proj = module.image_features(px)
    logits, h = module.encode_logits(px, tok, mask)
    out = module(px, tok, mask)
    return vis, v_proj, logits, h, out


@pytest.mark.parametrize("qk_norm,tie", [(True, False), (False, True), (True, True), (False, False)])
def test_parity_with_transformers(tmp_path, qk_norm, tie):
    torch = pytest.importorskip("torch")
    from mw_jax.weights import load_internvl

    model = _hf_model(qk_norm, tie)
    model.save_pretrained(tmp_path / "disk")  # on-disk names (vision_tower.*, language_model.model.*)
    _write_in_memory(model, tmp_path / "mem")
    _write_opengvlab(model, tmp_path / "ogv", drop_head=tie)
    loaded = {fmt: load_internvl(tmp_path / fmt, cfg_overrides={"model.dtype": "float32"}, use_cache=False)
              for fmt in ("disk", "mem", "ogv")}
    cfg, params = loaded["disk"]
    m = cfg.model
    assert m.vision.use_qk_norm == qk_norm and m.decoder.tie_word_embeddings == tie
    assert m.image_token_id == 4 and m.num_visual_tokens == N_V and m.decoder.num_kv_heads == 2
    assert ("lm_head" in params["decoder"]) == (not tie)
    for fmt in ("mem", "ogv"):  # every key format converts to the same tree, bit for bit
        assert loaded[fmt][0].model == m, fmt
        jax.tree.map(np.testing.assert_array_equal, loaded[fmt][1], params)

    px, tok, mask = _inputs()
    pos = np.where(mask, np.cumsum(mask, 1) - 1, 0)
    with torch.no_grad():
        ref = model(input_ids=torch.tensor(tok, dtype=torch.long), pixel_values=torch.tensor(px),
                    attention_mask=torch.tensor(mask, dtype=torch.long),
                    position_ids=torch.tensor(pos), output_hidden_states=True)
        ref_vis = model.model.vision_tower(pixel_values=torch.tensor(px)).last_hidden_state.numpy()
        ref_proj = model.model.get_image_features(torch.tensor(px), vision_feature_layer=-1,
                                                  vision_feature_select_strategy="default").pooler_output.numpy()
    vlm = VLM(m, 4)
    variables = {"params": {**params, "action_queries": np.zeros((4, 64), np.float32)}}
    fn = jax.jit(lambda v, *a: vlm.apply(v, *a, method=_all_outputs))
    vis, v_proj, logits, h, out = fn(variables, jnp.asarray(px.transpose(0, 2, 3, 1)), tok, mask)
    ref_h, ref_logits = ref.hidden_states[-1].numpy(), ref.logits.numpy()
    assert np.abs(ref_vis).max() > 0.5 and np.abs(ref_h[mask]).max() > 0.5  # not degenerate
    for name, a, b in (("vision", vis, ref_vis), ("projector", v_proj, ref_proj),
                       ("hidden", np.asarray(h)[mask], ref_h[mask]),
                       ("logits", np.asarray(logits)[mask], ref_logits[mask])):
        assert a.shape == b.shape, name
        assert np.abs(np.asarray(a) - b).max() <= 1e-5, (name, np.abs(np.asarray(a) - b).max())
    # VLM.__call__: V = decoder hidden state at the image positions (same causal prefix)
    for i in range(2):
        idx = np.nonzero(tok[i] == 4)[0]
        assert np.abs(np.asarray(out["V"][i]) - ref_h[i, idx]).max() <= 1e-5
    np.testing.assert_allclose(np.asarray(out["V_proj"]), ref_proj, atol=1e-5)
    if qk_norm and not tie:  # the packed causal decoder (model.decoder.attention_impl) too
        m_pk = dataclasses.replace(m, decoder=dataclasses.replace(m.decoder, attention_impl="xla"))
        vlm_pk = VLM(m_pk, 4)
        fn_pk = jax.jit(lambda v, *a: vlm_pk.apply(v, *a, method=_all_outputs))
        _, _, logits_pk, h_pk, _ = fn_pk(variables, jnp.asarray(px.transpose(0, 2, 3, 1)), tok, mask)
        assert np.abs(np.asarray(h_pk)[mask] - ref_h[mask]).max() <= 1e-5
        assert np.abs(np.asarray(logits_pk)[mask] - ref_logits[mask]).max() <= 1e-5


def test_decoder_init_through_call_creates_all_params():
    from mw_jax.decoder import Qwen2Decoder

    d = load_config("tiny").model.decoder
    for tie, head in ((True, False), (False, True)):
        dec = Qwen2Decoder(dataclasses.replace(d, tie_word_embeddings=tie, with_lm_head=head))
        shapes = jax.eval_shape(dec.init, jax.random.PRNGKey(0), jnp.zeros((1, 3, d.hidden_size)),
                                jnp.ones((1, 3), bool), jnp.arange(3)[None])["params"]
        assert shapes["embed_tokens"]["embedding"].shape == (d.vocab_size, d.hidden_size)
        assert ("lm_head" in shapes) == (not tie)
