"""Device mesh, parameter/optimizer-state placement and batch/activation sharding.

The mesh has two axes, ``("data", "fsdp")``. Both split the batch (pure data
parallelism over their product); parameters and optimizer state are additionally
split over ``"fsdp"`` (ZeRO-3 style: XLA all-gathers a weight where it is used and
reduce-scatters its gradient). ``mesh_data x mesh_fsdp`` must equal the device count;
``-1`` in one of them means "all remaining devices".

Placement follows an ordered list of ``(regex, tactic)`` rules, first match wins
(big_vision style). A leaf's name is its pytree path joined by ``/``
(``params/vlm/decoder/layers_3/mlp/up/kernel``, or for Adam's moments
``opt_state/1/0/mu/vlm/...``); rules are matched with :func:`re.search`, so a rule
written for a parameter name also places that parameter's optimizer moments.
Tactics:

* :func:`replicate` - a full copy on every device.
* :func:`fsdp` - arrays of at least ``min_size`` elements are split along their largest
  dimension divisible by the ``fsdp`` axis size (ties: the later dimension); smaller
  arrays, scalars and arrays with no divisible dimension are replicated. In a scanned
  layer stack (``.../layers/...``, ``.../blocks/...``: :mod:`mw_jax.scan`) the leading
  layer axis is never split and ``min_size`` counts one layer.

Activations are constrained by logical axis names (:data:`LOGICAL_AXES`):
``constrain(x, ("batch", None, None))``. It is a no-op outside :func:`activation_mesh`,
so model code may call it unconditionally.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import re
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

log = logging.getLogger(__name__)

MESH_AXES = ("data", "fsdp")
BATCH_AXES = ("data", "fsdp")  # the batch dimension is split over both mesh axes

# logical activation axis -> mesh axes (None = not split)
LOGICAL_AXES: dict[str, Any] = {
    "batch": BATCH_AXES,
    "seq": None,
    "embed": None,
    "heads": None,
    "kv": None,
    "mlp": None,
    "vocab": None,
}

# A leaf of a scanned layer stack (mw_jax.scan): its first axis is the layer axis, which
# is never split (each scan iteration reads one layer); the tactics place the rest.
STACKED_NAME = re.compile(r"(^|/)(layers|blocks)/")

# Arrays smaller than this (elements) stay replicated: gathering them costs more in
# latency than their memory is worth. 2**18 float32 = 1 MiB.
DEFAULT_MIN_SHARD_SIZE = 2**18


class ShardingError(ValueError):
    """A mesh or sharding request cannot be satisfied; the message says why."""


# ----------------------------------------------------------------------------- multi-host

_DISTRIBUTED_ENV = (
    # explicit coordinator (jax.distributed's own variables)
    ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"),
    # SLURM, Open MPI / mpirun and Kubernetes-style launchers jax auto-detects
    ("SLURM_JOB_ID", "SLURM_NTASKS"),
    ("OMPI_COMM_WORLD_SIZE",),
    ("TPU_WORKER_HOSTNAMES",),
)


def maybe_initialize_distributed() -> bool:
    """Call ``jax.distributed.initialize()`` when a multi-host launcher's variables are set.

    Must run before anything touches a jax backend. Returns True when it initialised.
    Single-process runs (no such variables, or a process count of 1) are left alone.
    """
    env = os.environ
    if env.get("JAX_COORDINATOR_ADDRESS") and env.get("JAX_NUM_PROCESSES"):
        if int(env["JAX_NUM_PROCESSES"]) <= 1:
            return False
        jax.distributed.initialize(
            coordinator_address=env["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(env["JAX_NUM_PROCESSES"]),
            process_id=int(env.get("JAX_PROCESS_ID", "0")),
        )
        return True
    if "SLURM_JOB_ID" in env and int(env.get("SLURM_NTASKS", "1")) > 1:
        jax.distributed.initialize()
        return True
    if int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1:
        jax.distributed.initialize()
        return True
    if len([h for h in env.get("TPU_WORKER_HOSTNAMES", "").split(",") if h]) > 1:
        jax.distributed.initialize()
        return True
    return False


def host_data_shard() -> tuple[int, int]:
    """(shard_index, shard_count) of the data this process loads: one shard per host.

    With the batch split over all mesh devices in process order (see
    :func:`make_mesh`), host ``i`` owns rows ``[i * B/n, (i+1) * B/n)`` of the global batch.
    """
    return jax.process_index(), jax.process_count()


# ----------------------------------------------------------------------------- mesh


def mesh_shape(mesh_data: int, mesh_fsdp: int, num_devices: int) -> tuple[int, int]:
    """Resolve ``-1`` and check that ``mesh_data * mesh_fsdp == num_devices``."""
    if mesh_data == -1 and mesh_fsdp == -1:
        raise ShardingError("train.mesh_data and train.mesh_fsdp cannot both be -1")
    for name, v in (("train.mesh_data", mesh_data), ("train.mesh_fsdp", mesh_fsdp)):
        if v == 0 or v < -1:
            raise ShardingError(f"{name} must be a positive integer or -1, got {v}")
    if mesh_data == -1:
        if num_devices % mesh_fsdp:
            raise ShardingError(
                f"train.mesh_fsdp={mesh_fsdp} does not divide the {num_devices} devices present"
            )
        mesh_data = num_devices // mesh_fsdp
    if mesh_fsdp == -1:
        if num_devices % mesh_data:
            raise ShardingError(
                f"train.mesh_data={mesh_data} does not divide the {num_devices} devices present"
            )
        mesh_fsdp = num_devices // mesh_data
    if mesh_data * mesh_fsdp != num_devices:
        raise ShardingError(
            f"mesh train.mesh_data x train.mesh_fsdp = {mesh_data} x {mesh_fsdp} = "
            f"{mesh_data * mesh_fsdp} does not match the {num_devices} devices present "
            "(use -1 for one of them to take the remaining devices)"
        )
    return mesh_data, mesh_fsdp


def make_mesh(mesh_data: int = 1, mesh_fsdp: int = -1, devices: Sequence[Any] | None = None) -> Mesh:
    """A ``("data", "fsdp")`` mesh over ``devices`` (default: all devices of all hosts).

    Devices are ordered by (process, id) so that each host's devices form a contiguous
    block of the flattened mesh: the batch rows a host owns are then contiguous.
    """
    devices = list(jax.devices() if devices is None else devices)
    devices.sort(key=lambda d: (d.process_index, d.id))
    shape = mesh_shape(mesh_data, mesh_fsdp, len(devices))
    return Mesh(np.asarray(devices, dtype=object).reshape(shape), MESH_AXES)


def mesh_from_config(train_cfg, devices: Sequence[Any] | None = None) -> Mesh:
    """:func:`make_mesh` from ``cfg.train`` (``mesh_data``, ``mesh_fsdp``)."""
    return make_mesh(train_cfg.mesh_data, train_cfg.mesh_fsdp, devices)


# ----------------------------------------------------------------------------- tactics

Tactic = Callable[[str, tuple[int, ...], Mesh], P]
Rules = Sequence[tuple[str, Tactic]]


def replicate() -> Tactic:
    """A full copy on every device."""

    def tactic(name: str, shape: tuple[int, ...], mesh: Mesh) -> P:
        del name, shape, mesh
        return P()

    tactic.__name__ = "replicate"
    return tactic


def fsdp(axis: str = "fsdp", min_size: int = DEFAULT_MIN_SHARD_SIZE) -> Tactic:
    """Split the largest dimension divisible by ``mesh.shape[axis]``; replicate small arrays."""

    def tactic(name: str, shape: tuple[int, ...], mesh: Mesh) -> P:
        n = mesh.shape[axis]
        lead = 1 if STACKED_NAME.search(name) else 0  # the layer axis stays whole
        if n == 1 or int(np.prod(shape[lead:], dtype=np.int64)) < min_size:
            return P()
        # largest first; among equal sizes the later dimension (stable sort, reversed)
        for i in np.argsort(shape, kind="stable")[::-1]:
            if i >= lead and shape[i] % n == 0:
                spec = [None] * len(shape)
                spec[i] = axis
                return P(*spec)
        log.info("fsdp: no dimension of %s %s is divisible by %d; replicating", name, shape, n)
        return P()

    tactic.__name__ = f"fsdp({axis!r}, min_size={min_size})"
    return tactic


def fsdp_rules(min_size: int = DEFAULT_MIN_SHARD_SIZE) -> tuple[tuple[str, Tactic], ...]:
    """The default rules: norms' scales and biases replicated, everything else FSDP.

    ``min_size`` (elements) is the size below which arrays stay replicated.
    """
    return (
        (r"(^|/)(scale|bias)$", replicate()),
        (r".*", fsdp("fsdp", min_size=min_size)),
    )


DEFAULT_RULES = fsdp_rules()


# ----------------------------------------------------------------------------- trees


def _key_name(k) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def path_name(path: Iterable[Any]) -> str:
    """``(DictKey('vlm'), GetAttrKey('params'), SequenceKey(0))`` -> ``'vlm/params/0'``."""
    return "/".join(_key_name(k) for k in path)


def tree_names(tree) -> Any:
    """The same pytree with each leaf replaced by its ``/``-joined path name."""
    return jax.tree_util.tree_map_with_path(lambda p, _: path_name(p), tree)


def _shape_of(x) -> tuple[int, ...]:
    return tuple(getattr(x, "shape", np.shape(x)))


def partition_specs(tree, mesh: Mesh, rules: Rules = DEFAULT_RULES, *, prefix: str = "") -> Any:
    """PartitionSpec for every leaf of ``tree`` (arrays or ShapeDtypeStructs), by rules.

    A leaf that no rule matches is an error (end the rules with ``(".*", ...)``).
    """
    compiled = [(re.compile(pattern), tactic) for pattern, tactic in rules]

    def one(path, leaf):
        name = prefix + path_name(path)
        shape = _shape_of(leaf)
        for pattern, tactic in compiled:
            if pattern.search(name):
                spec = tactic(name, shape, mesh)
                _check_spec(name, shape, spec, mesh)
                return spec
        raise ShardingError(f"no sharding rule matches {name!r} (shape {shape})")

    return jax.tree_util.tree_map_with_path(one, tree)


def _check_spec(name: str, shape: tuple[int, ...], spec: P, mesh: Mesh) -> None:
    if len(spec) > len(shape):
        raise ShardingError(f"{name}: spec {spec} has more entries than shape {shape}")
    for dim, axes in zip(shape, spec):
        if axes is None:
            continue
        axes = (axes,) if isinstance(axes, str) else axes
        n = int(np.prod([mesh.shape[a] for a in axes]))
        if dim % n:
            raise ShardingError(f"{name}: dimension {dim} of {shape} is not divisible by {axes} = {n}")


def tree_shardings(tree, mesh: Mesh, rules: Rules = DEFAULT_RULES, *, prefix: str = "") -> Any:
    """NamedSharding for every leaf of ``tree`` (params, optimizer state, a TrainState)."""
    specs = partition_specs(tree, mesh, rules, prefix=prefix)
    return jax.tree_util.tree_map(lambda s: NamedSharding(mesh, s), specs, is_leaf=lambda x: isinstance(x, P))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def describe(tree, *, max_lines: int | None = None) -> str:
    """One line per sharded leaf: ``name shape spec`` (for logs and docs)."""
    lines = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        spec = getattr(getattr(leaf, "sharding", None), "spec", None)
        lines.append(f"{path_name(path)} {tuple(leaf.shape)} {spec}")
    if max_lines is not None and len(lines) > max_lines:
        lines = lines[:max_lines] + [f"... ({len(lines) - max_lines} more)"]
    return "\n".join(lines)


# ----------------------------------------------------------------------------- batch


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) dimension split over ``("data", "fsdp")``; other dims whole."""
    return NamedSharding(mesh, P(BATCH_AXES))


