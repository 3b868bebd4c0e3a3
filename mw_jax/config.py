"""Typed configuration for mw_jax.

Every setting lives in a frozen dataclass. Config files (``configs/*.py``) define
``get_config(variant: str | None = None) -> Config``. Overrides are dotted
``key=value`` strings (``model.dit.depth=4``); an unknown key or a value of the wrong
type is a :class:`ConfigError` that names it.

Shapes used throughout the package (B = batch):
  image        uint8   (B, data.image_size, data.image_size, 3)
  tokens       int32   (B, L)   prompt ids incl. IMG_CONTEXT placeholders, left padded
  token_mask   bool    (B, L)
  proprio      float32 (B, model.proprio_dim)          (normalised)
  actions      float32 (B, model.action_horizon, model.action_dim)
  motion_target float32 (B, model.aimg.num_queries, model.num_visual_tokens)  mu_h
"""

from __future__ import annotations

import dataclasses
import importlib.util
import pathlib
import types
import typing
from typing import Any


class ConfigError(ValueError):
    """A configuration key or value is invalid; the message names it."""


# model.remat: the rematerialisation policies of the vision, decoder and DiT blocks
# (mw_jax.vision.remat_block): "none" saves every activation; "full" recomputes the whole
# block in the backward; "dots" saves the outputs of matmuls without batch dimensions
# (jax.checkpoint_policies.dots_with_no_batch_dims_saveable); "dots_attn" also saves the
# attention outputs (and a fused kernel's softmax statistics), so the backward does not
# re-run the attention forward.
REMAT_POLICIES = ("none", "full", "dots", "dots_attn")
# model.vision.remat / model.decoder.remat / model.dit.remat: a tower's own policy, or
# "inherit" (the default) for model.remat. A tower-wise mix trades memory where it is cheap:
# e.g. remat=dots with model.decoder.remat=none keeps the decoder's activations (its 4.8k
# tokens at batch 16) and recomputes only the ViT's (16.4k tokens).
INHERIT_REMAT = "inherit"
REMAT_TOWERS = ("vision", "decoder", "dit")
MU_DTYPES = ("float32", "bfloat16")  # train.mu_dtype
CAST_PARAMS = ("none", "bf16_kernels", "bf16_kernels_and_grads", "bf16_kernels_kept")  # train.cast_params
STATE_LAYOUTS = ("stacked", "per_layer")  # train.state_layout


def check_train_options(train) -> None:
    """ConfigError naming the key and value for an unknown train.mu_dtype, train.cast_params or
    train.state_layout (validate() calls it; so do the optimizer and the grad function, which
    take a TrainConfig)."""
    if train.mu_dtype not in MU_DTYPES:
        raise ConfigError(f"train.mu_dtype must be 'float32' or 'bfloat16', got {train.mu_dtype!r}")
    if train.cast_params not in CAST_PARAMS:
        raise ConfigError("train.cast_params must be 'none', 'bf16_kernels', 'bf16_kernels_and_grads' or "
                          f"'bf16_kernels_kept', got {train.cast_params!r}")
    if train.state_layout not in STATE_LAYOUTS:
        raise ConfigError(f"train.state_layout must be 'stacked' or 'per_layer', got {train.state_layout!r}")
    if int(train.per_layer_min_size) < 0:
        raise ConfigError(f"train.per_layer_min_size must be >= 0, got {train.per_layer_min_size!r}")


# ----------------------------------------------------------------------------- model


NORM_BACKWARDS = ("autodiff", "saved_stats")  # VisionConfig.norm_backward (mw_jax.vision.LayerNorm)
QKV_PRODUCTS = ("fused", "separate")  # VisionConfig.qkv_product (mw_jax.attention.fused_projections)


