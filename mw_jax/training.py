"""Sharded training: TrainState, optimizer, the jitted step and the training loop.

* :class:`TrainState` ``(step, params, opt_state, rng, compute_params)`` is a pytree. Parameters
  are float32 masters; the policy casts to ``cfg.model.dtype`` internally for compute
  (``compute_params``, None unless ``train.cast_params="bf16_kernels_kept"``: bfloat16 copies).
* :func:`make_optimizer`: global-norm clipping then AdamW (optax defaults b1 0.9, b2 0.999,
  eps 1e-8; weight decay on arrays of rank >= 2 only; first moment in ``train.mu_dtype``),
  learning rate linear warm-up over ``train.warmup_steps`` then constant or cosine decay to 0
  at ``train.steps``.
* :func:`make_grad_fn`: the loss and its gradients (float32; the cast kernels' bfloat16 with
  ``train.cast_params="bf16_kernels_and_grads"``).
* :func:`make_train_step` builds ``jax.eval_shape(init)`` -> shardings (by
  :mod:`mw_jax.sharding` rules) -> ``jax.jit(init, out_shardings=...)`` and one
  ``jax.jit`` step with explicit in/out shardings that donates the state.
* :func:`train_loop` runs steps with a tqdm bar, writes metrics every ``log_every``
  steps to ``metrics.jsonl`` (and TensorBoard when installed), saves through a
  :class:`mw_jax.checkpoint.Checkpointer`, and stops with :class:`NonFiniteError` at
  the first non-finite loss or gradient norm, never saving a non-finite state. A
  ``should_stop`` callable (train.py: SIGTERM/SIGINT) ends it early after a step, with a
  checkpoint at that step.

Randomness: the per-step key is ``fold_in(state.rng, state.step)``, so a resumed run
draws exactly the keys an uninterrupted one would. Data: batch ``i`` of the stream is
a function of (seed, i) only (see :class:`DataSource`), and the number of batches
consumed is saved with the train state.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import pathlib
import time
from collections.abc import Callable, Iterator
from typing import Any, Protocol

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh
from optax import tree_utils as otu

from mw_jax import param_cast
from mw_jax import sharding as shd
from mw_jax.config import Config, ConfigError, check_train_options

log = logging.getLogger(__name__)

LOSS_TERMS = ("loss", "act_loss", "motion_loss")


class NonFiniteError(FloatingPointError):
    """A loss term or the gradient norm became NaN/inf; ``step`` and ``terms`` say where."""

    def __init__(self, step: int, terms: dict[str, float]):
        self.step = step
        self.terms = terms
        bad = ", ".join(f"{k}={v}" for k, v in terms.items() if not math.isfinite(v))
        ok = ", ".join(f"{k}={v:.6g}" for k, v in terms.items() if math.isfinite(v))
        super().__init__(
            f"non-finite value at step {step}: {bad}" + (f" (finite: {ok})" if ok else "")
            + "; training stopped, the last saved checkpoint is the last good state"
        )


# ----------------------------------------------------------------------------- state / optimizer


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar: number of updates applied
    params: Any  # float32 master parameters
    opt_state: Any
    rng: jax.Array  # uint32[2] base key; step keys are fold_in(rng, step)
    # train.cast_params="bf16_kernels_kept": bfloat16 copies of the leaves the model casts
    # (param_cast.kept_copies: nested dicts of those leaves), written with the params by each
    # update; derived from them, so checkpoints leave them out. None otherwise.
    compute_params: Any = None


def make_schedule(train_cfg) -> optax.Schedule:
    """Linear warm-up to ``learning_rate`` over ``warmup_steps``, then constant or cosine to 0.

    Warm-up starts at ``lr / (warmup_steps + 1)`` (step 0 is not wasted on lr 0).
    """
    lr = float(train_cfg.learning_rate)
    warmup = int(train_cfg.warmup_steps)
    total = int(train_cfg.steps)
    kind = train_cfg.schedule
    if kind not in ("constant", "cosine"):
        raise ConfigError(f"train.schedule must be 'constant' or 'cosine', got {kind!r}")
    if warmup < 0:
        raise ConfigError(f"train.warmup_steps must be >= 0, got {warmup}")

    def schedule(step):
        step = jnp.asarray(step, jnp.float32)
        factor = jnp.minimum(1.0, (step + 1.0) / (warmup + 1.0)) if warmup else jnp.float32(1.0)
        if kind == "cosine":
            progress = jnp.clip((step - warmup) / max(1, total - warmup), 0.0, 1.0)
            factor = factor * 0.5 * (1.0 + jnp.cos(jnp.pi * progress))
        return lr * factor

    return schedule


def scale_by_adam_stored_mu(mu_dtype, b1: float = 0.9, b2: float = 0.999,
                            eps: float = 1e-8) -> optax.GradientTransformation:
    """``optax.scale_by_adam`` (no nesterov, eps_root 0) whose update reads the first moment as
    stored, in ``mu_dtype``, and whose state is optax's ``ScaleByAdamState``.

    optax computes each update from the float32 moment ``b1 * mu + (1 - b1) * g`` and casts a copy
    for storage. XLA then fuses that cheap float32 expression into both of its users (the cast
    that overwrites the donated moment and the parameter update) and, since the update reads the
    old moment after the cast may have overwritten it, copies every stored moment at the step's
    entry: 160 copies in the tiny config's compiled CPU step, 118 (4.0 GB) in the full one
    (``bench/hlo_copies.py``, twenty-second session). Here the update reads the rounded moment,
    which is what the next step reads anyway, so the moment is written once and read back; the
    stored moment is bit-identical to optax's, the update differs by its bfloat16 rounding. Built
    from optax's own moment helpers (``optax.tree_utils``), in scale_by_adam's order.
    """
    mu_dtype = jnp.dtype(mu_dtype)

    def init_fn(params):
        return optax.ScaleByAdamState(count=jnp.zeros([], jnp.int32), mu=otu.tree_zeros_like(params, mu_dtype),
                                      nu=otu.tree_zeros_like(params))

    def update_fn(updates, state, params=None):
        del params
        count = optax.safe_increment(state.count)
        mu = otu.tree_cast(otu.tree_update_moment(updates, state.mu, b1, 1), mu_dtype)  # as stored
        nu = otu.tree_update_moment_per_elem_norm(updates, state.nu, b2, 2)
        mu_hat = otu.tree_bias_correction(otu.tree_cast(mu, jnp.float32), b1, count)
        nu_hat = otu.tree_bias_correction(nu, b2, count)
        new = jax.tree_util.tree_map(lambda m, v: m / (jnp.sqrt(v) + eps), mu_hat, nu_hat)
        return new, optax.ScaleByAdamState(count=count, mu=mu, nu=nu)

    return optax.GradientTransformation(init_fn, update_fn)


def decay_mask(params) -> Any:
    """True for the leaves AdamW's weight decay applies to: the matrices (kernels, embeddings),
    that is rank >= 2 once a scanned stack's leading layer axis is left out
    (:data:`mw_jax.sharding.STACKED_NAME`), so a stacked tower's LayerNorm scales and biases are
    not decayed, as its unrolled layers' are not, in either state layout."""
    def decays(path, x):
        stacked = shd.STACKED_NAME.search(jax.tree_util.keystr(path, simple=True, separator="/"))
        return x.ndim - (1 if stacked else 0) >= 2

    return jax.tree_util.tree_map_with_path(decays, params)


