"""Train MotionWeave.

    python train.py --config configs/tiny.py --workdir runs/tiny --overwrite
    python train.py --config configs/full.py:aimg_hrc train.steps=20000 --workdir runs/full \
        --init-from /path/to/InternVL3-2B
    python train.py --config configs/full.py --workdir runs/full --resume

Positional ``key=value`` arguments override the config (``model.remat=dots``,
``train.mesh_fsdp=8``); an unknown key is an error. An existing run directory is
refused unless ``--resume`` (continue from its latest complete checkpoint, with the same
data order) or ``--overwrite`` (delete it and start over) is given. When the dataset at
``data.path`` is absent it is generated first (``python -m mw_jax.datagen``), unless
``--no-datagen``. ``--fake-data`` trains on ``policy.fake_batch`` (tests, benchmarks).

SIGTERM or SIGINT (``timeout``, a preemption, Ctrl-C) during training stops the run after
the current step with a checkpoint at that step, and train.py exits 128 + the signal number
(143, 130); a second signal kills it at once. ``--resume`` continues from that step.
See docs/TRAINING.md.
"""

from __future__ import annotations

import argparse
import inspect
import json
import logging
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import threading
import time

REPO_ROOT = pathlib.Path(__file__).resolve().parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

log = logging.getLogger("train")

RUN_DIR_MARKERS = ("config.json", "checkpoints", "metrics.jsonl")


class UsageError(SystemExit):
    """Exit with status 2 and a one-line message (argparse style)."""

    def __init__(self, message: str):
        print(f"train.py: error: {message}", file=sys.stderr)
        super().__init__(2)
        self.message = message


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, help="configs/<name>.py[:variant]")
    p.add_argument("overrides", nargs="*", help="config overrides key=value")
    p.add_argument("--workdir", required=True, help="run directory, e.g. runs/<name>")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue the run in --workdir")
    g.add_argument("--overwrite", action="store_true", help="delete --workdir and start over")
    p.add_argument("--init-from", metavar="HF_DIR", help="initialise the VLM from an InternVL checkpoint")
    p.add_argument("--fake-data", action="store_true", help="train on policy.fake_batch (no dataset)")
    p.add_argument("--no-datagen", action="store_true", help="fail instead of generating a missing dataset")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    return p.parse_args(argv)


# ----------------------------------------------------------------------------- run directory


def prepare_workdir(workdir: pathlib.Path, resume: bool, overwrite: bool) -> None:
    exists = workdir.exists() and any(workdir.iterdir())
    if not exists or resume:
        return
    if not overwrite:
        raise UsageError(
            f"run directory {workdir} already exists: pass --resume to continue it or "
            "--overwrite to delete it and start over"
        )
    if not any((workdir / m).exists() for m in RUN_DIR_MARKERS):
        raise UsageError(f"{workdir} is not empty and does not look like a run directory "
                         f"(none of {', '.join(RUN_DIR_MARKERS)}); refusing to --overwrite it")
    shutil.rmtree(workdir)


# model settings that change the program but not the parameters: a resume may change them
PARAM_NEUTRAL_KEYS = ("model.scan_unroll", "model.dit.scan_unroll", "model.euler_unroll")


def check_resume_config(workdir: pathlib.Path, cfg_dict: dict) -> None:
    path = workdir / "config.json"
    if not path.exists():
        return
    old = json.loads(path.read_text())
    diffs, added = {}, []  # {dotted key: "old -> new"}; settings newer than the run

    def walk(a, b, pre):
        for k in sorted(set(a) | set(b)):
            va, vb = a.get(k), b.get(k)
            if isinstance(va, dict) and isinstance(vb, dict):
                walk(va, vb, f"{pre}{k}.")
            elif k not in a:  # a setting newer than the run: it gets its default
                added.append(f"{pre}{k}={vb!r}")
            elif va != vb:
                diffs[pre + k] = f"{va!r} -> {vb!r}"

    walk(old, cfg_dict, "")
    if added:
        log.warning("the run's config.json predates these settings; resuming with them at: %s", "; ".join(added))
    structural = [f"{k}: {d}" for k, d in diffs.items()
                  if k.startswith(("model.", "data.", "loss.")) and k not in PARAM_NEUTRAL_KEYS]
    if structural:
        raise UsageError("--resume with a different model/data/loss config than the run's "
                         f"config.json: {'; '.join(structural)}")
    if diffs:
        log.warning("resuming with changed settings: %s", "; ".join(f"{k}: {d}" for k, d in diffs.items()))


def restore_mismatch(workdir: pathlib.Path, step: int, cfg, error: Exception) -> str:
    """The message for a checkpoint that does not restore into the config's state: the
    parameter keys and shapes that differ (mw_jax.export.check_params_match), else orbax's
    own first line."""
    from mw_jax import checkpoint
    from mw_jax.export import ExportError, check_params_match, param_shapes

    where = f"{checkpoint.checkpoint_dir(workdir)} step {step}"
    try:
        check_params_match(cfg, param_shapes(checkpoint.load_param_metadata(workdir, step)), where)
    except ExportError as e:
        return f"cannot resume: {e}"
    first = (str(error).strip().splitlines() or [type(error).__name__])[0]
    return f"cannot resume from {where}: {first}"


