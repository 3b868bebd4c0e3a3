"""Checkpoints: orbax CheckpointManager with three items per step.

Layout (``<run_dir>/checkpoints/<step>/``)::

    params/        the float32 parameter tree: all that inference and export load
    train_state/   {"step", "opt_state", "rng", "data_position"}: what resuming adds
    assets/        JSON: {"config": to_dict(cfg), "norm_stats": ..., "dataset": manifest}

Saves are asynchronous (the device->host copy happens in ``save``; files are written in
the background and the step directory appears, atomically renamed, once complete), so
a process killed mid-save leaves the previous checkpoints intact and the partial one
invisible. The last ``keep`` checkpoints are kept.

Restores take target shardings: a checkpoint written on N devices restores on 1 or on
M devices (each array is read in the layout the target asks for).
"""

from __future__ import annotations

import logging
import pathlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

log = logging.getLogger(__name__)

ITEMS = ("params", "train_state", "assets")


def checkpoint_dir(run_dir: str | pathlib.Path) -> pathlib.Path:
    return pathlib.Path(run_dir).absolute() / "checkpoints"


# Orbax's default for a replicated jax.Array on a host with several devices is "replica
# parallel": every replica copies a slice of it to the host, each slice cut by a small compiled
# program of its own shape. For the many small arrays of a model (norm scales, biases, the
# step counter) that is one compile each on the first save and nothing gained: on the 8-device
# CPU mesh the tiny model's first save compiled 257 slice programs, 17 s of 19 on 2 cores.
# Arrays whose slice per replica would be under this size are copied whole by one replica;
# larger ones keep the split (orbax turns it off by itself only where JAX_PLATFORMS names a GPU).
REPLICA_PARALLEL_MIN_SLICE_BYTES = 1 << 20


def use_replica_parallel_for_large_arrays_only(min_slice_bytes: int = REPLICA_PARALLEL_MIN_SLICE_BYTES) -> None:
    """Register orbax's jax.Array handler with ``min_slice_bytes`` (idempotent). Orbax's
    handlers are process-global; the default one's array-metadata store is kept."""
    current = ocp.type_handlers.get_type_handler(jax.Array)
    if getattr(current, "_min_slice_bytes_for_replica_parallel", None) == min_slice_bytes:
        return
    handler = ocp.type_handlers.ArrayHandler(
        array_metadata_store=getattr(current, "_array_metadata_store", None),
        min_slice_bytes_for_replica_parallel=min_slice_bytes)
    absl_log = logging.getLogger("absl")  # orbax warns on every override; this one is meant
    quiet = lambda record: "Type handler registry" not in record.getMessage()  # noqa: E731
    absl_log.addFilter(quiet)
    try:
        ocp.type_handlers.register_type_handler(jax.Array, handler, override=True)
    finally:
        absl_log.removeFilter(quiet)


def _handlers() -> dict[str, Any]:
    use_replica_parallel_for_large_arrays_only()
    return {
        "params": ocp.StandardCheckpointHandler(),
        "train_state": ocp.StandardCheckpointHandler(),
        "assets": ocp.JsonCheckpointHandler(),
    }


def _manager(directory: pathlib.Path, *, keep: int | None = None, async_save: bool = True,
             create: bool = True) -> ocp.CheckpointManager:
    # Readers use create=False and never save (orbax's read_only=True logs warnings on
    # every open); without max_to_keep nothing is ever deleted.
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep,
        create=create,
        enable_async_checkpointing=async_save,
    )
    return ocp.CheckpointManager(directory, options=options, item_names=ITEMS, item_handlers=_handlers())


def _train_state_item(state, data_position: int) -> dict:
    return {"step": state.step, "opt_state": state.opt_state, "rng": state.rng,
            "data_position": np.asarray(data_position, np.int64)}


