"""Arm-mask throughput: JAX ray caster (mw_jax.masks) vs MuJoCo's OpenGL segmentation.

GPU host (what the table in docs/DATA.md asks for):
    MUJOCO_GL=egl python bench/masks.py --rays 64,224 --batch 256,32
CPU smoke run (small sizes):
    MUJOCO_GL=egl python bench/masks.py --rays 32 --batch 8 --frames 8
Optional loader throughput on a generated dataset:
    ... --loader data/metaworld_tiny --config tiny

Prints, last, one table row per ray resolution: device, rays, batch, compile s, ray-cast
masks/s, GL masks/s (same machine), full-resolution IoU and 16x16-grid IoU of the ray
caster vs GL, and an estimate of the full dataset generation time (6 tasks x 25 episodes
x 176 frames; episodes on CPU workers, masks on this device).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
warnings.filterwarnings("ignore")

import numpy as np  # noqa: E402


def collect_states(task: str, n: int, seed: int = 1_000_000):
    """n states along expert trajectories (175 steps each, restarting as needed)."""
    from mw_jax import envs

    env = envs.make_env(task, seed, image_size=16, max_steps=175)
    pol = envs.expert_policy(task)
    keys = ("qpos", "mocap_pos", "mocap_quat", "site_xpos", "qvel")
    rec = {k: [] for k in keys}
    obs, _ = env.reset()
    while len(rec["qpos"]) < n:
        obs, _, _, trunc, _ = env.step(pol.get_action(obs))
        for k in keys:
            rec[k].append(getattr(env.data, k).copy())
        if trunc:
            obs, _ = env.reset()
    out = {k: np.stack(v) for k, v in rec.items()}
    return env, out


def gl_masks(env, st, size: int, camera: str):
    import mujoco

    from mw_jax import masks

    m, d = env.model, env.data
    r = mujoco.Renderer(m, size, size)
    out = []
    try:
        masks.gl_arm_mask(m, d, camera, size, renderer=r)  # warm-up
        t = time.perf_counter()
        for i in range(len(st["qpos"])):
            d.qpos[:], d.qvel[:] = st["qpos"][i], st["qvel"][i]
            d.mocap_pos[:], d.mocap_quat[:] = st["mocap_pos"][i], st["mocap_quat"][i]
            mujoco.mj_forward(m, d)
            d.site_xpos[:] = st["site_xpos"][i]
            out.append(masks.gl_arm_mask(m, d, camera, size, renderer=r))
        dt = time.perf_counter() - t
    finally:
        r.close()
    return np.stack(out), len(out) / dt


def episode_seconds(task: str, image_size: int, length: int, measured: int = 40) -> float:
    """Seconds for one recorded expert episode of ``length`` steps (``measured`` steps
    with rendering timed, scaled)."""
    from mw_jax import envs

    env = envs.make_env(task, 1_000_000, image_size=image_size, max_steps=length)
    pol = envs.expert_policy(task)
    try:
        obs, _ = env.reset()
        env.render_rgb()
        t = time.perf_counter()
        for _ in range(measured):
            obs, *_ = env.step(pol.get_action(obs))
            env.render_rgb()
        return (time.perf_counter() - t) / measured * (length + 1)
    finally:
        env.close()


def print_table(rows):
    print("\n| device | rays | batch | triangle terms | compile s | ray-cast masks/s | GL masks/s | IoU full | IoU 16x16 | full datagen est. min |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for d, R, B, p, c, r, g, f, gr, e in rows:
        print(f"| {d} | {R}x{R} | {B} | {p} | {c:.1f} | {r:.1f} | {g:.1f} | {f:.4f} | {gr:.4f} | {e:.1f} |")
    sys.stdout.flush()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rays", default="64,224")
    ap.add_argument("--batch", default="256,32", help="frames per jitted call, per --rays entry")
    ap.add_argument("--frames", type=int, default=0, help="frames timed (default: 2 x batch)")
    ap.add_argument("--task", default="pick-place")
    ap.add_argument("--camera", default="corner4")
    ap.add_argument("--mesh-cell", default="0", help="0 = full meshes, 'auto' or metres")
    ap.add_argument("--kinematics", default="jax", choices=["jax", "mjx"])
    ap.add_argument("--precompute", default="auto",
                    help="triangle terms before the chunk scan: auto (the renderer's default: on "
                         "for accelerators), 0, 1, or 0,1 for both (ArmMaskRenderer precompute_triangles)")
    ap.add_argument("--no-gl", action="store_true")
    ap.add_argument("--episode-image-size", type=int, default=224)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--loader", default=None, help="dataset path: also time the loader")
    ap.add_argument("--config", default="tiny", help="config for --loader")
    args = ap.parse_args()

    import jax

    from mw_jax import masks

    dev = jax.devices()[0]
    device = f"{jax.default_backend()}:{getattr(dev, 'device_kind', str(dev))}"
    rays = [int(x) for x in args.rays.split(",")]
    batches = [int(x) for x in args.batch.split(",")]
    batches += [batches[-1]] * (len(rays) - len(batches))
    cell = args.mesh_cell if args.mesh_cell == "auto" else float(args.mesh_cell)
    rows = []
    ep_s = episode_seconds(args.task, args.episode_image_size, 175)
    print(f"one 175-step expert episode with {args.episode_image_size}px RGB: {ep_s:.2f} s (CPU, "
          f"estimated from 40 steps)", flush=True)
    modes = [None if m == "auto" else bool(int(m)) for m in args.precompute.split(",")]
    for R, B in zip(rays, batches):
        n = args.frames or 2 * B
        env, st = collect_states(args.task, n)  # one set of states and one GL reference per size
        kw = dict(mocap_pos=st["mocap_pos"], mocap_quat=st["mocap_quat"], body_pos=env.model.body_pos,
                  body_quat=env.model.body_quat, site_xpos=st["site_xpos"])
        ref, gl_ps = None, float("nan")
        if not args.no_gl:
            try:
                ref, gl_ps = gl_masks(env, st, R, args.camera)
            except Exception as e:  # noqa: BLE001
                print(f"GL segmentation unavailable: {e!r}")
        for pre in modes:
            t0 = time.perf_counter()
            ren = masks.ArmMaskRenderer(env.model, args.camera, R, batch_size=B, mesh_cell=cell,
                                        kinematics=args.kinematics, precompute_triangles=pre)
            terms = "precomputed" if ren.precompute_triangles else "fused"
            print(f"rays {R}, batch {B}, triangle terms {terms}: {ren.num_triangles} triangles in chunks "
                  f"of {ren.chunk}; compiling + first batch", flush=True)
            ren.render(st["qpos"][:B], **{k: (v[:B] if k in ("mocap_pos", "mocap_quat", "site_xpos") else v)
                                          for k, v in kw.items()})
            compile_s = time.perf_counter() - t0
            t = time.perf_counter()
            got = ren.render(st["qpos"], **kw)
            ray_ps = n / (time.perf_counter() - t)
            # lowered again only for its size, after the timings (it is not the jit's cached program)
            hlo_mchars = len(ren.lower().as_text()) / 1e6
            print(f"rays {R}: {ray_ps:.1f} masks/s (batch {B}, {ren.num_triangles}, chunk {ren.chunk}; "
                  f"StableHLO {hlo_mchars:.2f}M chars)", flush=True)
            full = grid = float("nan")
            if ref is not None:
                full = masks.iou(got, ref)
                if R % 16 == 0:
                    grid = masks.soft_iou(masks.area_fractions(got, 16), masks.area_fractions(ref, 16))
            total_masks = 6 * 25 * 176
            est = 6 * 25 * 1.05 * ep_s / max(1, args.workers) + total_masks / ray_ps
            rows.append((device, R, B, terms, compile_s, ray_ps, gl_ps, full, grid, est / 60))
            if len(rows) < len(rays) * len(modes):
                print_table(rows)  # partial table, in case a time limit stops the next size
        env.close()

    if args.loader:
        from bench.loader import measure
        from mw_jax.config import load_config
        from mw_jax.dataset import MetaWorldDataset

        ds = MetaWorldDataset(args.loader)
        cfg = load_config(args.config, [f"data.path={args.loader}", f"data.image_size={ds.image_size}",
                                        f"data.mask_resolution={ds.mask_resolution}"])
        r = measure(cfg, cfg.train.batch_size, batches=50, repeats=1, prompt_tokens=8)
        print(f"loader: {r['samples_per_s']:.0f} samples/s ({ds.image_size}px, batch {cfg.train.batch_size})")

    print_table(rows)


if __name__ == "__main__":
    main()
