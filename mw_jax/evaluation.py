"""The paper's MetaWorld evaluation protocol for an exported (or training-run) policy.

  from mw_jax.export import load_policy
  from mw_jax.evaluation import evaluate
  results = evaluate(load_policy("exports/x"), tasks=None, episodes=25, out_dir="exports/x/eval")

Protocol (paper Sec. 4.1; docs/EVALUATION.md):
  * per task, ``episodes`` episodes on ``mw_jax.seeds.eval_seeds(task, episodes)``: fixed
    layout seeds, the same for every method, disjoint from every training seed;
  * at most ``max_steps`` (175) env steps per episode;
  * the policy predicts an H = 4 action chunk from the current observation (image, language,
    proprio) and the first ``execute_steps`` (2) actions are executed before it replans;
  * success = MetaWorld's ``info["success"]`` at any step (the episode stops at the first
    success, which does not change the binary outcome); macro average over tasks;
  * images are rendered exactly as in training: camera, resolution, shadows and the 180
    degree rotation of corner cameras come from the export's manifest.

Environments step in ``workers`` spawned processes (each owns a share of the task's
envs); the main process runs the policy batched over all live envs of the task (padded
to the task's episode count, so the compiled shape never changes). ``workers=0`` steps
the envs in-process.

Outputs in ``out_dir``: ``results.json`` (schema in docs/EVALUATION.md), ``results.md``
(a table laid out like the paper's Table 1) and, with ``video=N``, ``videos/*.gif`` of the
first N episodes of each task: every frame shows the observation and, per horizon h, the
AIMG attention alpha_h (on the visual token grid, row-major, aligned with the rotated
image) as a heat map over it; the baseline variant (no AIMG) gets plain frames.

This module imports no jax at import time: worker processes only load MetaWorld.
"""

from __future__ import annotations

import datetime
import json
import logging
import multiprocessing as mp
import os
import pathlib
import time
import traceback
from collections.abc import Sequence
from typing import Any

import numpy as np

from mw_jax import envs, seeds

log = logging.getLogger(__name__)

RESULTS_SCHEMA_VERSION = 1
PAPER_PROTOCOL = {"episodes": 25, "max_steps": 175, "execute_steps": 2, "action_horizon": 4,
                  "num_denoise_steps": 10}
TABLE_COLUMNS: dict[str, str] = {
    "pick-place": "Pick Place",
    "disassemble": "Disassemble",
    "stick-pull": "Stick Pull",
    "assembly": "Assembly",
    "shelf-place": "Shelf Place",
    "hand-insert": "Hand Insert",
}


# ----------------------------------------------------------------------------- env workers


class EnvGroup:
    """The envs one worker owns for the current task: reset, step a chunk, close."""

    def __init__(self):
        self.envs: dict[int, envs.MetaWorldEnv] = {}
        self.state: dict[int, dict] = {}

    def close(self) -> None:
        for e in self.envs.values():
            e.close()
        self.envs.clear()
        self.state.clear()

    def reset(self, task: str, episodes: Sequence[tuple[int, int]], image_size: int, camera: str,
              shadows: bool, max_steps: int) -> dict[int, dict]:
        """episodes = [(index, seed)] -> {index: {"obs" (39,), "image" uint8 (S,S,3)}}."""
        self.close()
        out = {}
        for idx, seed in episodes:
            env = envs.make_env(task, seed, image_size=image_size, camera=camera, shadows=shadows,
                                max_steps=max_steps)
            obs, _ = env.reset()
            self.envs[idx] = env
            self.state[idx] = {"success": False, "first_success_step": None}
            out[idx] = {"obs": np.asarray(obs, np.float64), "image": env.render_rgb()}
        return out

    def step(self, chunks: dict[int, np.ndarray]) -> dict[int, dict]:
        """{index: actions (k, A)} -> {index: {"obs", "image", "steps", "success",
        "first_success_step", "done"}}; an episode is done at its first success or step limit."""
        out = {}
        for idx, actions in chunks.items():
            env, st = self.envs[idx], self.state[idx]
            done = False
            obs = None
            for a in np.asarray(actions):
                obs, _, terminated, truncated, info = env.step(a)
                if float(info.get("success", 0.0)) > 0 and not st["success"]:
                    st["success"] = True
                    st["first_success_step"] = env.t
                if st["success"] or truncated or terminated:
                    done = True
                    break
            out[idx] = {"obs": np.asarray(obs, np.float64), "image": env.render_rgb(), "steps": env.t,
                        "success": st["success"], "first_success_step": st["first_success_step"],
                        "done": done}
            if done:
                env.close()
                del self.envs[idx]
        return out


