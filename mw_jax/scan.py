"""Scanned layer stacks: one compiled block body for a tower of identical blocks.

With ``model.scan_layers`` the ViT, decoder and DiT towers run their blocks under
``nn.scan`` instead of a Python loop, so XLA compiles one block per tower instead of
``num_layers`` copies. For the full config this is what keeps compile time bounded (the
unrolled 24 + 28 + 12-block train step did not finish compiling in 470 s on an H100).

Parameter layout. Unrolled: ``<tower>/layers_<i>/<block params>`` (``block_<i>`` in the
DiT). Scanned: ``<tower>/layers/<block params>`` (``blocks`` in the DiT), every leaf with a
leading layer axis of length ``num_layers``. The torch converter (``mw_jax.weights``)
speaks the unrolled layout; :func:`stack_layers` / :func:`unstack_layers` convert between
the two, and :data:`mw_jax.sharding.STACKED_NAME` tells the sharding rules which leaves carry the layer
axis (it is never split: each scan iteration reads one layer).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
from flax import traverse_util
import numpy as np

from mw_jax.sharding import constrain
from mw_jax.vision import remat_block

# scanned stacks and the unrolled prefix each one replaces
STACKS = {"layers": "layers_", "blocks": "block_"}


def scanned_blocks(block_cls, remat: str, length: int, in_axes, unroll: int = 1):
    """``nn.scan`` over ``length`` stacked copies of ``block_cls``.

    ``block_cls.__call__(x, *rest) -> x`` becomes ``module(x, *rest) -> (x, None)``: ``x``
    (B, L, D) is the carry (constrained to ``("batch", "seq", "embed")`` after each block,
    as the unrolled loops do). ``in_axes`` places the other arguments: an int n means n
    arguments that are the same for every layer (``nn.broadcast``); a tuple gives each one's
    axis (``nn.broadcast``, or 0 for a per-layer input stacked along its first axis).
    Parameters get a leading axis of size ``length``; each layer draws its own init RNG.
    ``remat`` wraps the block body ("none" | "full" | "dots" | "dots_attn";
    mw_jax.vision.remat_block). ``unroll`` is the scan's unroll factor (``lax.scan``): the
    parameter layout is the same for every value; ``unroll >= length`` leaves no loop in the
    program (a latency knob: the loop is what stops XLA's default CUDA-graph capture).
    """
    if int(unroll) < 1:
        raise ValueError(f"scan unroll must be >= 1, got {unroll!r}")

    class Step(block_cls):
        @nn.compact
        def __call__(self, x, *rest):
            y = block_cls.__call__(self, x, *rest)
            return constrain(y, ("batch", "seq", "embed")), None

    Step.__name__ = Step.__qualname__ = f"Scanned{block_cls.__name__}"
    # A rolled loop keeps XLA from merging a block's recomputed forward with the original one,
    # so the remat body needs no CSE barrier. Unrolled (unroll > 1, and with no loop left at
    # unroll >= length) the forward and backward copies can share one computation, where CSE
    # would merge them and silently undo the remat policy: the barrier stays on there.
    unroll = min(int(unroll), length)
    return nn.scan(remat_block(Step, remat, prevent_cse=unroll > 1), variable_axes={"params": 0}, split_rngs={"params": True},
                   in_axes=(nn.broadcast,) * in_axes if isinstance(in_axes, int) else tuple(in_axes),
                   length=length, unroll=unroll)


def _layer_index(key: str, prefix: str) -> int | None:
    if key.startswith(prefix) and key[len(prefix):].isdigit():
        return int(key[len(prefix):])
    return None


def stack_layers(tree: Any) -> Any:
    """Unrolled -> scanned layout: every dict holding ``layers_0..N-1`` (or ``block_0..``)
    gets one ``layers`` (``blocks``) entry whose leaves are stacked along a new axis 0.
    Works on nested dicts of numpy or jax arrays (params, or anything shaped like them)."""
    if not isinstance(tree, dict):
        return tree
    out = {}
    for stack, prefix in STACKS.items():
        idx = {k: _layer_index(k, prefix) for k in tree}
        layers = sorted((i, k) for k, i in idx.items() if i is not None)
        if not layers:
            continue
        if [i for i, _ in layers] != list(range(len(layers))):
            raise ValueError(f"{prefix}<i> keys are not 0..{len(layers) - 1}: {[k for _, k in layers]}")
        if stack in tree:
            raise ValueError(f"both {stack!r} and {prefix}<i> keys present")
        parts = [tree[k] for _, k in layers]
        xp = np if all(isinstance(x, np.ndarray) for x in jax.tree_util.tree_leaves(parts)) else jax.numpy
        out[stack] = jax.tree_util.tree_map(lambda *xs: xp.stack(xs), *parts)
    for k, v in tree.items():
        if not any(_layer_index(k, p) is not None for p in STACKS.values()):
            out[k] = stack_layers(v)
    return out


def unstack_layers(tree: Any) -> Any:
    """Scanned -> unrolled layout (the inverse of :func:`stack_layers`)."""
    if not isinstance(tree, dict):
        return tree
    out = {}
    for k, v in tree.items():
        if k in STACKS and isinstance(v, dict):
            leaves = jax.tree_util.tree_leaves(v)
            n = int(leaves[0].shape[0]) if leaves else 0
            for i in range(n):
                out[f"{STACKS[k]}{i}"] = jax.tree_util.tree_map(lambda a, i=i: a[i], v)
        else:
            out[k] = unstack_layers(v)
    return out


def split_stacks(tree: Any, min_size: int = 0) -> Any:
    """Scanned -> per-layer layout for the large leaves of each stack: in every ``layers``
    (``blocks``) dict, the leaves of at least ``min_size`` elements a layer move to
    ``layers_<i>`` (``block_<i>``) dicts, one array a layer; the smaller ones stay stacked under
    ``layers``. ``min_size=0`` splits every leaf (:func:`unstack_layers`). :func:`join_stacks`
    inverts it. Works on nested dicts of jax or numpy arrays or ShapeDtypeStructs."""
    if not isinstance(tree, dict):
        return tree
    out = {}
    for k, v in tree.items():
        if k in STACKS and isinstance(v, dict):
            flat = traverse_util.flatten_dict(v)
            large = {p: x for p, x in flat.items() if int(np.prod(x.shape[1:])) >= min_size}
            small = {p: x for p, x in flat.items() if p not in large}
            n = int(next(iter(flat.values())).shape[0]) if flat else 0
            for i in range(n) if large else ():
                out[f"{STACKS[k]}{i}"] = traverse_util.unflatten_dict({p: x[i] for p, x in large.items()})
            if small:
                out[k] = traverse_util.unflatten_dict(small)
        else:
            out[k] = split_stacks(v, min_size)
    return out


def join_stacks(tree: Any) -> Any:
    """Per-layer (or partly per-layer, :func:`split_stacks`) -> scanned layout: each dict's
    ``layers_<i>`` (``block_<i>``) entries are stacked (:func:`stack_layers`) and merged with
    the leaves still stacked under ``layers`` (``blocks``)."""
    if not isinstance(tree, dict):
        return tree
    out = {}
    for k, v in tree.items():
        if any(_layer_index(k, p) is not None for p in STACKS.values()) or k in STACKS:
            continue
        out[k] = join_stacks(v)
    for stack, prefix in STACKS.items():
        per_layer = {k: v for k, v in tree.items() if _layer_index(k, prefix) is not None}
        joined = traverse_util.flatten_dict(stack_layers(per_layer)[stack]) if per_layer else {}
        kept = traverse_util.flatten_dict(tree[stack]) if isinstance(tree.get(stack), dict) else {}
        if set(joined) & set(kept):
            raise ValueError(f"{stack!r} and {prefix}<i> both hold {sorted(set(joined) & set(kept))[:3]}")
        if joined or kept:
            out[stack] = traverse_util.unflatten_dict({**kept, **joined})
    return out
