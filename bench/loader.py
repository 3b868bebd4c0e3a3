"""The training loader's throughput on this host, beside the train step's consumption.

    python bench/loader.py [--config full] [--batch 16] [--data DIR] [--step-ms 183.3] [--json PATH]
    python bench/loader.py --config tiny --data /tmp/mw_tiny data.episode_length=12

The loader (``mw_jax.dataset.make_loader``: memory-mapped frames, the pooled arm masks, the
action chunks, a prefetching thread) reads a dataset that ``mw_jax.datagen`` wrote. Unless
``--data`` names a complete one, this script first generates a small one with the config's
data settings (image size, mask resolution, camera) but only ``--tasks`` tasks,
``--episodes-per-task`` episodes and ``--episode-length`` steps, in ``--data`` (default a
directory under /tmp; datagen resumes, so a second run reuses it). The prompt is a fixed
``--prompt-tokens`` ids: the tokenizer (InternVL's, for the full config) is not needed to time
the loader, and the prompt's ids are cached per instruction anyway.

A sample is ``--batches`` batches drawn after two warm-up batches, as samples/s; the figure is
the median of ``--repeats`` samples. With ``--step-ms`` (a train step's time at the same
global batch) it prints the step's consumption (batch / step time) and the loader's multiple
of it, issue #7's "the loader >= 3x the step's consumption". The suite (bench/suite.sh) runs
it after the train step and puts the ratio to the step's back-to-back rate in its table.
Last: a table with the host's CPU count.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import statistics
import sys
import tempfile
import time

import numpy as np

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))


def dataset_config(config: str, data: str, tasks: int, episodes_per_task: int, episode_length: int,
                   overrides: list[str]):
    """The config with a small dataset's settings at ``data`` (its first ``tasks`` tasks)."""
    from mw_jax.config import load_config

    base = load_config(config, overrides)
    if not 1 <= tasks <= len(base.data.tasks):
        raise SystemExit(f"loader: --tasks {tasks}: the config {config!r} has {len(base.data.tasks)} tasks")
    picked = ",".join(base.data.tasks[:tasks])
    return load_config(config, [f"data.path={data}", f"data.tasks={picked}",
                                f"data.episodes_per_task={episodes_per_task}",
                                f"data.episode_length={episode_length}", *overrides])


def measure(cfg, batch: int, batches: int, repeats: int, prompt_tokens: int = 32) -> dict:
    """Samples/s of ``make_loader`` over ``cfg.data.path``: ``repeats`` samples of ``batches``
    batches each, after two warm-up batches."""
    from mw_jax.dataset import MetaWorldDataset, make_loader

    ds = MetaWorldDataset(cfg.data.path)
    ids = np.arange(prompt_tokens, dtype=np.int32)
    it = make_loader(ds, cfg, batch, seed=0, prompt_fn=lambda s: (ids, np.ones(prompt_tokens, bool)))
    first = next(it)
    next(it)
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(batches):
            next(it)
        rates.append(batches * batch / (time.perf_counter() - t))
    return {"samples_per_s": statistics.median(rates), "samples_per_s_all": rates,
            "batch": batch, "batches": batches, "image_size": ds.image_size,
            "mask_resolution": ds.mask_resolution, "episodes": len(ds.episodes),
            "batch_bytes": int(sum(np.asarray(v).nbytes for v in first.values()))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="full")
    ap.add_argument("--batch", type=int, default=16, help="samples a batch (the global batch on one host)")
    ap.add_argument("--data", default=None, help="a dataset directory (generated there if not complete)")
    ap.add_argument("--tasks", type=int, default=2)
    ap.add_argument("--episodes-per-task", type=int, default=1)
    ap.add_argument("--episode-length", type=int, default=40)
    ap.add_argument("--batches", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--prompt-tokens", type=int, default=32)
    ap.add_argument("--step-ms", type=float, default=None, help="a train step's time at --batch, for the ratio")
    ap.add_argument("--json", default=None)
    ap.add_argument("overrides", nargs="*", help="key=value config overrides")
    args = ap.parse_args(argv)
    if args.batch < 1 or args.batches < 1 or args.repeats < 1:
        ap.error("--batch, --batches and --repeats must be >= 1")

    from mw_jax import datagen

    name = pathlib.Path(args.config).stem
    data = args.data or os.path.join(tempfile.gettempdir(), f"mw_jax_loader_{name}")
    cfg = dataset_config(args.config, data, args.tasks, args.episodes_per_task, args.episode_length,
                         args.overrides)
    t = time.perf_counter()
    manifest = datagen.generate(cfg, progress=sys.stderr.isatty())
    gen_s = time.perf_counter() - t
    print(f"dataset {data}: {len(manifest['episodes'])} episodes, {cfg.data.image_size} px "
          f"({'generated' if manifest['ran_this_call']['episodes'] else 'reused'} in {gen_s:.1f} s)",
          flush=True)
    r = measure(cfg, args.batch, args.batches, args.repeats, args.prompt_tokens)
    r.update({"config": name, "data": data, "generate_s": gen_s, "cpus": os.cpu_count(),
              "host": platform.node(), "python": platform.python_version()})
    if args.step_ms:
        r["step_ms"] = args.step_ms
        r["consumption_samples_per_s"] = args.batch / (args.step_ms / 1e3)
        r["multiple_of_consumption"] = r["samples_per_s"] / r["consumption_samples_per_s"]
    print()
    print(f"host: {os.cpu_count()} CPUs; python {platform.python_version()}; config {name}; "
          f"{r['episodes']} episodes at {r['image_size']} px, masks {r['mask_resolution']}^2; median of "
          f"{args.repeats} samples of {args.batches} batches")
    print("| batch | MB a batch | samples/s | all samples/s | step ms | step's samples/s | loader / step |")
    print("|---:|---:|---:|---|---:|---:|---:|")
    ratio = (f"{r['step_ms']:.1f} | {r['consumption_samples_per_s']:.1f} | {r['multiple_of_consumption']:.0f}x"
             if args.step_ms else "- | - | -")
    print(f"| {args.batch} | {r['batch_bytes'] / 1e6:.2f} | {r['samples_per_s']:.0f} | "
          + ", ".join(f"{x:.0f}" for x in r["samples_per_s_all"]) + f" | {ratio} |")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
