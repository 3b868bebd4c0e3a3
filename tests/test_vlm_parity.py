"""VLM port: shapes/jit smoke tests and parity with transformers' InternVL (CPU, fp32)."""

from __future__ import annotations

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
    params = jax.jit(vlm.init)(jax.random.PRNGKey(0), px, tok, mask)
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
    # remat variants give the same gradients
    def loss(q, r):
        return VLM(m, 4, remat=r).apply(q, px, tok, mask)["A"].sum()
    g0 = jax.jit(jax.grad(lambda q: loss(q, "none")))(params)
    g1 = jax.jit(jax.grad(lambda q: loss(q, "dots")))(params)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4), g0, g1)


def test_pixel_shuffle_matches_torch():
    torch = pytest.importorskip("torch")
    from transformers.models.internvl.modeling_internvl import InternVLModel

    x = np.random.default_rng(0).standard_normal((2, 8, 8, 12)).astype(np.float32)
    ref = InternVLModel.pixel_shuffle(None, torch.from_numpy(x), 0.5).numpy()
    out = np.asarray(jax.jit(pixel_shuffle, static_argnums=1)(x, 0.5))
    assert out.shape == (2, 4, 4, 48)
    np.testing.assert_array_equal(out, ref)
