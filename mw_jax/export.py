"""Export a training checkpoint to a self-contained inference directory, and load a policy.

  export_checkpoint("runs/x", "exports/x", step=None, dtype="float32")   # or "bfloat16"
  policy = load_policy("exports/x")            # an export, or a run dir (latest step)
  actions, attention = policy.act({"image": imgs, "instruction": texts, "proprio": raw})
  actions, attention = policy.act_raw(imgs, texts, raw_proprio, rng=0)

CLI: ``python -m mw_jax.export --run runs/x --out exports/x [--step N] [--bf16] [--force]``.

Export layout (every file is required; ``metadata.json`` is written last and the whole
directory is renamed into place atomically, so a crashed export leaves no ``--out``)::

    params/              orbax StandardCheckpointer tree of the policy parameters only
                         (no optimizer state), float32 or bfloat16
    config.json          the full Config (mw_jax.config.to_dict); from_dict restores it
    norm_stats.json      {"proprio": {"mean": [P], "std": [P]}, "actions": {...} (optional),
                          "identity": bool, "raw": <the run's norm_stats as saved>}
    manifest.json        what the policy saw in training: {"camera", "image_size",
                          "shadows", "tasks", "use_prev_proprio", "rotate_180",
                          "dataset": <the dataset manifest as saved>}
    metadata.json        {"format", "source_run", "step", "dtype", "mw_jax_version",
                          "git_commit" (of the export), "train_git_commit" (of the run),
                          "jax_version", "created", "num_params",
                          "params": {"a/b/kernel": [[shape], "dtype"], ...}}
    tokenizer/           only when cfg.data.tokenizer is a local Hugging Face directory
                         (copied, so the export does not depend on the training machine)

:class:`LoadedPolicy` takes raw per-env inputs: uint8 images (B, S, S, 3) rendered like
the training data (camera and rotation from the manifest), instruction strings (tokenised
with the config's prompt builder) and raw proprio (``envs.proprio_from_obs``), which it
normalises with the exported mean/std. ``act`` is jitted and batched; ``pad_to`` pads the
batch to a fixed size so that a shrinking set of live envs does not recompile.

Errors are :class:`ExportError` (a ValueError) with one clear message each: a missing or
partial export names the missing file, a config that does not match the params lists the
mismatched keys and shapes, an unknown task lists the known and the trained tasks.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import logging
import os
import pathlib
import re
import shutil
import subprocess
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

EXPORT_FORMAT = "mw_jax-export-v1"
REQUIRED_FILES = ("config.json", "norm_stats.json", "manifest.json", "metadata.json", "params")
DTYPES = ("float32", "bfloat16")
STD_EPS = 1e-6


class ExportError(ValueError):
    """A bad export, run dir or input; the message says exactly what is wrong."""


# ----------------------------------------------------------------------------- helpers


def mw_jax_version() -> str:
    try:
        from importlib.metadata import version

        return version("mw_jax")
    except Exception:  # noqa: BLE001 - not installed: read pyproject.toml
        pyproject = pathlib.Path(__file__).resolve().parent.parent / "pyproject.toml"
        try:
            for line in pyproject.read_text().splitlines():
                if line.strip().startswith("version"):
                    return line.split("=", 1)[1].strip().strip('"')
        except OSError:
            pass
    return "unknown"


def git_commit() -> str | None:
    """HEAD of the repository this package lives in, or None outside a git checkout."""
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=pathlib.Path(__file__).resolve().parent,
                           capture_output=True, text=True, timeout=5)
        return r.stdout.strip() or None if r.returncode == 0 else None
    except Exception:  # noqa: BLE001
        return None


def _flatten(params) -> dict[str, Any]:
    from flax import traverse_util

    if hasattr(params, "unfreeze"):
        params = params.unfreeze()
    return traverse_util.flatten_dict(dict(params), sep="/")


def _unflatten(flat: dict[str, Any]) -> dict:
    from flax import traverse_util

    return traverse_util.unflatten_dict(flat, sep="/")


def _dtype_name(dtype) -> str:
    return np.dtype(dtype).name


def param_shapes(params) -> dict[str, tuple[tuple[int, ...], str]]:
    """{"a/b/kernel": (shape, dtype name)} of a parameter tree (arrays or ShapeDtypeStructs)."""
    return {k: (tuple(int(d) for d in v.shape), _dtype_name(v.dtype)) for k, v in _flatten(params).items()}


def expected_param_shapes(cfg) -> dict[str, tuple[tuple[int, ...], str]]:
    """Shapes ``MotionWeavePolicy(cfg).init`` produces (abstractly; nothing is allocated)."""
    import jax

    from mw_jax.policy import MotionWeavePolicy

    abstract = jax.eval_shape(MotionWeavePolicy(cfg).init, jax.random.PRNGKey(0))
    return param_shapes(abstract)


def check_params_match(cfg, shapes: dict[str, tuple], where: str = "params") -> None:
    """Raise ExportError listing every key missing, unexpected or of another shape."""
    expected = expected_param_shapes(cfg)
    missing = sorted(set(expected) - set(shapes))
    extra = sorted(set(shapes) - set(expected))
    wrong = sorted(k for k in set(expected) & set(shapes) if tuple(expected[k][0]) != tuple(shapes[k][0]))
    if not (missing or extra or wrong):
        return
    lines = [f"config {cfg.name!r} does not match the parameters in {where}:"]
    limit = 20
    for title, keys, fmt in (
        ("missing from the params (the config expects them)", missing, lambda k: f"{k} {list(expected[k][0])}"),
        ("unexpected in the params (the config has no such key)", extra, lambda k: f"{k} {list(shapes[k][0])}"),
        ("shape mismatch (config vs params)", wrong,
         lambda k: f"{k}: config {list(expected[k][0])} vs params {list(shapes[k][0])}"),
    ):
        if keys:
            lines.append(f"  {len(keys)} {title}:")
            lines.extend(f"    {fmt(k)}" for k in keys[:limit])
            if len(keys) > limit:
                lines.append(f"    ... and {len(keys) - limit} more")
    if any(re.search(r"(^|/)dit/(block_\d+|blocks)/adaln/", k) for k in extra):
        lines.append("  (per-block dit/.../adaln parameters come from mw_jax before commit 4a1d1fc (2026-12-16), when the "
                     "DiT's adaLN products moved into one dit/block_adaln; such a checkpoint has to be trained again)")
    raise ExportError("\n".join(lines))


def _stats_pair(d) -> tuple[np.ndarray, np.ndarray] | None:
    if isinstance(d, dict) and "mean" in d and "std" in d:
        return np.asarray(d["mean"], np.float32), np.asarray(d["std"], np.float32)
    return None


def parse_norm_stats(norm_stats: dict | None, proprio_dim: int) -> dict:
    """Normalise the run's norm stats to ``{"proprio": {mean, std}, "actions"?: {...}, "identity"}``.

    Accepted layouts: ``{"proprio": {"mean", "std"}}`` (also under "state"),
    ``{"proprio_mean", "proprio_std"}``, or a bare ``{"mean", "std"}``; optional action
    stats under "actions"/"action" or "action_mean"/"action_std". Stats with more dims than
    ``proprio_dim`` (mw_jax.datagen saves 8: current + previous frame) are cut to the first
    ``proprio_dim``. No stats at all (a run trained on fake data) -> identity, with a warning.
    """
    ns = norm_stats or {}
    prop = None
    for key in ("proprio", "state", "proprio_stats"):
        prop = prop or _stats_pair(ns.get(key))
    if prop is None and "proprio_mean" in ns and "proprio_std" in ns:
        prop = np.asarray(ns["proprio_mean"], np.float32), np.asarray(ns["proprio_std"], np.float32)
    if prop is None:
        prop = _stats_pair(ns)
    identity = prop is None
    if identity:
        log.warning("no proprio norm stats in the checkpoint: using mean 0, std 1")
        prop = np.zeros(proprio_dim, np.float32), np.ones(proprio_dim, np.float32)
    mean, std = (np.ravel(a) for a in prop)
    if mean.shape == std.shape and mean.shape[0] > proprio_dim:
        # datagen stores stats of the 8-dim proprio (current frame first, then the previous
        # frame's); a model without use_prev_proprio reads the first proprio_dim of them
        mean, std = mean[:proprio_dim], std[:proprio_dim]
    if mean.shape != (proprio_dim,) or std.shape != (proprio_dim,):
        raise ExportError(f"proprio norm stats have shapes mean {list(mean.shape)} / std {list(std.shape)}, "
                          f"but model.proprio_dim is {proprio_dim}")
    out: dict[str, Any] = {"proprio": {"mean": mean.tolist(), "std": std.tolist()}, "identity": identity}
    act = _stats_pair(ns.get("actions")) or _stats_pair(ns.get("action"))
    if act is None and "action_mean" in ns and "action_std" in ns:
        act = np.asarray(ns["action_mean"], np.float32), np.asarray(ns["action_std"], np.float32)
    if act is not None:
        out["actions"] = {"mean": np.ravel(act[0]).tolist(), "std": np.ravel(act[1]).tolist()}
    return out


def make_manifest(cfg, dataset: dict | None) -> dict:
    """Camera / resolution / tasks the policy was trained with: the dataset manifest's
    values where it has them (that is what the images were rendered with), else cfg.data."""
    from mw_jax.envs import is_corner_camera

    ds = dict(dataset or {})

    def pick(keys, default):
        for k in keys:
            if ds.get(k) is not None:
                return ds[k]
        return default

    camera = str(pick(("camera", "camera_name"), cfg.data.camera))
    image_size = pick(("image_size", "resolution", "img_size"), cfg.data.image_size)
    if isinstance(image_size, (list, tuple)):
        image_size = image_size[0]
    tasks = pick(("tasks", "task_names"), list(cfg.data.tasks))
    if isinstance(tasks, dict):
        tasks = list(tasks)
    manifest = {
        "camera": camera,
        "image_size": int(image_size),
        "shadows": bool(pick(("shadows",), cfg.data.shadows)),
        "tasks": [str(t) for t in tasks],
        "use_prev_proprio": bool(pick(("use_prev_proprio",), cfg.data.use_prev_proprio)),
        "rotate_180": is_corner_camera(camera),
        "dataset": ds,
    }
    for key, cval in (("camera", cfg.data.camera), ("image_size", cfg.data.image_size)):
        if manifest[key] != cval:
            log.warning("dataset manifest %s=%r differs from config data.%s=%r; using the manifest's",
                        key, manifest[key], key, cval)
    return manifest


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if hasattr(x, "__array__") and hasattr(x, "shape"):
        return np.asarray(x).tolist()
    if isinstance(x, pathlib.PurePath):
        return str(x)
    return x


def _write_json(path: pathlib.Path, obj) -> None:
    path.write_text(json.dumps(_jsonable(obj), indent=2) + "\n")


def _read_json(path: pathlib.Path) -> dict:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ExportError(f"{path} is not valid JSON ({e}); the export is corrupt or partial") from None


def _config_from_dict(d: dict, where: str):
    from mw_jax.config import ConfigError, from_dict

    try:
        return from_dict(d)
    except ConfigError as e:
        raise ExportError(f"config in {where} cannot be read by this mw_jax: {e}") from None


# ----------------------------------------------------------------------------- export


def _read_run(run_dir: pathlib.Path, step: int | None):
    """A training run's checkpoint ``step`` (latest if None) -> (step, assets, cfg, params), checked."""
    from mw_jax import checkpoint

    step = checkpoint.latest_step(run_dir) if step is None else int(step)
    if step is None:
        raise ExportError(f"run dir {run_dir} has no complete checkpoint in {checkpoint.checkpoint_dir(run_dir)}")
    try:
        assets = checkpoint.load_assets(run_dir, step)
    except FileNotFoundError as e:
        raise ExportError(str(e)) from None
    if "config" not in assets:
        raise ExportError(f"checkpoint {step} of {run_dir} has no config in its assets")
    cfg = _config_from_dict(assets["config"], f"{run_dir} step {step}")
    # checked on the metadata, so a mismatched checkpoint is refused before its arrays are read
    check_params_match(cfg, param_shapes(checkpoint.load_param_metadata(run_dir, step)), f"{run_dir} step {step}")
    return step, assets, cfg, checkpoint.load_params(run_dir, step)


