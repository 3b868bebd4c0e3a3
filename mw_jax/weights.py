"""InternVL checkpoint conversion: Hugging Face directory <-> mw_jax Flax params.

Public API
  load_internvl(path, cfg_overrides=None, dtype=jnp.float32, allow_pickle=False,
                cache_dir=None, *, base=None, use_cache=True) -> (Config, params)
      params = {"vision": ..., "projector": ..., "decoder": ...} of numpy arrays in
      ``dtype`` laid out exactly like ``VLM(...).init(...)["params"]`` minus action_queries.
  derive_model_config(hf_config: dict, path=None, base=None) -> ModelConfig
  export_internvl(params, cfg, out_dir, dtype=None, max_shard_bytes=None) -> out_dir
      Flax params -> a directory that ``InternVLForConditionalGeneration.from_pretrained``
      loads (config.json + model.safetensors, or shards + model.safetensors.index.json).
  merge_into_policy(policy_params, vlm_params) -> policy_params with params["vlm"] replaced
      (action_queries kept), shapes checked.
  expected_param_shapes(model_cfg) -> nested dict of shapes (the Flax tree of the VLM
      backbone, without action_queries).
  WeightLoadError  (ValueError) -- missing / unexpected / mis-shaped tensors, corrupt files,
      refused pickle checkpoints. Its message lists every problem by name and shape.

Key formats accepted (detected from the tensor names):
  "hf"        transformers in memory: model.vision_tower.*, model.multi_modal_projector.*,
              model.language_model.*, lm_head.weight
  "hf_disk"   transformers on disk (what save_pretrained writes): vision_tower.*,
              multi_modal_projector.*, language_model.model.*, language_model.lm_head.weight
  "opengvlab" OpenGVLab's original InternVLChatModel: vision_model.* (fused attn.qkv,
              ls1/ls2, norm1/norm2), mlp1.{0,1,3}, language_model.model.*,
              language_model.lm_head.weight
The lm_head is tied to the embedding when it is absent from the checkpoint.

Conversion is tensor by tensor: safetensors headers are parsed here (no full-file read),
every name/shape is checked before any data is read, then each tensor is read with one
``np.fromfile`` (bf16 through ml_dtypes), cast and transposed into its final array. Peak
memory is the converted params plus one tensor.

The converted params are cached under ``cache_dir`` (default ``<path>/.mw_jax_cache`` if
writable, else ``~/.cache/mw_jax``), keyed by a fingerprint of the source files (names,
sizes, mtimes), config.json's contents and the dtype. The default cache format is one flat
safetensors file in the Flax layout (streamed out, read back with np.fromfile: no
conversion, no extra copy); ``cache_format="orbax"`` uses an orbax PyTreeCheckpointer
instead (measured slower and ~2x heavier in memory on a 2B model, see docs/WEIGHTS.md).
Entries are written into a temporary directory and renamed into place, so a crash never
leaves a half cache, and nothing is written when conversion fails.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import os
import pathlib
import re
import shutil
import tempfile
import warnings
from typing import Any, Callable, Iterable

import jax.numpy as jnp
import ml_dtypes
import numpy as np

from mw_jax import config as mwc
from mw_jax.config import Config, ModelConfig

CACHE_VERSION = "1"
STATS = {"conversions": 0, "cache_hits": 0, "cache_writes": 0}  # counters (tests, logging)


class WeightLoadError(ValueError):
    """A checkpoint does not match the model; ``missing``/``unexpected``/``mismatched`` hold details."""

    def __init__(self, message, missing=(), unexpected=(), mismatched=()):
        super().__init__(message)
        self.missing = list(missing)
        self.unexpected = list(unexpected)
        self.mismatched = list(mismatched)


# ----------------------------------------------------------------------------- safetensors I/O

_ST_DTYPES = {
    "F64": np.dtype(np.float64), "F32": np.dtype(np.float32), "F16": np.dtype(np.float16),
    "BF16": np.dtype(ml_dtypes.bfloat16), "I64": np.dtype(np.int64), "I32": np.dtype(np.int32),
    "I16": np.dtype(np.int16), "I8": np.dtype(np.int8), "U8": np.dtype(np.uint8), "BOOL": np.dtype(bool),
}
_NP_TO_ST = {v: k for k, v in _ST_DTYPES.items()}


class SafetensorsFile:
    """Header-only view of a .safetensors file; ``read(name)`` reads one tensor.

    Raises WeightLoadError naming the file when the header is corrupt or the file is
    shorter than its header says (truncated download).
    """

    def __init__(self, path):
        self.path = str(path)
        size = os.path.getsize(self.path)
        try:
            with open(self.path, "rb") as f:
                raw = f.read(8)
                if len(raw) < 8:
                    raise ValueError("file shorter than the 8-byte header length")
                n = int.from_bytes(raw, "little")
                if n <= 0 or 8 + n > size:
                    raise ValueError(f"header length {n} does not fit in a {size}-byte file")
                header = json.loads(f.read(n).decode("utf-8"))
            if not isinstance(header, dict):
                raise ValueError("header is not a JSON object")
            self.metadata = header.pop("__metadata__", None) or {}
            self.data_start = 8 + n
            self.tensors = {}
            end_max = 0
            for name, info in header.items():
                dt = _ST_DTYPES.get(info["dtype"])
                if dt is None:
                    raise ValueError(f"tensor {name!r} has unsupported dtype {info['dtype']!r}")
                shape = tuple(int(s) for s in info["shape"])
                start, end = (int(o) for o in info["data_offsets"])
                if end - start != int(np.prod(shape, dtype=np.int64)) * dt.itemsize or start < 0:
                    raise ValueError(f"tensor {name!r}: data_offsets {start}..{end} do not match shape {shape}")
                end_max = max(end_max, end)
                self.tensors[name] = (dt, shape, start)
            if self.data_start + end_max > size:
                raise ValueError(f"truncated: header needs {self.data_start + end_max} bytes, file has {size}")
        except WeightLoadError:
            raise
        except (ValueError, KeyError, TypeError, UnicodeDecodeError) as e:
            raise WeightLoadError(f"corrupt or truncated safetensors file {self.path}: {e}") from None

    def shape(self, name):
        return self.tensors[name][1]

    def read(self, name) -> np.ndarray:
        dt, shape, start = self.tensors[name]
        count = int(np.prod(shape, dtype=np.int64))
        with open(self.path, "rb") as f:
            arr = np.fromfile(f, dtype=dt, count=count, offset=self.data_start + start)
        if arr.size != count:
            raise WeightLoadError(f"corrupt or truncated safetensors file {self.path}: short read of {name!r}")
        return arr.reshape(shape)


def write_safetensors(path, items: list[tuple[str, tuple, np.dtype]], get: Callable[[str], np.ndarray],
                      metadata: dict | None = None):
    """Write a .safetensors file, streaming one tensor at a time.

    items: (name, shape, dtype) in file order; get(name) -> array of that shape (cast to dtype).
    """
    header, off = {}, 0
    for name, shape, dt in items:
        nbytes = int(np.prod(shape, dtype=np.int64)) * np.dtype(dt).itemsize
        header[name] = {"dtype": _NP_TO_ST[np.dtype(dt)], "shape": list(shape), "data_offsets": [off, off + nbytes]}
        off += nbytes
    header["__metadata__"] = metadata or {"format": "pt"}
    hb = json.dumps(header, separators=(",", ":")).encode()
    hb += b" " * (-len(hb) % 8)
    with open(path, "wb") as f:
        f.write(len(hb).to_bytes(8, "little"))
        f.write(hb)
        for name, shape, dt in items:
            a = np.ascontiguousarray(np.asarray(get(name)).astype(dt, copy=False))
            if tuple(a.shape) != tuple(shape):
                raise ValueError(f"write_safetensors: {name} has shape {a.shape}, expected {tuple(shape)}")
            f.write(a.reshape(-1).view(np.uint8).data)
            del a


# ----------------------------------------------------------------------------- config


def _pair(v):
    if isinstance(v, (list, tuple)):
        if len(v) != 2 or v[0] != v[1]:
            raise WeightLoadError(f"only square images/patches are supported, got {v}")
        return int(v[0])
    return int(v)


def _find_image_token_id(path) -> int | None:
    """<IMG_CONTEXT> id from tokenizer files next to the checkpoint, if any."""
    if path is None:
        return None
    p = pathlib.Path(path)
    added = p / "added_tokens.json"
    if added.exists():
        tok = json.loads(added.read_text()).get("<IMG_CONTEXT>")
        if tok is not None:
            return int(tok)
    tj = p / "tokenizer.json"
    if tj.exists():
        for t in json.loads(tj.read_text()).get("added_tokens", []):
            if t.get("content") == "<IMG_CONTEXT>":
                return int(t["id"])
    return None


def derive_model_config(hf: dict, path=None, base: ModelConfig | None = None) -> ModelConfig:
    """ModelConfig (vision/projector/decoder/image_token_id) from an HF config.json dict.

    Understands transformers' InternVLConfig (vision_config/text_config) and OpenGVLab's
    InternVLChatConfig (vision_config/llm_config). Fields the checkpoint does not define
    (heads, dtype, remat, ...) come from ``base`` (default ModelConfig()).
    """
    base = base or ModelConfig()
    vc = hf.get("vision_config") or {}
    if "text_config" in hf:
        layout, tc = "hf", hf["text_config"] or {}
    elif "llm_config" in hf:
        layout, tc = "opengvlab", hf["llm_config"] or {}
    else:
        raise WeightLoadError("config.json has neither text_config (transformers InternVLConfig) nor "
                              "llm_config (OpenGVLab InternVLChatConfig)")
    problems = []

    def need(cond, msg):
        if not cond:
            problems.append(msg)

    need(vc.get("norm_type", "layer_norm") == "layer_norm", f"vision norm_type {vc.get('norm_type')!r} (need layer_norm)")
    need(vc.get("hidden_act", "gelu") == "gelu", f"vision hidden_act {vc.get('hidden_act')!r} (need gelu)")
    need(tc.get("hidden_act", "silu") == "silu", f"text hidden_act {tc.get('hidden_act')!r} (need silu)")
    need(not tc.get("use_sliding_window", False), "text use_sliding_window=True is not supported")
    if layout == "hf":
        need(vc.get("use_mean_pooling", True), "vision use_mean_pooling=False (final vision LayerNorm) is not supported")
        need(vc.get("use_absolute_position_embeddings", True), "vision without absolute position embeddings")
        need(hf.get("projector_hidden_act", "gelu") == "gelu", "projector_hidden_act must be gelu")
        need(hf.get("vision_feature_layer", -1) == -1, "vision_feature_layer must be -1")
        need(hf.get("vision_feature_select_strategy", "default") == "default",
             "vision_feature_select_strategy must be 'default' (drop CLS)")
        qkv_bias = bool(vc.get("attention_bias", False))
        qk_norm = bool(vc.get("use_qk_norm", False))
        ls_init = float(vc.get("layer_scale_init_value", 0.1))
    else:
        need(hf.get("ps_version", "v2") == "v2", f"ps_version {hf.get('ps_version')!r} (need v2)")
        need(hf.get("select_layer", -1) == -1, "select_layer must be -1")
        qkv_bias = bool(vc.get("qkv_bias", True))
        qk_norm = bool(vc.get("qk_normalization", False))
        ls_init = float(vc.get("initializer_factor", 0.1))
    rope = tc.get("rope_parameters") or tc.get("rope_scaling") or {}
    rope_type = rope.get("rope_type", rope.get("type", "default")) if rope else "default"
    need(rope_type == "default", f"text rope_type {rope_type!r} (need default)")
    if problems:
        raise WeightLoadError("unsupported InternVL config: " + "; ".join(problems))

    heads = int(tc.get("num_attention_heads", base.decoder.num_heads))
    hidden = int(tc.get("hidden_size", base.decoder.hidden_size))
    # transformers: the top-level tie_word_embeddings overrides text_config's.
    tie = hf.get("tie_word_embeddings", tc.get("tie_word_embeddings", base.decoder.tie_word_embeddings))
    if layout == "opengvlab":
        tie = tc.get("tie_word_embeddings", False)
    # the checkpoint's shapes replace base's; runtime choices (attention_impl, remat, with_lm_head)
    # stay the run's
    vision = dataclasses.replace(
        base.vision,
        image_size=_pair(vc.get("image_size", hf.get("force_image_size", base.vision.image_size))),
        patch_size=_pair(vc.get("patch_size", base.vision.patch_size)),
        hidden_size=int(vc.get("hidden_size", base.vision.hidden_size)),
        num_layers=int(vc.get("num_hidden_layers", base.vision.num_layers)),
        num_heads=int(vc.get("num_attention_heads", base.vision.num_heads)),
        mlp_dim=int(vc.get("intermediate_size", base.vision.mlp_dim)),
        layer_norm_eps=float(vc.get("layer_norm_eps", base.vision.layer_norm_eps)),
        qkv_bias=qkv_bias, use_qk_norm=qk_norm, layer_scale_init=ls_init)
    decoder = dataclasses.replace(
        base.decoder,
        vocab_size=int(tc.get("vocab_size", base.decoder.vocab_size)),
        hidden_size=hidden,
        intermediate_size=int(tc.get("intermediate_size", base.decoder.intermediate_size)),
        num_layers=int(tc.get("num_hidden_layers", base.decoder.num_layers)),
        num_heads=heads,
        num_kv_heads=int(tc.get("num_key_value_heads", heads)),
        head_dim=int(tc.get("head_dim") or hidden // heads),
        rope_theta=float(rope.get("rope_theta", tc.get("rope_theta", base.decoder.rope_theta))),
        rms_norm_eps=float(tc.get("rms_norm_eps", base.decoder.rms_norm_eps)),
        tie_word_embeddings=bool(tie))
    projector = dataclasses.replace(base.projector, downsample_ratio=float(hf.get("downsample_ratio", 0.5)))
    if layout == "hf":
        image_token_id = int(hf.get("image_token_id", base.image_token_id))
    else:
        image_token_id = hf.get("img_context_token_id") or _find_image_token_id(path) or base.image_token_id
    return dataclasses.replace(base, vision=vision, projector=projector, decoder=decoder,
                               image_token_id=int(image_token_id))


def hf_config_dict(m: ModelConfig) -> dict:
    """config.json (transformers InternVLConfig) for ``m``."""
    v, d = m.vision, m.decoder
    return {
        "architectures": ["InternVLForConditionalGeneration"],
        "model_type": "internvl",
        "downsample_ratio": m.projector.downsample_ratio,
        "image_seq_length": m.num_visual_tokens,
        "image_token_id": m.image_token_id,
        "projector_hidden_act": "gelu",
        "vision_feature_layer": -1,
        "vision_feature_select_strategy": "default",
        "tie_word_embeddings": d.tie_word_embeddings,
        "dtype": "float32",
        "text_config": {
            "model_type": "qwen2", "architectures": ["Qwen2ForCausalLM"], "hidden_act": "silu",
            "hidden_size": d.hidden_size, "intermediate_size": d.intermediate_size,
            "num_hidden_layers": d.num_layers, "num_attention_heads": d.num_heads,
            "num_key_value_heads": d.num_kv_heads, "head_dim": d.head_dim, "vocab_size": d.vocab_size,
            "rms_norm_eps": d.rms_norm_eps, "max_position_embeddings": 32768,
            "rope_parameters": {"rope_theta": d.rope_theta, "rope_type": "default"},
            "tie_word_embeddings": d.tie_word_embeddings, "use_sliding_window": False,
            "sliding_window": None, "attention_dropout": 0.0,
        },
        "vision_config": {
            "model_type": "internvl_vision", "hidden_act": "gelu", "hidden_size": v.hidden_size,
            "num_hidden_layers": v.num_layers, "num_attention_heads": v.num_heads,
            "intermediate_size": v.mlp_dim, "image_size": [v.image_size, v.image_size],
            "patch_size": [v.patch_size, v.patch_size], "num_channels": 3,
            "layer_norm_eps": v.layer_norm_eps, "attention_bias": v.qkv_bias, "use_qk_norm": v.use_qk_norm,
            "layer_scale_init_value": v.layer_scale_init, "norm_type": "layer_norm",
            "use_mean_pooling": True, "use_absolute_position_embeddings": True, "use_mask_token": False,
        },
    }


# ----------------------------------------------------------------------------- the mapping

# A conversion entry: Flax path -> (expected Flax shape, source keys, their shapes, kind).
# kind: "copy" | "linear" (W.T) | "conv" (OIHW -> HWIO) | "qkv:<i>" (row block i of a fused W/b, then .T for W)


@dataclasses.dataclass
class _Entry:
    path: tuple
    shape: tuple
    src: str
    src_shape: tuple
    kind: str


_PREFIXES = {
    "hf": ("model.vision_tower.", "model.multi_modal_projector.", "model.language_model.", "lm_head.weight"),
    "hf_disk": ("vision_tower.", "multi_modal_projector.", "language_model.model.", "language_model.lm_head.weight"),
    "opengvlab": ("vision_model.", "mlp1.", "language_model.model.", "language_model.lm_head.weight"),
}
_IGNORED = re.compile(r"(rotary_emb\.inv_freq|\.rotary_emb\.|position_ids)$")


def detect_format(keys: Iterable[str]) -> str:
    keys = list(keys)
    if any(k.startswith("model.vision_tower.") or k.startswith("model.language_model.") for k in keys):
        return "hf"
    if any(k.startswith("vision_tower.") or k.startswith("multi_modal_projector.") for k in keys):
        return "hf_disk"
    if any(k.startswith("vision_model.") or k.startswith("mlp1.") for k in keys):
        return "opengvlab"
    prefixes = sorted({k.split(".")[0] for k in keys})
    raise WeightLoadError(f"unrecognised checkpoint key format (top-level prefixes: {prefixes}); expected "
                          "transformers (model.vision_tower.* / vision_tower.*) or OpenGVLab (vision_model.*)")


def _entries(m: ModelConfig, fmt: str, with_head: bool) -> list[_Entry]:
    """Every Flax parameter of the backbone with its source tensor in format ``fmt``."""
    v, d = m.vision, m.decoder
    C, F, p, g = v.hidden_size, v.mlp_dim, v.patch_size, v.grid
    r = m.projector.downsample_ratio
    C4 = int(C / (r * r))
    D = d.hidden_size
    VP, PP, LP, HEAD = _PREFIXES[fmt]
    out: list[_Entry] = []

    def add(path, shape, src, src_shape, kind):
        out.append(_Entry(tuple(path), tuple(shape), src, tuple(src_shape), kind))

    def linear(path, src_prefix, din, dout, bias=True):
        add(path + ("kernel",), (din, dout), src_prefix + ".weight", (dout, din), "linear")
        if bias:
            add(path + ("bias",), (dout,), src_prefix + ".bias", (dout,), "copy")

    def norm(path, src_prefix, n, bias=True):
        add(path + ("scale",), (n,), src_prefix + ".weight", (n,), "copy")
        if bias:
            add(path + ("bias",), (n,), src_prefix + ".bias", (n,), "copy")

    # vision
    ogv = fmt == "opengvlab"
    E = VP + "embeddings."
    add(("vision", "patch_embedding", "kernel"), (p, p, 3, C),
        E + ("patch_embedding.weight" if ogv else "patch_embeddings.projection.weight"), (C, 3, p, p), "conv")
    add(("vision", "patch_embedding", "bias"), (C,),
        E + ("patch_embedding.bias" if ogv else "patch_embeddings.projection.bias"), (C,), "copy")
    add(("vision", "cls_token"), (1, 1, C), E + ("class_embedding" if ogv else "cls_token"), (1, 1, C), "copy")
    add(("vision", "position_embedding"), (1, 1 + g * g, C),
        E + ("position_embedding" if ogv else "position_embeddings"), (1, 1 + g * g, C), "copy")
    for i in range(v.num_layers):
        fp = ("vision", f"layers_{i}")
        a = fp + ("attention",)
        if ogv:
            s = f"{VP}encoder.layers.{i}."
            add(fp + ("lambda_1",), (C,), s + "ls1", (C,), "copy")
            add(fp + ("lambda_2",), (C,), s + "ls2", (C,), "copy")
            for j, n in enumerate(("q_proj", "k_proj", "v_proj")):
                add(a + (n, "kernel"), (C, C), s + "attn.qkv.weight", (3 * C, C), f"qkv:{j}")
                if v.qkv_bias:
                    add(a + (n, "bias"), (C,), s + "attn.qkv.bias", (3 * C,), f"qkv:{j}")
            linear(a + ("projection_layer",), s + "attn.proj", C, C)
            qn, kn = s + "attn.q_norm", s + "attn.k_norm"
            ln1, ln2, mlp = s + "norm1", s + "norm2", s + "mlp."
        else:
            s = f"{VP}encoder.layer.{i}."
            add(fp + ("lambda_1",), (C,), s + "lambda_1", (C,), "copy")
            add(fp + ("lambda_2",), (C,), s + "lambda_2", (C,), "copy")
            for n in ("q_proj", "k_proj", "v_proj"):
                linear(a + (n,), s + "attention." + n, C, C, v.qkv_bias)
            linear(a + ("projection_layer",), s + "attention.projection_layer", C, C)
            qn, kn = s + "attention.q_norm", s + "attention.k_norm"
            ln1, ln2, mlp = s + "layernorm_before", s + "layernorm_after", s + "mlp."
        if v.use_qk_norm:
            norm(a + ("q_norm",), qn, C, bias=False)
            norm(a + ("k_norm",), kn, C, bias=False)
        norm(fp + ("layernorm_before",), ln1, C)
        norm(fp + ("layernorm_after",), ln2, C)
        linear(fp + ("mlp", "fc1"), mlp + "fc1", C, F)
        linear(fp + ("mlp", "fc2"), mlp + "fc2", F, C)
    # projector
    names = ("0", "1", "3") if ogv else ("layer_norm", "linear_1", "linear_2")
    norm(("projector", "layer_norm"), PP + names[0], C4)
    linear(("projector", "linear_1"), PP + names[1], C4, D)
    linear(("projector", "linear_2"), PP + names[2], D, D)
    # decoder
    add(("decoder", "embed_tokens", "embedding"), (d.vocab_size, D), LP + "embed_tokens.weight",
        (d.vocab_size, D), "copy")
    hq, hkv = d.num_heads * d.head_dim, d.num_kv_heads * d.head_dim
    for i in range(d.num_layers):
        fp, s = ("decoder", f"layers_{i}"), f"{LP}layers.{i}."
        at = fp + ("self_attn",)
        linear(at + ("q_proj",), s + "self_attn.q_proj", D, hq)
        linear(at + ("k_proj",), s + "self_attn.k_proj", D, hkv)
        linear(at + ("v_proj",), s + "self_attn.v_proj", D, hkv)
        linear(at + ("o_proj",), s + "self_attn.o_proj", hq, D, bias=False)
        norm(fp + ("input_layernorm",), s + "input_layernorm", D, bias=False)
        norm(fp + ("post_attention_layernorm",), s + "post_attention_layernorm", D, bias=False)
        linear(fp + ("mlp", "gate_proj"), s + "mlp.gate_proj", D, d.intermediate_size, bias=False)
        linear(fp + ("mlp", "up_proj"), s + "mlp.up_proj", D, d.intermediate_size, bias=False)
        linear(fp + ("mlp", "down_proj"), s + "mlp.down_proj", d.intermediate_size, D, bias=False)
    norm(("decoder", "norm"), LP + "norm", D, bias=False)
    if with_head:
        add(("decoder", "lm_head", "kernel"), (D, d.vocab_size), HEAD, (d.vocab_size, D), "linear")
    return out


def _has_head(m: ModelConfig) -> bool:
    return m.decoder.with_lm_head and not m.decoder.tie_word_embeddings


def expected_param_shapes(m: ModelConfig) -> dict:
    """Nested dict {vision, projector, decoder} of parameter shapes, as VLM.init creates them."""
    tree: dict = {}
    for e in _entries(m, "hf", _has_head(m)):
        node = tree
        for k in e.path[:-1]:
            node = node.setdefault(k, {})
        node[e.path[-1]] = e.shape
    return tree


def _convert(e: _Entry, raw: np.ndarray, dtype) -> np.ndarray:
    if e.kind == "copy":
        return np.array(raw, dtype=dtype, copy=True)
    if e.kind == "linear":
        return raw.T.astype(dtype, order="C")
    if e.kind == "conv":
        return np.transpose(raw, (2, 3, 1, 0)).astype(dtype, order="C")
    if e.kind.startswith("qkv:"):
        j = int(e.kind[4:])
        n = raw.shape[0] // 3
        blk = raw[j * n:(j + 1) * n]
        return (blk.T if blk.ndim == 2 else blk).astype(dtype, order="C")
    raise AssertionError(e.kind)


def _set_path(tree: dict, path: tuple, value):
    node = tree
    for k in path[:-1]:
        node = node.setdefault(k, {})
    node[path[-1]] = value


# ----------------------------------------------------------------------------- sources


class _Source:
    """Name -> (shape, reader) over safetensors shards or (allow_pickle) torch files."""

    def __init__(self, files: list[str], allow_pickle: bool):
        self.files = files
        self.shapes: dict[str, tuple] = {}
        self._where: dict[str, Any] = {}
        self._torch: dict[str, Any] = {}
        for f in files:
            if f.endswith(".safetensors"):
                st = SafetensorsFile(f)
                for k, (_, shape, _) in st.tensors.items():
                    self.shapes[k] = shape
                    self._where[k] = st
            else:
                sd = _torch_load(f)
                for k, t in sd.items():
                    self.shapes[k] = tuple(t.shape)
                    self._torch[k] = t

    def read(self, key) -> np.ndarray:
        if key in self._where:
            return self._where[key].read(key)
        t = self._torch[key]
        import torch

        if t.dtype == torch.bfloat16:
            return t.contiguous().view(torch.int16).numpy().view(ml_dtypes.bfloat16)
        return t.contiguous().numpy()


def _torch_load(f):
    try:
        import torch
    except ImportError as e:  # pragma: no cover
        raise WeightLoadError(f"reading {f} needs torch") from e
    try:
        sd = torch.load(f, map_location="cpu", weights_only=True, mmap=True)
    except Exception as e:
        raise WeightLoadError(f"cannot read pickle checkpoint {f}: {e}") from None
    if not isinstance(sd, dict):
        raise WeightLoadError(f"pickle checkpoint {f} does not hold a state dict")
    return sd


def _weight_files(path: pathlib.Path, allow_pickle: bool) -> list[str]:
    idx = path / "model.safetensors.index.json"
    if idx.exists():
        try:
            wm = json.loads(idx.read_text())["weight_map"]
        except (ValueError, KeyError) as e:
            raise WeightLoadError(f"corrupt index file {idx}: {e}") from None
        files = sorted(set(wm.values()))
        missing = [f for f in files if not (path / f).exists()]
        if missing:
            raise WeightLoadError(f"{idx} names shard files that do not exist: {missing}")
        return [str(path / f) for f in files]
    st = sorted(glob.glob(str(path / "*.safetensors")))
    if st:
        return st
    pk = sorted(glob.glob(str(path / "*.bin")) + glob.glob(str(path / "*.pt")) + glob.glob(str(path / "*.pth")))
    pk = [f for f in pk if not f.endswith("training_args.bin")]
    if pk:
        if not allow_pickle:
            raise WeightLoadError(f"{path} holds only pickle checkpoints ({[os.path.basename(f) for f in pk]}); "
                                  "pickles can run code when loaded, so they are refused. Convert them to "
                                  "safetensors, or pass allow_pickle=True (torch.load(weights_only=True)).")
        idx = path / "pytorch_model.bin.index.json"
        if idx.exists():
            wm = json.loads(idx.read_text())["weight_map"]
            return [str(path / f) for f in sorted(set(wm.values()))]
        return pk
    raise WeightLoadError(f"no weights found in {path} (expected *.safetensors or model.safetensors.index.json)")


def _fingerprint(path: pathlib.Path, files: list[str], hf_cfg_text: str, dtype) -> str:
    h = hashlib.sha256()
    h.update(f"mw_jax-weights-v{CACHE_VERSION}\n{np.dtype(dtype).name}\n".encode())
    h.update(hf_cfg_text.encode())
    extra = [str(path / "model.safetensors.index.json"), str(path / "pytorch_model.bin.index.json")]
    for f in files + [x for x in extra if os.path.exists(x)]:
        s = os.stat(f)
        h.update(f"{os.path.basename(f)}:{s.st_size}:{s.st_mtime_ns}\n".encode())
    return h.hexdigest()[:32]


def _default_cache_dir(path: pathlib.Path) -> pathlib.Path:
    own = path / ".mw_jax_cache"
    try:
        own.mkdir(exist_ok=True)
        probe = own / f".probe-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
        return own
    except OSError:
        key = hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:16]
        return pathlib.Path(os.path.expanduser("~/.cache/mw_jax")) / key


# ----------------------------------------------------------------------------- cache (orbax)


def _flatten_params(tree, prefix=()):
    for k, v in tree.items():
        if isinstance(v, dict):
            yield from _flatten_params(v, prefix + (k,))
        else:
            yield prefix + (k,), v


def _cache_restore(entry: pathlib.Path):
    """Read a cache entry (either format) -> params of numpy arrays."""
    if (entry / "params.safetensors").exists():
        st = SafetensorsFile(entry / "params.safetensors")
        params: dict = {}
        for name in st.tensors:
            _set_path(params, tuple(name.split("/")), st.read(name))
        return params
    import orbax.checkpoint as ocp

    ckpt = ocp.PyTreeCheckpointer()
    meta = ckpt.metadata(entry / "params")
    tree_meta = getattr(meta, "item_metadata", None) or getattr(meta, "tree", None) or meta
    restore_args = _map_tree(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), _as_dict(tree_meta))
    return ckpt.restore(entry / "params", restore_args=restore_args)


def _as_dict(t):
    if isinstance(t, dict) or hasattr(t, "items"):
        return {k: _as_dict(v) for k, v in t.items()}
    return t


def _map_tree(fn, t):
    if isinstance(t, dict):
        return {k: _map_tree(fn, v) for k, v in t.items()}
    return fn(t)


def _cache_save(cache_dir: pathlib.Path, key: str, params: dict, meta: dict, fmt: str = "safetensors"):
    cache_dir.mkdir(parents=True, exist_ok=True)
    final = cache_dir / key
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{key}.tmp-", dir=cache_dir))
    try:
        if fmt == "orbax":
            import orbax.checkpoint as ocp

            ocp.PyTreeCheckpointer().save(tmp / "params", params)
        elif fmt == "safetensors":
            flat = {"/".join(p): v for p, v in _flatten_params(params)}
            write_safetensors(tmp / "params.safetensors",
                              [(k, v.shape, v.dtype) for k, v in flat.items()], flat.__getitem__)
        else:
            raise ValueError(f"cache_format must be 'safetensors' or 'orbax', got {fmt!r}")
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
        (tmp / "COMPLETE").write_text("")
        try:
            os.rename(tmp, final)
        except OSError:  # another process won the race
            shutil.rmtree(tmp, ignore_errors=True)
            return
        STATS["cache_writes"] += 1
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    # drop stale entries (other fingerprints of the same source)
    for old in cache_dir.iterdir():
        if old.name != key and not old.name.startswith(".") and (old / "meta.json").exists():
            try:
                if json.loads((old / "meta.json").read_text()).get("source") == meta["source"]:
                    shutil.rmtree(old, ignore_errors=True)
            except (OSError, ValueError):
                pass


# ----------------------------------------------------------------------------- load


def load_internvl(path, cfg_overrides=None, dtype=jnp.float32, allow_pickle: bool = False,
                  cache_dir=None, *, base: Config | None = None, use_cache: bool = True,
                  cache_format: str = "safetensors"):
    """Load an InternVL checkpoint directory into mw_jax params.

    Args:
      path: local HF directory with config.json and *.safetensors (optionally sharded with
        model.safetensors.index.json); pickles (*.bin/*.pt) only with allow_pickle=True.
      cfg_overrides: dotted overrides applied to the returned Config ({"model.dtype": ...}).
      dtype: dtype of the returned parameter arrays (float32 default; bfloat16 halves memory).
      allow_pickle: permit torch pickle checkpoints (loaded with weights_only=True).
      cache_dir: where converted params are cached (see module docstring).
      base: Config whose non-checkpoint fields (heads, data, train, dtype, ...) are kept;
        its model.decoder.with_lm_head=False drops an untied lm_head. Default Config().
      use_cache: False skips reading and writing the cache.
      cache_format: "safetensors" (default: one flat file in the Flax layout, streamed out
        and read back with np.fromfile) or "orbax" (PyTreeCheckpointer). Either is read.

    Returns:
      (cfg, params): cfg a mw_jax Config whose model.vision/projector/decoder and
      image_token_id come from config.json; params {"vision", "projector", "decoder"} of
      numpy arrays (``dtype``) shaped like ``VLM(cfg.model, ...).init(...)["params"]`` in
      the unrolled layout (``layers_<i>``); for ``model.scan_layers`` configs,
      :func:`merge_into_policy` stacks them (or :func:`mw_jax.scan.stack_layers`).

    Raises:
      WeightLoadError listing missing keys, unexpected keys and shape mismatches; naming a
      corrupt/truncated file; or refusing pickles. Nothing is cached on error.
    """
    path = pathlib.Path(path)
    cfg_file = path / "config.json"
    if not cfg_file.exists():
        raise WeightLoadError(f"{path} has no config.json")
    cfg_text = cfg_file.read_text()
    try:
        hf_cfg = json.loads(cfg_text)
    except ValueError as e:
        raise WeightLoadError(f"{cfg_file} is not valid JSON: {e}") from None
    base = base or Config()
    model_cfg = derive_model_config(hf_cfg, path, base.model)
    cfg = dataclasses.replace(base, model=model_cfg)
    if cfg_overrides:
        cfg = mwc.apply_overrides(cfg, cfg_overrides)
    else:
        mwc.validate(cfg)
    model_cfg = cfg.model
    dtype = np.dtype(dtype)

    files = _weight_files(path, allow_pickle)
    key = _fingerprint(path, files, cfg_text, dtype) + ("h" if _has_head(model_cfg) else "n")
    cdir = pathlib.Path(cache_dir) if cache_dir else None
    if use_cache:
        cdir = cdir or _default_cache_dir(path)
        entry = cdir / key
        if (entry / "COMPLETE").exists():
            try:
                meta = json.loads((entry / "meta.json").read_text())
                if meta.get("tie_word_embeddings") and not model_cfg.decoder.tie_word_embeddings:
                    cfg = _tie(cfg)
                params = _cache_restore(entry)
                _check_tree(params, expected_param_shapes(cfg.model))
                STATS["cache_hits"] += 1
                return cfg, params
            except Exception as e:  # unreadable cache: convert again
                warnings.warn(f"mw_jax cache entry {entry} is unreadable ({type(e).__name__}: {e}); "
                              "converting again")
                shutil.rmtree(entry, ignore_errors=True)

    params, new_model_cfg = convert_files(files, model_cfg, dtype, allow_pickle=allow_pickle)
    tied = new_model_cfg.decoder.tie_word_embeddings and not model_cfg.decoder.tie_word_embeddings
    if tied:
        cfg = _tie(cfg)
    if use_cache:
        _cache_save(cdir, key, params, {"source": str(path.resolve()), "dtype": dtype.name,
                                        "tie_word_embeddings": bool(tied),
                                        "files": [os.path.basename(f) for f in files]}, cache_format)
    return cfg, params


def _tie(cfg: Config) -> Config:
    return mwc.apply_overrides(cfg, {"model.decoder.tie_word_embeddings": True})


def convert_files(files: list[str], model_cfg: ModelConfig, dtype=np.float32, allow_pickle=False):
    """Check every tensor name/shape in ``files``, then convert tensor by tensor -> (params, model_cfg)."""
    src = _Source(files, allow_pickle)
    return convert_source(src.shapes, src.read, model_cfg, dtype)


def convert_source(shapes: dict[str, tuple], read: Callable[[str], np.ndarray], model_cfg: ModelConfig,
                   dtype=np.float32):
    """Convert from any name->shape table and reader -> (params, model_cfg).

    model_cfg comes back with decoder.tie_word_embeddings=True when the checkpoint has no
    lm_head although the config asked for one.
    """
    fmt = detect_format(shapes)
    head_key = _PREFIXES[fmt][3]
    want_head = _has_head(model_cfg)
    if want_head and head_key not in shapes:
        # lm_head absent: tie it to the embedding
        model_cfg = dataclasses.replace(model_cfg, decoder=dataclasses.replace(model_cfg.decoder,
                                                                               tie_word_embeddings=True))
        want_head = False
    entries = _entries(model_cfg, fmt, want_head)
    needed: dict[str, tuple] = {}
    for e in entries:
        needed.setdefault(e.src, e.src_shape)
    missing = [f"{k} {tuple(s)}" for k, s in needed.items() if k not in shapes]
    mismatched = [f"{k}: checkpoint {tuple(shapes[k])} vs model {tuple(s)}"
                  for k, s in needed.items() if k in shapes and tuple(shapes[k]) != tuple(s)]
    ignorable = {head_key}  # a tied or dropped lm_head
    unexpected = [f"{k} {tuple(s)}" for k, s in shapes.items()
                  if k not in needed and k not in ignorable and not _IGNORED.search(k)]
    if missing or mismatched or unexpected:
        lines = [f"checkpoint ({fmt} key format) does not match the model config:"]
        for title, items in (("missing keys", missing), ("unexpected keys", unexpected),
                             ("shape mismatches", mismatched)):
            if items:
                lines.append(f"  {title} ({len(items)}):")
                lines += [f"    {x}" for x in items]
        raise WeightLoadError("\n".join(lines), missing, unexpected, mismatched)

    STATS["conversions"] += 1
    params: dict = {}
    by_src: dict[str, list[_Entry]] = {}
    for e in entries:
        by_src.setdefault(e.src, []).append(e)
    for k, es in by_src.items():
        raw = read(k)
        for e in es:
            arr = _convert(e, raw, dtype)
            assert arr.shape == e.shape, (e.path, arr.shape, e.shape)
            _set_path(params, e.path, arr)
        del raw
    return params, model_cfg


def _check_tree(params: dict, expected: dict, prefix=""):
    errs = []

    def walk(p, e, pre):
        if isinstance(e, dict):
            if not isinstance(p, dict):
                errs.append(f"{pre}: expected a subtree")
                return
            for k in set(e) | set(p):
                if k not in p:
                    errs.append(f"{pre}/{k}: missing")
                elif k not in e:
                    errs.append(f"{pre}/{k}: unexpected")
                else:
                    walk(p[k], e[k], f"{pre}/{k}")
        elif tuple(np.shape(p)) != tuple(e):
            errs.append(f"{pre}: shape {tuple(np.shape(p))} vs expected {tuple(e)}")

    walk(params, expected, prefix)
    if errs:
        raise WeightLoadError("params do not match the model:\n  " + "\n  ".join(sorted(errs)),
                              mismatched=errs)


# ----------------------------------------------------------------------------- export


def _strip(params):
    if "params" in params and isinstance(params["params"], dict):
        params = params["params"]
    if "vlm" in params and "vision" not in params:
        params = params["vlm"]
    return params


def _get_path(tree, path):
    for k in path:
        tree = tree[k]
    return tree


def hf_tensor_plan(m: ModelConfig, fmt: str = "hf_disk") -> list[tuple[str, tuple, list[_Entry]]]:
    """(hf key, hf shape, Flax entries that fill it) for every tensor of the transformers model."""
    plan: dict[str, tuple] = {}
    for e in _entries(m, fmt, _has_head(m)):
        plan.setdefault(e.src, (e.src_shape, []))[1].append(e)
    return [(k, s, es) for k, (s, es) in plan.items()]


def _to_hf(es: list[_Entry], src_shape, get: Callable[[tuple], np.ndarray]) -> np.ndarray:
    e = es[0]
    if e.kind == "copy":
        return np.asarray(get(e.path)).reshape(src_shape)
    if e.kind == "linear":
        return np.asarray(get(e.path)).T
    if e.kind == "conv":
        return np.transpose(np.asarray(get(e.path)), (3, 2, 0, 1))
    blocks = [None] * 3
    for x in es:
        a = np.asarray(get(x.path))
        blocks[int(x.kind[4:])] = a.T if a.ndim == 2 else a
    return np.concatenate(blocks, axis=0)


def export_internvl(params, cfg, out_dir, dtype=None, max_shard_bytes: int | None = None,
                    get: Callable[[tuple], np.ndarray] | None = None) -> str:
    """Write Flax VLM params as a transformers InternVLForConditionalGeneration directory.

    Args:
      params: VLM params ({"params": {...}}, the inner dict, a policy tree with "vlm", or
        {"vision", "projector", "decoder"}), unrolled or scanned (``model.scan_layers``);
        action_queries are ignored.
      cfg: Config or ModelConfig describing ``params``.
      out_dir: created if needed; gets config.json and model.safetensors (or shards
        model-0000i-of-0000n.safetensors + model.safetensors.index.json).
      dtype: tensor dtype on disk (default: the params' own dtype).
      max_shard_bytes: shard size limit (default: a single file).
      get: optional ``get(flax_path) -> array`` used instead of ``params`` (streams tensors
        one at a time, e.g. for generated random weights).
    """
    m = cfg.model if isinstance(cfg, Config) else cfg
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if get is None:
        from mw_jax.scan import unstack_layers  # a scanned policy's stacks -> layers_<i>

        tree = unstack_layers(_strip(params))
        _check_tree({k: tree[k] for k in ("vision", "projector", "decoder")}, expected_param_shapes(m))
        get = lambda path: _get_path(tree, path)  # noqa: E731
    plan = hf_tensor_plan(m, "hf_disk")
    dt0 = np.dtype(dtype) if dtype is not None else np.asarray(get(plan[0][2][0].path)).dtype
    by_key = {k: (s, es) for k, s, es in plan}
    shards: list[list] = [[]]
    size = 0
    for k, s, _ in plan:
        nb = int(np.prod(s)) * dt0.itemsize
        if max_shard_bytes and shards[-1] and size + nb > max_shard_bytes:
            shards.append([])
            size = 0
        shards[-1].append((k, s, dt0))
        size += nb
    names = (["model.safetensors"] if len(shards) == 1 else
             [f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors" for i in range(len(shards))])
    for name, items in zip(names, shards):
        write_safetensors(out / name, items, lambda k: _to_hf(by_key[k][1], by_key[k][0], get))
    if len(shards) > 1:
        total = sum(int(np.prod(s)) * dt0.itemsize for k, s, _ in plan)
        wm = {k: name for name, items in zip(names, shards) for k, _, _ in items}
        (out / "model.safetensors.index.json").write_text(
            json.dumps({"metadata": {"total_size": total}, "weight_map": wm}, indent=1))
    hfc = hf_config_dict(m)
    hfc["dtype"] = {"bfloat16": "bfloat16", "float16": "float16"}.get(dt0.name, "float32")
    (out / "config.json").write_text(json.dumps(hfc, indent=2))
    return str(out)


# ----------------------------------------------------------------------------- policy


def merge_into_policy(policy_params, vlm_params):
    """Put converted vision/projector/decoder params into policy params['vlm'].

    policy_params: {"params": {"vlm": {...}, ...}} or {"vlm": {...}, ...}. vlm_params: the
    load_internvl params (or any tree with those three subtrees); when the policy scans its
    towers (``model.scan_layers``) the converted ``layers_<i>`` are stacked to its layout
    (:func:`mw_jax.scan.stack_layers`). action_queries and all non-VLM params are kept. Every leaf must match the policy's shape (error lists the
    differences); a converted ``decoder/lm_head`` the policy does not have is dropped.
    Converted leaves become numpy arrays of the policy leaf's dtype (host memory; place or
    shard them yourself). Returns a new tree.
    """
    wrapped = "params" in policy_params and isinstance(policy_params["params"], dict) and \
        "vlm" in policy_params["params"]
    inner = policy_params["params"] if wrapped else policy_params
    if "vlm" not in inner:
        raise WeightLoadError("policy params have no 'vlm' subtree")
    src = _strip(vlm_params)
    old_vlm = inner["vlm"]
    if any("layers" in (old_vlm.get(p) or {}) for p in ("vision", "decoder")):
        from mw_jax.scan import stack_layers  # the policy scans its towers (model.scan_layers)

        src = stack_layers(src)
    new_vlm = dict(old_vlm)
    errs = []

    def merge(old, new, pre):
        if isinstance(old, dict) or hasattr(old, "items"):
            if not isinstance(new, dict) and not hasattr(new, "items"):
                errs.append(f"{pre}: expected a subtree")
                return old
            out = {}
            for k in set(old) | set(new):
                if k not in new:
                    errs.append(f"{pre}/{k}: missing from the converted params")
                elif k not in old:
                    if f"{pre}/{k}" != "vlm/decoder/lm_head":  # the policy drops the unused head
                        errs.append(f"{pre}/{k}: not in the policy")
                else:
                    out[k] = merge(old[k], new[k], f"{pre}/{k}")
            return out
        if tuple(np.shape(old)) != tuple(np.shape(new)):
            errs.append(f"{pre}: policy {tuple(np.shape(old))} vs converted {tuple(np.shape(new))}")
            return old
        return np.asarray(new, dtype=old.dtype)

    for part in ("vision", "projector", "decoder"):
        if part not in src:
            errs.append(f"vlm/{part}: missing from the converted params")
            continue
        if part not in old_vlm:
            errs.append(f"vlm/{part}: not in the policy")
            continue
        new_vlm[part] = merge(old_vlm[part], src[part], f"vlm/{part}")
    if errs:
        raise WeightLoadError("converted VLM params do not fit the policy:\n  " + "\n  ".join(sorted(errs)),
                              mismatched=errs)
    new_inner = dict(inner)
    new_inner["vlm"] = new_vlm
    if wrapped:
        out = dict(policy_params)
        out["params"] = new_inner
        return out
    return new_inner