def make_optimizer(train_cfg) -> tuple[optax.GradientTransformation, optax.Schedule]:
    """(clip_by_global_norm(grad_clip) -> adamw(schedule, weight_decay), schedule).

    The clip is :func:`clip_by_global_norm`, optax's with this module's norm.

    Weight decay applies to :func:`decay_mask`'s leaves. ``train.mu_dtype`` "float32" is
    ``optax.adamw`` (the first moment in the parameters' float32). "bfloat16" stores the first
    moment in bfloat16 and is optax.adamw's chain with
    :func:`scale_by_adam_stored_mu` in place of ``scale_by_adam``: the same state tree, the
    update computed from the stored moment. The second moment stays float32.
    """
    schedule = make_schedule(train_cfg)
    check_train_options(train_cfg)
    parts = []
    if train_cfg.grad_clip and train_cfg.grad_clip > 0:
        parts.append(clip_by_global_norm(train_cfg.grad_clip))
    if train_cfg.mu_dtype == "float32":
        parts.append(optax.adamw(schedule, weight_decay=train_cfg.weight_decay, mask=decay_mask))
    else:  # optax.adamw's chain, as nested, so checkpoints and sharding rules see one state tree
        parts.append(optax.chain(scale_by_adam_stored_mu(train_cfg.mu_dtype),
                                 optax.add_decayed_weights(train_cfg.weight_decay, decay_mask),
                                 optax.scale_by_learning_rate(schedule)))
    return optax.chain(*parts), schedule