@dataclasses.dataclass(frozen=True)
class VisionConfig:
    """InternViT encoder. Patches: (image_size / patch_size)^2, plus one CLS token."""

    image_size: int = 448
    patch_size: int = 14
    hidden_size: int = 1024
    num_layers: int = 24
    num_heads: int = 16
    mlp_dim: int = 4096
    layer_norm_eps: float = 1e-6
    qkv_bias: bool = True
    use_qk_norm: bool = False
    layer_scale_init: float = 0.1
    # jax.nn.dot_product_attention's implementation for the ViT's 1025-token self-attention:
    # None = JAX's choice (XLA today), "xla", or "cudnn" (fused flash attention on NVIDIA
    # GPUs; bf16/fp16 compute only), or "pallas" (JAX's Pallas/Triton flash attention,
    # mw_jax.attention.pallas_self_attention; one device per replica). Not a checkpoint
    # property: --init-from keeps it.
    attention_impl: str | None = None
    # this tower's remat policy: "inherit" (model.remat) or one of REMAT_POLICIES
    remat: str = "inherit"
    # the blocks' LayerNorm gradient: "autodiff" (jax's) or "saved_stats" (a custom VJP laid out
    # for XLA's GPU fusions, the same gradients to float32 rounding: mw_jax.vision.
    # layer_norm_saved_stats). Neither is a checkpoint property.
    norm_backward: str = "autodiff"
    # the attention's q/k/v: "fused" (one product, then split) or "separate" (three products,
    # the same params: mw_jax.attention.fused_projections)
    qkv_product: str = "fused"

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def tower_tokens(self) -> int:
        """Rows the blocks run on: CLS + grid^2, padded by one to even under cuDNN attention
        (mw_jax.vision.InternViT's ``pad_odd`` default)."""
        t = 1 + self.grid ** 2
        return t + (t % 2) * (self.attention_impl == "cudnn")


@dataclasses.dataclass(frozen=True)
class ProjectorConfig:
    """Pixel shuffle (downsample_ratio) then LayerNorm -> Linear -> GELU -> Linear."""

    downsample_ratio: float = 0.5
    layer_norm_eps: float = 1e-5


@dataclasses.dataclass(frozen=True)
class DecoderConfig:
    """Qwen2 causal decoder (GQA, RoPE in rotate_half layout, RMSNorm)."""

    vocab_size: int = 151674
    hidden_size: int = 1536
    intermediate_size: int = 8960
    num_layers: int = 28
    num_heads: int = 12
    num_kv_heads: int = 2
    head_dim: int = 128
    rope_theta: float = 1e6
    rms_norm_eps: float = 1e-6
    tie_word_embeddings: bool = False
    # The policy never reads logits; the head is kept for parity tests and export.
    with_lm_head: bool = True
    # None: the masked attention (causal & valid keys, one (B, 1, L, L) mask, JAX's default
    # kernel). "xla" or "cudnn": each row is packed (valid tokens first, in order) so that a
    # plain causal mask is the same mask, and jax.nn.dot_product_attention gets is_causal with
    # that implementation; "cudnn" is the fused flash kernel (bf16/fp16 compute only). The
    # outputs at valid positions are the same; not a checkpoint property.
    attention_impl: str | None = None
    # this tower's remat policy: "inherit" (model.remat) or one of REMAT_POLICIES
    remat: str = "inherit"


@dataclasses.dataclass(frozen=True)
class AIMGConfig:
    """Action-Induced Motion Grounder (paper eqs. query/attention/interaction)."""

    num_queries: int = 4  # horizon queries H_q (sweep 4/6/8); also N_a
    motion_dim: int = 512  # d_m
    mlp_ratio: int = 4  # "lightweight residual transformation" q + MLP(LN(q))


@dataclasses.dataclass(frozen=True)
class HRCConfig:
    """Horizon Residual Composer (paper eqs. delta/MHA/gate/residual)."""

    width: int = 768
    num_heads: int = 8


