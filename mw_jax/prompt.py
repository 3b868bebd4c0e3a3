"""Instruction -> fixed-length token ids with the InternVL image placeholder.

  builder = make_prompt_builder(cfg)            # or PromptBuilder(cfg, tokenizer=...)
  ids, mask = builder.encode("pick up the puck") # int32 (L,), bool (L,), left padded
  ids, mask = builder.encode_batch([...])        # (B, L), (B, L)
  builder.length                                 # L, fixed for the config

The prompt is one user turn of InternVL's chat template with the image first, then the
instruction, then the generation prompt:

  <|im_start|>user\\n<img>{N_v x <IMG_CONTEXT>}</img>\\n{instruction}<|im_end|>\\n<|im_start|>assistant\\n

Two tokenizers:
  * a local Hugging Face tokenizer directory (cfg.data.tokenizer, or ``tokenizer=`` e.g. the
    checkpoint directory): its chat template renders the message
    ``[{"type": "image"}, {"type": "text", "text": instruction}]``; the single
    ``<IMG_CONTEXT>`` it emits is expanded to ``<img>`` + N_v x ``<IMG_CONTEXT>`` + ``</img>``
    exactly as transformers' InternVLProcessor does for one tile (no dynamic cropping),
    then the text is tokenised like the processor does. Ids match the processor's.
  * "offline": a word-level tokenizer built here with the ``tokenizers`` library over the
    lowercase English words of robot instructions and punctuation (unknown -> <unk>), with
    fixed ids pad=0, unk=1, <img>=2, </img>=3, <IMG_CONTEXT>=4, <|im_start|>=5,
    <|im_end|>=6 and fewer than 512 entries (the small/tiny configs' vocab).

The instruction is truncated to cfg.data.max_text_tokens tokens; L = the prompt with an
empty instruction + max_text_tokens. Pads are on the left (mask False), so the last prompt
token is always at position L - 1.
"""

from __future__ import annotations

import pathlib
from typing import Sequence

import numpy as np

from mw_jax.config import Config

SPECIALS = ("<pad>", "<unk>", "<img>", "</img>", "<IMG_CONTEXT>", "<|im_start|>", "<|im_end|>")
IMG_START, IMG_END, IMG_CONTEXT = "<img>", "</img>", "<IMG_CONTEXT>"

_PUNCT = list(".,;:!?'\"()-/")
_WORDS = """
a an the this that these those it its of to into onto on in inside out outside off from with without
at by for up down over under above below near next between behind front back left right top bottom
side middle center centre and or then until while after before again first second last other
is are be can please now
user assistant system robot arm gripper hand end effector
pick place put set drop lay move push pull press slide lift raise lower grasp grab grip hold release
let go take bring carry reach approach insert remove extract disassemble assemble assembly unplug plug
open close turn rotate twist flip sweep hammer stack unstack align hang fit attach detach
object objects item thing block blocks cube cubes box boxes bin bins puck pucks ball basket hoop
peg pegs hole holes ring rings nut nuts screw bolt round square wrench tool handle lever knob dial
stick sticks shelf shelves drawer drawers door doors window button buttons switch faucet tap cup mug
coffee plate table surface goal target region area zone location position spot slot socket wall
red green blue yellow black white orange purple pink brown gray grey small large big tiny
one two three four five six seven eight nine ten
0 1 2 3 4 5 6 7 8 9
""".split()


def _offline_vocab() -> dict[str, int]:
    vocab: dict[str, int] = {}
    for t in list(SPECIALS) + _PUNCT + _WORDS:
        vocab.setdefault(t, len(vocab))
    assert len(vocab) < 512, len(vocab)
    return vocab


def build_offline_tokenizer():
    """A ``tokenizers.Tokenizer``: lowercase, split on whitespace/punctuation, word level."""
    from tokenizers import AddedToken, Tokenizer, normalizers, pre_tokenizers
    from tokenizers.models import WordLevel

    vocab = _offline_vocab()
    tok = Tokenizer(WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(),
                                                 pre_tokenizers.Punctuation("isolated")])
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in SPECIALS])
    for i, t in enumerate(SPECIALS):
        assert tok.token_to_id(t) == i, (t, tok.token_to_id(t))
    return tok