def make_grad_fn(policy, cfg: Config) -> Callable:
    """``grad_fn(params, batch, rng) -> ((loss, metrics), grads)``: ``policy.compute_loss`` and
    its gradients with respect to the float32 ``params`` (shaped like them; float32 except as
    below). ``policy`` may be a :class:`_StackedForward` (the per-layer state), whose own
    ``cast_on_use_mask`` then gives the leaves to cast.

    ``train.cast_params="bf16_kernels"`` casts to bfloat16, before the forward, the leaves
    that the model would cast to bfloat16 at their one use anyway
    (:func:`mw_jax.param_cast.cast_on_use_mask`, found from the loss's jaxpr when the step is
    traced): one cast of each stacked array per step instead of one per scan iteration and
    one more in the remat recompute. Loss and gradients are the same values
    (tests/test_step_options.py); the bfloat16 copies live through the whole forward and backward.

    ``train.cast_params="bf16_kernels_and_grads"`` casts the same leaves and returns their
    gradients in bfloat16: the gradient with respect to the bfloat16 copy, which the float32
    gradient above is, converted (a leaf of the mask has one use, so its cotangent is one
    bfloat16 product's, with no sum to lose precision in). The step converts them back to
    float32 as the norm and AdamW read them, so a gradient stack, and each read of it, is half
    the bytes.

    ``train.cast_params="bf16_kernels_kept"`` is ``bf16_kernels_and_grads`` whose bfloat16 copies
    come from the train state: ``grad_fn(params, batch, rng, copies)`` with ``copies`` from
    :func:`mw_jax.param_cast.kept_copies` (without them it casts, as ``bf16_kernels_and_grads``).
    """
    check_train_options(cfg.train)
    mode = cfg.train.cast_params

    def grad_fn(params, batch, rng, copies=None):
        def grad_at(p):  # (loss, metrics), gradient with respect to p, the tree the loss reads
            return jax.value_and_grad(lambda q: policy.compute_loss(q, batch, rng), has_aux=True)(p)

        if mode == "none":
            return grad_at(params)
        if mode == "bf16_kernels_kept" and copies is not None:  # the state's copies, cast by the last update
            return grad_at(param_cast.with_kept_copies(params, copies))
        mask = cast_mask(policy, params, batch, rng)
        log.info("train.cast_params=%s: casting %s to bfloat16 once per step", mode,
                 param_cast.describe(params, mask))
        if not any(jax.tree_util.tree_leaves(mask)):
            log.warning("train.cast_params=%s casts nothing (model.dtype=%s: no parameter is cast to "
                        "bfloat16 by the model)", mode, cfg.model.dtype)

        if mode in ("bf16_kernels_and_grads", "bf16_kernels_kept"):  # with respect to the bf16 copies
            return grad_at(param_cast.cast_leaves(params, mask, jnp.bfloat16))

        def loss_fn(p):
            return policy.compute_loss(param_cast.cast_leaves(p, mask, jnp.bfloat16), batch, rng)

        return jax.value_and_grad(loss_fn, has_aux=True)(params)

    return grad_fn


def cast_mask(policy, params, batch, rng) -> Any:
    """The leaves ``train.cast_params`` casts to bfloat16: :func:`mw_jax.param_cast.cast_on_use_mask`
    of ``policy.compute_loss``, or the policy's own ``cast_on_use_mask`` (:class:`_StackedForward`,
    the per-layer state). Arguments may be arrays or ``jax.ShapeDtypeStruct``."""
    if hasattr(policy, "cast_on_use_mask"):
        return policy.cast_on_use_mask(params, batch, rng, dtype=jnp.bfloat16)
    return param_cast.cast_on_use_mask(policy.compute_loss, params, batch, rng, dtype=jnp.bfloat16)


def _as_float32(tree):
    return jax.tree_util.tree_map(
        lambda x: x.astype(jnp.float32) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree
    )


def global_sum_of_squares(tree) -> jax.Array:
    """The sum of the squares of all leaves, in float32, in two passes: each leaf's squares
    summed along its last axis (a leaf of fewer axes whole), then all those sums at once.

    For the train step's norms: XLA computes the first pass of each parameter inside that leaf's
    AdamW update and of each gradient in one read of it. Left to itself, XLA splits each leaf's
    sum into rows of a length it factors out of the leaf's size and ends each leaf's sum with a
    kernel of its own:
    - for the token embedding (151674 x 1536 = 17408 x 13383) those rows are odd, which left the
      whole update fusion unvectorised: 3.54 ms a step on an H100 (run 43), ~1.6 TB/s where the
      other leaves' updates ran at ~2.8; summed along the last axis (1536) it took 1.93 ms;
    - the per-leaf ends were ~970 launches of ~1.5 us a step (1.45 ms, run 43); the sum of the
      concatenated row sums is 6 sums and 10 concatenates (0.06 ms, run 43's call 4).
    Optimisation barriers keep XLA from merging the two passes back into one sum, and from
    splitting the sum of the concatenate back into one per leaf.
    """
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        return jnp.zeros((), jnp.float32)
    squares = [jnp.square(x.astype(jnp.float32)) for x in leaves]
    rows = jax.lax.optimization_barrier([jnp.sum(x, axis=-1) if x.ndim >= 2 else x for x in squares])
    every_row = jax.lax.optimization_barrier(jnp.concatenate([r.reshape(-1) for r in rows]))
    return jnp.sum(every_row)