@dataclasses.dataclass(frozen=True)
class DiTConfig:
    """Action DiT: H noisy action tokens, adaLN-Zero on (tau, P)."""

    depth: int = 12
    width: int = 768
    num_heads: int = 12
    mlp_ratio: int = 4
    # How A' (and M when HRC is off) enter the DiT: "prefix" = in-context tokens
    # (default), "add" = added per horizon (needs num_queries == action_horizon),
    # "cross" = cross-attention in every block.
    condition: str = "prefix"
    # unroll factor of the blocks' nn.scan under model.scan_layers (same params; >= depth:
    # no loop left, so XLA can capture the ten sampling steps' blocks in CUDA graphs)
    scan_unroll: int = 1
    # this tower's remat policy: "inherit" (model.remat) or one of REMAT_POLICIES
    remat: str = "inherit"
    # the blocks' self-attention kernel: None = the XLA einsum-softmax-einsum
    # (mw_jax.attention.attend), "xla" or "cudnn" through jax.nn.dot_product_attention
    # (mw_jax.attention.self_attention; "cudnn" is the fused kernel, bf16/fp16 only: one launch
    # in place of three in each block of each sampling step). Cross-attention
    # (condition="cross") stays on attend. Same params either way.
    attention_impl: str | None = None


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    vision: VisionConfig = VisionConfig()
    projector: ProjectorConfig = ProjectorConfig()
    decoder: DecoderConfig = DecoderConfig()
    aimg: AIMGConfig = AIMGConfig()
    hrc: HRCConfig = HRCConfig()
    dit: DiTConfig = DiTConfig()

    action_dim: int = 4
    action_horizon: int = 4  # H, the chunk length
    proprio_dim: int = 4  # hand xyz + gripper opening (8 with the previous frame)
    proprio_width: int = 768  # width of the proprio embedding P

    # Ablation switches (Table 2): baseline = use_aimg False; "+AIMG w/o L_mot" =
    # use_aimg True, loss.motion_weight 0; "+AIMG" = use_hrc False; full = both.
    use_aimg: bool = True
    use_hrc: bool = True
    # V = decoder last hidden state at image positions ("decoder") or the projector
    # output before the decoder ("projector").
    visual_source: str = "decoder"

    # Token id of <IMG_CONTEXT>: image features replace these embeddings (151667 in
    # InternVL3; the offline tokenizer of from-scratch configs uses 4).
    image_token_id: int = 151667

    dtype: str = "bfloat16"  # compute dtype; parameters stay float32
    remat: str = "none"  # "none" | "full" | "dots" | "dots_attn": the blocks' remat policy (REMAT_POLICIES)
    # run each tower's blocks under nn.scan (one compiled block per tower; stacked params,
    # mw_jax.scan) instead of an unrolled loop
    scan_layers: bool = False
    # inference/latency knobs, no effect on the parameters: the unroll factor of the ViT's and
    # decoder's nn.scan (>= num_layers: no loop; nothing to unroll without scan_layers), and
    # the Euler sampling loop unrolled
    scan_unroll: int = 1
    euler_unroll: bool = False

    def tower_remat(self, tower: str) -> str:
        """The remat policy of ``tower`` ("vision" | "decoder" | "dit"): its own
        ``model.<tower>.remat`` unless that is "inherit", else ``model.remat``."""
        own = getattr(self, tower).remat
        return self.remat if own == INHERIT_REMAT else own

    @property
    def num_visual_tokens(self) -> int:
        g = int(self.vision.grid * self.projector.downsample_ratio)
        return g * g

    @property
    def visual_grid(self) -> int:
        return int(self.vision.grid * self.projector.downsample_ratio)


# ----------------------------------------------------------------------------- data / train


