"""Open-loop fit of a trained policy on its own training frames.

For frames drawn from the training dataset, the policy samples a 4-step chunk from the
recorded observation (image, instruction, raw proprio) and the chunk is compared with the
recorded expert actions a_t..a_{t+3} (the loader's end-of-episode rule: the last action
repeats). Two reference predictors on the same frames put the error in scale:

* ``task mean``: the mean action of the task's demonstrations, for every step;
* ``hold a_{t-1}``: the expert's previous action repeated over the chunk (zeros at t = 0),
  which knows the demonstration and so is a strong baseline for smooth motion.

A policy that fits its demonstrations sits well under both. The closed-loop fit check
(``evaluate.py --seed-set train``) and this open-loop one together say whether failures
come from the fit or from compounding errors in closed loop.

    python scripts/open_loop.py runs/ablation_cpu_5k/baseline --step 5000 --frames 256

Prints a table (mean squared error per action dimension, averaged over the chunk; the
gripper separately) per task and over all, and writes it as JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Sequence

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from mw_jax.dataset import action_chunk as chunk_targets  # noqa: E402  (the loader's target: a_t..a_t+H-1)


def hold_previous(actions: np.ndarray, t: int, horizon: int) -> np.ndarray:
    """The expert's a_{t-1} repeated over the chunk (zeros at t = 0): (horizon, A)."""
    prev = actions[t - 1] if t > 0 else np.zeros_like(actions[0])
    return np.repeat(prev[None], horizon, axis=0)


