"""MetaWorld expert data loader (layout written by :mod:`mw_jax.datagen`, see docs/DATA.md).

A sample is one frame t (0 <= t < T) of one episode:

* ``image``         uint8   (S, S, 3)   frame t (rotated like the env renders)
* ``tokens``, ``token_mask``  int32 / bool (L,)  ``prompt_fn(instruction)``
* ``proprio``       float32 (P,)  hand xyz + gripper (+ previous frame's if
  ``cfg.data.use_prev_proprio``), normalised with the dataset's mean/std
* ``actions``       float32 (H, 4)  actions t..t+H-1; past the episode end the last
  action is **repeated** (not masked)
* ``motion_target`` float32 (Hq, G*G)  mu_h for frames t+1..t+Hq (arm mask area
  fractions at the G x G token grid + ``cfg.loss.mask_epsilon``, normalised to sum 1,
  row-major); past the last frame T the last frame is repeated.

:func:`make_loader` yields batches of these (leading axis B) forever: seeded epoch
permutations, per-host sharding (host ``i`` loads rows ``[i * b, (i + 1) * b)`` of each global
batch, so the global batches do not depend on the number of hosts), a background prefetch
thread.
"""

from __future__ import annotations

import json
import pathlib
import queue
import threading
from collections.abc import Callable, Iterator

import numpy as np

from mw_jax import masks as masklib


class DatasetError(RuntimeError):
    """The dataset at a path is missing, partial or inconsistent (the message names it)."""