def check_batch_size(batch_size: int, mesh: Mesh) -> None:
    n = int(np.prod([mesh.shape[a] for a in BATCH_AXES]))
    if batch_size % n:
        raise ShardingError(
            f"global batch size {batch_size} is not divisible by the {n} devices of the "
            f"mesh {dict(mesh.shape)} (train.batch_size must be a multiple of {n})"
        )
    if batch_size % jax.process_count():
        raise ShardingError(f"global batch size {batch_size} is not divisible by {jax.process_count()} hosts")


def shard_batch(batch: dict[str, Any], mesh: Mesh) -> dict[str, jax.Array]:
    """Host-local numpy batch (this host's rows) -> global jax.Arrays split over the batch axes.

    On one host the local batch is the global batch.
    """
    sharding = batch_sharding(mesh)

    def put(x):
        x = np.asarray(x)
        global_shape = (x.shape[0] * jax.process_count(), *x.shape[1:])
        return jax.make_array_from_process_local_data(sharding, x, global_shape)

    return jax.tree_util.tree_map(put, batch)


# ----------------------------------------------------------------------------- activations


@dataclasses.dataclass
class _MeshContext:
    mesh: Mesh | None = None


_CURRENT = _MeshContext()


@contextlib.contextmanager
def activation_mesh(mesh: Mesh | None):
    """Within this context (at trace time), :func:`constrain` constrains to ``mesh``."""
    previous = _CURRENT.mesh
    _CURRENT.mesh = mesh
    try:
        yield mesh
    finally:
        _CURRENT.mesh = previous


