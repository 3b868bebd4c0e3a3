"""envs.py + seeds.py: seeded layouts, clipping, step limit, rendering, proprio, seeds."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from mw_jax import envs, seeds


def test_task_tables():
    assert len(envs.TASKS) == 6
    for t in envs.TASKS:
        assert envs.env_id(t) == f"{t}-v3"
        assert envs.instruction(t)
        assert type(envs.expert_policy(t)).__name__ == envs.POLICY_NAMES[t]
    with pytest.raises(ValueError, match="unknown task"):
        envs.env_id("reach")


def test_proprio_from_obs():
    obs = np.arange(39, dtype=np.float64)
    np.testing.assert_array_equal(envs.proprio_from_obs(obs), [0, 1, 2, 3])
    p = envs.proprio_from_obs(obs, prev=True)
    assert p.dtype == np.float32 and p.shape == (8,)
    np.testing.assert_array_equal(p[4:], [18, 19, 20, 21])
    assert envs.proprio_from_obs(np.zeros((5, 39))).shape == (5, 4)


def test_seeded_env_deterministic_and_limited():
    e1 = envs.make_env("pick-place", 7, image_size=32, max_steps=5)
    e2 = envs.make_env("pick-place", 7, image_size=32, max_steps=5)
    e3 = envs.make_env("pick-place", 8, image_size=32, max_steps=5)
    try:
        o1, _ = e1.reset()
        first = o1.copy()
        o2, _ = e2.reset()
        o3, _ = e3.reset()
        np.testing.assert_array_equal(o1, o2)
        assert not np.allclose(o1[4:7], o3[4:7])  # a different object layout
        pol = envs.expert_policy("pick-place")
        for i in range(5):
            a = pol.get_action(o1) * 10.0  # out of range: must be clipped
            o1, _, _, trunc, info = e1.step(a)
            o2, *_ = e2.step(np.clip(a, -1, 1))
            np.testing.assert_array_equal(o1, o2)
            assert trunc == (i == 4)
            assert "success" in info
        with pytest.raises(envs.EpisodeOver):
            e1.step(np.zeros(4))
        o1, _ = e1.reset()
        assert e1.t == 0
        np.testing.assert_array_equal(o1, first)  # reset returns to the same layout
        img = e1.render_rgb()
        assert img.shape == (32, 32, 3) and img.dtype == np.uint8 and img.std() > 0
        raw = e1.renderer()
        raw.update_scene(e1.data, camera="corner4")
        np.testing.assert_array_equal(img, raw.render()[::-1, ::-1])  # rotated 180
    finally:
        for e in (e1, e2, e3):
            e.close()


def test_seeds_disjoint_deterministic():
    seeds.assert_disjoint(n_eval=25, n_train=500)
    assert seeds.eval_seeds("pick-place") == seeds.eval_seeds("pick-place", 25)
    assert len(set(seeds.eval_seeds("assembly", 25))) == 25
    assert seeds.train_seed_list("assembly", 3) == seeds.train_seed_list("assembly", 3)
    assert not set(seeds.train_seed_list("assembly", 100)) & set(seeds.eval_seeds("assembly", 100))
    with pytest.raises(AssertionError):
        seeds.assert_disjoint(["pick-place"], train_used={"pick-place": [seeds.eval_seeds("pick-place")[0]]})