class MetaWorldDataset:
    """Opens a generated dataset; images are memory-mapped, the rest is held in RAM.

    Attributes: ``path``, ``manifest``, ``episodes`` (list of dicts with task, seed,
    instruction, length, first_success), ``num_samples``, ``norm_stats``.
    """

    def __init__(self, path, mmap: bool = True):
        self.path = pathlib.Path(path)
        mpath = self.path / "manifest.json"
        if not mpath.exists():
            raise DatasetError(f"no dataset at {str(self.path)!r} (missing manifest.json); run "
                               f"python -m mw_jax.datagen --config ... data.path={self.path}")
        try:
            self.manifest = json.loads(mpath.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(f"{mpath}: unreadable manifest ({e})") from None
        if not self.manifest.get("complete"):
            raise DatasetError(f"dataset at {str(self.path)!r} is partial (generation did not "
                               f"finish); rerun datagen with the same config to resume")
        self.mask_resolution = int(self.manifest["mask_resolution"])
        self.image_size = int(self.manifest["image_size"])
        self.camera = self.manifest["camera"]
        self.episodes: list[dict] = []
        self._images, self._masks, self._arrays = [], [], []
        for e in self.manifest["episodes"]:
            d = self.path / "episodes" / e["task"] / str(e["seed"])
            for f in ("images.npy", "data.npz", "meta.json", "masks.npy"):
                if not (d / f).exists():
                    raise DatasetError(f"dataset at {str(self.path)!r}: episode {d} lacks {f}")
            meta = json.loads((d / "meta.json").read_text())
            with np.load(d / "data.npz") as z:
                arrays = {k: z[k] for k in ("proprio", "actions", "success")}
            images = np.load(d / "images.npy", mmap_mode="r" if mmap else None)
            packed = np.load(d / "masks.npy")
            T = len(arrays["actions"])
            if images.shape[0] != T + 1 or packed.shape[0] != T + 1 or images.shape[1] != self.image_size:
                raise DatasetError(f"{d}: inconsistent shapes images {images.shape}, masks "
                                   f"{packed.shape}, actions {arrays['actions'].shape}")
            self._images.append(images)
            self._masks.append(masklib.unpack_masks(packed, self.mask_resolution))
            self._arrays.append(arrays)
            self.episodes.append({"task": meta["task"], "seed": meta["seed"],
                                  "instruction": meta["instruction"], "length": T,
                                  "first_success": meta["first_success"]})
        if not self.episodes:
            raise DatasetError(f"dataset at {str(self.path)!r} has no episodes")
        spath = self.path / "norm_stats.json"
        if not spath.exists():
            raise DatasetError(f"dataset at {str(self.path)!r} lacks norm_stats.json")
        self._stats = json.loads(spath.read_text())
        self.lengths = np.asarray([e["length"] for e in self.episodes])
        self.num_samples = int(self.lengths.sum())
        # flat index -> (episode, t)
        self._ep_of = np.repeat(np.arange(len(self.episodes)), self.lengths)
        self._t_of = np.concatenate([np.arange(n) for n in self.lengths])
        self._frac_cache: dict[int, list[np.ndarray]] = {}

    def __len__(self) -> int:
        return self.num_samples

    # ---- statistics
    def norm_stats_for(self, prev: bool = False) -> dict[str, np.ndarray]:
        p = self._stats["proprio"]
        k = 8 if prev else 4
        mean = np.asarray(p["mean"][:k], np.float32)
        std = np.maximum(np.asarray(p["std"][:k], np.float32), 1e-6)
        return {"mean": mean, "std": std}

    @property
    def norm_stats(self) -> dict[str, dict[str, np.ndarray]]:
        """{"proprio": {"mean": (8,), "std": (8,)}} (current frame dims first)."""
        return {"proprio": self.norm_stats_for(prev=True)}

    # ---- raw access
    def index(self, i: int) -> tuple[int, int]:
        return int(self._ep_of[i]), int(self._t_of[i])

    def image(self, ep: int, t: int) -> np.ndarray:
        return np.asarray(self._images[ep][t])

    def mask(self, ep: int, t: int) -> np.ndarray:
        return self._masks[ep][t]

    def arrays(self, ep: int) -> dict[str, np.ndarray]:
        return self._arrays[ep]

    def fractions(self, ep: int, grid: int) -> np.ndarray:
        """(T+1, grid, grid) arm area fractions of every frame of episode ``ep``."""
        cache = self._frac_cache.setdefault(grid, [None] * len(self.episodes))
        if cache[ep] is None:
            cache[ep] = masklib.area_fractions(self._masks[ep], grid)
        return cache[ep]


def action_chunk(actions: np.ndarray, t: int, horizon: int) -> np.ndarray:
    """actions (T, A), frame t -> (horizon, A): a_t..a_{t+horizon-1}, past the episode end the
    last action repeated (the loader's training target)."""
    return actions[np.minimum(np.arange(t, t + horizon), len(actions) - 1)]


def _sample_indices(n: int, seed: int, shard_index: int, shard_count: int, batch_size: int,
                    start_step: int = 0) -> Iterator[int]:
    """This host's sample stream, ``batch_size`` (per host) indices a step.

    The global stream is the concatenation of the epoch permutations of [0, n)
    (``default_rng([seed, epoch])``); global batch k is its positions
    ``[k * B, (k + 1) * B)`` with ``B = batch_size * shard_count``, and host ``i`` takes rows
    ``[i * batch_size, (i + 1) * batch_size)`` of it: the rows its devices hold
    (:func:`mw_jax.sharding.shard_batch`). So the global batches, row for row, do not
    depend on the number of hosts. The stream starts at batch ``start_step``.
    """
    if n <= 0:
        raise ValueError("the dataset has no samples")
    B = batch_size * shard_count
    lo, hi = shard_index * batch_size, (shard_index + 1) * batch_size
    epoch, offset = divmod(int(start_step) * B, n)
    pos = 0  # position within the current global batch
    while True:
        perm = np.random.default_rng([seed, epoch]).permutation(n)
        for idx in perm[offset:].tolist():
            if lo <= pos < hi:
                yield idx
            pos = (pos + 1) % B
        offset = 0
        epoch += 1


def make_loader(dataset: MetaWorldDataset, cfg, batch_size: int, seed: int = 0,
                prompt_fn: Callable[[str], tuple] | None = None, shard_index: int = 0,
                shard_count: int = 1, num_motion_horizons: int | None = None,
                prefetch: int = 4, with_index: bool = False,
                start_step: int = 0) -> Iterator[dict[str, np.ndarray]]:
    """Infinite iterator of numpy batches (see module doc); ``batch_size`` is per host.

    ``prompt_fn(instruction) -> (ids int32 (L,), mask bool (L,))``; default
    ``mw_jax.prompt.PromptBuilder(cfg).encode``. Results are cached per instruction and
    left-padded to a common length. Shard ``shard_index`` of ``shard_count`` yields its rows of
    each global batch of ``batch_size * shard_count`` (see :func:`_sample_indices`): shards
    are disjoint within an epoch, and their batches stacked in shard order are the batches
    of one shard of the global size. The same seed gives the same order.
    """
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"shard_index {shard_index} not in [0, {shard_count})")
    if num_motion_horizons is None:
        num_motion_horizons = cfg.model.aimg.num_queries
    if prompt_fn is None:
        from mw_jax.prompt import PromptBuilder

        prompt_fn = PromptBuilder(cfg).encode
    H = cfg.model.action_horizon
    Hq = int(num_motion_horizons)
    grid = cfg.model.visual_grid
    eps = float(cfg.loss.mask_epsilon)
    prev = bool(cfg.data.use_prev_proprio)
    stats = dataset.norm_stats_for(prev)
    P = 8 if prev else 4
    if cfg.model.proprio_dim != P:
        raise ValueError(f"model.proprio_dim={cfg.model.proprio_dim} but data.use_prev_proprio="
                         f"{prev} gives {P} proprio dims")
    if dataset.mask_resolution % grid:
        raise ValueError(f"{dataset.path}: mask resolution {dataset.mask_resolution} is not a "
                         f"multiple of the token grid {grid}")
    if dataset.image_size != cfg.data.image_size:
        raise ValueError(f"{dataset.path}: images are {dataset.image_size} px, config wants "
                         f"{cfg.data.image_size}")

    prompts: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for e in dataset.episodes:
        if e["instruction"] not in prompts:
            ids, mask = prompt_fn(e["instruction"])
            prompts[e["instruction"]] = (np.asarray(ids, np.int32).reshape(-1),
                                         np.asarray(mask, bool).reshape(-1))
    L = max(len(v[0]) for v in prompts.values())
    for k, (ids, mask) in prompts.items():  # left pad to a common length
        pad = L - len(ids)
        prompts[k] = (np.concatenate([np.zeros(pad, np.int32), ids]),
                      np.concatenate([np.zeros(pad, bool), mask]))
    # motion targets of every frame, precomputed per episode: (T+1, G*G)
    mu_all = [masklib.motion_targets(dataset.fractions(i, grid), eps) for i in range(len(dataset.episodes))]

    def build(idx: list[int]) -> dict[str, np.ndarray]:
        B = len(idx)
        S = dataset.image_size
        out = {
            "image": np.empty((B, S, S, 3), np.uint8),
            "tokens": np.empty((B, L), np.int32),
            "token_mask": np.empty((B, L), bool),
            "proprio": np.empty((B, P), np.float32),
            "actions": np.empty((B, H, 4), np.float32),
            "motion_target": np.empty((B, Hq, grid * grid), np.float32),
        }
        if with_index:
            out["episode"] = np.empty((B,), np.int32)
            out["t"] = np.empty((B,), np.int32)
        for b, i in enumerate(idx):
            ep, t = dataset.index(i)
            arr = dataset.arrays(ep)
            T = len(arr["actions"])
            out["image"][b] = dataset.image(ep, t)
            ids, mask = prompts[dataset.episodes[ep]["instruction"]]
            out["tokens"][b], out["token_mask"][b] = ids, mask
            out["proprio"][b] = (arr["proprio"][t, :P] - stats["mean"]) / stats["std"]
            out["actions"][b] = action_chunk(arr["actions"], t, H)
            out["motion_target"][b] = mu_all[ep][np.minimum(np.arange(t + 1, t + 1 + Hq), T)]
            if with_index:
                out["episode"][b], out["t"][b] = ep, t
        return out

    def batches() -> Iterator[dict[str, np.ndarray]]:
        it = _sample_indices(dataset.num_samples, seed, shard_index, shard_count, batch_size,
                             start_step=int(start_step or 0))
        while True:
            yield build([next(it) for _ in range(batch_size)])

    if prefetch <= 0:
        return batches()
    return _prefetch(batches(), prefetch)


def _prefetch(it: Iterator, size: int) -> Iterator:
    """Run ``it`` in a daemon thread, ``size`` batches ahead; errors re-raise in the consumer."""
    q: queue.Queue = queue.Queue(maxsize=size)
    stop = threading.Event()
    _END = object()

    def worker():
        try:
            for x in it:
                while not stop.is_set():
                    try:
                        q.put(x, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
        except BaseException as e:  # noqa: BLE001
            q.put(("__error__", e))
        q.put(_END)

    th = threading.Thread(target=worker, daemon=True, name="mw_jax-prefetch")
    th.start()

    class _It:
        def __iter__(self):
            return self

        def __next__(self):
            x = q.get()
            if x is _END:
                raise StopIteration
            if isinstance(x, tuple) and len(x) == 2 and x[0] == "__error__":
                raise x[1]
            return x

        def close(self):
            stop.set()

        def __del__(self):
            stop.set()

    return _It()