def global_norm(tree) -> jax.Array:
    """sqrt of :func:`global_sum_of_squares`: the gradients' and the parameters' norm."""
    return jnp.sqrt(global_sum_of_squares(tree))


def clip_by_global_norm(max_norm: float) -> optax.GradientTransformation:
    """``optax.clip_by_global_norm`` with the norm of :func:`global_sum_of_squares`: the same
    (empty) state and the same arithmetic on the updates; the norm summed in another order. The
    step's ``grad_norm`` metric is the same computation, which XLA then does once."""

    def update_fn(updates, state, params=None):
        del params
        squared = global_sum_of_squares(updates)
        trigger = jnp.sqrt(squared) < max_norm
        norm = jnp.sqrt(jnp.where(trigger, 1.0, squared))  # masked before the division, as optax

        def clip(t):
            return jax.lax.select(trigger, t, (t / norm.astype(t.dtype)) * max_norm)

        return jax.tree_util.tree_map(clip, updates), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update_fn)


def stacks_unrolled_grads(model_cfg) -> bool:
    """Whether the step's gradients of the scanned towers' stacked weights arrive as slices.

    With ``model.scan_layers`` and a scan unrolled (``model.scan_unroll`` or
    ``model.dit.scan_unroll`` > 1), each layer's gradient is its own array and the stack's
    gradient their ``concatenate``. XLA fuses that concatenate into every consumer: the AdamW
    update and the norms, each then indexing 12 to 28 operands per element. On an H200 (run 35,
    the thirty-fifth session's profile of ``best_unrolled``) the optimizer took 38.6 ms a step
    against the scanned step's 15.2 ms for the same update (the decoder's up/gate kernels alone
    7.35 ms a call, at 1.2 TB/s). :func:`make_train_step` materialises the gradients once, behind
    an optimisation barrier, in that case only.
    """
    return bool(model_cfg.scan_layers) and max(model_cfg.scan_unroll, model_cfg.dit.scan_unroll) > 1


def all_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)
              if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)


# ----------------------------------------------------------------------------- the step


@dataclasses.dataclass
class TrainStep:
    """What :func:`make_train_step` builds. All functions are jitted and sharded.

    init(rng) -> TrainState                    random init, created sharded on device
    init_from_params(params, rng) -> TrainState  e.g. pretrained weights (numpy or arrays), in
                                               the policy's layout (``policy.init``'s tree)
    step(state, batch) -> (state, metrics)     donates ``state``; ``batch`` from :meth:`shard`
    to_saved(state) -> TrainState              the state in the saved layout (what
                                               checkpoints hold: the policy's stacks)
    from_saved(state) -> TrainState            a saved-layout state (a restored checkpoint)
                                               in the step's layout

    ``state_shapes`` / ``state_shardings`` describe the state the step takes and returns
    (``train.state_layout``); ``saved_shapes`` / ``saved_shardings`` the saved layout. With
    ``train.state_layout="stacked"`` the two are the same and ``to_saved`` / ``from_saved``
    return their argument.
    """

    mesh: Mesh
    init: Callable[[jax.Array], TrainState]
    init_from_params: Callable[[Any, jax.Array], TrainState]
    step: Callable[[TrainState, dict], tuple[TrainState, dict]]
    state_shapes: TrainState  # jax.ShapeDtypeStruct leaves
    state_shardings: TrainState  # NamedSharding leaves
    batch_sharding: jax.sharding.NamedSharding
    optimizer: optax.GradientTransformation
    schedule: optax.Schedule
    saved_shapes: TrainState
    saved_shardings: TrainState
    to_saved: Callable[[TrainState], TrainState]
    from_saved: Callable[[TrainState], TrainState]

    def shard(self, batch: dict) -> dict:
        """Host-local numpy batch -> global arrays split over the batch axes."""
        return shd.shard_batch(batch, self.mesh)

    def abstract_state(self) -> TrainState:
        """ShapeDtypeStructs of the step's state with its shardings (what lowering the step
        on abstract inputs needs)."""
        return _abstract(self.state_shapes, self.state_shardings)

    def abstract_saved_state(self) -> TrainState:
        """ShapeDtypeStructs of the saved layout with target shardings (what checkpoint restore
        needs; :attr:`from_saved` turns the restored state into the step's)."""
        return _abstract(self.saved_shapes, self.saved_shardings)

    @property
    def param_shardings(self):
        return self.state_shardings.params


def _abstract(shapes, shardings):
    return jax.tree_util.tree_map(lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh),
                                  shapes, shardings)


def relayout_state(state: TrainState, fn: Callable[[Any], Any]) -> TrainState:
    """``fn`` (:func:`mw_jax.scan.split_stacks` or ``join_stacks``) applied to every tree of
    parameters in ``state``: the params and each optimizer-state tree shaped like them (Adam's
    moments); scalars (the step, Adam's count) and the rng stay as they are."""
    return jax.tree_util.tree_map(lambda x: fn(x) if isinstance(x, dict) else x, state,
                                  is_leaf=lambda x: isinstance(x, dict))


