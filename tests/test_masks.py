"""masks: JAX ray-cast arm masks vs MuJoCo's OpenGL segmentation; FK; targets."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mw_jax import envs, masks

RAYS = 32  # ray resolution (GL reference at the same resolution)
GRID = 16


def _frames(task, n=3, every=20, seed=3):
    """n states along the expert trajectory of task: (env, list of (qpos, mocap_pos, mocap_quat, site_xpos, gl))."""
    env = envs.make_env(task, seed, image_size=RAYS)
    obs, _ = env.reset()
    pol = envs.expert_policy(task)
    r = mujoco.Renderer(env.model, RAYS, RAYS)
    out = []
    try:
        for t in range(n * every):
            obs, *_ = env.step(pol.get_action(obs))
            if t % every == every - 1:
                d = env.data
                out.append((d.qpos.copy(), d.mocap_pos.copy(), d.mocap_quat.copy(), d.site_xpos.copy(),
                            masks.gl_arm_mask(env.model, d, "corner4", RAYS, renderer=r)))
    finally:
        r.close()
    return env, out


@pytest.mark.parametrize("task", ["pick-place", "stick-pull", "shelf-place"])
def test_matches_gl_segmentation(task):
    env, fr = _frames(task)
    try:
        ren = masks.ArmMaskRenderer(env.model, "corner4", RAYS, batch_size=len(fr))
        q, mp, mq, sx, gl = (np.stack(x) for x in zip(*fr))
        got = ren.render(q, mp, mq, body_pos=env.model.body_pos, body_quat=env.model.body_quat,
                         site_xpos=sx)
    finally:
        env.close()
    assert got.shape == (len(fr), RAYS, RAYS) and got.dtype == bool
    full = masks.iou(got, gl)
    grid = masks.soft_iou(masks.area_fractions(got, GRID), masks.area_fractions(gl, GRID))
    print(f"\n{task}: full-resolution IoU {full:.4f} ({RAYS}x{RAYS} rays vs GL), "
          f"pixel agreement {(got == gl).mean():.4f}, {GRID}x{GRID} grid IoU {grid:.4f}, "
          f"arm fraction {got.mean():.3f} vs {gl.mean():.3f}")
    assert grid >= 0.95 and full >= 0.9
    # the IoUs count two empty masks as agreeing: every frame must show some arm
    assert gl.any(axis=(1, 2)).all() and got.any(axis=(1, 2)).all()


def _assembly_mid_episode():
    """The assembly env (seed 11) after 25 expert steps: arm moved, gripper in view."""
    env = envs.make_env("assembly", 11, image_size=16)
    obs, _ = env.reset()
    pol = envs.expert_policy("assembly")
    for _ in range(25):
        obs, *_ = env.step(pol.get_action(obs))
    return env


def test_forward_kinematics_matches_mujoco():
    env = _assembly_mid_episode()
    try:
        m, d = env.model, env.data
        fk = jax.jit(masks.make_forward_kinematics(m))
        k = fk(*(jnp.asarray(x, jnp.float32) for x in (d.qpos, d.mocap_pos, d.mocap_quat, m.body_pos, m.body_quat)))
        for name in ("xpos", "geom_xpos", "geom_xmat", "cam_xpos", "cam_xmat"):
            np.testing.assert_allclose(np.asarray(k[name]).reshape(getattr(d, name).shape),
                                       getattr(d, name), atol=2e-6, err_msg=name)
    finally:
        env.close()


@pytest.mark.slow
def test_mjx_kinematics_path_matches_jax_path():
    """kinematics="mjx" (mjx.kinematics + camlight on the render-only model) gives the same
    poses as the pure-JAX FK and hence the same mask (one 16x16 frame: ~20 s on 2 cores)."""
    env = _assembly_mid_episode()
    try:
        m, d = env.model, env.data
        state = (d.qpos, d.mocap_pos, d.mocap_quat, m.body_pos, m.body_quat)
        by_jax = masks.ArmMaskRenderer(m, "corner4", 16, batch_size=1, kinematics="jax")
        by_mjx = masks.ArmMaskRenderer(m, "corner4", 16, batch_size=1, kinematics="mjx")
        args = [jnp.asarray(x[None], jnp.float32) for x in state]
        kj, km = by_jax._kin(*args), by_mjx._kin(*args)
        for name in ("geom_xpos", "geom_xmat", "site_xpos", "site_xmat", "cam_xpos", "cam_xmat"):
            np.testing.assert_allclose(np.asarray(km[name]).reshape(getattr(d, name).shape), getattr(d, name),
                                       atol=2e-6, err_msg=f"mjx {name} vs MuJoCo")
            np.testing.assert_allclose(np.asarray(km[name]), np.asarray(kj[name]).reshape(km[name].shape),
                                       atol=2e-6, err_msg=f"mjx {name} vs pure-JAX FK")
        a, b = by_jax.render(*state), by_mjx.render(*state)
    finally:
        env.close()
    assert a.any(), "the arm is not in view"
    np.testing.assert_array_equal(b, a)
    with pytest.raises(ValueError, match="kinematics"):
        masks.ArmMaskRenderer(m, "corner4", 16, kinematics="mujoco")


def test_jax_kinematics_path_needs_no_mjx():
    """The default renderer never imports mujoco.mjx (whose trimesh import is missing on the
    GPU image): with trimesh made unimportable it still renders."""
    import subprocess
    import sys

    code = ("import sys; sys.modules['trimesh'] = None\n"
            "from mw_jax import masks\n"
            "r = masks.renderer_for_task('pick-place', resolution=8, batch_size=1)\n"
            "m = r.render(r.model.qpos0)\n"
            "assert m.shape == (1, 8, 8), m.shape\n"
            "assert 'mujoco.mjx' not in sys.modules\n"
            "print('ok')\n")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env,
                       cwd=str(__import__("pathlib").Path(__file__).resolve().parent.parent))
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-2000:]


def test_scene_is_an_argument_not_a_constant_of_the_jitted_render():
    """The triangles (~72k at full meshes) and rays reach the jitted render as arguments: closed
    over, they were embedded as HLO constants (6.1M characters of StableHLO at 64 rays), and
    the H100's compiler did not finish the fused intersection in 300 s. The arm/other split
    and the rays are still the renderer's own, so the masks are unchanged (the GL tests)."""
    r = masks.renderer_for_task("pick-place", resolution=64, batch_size=8)
    assert r.num_triangles["arm"] + r.num_triangles["other"] > 50_000  # full meshes
    text = r.lower().as_text()
    assert len(text) < 1_000_000, len(text)  # it was 6.07M with the scene closed over
    signature = text[text.index("func.func public @main"):].split("\n", 1)[0]
    arm_tris = "x".join(map(str, r._scene["arm"][0].shape))  # (chunks, chunk, 3, 3), padded
    assert f"tensor<{arm_tris}xf32>" in signature, signature
    mask = np.asarray(r.render(r.model.qpos0))  # the program with the scene as arguments runs
    assert 0.0 < mask.mean() < 0.5, mask.mean()  # and sees some arm, not everything