def errors(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """pred, target (N, H, A) -> mean squared error over xyz (dims 0..2), the gripper (dim 3),
    all dims, and of the first action alone."""
    d2 = (np.asarray(pred, np.float64) - np.asarray(target, np.float64)) ** 2
    return {"mse": float(d2.mean()), "mse_xyz": float(d2[..., :3].mean()), "mse_gripper": float(d2[..., 3].mean()),
            "mse_first": float(d2[:, 0].mean())}


def pick_frames(dataset, tasks: Sequence[str], per_task: int, seed: int) -> dict[str, list[tuple[int, int]]]:
    """{task: [(episode, t)]}: ``per_task`` frames drawn uniformly (seeded) from the task's episodes."""
    rng = np.random.default_rng(seed)
    out = {}
    for task in tasks:
        eps = [i for i, e in enumerate(dataset.episodes) if e["task"] == task]
        if not eps:
            raise SystemExit(f"open_loop: the dataset at {dataset.path} has no episodes of {task!r}")
        pool = [(ep, t) for ep in eps for t in range(dataset.episodes[ep]["length"])]
        idx = rng.choice(len(pool), size=min(per_task, len(pool)), replace=False)
        out[task] = [pool[i] for i in sorted(idx)]
    return out


def evaluate_open_loop(policy, dataset, frames: dict[str, list[tuple[int, int]]], batch: int = 32,
                       seed: int = 0, samples: int = 1) -> dict[str, dict[str, dict[str, float]]]:
    """{task: {"policy"|"task mean"|"hold a_{t-1}": errors}} and "all" pooled over tasks.

    With ``samples`` > 1 the policy draws that many chunks per frame (independent noise): "policy"
    scores the first draw, as the evaluation acts, and "policy, mean of K" their average, which
    removes the sampling spread and leaves the bias of the learned distribution.
    """
    H = policy.cfg.model.action_horizon
    P = policy.cfg.model.proprio_dim
    preds, avgs, targets, means, holds = {}, {}, {}, {}, {}
    calls = 0
    for task, items in frames.items():
        task_actions = np.concatenate([dataset.arrays(i)["actions"] for i, e in enumerate(dataset.episodes)
                                       if e["task"] == task])
        mean_action = task_actions.mean(0)
        tp, ta, tt, th = [], [], [], []
        for s in range(0, len(items), batch):
            part = items[s:s + batch]
            images = np.stack([dataset.image(ep, t) for ep, t in part])
            proprio = np.stack([dataset.arrays(ep)["proprio"][t, :P] for ep, t in part])
            instr = [dataset.episodes[ep]["instruction"] for ep, _ in part]
            draws = []
            for _ in range(samples):
                actions, _ = policy.act_raw(images, instr, proprio, rng=seed * 100003 + calls, pad_to=batch)
                calls += 1
                draws.append(actions[:, :H])
            tp.append(draws[0])
            ta.append(np.mean(draws, axis=0))
            tt.extend(chunk_targets(dataset.arrays(ep)["actions"], t, H) for ep, t in part)
            th.extend(hold_previous(dataset.arrays(ep)["actions"], t, H) for ep, t in part)
        preds[task], avgs[task], targets[task] = np.concatenate(tp), np.concatenate(ta), np.stack(tt)
        holds[task] = np.stack(th)
        means[task] = np.broadcast_to(mean_action, targets[task].shape)
    for d in (preds, avgs, targets, means, holds):
        d["all"] = np.concatenate([d[t] for t in frames])
    out = {}
    for name in targets:
        row = {"policy": errors(preds[name], targets[name])}
        if samples > 1:
            row[f"policy, mean of {samples}"] = errors(avgs[name], targets[name])
        row["task mean"] = errors(means[name], targets[name])
        row["hold a_{t-1}"] = errors(holds[name], targets[name])
        out[name] = row
    return out


def table(result: dict) -> str:
    rows = ["| task | predictor | MSE | MSE xyz | MSE gripper | MSE first action |", "|---|---|---:|---:|---:|---:|"]
    for task, preds in result.items():
        for name, e in preds.items():
            rows.append(f"| {task} | {name} | {e['mse']:.4f} | {e['mse_xyz']:.4f} | {e['mse_gripper']:.4f} | "
                        f"{e['mse_first']:.4f} |")
    return "\n".join(rows)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="training run dir or export dir")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step of a run dir (default: latest)")
    ap.add_argument("--data", default=None, help="dataset dir (default: the one recorded in the checkpoint)")
    ap.add_argument("--frames", type=int, default=256, help="frames per task (default 256)")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--samples", type=int, default=1,
                    help="chunks drawn per frame; > 1 adds the score of their mean (default 1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tasks", default=None, help="comma-separated (default: the policy's tasks)")
    ap.add_argument("--json", default=None, help="write the result here")
    args = ap.parse_args(argv)
    if args.samples < 1:
        print(f"open_loop: error: --samples must be >= 1, got {args.samples}", file=sys.stderr)
        return 2

    from mw_jax import export
    from mw_jax.dataset import DatasetError, MetaWorldDataset

    try:
        policy = export.load_policy(args.checkpoint, step=args.step)
    except export.ExportError as e:
        print(f"open_loop: error: {e}", file=sys.stderr)
        return 2
    data = args.data or (policy.manifest.get("dataset") or {}).get("path")
    if not data:
        print(f"open_loop: error: {args.checkpoint} records no dataset path; pass --data", file=sys.stderr)
        return 2
    try:
        dataset = MetaWorldDataset(data)
    except DatasetError as e:
        print(f"open_loop: error: {e}", file=sys.stderr)
        return 2
    if dataset.image_size != policy.image_size or dataset.camera != policy.camera:
        print(f"open_loop: error: dataset {data} has {dataset.camera} at {dataset.image_size} px, the policy "
              f"was trained on {policy.camera} at {policy.image_size} px", file=sys.stderr)
        return 2
    tasks = args.tasks.split(",") if args.tasks else policy.tasks
    frames = pick_frames(dataset, tasks, args.frames, args.seed)
    result = evaluate_open_loop(policy, dataset, frames, batch=args.batch, seed=args.seed, samples=args.samples)
    print(f"{policy.name}: step {policy.metadata.get('step')}, {sum(map(len, frames.values()))} training frames "
          f"of {data}, {policy.cfg.model.action_horizon}-step chunks, "
          f"{policy.num_denoise_steps} denoising steps")
    print(table(result))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps({"checkpoint": str(args.checkpoint), "step": policy.metadata.get("step"),
                                                       "frames_per_task": args.frames, "samples": args.samples,
                                                       "data": str(data),
                                                       "result": result}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