class Checkpointer:
    """Save every ``save_every`` steps (and the final step), keep the last ``keep``."""

    def __init__(self, run_dir: str | pathlib.Path, *, save_every: int, keep: int,
                 async_save: bool = True):
        self.directory = checkpoint_dir(run_dir)
        self.save_every = int(save_every)
        self.manager = _manager(self.directory, keep=keep, async_save=async_save)

    # -- saving
    def should_save(self, step: int, end: int | None = None) -> bool:
        return (self.save_every > 0 and step % self.save_every == 0) or step == end

    def save(self, step: int, state, *, data_position: int, assets: dict | None = None) -> None:
        """Start an asynchronous save of ``state`` as checkpoint ``step``."""
        if step in self.manager.all_steps():
            return
        args = ocp.args.Composite(
            params=ocp.args.StandardSave(state.params),
            train_state=ocp.args.StandardSave(_train_state_item(state, data_position)),
            assets=ocp.args.JsonSave(_jsonable(assets or {})),
        )
        self.manager.save(step, args=args, force=True)

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()

    # -- restoring
    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def restore(self, abstract_state, step: int | None = None):
        """-> (TrainState placed as ``abstract_state``'s shardings say, data_position).

        ``abstract_state``: a TrainState of ``jax.ShapeDtypeStruct(shape, dtype, sharding=...)``
        (``TrainStep.abstract_saved_state()``).
        """
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        ts_target = _train_state_item(abstract_state, 0)
        ts_target["data_position"] = np.zeros((), np.int64)
        restored = self.manager.restore(step, args=ocp.args.Composite(
            params=ocp.args.StandardRestore(abstract_state.params),
            train_state=ocp.args.StandardRestore(ts_target),
        ))
        ts = restored["train_state"]
        state = abstract_state.replace(step=ts["step"], params=restored["params"],
                                       opt_state=ts["opt_state"], rng=ts["rng"])
        return state, int(np.asarray(ts["data_position"]))

    def restore_assets(self, step: int | None = None) -> dict:
        return load_assets(self.directory.parent, step)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return np.asarray(x).tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def _read_only_manager(run_dir) -> ocp.CheckpointManager:
    directory = checkpoint_dir(run_dir)
    if not directory.exists():
        raise FileNotFoundError(f"no checkpoints directory {directory}")
    return _manager(directory, async_save=False, create=False)


def _resolve_step(mngr: ocp.CheckpointManager, run_dir, step: int | None) -> int:
    steps = list(mngr.all_steps())
    if not steps:
        raise FileNotFoundError(f"no complete checkpoint in {checkpoint_dir(run_dir)}")
    if step is None:
        return max(steps)
    if step not in steps:
        raise FileNotFoundError(f"no checkpoint for step {step} in {checkpoint_dir(run_dir)}; have {sorted(steps)}")
    return step


def _params_metadata(mngr: ocp.CheckpointManager, step: int):
    meta = mngr.item_metadata(step)["params"]
    return getattr(meta, "tree", meta)  # newer orbax wraps the tree


def load_param_metadata(run_dir: str | pathlib.Path, step: int | None = None):
    """The parameter tree of checkpoint ``step`` (default: the latest) as orbax's metadata:
    each leaf's ``shape`` and ``dtype``, read from the checkpoint's metadata, no array loaded."""
    mngr = _read_only_manager(run_dir)
    try:
        return _params_metadata(mngr, _resolve_step(mngr, run_dir, step))
    finally:
        mngr.close()


def load_params(run_dir: str | pathlib.Path, step: int | None = None, shardings: Any = None):
    """The parameter tree of checkpoint ``step`` (default: the latest) of ``run_dir``.

    ``shardings``: a pytree of shardings matching the parameters, or one sharding for all
    leaves; default: everything on the first local device. Works whatever the number of
    devices the checkpoint was written with.
    """
    mngr = _read_only_manager(run_dir)
    try:
        step = _resolve_step(mngr, run_dir, step)
        meta = _params_metadata(mngr, step)
        if shardings is None:
            shardings = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        if isinstance(shardings, jax.sharding.Sharding):
            target = jax.tree_util.tree_map(
                lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=shardings), meta)
        else:
            target = jax.tree_util.tree_map(
                lambda m, s: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=s), meta, shardings)
        restored = mngr.restore(step, args=ocp.args.Composite(params=ocp.args.StandardRestore(target)))
        return restored["params"]
    finally:
        mngr.close()


def load_assets(run_dir: str | pathlib.Path, step: int | None = None) -> dict:
    """The ``assets`` JSON of checkpoint ``step`` (default: the latest): config, norm stats, manifest."""
    mngr = _read_only_manager(run_dir)
    try:
        step = _resolve_step(mngr, run_dir, step)
        return mngr.restore(step, args=ocp.args.Composite(assets=ocp.args.JsonRestore()))["assets"]
    finally:
        mngr.close()


def saved_steps(run_dir: str | pathlib.Path) -> list[int]:
    """The complete checkpoint steps of ``run_dir``, ascending ([] if it has none)."""
    if not checkpoint_dir(run_dir).exists():
        return []
    mngr = _read_only_manager(run_dir)
    try:
        return sorted(mngr.all_steps())
    finally:
        mngr.close()


def latest_step(run_dir: str | pathlib.Path) -> int | None:
    """The latest complete checkpoint step of ``run_dir``, or None."""
    steps = saved_steps(run_dir)
    return steps[-1] if steps else None