def _worker_main(conn) -> None:
    group = EnvGroup()
    try:
        while True:
            cmd, payload = conn.recv()
            if cmd == "close":
                break
            try:
                result = getattr(group, cmd)(**payload)
                conn.send(("ok", result))
            except Exception:  # noqa: BLE001 - reported to the parent
                conn.send(("error", traceback.format_exc()))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        group.close()
        conn.close()


class _LocalWorker:
    def __init__(self):
        self.group = EnvGroup()
        self._result = None

    def send(self, cmd: str, payload: dict) -> None:
        self._result = getattr(self.group, cmd)(**payload)

    def recv(self):
        r, self._result = self._result, None
        return r

    def close(self) -> None:
        self.group.close()


class _ProcessWorker:
    def __init__(self, ctx, index: int):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child,), daemon=True, name=f"mw-eval-env-{index}")
        self.proc.start()
        child.close()

    def send(self, cmd: str, payload: dict) -> None:
        self.conn.send((cmd, payload))

    def recv(self):
        try:
            status, result = self.conn.recv()
        except EOFError:
            raise RuntimeError(f"env worker {self.proc.name} died (exit code {self.proc.exitcode})") from None
        if status == "error":
            raise RuntimeError(f"env worker {self.proc.name} failed:\n{result}")
        return result

    def close(self) -> None:
        try:
            self.conn.send(("close", {}))
        except (BrokenPipeError, OSError):
            pass
        self.proc.join(timeout=10)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout=5)
        self.conn.close()


class EnvPool:
    """``workers`` spawned env processes (0: in-process). Use as a context manager."""

    def __init__(self, workers: int):
        self.num_workers = int(workers)
        if self.num_workers <= 0:
            self.workers = [_LocalWorker()]
        else:
            ctx = mp.get_context("spawn")
            self.workers = [_ProcessWorker(ctx, i) for i in range(self.num_workers)]
        self.owner: dict[int, int] = {}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        for w in self.workers:
            w.close()

    def _scatter(self, cmd: str, per_worker: dict[int, dict]) -> dict[int, dict]:
        for w, payload in per_worker.items():
            self.workers[w].send(cmd, payload)
        out = {}
        for w in per_worker:
            out.update(self.workers[w].recv())
        return out

    def reset(self, task: str, task_seeds: Sequence[int], **env_kwargs) -> dict[int, dict]:
        n = len(self.workers)
        self.owner = {i: i % n for i in range(len(task_seeds))}
        per = {w: {"task": task, "episodes": [(i, s) for i, s in enumerate(task_seeds) if i % n == w],
                   **env_kwargs} for w in range(min(n, len(task_seeds)))}
        return self._scatter("reset", per)

    def step(self, chunks: dict[int, np.ndarray]) -> dict[int, dict]:
        per: dict[int, dict] = {}
        for idx, a in chunks.items():
            per.setdefault(self.owner[idx], {"chunks": {}})["chunks"][idx] = a
        return self._scatter("step", per)


# ----------------------------------------------------------------------------- video


PARTIAL_RESULTS = "results.partial.json"  # the tasks finished so far, while a run is going


def _heat_colors(v: np.ndarray) -> np.ndarray:
    """v in [0, 1] (...,) -> jet-like RGB in [0, 1] (..., 3)."""
    return np.clip(np.stack([1.5 - np.abs(4 * v - 3), 1.5 - np.abs(4 * v - 2), 1.5 - np.abs(4 * v - 1)], -1), 0, 1)