def test_arm_bodies_exclude_head():
    env = envs.make_env("pick-place", 0, image_size=16)
    try:
        m = env.model
        names = {m.body(int(b)).name for b in masks.arm_body_ids(m)}
        assert set(masks.ARM_BODIES) <= names
        assert not names & set(masks.HEAD_BODIES)
        assert "head" in {m.body(int(b)).name for b in masks.arm_body_ids(m, include_head=True)}
        assert not names & {"pedestal", "torso", "tablelink", "obj", "mocap"}
    finally:
        env.close()


def test_primitives_wind_outward():
    for gtype, size in [(2, [0.1, 0, 0]), (3, [0.05, 0.1, 0]), (5, [0.05, 0.1, 0]), (6, [0.1, 0.2, 0.3]),
                        (4, [0.1, 0.2, 0.3])]:
        tris = masks.primitive_triangles(gtype, np.array(size))
        n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        assert ((n * tris.mean(1)).sum(-1) > 0).all(), gtype


def test_area_fractions_and_motion_targets():
    m = np.zeros((2, 8, 8), bool)
    m[0, :4, :4] = True  # top-left quarter
    m[1, 0, 7] = True
    f = masks.area_fractions(m, 2)
    np.testing.assert_allclose(f[0], [[1, 0], [0, 0]])
    np.testing.assert_allclose(f[1], [[0, 1 / 16], [0, 0]])
    mu = masks.motion_targets(f, 1e-3)
    assert mu.shape == (2, 4) and mu.dtype == np.float32
    np.testing.assert_allclose(mu.sum(-1), 1, rtol=1e-6)
    np.testing.assert_allclose(mu[0], np.array([1.001, 0.001, 0.001, 0.001]) / 1.004, rtol=1e-6)
    assert mu[1].argmax() == 1  # row-major: (row 0, col 1) -> token 1
    mu_j = masks.motion_targets(jnp.asarray(f), 1e-3)
    np.testing.assert_allclose(np.asarray(mu_j), mu, rtol=1e-6)
    np.testing.assert_allclose(masks.motion_targets(np.zeros((3, 3)), 1e-3), np.full(9, 1 / 9), rtol=1e-6)
    with pytest.raises(ValueError):
        masks.area_fractions(np.zeros((1, 10, 10), bool), 4)