# The paper's six MetaWorld v3 tasks (mw_jax.envs maps them to env ids and experts).
PAPER_TASKS: tuple[str, ...] = (
    "pick-place",
    "disassemble",
    "stick-pull",
    "assembly",
    "shelf-place",
    "hand-insert",
)


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the dataset lives and how it is generated (see ``mw_jax.data``)."""

    path: str = "data/metaworld"
    tasks: tuple[str, ...] = PAPER_TASKS
    episodes_per_task: int = 25
    episode_length: int = 175
    image_size: int = 224
    camera: str = "corner4"
    mask_resolution: int = 64  # stored arm masks (ray grid), pooled to the token grid
    shadows: bool = False  # shadows/reflections cost most of the CPU render time
    tokenizer: str = "offline"  # "offline" or a local Hugging Face directory
    max_text_tokens: int = 32
    use_prev_proprio: bool = False
    workers: int = 2


@dataclasses.dataclass(frozen=True)
class LossConfig:
    motion_weight: float = 0.05  # lambda_motion
    mask_epsilon: float = 1e-3  # constant added to mask fractions before normalising
    num_train_timesteps: int = 100  # tau drawn from {1..100}/100


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = 20_000
    batch_size: int = 16  # global
    learning_rate: float = 1e-5
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    warmup_steps: int = 0
    schedule: str = "constant"  # "constant" | "cosine"
    seed: int = 0
    log_every: int = 50
    save_every: int = 1000
    keep_checkpoints: int = 3
    # mesh: product must equal the device count; -1 = "all remaining devices"
    mesh_data: int = 1
    mesh_fsdp: int = -1
    # dtype of AdamW's first moment: "float32" (default: the parameters' dtype; optax.adamw) or
    # "bfloat16" (half the bytes, the update read from the stored moment:
    # training.scale_by_adam_stored_mu; the second moment stays float32)
    mu_dtype: str = "float32"
    # "none" (default) or "bf16_kernels": the train step casts, once per step before the
    # forward, the float32 parameter leaves that the model itself casts to bfloat16 at their
    # single use (mw_jax.param_cast), instead of a cast per scan iteration and another in
    # the remat recompute. Same values; casts nothing unless model.dtype is bfloat16.
    # "bf16_kernels_and_grads": the same casts, and the gradients of those leaves taken with
    # respect to the bfloat16 copies, so they stay bfloat16 (the values the backward's bfloat16
    # products give) until AdamW converts them as it reads them: half the bytes for the
    # gradient stacks, the norm and the update's reads (training.make_grad_fn).
    # "bf16_kernels_kept": as bf16_kernels_and_grads, with the bfloat16 copies kept in the train
    # state (TrainState.compute_params) and written by the update that writes the float32
    # masters, so the forward reads them instead of casting: the same values, 2 bytes a cast
    # parameter more memory; checkpoints leave the copies out (training.make_train_step).
    cast_params: str = "none"
    # how the train step holds the scanned towers' stacked parameters and Adam moments on the
    # device: "stacked" (default: as the policy and every checkpoint do, one array per stack
    # with a leading layer axis) or "per_layer" (one array per layer for the leaves of at least
    # per_layer_min_size elements a layer, mw_jax.scan.split_stacks; the step stacks them for
    # the forward). Checkpoints are stacked either way. With the scans unrolled it leaves the
    # gradients no large stack to concatenate (training.make_train_step).
    state_layout: str = "stacked"
    per_layer_min_size: int = 65536


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    episodes: int = 25
    max_steps: int = 175
    execute_steps: int = 2  # actions executed from each predicted chunk before replanning
    num_denoise_steps: int = 10
    workers: int = 2


@dataclasses.dataclass(frozen=True)
class Config:
    name: str = "full"
    model: ModelConfig = ModelConfig()
    data: DataConfig = DataConfig()
    loss: LossConfig = LossConfig()
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()

    def __post_init__(self):
        validate(self)


# ----------------------------------------------------------------------------- validation

VARIANTS = {
    "baseline": {"model.use_aimg": False, "model.use_hrc": False},
    "aimg_no_lmotion": {"model.use_aimg": True, "model.use_hrc": False, "loss.motion_weight": 0.0},
    "aimg": {"model.use_aimg": True, "model.use_hrc": False},
    "aimg_hrc": {"model.use_aimg": True, "model.use_hrc": True},
}


def validate(cfg: Config) -> None:
    m = cfg.model
    if m.use_hrc and not m.use_aimg:
        raise ConfigError("model.use_hrc=True needs model.use_aimg=True (HRC composes AIMG's M)")
    if m.visual_source not in ("decoder", "projector"):
        raise ConfigError(f"model.visual_source must be 'decoder' or 'projector', got {m.visual_source!r}")
    for key, v in (("model.scan_unroll", m.scan_unroll), ("model.dit.scan_unroll", m.dit.scan_unroll)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ConfigError(f"{key} must be an integer >= 1, got {v!r}")
    if m.remat not in REMAT_POLICIES:
        raise ConfigError(f"model.remat must be one of {', '.join(map(repr, REMAT_POLICIES))}, got {m.remat!r}")
    for tower in REMAT_TOWERS:
        own = getattr(m, tower).remat
        if own != INHERIT_REMAT and own not in REMAT_POLICIES:
            raise ConfigError(f"model.{tower}.remat must be 'inherit' or one of "
                              f"{', '.join(map(repr, REMAT_POLICIES))}, got {own!r}")
    if m.dtype not in ("float32", "bfloat16", "float16"):
        raise ConfigError(f"model.dtype must be float32, bfloat16 or float16, got {m.dtype!r}")
    if m.dit.condition not in ("prefix", "add", "cross"):
        raise ConfigError(f"model.dit.condition must be prefix, add or cross, got {m.dit.condition!r}")
    if m.dit.condition == "add" and m.aimg.num_queries != m.action_horizon:
        raise ConfigError("model.dit.condition='add' needs model.aimg.num_queries == model.action_horizon")
    for tower, impls in (("vision", ("xla", "cudnn", "pallas")), ("decoder", ("xla", "cudnn")),
                         ("dit", ("xla", "cudnn"))):
        impl = getattr(m, tower).attention_impl
        if impl is not None and impl not in impls:
            names = ", ".join(repr(i) for i in impls[:-1]) + f" or {impls[-1]!r}"
            raise ConfigError(f"model.{tower}.attention_impl must be none, {names}, got {impl!r}")
        if impl == "cudnn" and m.dtype == "float32":
            raise ConfigError(f"model.{tower}.attention_impl='cudnn' needs model.dtype bfloat16 or float16 "
                              "(cuDNN's fused attention)")
    for key, value, choices in (("norm_backward", m.vision.norm_backward, NORM_BACKWARDS),
                                ("qkv_product", m.vision.qkv_product, QKV_PRODUCTS)):
        if value not in choices:
            raise ConfigError(f"model.vision.{key} must be {' or '.join(map(repr, choices))}, got {value!r}")
    if m.vision.image_size % m.vision.patch_size:
        raise ConfigError("model.vision.image_size must be a multiple of model.vision.patch_size")
    if (m.vision.grid * m.projector.downsample_ratio) % 1:
        raise ConfigError("model.vision grid * model.projector.downsample_ratio must be whole")
    if m.decoder.num_heads % m.decoder.num_kv_heads:
        raise ConfigError("model.decoder.num_heads must be a multiple of model.decoder.num_kv_heads")
    for name, width, heads in (
        ("model.vision", m.vision.hidden_size, m.vision.num_heads),
        ("model.hrc", m.hrc.width, m.hrc.num_heads),
        ("model.dit", m.dit.width, m.dit.num_heads),
    ):
        if width % heads:
            raise ConfigError(f"{name}: width {width} is not divisible by num_heads {heads}")
    if cfg.data.mask_resolution % m.visual_grid:
        raise ConfigError(
            f"data.mask_resolution={cfg.data.mask_resolution} must be a multiple of the visual "
            f"token grid {m.visual_grid}"
        )
    check_train_options(cfg.train)
    if cfg.train.state_layout == "per_layer" and not m.scan_layers:
        raise ConfigError("train.state_layout='per_layer' needs model.scan_layers=true: it splits the "
                          "scanned towers' stacks, and unscanned towers hold one array per layer already")
    if cfg.eval.execute_steps > m.action_horizon:
        raise ConfigError("eval.execute_steps must be <= model.action_horizon")


# ----------------------------------------------------------------------------- overrides


def _field_types(cls) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _parse_value(key: str, raw: Any, typ: Any) -> Any:
    """Parse ``raw`` (a string from the command line, or a Python value) as ``typ``."""
    origin = typing.get_origin(typ)
    if origin is tuple:
        (elem,) = {a for a in typing.get_args(typ) if a is not Ellipsis}
        if isinstance(raw, str):
            items = [s for s in raw.split(",") if s]
        elif isinstance(raw, (list, tuple)):
            items = list(raw)
        else:
            raise ConfigError(f"{key}: expected a comma-separated list, got {raw!r}")
        return tuple(_parse_value(key, x, elem) for x in items)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if raw is None or (isinstance(raw, str) and raw.lower() in ("none", "null")):
            return None
        return _parse_value(key, raw, args[0])
    if typ is bool:
        if isinstance(raw, bool):
            return raw
        if isinstance(raw, str) and raw.lower() in ("true", "1", "yes"):
            return True
        if isinstance(raw, str) and raw.lower() in ("false", "0", "no"):
            return False
        raise ConfigError(f"{key}: expected true/false, got {raw!r}")
    if typ is int:
        if isinstance(raw, bool) or (not isinstance(raw, (int, str))):
            raise ConfigError(f"{key}: expected an integer, got {raw!r}")
        try:
            return int(raw)
        except ValueError:
            raise ConfigError(f"{key}: expected an integer, got {raw!r}") from None
    if typ is float:
        if isinstance(raw, bool):
            raise ConfigError(f"{key}: expected a number, got {raw!r}")
        try:
            return float(raw)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: expected a number, got {raw!r}") from None
    if typ is str:
        if not isinstance(raw, str):
            raise ConfigError(f"{key}: expected a string, got {raw!r}")
        return raw
    raise ConfigError(f"{key}: cannot set a value of type {typ}")


def replace(cfg, **updates):
    """``dataclasses.replace`` on nested configs with dotted keys: replace(cfg, **{"model.dit.depth": 4})."""
    return apply_overrides(cfg, {k: v for k, v in updates.items()})


def apply_overrides(cfg: Config, overrides: dict[str, Any] | list[str]) -> Config:
    """Apply ``{"a.b.c": value}`` or ``["a.b.c=value", ...]``; unknown keys raise ConfigError."""
    if isinstance(overrides, (list, tuple)):
        parsed = {}
        for item in overrides:
            if "=" not in item:
                raise ConfigError(f"override {item!r} is not of the form key=value")
            k, v = item.split("=", 1)
            parsed[k.strip()] = v
        overrides = parsed
    for key, raw in overrides.items():
        cfg = _set(cfg, key, key.split("."), raw)
    validate(cfg)
    return cfg


def _set(node, full_key: str, path: list[str], raw: Any):
    if not dataclasses.is_dataclass(node):
        raise ConfigError(f"unknown config key {full_key!r}")
    types_ = _field_types(type(node))
    head = path[0]
    if head not in types_:
        known = ", ".join(sorted(types_))
        raise ConfigError(f"unknown config key {full_key!r}: {head!r} is not one of {known}")
    current = getattr(node, head)
    if len(path) == 1:
        if dataclasses.is_dataclass(current):
            raise ConfigError(f"config key {full_key!r} is a section, not a value")
        value = _parse_value(full_key, raw, types_[head])
    else:
        value = _set(current, full_key, path[1:], raw)
    # object.__setattr__-free rebuild; skip Config.__post_init__ until the end
    kwargs = {f.name: getattr(node, f.name) for f in dataclasses.fields(node)}
    kwargs[head] = value
    if isinstance(node, Config):
        obj = object.__new__(Config)
        for k, v in kwargs.items():
            object.__setattr__(obj, k, v)
        return obj
    return type(node)(**kwargs)


def to_dict(cfg) -> dict:
    """Nested plain dict (JSON-serialisable) of a config."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def from_dict(d: dict) -> Config:
    """Inverse of :func:`to_dict`; unknown keys raise ConfigError naming them."""
    return apply_overrides(Config(), _flatten(d))


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    flat = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            flat.update(_flatten(v, key + "."))
        else:
            flat[key] = v
    return flat


# ----------------------------------------------------------------------------- loading

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent


def load_config(spec: str, overrides: list[str] | dict | None = None) -> Config:
    """Load ``path/to/config.py[:variant]`` (or a bare name like ``tiny`` from configs/).

    ``variant`` is passed to the file's ``get_config``; the names in :data:`VARIANTS`
    are understood by every config file.
    """
    path_str, _, variant = spec.partition(":")
    path = pathlib.Path(path_str)
    if not path.suffix:
        path = REPO_ROOT / "configs" / f"{path_str}.py"
    if not path.exists():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    module_spec = importlib.util.spec_from_file_location(f"mw_jax_config_{path.stem}", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"config file {str(path)!r} defines no get_config()")
    cfg = module.get_config()
    if variant:
        if variant not in VARIANTS:
            raise ConfigError(f"unknown variant {variant!r} in {spec!r}; known: {', '.join(VARIANTS)}")
        cfg = apply_overrides(cfg, VARIANTS[variant])
    if overrides:
        cfg = apply_overrides(cfg, overrides)
    return cfg