def export_checkpoint(run_dir: str | os.PathLike, out_dir: str | os.PathLike, step: int | None = None,
                      dtype: str = "float32", force: bool = False) -> pathlib.Path:
    """Write a self-contained export of checkpoint ``step`` (default: latest) of ``run_dir``.

    ``dtype``: "float32" (as trained) or "bfloat16" (floating params cast, half the size).
    Returns the export directory. Raises ExportError if ``out_dir`` exists (unless
    ``force``), the run has no checkpoint, or its config does not match its params.
    """
    import jax
    import jax.numpy as jnp
    import orbax.checkpoint as ocp

    from mw_jax import checkpoint

    if dtype not in DTYPES:
        raise ExportError(f"dtype must be one of {', '.join(DTYPES)}, got {dtype!r}")
    run_dir = pathlib.Path(run_dir).absolute()
    out_dir = pathlib.Path(out_dir).absolute()
    if out_dir.exists() and not force:
        raise ExportError(f"{out_dir} already exists (pass force=True / --force to replace it)")
    if not checkpoint.checkpoint_dir(run_dir).exists():
        raise ExportError(f"{run_dir} is not a run dir: it has no checkpoints/ directory")
    step, assets, cfg, params = _read_run(run_dir, step)
    if dtype == "bfloat16":
        params = jax.tree_util.tree_map(
            lambda x: x.astype(jnp.bfloat16) if jnp.issubdtype(x.dtype, jnp.floating) else x, params)
    norm = parse_norm_stats(assets.get("norm_stats"), cfg.model.proprio_dim)
    norm["raw"] = assets.get("norm_stats")
    manifest = make_manifest(cfg, assets.get("dataset"))

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / f".{out_dir.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        ckptr = ocp.StandardCheckpointer()
        ckptr.save(tmp / "params", params)
        ckptr.wait_until_finished()
        ckptr.close()
        from mw_jax.config import to_dict

        cfg_dict = to_dict(cfg)
        tok = cfg.data.tokenizer
        if tok != "offline":
            if not pathlib.Path(tok).is_dir():
                raise ExportError(f"data.tokenizer {tok!r} is not a directory here; the export copies the "
                                  "tokenizer to be self-contained (run from the training checkout)")
            shutil.copytree(tok, tmp / "tokenizer")
            manifest["tokenizer"] = "tokenizer"
        _write_json(tmp / "config.json", cfg_dict)
        _write_json(tmp / "norm_stats.json", norm)
        _write_json(tmp / "manifest.json", manifest)
        shapes = param_shapes(params)
        _write_json(tmp / "metadata.json", {
            "format": EXPORT_FORMAT,
            "source_run": str(run_dir),
            "step": int(step),
            "dtype": dtype,
            "config_name": cfg.name,
            "mw_jax_version": mw_jax_version(),
            "git_commit": git_commit(),
            "train_git_commit": assets.get("git_commit"),
            "jax_version": jax.__version__,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "num_params": int(sum(int(np.prod(s)) for s, _ in shapes.values())),
            "params": {k: [list(s), d] for k, (s, d) in shapes.items()},
        })
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("exported %s step %d (%s) to %s", run_dir, step, dtype, out_dir)
    return out_dir


