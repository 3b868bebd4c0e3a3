"""Compile time (and speed, once compiled) of the arm-mask ray caster's jitted batch render.

The GPU backend has taken minutes to compile the (ray, triangle) intersection + min-reduction
(docs/DATA.md); this times one variant of it per process, so a driver can run several under
their own timeouts and see which setting the compile time follows:

    python bench/mask_compile.py --rays 64 --batch 256 --precompute 1 --max-elements 134217728

``--xla-defaults`` compiles with XLA's default options (GPU autotuning on), which is how the
H100 took > 150 s; without it the renderer's own options apply (masks.RENDER_COMPILER_OPTIONS).

Prints one line ``MASK_COMPILE {json}`` with the lowering and compile seconds, the chunk,
the scan trip counts, and (unless --no-render) masks/s over three batches of the compiled
executable, after one warm-up call.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="pick-place")
    ap.add_argument("--camera", default="corner4")
    ap.add_argument("--rays", type=int, default=64)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--precompute", type=int, default=1, choices=[0, 1])
    ap.add_argument("--max-elements", type=int, default=None,
                    help="ArmMaskRenderer max_elements (frames x rays x chunk per scan step)")
    ap.add_argument("--xla-defaults", action="store_true",
                    help="compile with XLA's default options instead of the renderer's "
                         "(masks.RENDER_COMPILER_OPTIONS: GPU autotuning off)")
    ap.add_argument("--no-render", action="store_true")
    ap.add_argument("--label", default="")
    args = ap.parse_args()

    import jax
    import numpy as np

    from mw_jax import masks

    t0 = time.perf_counter()
    ren = masks.renderer_for_task(args.task, args.camera, args.rays, batch_size=args.batch,
                                  precompute_triangles=bool(args.precompute),
                                  max_elements=args.max_elements,
                                  compiler_options={} if args.xla_defaults else None)
    build_s = time.perf_counter() - t0
    trips = {k: int(v[0].shape[0]) for k, v in ren._scene.items() if k != "rays"}
    row = {"label": args.label, "device": jax.devices()[0].device_kind, "rays": args.rays,
           "batch": args.batch, "precompute": args.precompute, "chunk": ren.chunk, "trips": trips,
           "xla_flags": os.environ.get("XLA_FLAGS", ""),
           "compiler_options": ren.compiler_options, "build_s": round(build_s, 2)}
    print(f"building done: {row}", flush=True)
    t = time.perf_counter()
    lowered = ren.lower()
    row["lower_s"] = round(time.perf_counter() - t, 2)
    t = time.perf_counter()
    compiled = lowered.compile()
    row["compile_s"] = round(time.perf_counter() - t, 2)
    print(f"compiled in {row['compile_s']} s", flush=True)
    if not args.no_render:
        # the compiled executable itself (a jit call would compile again: .lower().compile()
        # does not fill the jit's cache), on the model's reference pose
        inputs = jax.device_put(ren.reference_inputs())  # on the device once, as before
        b = args.batch
        jax.block_until_ready(compiled(*inputs))
        t = time.perf_counter()
        for _ in range(3):
            out = compiled(*inputs)
        jax.block_until_ready(out)
        row["masks_per_s"] = round(3 * b / (time.perf_counter() - t), 1)
        row["arm_pixels_frame0"] = int(np.asarray(out[0]).sum())
    print("MASK_COMPILE " + json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