class _StackedForward:
    """The policy's loss on per-layer parameters (``train.state_layout="per_layer"``): it stacks
    them (:func:`mw_jax.scan.join_stacks`) for the towers' scans. The stack's slices are its
    operands, so XLA reads each layer's array where it used the stack's slice, and each
    layer's gradient stays its own array (no concatenate)."""

    def __init__(self, policy, min_size: int):
        self.policy = policy
        self.min_size = min_size

    def compute_loss(self, params, batch, rng):
        from mw_jax.scan import join_stacks

        return self.policy.compute_loss(join_stacks(params), batch, rng)

    def cast_on_use_mask(self, params, batch, rng, dtype=jnp.bfloat16):
        """:func:`mw_jax.param_cast.cast_on_use_mask` of the policy's loss on the stacked
        layout, carried to the per-layer one: a layer's array is cast where its stack would be
        (the per-layer arrays' only use is the join, which the mask's rule does not look
        through; cast before it, the join stacks the same bfloat16 values)."""
        from mw_jax.scan import join_stacks, split_stacks

        stacked = jax.eval_shape(join_stacks, params)
        mask = param_cast.cast_on_use_mask(self.policy.compute_loss, stacked, batch, rng, dtype=dtype)
        # the mask as dtypes, so that split_stacks carries it with the shapes
        flags = jax.tree_util.tree_map(lambda s, m: jax.ShapeDtypeStruct(s.shape, jnp.bool_ if m else s.dtype),
                                       stacked, mask)
        split = jax.eval_shape(lambda t: split_stacks(t, self.min_size), flags)
        return jax.tree_util.tree_map(lambda s: s.dtype == jnp.bool_, split)


