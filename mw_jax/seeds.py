"""Deterministic, disjoint seed lists for expert data and evaluation.

Every seed is a MetaWorld layout seed (``make_env(task, seed)``; the seed fixes the
object/goal layout). Seed ranges, per task index ``k`` (position in :data:`envs.TASKS`):

* evaluation: ``EVAL_BASE + k * TASK_STRIDE + i`` for ``i < n`` (``n <= TASK_STRIDE``);
  the same 25 seeds for every method, so success rates are paired comparisons.
* training candidates: ``TRAIN_BASE + k * TASK_STRIDE + i`` for ``i = 0, 1, 2, ...``;
  datagen draws from this stream until it has ``episodes_per_task`` successful expert
  episodes (MetaWorld's experts fail on a few layouts, e.g. ~8% for disassemble) and
  records every seed it tried.

``EVAL_BASE + 6 * TASK_STRIDE <= TRAIN_BASE`` so the two families can never meet, and
different tasks use different seeds, too. :func:`assert_disjoint` checks this.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Iterator

from mw_jax.envs import TASKS

TASK_STRIDE = 100_000
EVAL_BASE = 0
TRAIN_BASE = 1_000_000  # > EVAL_BASE + len(TASKS) * TASK_STRIDE


def _task_index(task: str) -> int:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known: {', '.join(TASKS)}")
    return TASKS.index(task)


def eval_seeds(task: str, n: int = 25) -> list[int]:
    """The ``n`` evaluation seeds of ``task`` (shared by all methods)."""
    if not 0 < n <= TASK_STRIDE:
        raise ValueError(f"n must be in 1..{TASK_STRIDE}, got {n}")
    base = EVAL_BASE + _task_index(task) * TASK_STRIDE
    return list(range(base, base + n))


def train_seeds(task: str) -> Iterator[int]:
    """Infinite (bounded by TASK_STRIDE) stream of candidate training seeds of ``task``."""
    base = TRAIN_BASE + _task_index(task) * TASK_STRIDE
    return iter(range(base, base + TASK_STRIDE))


def train_seed_list(task: str, n: int) -> list[int]:
    """The first ``n`` training candidates of ``task``."""
    return list(itertools.islice(train_seeds(task), n))


def assert_disjoint(
    tasks: Iterable[str] = TASKS,
    n_eval: int = 25,
    train_used: dict[str, Iterable[int]] | None = None,
    n_train: int = 1000,
) -> None:
    """Raise AssertionError if any train seed (``train_used`` or the first ``n_train``
    candidates) equals an eval seed, or two tasks share a seed."""
    tasks = list(tasks)
    seen: dict[int, str] = {}
    for task in tasks:
        ev = eval_seeds(task, n_eval)
        tr = list(train_used[task]) if train_used and task in train_used else train_seed_list(task, n_train)
        for kind, seeds in (("eval", ev), ("train", tr)):
            for s in seeds:
                where = f"{task}/{kind}"
                if s in seen and seen[s] != where:
                    raise AssertionError(f"seed {s} is used by both {seen[s]} and {where}")
                seen[s] = where
    return None
