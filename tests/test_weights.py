"""Weight loading: errors, cache behaviour, export round trip, sharding, policy merge (CPU)."""

from __future__ import annotations

import functools
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mw_jax import weights as W
from mw_jax.weights import WeightLoadError, export_internvl, load_internvl, merge_into_policy

torch = pytest.importorskip("torch")


def _hf_model(tie=False):
    from transformers import InternVLConfig, InternVLForConditionalGeneration

    torch.manual_seed(0)
    cfg = InternVLConfig(
        vision_config=dict(hidden_size=64, num_hidden_layers=2, num_attention_heads=4, intermediate_size=128,
                           image_size=56, patch_size=7, attention_bias=True, use_qk_norm=False),
        text_config=dict(model_type="qwen2", hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                         num_attention_heads=4, num_key_value_heads=2, head_dim=16, vocab_size=512,
                         rope_theta=1e4, tie_word_embeddings=tie),
        image_token_id=4, image_seq_length=16, downsample_ratio=0.5, tie_word_embeddings=tie)
    return InternVLForConditionalGeneration(cfg).eval()


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt") / "hf"
    _hf_model().save_pretrained(d)
    return d


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def _rewrite(path, edit):
    """Rewrite a safetensors file through edit(dict of numpy) -> dict."""
    from safetensors.numpy import load_file, save_file

    save_file(edit(load_file(str(path))), str(path))


def _cache_empty(cache):
    return not cache.exists() or not any(cache.iterdir())


def test_cache_hit_and_invalidation(ckpt, tmp_path):
    src = _copy(ckpt, tmp_path / "src")
    cache = tmp_path / "cache"
    n0 = W.STATS["conversions"]
    cfg, p1 = load_internvl(src, cache_dir=cache)
    assert W.STATS["conversions"] == n0 + 1
    entries = [e for e in cache.iterdir()]
    assert len(entries) == 1 and (entries[0] / "COMPLETE").exists()
    hits = W.STATS["cache_hits"]
    cfg2, p2 = load_internvl(src, cache_dir=cache)
    assert W.STATS["conversions"] == n0 + 1 and W.STATS["cache_hits"] == hits + 1  # no conversion
    assert cfg2 == cfg
    jax.tree.map(np.testing.assert_array_equal, p1, p2)
    assert all(isinstance(x, np.ndarray) and x.dtype == np.float32 for x in jax.tree.leaves(p2))
    # a changed source invalidates: new weights with a new mtime
    _rewrite(src / "model.safetensors", lambda d: {**d, "language_model.model.norm.weight":
                                                    d["language_model.model.norm.weight"] * 2})
    _, p3 = load_internvl(src, cache_dir=cache)
    assert W.STATS["conversions"] == n0 + 2
    np.testing.assert_allclose(p3["decoder"]["norm"]["scale"], 2 * p1["decoder"]["norm"]["scale"])
    assert len([e for e in cache.iterdir() if not e.name.startswith(".")]) == 1  # stale entry dropped
    # a changed config.json invalidates too
    c = json.loads((src / "config.json").read_text())
    c["text_config"]["rms_norm_eps"] = 1e-5
    (src / "config.json").write_text(json.dumps(c))
    cfg4, _ = load_internvl(src, cache_dir=cache)
    assert W.STATS["conversions"] == n0 + 3 and cfg4.model.decoder.rms_norm_eps == 1e-5
    # bfloat16 params are a separate entry
    _, pb = load_internvl(src, cache_dir=cache, dtype=jnp.bfloat16)
    assert pb["decoder"]["norm"]["scale"].dtype == jnp.bfloat16


@pytest.mark.parametrize("fmt", ["safetensors", "orbax"])
def test_crash_during_cache_write_leaves_nothing(ckpt, tmp_path, monkeypatch, fmt):
    import orbax.checkpoint as ocp

    cache = tmp_path / "cache"
    real_write = W.write_safetensors

    def half_write(path, items, get, metadata=None):  # write part of the file, then "crash"
        real_write(path, items[:3], get, metadata)
        raise KeyboardInterrupt("simulated crash")

    def boom(self, *a, **k):
        raise KeyboardInterrupt("simulated crash")

    monkeypatch.setattr(W, "write_safetensors", half_write)
    monkeypatch.setattr(ocp.PyTreeCheckpointer, "save", boom)
    with pytest.raises(KeyboardInterrupt):
        load_internvl(ckpt, cache_dir=cache, cache_format=fmt)
    assert _cache_empty(cache)