def make_train_step(policy, cfg: Config, mesh: Mesh, rules: shd.Rules | None = None,
                    compiler_options: dict[str, Any] | None = None,
                    grads_barrier: bool | None = None) -> TrainStep:
    """Sharded init and train step for ``policy`` (``init(rng)``, ``compute_loss(params, batch, rng)``).

    ``rules`` place parameters and optimizer state (default :data:`mw_jax.sharding.DEFAULT_RULES`).
    ``compiler_options`` go to every ``jax.jit`` (e.g. ``{"xla_backend_optimization_level": 0}``
    makes CPU compiles ~2x faster in tests).
    The step's metrics are the policy's (``loss``, ``act_loss``, ``motion_loss``) plus
    ``grad_norm`` (before clipping), ``param_norm`` (of the parameters the step read, before its
    update) and ``lr`` (of the step's update). The norm of the step's input, not of its output,
    because XLA then reads the parameters for it in the update's own fusion: of the updated ones
    it made more passes (in the full config's deviceless H200 compile, 0.9 GB and 222 launches a
    step more with the per-layer state; 7.4 GB and 387 with the kept bf16 copies too, whose casts
    took the norm out of the update's fusion; docs/PERFORMANCE.md, "Kept bfloat16 copies").
    ``grads_barrier``: put the gradients behind an optimisation barrier before the update; None
    (the default) does where :func:`stacks_unrolled_grads` says so and the state is stacked.
    False is for benchmarks' A/B (bench/train_step.py's ``TRAIN_STEP_GRADS_BARRIER=off``); the
    values are the same.

    ``cfg.train.state_layout="per_layer"`` holds the scanned towers' parameters and moments as
    one array per layer between steps, for the leaves of at least ``train.per_layer_min_size``
    elements a layer (:func:`mw_jax.scan.split_stacks`; the smaller ones, norms and biases,
    stay stacked: their concatenates are small, and one AdamW fusion per layer for each would
    add launches). The step's loss stacks them (:class:`_StackedForward`), AdamW updates each
    layer's arrays, and with the scans unrolled no large gradient stack is ever concatenated,
    so no barrier is needed. The values are the stacked step's (tests/test_scan.py);
    checkpoints keep the stacked layout (:attr:`TrainStep.to_saved`, :attr:`TrainStep.from_saved`).

    ``cfg.train.cast_params="bf16_kernels_kept"`` adds ``TrainState.compute_params``: the
    bfloat16 copies of the leaves the model casts (:func:`cast_mask`, found once here from
    ``policy.fake_batch(1)``'s shapes), in the step's layout. The step's forward reads them and
    its update writes them from the new float32 masters, so no step casts the masters it was
    given; the values are ``bf16_kernels_and_grads``'s. Saved states leave them out
    (``to_saved``) and ``from_saved`` / ``init`` cast them.
    """
    from mw_jax.scan import join_stacks, split_stacks

    rules = shd.DEFAULT_RULES if rules is None else rules
    shd.check_batch_size(cfg.train.batch_size, mesh)
    tx, schedule = make_optimizer(cfg.train)  # checks train.state_layout too (check_train_options)
    per_layer = cfg.train.state_layout == "per_layer"
    min_size = int(cfg.train.per_layer_min_size)
    loss_policy = _StackedForward(policy, min_size) if per_layer else policy
    grad_fn = make_grad_fn(loss_policy, cfg)
    keep_copies = cfg.train.cast_params == "bf16_kernels_kept"
    materialise_grads = (stacks_unrolled_grads(cfg.model) and not per_layer) if grads_barrier is None \
        else grads_barrier

    def saved_from_params(params, rng):  # the policy's (stacked) layout
        params = _as_float32(params)
        return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params),
                          rng=rng)

    def step_layout(state):
        return relayout_state(state, lambda t: split_stacks(t, min_size)) if per_layer else state

    def device_layout(state):  # the step's layout, with the bfloat16 copies where kept
        state = step_layout(state)
        if keep_copies:
            state = state.replace(compute_params=param_cast.kept_copies(state.params, copies_mask))
        return state

    def state_from_params(params, rng):
        return device_layout(saved_from_params(params, rng))

    def saved_init(rng):
        params_rng, state_rng = jax.random.split(rng)
        return saved_from_params(policy.init(params_rng), state_rng)

    def init_fn(rng):
        return device_layout(saved_init(rng))

    rng_shape = jax.ShapeDtypeStruct((2,), jnp.uint32)
    saved_shapes = jax.eval_shape(saved_init, rng_shape)  # policy.init traced once
    saved_shardings = shd.tree_shardings(saved_shapes, mesh, rules)
    copies_mask = None
    if keep_copies:
        if not hasattr(policy, "fake_batch"):
            raise ConfigError("train.cast_params=bf16_kernels_kept needs a policy with fake_batch (the "
                              "batch's shapes, to find the leaves to keep copies of)")
        example = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype),
                                         policy.fake_batch(1, seed=0))
        layout_params = jax.eval_shape(step_layout, saved_shapes).params if per_layer else saved_shapes.params
        copies_mask = cast_mask(loss_policy, layout_params, example, rng_shape)
        log.info("train.cast_params=bf16_kernels_kept: the state keeps bfloat16 copies of %s",
                 param_cast.describe(layout_params, copies_mask))
    if per_layer or keep_copies:
        state_shapes = jax.eval_shape(device_layout, saved_shapes)
        state_shardings = shd.tree_shardings(state_shapes, mesh, rules)
    else:
        state_shapes, state_shardings = saved_shapes, saved_shardings
    param_shardings = state_shardings.params
    repl = shd.replicated(mesh)
    batch_sharding = shd.batch_sharding(mesh)

    def step_fn(state: TrainState, batch):
        with shd.activation_mesh(mesh):
            step_rng = jax.random.fold_in(state.rng, state.step)
            (loss, metrics), grads = grad_fn(state.params, batch, step_rng, copies=state.compute_params)
            grads = jax.lax.with_sharding_constraint(grads, param_shardings)
            if materialise_grads:  # the stacks' gradients written once (stacks_unrolled_grads)
                grads = jax.lax.optimization_barrier(grads)
            grads = _as_float32(grads)  # bfloat16 ones (train.cast_params) converted where read
            updates, opt_state = tx.update(grads, state.opt_state, state.params)
            params = optax.apply_updates(state.params, updates)
            metrics = dict(metrics)
            metrics["loss"] = loss
            metrics["grad_norm"] = global_norm(grads)
            metrics["param_norm"] = global_norm(state.params)  # the update's input: see the docstring
            metrics["lr"] = jnp.asarray(schedule(state.step), jnp.float32)
            copies = param_cast.kept_copies(params, copies_mask) if keep_copies else None
            new_state = state.replace(step=state.step + 1, params=params, opt_state=opt_state,
                                      compute_params=copies)
        return new_state, metrics

    opts = {"compiler_options": compiler_options} if compiler_options else {}
    init = jax.jit(init_fn, in_shardings=repl, out_shardings=state_shardings, **opts)
    init_from_params = jax.jit(state_from_params, in_shardings=(saved_shardings.params, repl),
                               out_shardings=state_shardings, **opts)
    step = jax.jit(step_fn, in_shardings=(state_shardings, batch_sharding),
                   out_shardings=(state_shardings, repl), donate_argnums=(0,), **opts)
    if per_layer:
        to_saved = jax.jit(lambda s: relayout_state(s.replace(compute_params=None), join_stacks),
                           in_shardings=(state_shardings,), out_shardings=saved_shardings, **opts)
    elif keep_copies:
        to_saved = _without_copies
    else:
        to_saved = _same_state
    if per_layer or keep_copies:
        from_saved = jax.jit(device_layout, in_shardings=(saved_shardings,), out_shardings=state_shardings,
                             **opts)
    else:
        from_saved = _same_state
    return TrainStep(mesh=mesh, init=init, init_from_params=init_from_params, step=step,
                     state_shapes=state_shapes, state_shardings=state_shardings,
                     batch_sharding=batch_sharding, optimizer=tx, schedule=schedule,
                     saved_shapes=saved_shapes, saved_shardings=saved_shardings,
                     to_saved=to_saved, from_saved=from_saved)


