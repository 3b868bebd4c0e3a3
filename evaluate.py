"""Evaluate a MotionWeave export (or training run dir) with the paper's MetaWorld protocol.

  python evaluate.py --checkpoint exports/x [--tasks pick-place,assembly] [--episodes 25]
      [--max-steps 175] [--execute-steps 2] [--video N] [--out DIR] [--workers N] [--resume]
      [--seed-set eval|train]

See docs/EVALUATION.md and mw_jax/evaluation.py. Imports stay inside main(): env worker
processes are spawned and re-import this file.
"""

from __future__ import annotations

import argparse
import os
import sys


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="export dir (mw_jax.export) or training run dir")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step of a run dir (default: latest)")
    ap.add_argument("--tasks", nargs="+", default=None,
                    help="tasks (space or comma separated; default: the tasks the policy was trained on)")
    ap.add_argument("--episodes", type=int, default=None, help="episodes per task (default: config eval.episodes)")
    ap.add_argument("--max-steps", type=int, default=None, help="step limit (default: config eval.max_steps)")
    ap.add_argument("--execute-steps", type=int, default=None,
                    help="actions executed per predicted chunk (default: config eval.execute_steps)")
    ap.add_argument("--denoise-steps", type=int, default=None, help="Euler steps (default: config eval.num_denoise_steps)")
    ap.add_argument("--video", type=int, default=0, metavar="N", help="save the first N episodes of each task")
    ap.add_argument("--video-format", choices=("gif", "mp4"), default="gif",
                    help="mp4 needs imageio-ffmpeg; falls back to gif")
    ap.add_argument("--out", default=None, help="output dir (default: <export>/eval or <run>/eval/step_N)")
    ap.add_argument("--workers", type=int, default=None, help="env worker processes (0: in-process)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the policy's sampling noise")
    ap.add_argument("--seed-set", choices=("eval", "train"), default="eval",
                    help="layout seeds: the shared eval seeds (the protocol), or the training "
                         "demonstrations' seeds (a fit check; not the paper's protocol)")
    ap.add_argument("--allow-untrained-tasks", action="store_true",
                    help="allow MetaWorld tasks the policy was not trained on")
    ap.add_argument("--no-progress", action="store_true", help="no tqdm bars")
    ap.add_argument("--resume", action="store_true",
                    help="keep the tasks finished in <out>/results.partial.json (same checkpoint, step, protocol)")
    args = ap.parse_args(argv)
    if args.tasks:
        args.tasks = [t for item in args.tasks for t in item.split(",") if t]
    return args


def main(argv=None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = parse_args(argv)
    import logging

    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    from mw_jax.evaluation import evaluate
    from mw_jax.export import ExportError, load_policy

    try:
        policy = load_policy(args.checkpoint, step=args.step, num_denoise_steps=args.denoise_steps)
        evaluate(policy, tasks=args.tasks, episodes=args.episodes, max_steps=args.max_steps,
                 execute_steps=args.execute_steps, workers=args.workers, video=args.video,
                 video_format=args.video_format, out_dir=args.out, seed=args.seed,
                 allow_untrained=args.allow_untrained_tasks, progress=not args.no_progress,
                 resume=args.resume, seed_set=args.seed_set)
    except ExportError as e:
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