def current_mesh() -> Mesh | None:
    return _CURRENT.mesh


def logical_spec(names: Sequence[str | None], rules: dict[str, Any] | None = None) -> P:
    """``("batch", "seq", None)`` -> ``P(("data", "fsdp"), None, None)``."""
    rules = LOGICAL_AXES if rules is None else rules
    out = []
    for n in names:
        if n is None:
            out.append(None)
        elif n in rules:
            out.append(rules[n])
        else:
            raise ShardingError(f"unknown logical axis {n!r}; known: {', '.join(rules)}")
    return P(*out)


def constrain(x: jax.Array, names: Sequence[str | None]) -> jax.Array:
    """``with_sharding_constraint`` by logical axis names; no-op without an activation mesh.

    A dimension that its mesh axes do not divide (e.g. a batch of 1 at inference) is
    left unconstrained rather than failing.
    """
    mesh = _CURRENT.mesh
    if mesh is None or mesh.size == 1:
        return x
    if len(names) != x.ndim:
        raise ShardingError(f"constrain: {len(names)} names {tuple(names)} for an array of rank {x.ndim}")
    spec = list(logical_spec(names))
    for i, axes in enumerate(spec):
        if axes is None:
            continue
        axes_t = (axes,) if isinstance(axes, str) else axes
        if x.shape[i] % int(np.prod([mesh.shape[a] for a in axes_t])):
            spec[i] = None
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, P(*spec)))
