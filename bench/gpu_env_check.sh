#!/usr/bin/env bash
# What the GPU host has: versions, devices, EGL rendering through MuJoCo, MetaWorld import.
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python3 -c "import jax, flax, optax, orbax.checkpoint as o, transformers, torch, numpy; print('jax', jax.__version__, 'flax', flax.__version__, 'optax', optax.__version__, 'transformers', transformers.__version__, 'torch', torch.__version__, 'numpy', numpy.__version__); print(jax.devices())"
python3 -c "
import time, mujoco, metaworld
from mw_jax.envs import make_env, render_rgb
env = make_env('pick-place', 0, 224)
t = time.time(); img = render_rgb(env); print('render', img.shape, img.mean(), time.time() - t)
t = time.time(); [render_rgb(env) for _ in range(20)]; print('render ms', (time.time() - t) / 20 * 1000)
"
