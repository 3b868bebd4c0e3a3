"""Prompt builder: offline tokenizer, HF tokenizer directory, parity with InternVLProcessor."""

from __future__ import annotations

import numpy as np
import pytest

from mw_jax.config import load_config, replace
from mw_jax.prompt import SPECIALS, build_offline_tokenizer, make_prompt_builder

TEMPLATE = (
    "{% for message in messages %}{{'<|im_start|>' + message['role'] + '\n'}}"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for content in message['content'] %}{% if content['type'] == 'image' %}{{ '<IMG_CONTEXT>\n' }}"
    "{% elif content['type'] == 'text' %}{{ content['text'] }}{% endif %}{% endfor %}{% endif %}"
    "{{'<|im_end|>\n'}}{% endfor %}{% if add_generation_prompt %}{{'<|im_start|>assistant\n' }}{% endif %}"
)
WORDS = "user assistant pick place the puck at goal insert hand into hole pull stick . ,".split()


def _hf_tokenizer_dir(path, vocab_extra=()):
    """A small word-level HF tokenizer with InternVL's image special tokens and chat template."""
    from tokenizers import AddedToken, Tokenizer, normalizers, pre_tokenizers
    from tokenizers.models import WordLevel
    from transformers import PreTrainedTokenizerFast

    specials = list(SPECIALS) + ["<video>"]
    vocab = {t: i for i, t in enumerate(specials + WORDS + list(vocab_extra))}
    tok = Tokenizer(WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(),
                                                 pre_tokenizers.Punctuation("isolated")])
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in specials])
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>", chat_template=TEMPLATE,
        extra_special_tokens={"start_image_token": "<img>", "end_image_token": "</img>",
                              "context_image_token": "<IMG_CONTEXT>", "video_token": "<video>"})
    fast.save_pretrained(path)
    return fast


def test_offline_tokenizer_fixed_ids_and_length():
    cfg = load_config("tiny")
    b = make_prompt_builder(cfg)
    tok = build_offline_tokenizer()
    assert [tok.token_to_id(t) for t in SPECIALS] == list(range(7)) and tok.get_vocab_size() < 512
    ids, mask = b.encode("Pick the PUCK, and place it at the goal!")
    nv = cfg.model.num_visual_tokens
    assert ids.dtype == np.int32 and mask.dtype == bool and ids.shape == mask.shape == (b.length,)
    assert b.length == nv + cfg.data.max_text_tokens + 7
    assert (ids[~mask] == 0).all() and mask[-1] and not mask[0]  # left padded
    valid = ids[mask].tolist()
    assert valid[:3] == [5, tok.token_to_id("user"), 2] and valid[3:3 + nv] == [4] * nv and valid[3 + nv] == 3
    assert valid[-3:] == [6, 5, tok.token_to_id("assistant")]
    assert tok.token_to_id("puck") in valid and 1 not in valid
    # unknown words -> <unk>; long instructions truncated to max_text_tokens; same length
    ids2, mask2 = b.encode("zorblax " * 50)
    assert ids2.shape == (b.length,) and mask2.all() and (ids2 == 1).sum() == cfg.data.max_text_tokens
    batch, bmask = b.encode_batch(["pick the puck", "insert the peg into the hole"])
    assert batch.shape == bmask.shape == (2, b.length)
    np.testing.assert_array_equal(batch[0], b.encode("pick the puck")[0])


def test_offline_tokenizer_config_checks():
    cfg = load_config("tiny")
    with pytest.raises(ValueError, match="vocab_size"):
        make_prompt_builder(replace(cfg, **{"model.decoder.vocab_size": 100}))
    with pytest.raises(ValueError, match="image_token_id"):
        make_prompt_builder(replace(cfg, **{"model.image_token_id": 7}))
    with pytest.raises(ValueError, match="not a directory"):
        make_prompt_builder(cfg, tokenizer="/nonexistent/tok")


def test_hf_tokenizer_matches_internvl_processor(tmp_path, monkeypatch):
    from transformers import GotOcr2ImageProcessor, InternVLProcessor

    # Without torchvision, ProcessorMixin's class check trips over the video-processor
    # placeholder; the check is irrelevant to tokenisation.
    monkeypatch.setattr(InternVLProcessor, "check_argument_for_proper_class", lambda self, n, a: type(a))

    tok = _hf_tokenizer_dir(tmp_path / "tok")
    cfg = replace(load_config("tiny"), **{"data.tokenizer": str(tmp_path / "tok")})
    b = make_prompt_builder(cfg)
    assert b.kind == "hf" and b.image_token_id == 4
    nv = cfg.model.num_visual_tokens
    proc = InternVLProcessor(image_processor=GotOcr2ImageProcessor(size={"height": 56, "width": 56}),
                             tokenizer=tok, image_seq_length=nv, chat_template=TEMPLATE)
    img = np.zeros((56, 56, 3), np.uint8)
    for text in ["pick the puck , place it at the goal .", "insert hand into hole", "pull the stick"]:
        msgs = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": text}]}]
        prompt = proc.apply_chat_template(msgs, add_generation_prompt=True, tokenize=False)
        ref = proc(text=[prompt], images=[img], crop_to_patches=False)["input_ids"][0]
        ref = list(np.asarray(ref).tolist())
        ids, mask = b.encode(text)
        assert ids[mask].tolist() == ref
        assert ref.count(4) == nv
    # ids beyond the model's vocabulary are refused
    big = _hf_tokenizer_dir(tmp_path / "big", vocab_extra=[f"w{i}" for i in range(600)])
    assert len(big) > 512
    with pytest.raises(ValueError, match="vocab_size"):
        make_prompt_builder(replace(cfg, **{"data.tokenizer": str(tmp_path / "big")}))