def test_orbax_cache_format(ckpt, tmp_path):
    cache = tmp_path / "cache"
    _, p1 = load_internvl(ckpt, cache_dir=cache, cache_format="orbax")
    (entry,) = list(cache.iterdir())
    assert (entry / "params").is_dir() and not (entry / "params.safetensors").exists()
    hits = W.STATS["cache_hits"]
    _, p2 = load_internvl(ckpt, cache_dir=cache)
    assert W.STATS["cache_hits"] == hits + 1
    jax.tree.map(np.testing.assert_array_equal, p1, p2)


def _expect_error(src, cache, *fragments, **kw):
    with pytest.raises(WeightLoadError) as ei:
        load_internvl(src, cache_dir=cache, **kw)
    msg = str(ei.value)
    for f in fragments:
        assert f in msg, (f, msg)
    assert _cache_empty(cache), "nothing may be cached on error"
    return ei.value


def test_missing_unexpected_and_mismatched_keys(ckpt, tmp_path):
    src = _copy(ckpt, tmp_path / "src")
    cache = tmp_path / "cache"

    def edit(d):
        d = dict(d)
        d.pop("vision_tower.encoder.layer.1.mlp.fc2.bias")
        d["vision_tower.encoder.layer.0.extra.weight"] = np.zeros((3, 5), np.float32)
        return d

    _rewrite(src / "model.safetensors", edit)
    c = json.loads((src / "config.json").read_text())
    c["text_config"]["intermediate_size"] = 96
    (src / "config.json").write_text(json.dumps(c))
    e = _expect_error(src, cache, "missing keys", "vision_tower.encoder.layer.1.mlp.fc2.bias (64,)",
                      "unexpected keys", "vision_tower.encoder.layer.0.extra.weight (3, 5)",
                      "shape mismatches", "language_model.model.layers.0.mlp.gate_proj.weight: checkpoint (128, 64) "
                      "vs model (96, 64)")
    assert len(e.missing) == 1 and len(e.unexpected) == 1 and len(e.mismatched) == 2 * 3


def test_truncated_and_corrupt_files_named(ckpt, tmp_path):
    src = _copy(ckpt, tmp_path / "src")
    f = src / "model.safetensors"
    data = f.read_bytes()
    f.write_bytes(data[:-100])
    _expect_error(src, tmp_path / "cache", "model.safetensors", "truncated")
    f.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}......" + data[100:])
    _expect_error(src, tmp_path / "cache", "model.safetensors", "corrupt")


def test_unknown_key_format(tmp_path, ckpt):
    src = _copy(ckpt, tmp_path / "src")
    _rewrite(src / "model.safetensors", lambda d: {"foo." + k: v for k, v in d.items()})
    _expect_error(src, tmp_path / "cache", "unrecognised checkpoint key format", "foo")


def test_pickle_refused_unless_allowed(ckpt, tmp_path):
    """A pickled state dict of mixed dtypes (the norms in bfloat16, moved off their init of
    ones so the rounding shows) loads only with allow_pickle, to exactly the values of the
    same tensors saved as float32 safetensors."""
    from safetensors.numpy import load_file, save_file

    rng = np.random.default_rng(0)
    sd, ref_sd = {}, {}
    for k, v in load_file(str(ckpt / "model.safetensors")).items():
        t = torch.from_numpy(v)
        if "norm" in k:
            t = (t + torch.from_numpy(0.01 * rng.standard_normal(v.shape).astype(np.float32))).to(torch.bfloat16)
        sd[k], ref_sd[k] = t, t.float().numpy()
    src, ref_dir = tmp_path / "pk", tmp_path / "ref"
    for d in (src, ref_dir):
        d.mkdir()
        shutil.copy(ckpt / "config.json", d / "config.json")
    torch.save(sd, src / "pytorch_model.bin")
    save_file(ref_sd, str(ref_dir / "model.safetensors"))
    _expect_error(src, tmp_path / "cache", "pickle", "allow_pickle=True", "pytorch_model.bin")
    _, p = load_internvl(src, allow_pickle=True, use_cache=False)
    _, ref = load_internvl(ref_dir, use_cache=False)
    jax.tree.map(np.testing.assert_array_equal, p, ref)
    _, orig = load_internvl(ckpt, use_cache=False)
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(orig)))


