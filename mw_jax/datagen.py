"""Generate MetaWorld expert data: ``python -m mw_jax.datagen --config configs/tiny.py [key=value ...]``.

For every task of ``cfg.data.tasks`` the scripted expert runs on training seeds
(:func:`mw_jax.seeds.train_seeds`, in order) until ``episodes_per_task`` episodes succeed
within ``episode_length`` steps; every seed tried is recorded with its outcome. The
first ``episodes_per_task`` successful seeds *in seed order* are kept, so the result does
not depend on the number of workers. Then arm masks are computed for every frame with
:class:`mw_jax.masks.ArmMaskRenderer` (batched, on the default JAX backend), and the
proprio normalisation statistics are saved.

Layout under ``cfg.data.path`` (see docs/DATA.md)::

    manifest.json                 versions, camera, resolution, tasks, seeds, config, complete
    norm_stats.json               proprio mean/std (8 dims: current + previous frame)
    seeds/<task>.json             every seed tried: {"seed", "success", "first_success"}
    episodes/<task>/<seed>/       one directory per successful episode, written atomically
        images.npy                uint8 (T+1, S, S, 3)   frames 0..T (T = episode_length)
        data.npz                  proprio (T+1, 8) f32, actions (T, 4) f32 (clipped),
                                  success (T,) bool (after step t), obs (T+1, 39) f64,
                                  qpos, qvel, mocap_pos, mocap_quat, site_xpos (T+1, ...),
                                  body_pos, body_quat (nbody, ...) of this layout's model
        meta.json                 task, instruction, seed, first_success, length, ...
        masks.npy                 uint8 (T+1, R, ceil(R/8)) packed bits, R = mask_resolution
    failed/<task>/<seed>.json     seeds whose expert failed (so a resume skips them)

Every file is written to a temporary name and renamed, so an interrupted run resumes
where it stopped (``complete`` is set in the manifest only at the very end).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import pathlib
import shutil
import sys
import tempfile
import time
import warnings

import numpy as np

FORMAT_VERSION = 1
# A seed counts as successful if the expert succeeds within max(episode_length,
# SUCCESS_HORIZON) steps (the paper's 175-step limit); only the first episode_length steps
# are recorded. For the full config (175 steps) this is exactly "success within the
# episode"; short test configs record the prefix of a successful expert trajectory.
SUCCESS_HORIZON = 175
MAX_TRIES_PER_EPISODE = 20  # give up on a task after this many candidates per episode


def _atomic_write_json(path: pathlib.Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp_", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=1)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def _atomic_save_npy(path: pathlib.Path, arr: np.ndarray) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp_", suffix=".npy")
    with os.fdopen(fd, "wb") as f:
        np.save(f, arr)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def episode_dir(root, task: str, seed: int) -> pathlib.Path:
    return pathlib.Path(root) / "episodes" / task / str(seed)


def failed_marker(root, task: str, seed: int) -> pathlib.Path:
    return pathlib.Path(root) / "failed" / task / f"{seed}.json"


# ----------------------------------------------------------------------------- one episode


def rollout(task: str, seed: int, length: int, image_size: int, camera: str, shadows: bool,
            render: bool = True) -> dict:
    """Run the expert for ``length`` steps from ``seed``; returns arrays + meta (in memory)."""
    from mw_jax import envs

    horizon = max(length, SUCCESS_HORIZON)
    env = envs.make_env(task, seed, image_size=image_size, camera=camera, shadows=shadows,
                        max_steps=horizon)
    policy = envs.expert_policy(task)
    try:
        obs, _ = env.reset()
        m = env.model
        rec = {k: [] for k in ("obs", "qpos", "qvel", "mocap_pos", "mocap_quat", "site_xpos", "images")}

        def snap(o):
            rec["obs"].append(np.asarray(o, np.float64))
            st = env.state()
            for k in ("qpos", "qvel", "mocap_pos", "mocap_quat"):
                rec[k].append(st[k])
            rec["site_xpos"].append(env.data.site_xpos.copy())
            if render:
                rec["images"].append(env.render_rgb())

        snap(obs)
        actions, success = [], []
        first = -1
        for t in range(horizon):
            if t >= length and first >= 0:
                break  # recorded prefix done and success known
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                a = np.clip(np.asarray(policy.get_action(obs), np.float64), -1.0, 1.0)
            obs, _, _, _, info = env.step(a)
            ok = bool(info["success"])
            if ok and first < 0:
                first = t
            if t < length:
                actions.append(a.astype(np.float32))
                success.append(ok)
                snap(obs)
        out = {k: np.stack(v) for k, v in rec.items() if v}
        out["proprio"] = envs.proprio_from_obs(out["obs"], prev=True)
        out["actions"] = np.stack(actions)
        out["success"] = np.asarray(success, bool)
        out["body_pos"] = m.body_pos.copy()
        out["body_quat"] = m.body_quat.copy()
        out["meta"] = {"task": task, "instruction": envs.instruction(task), "seed": int(seed),
                       "first_success": int(first), "success": first >= 0, "length": int(length),
                       "success_horizon": int(horizon),
                       "image_size": int(image_size), "camera": camera, "shadows": bool(shadows)}
        return out
    finally:
        env.close()


def write_episode(root, ep: dict) -> pathlib.Path:
    """Write an episode directory atomically (temp dir, then rename)."""
    meta = ep["meta"]
    final = episode_dir(root, meta["task"], meta["seed"])
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(dir=final.parent, prefix=f".tmp_{meta['seed']}_"))
    try:
        np.save(tmp / "images.npy", ep["images"])
        arrays = {k: v for k, v in ep.items() if k not in ("images", "meta")}
        np.savez(tmp / "data.npz", **arrays)
        with open(tmp / "meta.json", "w") as f:
            json.dump(meta, f, indent=1)
        os.chmod(tmp, 0o755)
        if final.exists():
            shutil.rmtree(final)
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def _worker_init():
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("JAX_PLATFORMS", "cpu")  # workers never need an accelerator
    warnings.filterwarnings("ignore")


def run_seed(args) -> dict:
    """Worker job: roll out one (task, seed), write the episode or a failure marker."""
    root, task, seed, length, image_size, camera, shadows = args
    ep = rollout(task, seed, length, image_size, camera, shadows)
    meta = ep["meta"]
    if meta["success"]:
        write_episode(root, ep)
    else:
        _atomic_write_json(failed_marker(root, task, seed), meta)
    return {"task": task, "seed": int(seed), "success": bool(meta["success"]),
            "first_success": meta["first_success"]}


def _known_result(root, task: str, seed: int) -> dict | None:
    d = episode_dir(root, task, seed)
    if (d / "meta.json").exists():
        meta = json.loads((d / "meta.json").read_text())
        return {"task": task, "seed": seed, "success": True, "first_success": meta["first_success"]}
    f = failed_marker(root, task, seed)
    if f.exists():
        meta = json.loads(f.read_text())
        return {"task": task, "seed": seed, "success": False, "first_success": -1}
    return None


# ----------------------------------------------------------------------------- driver


def versions() -> dict:
    import metaworld
    import mujoco

    import mw_jax

    try:
        import jax

        jv = jax.__version__
    except Exception:  # noqa: BLE001
        jv = None
    return {"mujoco": mujoco.__version__, "metaworld": getattr(metaworld, "__version__", "unknown"),
            "mw_jax": getattr(mw_jax, "__version__", "unknown"), "jax": jv,
            "numpy": np.__version__, "format": FORMAT_VERSION}


def generate_episodes(cfg, progress: bool = True, stats: dict | None = None) -> dict[str, list[dict]]:
    """Roll out experts until every task has ``episodes_per_task`` successes (resumable).

    Returns {task: [every seed tried, in order, with success and first_success]}.
    ``stats`` (optional dict) receives ``ran`` (episodes actually simulated this call)."""
    from tqdm import tqdm

    from mw_jax import seeds as seedlib

    d = cfg.data
    root = pathlib.Path(d.path)
    need = d.episodes_per_task
    tried: dict[str, list[dict]] = {}
    ran = 0
    ctx = mp.get_context("spawn")
    pool = ctx.Pool(d.workers, initializer=_worker_init) if d.workers > 1 else None
    bar = tqdm(total=need * len(d.tasks), desc="episodes", disable=not progress, file=sys.stderr)
    try:
        for task in d.tasks:
            stream = seedlib.train_seeds(task)
            results: list[dict] = []
            n_ok = 0
            while n_ok < need:
                if len(results) >= MAX_TRIES_PER_EPISODE * need:
                    raise RuntimeError(f"{task}: only {n_ok}/{need} expert successes in "
                                       f"{len(results)} seeds; giving up")
                # a window of candidates, in seed order; known results are reused (resume)
                window = []
                for _ in range(max(1, need - n_ok)):
                    window.append(next(stream))
                jobs = []
                for s in window:
                    known = _known_result(root, task, s)
                    if known is not None:
                        jobs.append(known)
                    else:
                        a = (str(root), task, s, d.episode_length, d.image_size, d.camera, d.shadows)
                        jobs.append(pool.apply_async(run_seed, (a,)) if pool else a)
                for j in jobs:
                    if isinstance(j, dict):
                        r = j
                    elif isinstance(j, tuple):
                        r, ran = run_seed(j), ran + 1
                    else:
                        r, ran = j.get(), ran + 1
                    if n_ok >= need:
                        break  # over-drawn candidate: not needed (its episode is ignored)
                    results.append(r)
                    if r["success"]:
                        n_ok += 1
                        bar.update(1)
            tried[task] = results
            _atomic_write_json(root / "seeds" / f"{task}.json", results)
    finally:
        bar.close()
        if pool:
            pool.close()
            pool.join()
    if stats is not None:
        stats["ran"] = ran
    return tried


def episode_list(tried: dict[str, list[dict]]) -> list[dict]:
    return [{"task": t, "seed": r["seed"], "first_success": r["first_success"]}
            for t, rs in tried.items() for r in rs if r["success"]]


def compute_masks(cfg, episodes: list[dict], progress: bool = True, batch_size: int | None = None) -> int:
    """Arm masks for every frame of every episode lacking masks.npy; returns episodes done."""
    from tqdm import tqdm

    from mw_jax import masks as masklib

    d = cfg.data
    root = pathlib.Path(d.path)
    todo = [e for e in episodes if not (episode_dir(root, e["task"], e["seed"]) / "masks.npy").exists()]
    if not todo:
        return 0
    import jax

    if batch_size is None:
        batch_size = 64 if jax.default_backend() != "cpu" else 16
    renderers = {}
    bar = tqdm(total=len(todo), desc=f"arm masks ({jax.default_backend()})", disable=not progress,
               file=sys.stderr)
    for e in todo:
        task = e["task"]
        if task not in renderers:
            renderers[task] = masklib.renderer_for_task(task, d.camera, d.mask_resolution,
                                                        batch_size=batch_size)
        ren = renderers[task]
        ed = episode_dir(root, task, e["seed"])
        with np.load(ed / "data.npz") as z:
            m = ren.render(z["qpos"], z["mocap_pos"], z["mocap_quat"], body_pos=z["body_pos"],
                           body_quat=z["body_quat"], site_xpos=z["site_xpos"])
        _atomic_save_npy(ed / "masks.npy", masklib.pack_masks(m))
        bar.update(1)
    bar.close()
    return len(todo)


def compute_norm_stats(cfg, episodes: list[dict]) -> dict:
    root = pathlib.Path(cfg.data.path)
    allp = []
    for e in episodes:
        with np.load(episode_dir(root, e["task"], e["seed"]) / "data.npz") as z:
            allp.append(z["proprio"][:-1])  # the frames that are training samples (have an action)
    p = np.concatenate(allp).astype(np.float64)
    stats = {"proprio": {"mean": p.mean(0).tolist(), "std": p.std(0).tolist(),
                         "min": p.min(0).tolist(), "max": p.max(0).tolist(),
                         "dims": ["hand_x", "hand_y", "hand_z", "gripper",
                                  "prev_hand_x", "prev_hand_y", "prev_hand_z", "prev_gripper"]},
             "count": int(len(p))}
    _atomic_write_json(root / "norm_stats.json", stats)
    return stats


EPISODE_FILES = ("images.npy", "data.npz", "meta.json", "masks.npy")


def _already_complete(root: pathlib.Path, old: dict, base: dict) -> bool:
    """Whether the data at ``root`` is what ``base`` describes, complete, with every file of
    every episode present: then a run has nothing to do."""
    if not old.get("complete") or any(old.get(k) != v for k, v in base.items()):
        return False
    if not (root / "norm_stats.json").is_file():
        return False
    return all((episode_dir(root, e["task"], e["seed"]) / f).is_file()
               for e in old.get("episodes", []) for f in EPISODE_FILES)


@contextlib.contextmanager
def _exclusive(root: pathlib.Path):
    """One generating process per dataset directory at a time (an advisory ``flock`` on
    ``root/.lock``): a second process on the same path, such as another host of a multi-host
    run or another test worker, waits, then finds the data complete."""
    with open(root / ".lock", "a") as f:
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock
            yield
            return
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def generate(cfg, progress: bool = True) -> dict:
    """Whole pipeline (resumable; one process per path at a time). Returns the manifest.

    On data already complete for this config (same data settings and library versions,
    every file present) it writes nothing and returns the manifest with ``ran_this_call``
    zero, so readers of the directory never see it marked incomplete by a run with nothing
    to do.
    """
    root = pathlib.Path(cfg.data.path)
    root.mkdir(parents=True, exist_ok=True)
    with _exclusive(root):
        return _generate(cfg, root, progress)


def _generate(cfg, root: pathlib.Path, progress: bool) -> dict:
    from mw_jax import config as cfglib
    from mw_jax import seeds as seedlib

    d = cfg.data
    base = {"format": FORMAT_VERSION, "versions": versions(), "camera": d.camera,
            "image_size": d.image_size, "mask_resolution": d.mask_resolution,
            "episode_length": d.episode_length, "episodes_per_task": d.episodes_per_task,
            "tasks": list(d.tasks), "shadows": d.shadows, "data_config": cfglib.to_dict(d)}
    mpath = root / "manifest.json"
    if mpath.exists():
        old = json.loads(mpath.read_text())
        for k in ("camera", "image_size", "mask_resolution", "episode_length", "shadows"):
            if old.get(k) != base[k]:
                raise ValueError(f"{root}: existing data has {k}={old.get(k)!r}, config says "
                                 f"{base[k]!r}; use another data.path or delete it")
        if _already_complete(root, old, base):
            return {**old, "ran_this_call": {"episodes": 0, "masks": 0}}
    _atomic_write_json(mpath, {**base, "complete": False})
    t0 = time.time()
    run_stats: dict = {}
    tried = generate_episodes(cfg, progress, run_stats)
    t1 = time.time()
    eps = episode_list(tried)
    seedlib.assert_disjoint(d.tasks, train_used={t: [r["seed"] for r in rs] for t, rs in tried.items()})
    n_masked = compute_masks(cfg, eps, progress)
    t2 = time.time()
    compute_norm_stats(cfg, eps)
    manifest = {**base, "complete": True, "seeds": tried, "episodes": eps,
                "timing_s": {"episodes": round(t1 - t0, 2), "masks": round(t2 - t1, 2)},
                "ran_this_call": {"episodes": run_stats.get("ran", 0), "masks": n_masked},
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    _atomic_write_json(mpath, manifest)
    return manifest


def main(argv=None) -> int:
    from mw_jax.config import load_config

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True, help="configs/<name>.py[:variant] or a bare name")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("overrides", nargs="*", help="key=value config overrides (data.path=...)")
    args = ap.parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    m = generate(cfg, progress=not args.no_progress)
    n = len(m["episodes"])
    if m["ran_this_call"] == {"episodes": 0, "masks": 0}:
        print(f"{cfg.data.path}: complete, {n} episodes; nothing to do")
        return 0
    print(f"{cfg.data.path}: {n} episodes, {sum(len(v) for v in m['seeds'].values())} seeds tried, "
          f"episodes {m['timing_s']['episodes']} s, masks {m['timing_s']['masks']} s")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    sys.exit(main())