# ----------------------------------------------------------------------------- loading


def is_export_dir(path: str | os.PathLike) -> bool:
    p = pathlib.Path(path)
    return (p / "metadata.json").exists() or (p / "params").exists() or (p / "config.json").exists()


def check_export_dir(path: str | os.PathLike) -> None:
    """Raise ExportError naming the first missing file of an export (or run dir)."""
    p = pathlib.Path(path)
    if not p.exists():
        raise ExportError(f"checkpoint {p} does not exist")
    if not p.is_dir():
        raise ExportError(f"checkpoint {p} is not a directory")
    missing = [f for f in REQUIRED_FILES if not (p / f).exists()]
    if missing:
        raise ExportError(f"incomplete export {p}: missing {', '.join(missing)} "
                          f"(an export has {', '.join(REQUIRED_FILES)}; re-run mw_jax.export)")
    params = p / "params"
    if not params.is_dir() or not any(params.iterdir()):
        raise ExportError(f"incomplete export {p}: params/ is empty")
    meta = _read_json(p / "metadata.json")
    if meta.get("format") != EXPORT_FORMAT:
        raise ExportError(f"{p / 'metadata.json'}: format {meta.get('format')!r} is not {EXPORT_FORMAT!r}")
    if "params" not in meta:
        raise ExportError(f"{p / 'metadata.json'} has no parameter listing; the export is partial")


