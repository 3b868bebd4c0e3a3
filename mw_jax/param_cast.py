"""``train.cast_params="bf16_kernels"``: cast once per step what the model casts at every use.

The modules keep float32 parameters and cast them to the compute dtype where they use them
(``nn.Dense`` / ``nn.DenseGeneral`` / ``nn.Conv`` / ``nn.Embed`` with ``dtype=bfloat16`` cast
kernel, bias and embedding through ``flax.linen.dtypes.promote_dtype``; the ViT's layer scales
and the decoder's RMSNorm scales are cast by hand). Under ``nn.scan`` that cast runs once per
scan iteration, and under remat once more in the recompute. Casting those leaves before the
forward, once, gives the same bfloat16 values, so the same forward, and the same float32
gradients: the cast's transpose converts the same bfloat16 cotangent to float32, only outside
the scan instead of inside it.

Which leaves: :func:`cast_on_use_mask` traces the loss and keeps a float32 leaf exactly when
its only use is a ``convert_element_type`` to bfloat16, looking through ``jit``, remat
(``checkpoint``) and, for the scanned (``xs``) operands, ``scan``. Everything else stays float32:
leaves used in float32 (norm scales and biases the model computes with in float32, the float32
heads: the proprio encoder, adaLN, the DiT's timestep MLP and output layer, HRC's gate), leaves
used more than once (their cotangents would be summed in bfloat16 instead of float32), leaves
entering a scan as a loop constant (same: summed over iterations) or a custom derivative, and
unused ones. The rule is by use, not by name, so a module that changes how it casts changes
the set with it.
"""

from __future__ import annotations

import logging
from typing import Any, Callable

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

log = logging.getLogger(__name__)

_UNUSED, _CAST, _OTHER = "unused", "cast", "other"
# higher-order primitives whose operands map one to one onto their body's inputs
_CALLS = {"jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr", "core_call": "call_jaxpr",
          "checkpoint": "jaxpr", "remat2": "jaxpr", "remat": "jaxpr", "scan": "jaxpr"}


def _open(j):
    return j.jaxpr if isinstance(j, jax.extend.core.ClosedJaxpr) else j


def scan_loop_operands(eqn) -> int:
    """How many of a scan's leading operands are loop constants or carries (the rest are the
    scanned ``xs``). jax 0.10 gives ``num_consts`` and ``num_carry``; jax 0.11 gives ``ft_in``, a
    flat tree of the groups (consts, carry, xs) whose ``len`` counts leaves. A form that is
    neither counts every operand as a loop input: nothing under that scan is cast early."""
    p = eqn.params
    if "num_consts" in p and "num_carry" in p:
        return p["num_consts"] + p["num_carry"]
    groups = p["ft_in"].unpack() if hasattr(p.get("ft_in"), "unpack") else ()
    if len(groups) != 3:
        log.warning("scan parameters %s: cannot tell its loop inputs from its xs; casting none "
                    "of its operands early", sorted(p))
        return len(eqn.invars)
    consts, carry, _ = groups
    return len(consts) + len(carry)


def _classify_use(eqn, i: int, dtype) -> str:
    name = eqn.primitive.name
    if name == "convert_element_type":
        ok = (eqn.params.get("new_dtype") == dtype and eqn.invars[0].aval.dtype == np.float32
              and eqn.params.get("sharding") is None)
        return _CAST if ok else _OTHER
    if name not in _CALLS or _CALLS[name] not in eqn.params:
        return _OTHER
    if name == "scan" and i < scan_loop_operands(eqn):
        return _OTHER  # a loop constant or carry, not a per-iteration slice
    body = _open(eqn.params[_CALLS[name]])
    if len(body.invars) != len(eqn.invars):
        return _OTHER
    return _classify(body, body.invars[i], dtype)


def _classify(jaxpr, var, dtype) -> str:
    if any(v is var for v in jaxpr.outvars):
        return _OTHER
    state = _UNUSED
    for eqn in jaxpr.eqns:
        for i, v in enumerate(eqn.invars):
            if v is not var:
                continue
            use = _classify_use(eqn, i, dtype)
            if use == _UNUSED:
                continue
            if use == _OTHER or state != _UNUSED:
                return _OTHER
            state = use
    return state


def cast_on_use_mask(fn: Callable, params: Any, *args, dtype=jnp.bfloat16) -> Any:
    """Bool tree shaped like ``params``: True where ``fn(params, *args)`` uses the float32 leaf
    only through a single cast to ``dtype`` (see the module docstring). ``params`` and ``args``
    may be arrays, tracers or ``jax.ShapeDtypeStruct``; only their shapes and dtypes are read."""
    dtype = np.dtype(dtype)
    spec = lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype)  # noqa: E731
    params_s, args_s = jax.tree_util.tree_map(spec, (params, args))
    closed = jax.make_jaxpr(fn)(params_s, *args_s)
    leaves, treedef = jax.tree_util.tree_flatten(params_s)
    invars = closed.jaxpr.invars[:len(leaves)]
    mask = [leaf.dtype == np.float32 and _classify(closed.jaxpr, var, dtype) == _CAST
            for leaf, var in zip(leaves, invars)]
    return jax.tree_util.tree_unflatten(treedef, mask)


def cast_leaves(params: Any, mask: Any, dtype=jnp.bfloat16) -> Any:
    """``params`` with the leaves where ``mask`` is True cast to ``dtype``."""
    return jax.tree_util.tree_map(lambda p, m: p.astype(dtype) if m else p, params, mask)


def describe(params: Any, mask: Any) -> str:
    """'N of M leaves, X of Y parameters' for a log line."""
    pairs = list(zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(mask)))
    n = sum(int(np.prod(np.shape(p))) for p, _ in pairs)
    c = sum(int(np.prod(np.shape(p))) for p, m in pairs if m)
    return (f"{sum(m for _, m in pairs)} of {len(pairs)} parameter leaves, {c:,} of {n:,} parameters "
            f"({100.0 * c / max(n, 1):.1f}%)")


def kept_copies(params: Any, mask: Any, dtype=jnp.bfloat16) -> Any:
    """The leaves of ``params`` where ``mask`` is True, cast to ``dtype``, as nested dicts of
    those leaves only (``train.cast_params="bf16_kernels_kept"``: the copies the train state keeps
    between steps), or None where no leaf is masked. ``params`` is nested dicts (flax's parameter
    trees)."""
    flat_mask = traverse_util.flatten_dict(mask)
    copies = {k: v.astype(dtype) for k, v in traverse_util.flatten_dict(params).items() if flat_mask[k]}
    return traverse_util.unflatten_dict(copies) if copies else None


def with_kept_copies(params: Any, copies: Any) -> Any:
    """``params`` with each leaf that ``copies`` (:func:`kept_copies`) holds replaced by its copy;
    a path of ``copies`` that ``params`` lacks, or a copy of another shape, is an error."""
    if copies is None:
        return params
    flat = traverse_util.flatten_dict(params, keep_empty_nodes=True)
    flat_copies = traverse_util.flatten_dict(copies)
    missing = sorted(set(flat_copies) - set(flat))
    if missing:
        raise KeyError(f"with_kept_copies: copies of parameters that do not exist: {missing}")
    for k, c in flat_copies.items():
        if np.shape(flat[k]) != np.shape(c):
            raise ValueError(f"with_kept_copies: a copy of shape {np.shape(c)} for a parameter of "
                             f"shape {np.shape(flat[k])} ({'/'.join(map(str, k))})")
    return traverse_util.unflatten_dict({**flat, **flat_copies})