# ----------------------------------------------------------------------------- data


def dataset_present(path: pathlib.Path) -> bool:
    """A complete dataset (datagen writes ``complete: true`` into the manifest last)."""
    try:
        return bool(json.loads((path / "manifest.json").read_text()).get("complete"))
    except (OSError, ValueError):
        return False


def generate_dataset(config_spec: str, overrides: list[str], path: pathlib.Path) -> None:
    """Run ``python -m mw_jax.datagen`` (resumes a partial dataset)."""
    import os

    cmd = [sys.executable, "-m", "mw_jax.datagen", "--config", config_spec, *overrides]
    print(f"dataset {path} not found or incomplete: generating it with "
          f"`python {' '.join(cmd[1:])}`", file=sys.stderr)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH")) if p)
    t = time.perf_counter()
    r = subprocess.run(cmd, env=env)
    if r.returncode != 0:
        raise SystemExit(f"train.py: error: dataset generation failed (exit {r.returncode})")
    if not dataset_present(path):
        raise SystemExit(f"train.py: error: dataset generation finished but {path} is not complete")
    print(f"dataset generated in {time.perf_counter() - t:.0f} s", file=sys.stderr)


def make_data_source(cfg, data_path: pathlib.Path, shard_index: int, shard_count: int):
    """(DataSource, assets) for the dataset at ``data_path``; this host's shard of each batch.

    The loader's stream is a function of (train.seed, epoch) only, so a resumed run asks
    for it from the saved position (``start_step`` when the loader offers it; otherwise
    the batches before it are drawn and dropped).
    """
    from mw_jax import dataset as ds_lib
    from mw_jax import training

    dataset = ds_lib.MetaWorldDataset(str(data_path))
    params = inspect.signature(ds_lib.make_loader).parameters
    start_kw = next((k for k in ("start_step", "start") if k in params), None)

    def make_iterator(start):
        kwargs = dict(batch_size=cfg.train.batch_size // shard_count, seed=cfg.train.seed,
                      shard_index=shard_index, shard_count=shard_count)
        if start_kw is not None and start is not None:
            kwargs[start_kw] = start
        return iter(ds_lib.make_loader(dataset, cfg, **kwargs))

    assets = {"norm_stats": getattr(dataset, "norm_stats", None),
              "dataset": {"path": str(data_path), "num_samples": len(dataset),
                          "manifest": getattr(dataset, "manifest", None)}}
    return training.LoaderData(make_iterator, supports_start=start_kw is not None), assets


# ----------------------------------------------------------------------------- graceful stop


