"""Typed configs: strict overrides, variants, round trips, and the full-size parameter count."""

import json

import pytest

from mw_jax.config import VARIANTS, Config, ConfigError, apply_overrides, from_dict, load_config, to_dict


def test_unknown_and_mistyped_keys_are_named():
    with pytest.raises(ConfigError, match="model.dit.dpth"):
        load_config("tiny", ["model.dit.dpth=3"])
    with pytest.raises(ConfigError, match="model.dit.depth: expected an integer"):
        load_config("tiny", ["model.dit.depth=three"])
    with pytest.raises(ConfigError, match="loss.motion_weight: expected a number"):
        apply_overrides(Config(), {"loss.motion_weight": "lots"})
    with pytest.raises(ConfigError, match="is a section"):
        apply_overrides(Config(), {"model.dit": 3})
    with pytest.raises(ConfigError, match="not of the form key=value"):
        load_config("tiny", ["model.dit.depth"])
    with pytest.raises(ConfigError, match="unknown variant 'hrc_only'"):
        load_config("tiny:hrc_only")
    with pytest.raises(ConfigError, match="does not exist"):
        load_config("configs/nope.py")
    with pytest.raises(ConfigError, match="use_hrc=True needs"):
        load_config("tiny", ["model.use_aimg=false"])
    with pytest.raises(ConfigError, match="from_dict_key"):
        from_dict({"model": {"from_dict_key": 1}})


def test_overrides_parse_types_and_variants():
    cfg = load_config("tiny:baseline", ["model.dit.depth=3", "data.tasks=pick-place,assembly",
                                        "loss.motion_weight=0.1", "model.use_hrc=false"])
    assert cfg.model.dit.depth == 3 and cfg.data.tasks == ("pick-place", "assembly")
    assert cfg.loss.motion_weight == 0.1 and cfg.model.use_aimg is False
    for name, ov in VARIANTS.items():
        c = load_config(f"small:{name}")
        for k, v in ov.items():
            node = c
            for part in k.split("."):
                node = getattr(node, part)
            assert node == v


@pytest.mark.parametrize("name", ["full", "small", "tiny"])
def test_json_round_trip(name):
    cfg = load_config(name)
    assert from_dict(json.loads(json.dumps(to_dict(cfg)))) == cfg


def test_config_sizes_match_the_design():
    full = load_config("full").model
    assert (full.vision.hidden_size, full.vision.num_layers, full.vision.num_heads, full.vision.mlp_dim) == (1024, 24, 16, 4096)
    d = full.decoder
    assert (d.hidden_size, d.num_layers, d.num_heads, d.num_kv_heads, d.head_dim, d.intermediate_size, d.vocab_size) == \
        (1536, 28, 12, 2, 128, 8960, 151674)
    assert (full.dit.depth, full.dit.width, full.dit.num_heads) == (12, 768, 12)
    assert (full.aimg.num_queries, full.aimg.motion_dim, full.hrc.width, full.hrc.num_heads) == (4, 512, 768, 8)
    assert full.num_visual_tokens == 256 and load_config("small").model.num_visual_tokens == 256


def test_full_size_backbone_parameter_count_matches_internvl3_2b():
    from mw_jax.param_count import INTERNVL3_2B, backbone_count, policy_counts

    cfg = load_config("full")
    bb = backbone_count(cfg)
    assert abs(bb - INTERNVL3_2B) / INTERNVL3_2B < 0.005, bb
    rows = policy_counts(cfg)
    assert set(rows) == {"vlm.vision", "vlm.projector", "vlm.decoder", "vlm.action_queries",
                         "proprio", "aimg", "hrc", "dit"}
    assert 290e6 < rows["vlm.vision"] < 310e6 and 120e6 < rows["dit"] < 140e6