def _same_state(state: TrainState) -> TrainState:
    return state


def _without_copies(state: TrainState) -> TrainState:
    return state.replace(compute_params=None)


# ----------------------------------------------------------------------------- data


class DataSource(Protocol):
    """A deterministic batch stream: ``iterate(start)`` yields batches start, start+1, ...

    Batch ``i`` depends only on the source's seed and ``i`` (this host's rows of it),
    which is what makes resumption exact.
    """

    def iterate(self, start: int) -> Iterator[dict]: ...


@dataclasses.dataclass
class FakeData:
    """``policy.fake_batch(batch_size, seed=seed * 1_000_003 + i)``, this host's rows."""

    policy: Any
    batch_size: int  # global
    seed: int = 0
    shard_index: int = 0
    shard_count: int = 1

    def iterate(self, start: int) -> Iterator[dict]:
        per_host = self.batch_size // self.shard_count
        lo = self.shard_index * per_host
        i = start
        while True:
            batch = self.policy.fake_batch(self.batch_size, seed=self.seed * 1_000_003 + i)
            yield {k: np.asarray(v)[lo:lo + per_host] for k, v in batch.items()}
            i += 1


@dataclasses.dataclass
class LoaderData:
    """``mw_jax.dataset.make_loader`` as a :class:`DataSource`.

    The loader is seeded by (seed, epoch) so batch ``i`` is reproducible; if it accepts a
    ``start_step`` argument it starts there, otherwise the first ``start`` batches are
    drawn and dropped.
    """

    make_iterator: Callable[..., Iterator[dict]]  # (start_step: int | None) -> iterator
    supports_start: bool

    def iterate(self, start: int) -> Iterator[dict]:
        if self.supports_start:
            yield from self.make_iterator(start)
            return
        it = self.make_iterator(None)
        for _ in range(start):
            next(it)
        yield from it


# ----------------------------------------------------------------------------- logging


class MetricsWriter:
    """Appends one JSON object per log step to ``metrics.jsonl``; mirrors to TensorBoard."""

    def __init__(self, workdir: str | pathlib.Path | None, tensorboard: bool = True):
        self.path = None
        self._tb = None
        if workdir is None or jax.process_index() != 0:
            return
        workdir = pathlib.Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        self.path = workdir / "metrics.jsonl"
        if tensorboard:
            try:
                from tensorboard.summary import Writer  # optional dependency

                self._tb = Writer(str(workdir / "tensorboard"))
            except Exception as e:  # noqa: BLE001 - TensorBoard is optional
                log.info("TensorBoard logging off: %s", e)

    def write(self, step: int, metrics: dict[str, float]) -> None:
        if self.path is None:
            return
        record = {"step": int(step), **{k: float(v) for k, v in metrics.items()}}
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        if self._tb is not None:
            for k, v in metrics.items():
                self._tb.add_scalar(f"train/{k}", float(v), int(step))
            self._tb.flush()

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None


def truncate_metrics(workdir, step: int) -> None:
    """Drop records after ``step`` (a resumed run re-logs the steps after its checkpoint)."""
    path = pathlib.Path(workdir) / "metrics.jsonl"
    if path.exists() and jax.process_index() == 0:
        keep = [r for r in read_metrics(workdir) if r["step"] <= step]
        path.write_text("".join(json.dumps(r) + "\n" for r in keep))


def read_metrics(workdir) -> list[dict]:
    path = pathlib.Path(workdir) / "metrics.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


# ----------------------------------------------------------------------------- loop


def _check_finite(step: int, metrics: dict[str, float]) -> None:
    terms = {k: float(metrics[k]) for k in (*LOSS_TERMS, "grad_norm") if k in metrics}
    if not all(math.isfinite(v) for v in terms.values()):
        raise NonFiniteError(step, terms)


_params_finite = jax.jit(lambda params: all_finite(params))