@functools.lru_cache(maxsize=None)
def _tiny_flax(tie=False):
    from mw_jax.config import load_config
    from mw_jax.config import replace as cfg_replace
    from mw_jax.vlm import VLM

    cfg = cfg_replace(load_config("tiny"), **{"model.decoder.tie_word_embeddings": tie,
                                               "model.decoder.with_lm_head": True,
                                               "model.vision.use_qk_norm": True})
    m = cfg.model
    vlm = VLM(m, 4)
    l = m.num_visual_tokens + 6
    tok = np.full((1, l), 9, np.int32)
    tok[0, 1:1 + m.num_visual_tokens] = m.image_token_id
    px = np.zeros((1, 56, 56, 3), np.float32)
    # random params straight from the expected shapes (no init compile); non-trivial layer
    # scales and norms so the round trip checks them
    rng = np.random.default_rng(0)
    shapes = W.expected_param_shapes(m)
    params = jax.tree.map(lambda s: (0.1 * rng.standard_normal(s)).astype(np.float32), shapes,
                          is_leaf=lambda x: isinstance(x, tuple))
    params["action_queries"] = np.zeros((4, m.decoder.hidden_size), np.float32)
    variables = {"params": params}
    init_shapes = jax.eval_shape(vlm.init, jax.random.PRNGKey(0), px, tok, np.ones((1, l), bool))
    assert jax.tree.map(lambda x: x.shape, init_shapes) == jax.tree.map(lambda x: x.shape, variables)
    return cfg, vlm, variables


@pytest.mark.parametrize("tie", [False, True])
def test_export_roundtrip_transformers(tmp_path, tie):
    from transformers import InternVLForConditionalGeneration

    from mw_jax.vlm import VLM

    cfg, vlm, variables = _tiny_flax(tie)
    out = export_internvl(variables, cfg, tmp_path / "export")
    model = InternVLForConditionalGeneration.from_pretrained(out).eval()
    m = cfg.model
    b, l = 2, m.num_visual_tokens + 8
    tok = (np.arange(b * l).reshape(b, l) % 200 + 10).astype(np.int32)
    tok[:, 2:2 + m.num_visual_tokens] = m.image_token_id
    mask = np.ones((b, l), bool)
    px = np.random.default_rng(0).standard_normal((b, 56, 56, 3)).astype(np.float32)
    logits, _ = jax.jit(lambda v, *a: vlm.apply(v, *a, method=VLM.encode_logits))(variables, px, tok, mask)
    with torch.no_grad():
        ref = model(input_ids=torch.tensor(tok, dtype=torch.long),
                    pixel_values=torch.tensor(px.transpose(0, 3, 1, 2).copy()),
                    attention_mask=torch.tensor(mask, dtype=torch.long)).logits.numpy()
    assert np.abs(np.asarray(logits) - ref).max() <= 1e-5
    # and back: load_internvl(export) == the original params
    cfg2, p2 = load_internvl(out, use_cache=False, base=cfg)
    assert cfg2.model == cfg.model
    jax.tree.map(np.testing.assert_array_equal, p2,
                 {k: variables["params"][k] for k in ("vision", "projector", "decoder")})


def test_sharded_bf16_export_and_tie_when_head_absent(tmp_path):
    cfg, _, variables = _tiny_flax(tie=False)
    out = tmp_path / "sharded"
    export_internvl(variables, cfg, out, dtype=jnp.bfloat16, max_shard_bytes=60_000)
    idx = json.loads((out / "model.safetensors.index.json").read_text())
    shards = sorted(set(idx["weight_map"].values()))
    assert len(shards) > 2 and all((out / s).exists() for s in shards)
    _, p = load_internvl(out, use_cache=False, base=cfg)
    ref = {k: variables["params"][k] for k in ("vision", "projector", "decoder")}
    jax.tree.map(lambda a, r: np.testing.assert_array_equal(
        a, np.asarray(r).astype(jnp.bfloat16).astype(np.float32)), p, ref)
    # a missing shard is named
    os.rename(out / shards[-1], out / "gone")
    _expect_error(out, tmp_path / "cache", shards[-1])
    os.rename(out / "gone", out / shards[-1])
    # lm_head absent -> tied to the embedding
    head_file = idx["weight_map"]["language_model.lm_head.weight"]
    del idx["weight_map"]["language_model.lm_head.weight"]
    (out / "model.safetensors.index.json").write_text(json.dumps(idx))
    _rewrite(out / head_file, lambda d: {k: v for k, v in d.items() if k != "language_model.lm_head.weight"})
    cfg3, p3 = load_internvl(out, use_cache=False, base=cfg)
    assert cfg3.model.decoder.tie_word_embeddings and "lm_head" not in p3["decoder"]