class PromptBuilder:
    """Fixed-length prompt ids for ``cfg`` (see the module docstring)."""

    def __init__(self, cfg: Config, tokenizer: str | None = None):
        self.cfg = cfg
        self.num_image_tokens = cfg.model.num_visual_tokens
        self.max_text_tokens = cfg.data.max_text_tokens
        spec = tokenizer if tokenizer is not None else cfg.data.tokenizer
        self.kind = "offline" if spec == "offline" else "hf"
        if self.kind == "offline":
            self._tok = build_offline_tokenizer()
            self.pad_id = 0
            self.image_token_id = self._tok.token_to_id(IMG_CONTEXT)
            self.vocab_size = self._tok.get_vocab_size(with_added_tokens=True)
            max_id = self.vocab_size - 1
        else:
            self._hf = _load_hf_tokenizer(spec)
            self.image_token_id = self._hf.convert_tokens_to_ids(IMG_CONTEXT)
            unk = self._hf.unk_token_id
            for t in (IMG_START, IMG_END, IMG_CONTEXT):
                tid = self._hf.convert_tokens_to_ids(t)
                if tid is None or (unk is not None and tid == unk and t != self._hf.unk_token):
                    raise ValueError(f"tokenizer {spec} has no {t!r} token")
            self.pad_id = self._hf.pad_token_id if self._hf.pad_token_id is not None else 0
            self.vocab_size = len(self._hf)
            max_id = max(self._hf.get_vocab().values())
        if max_id >= cfg.model.decoder.vocab_size:
            raise ValueError(f"tokenizer ({spec}) has ids up to {max_id}, but model.decoder.vocab_size is "
                             f"{cfg.model.decoder.vocab_size}")
        if self.image_token_id != cfg.model.image_token_id:
            raise ValueError(f"tokenizer ({spec}) has <IMG_CONTEXT> id {self.image_token_id}, but "
                             f"model.image_token_id is {cfg.model.image_token_id}")
        self.length = len(self._ids("")) + self.max_text_tokens

    # -- rendering
    def render(self, instruction: str) -> str:
        """Prompt text with the image placeholder expanded (before tokenisation)."""
        image = IMG_START + IMG_CONTEXT * self.num_image_tokens + IMG_END
        if self.kind == "offline":
            return f"<|im_start|>user\n{image}\n{instruction}<|im_end|>\n<|im_start|>assistant\n"
        text = self._hf.apply_chat_template(
            [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": instruction}]}],
            add_generation_prompt=True, tokenize=False)
        if text.count(IMG_CONTEXT) != 1:
            raise ValueError(f"the chat template emitted {text.count(IMG_CONTEXT)} {IMG_CONTEXT} placeholders "
                             "for one image (expected 1)")
        return text.replace(IMG_CONTEXT, image)

    def _ids(self, instruction: str) -> list[int]:
        text = self.render(instruction)
        if self.kind == "offline":
            return self._tok.encode(text).ids
        return list(self._hf(text)["input_ids"])

    def _text_ids(self, instruction: str) -> list[int]:
        if self.kind == "offline":
            return self._tok.encode(instruction).ids
        return list(self._hf(instruction, add_special_tokens=False)["input_ids"])

    def _decode(self, ids) -> str:
        if self.kind == "offline":
            return " ".join(self._tok.id_to_token(i) for i in ids)
        return self._hf.decode(ids)

    # -- public
    def encode(self, instruction: str):
        """instruction -> (ids int32 (L,), mask bool (L,)), left padded to ``self.length``."""
        instruction = " ".join(str(instruction).split())
        ids = self._ids(instruction)
        if len(ids) > self.length:
            text_ids = self._text_ids(instruction)
            keep = min(self.max_text_tokens, len(text_ids))
            while len(ids) > self.length and keep >= 0:
                ids = self._ids(self._decode(text_ids[:keep]).strip())
                keep -= 1
            if len(ids) > self.length:  # pragma: no cover - pathological tokenizer
                raise ValueError(f"cannot fit prompt for {instruction!r} into {self.length} tokens")
        out = np.full((self.length,), self.pad_id, np.int32)
        mask = np.zeros((self.length,), bool)
        out[self.length - len(ids):] = ids
        mask[self.length - len(ids):] = True
        return out, mask

    def encode_batch(self, instructions: Sequence[str]):
        """list of B instructions -> (ids int32 (B, L), mask bool (B, L))."""
        pairs = [self.encode(s) for s in instructions]
        if not pairs:
            return np.zeros((0, self.length), np.int32), np.zeros((0, self.length), bool)
        return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])


def _load_hf_tokenizer(path: str):
    p = pathlib.Path(path)
    if not p.is_dir():
        raise ValueError(f"data.tokenizer must be 'offline' or a local Hugging Face tokenizer directory; "
                         f"{path!r} is not a directory")
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(str(p), local_files_only=True)
    if not getattr(tok, "chat_template", None):
        for name in ("chat_template.jinja",):
            if (p / name).exists():
                tok.chat_template = (p / name).read_text()
        if (p / "chat_template.json").exists():
            import json

            tok.chat_template = json.loads((p / "chat_template.json").read_text())["chat_template"]
    if not getattr(tok, "chat_template", None):
        raise ValueError(f"tokenizer directory {path} has no chat template")
    return tok


def make_prompt_builder(cfg: Config, tokenizer: str | None = None) -> PromptBuilder:
    """PromptBuilder for ``cfg`` (``tokenizer`` overrides cfg.data.tokenizer)."""
    return PromptBuilder(cfg, tokenizer)


__all__ = ["PromptBuilder", "make_prompt_builder", "build_offline_tokenizer", "SPECIALS"]
