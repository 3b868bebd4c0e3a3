"""MetaWorld v3 environments for MotionWeave: tasks, seeded envs, rendering, proprio.

The six tasks of the paper map to MetaWorld 3.1.1 goal-observable envs and their scripted
experts. :func:`make_env` builds one seeded layout (``ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE``
draws the object/goal layout once from ``seed``; every ``reset()`` returns to that same
layout) and wraps it in :class:`MetaWorldEnv`, which

* clips actions to [-1, 1] (scripted experts can leave the box),
* stops at ``min(max_steps, env.max_path_length)`` (``truncated`` is True on the last
  step; stepping again raises :class:`EpisodeOver` instead of MetaWorld's ValueError),
* renders RGB from a named camera with an offscreen ``mujoco.Renderer``; corner cameras
  render upside down in MetaWorld, so their images are rotated by 180 degrees
  (``img[::-1, ::-1]``). Shadows and reflections are off by default (they cost ~75% of
  the CPU render time and carry no task information).

Proprio is the robot's own state only: hand xyz and gripper opening (``obs[0:4]``),
optionally the previous frame's (``obs[18:22]``). Never object or goal positions.

Rendering needs an OpenGL backend: set ``MUJOCO_GL=egl`` (headless; Debian/Ubuntu
packages ``libegl1 libgl1 libopengl0 libegl-mesa0 libgl1-mesa-dri``) before importing
mujoco. :func:`make_env` sets ``MUJOCO_GL=egl`` if it is unset.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np

from mw_jax.config import PAPER_TASKS

os.environ.setdefault("MUJOCO_GL", "egl")

TASKS: tuple[str, ...] = PAPER_TASKS

# Plain-English instructions (one per task; the language input l of the policy).
INSTRUCTIONS: dict[str, str] = {
    "pick-place": "pick up the puck and place it at the goal position",
    "disassemble": "pick the nut up and take it off the peg",
    "stick-pull": "grasp the stick and use it to pull the container to the goal",
    "assembly": "pick up the nut and place it onto the peg",
    "shelf-place": "pick up the puck and place it onto the shelf",
    "hand-insert": "push the puck into the hole with the gripper",
}

# Expert policy class names in metaworld.policies (also ENV_POLICY_MAP[f"{task}-v3"]).
POLICY_NAMES: dict[str, str] = {
    "pick-place": "SawyerPickPlaceV3Policy",
    "disassemble": "SawyerDisassembleV3Policy",
    "stick-pull": "SawyerStickPullV3Policy",
    "assembly": "SawyerAssemblyV3Policy",
    "shelf-place": "SawyerShelfPlaceV3Policy",
    "hand-insert": "SawyerHandInsertV3Policy",
}

CAMERAS = ("topview", "corner", "corner2", "corner3", "corner4", "behindGripper", "gripperPOV")
PROPRIO_SLICE = slice(0, 4)  # hand xyz + gripper opening
PREV_PROPRIO_SLICE = slice(18, 22)  # the same, previous frame


class EpisodeOver(RuntimeError):
    """step() was called after the episode reached its step limit."""


def _check_task(task: str) -> None:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known: {', '.join(TASKS)}")


def env_id(task: str) -> str:
    """MetaWorld env id, e.g. ``pick-place-v3``."""
    _check_task(task)
    return f"{task}-v3"


def goal_observable_key(task: str) -> str:
    """Key in ``metaworld.env_dict.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE``."""
    return f"{env_id(task)}-goal-observable"


def instruction(task: str) -> str:
    _check_task(task)
    return INSTRUCTIONS[task]


def expert_policy(task: str):
    """A fresh scripted expert (``metaworld.policies``) for ``task``."""
    _check_task(task)
    import metaworld.policies as policies

    return getattr(policies, POLICY_NAMES[task])()


def proprio_from_obs(obs: np.ndarray, prev: bool = False) -> np.ndarray:
    """float32 (4,) hand xyz + gripper opening; with ``prev`` (8,) incl. the previous frame's.

    Works on batches too (``obs[..., 0:4]``).
    """
    obs = np.asarray(obs)
    cur = obs[..., PROPRIO_SLICE]
    if prev:
        cur = np.concatenate([cur, obs[..., PREV_PROPRIO_SLICE]], axis=-1)
    return cur.astype(np.float32)


def is_corner_camera(camera: str) -> bool:
    return camera.startswith("corner")


@dataclasses.dataclass
class MetaWorldEnv:
    """A seeded goal-observable MetaWorld env with clipping, a step limit and rendering.

    Attributes: ``task``, ``seed``, ``env`` (the raw MetaWorld env; ``env.model`` /
    ``env.data`` are the MuJoCo model and data), ``image_size``, ``camera``, ``shadows``,
    ``max_steps``, ``t`` (steps taken since reset).
    """

    task: str
    seed: int
    env: Any
    image_size: int
    camera: str = "corner4"
    shadows: bool = False
    max_steps: int | None = None
    t: int = 0
    _renderer: Any = dataclasses.field(default=None, repr=False)

    # ---- properties
    @property
    def model(self):
        return self.env.model

    @property
    def data(self):
        return self.env.data

    @property
    def instruction(self) -> str:
        return INSTRUCTIONS[self.task]

    @property
    def step_limit(self) -> int:
        limit = int(self.env.max_path_length)
        return limit if self.max_steps is None else min(limit, int(self.max_steps))

    # ---- episode
    def reset(self) -> tuple[np.ndarray, dict]:
        """Reset to this seed's layout (deterministic); returns (obs (39,), info)."""
        obs, info = self.env.reset()
        self.t = 0
        return obs, info

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Step with ``action`` clipped to [-1, 1]; truncated=True on the last allowed step."""
        if self.t >= self.step_limit:
            raise EpisodeOver(
                f"{self.task} seed {self.seed}: episode already has {self.t} steps "
                f"(limit {self.step_limit}); call reset()"
            )
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        obs, reward, terminated, truncated, info = self.env.step(a)
        self.t += 1
        truncated = bool(truncated) or self.t >= self.step_limit
        return obs, float(reward), bool(terminated), truncated, info

    def state(self) -> dict[str, np.ndarray]:
        """What replay and the mask renderer need: qpos, qvel, mocap_pos, mocap_quat."""
        d = self.env.data
        return {
            "qpos": d.qpos.copy(),
            "qvel": d.qvel.copy(),
            "mocap_pos": d.mocap_pos.copy(),
            "mocap_quat": d.mocap_quat.copy(),
        }

    # ---- rendering
    def renderer(self):
        if self._renderer is None:
            self._renderer = make_renderer(self.model, self.image_size, self.shadows)
        return self._renderer

    def render_rgb(self) -> np.ndarray:
        return render_rgb(self)

    def close(self) -> None:
        if self._renderer is not None:
            try:
                self._renderer.close()
            except Exception:  # noqa: BLE001 - EGL teardown at interpreter exit
                pass
            self._renderer = None
        try:
            self.env.close()
        except Exception:  # noqa: BLE001
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def make_renderer(model, image_size: int, shadows: bool = False):
    """An offscreen ``mujoco.Renderer`` (image_size x image_size); shadows/reflections optional."""
    import mujoco

    if model.vis.global_.offwidth < image_size or model.vis.global_.offheight < image_size:
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, image_size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, image_size)
    r = mujoco.Renderer(model, image_size, image_size)
    r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = bool(shadows)
    r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = bool(shadows)
    return r


def render_rgb(env: MetaWorldEnv) -> np.ndarray:
    """uint8 (S, S, 3) RGB of the current state from ``env.camera`` (corner* rotated 180)."""
    r = env.renderer()
    r.update_scene(env.data, camera=env.camera)
    img = r.render()
    if is_corner_camera(env.camera):
        img = img[::-1, ::-1]
    return np.ascontiguousarray(img, dtype=np.uint8)


def make_env(
    task: str,
    seed: int,
    image_size: int = 224,
    camera: str = "corner4",
    shadows: bool = False,
    max_steps: int | None = None,
) -> MetaWorldEnv:
    """Seeded goal-observable env for ``task`` (one object/goal layout per seed)."""
    _check_task(task)
    if camera not in CAMERAS:
        raise ValueError(f"unknown camera {camera!r}; known: {', '.join(CAMERAS)}")
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    raw = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[goal_observable_key(task)](seed=int(seed))
    return MetaWorldEnv(task=task, seed=int(seed), env=raw, image_size=int(image_size),
                        camera=camera, shadows=bool(shadows), max_steps=max_steps)


def set_state(env: MetaWorldEnv, qpos, qvel, mocap_pos=None, mocap_quat=None) -> None:
    """Set the MuJoCo state (for rendering a recorded frame) and run mj_forward."""
    import mujoco

    d = env.data
    d.qpos[:] = qpos
    d.qvel[:] = qvel
    if mocap_pos is not None:
        d.mocap_pos[:] = mocap_pos
    if mocap_quat is not None:
        d.mocap_quat[:] = mocap_quat
    mujoco.mj_forward(env.model, d)