def test_expected_shapes_match_init_and_merge_into_policy():
    cfg, _, variables = _tiny_flax(tie=False)
    got = jax.tree.map(lambda x: tuple(x.shape), {k: variables["params"][k] for k in ("vision", "projector",
                                                                                       "decoder")})
    assert got == W.expected_param_shapes(cfg.model)
    policy = {"params": {"vlm": jax.tree.map(jnp.zeros_like, variables["params"]), "dit": {"w": jnp.ones(3)}}}
    merged = merge_into_policy(policy, variables)
    for k in ("vision", "projector", "decoder"):
        jax.tree.map(np.testing.assert_array_equal, merged["params"]["vlm"][k], variables["params"][k])
    np.testing.assert_array_equal(merged["params"]["vlm"]["action_queries"], 0)  # kept
    assert merged["params"]["dit"]["w"].shape == (3,)
    # a policy without the (unused) lm_head accepts converted params that have one
    no_head = {"params": dict(policy["params"], vlm=dict(policy["params"]["vlm"], decoder={
        k: v for k, v in policy["params"]["vlm"]["decoder"].items() if k != "lm_head"}))}
    merged2 = merge_into_policy(no_head, variables)
    assert "lm_head" not in merged2["params"]["vlm"]["decoder"]
    bad = jax.tree.map(lambda x: x, variables["params"])
    bad["decoder"] = dict(bad["decoder"], norm={"scale": jnp.ones(7)})
    with pytest.raises(WeightLoadError, match="vlm/decoder/norm/scale: policy"):
        merge_into_policy(policy, {"params": bad})


def test_scanned_policy_layout_merge_and_export(tmp_path):
    """A policy with model.scan_layers gets the converted layers_<i> stacked into its
    layers/ subtrees, and exporting its stacked params writes the unrolled checkpoint."""
    from mw_jax.scan import stack_layers

    cfg, _, variables = _tiny_flax(tie=False)
    vlm_ref = {k: variables["params"][k] for k in ("vision", "projector", "decoder")}
    stacked = stack_layers(vlm_ref)
    policy = {"params": {"vlm": dict(jax.tree.map(np.zeros_like, stacked), action_queries=np.zeros((4, 1)))}}
    merged = merge_into_policy(policy, variables)
    jax.tree.map(np.testing.assert_array_equal, {k: merged["params"]["vlm"][k] for k in vlm_ref}, stacked)
    out = export_internvl({"params": merged["params"]["vlm"]}, cfg, tmp_path / "scanned_export")
    _, back = load_internvl(out, use_cache=False, base=cfg)
    jax.tree.map(np.testing.assert_array_equal, back, vlm_ref)


@pytest.mark.slow
def test_train_init_from_starts_from_the_checkpoint(ckpt, tmp_path):
    """train.py --init-from: the VLM starts from the converted weights (lr 0 keeps them),
    the heads start fresh, and the checkpoint's tokenizer setting is adopted; under
    model.scan_layers the run holds the same weights stacked. (Only the scanned layout runs
    through the CLI, to keep CI short: the unscanned merge is the same code minus the
    stacking, checked in-process by test_expected_shapes_match_init_and_merge_into_policy.)"""
    import train
    from mw_jax.checkpoint import load_assets, load_params
    from mw_jax.scan import stack_layers

    run = tmp_path / "run"
    train.main(["--config", "tiny", "--workdir", str(run), "--init-from", str(ckpt), "--fake-data",
                "--no-progress", "train.steps=1", "train.learning_rate=0.0", "train.save_every=1",
                "model.scan_layers=true"])
    params = load_params(run)
    _, vlm = load_internvl(ckpt, cache_dir=tmp_path / "cache")
    assert "layers" in params["vlm"]["decoder"] and "layers_0" not in params["vlm"]["decoder"]
    vlm = stack_layers(vlm)
    np.testing.assert_array_equal(np.asarray(params["vlm"]["decoder"]["embed_tokens"]["embedding"]),
                                  vlm["decoder"]["embed_tokens"]["embedding"])
    flat_run = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(params["vlm"])[0]}
    flat_hf = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(
        {k: v for k, v in vlm.items()})[0]}
    shared = set(flat_run) & set(flat_hf)
    assert len(shared) > 20
    for k in shared:
        np.testing.assert_array_equal(np.asarray(flat_run[k]), np.asarray(flat_hf[k]), err_msg=k)
    cfg = load_assets(run)["config"]
    assert cfg["model"]["vision"]["hidden_size"] == 64  # derived from the checkpoint, not tiny's 32
    assert cfg["data"]["tokenizer"] == str(ckpt)