def _restore_export_params(path: pathlib.Path, shapes: dict[str, tuple]):
    import jax
    import orbax.checkpoint as ocp

    sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = _unflatten({k: jax.ShapeDtypeStruct(tuple(s), np.dtype(d) if d != "bfloat16" else jax.numpy.bfloat16,
                                                 sharding=sharding) for k, (s, d) in shapes.items()})
    ckptr = ocp.StandardCheckpointer()
    try:
        params = ckptr.restore(path / "params", target)
    except Exception as e:  # noqa: BLE001 - orbax raises many kinds
        raise ExportError(f"cannot read {path / 'params'} ({type(e).__name__}: {e}); "
                          "the export is corrupt or partial") from None
    finally:
        ckptr.close()
    return params


def load_policy(path: str | os.PathLike, step: int | None = None, *, num_denoise_steps: int | None = None,
                param_dtype: str | None = None, config_overrides: dict | list | None = None) -> "LoadedPolicy":
    """A :class:`LoadedPolicy` from an export directory or a training run dir.

    ``step`` only applies to run dirs (default: the latest complete checkpoint).
    ``param_dtype``: cast floating params after loading ("float32" / "bfloat16"; default:
    as stored). ``config_overrides`` (e.g. {"model.dtype": "float32"}) must not change shapes.
    """
    import jax
    import jax.numpy as jnp

    from mw_jax import checkpoint
    from mw_jax.config import apply_overrides

    p = pathlib.Path(path).absolute()
    if not p.exists():
        raise ExportError(f"checkpoint {p} does not exist")
    if checkpoint.checkpoint_dir(p).exists() and not (p / "metadata.json").exists():
        kind = "run"
        step_, assets, cfg, params = _read_run(p, step)
        norm = parse_norm_stats(assets.get("norm_stats"), cfg.model.proprio_dim)
        manifest = make_manifest(cfg, assets.get("dataset"))
        metadata = {"format": "run", "source_run": str(p), "step": int(step_), "dtype": "float32",
                    "config_name": cfg.name, "mw_jax_version": mw_jax_version(),
                    "git_commit": assets.get("git_commit")}
        tokenizer = None
    else:
        if (p / "config.json").exists() and not (p / "metadata.json").exists() and not (p / "params").exists():
            raise ExportError(f"{p} has a config.json but neither checkpoints/ (a run dir: has training "
                              f"saved a checkpoint yet?) nor params/ and metadata.json (an export)")
        if not is_export_dir(p):
            raise ExportError(f"{p} is neither an export (no {', '.join(REQUIRED_FILES)}) "
                              f"nor a run dir (no checkpoints/)")
        kind = "export"
        check_export_dir(p)
        metadata = _read_json(p / "metadata.json")
        cfg = _config_from_dict(_read_json(p / "config.json"), str(p / "config.json"))
        shapes = {k: (tuple(v[0]), v[1]) for k, v in metadata["params"].items()}
        check_params_match(cfg, shapes, str(p / "params"))
        norm_raw = _read_json(p / "norm_stats.json")
        norm = parse_norm_stats(norm_raw, cfg.model.proprio_dim)
        manifest = _read_json(p / "manifest.json")
        for key in ("camera", "image_size", "tasks"):
            if key not in manifest:
                raise ExportError(f"{p / 'manifest.json'} has no {key!r}")
        params = _restore_export_params(p, shapes)
        tokenizer = None
        if manifest.get("tokenizer"):
            tokenizer = str(p / manifest["tokenizer"])
            if not pathlib.Path(tokenizer).is_dir():
                raise ExportError(f"incomplete export {p}: missing {manifest['tokenizer']}/ (the tokenizer)")
    if config_overrides:
        cfg = apply_overrides(cfg, config_overrides)
        check_params_match(cfg, param_shapes(params), f"{p} with overrides {config_overrides}")
    if param_dtype is not None:
        if param_dtype not in DTYPES:
            raise ExportError(f"param_dtype must be one of {', '.join(DTYPES)}, got {param_dtype!r}")
        dt = jnp.dtype(param_dtype)
        params = jax.tree_util.tree_map(lambda x: x.astype(dt) if jnp.issubdtype(x.dtype, jnp.floating) else x,
                                        params)
    return LoadedPolicy(cfg, params, norm, manifest, metadata, source=p, kind=kind, tokenizer=tokenizer,
                        num_denoise_steps=num_denoise_steps)