def attention_overlay(image: np.ndarray, alpha: np.ndarray, grid: int, size: int | None = None,
                      strength: float = 0.65) -> np.ndarray:
    """Heat map of one horizon's alpha (N_v,) = (grid*grid) row-major over ``image`` (S,S,3).

    The map is normalised by its maximum, upsampled bilinearly to the image and blended in
    proportion to its value (cold cells stay close to the image). Returns uint8 (size, size, 3).
    """
    from PIL import Image

    size = size or image.shape[0]
    img = np.asarray(Image.fromarray(image).resize((size, size), Image.NEAREST), np.float32) / 255.0
    a = np.asarray(alpha, np.float32).reshape(grid, grid)
    a = a / max(float(a.max()), 1e-12)
    up = np.asarray(Image.fromarray(np.ascontiguousarray(a, np.float32)).resize((size, size), Image.BILINEAR), np.float32)
    up = np.clip(up, 0, 1)[..., None]
    out = img * (1 - strength * up) + _heat_colors(up[..., 0]) * (strength * up)
    return (np.clip(out, 0, 1) * 255).round().astype(np.uint8)


def video_frame(image: np.ndarray, attention: np.ndarray | None, grid: int, caption: str = "",
                num_horizons: int = 0) -> np.ndarray:
    """One video frame: [observation | alpha_1 over it | ... | alpha_H over it] with labels.

    ``attention`` (H_q, N_v), or None: the observation alone (baseline), or, with
    ``num_horizons`` > 0, the observation repeated in the H_q panels without a heat map (the
    final state of an episode, which the policy never attends to) so all frames share a size."""
    from PIL import Image, ImageDraw

    S = image.shape[0]
    size = max(S, 224 // S * S) if S < 224 else S
    plain = np.asarray(Image.fromarray(image).resize((size, size), Image.NEAREST))
    panels = [plain]
    labels = ["obs"]
    if attention is not None:
        for h in range(attention.shape[0]):
            panels.append(attention_overlay(image, attention[h], grid, size))
            labels.append(f"alpha t+{h + 1}")
    else:
        panels += [plain] * num_horizons
        labels += ["(end)"] * num_horizons
    bar = 14
    canvas = Image.new("RGB", (size * len(panels), size + bar), (0, 0, 0))
    draw = ImageDraw.Draw(canvas)
    for i, (p, lab) in enumerate(zip(panels, labels)):
        canvas.paste(Image.fromarray(p), (i * size, bar))
        draw.text((i * size + 3, 1), lab if i or not caption else f"{lab} {caption}", fill=(255, 255, 255))
    return np.asarray(canvas)


def write_video(path: pathlib.Path, frames: Sequence[np.ndarray], fps: float = 10.0, fmt: str = "gif") -> pathlib.Path:
    """Write ``frames`` as a GIF (pillow; no extra dependency) or, if imageio-ffmpeg is
    installed and ``fmt == "mp4"``, an MP4. Returns the written path."""
    path = pathlib.Path(path)
    if not frames or len({f.shape for f in frames}) != 1:
        raise ValueError(f"video frames must be non-empty and share one shape, got {sorted({f.shape for f in frames})}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "mp4":
        try:
            import imageio.v2 as imageio
            import imageio_ffmpeg  # noqa: F401

            path = path.with_suffix(".mp4")
            with imageio.get_writer(path, fps=fps, macro_block_size=1) as w:
                for f in frames:
                    w.append_data(f)
            return path
        except ImportError:
            log.warning("imageio-ffmpeg is not installed: writing GIF instead of MP4")
    from PIL import Image

    path = path.with_suffix(".gif")
    ims = [Image.fromarray(f) for f in frames]
    ims[0].save(path, save_all=True, append_images=ims[1:], duration=int(round(1000 / fps)), loop=0)
    return path


# ----------------------------------------------------------------------------- protocol


def _task_key(seed: int, task: str):
    import jax

    return jax.random.fold_in(jax.random.PRNGKey(seed), envs.TASKS.index(task))


SEED_SETS = ("eval", "train")


def demonstration_seeds(policy, task: str, episodes: int) -> list[int]:
    """The layout seeds of the first ``episodes`` training demonstrations of ``task``.

    Read from the dataset manifest saved in the checkpoint's assets (``dataset.manifest.episodes``).
    Evaluating on them (``seed_set="train"``) asks whether the policy reproduces its own
    demonstrations in closed loop: a fit check, not the paper's protocol.
    """
    from mw_jax.export import ExportError

    ds = dict(policy.manifest.get("dataset") or {})
    eps = (ds.get("manifest") or ds).get("episodes")
    if not eps:
        raise ExportError(f"seed_set='train' needs the training dataset's episode list (assets: "
                          f"dataset.manifest.episodes), which {policy.source} does not have")
    task_seeds = [int(e["seed"]) for e in eps if e.get("task") == task]
    if len(task_seeds) < episodes:
        raise ExportError(f"seed_set='train': the training data of {policy.source} has "
                          f"{len(task_seeds)} demonstrations of {task}, fewer than episodes={episodes}")
    return task_seeds[:episodes]


def task_seed_list(policy, task: str, episodes: int, seed_set: str = "eval") -> list[int]:
    """Layout seeds of one task's episodes: the shared eval seeds, or the demonstrations' seeds."""
    if seed_set == "eval":
        return seeds.eval_seeds(task, episodes)
    if seed_set == "train":
        return demonstration_seeds(policy, task, episodes)
    from mw_jax.export import ExportError

    raise ExportError(f"seed_set must be one of {SEED_SETS}, got {seed_set!r}")


def run_task(policy, pool: EnvPool, task: str, *, episodes: int, max_steps: int, execute_steps: int,
             video: int = 0, video_dir: pathlib.Path | None = None, video_format: str = "gif",
             seed: int = 0, progress: bool = True,
             task_seeds: Sequence[int] | None = None) -> tuple[list[dict], list[str]]:
    """All episodes of one task -> (episode records, written video paths).

    ``task_seeds``: the episodes' layout seeds (default: ``seeds.eval_seeds(task, episodes)``).
    """
    import jax
    from tqdm import tqdm

    task_seeds = seeds.eval_seeds(task, episodes) if task_seeds is None else list(task_seeds)
    manifest = policy.manifest
    first = pool.reset(task, task_seeds, image_size=int(manifest["image_size"]), camera=str(manifest["camera"]),
                       shadows=bool(manifest.get("shadows", False)), max_steps=int(max_steps))
    obs = {i: r["obs"] for i, r in first.items()}
    images = {i: r["image"] for i, r in first.items()}
    records = [{"task": task, "episode": i, "seed": int(s), "success": False, "first_success_step": None,
                "steps": 0} for i, s in enumerate(task_seeds)]
    instruction = envs.instruction(task)
    prev = policy.use_prev_proprio
    grid = policy.cfg.model.visual_grid
    frames: dict[int, list[np.ndarray]] = {i: [] for i in range(min(video, episodes))}
    key = _task_key(seed, task)
    live = sorted(obs)
    n_att = policy.cfg.model.aimg.num_queries if policy.has_attention else 0
    n_success = 0
    calls = 0
    bar = tqdm(total=episodes, desc=f"{task:>12}", unit="ep", disable=not progress, leave=True, dynamic_ncols=True)
    try:
        while live:
            imgs = np.stack([images[i] for i in live])
            prop = envs.proprio_from_obs(np.stack([obs[i] for i in live]), prev=prev)
            actions, attention = policy.act_raw(imgs, instruction, prop, rng=jax.random.fold_in(key, calls),
                                                pad_to=episodes)
            calls += 1
            for j, i in enumerate(live):
                if i in frames:
                    frames[i].append(video_frame(images[i], None if attention is None else attention[j], grid,
                                                 f"{task} seed {records[i]['seed']} t={records[i]['steps']}"))
            chunks = {i: actions[j, :execute_steps] for j, i in enumerate(live)}
            results = pool.step(chunks)
            still = []
            for i in live:
                r = results[i]
                obs[i], images[i] = r["obs"], r["image"]
                rec = records[i]
                rec["steps"] = int(r["steps"])
                rec["success"] = bool(r["success"])
                rec["first_success_step"] = None if r["first_success_step"] is None else int(r["first_success_step"])
                if r["done"]:
                    n_success += rec["success"]
                    bar.update(1)
                    if i in frames:
                        frames[i].append(video_frame(images[i], None, grid,
                                                     f"{task} seed {rec['seed']} t={rec['steps']} "
                                                     f"{'SUCCESS' if rec['success'] else 'fail'}",
                                                     num_horizons=n_att))
                else:
                    still.append(i)
            live = still
            bar.set_postfix(success=f"{n_success}/{episodes - len(live)}", live=len(live))
    finally:
        bar.close()
    paths = []
    if video_dir is not None:
        for i, fr in frames.items():
            if fr:
                p = write_video(video_dir / f"{task}_ep{i:02d}_seed{records[i]['seed']}", fr, fmt=video_format)
                paths.append(str(p))
    return records, paths


def summarize(records: Sequence[dict], tasks: Sequence[str]) -> dict:
    """Per-task success rates (%) and their macro average over the evaluated tasks."""
    per_task = {}
    for t in tasks:
        rs = [r for r in records if r["task"] == t]
        succ = sum(bool(r["success"]) for r in rs)
        steps = [r["first_success_step"] for r in rs if r["success"]]
        per_task[t] = {"episodes": len(rs), "successes": succ,
                       "success_rate": 100.0 * succ / len(rs) if rs else None,
                       "mean_first_success_step": float(np.mean(steps)) if steps else None}
    rates = [v["success_rate"] for v in per_task.values() if v["success_rate"] is not None]
    return {"per_task": per_task, "average": float(np.mean(rates)) if rates else None,
            "num_tasks": len(rates), "all_six_tasks": set(tasks) == set(envs.TASKS)}


def markdown_table(summary: dict, method: str) -> str:
    """The paper's Table 1 layout: Method | Pick Place | ... | Hand Insert | Avg. (success %)."""
    cols = list(TABLE_COLUMNS.values())
    lines = ["| Method | " + " | ".join(cols) + " | Avg. |", "| --- |" + " ---: |" * (len(cols) + 1)]
    cells = []
    for task in TABLE_COLUMNS:
        v = summary["per_task"].get(task)
        cells.append("-" if v is None or v["success_rate"] is None else f"{v['success_rate']:.1f}")
    avg = summary["average"]
    avg_cell = "-" if avg is None else f"{avg:.1f}" + ("" if summary["all_six_tasks"] else "*")
    lines.append(f"| {method} | " + " | ".join(cells) + f" | {avg_cell} |")
    return "\n".join(lines)


def default_out_dir(policy) -> pathlib.Path:
    """``<export>/eval`` for an export; ``<run>/eval/step_<N>`` for a run dir."""
    src = pathlib.Path(policy.source)
    if policy.kind == "run":
        return src / "eval" / f"step_{policy.metadata['step']}"
    return src / "eval"


# protocol keys that may differ between an interrupted run and its resumption
_RESUME_FREE_KEYS = ("tasks", "seed_lists", "paper_protocol", "workers")


def _resumed_tasks(path: pathlib.Path, checkpoint: str, step, protocol: dict) -> tuple[list[dict], dict, list[str]]:
    """(episode records, {task: seconds}, video paths) of the tasks finished in ``path`` (a
    results.partial.json), checked against this run; ([], {}, []) if there is none."""
    from mw_jax.export import ExportError

    if not path.exists():
        log.warning("resume: no %s; evaluating every task", path)
        return [], {}, []
    try:
        part = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ExportError(f"resume: cannot read {path}: {e}") from e
    if part.get("checkpoint") != checkpoint or part.get("step") != step:
        raise ExportError(f"resume: {path} is of checkpoint {part.get('checkpoint')} step {part.get('step')}, "
                          f"this run evaluates {checkpoint} step {step}")
    old = {"seed_set": "eval", **part.get("protocol", {})}  # results written before seed_set existed
    for k in sorted(set(old) | set(protocol)):
        if k not in _RESUME_FREE_KEYS and old.get(k) != protocol.get(k):
            raise ExportError(f"resume: {path} has protocol {k}={old.get(k)!r}, this run {k}={protocol.get(k)!r}")
    done = [t for t in part.get("tasks_done", []) if t in protocol["tasks"]]
    times = {t: part.get("timing", {}).get("per_task_s", {}).get(t) for t in done}
    records = [r for r in part.get("episodes", []) if r.get("task") in times]
    videos = [v for v in part.get("videos", []) if any(pathlib.Path(v).name.startswith(f"{t}_ep") for t in done)]
    log.warning("resume: %d task(s) already done in %s: %s", len(done), path, ", ".join(done) or "none")
    return records, times, videos


def evaluate(policy, *, tasks: Sequence[str] | None = None, episodes: int | None = None,
             max_steps: int | None = None, execute_steps: int | None = None, workers: int | None = None,
             video: int = 0, video_format: str = "gif", out_dir: str | os.PathLike | None = None,
             seed: int = 0, allow_untrained: bool = False, progress: bool = True, print_table: bool = True,
             resume: bool = False, seed_set: str = "eval") -> dict:
    """Run the protocol (module docstring) and write results.json / results.md / videos.

    ``policy``: a :class:`mw_jax.export.LoadedPolicy` or a path for ``load_policy``.
    Unset arguments default to the policy config's ``eval`` section (25 / 175 / 2 in the
    paper's configs) and its trained tasks. ``resume``: take the tasks already finished in
    ``out_dir``'s ``results.partial.json`` (same checkpoint, step and protocol, else an
    :class:`ExportError` naming what differs) and run only the others; every task draws its
    own noise key, so a resumed run gives the episodes an uninterrupted one would.
    ``seed_set="train"`` runs the episodes on the training demonstrations' layout seeds
    (:func:`demonstration_seeds`), a fit check that is not the paper's protocol.
    Returns the results dict (``results.json``).
    """
    from mw_jax.export import ExportError, load_policy

    if not hasattr(policy, "act_raw"):
        policy = load_policy(policy)
    ecfg = policy.cfg.eval
    tasks = list(tasks) if tasks else policy.tasks
    for t in tasks:
        policy.check_task(t, allow_untrained=allow_untrained)
    if len(set(tasks)) != len(tasks):
        raise ExportError(f"tasks repeat: {tasks}")
    episodes = int(episodes or ecfg.episodes)
    max_steps = int(max_steps or ecfg.max_steps)
    execute_steps = int(execute_steps or ecfg.execute_steps)
    workers = int(ecfg.workers if workers is None else workers)
    H = policy.cfg.model.action_horizon
    if not 1 <= execute_steps <= H:
        raise ExportError(f"execute_steps must be in 1..{H} (the action chunk length), got {execute_steps}")
    if episodes < 1 or max_steps < 1:
        raise ExportError("episodes and max_steps must be >= 1")
    seed_lists = {t: task_seed_list(policy, t, episodes, seed_set) for t in tasks}  # refuses bad input
    out = pathlib.Path(out_dir) if out_dir is not None else default_out_dir(policy)
    out.mkdir(parents=True, exist_ok=True)
    video_dir = out / "videos" if video > 0 else None

    protocol = {
        "tasks": tasks, "episodes": episodes, "max_steps": max_steps, "execute_steps": execute_steps,
        "action_horizon": H, "num_denoise_steps": policy.num_denoise_steps,
        "seeds": ("mw_jax.seeds.eval_seeds(task, episodes)" if seed_set == "eval" else
                  "the first `episodes` training demonstrations' seeds of each task (seed_set='train')"),
        "seed_set": seed_set,
        "seed_lists": seed_lists,
        "camera": policy.manifest["camera"], "image_size": int(policy.manifest["image_size"]),
        "shadows": bool(policy.manifest.get("shadows", False)),
        "rotate_180": envs.is_corner_camera(policy.manifest["camera"]),
        "success": "info['success'] at any step; the episode stops at the first success",
        "rng_seed": seed, "workers": workers,
    }
    protocol["paper_protocol"] = (all(protocol[k] == v for k, v in PAPER_PROTOCOL.items())
                                  and set(tasks) == set(envs.TASKS) and seed_set == "eval")
    t0 = time.perf_counter()
    records: list[dict] = []
    videos: list[str] = []
    task_times = {}
    step = policy.metadata.get("step")
    if resume:
        records, task_times, videos = _resumed_tasks(out / PARTIAL_RESULTS, str(policy.source), step, protocol)
    with EnvPool(min(workers, episodes) if workers > 0 else 0) as pool:
        for task in tasks:
            if task in task_times:
                continue
            t = time.perf_counter()
            recs, vids = run_task(policy, pool, task, episodes=episodes, max_steps=max_steps,
                                  execute_steps=execute_steps, video=video, video_dir=video_dir,
                                  video_format=video_format, seed=seed, progress=progress, task_seeds=seed_lists[task])
            task_times[task] = round(time.perf_counter() - t, 2)
            records.extend(recs)
            videos.extend(vids)
            # a run stopped later (timeout, crash) keeps the tasks it finished
            partial = {"schema_version": RESULTS_SCHEMA_VERSION, "checkpoint": str(policy.source),
                       "step": step, "protocol": protocol, "videos": videos, "tasks_done": list(task_times),
                       "episodes": records, "summary": summarize(records, list(task_times)),
                       "timing": {"per_task_s": task_times}}
            tmp = out / (PARTIAL_RESULTS + ".tmp")
            tmp.write_text(json.dumps(partial, indent=2) + "\n")
            os.replace(tmp, out / PARTIAL_RESULTS)
    order = {t: k for k, t in enumerate(tasks)}
    records = sorted((r for r in records if r["task"] in order), key=lambda r: (order[r["task"]], r["episode"]))
    task_times = {t: task_times[t] for t in tasks}
    summary = summarize(records, tasks)
    meta = policy.metadata
    method = f"{policy.name} (step {meta.get('step')})"
    table = markdown_table(summary, method)
    results = {
        "schema_version": RESULTS_SCHEMA_VERSION,
        "checkpoint": str(policy.source),
        "checkpoint_kind": policy.kind,
        "config_name": policy.cfg.name,
        "variant": {"use_aimg": policy.cfg.model.use_aimg, "use_hrc": policy.cfg.model.use_hrc},
        "source": {k: meta.get(k) for k in ("source_run", "step", "dtype", "mw_jax_version", "git_commit")},
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "protocol": protocol,
        "episodes": records,
        "summary": summary,
        "videos": videos,
        "timing": {"total_s": round(time.perf_counter() - t0, 2), "per_task_s": task_times},
    }
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    notes = [
        "",
        f"Success rate (%) over {episodes} episodes per task on "
        + ("`mw_jax.seeds.eval_seeds`; " if seed_set == "eval" else
           "the seeds of the training demonstrations (a fit check, not the paper's protocol); ")
        + f"{max_steps}-step limit; execute {execute_steps} of {H} predicted actions before replanning; "
        f"{policy.num_denoise_steps} denoising steps; camera {protocol['camera']} at "
        f"{protocol['image_size']} px."
        + ("" if protocol["paper_protocol"] else " Not the paper's full protocol (see results.json: protocol)."),
    ]
    if not summary["all_six_tasks"]:
        notes.append(f"\n\\* Avg. over the {summary['num_tasks']} evaluated task(s) only.")
    md = f"# Evaluation of {method}\n\n{table}\n" + "\n".join(notes) + "\n"
    (out / "results.md").write_text(md)
    (out / PARTIAL_RESULTS).unlink(missing_ok=True)
    results["paths"] = {"results_json": str(out / "results.json"), "results_md": str(out / "results.md")}
    if print_table:
        print(table)
        print(f"results: {out / 'results.json'}  table: {out / 'results.md'}")
    return results