class GracefulStop:
    """SIGTERM/SIGINT -> a request to stop after the current step (``train_loop(should_stop=...)``).

    The first signal sets :attr:`signum`, writes one line to stderr and puts both signals'
    default action (terminate) back, so a second one kills the process at once. Use as a
    context manager around training: it installs the handlers on entry (main thread only) and
    restores the previous ones on exit. A signal the process inherited as ignored stays
    ignored (as Python does for SIGINT).
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    def __call__(self) -> bool:
        return self.signum is not None

    def _handle(self, signum, frame) -> None:
        self.signum = signum
        for s in self._previous:
            signal.signal(s, signal.SIG_DFL)
        # os.write, not print: the handler may run while the main thread is inside a write to sys.stderr
        os.write(2, (f"train.py: {signal.Signals(signum).name}: saving a checkpoint after the "
                     "current step, then stopping (send it again to exit at once, unsaved)\n").encode())

    def __enter__(self) -> GracefulStop:
        if threading.current_thread() is not threading.main_thread():
            return self  # signal.signal works in the main thread only; nothing installed
        for s in self.SIGNALS:
            previous = signal.getsignal(s)
            if previous is signal.SIG_IGN:
                continue
            self._previous[s] = previous
            signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, previous in self._previous.items():
            signal.signal(s, previous)
        self._previous.clear()


# ----------------------------------------------------------------------------- main


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    for name in ("train", "mw_jax"):
        logging.getLogger(name).setLevel(logging.INFO)
    args = parse_args(argv)

    from mw_jax.config import ConfigError, load_config, to_dict

    try:
        cfg = load_config(args.config, args.overrides)
    except ConfigError as e:
        raise UsageError(str(e)) from None
    workdir = pathlib.Path(args.workdir)
    prepare_workdir(workdir, args.resume, args.overwrite)
    if args.resume:
        check_resume_config(workdir, to_dict(cfg))

    data_path = pathlib.Path(cfg.data.path)  # relative to the working directory, as datagen's
    if not args.fake_data and not dataset_present(data_path):
        if args.no_datagen:
            raise UsageError(f"dataset not found at {data_path}: generate it with "
                             f"`python -m mw_jax.datagen --config {args.config}` (or drop --no-datagen)")
        generate_dataset(args.config, list(args.overrides), data_path)

    from mw_jax import sharding as shd

    shd.maybe_initialize_distributed()

    import jax

    from mw_jax import checkpoint, training
    from mw_jax.policy import MotionWeavePolicy

    if args.init_from:
        from mw_jax import weights

        cfg, vlm_params = weights.load_internvl(args.init_from, base=cfg)
        if cfg.data.tokenizer == "offline":
            # the checkpoint's vocabulary and <IMG_CONTEXT> id come with its own tokenizer
            from mw_jax.config import apply_overrides

            cfg = apply_overrides(cfg, {"data.tokenizer": str(args.init_from)})
            log.info("tokenizer: %s (from --init-from)", args.init_from)
    policy = MotionWeavePolicy(cfg)
    try:  # the mesh and the batch against the devices present: the message names the setting
        mesh = shd.mesh_from_config(cfg.train)
        shd.check_batch_size(cfg.train.batch_size, mesh)
    except shd.ShardingError as e:
        raise UsageError(str(e)) from None
    shard_index, shard_count = shd.host_data_shard()
    log.info("mesh %s on %d devices (%s); host data shard %d/%d", dict(mesh.shape), mesh.size,
             jax.devices()[0].device_kind, shard_index, shard_count)

    if args.fake_data:
        data = training.FakeData(policy, cfg.train.batch_size, cfg.train.seed, shard_index, shard_count)
        assets = {"dataset": {"fake": True}}
    else:
        from mw_jax.dataset import DatasetError

        try:
            data, assets = make_data_source(cfg, data_path, shard_index, shard_count)
        except (DatasetError, ValueError) as e:
            raise UsageError(str(e)) from None
    from mw_jax.export import git_commit

    assets = {"config": to_dict(cfg), "git_commit": git_commit(), **assets}

    ts = training.make_train_step(policy, cfg, mesh)
    ckpt = checkpoint.Checkpointer(workdir, save_every=cfg.train.save_every,
                                   keep=cfg.train.keep_checkpoints)
    latest = ckpt.latest_step() if args.resume else None
    if latest is not None:
        try:
            state, data_position = ckpt.restore(ts.abstract_saved_state(), latest)
        except ValueError as e:  # orbax: the saved tree is not the config's
            raise UsageError(restore_mismatch(workdir, latest, cfg, e)) from None
        state = ts.from_saved(state)  # train.state_layout; checkpoints hold the policy's layout
        log.info("resumed from %s at step %d (data position %d)", ckpt.directory, latest, data_position)
        training.truncate_metrics(workdir, latest)
    else:
        if args.resume:
            log.info("--resume: no complete checkpoint in %s; starting from scratch", ckpt.directory)
        rng = jax.random.PRNGKey(cfg.train.seed)
        state = ts.init(rng)
        if args.init_from:  # random heads, pretrained VLM; free the random state first
            params, rng = jax.device_get(ts.to_saved(state).params), state.rng
            del state
            params = weights.merge_into_policy(params, vlm_params)
            del vlm_params
            state = ts.init_from_params(params, rng)
            del params
        data_position = 0
    workdir.mkdir(parents=True, exist_ok=True)
    if jax.process_index() == 0:
        (workdir / "config.json").write_text(json.dumps(to_dict(cfg), indent=2) + "\n")

    try:
        with GracefulStop() as stop:  # every host handles its own signal; train_loop agrees on the step
            state = training.train_loop(ts, state, data, cfg, workdir=workdir, checkpointer=ckpt,
                                        assets=assets, data_position=data_position,
                                        progress=not args.no_progress, should_stop=stop)
    except training.NonFiniteError as e:
        ckpt.close()
        print(f"train.py: error: {e}", file=sys.stderr)
        return 1
    steps = ckpt.all_steps()
    ckpt.close()
    final = int(jax.device_get(state.step))
    if final < cfg.train.steps:  # only a stop request ends train_loop early
        # on several hosts, one that got no signal stops with the others (and exits as for SIGTERM)
        signum = stop.signum or signal.SIGTERM
        why = signal.Signals(signum).name if stop() else "another process's stop request"
        print(f"stopped: {why} at step {final} of {cfg.train.steps}, not finished; saved checkpoint "
              f"{final} in {ckpt.directory} (steps {steps}); continue with --resume", file=sys.stderr)
        return 128 + signum
    records = training.read_metrics(workdir)
    if records:
        first, last = records[0], records[-1]
        print(f"done: step {last['step']}, loss {first['loss']:.4f} (step {first['step']}) -> "
              f"{last['loss']:.4f}; checkpoints in {ckpt.directory} (steps {steps})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