@functools.lru_cache(maxsize=8)
def _jitted_infer(cfg, num_steps: int):
    """One jitted ``infer`` per (config, denoise steps): policies of one config share compiles."""
    import jax

    from mw_jax.policy import MotionWeavePolicy

    policy = MotionWeavePolicy(cfg)
    return jax.jit(lambda params, obs, rng: policy.infer(params, obs, rng, num_steps))


class LoadedPolicy:
    """A MotionWeave policy ready to act on raw per-env inputs (see the module docstring).

    Attributes: ``cfg``, ``params``, ``manifest`` (camera, image_size, shadows, tasks,
    use_prev_proprio, rotate_180), ``metadata``, ``source`` (path), ``kind`` ("export" |
    "run"), ``proprio_mean``/``proprio_std`` (float32 (P,)), ``num_denoise_steps``,
    ``has_attention`` (False for the baseline variant), ``name``.
    """

    def __init__(self, cfg, params, norm_stats: dict, manifest: dict, metadata: dict, *,
                 source: pathlib.Path | None = None, kind: str = "export", tokenizer: str | None = None,
                 num_denoise_steps: int | None = None, seed: int = 0):
        import jax

        from mw_jax.policy import MotionWeavePolicy
        from mw_jax.prompt import make_prompt_builder

        self.cfg = cfg
        self.manifest = manifest
        self.metadata = metadata
        self.source = source
        self.kind = kind
        self.policy = MotionWeavePolicy(cfg)
        self.params = jax.device_put(params, jax.local_devices()[0])
        self.proprio_mean = np.asarray(norm_stats["proprio"]["mean"], np.float32)
        self.proprio_std = np.maximum(np.asarray(norm_stats["proprio"]["std"], np.float32), STD_EPS)
        act = norm_stats.get("actions")
        self.action_mean = None if act is None else np.asarray(act["mean"], np.float32)
        self.action_std = None if act is None else np.asarray(act["std"], np.float32)
        self.num_denoise_steps = int(num_denoise_steps or cfg.eval.num_denoise_steps)
        try:
            self.prompt = make_prompt_builder(cfg, tokenizer)
        except (ValueError, OSError) as e:
            raise ExportError(f"cannot build the prompt tokenizer of {source or cfg.name} "
                              f"(data.tokenizer={tokenizer or cfg.data.tokenizer!r}): {e}") from None
        self._prompt_cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._rng = jax.random.PRNGKey(seed)
        self._infer = _jitted_infer(cfg, self.num_denoise_steps)

    # -- properties
    @property
    def image_size(self) -> int:
        return int(self.manifest["image_size"])

    @property
    def camera(self) -> str:
        return str(self.manifest["camera"])

    @property
    def tasks(self) -> list[str]:
        return list(self.manifest["tasks"])

    @property
    def use_prev_proprio(self) -> bool:
        return bool(self.manifest.get("use_prev_proprio", self.cfg.data.use_prev_proprio))

    @property
    def has_attention(self) -> bool:
        return bool(self.cfg.model.use_aimg)

    @property
    def name(self) -> str:
        if self.source is None:
            return self.cfg.name
        return self.source.name

    # -- inputs
    def check_task(self, task: str, allow_untrained: bool = False) -> None:
        """Raise ExportError for a task that is not a MetaWorld task of the paper or (unless
        ``allow_untrained``) one the policy was not trained on."""
        from mw_jax.envs import TASKS

        if task not in TASKS:
            raise ExportError(f"unknown task {task!r}; known tasks: {', '.join(TASKS)} "
                              f"(this policy was trained on {', '.join(self.tasks)})")
        if not allow_untrained and task not in self.tasks:
            raise ExportError(f"task {task!r} is not one this policy was trained on "
                              f"({', '.join(self.tasks)}); pass allow_untrained to evaluate it anyway")

    def instruction_for(self, task: str) -> str:
        from mw_jax.envs import instruction

        self.check_task(task, allow_untrained=True)
        return instruction(task)

    def encode_instructions(self, instructions: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        ids, masks = [], []
        for s in instructions:
            if not isinstance(s, str):
                raise ExportError(f"instructions must be strings, got {type(s).__name__}")
            if s not in self._prompt_cache:
                self._prompt_cache[s] = self.prompt.encode(s)
            i, m = self._prompt_cache[s]
            ids.append(i)
            masks.append(m)
        return np.stack(ids), np.stack(masks)

    def normalize_proprio(self, proprio) -> np.ndarray:
        return ((np.asarray(proprio, np.float32) - self.proprio_mean) / self.proprio_std).astype(np.float32)

    def prepare(self, images, instructions, proprios) -> dict[str, np.ndarray]:
        """Raw batched inputs -> the policy's obs dict (validated)."""
        images = np.asarray(images)
        if images.ndim == 3:
            raise ExportError(f"images must be batched (B, {self.image_size}, {self.image_size}, 3); "
                              f"got one image of shape {images.shape}")
        S = self.image_size
        if images.ndim != 4 or images.shape[1:] != (S, S, 3):
            raise ExportError(f"images must have shape (B, {S}, {S}, 3) (camera {self.camera}, as in "
                              f"training); got {images.shape}")
        if images.dtype != np.uint8:
            raise ExportError(f"images must be uint8 RGB, got {images.dtype}")
        B = images.shape[0]
        if isinstance(instructions, str):
            instructions = [instructions] * B
        instructions = list(instructions)
        if len(instructions) != B:
            raise ExportError(f"got {len(instructions)} instructions for {B} images")
        proprios = np.asarray(proprios, np.float32)
        P = self.cfg.model.proprio_dim
        if proprios.shape != (B, P):
            raise ExportError(f"proprio must have shape (B, {P}) = ({B}, {P}) (raw, "
                              f"envs.proprio_from_obs(obs, prev={self.use_prev_proprio})); got {proprios.shape}")
        tokens, mask = self.encode_instructions(instructions)
        return {"image": images, "tokens": tokens, "token_mask": mask, "proprio": self.normalize_proprio(proprios)}

    def _next_rng(self, rng):
        import jax

        if rng is None:
            self._rng, rng = jax.random.split(self._rng)
            return rng
        if isinstance(rng, (int, np.integer)):
            return jax.random.PRNGKey(int(rng))
        return rng

    # -- acting
    def act_obs(self, obs: dict[str, np.ndarray], rng=None, pad_to: int | None = None):
        """Policy-format obs (tokens, normalised proprio) -> (actions (B,H,A), attention or None)."""
        B = obs["image"].shape[0]
        if pad_to is not None and pad_to > B:
            obs = {k: np.concatenate([v, np.repeat(v[-1:], pad_to - B, axis=0)]) for k, v in obs.items()}
        out = self._infer(self.params, obs, self._next_rng(rng))
        actions = np.asarray(out["actions"], np.float32)[:B]
        if self.action_mean is not None:
            actions = actions * self.action_std + self.action_mean
        att = out["attention"]
        att = None if att is None else np.asarray(att, np.float32)[:B]
        return actions, att

    def act_raw(self, images, instructions, proprios, rng=None, pad_to: int | None = None):
        """images uint8 (B,S,S,3), instructions str or B strs, raw proprio (B,P) ->
        (actions float32 (B,H,A), attention float32 (B,H_q,N_v) or None).

        ``rng``: a jax key or an int seed (default: the policy's own key stream).
        ``pad_to``: pad the batch to this size (fixed shapes, no recompiles).
        """
        return self.act_obs(self.prepare(images, instructions, proprios), rng, pad_to)

    def act(self, observations: dict, rng=None, pad_to: int | None = None):
        """``observations`` = {"image", "proprio", and "instruction" (str or B strs) or "task"
        (str or B task names)} of numpy batches -> (actions, attention or None)."""
        missing = [k for k in ("image", "proprio") if k not in observations]
        if missing:
            raise ExportError(f"observations miss {', '.join(missing)} (need image, proprio and "
                              "instruction or task)")
        if "instruction" in observations:
            instructions = observations["instruction"]
        elif "task" in observations:
            tasks = observations["task"]
            B = np.asarray(observations["image"]).shape[0]
            tasks = [tasks] * B if isinstance(tasks, str) else list(tasks)
            instructions = [self.instruction_for(t) for t in tasks]
        else:
            raise ExportError("observations need an 'instruction' (or a 'task') entry")
        return self.act_raw(observations["image"], instructions, observations["proprio"], rng, pad_to)


# ----------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mw_jax.export", description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="training run dir (with checkpoints/)")
    ap.add_argument("--out", required=True, help="export directory to create")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    ap.add_argument("--bf16", action="store_true", help="store parameters as bfloat16")
    ap.add_argument("--force", action="store_true", help="replace --out if it exists")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    log.setLevel(logging.INFO)
    try:
        out = export_checkpoint(args.run, args.out, step=args.step,
                                dtype="bfloat16" if args.bf16 else "float32", force=args.force)
    except ExportError as e:
        print(f"mw_jax.export: error: {e}", file=sys.stderr)
        return 2
    meta = _read_json(out / "metadata.json")
    print(f"exported {meta['source_run']} step {meta['step']} ({meta['dtype']}, {meta['num_params']:,} params) "
          f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