def test_pack_roundtrip():
    m = np.random.default_rng(0).random((3, 20, 20)) > 0.5
    p = masks.pack_masks(m)
    assert p.dtype == np.uint8 and p.shape == (3, 20, 3)
    np.testing.assert_array_equal(masks.unpack_masks(p, 20), m)


def test_precomputed_triangle_terms_give_the_same_masks():
    """The accelerator path (every triangle's terms before the chunk scan, so the GPU's
    (ray, triangle) reduction kernel stays small) renders exactly what the fused CPU path does."""
    env = envs.make_env("stick-pull", 5, image_size=16, max_steps=175)
    pol = envs.expert_policy("stick-pull")
    obs, _ = env.reset()
    qpos, mocap_pos, mocap_quat = [], [], []
    for _ in range(6):
        obs, *_ = env.step(pol.get_action(obs))
        qpos.append(env.data.qpos.copy())
        mocap_pos.append(env.data.mocap_pos.copy())
        mocap_quat.append(env.data.mocap_quat.copy())
    frames = [np.stack(x) for x in (qpos, mocap_pos, mocap_quat)]
    fused = masks.ArmMaskRenderer(env.model, "corner4", 24, batch_size=4, precompute_triangles=False)
    pre = masks.ArmMaskRenderer(env.model, "corner4", 24, batch_size=4, precompute_triangles=True)
    env.close()
    assert not fused.precompute_triangles and pre.precompute_triangles
    a, b = fused.render(*frames), pre.render(*frames)
    assert a.shape == (6, 24, 24) and a.any()
    np.testing.assert_array_equal(b, a)


def test_render_compiler_options_reach_the_compiler():
    """The batch render is compiled with the renderer's XLA options (default: GPU autotuning
    off, which took the H100's compile of the reduction from > 150 s to 2.7 s). They must reach
    XLA, both through ``render`` and through ``lower().compile()``: an option name XLA does not
    know is refused by name, and the default and XLA-default renders agree."""
    r = masks.renderer_for_task("pick-place", resolution=16, batch_size=2)
    assert r.compiler_options == masks.RENDER_COMPILER_OPTIONS
    bad = masks.renderer_for_task("pick-place", resolution=16, batch_size=2,
                                  compiler_options={"xla_no_such_option_here": 0})
    with pytest.raises(Exception, match="xla_no_such_option_here"):
        bad.render(bad.model.qpos0)
    with pytest.raises(Exception, match="xla_no_such_option_here"):
        bad.lower().compile()
    plain = masks.renderer_for_task("pick-place", resolution=16, batch_size=2, compiler_options={})
    np.testing.assert_array_equal(r.render(r.model.qpos0), plain.render(plain.model.qpos0))