def train_loop(
    ts: TrainStep,
    state: TrainState,
    data: DataSource,
    cfg: Config,
    *,
    workdir: str | pathlib.Path | None = None,
    checkpointer=None,
    assets: dict | None = None,
    data_position: int | None = None,
    num_steps: int | None = None,
    progress: bool = True,
    on_step: Callable[[int, dict], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    stop_sync_every: int = 10,
) -> TrainState:
    """Train from ``state`` until ``cfg.train.steps`` (or ``num_steps`` more steps).

    The stream starts at batch ``data_position`` (default ``state.step``: one batch per
    update) and the position after each step is saved with the checkpoint. Metrics are
    fetched one step late so the host does not stall the device; a non-finite loss term
    or gradient norm raises :class:`NonFiniteError` naming the step (the update index whose
    loss it is, 0-based) and the terms. Checkpoints are written every ``train.save_every``
    steps and at the end, only after the step's metrics and the parameters are checked finite.
    ``on_step(step, metrics)`` is called with each step's host metrics (tests use it).

    ``should_stop()`` (e.g. a flag a SIGTERM handler sets) is asked after each step but the
    last; when it is true the loop flushes and checks the metrics and parameters as before a
    periodic save (writing the steps since the last log step as a record at this step, as at
    the end step), saves a checkpoint at that step (unless that step was just saved; same
    data position bookkeeping, so it resumes like any other), waits for it to be written and
    returns the state early (``state.step`` < the end step tells the caller). On several
    processes a collective save needs every process to stop at the same step, so there
    ``should_stop()`` is asked every ``stop_sync_every`` steps only and the loop stops when
    it is true on any process (an all-gather of the flags); on one process it is a plain
    call, no device work.
    """
    tc = cfg.train
    start = int(jax.device_get(state.step))
    data_start = start if data_position is None else int(data_position)
    end = tc.steps if num_steps is None else start + num_steps
    writer = MetricsWriter(workdir)
    window: list[dict[str, float]] = []
    pending: list[tuple[int, dict]] = []  # (step index of the loss, device metrics)
    t_window = time.perf_counter()

    bar = None
    if progress and jax.process_index() == 0:
        from tqdm.auto import tqdm

        bar = tqdm(total=end, initial=start, desc=f"train {cfg.name}", unit="step", dynamic_ncols=True)

    def flush(keep_last: bool, stop: int | None = None):
        nonlocal t_window
        while len(pending) > (1 if keep_last else 0):
            idx, m = pending.pop(0)
            host = {k: float(v) for k, v in jax.device_get(m).items()}
            _check_finite(idx, host)
            if on_step is not None:
                on_step(idx, host)
            window.append(host)
            done = idx + 1
            if done % tc.log_every == 0 or done == end or done == stop:
                now = time.perf_counter()
                mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
                mean["steps_per_sec"] = len(window) / max(now - t_window, 1e-9)
                writer.write(done, mean)
                if bar is not None:
                    bar.set_postfix(loss=f"{mean['loss']:.4f}", gnorm=f"{mean['grad_norm']:.3g}")
                window.clear()
                t_window = now

    def save(i: int, state: TrainState):
        if not bool(_params_finite(state.params)):
            raise NonFiniteError(i, {"params": float("nan")})
        checkpointer.save(i + 1, ts.to_saved(state), data_position=data_start + i + 1 - start,
                          assets=assets)  # in the policy's layout, whatever train.state_layout

    multi = _multi_process()
    if stop_sync_every < 1:
        raise ValueError(f"stop_sync_every must be >= 1, got {stop_sync_every}")

    def stop_requested(done: int) -> bool:
        if not multi:
            return bool(should_stop())
        return done % stop_sync_every == 0 and _any_process(should_stop())

    stopped_at = None
    try:
        it = data.iterate(data_start)
        for i in range(start, end):
            batch = ts.shard(next(it))
            state, metrics = ts.step(state, batch)
            pending.append((i, metrics))
            done = i + 1
            periodic = checkpointer is not None and checkpointer.should_save(done, end)
            must_sync = done % tc.log_every == 0 or done == end or periodic
            flush(keep_last=not must_sync)
            if bar is not None:
                bar.update(1)
            if periodic:
                save(i, state)
            if should_stop is not None and done < end and stop_requested(done):
                flush(keep_last=False, stop=done)  # checks metrics finite; logs the partial window
                if checkpointer is not None and not periodic:
                    save(i, state)
                stopped_at = done
                break
        flush(keep_last=False)
    finally:
        if bar is not None:
            bar.close()
        writer.close()
        if checkpointer is not None:
            checkpointer.wait()
    if stopped_at is not None:
        log.info("stopped at step %d on request (of %d)%s", stopped_at, end,
                 f"; saved checkpoint {stopped_at} in {checkpointer.directory}"
                 if checkpointer is not None else "; no checkpointer, nothing saved")
    return state


def _multi_process() -> bool:
    return jax.process_count() > 1


def _any_process(flag: bool) -> bool:
    """True on every process when ``flag`` is true on any (a collective: all must call it)."""
    from jax.experimental import multihost_utils

    return bool(np.any(multihost_utils.process_allgather(np.asarray(bool(flag)))))
