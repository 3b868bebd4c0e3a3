"""Batched arm masks by JAX ray casting (MJX kinematics + Möller–Trumbore on the accelerator).

The motion target mu_h of MotionWeave is the Sawyer arm's mask in frame t+h, area-pooled
to the visual-token grid. :class:`ArmMaskRenderer` computes those masks for a whole batch
of recorded states at once, on whatever JAX backend exists (GPU in production, CPU in
tests), instead of one OpenGL segmentation render per frame:

1. **Kinematics**: geom/site/camera poses for every ``qpos`` (+ mocap) of the batch from
   :func:`make_forward_kinematics` (pure JAX, ``lax.scan`` over the body tree; matches
   ``mj_kinematics`` to 1e-7). ``kinematics="mjx"`` uses ``mjx.kinematics`` +
   ``mjx.camlight`` instead, on a render-only copy of the model (collisions disabled:
   ``geom_contype = geom_conaffinity = 0``, because ``mjx.put_model`` rejects MetaWorld's
   cylinder-box pairs); it gives the same masks but was ~800x slower on CPU here. Either
   way the model is closed over by the jitted function (passing an MJX model as an
   argument costs ~1.5 s of static-field hashing per call).
2. **Scene triangles**: every element MuJoCo draws by default — geoms and sites of groups
   0-2 (``mjv_defaultOption``) with alpha > 0 — as triangles in its local frame: meshes
   as stored, primitives (plane, sphere, capsule, ellipsoid, cylinder, box) tessellated
   with the model's ``vis.quality.numslices`` / ``numstacks`` like MuJoCo's renderer,
   every face wound counter-clockwise seen from outside.
3. **Rays**: one per pixel centre of the ``resolution x resolution`` image of the named
   camera (``cam_xpos``, ``cam_xmat``, ``fovy``), clipped to MuJoCo's near/far planes.
4. **Intersection**: Möller–Trumbore with **back-face culling** as OpenGL does (the
   Sawyer meshes are open; without culling their insides show through). The camera
   origin is shared by all rays, so per triangle three 3-vectors (``e2 x e1``,
   ``e2 x T``, ``T x e1``, T = origin - v0) and one scalar are precomputed; per ray and
   triangle the test is then three dot products with the ray direction: the "three
   matrix products" form, written as fused multiply-adds (XLA fuses them with the
   min-reduction; it also avoids TF32 matmuls on NVIDIA GPUs). Triangles are split into
   arm and non-arm sets and scanned in chunks (``lax.scan``) carrying the nearest depth
   of each set; a ray is "arm" if the nearest arm hit is closer than every other hit.
   Memory per scan step is bounded by ``max_elements`` (frames x rays x chunk).

Arm = the Sawyer's kinematic chain and gripper: ``right_arm_base_link``,
``right_l0``..``right_l6``, ``right_hand``, ``hand``, ``rightclaw``, ``rightpad``,
``leftclaw``, ``leftpad`` (and their geom-less helper children such as ``right_l1_2``;
sites on those bodies, e.g. the pad markers ``rightEndEffector``, count as arm). The
``head`` body (Sawyer's display, child of ``right_l0``, with ``screen`` and
``head_camera``) is **excluded** by default: it is not part of the manipulator, it only
turns with joint 0, sits by the pedestal, and its ~0.2% of the image would add a
near-constant blob to every motion target. ``include_head=True`` adds it.

Masks come out as (N, R, R) bool in image orientation: for corner cameras rotated by
180 degrees exactly like :func:`mw_jax.envs.render_rgb`.

Because MetaWorld moves some fixed bodies per layout through the *model*
(``model.body_pos`` of the shelf / peg) and the goal marker through ``data.site_xpos``,
:meth:`ArmMaskRenderer.render` accepts ``body_pos``/``body_quat`` (per episode) and
``site_xpos`` (per frame), which datagen records.
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Sequence

import numpy as np

ARM_BODIES: tuple[str, ...] = (
    "right_arm_base_link", "right_l0", "right_l1", "right_l2", "right_l3", "right_l4",
    "right_l5", "right_l6", "right_hand", "hand", "rightclaw", "rightpad", "leftclaw",
    "leftpad",
)
HEAD_BODIES: tuple[str, ...] = ("head", "screen", "head_camera")
ARM_ROOT = "right_arm_base_link"

_GEOM_PLANE, _GEOM_HFIELD, _GEOM_SPHERE, _GEOM_CAPSULE = 0, 1, 2, 3
_GEOM_ELLIPSOID, _GEOM_CYLINDER, _GEOM_BOX, _GEOM_MESH = 4, 5, 6, 7


# ----------------------------------------------------------------------------- arm bodies


def arm_body_ids(model, include_head: bool = False) -> np.ndarray:
    """Body ids of the arm: the subtree of ``right_arm_base_link`` minus the head subtree."""
    import mujoco

    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, ARM_ROOT)
    if root < 0:
        raise ValueError(f"model has no body {ARM_ROOT!r}")
    head = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in HEAD_BODIES} - {-1}
    ids = []
    for b in range(model.nbody):
        chain, x, excluded = [], b, False
        while True:
            chain.append(x)
            if x in head and not include_head:
                excluded = True
            if x == root or x == 0:
                break
            x = int(model.body_parentid[x])
        if x == root and not excluded:
            ids.append(b)
    return np.asarray(sorted(ids), dtype=np.int32)


# ----------------------------------------------------------------------------- tessellation


def _orient_outward(tris: np.ndarray, centre=np.zeros(3)) -> np.ndarray:
    """Flip triangles of a convex shape (centred at ``centre``) so they wind CCW outward."""
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    c = tris.mean(axis=1) - centre
    flip = (n * c).sum(-1) < 0
    out = tris.copy()
    out[flip, 1], out[flip, 2] = tris[flip, 2], tris[flip, 1]
    return out


def _grid_tris(p: np.ndarray) -> np.ndarray:
    """Triangles of a (rows, cols, 3) vertex grid (two per quad)."""
    a, b, c, d = p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]
    t1 = np.stack([a, c, d], axis=-2).reshape(-1, 3, 3)
    t2 = np.stack([a, d, b], axis=-2).reshape(-1, 3, 3)
    return np.concatenate([t1, t2])


def _nondegenerate(tris: np.ndarray) -> np.ndarray:
    area = np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=-1)
    return tris[area > 1e-14]


def _sphere_tris(radii, slices: int, stacks: int, z_shift: float = 0.0, lat=(-np.pi / 2, np.pi / 2)):
    th = np.linspace(lat[0], lat[1], stacks + 1)
    ph = np.linspace(0, 2 * np.pi, slices + 1)
    T, P = np.meshgrid(th, ph, indexing="ij")
    p = np.stack([np.cos(T) * np.cos(P) * radii[0], np.cos(T) * np.sin(P) * radii[1],
                  np.sin(T) * radii[2] + z_shift], axis=-1)
    return _nondegenerate(_grid_tris(p))


def _cylinder_tris(r: float, h: float, slices: int, caps: bool = True) -> np.ndarray:
    ph = np.linspace(0, 2 * np.pi, slices + 1)
    ring = np.stack([np.cos(ph) * r, np.sin(ph) * r], axis=-1)
    z = np.array([-h, h])
    p = np.concatenate([np.broadcast_to(ring[None], (2, slices + 1, 2)),
                        np.broadcast_to(z[:, None, None], (2, slices + 1, 1))], axis=-1)
    tris = [_grid_tris(p)]
    if caps:
        for zc in (-h, h):
            c = np.array([0.0, 0.0, zc])
            rim = np.concatenate([ring, np.full((slices + 1, 1), zc)], axis=-1)
            tris.append(np.stack([np.broadcast_to(c, (slices, 3)), rim[:-1], rim[1:]], axis=1))
    return np.concatenate(tris)


def _box_tris(s) -> np.ndarray:
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * s
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = []
    for a, b, c, d in quads:
        tris += [corners[[a, b, c]], corners[[a, c, d]]]
    return np.asarray(tris)


def primitive_triangles(gtype: int, size: np.ndarray, slices: int = 28, stacks: int = 16,
                        plane_extent: float = 100.0) -> np.ndarray:
    """(T, 3, 3) local-frame triangles of a MuJoCo primitive, CCW seen from outside."""
    size = np.asarray(size, dtype=np.float64)
    if gtype == _GEOM_PLANE:
        sx = size[0] if size[0] > 0 else plane_extent
        sy = size[1] if size[1] > 0 else plane_extent
        c = np.array([[-sx, -sy, 0], [sx, -sy, 0], [sx, sy, 0], [-sx, sy, 0]], float)
        return np.stack([c[[0, 1, 2]], c[[0, 2, 3]]])  # +z facing (visible from above only)
    if gtype == _GEOM_SPHERE:
        tris = _sphere_tris([size[0]] * 3, slices, stacks)
    elif gtype == _GEOM_ELLIPSOID:
        tris = _sphere_tris(size[:3], slices, stacks)
    elif gtype == _GEOM_CAPSULE:
        r, h = size[0], size[1]
        half = max(stacks // 2, 2)
        tris = np.concatenate([
            _cylinder_tris(r, h, slices, caps=False),
            _sphere_tris([r] * 3, slices, half, z_shift=h, lat=(0, np.pi / 2)),
            _sphere_tris([r] * 3, slices, half, z_shift=-h, lat=(-np.pi / 2, 0)),
        ])
    elif gtype == _GEOM_CYLINDER:
        tris = _cylinder_tris(size[0], size[1], slices)
    elif gtype == _GEOM_BOX:
        tris = _box_tris(size[:3])
    else:
        raise ValueError(f"geom type {gtype} is not a primitive")
    return _orient_outward(tris)


def mesh_triangles(model, mesh_id: int, cell: float = 0.0) -> np.ndarray:
    """(T, 3, 3) triangles of a mesh in its (geom) frame, as MuJoCo stores them
    (decimated with :func:`simplify_mesh` if ``cell`` > 0)."""
    va, vn = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
    fa, fn = model.mesh_faceadr[mesh_id], model.mesh_facenum[mesh_id]
    verts = np.asarray(model.mesh_vert[va:va + vn], np.float64)
    faces = np.asarray(model.mesh_face[fa:fa + fn])
    verts, faces = simplify_mesh(verts, faces, cell)
    return verts[faces]


def simplify_mesh(verts: np.ndarray, faces: np.ndarray, cell: float):
    """Vertex-clustering decimation: snap vertices to a ``cell``-metre grid (cluster mean),
    drop collapsed and duplicate faces. Winding of surviving faces is kept."""
    if cell <= 0 or len(faces) == 0:
        return verts, faces
    keys = np.floor(verts / cell).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    rep = np.zeros((len(counts), 3))
    np.add.at(rep, inv, verts)
    rep /= counts[:, None]
    f = inv[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    # rotate each face so its smallest index comes first (same winding), then dedupe
    r = np.argmin(f, axis=1)
    idx = (r[:, None] + np.arange(3)[None]) % 3
    f = np.take_along_axis(f, idx, axis=1)
    f = np.unique(f, axis=0)
    return rep, f


def scene_elements(model, include_head: bool = False, geom_groups: Sequence[int] = (0, 1, 2),
                   site_groups: Sequence[int] = (0, 1, 2), mesh_cell: float = 0.0):
    """Visible elements as (kind, index, is_arm, local triangles); kind "geom" or "site".

    ``mesh_cell`` > 0 decimates meshes by vertex clustering at that cell size (metres)."""
    arm = set(arm_body_ids(model, include_head).tolist())
    slices = int(model.vis.quality.numslices)
    stacks = int(model.vis.quality.numstacks)
    extent = float(model.vis.map.zfar * model.stat.extent)
    out = []
    for g in range(model.ngeom):
        if int(model.geom_group[g]) not in geom_groups:
            continue
        matid = int(model.geom_matid[g])
        alpha = model.mat_rgba[matid, 3] if matid >= 0 else model.geom_rgba[g, 3]
        if model.geom_rgba[g, 3] == 0 or alpha == 0:
            continue
        gtype = int(model.geom_type[g])
        if gtype == _GEOM_MESH:
            tris = mesh_triangles(model, int(model.geom_dataid[g]), mesh_cell)
        elif gtype == _GEOM_HFIELD:
            continue  # no height fields in MetaWorld
        else:
            tris = primitive_triangles(gtype, model.geom_size[g], slices, stacks, extent)
        out.append(("geom", g, int(model.geom_bodyid[g]) in arm, tris))
    for s in range(model.nsite):
        if int(model.site_group[s]) not in site_groups or model.site_rgba[s, 3] == 0:
            continue
        stype = int(model.site_type[s])
        if stype not in (_GEOM_SPHERE, _GEOM_CAPSULE, _GEOM_ELLIPSOID, _GEOM_CYLINDER, _GEOM_BOX):
            continue
        tris = primitive_triangles(stype, model.site_size[s], slices, stacks)
        out.append(("site", s, int(model.site_bodyid[s]) in arm, tris))
    return out


# ----------------------------------------------------------------------------- kinematics


def _quat_mul(a, b):
    import jax.numpy as jnp

    w1, x1, y1, z1 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    w2, x2, y2, z2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                      w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                      w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=-1)


def _quat_mat(q):
    import jax.numpy as jnp

    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _normalize(q):
    import jax.numpy as jnp

    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def make_forward_kinematics(model):
    """Pure-JAX ``mj_kinematics`` for this model's tree (free/ball/slide/hinge joints,
    mocap bodies, fixed and tracking cameras).

    Returns ``fk(qpos, mocap_pos, mocap_quat, body_pos, body_quat) -> dict`` with
    geom_xpos (ngeom, 3), geom_xmat (ngeom, 3, 3), site_xpos, site_xmat, cam_xpos,
    cam_xmat. A ``lax.scan`` over bodies in index order (parents first), which on CPU
    is far faster than ``mjx.kinematics`` here (its jitted call measured ~0.9 s per
    frame on the 2-core CI box, compile 20+ s; 4-frame mask batch 0.07 s vs 61 s); ``kinematics="mjx"`` in :class:`ArmMaskRenderer` uses
    MJX instead. Tests check both against native MuJoCo.
    """
    import jax.numpy as jnp

    nbody = model.nbody
    parent = np.asarray(model.body_parentid)
    mocapid = np.asarray(model.body_mocapid)
    jnt_by_body = [[] for _ in range(nbody)]
    for j in range(model.njnt):
        jnt_by_body[int(model.jnt_bodyid[j])].append(j)
    jtype = np.asarray(model.jnt_type)
    jadr = np.asarray(model.jnt_qposadr)
    jpos = np.asarray(model.jnt_pos, np.float32)
    jaxis = np.asarray(model.jnt_axis, np.float32)
    qpos0 = np.asarray(model.qpos0, np.float32)
    geom_body, site_body, cam_body = (np.asarray(model.geom_bodyid), np.asarray(model.site_bodyid),
                                      np.asarray(model.cam_bodyid))
    geom_pos, geom_quat = jnp.asarray(model.geom_pos, jnp.float32), jnp.asarray(model.geom_quat, jnp.float32)
    site_pos, site_quat = jnp.asarray(model.site_pos, jnp.float32), jnp.asarray(model.site_quat, jnp.float32)
    cam_pos, cam_quat = jnp.asarray(model.cam_pos, jnp.float32), jnp.asarray(model.cam_quat, jnp.float32)
    cam_mode = np.asarray(model.cam_mode)
    cam_pos0 = np.asarray(model.cam_pos0, np.float32)
    cam_mat0 = np.asarray(model.cam_mat0, np.float32).reshape(-1, 3, 3)
    if np.any((cam_mode != 0) & (cam_mode != 1)):
        bad = [model.camera(i).name for i in np.nonzero((cam_mode != 0) & (cam_mode != 1))[0]]
        raise NotImplementedError(f"camera modes other than fixed/track: {bad}")

    import jax

    # per-body joint table (scan over bodies in index order; parents come first)
    kmax = max(1, max(len(j) for j in jnt_by_body))
    tab_type = np.full((nbody, kmax), -1, np.int32)
    tab_adr = np.zeros((nbody, kmax), np.int32)
    tab_pos = np.zeros((nbody, kmax, 3), np.float32)
    tab_axis = np.zeros((nbody, kmax, 3), np.float32)
    tab_q0 = np.zeros((nbody, kmax), np.float32)
    for b_, js in enumerate(jnt_by_body):
        for k_, j in enumerate(js):
            tab_type[b_, k_], tab_adr[b_, k_] = jtype[j], jadr[j]
            tab_pos[b_, k_], tab_axis[b_, k_] = jpos[j], jaxis[j]
            tab_q0[b_, k_] = qpos0[jadr[j]]
    is_mocap = mocapid >= 0
    mocap_idx = np.maximum(mocapid, 0)

    def rot(q, v):
        return _quat_mat(q) @ v

    def fk(qpos, mocap_pos, mocap_quat, body_pos, body_quat):
        qpad = jnp.concatenate([qpos, jnp.zeros(7, qpos.dtype)])

        def body_step(carry, xs):
            xpos_all, xquat_all = carry
            b, p, mk, mi, bpos, bquat, ttype, tadr, tpos, taxis, tq0 = xs
            pos = xpos_all[p] + rot(xquat_all[p], bpos)
            quat = _quat_mul(xquat_all[p], bquat)
            pos = jnp.where(mk, mocap_pos[mi], pos)
            quat = jnp.where(mk, _normalize(mocap_quat[mi]), quat)
            for k_ in range(kmax):
                t, a = ttype[k_], tadr[k_]
                seg = jax.lax.dynamic_slice(qpad, (a,), (7,))
                anchor = rot(quat, tpos[k_]) + pos
                ang = (seg[0] - tq0[k_]) * 0.5
                q_h = _quat_mul(quat, jnp.concatenate([jnp.cos(ang)[None], jnp.sin(ang) * taxis[k_]]))
                q_b = _quat_mul(quat, _normalize(seg[0:4] + jnp.where(t == 1, 0.0, 1.0) * jnp.array([1.0, 0, 0, 0])))
                anchor_s = anchor + rot(quat, taxis[k_]) * (seg[0] - tq0[k_])
                nq = jnp.where(t == 3, q_h, jnp.where(t == 1, q_b, quat))
                nq = _normalize(nq)
                na = jnp.where(t == 2, anchor_s, anchor)
                npos = na - rot(nq, tpos[k_])
                # free joint: position and orientation straight from qpos
                npos = jnp.where(t == 0, seg[0:3], npos)
                nq = jnp.where(t == 0, _normalize(seg[3:7] + jnp.where(t == 0, 0.0, 1.0) * jnp.array([1.0, 0, 0, 0])), nq)
                pos = jnp.where(t >= 0, npos, pos)
                quat = jnp.where(t >= 0, nq, quat)
            quat = _normalize(quat)
            return (xpos_all.at[b].set(pos), xquat_all.at[b].set(quat)), None

        x0 = jnp.zeros((nbody, 3), jnp.float32)
        q0 = jnp.zeros((nbody, 4), jnp.float32).at[:, 0].set(1.0)
        idx = np.arange(1, nbody)
        xs = (jnp.asarray(idx), jnp.asarray(parent[idx]), jnp.asarray(is_mocap[idx]),
              jnp.asarray(mocap_idx[idx]), body_pos[idx].astype(jnp.float32),
              body_quat[idx].astype(jnp.float32), jnp.asarray(tab_type[idx]),
              jnp.asarray(tab_adr[idx]), jnp.asarray(tab_pos[idx]), jnp.asarray(tab_axis[idx]),
              jnp.asarray(tab_q0[idx]))
        (xpos, xquat), _ = jax.lax.scan(body_step, (x0, q0), xs)

        def place(bodies, lpos, lquat):
            q = _quat_mul(xquat[bodies], lquat)
            return (xpos[bodies] + jnp.einsum("nij,nj->ni", _quat_mat(xquat[bodies]), lpos),
                    _quat_mat(q))

        gx, gm = place(geom_body, geom_pos, geom_quat)
        sx, sm = place(site_body, site_pos, site_quat)
        cx, cm = place(cam_body, cam_pos, cam_quat)
        track = jnp.asarray(cam_mode == 1)
        cx = jnp.where(track[:, None], xpos[cam_body] + cam_pos0, cx)
        cm = jnp.where(track[:, None, None], cam_mat0, cm)
        return {"geom_xpos": gx, "geom_xmat": gm, "site_xpos": sx, "site_xmat": sm,
                "cam_xpos": cx, "cam_xmat": cm, "xpos": xpos, "xquat": xquat}

    return fk


# ----------------------------------------------------------------------------- renderer


def render_model(model):
    """A render-only copy of ``model`` that ``mjx.put_model`` accepts (no collisions)."""
    m = copy.deepcopy(model)
    m.geom_contype[:] = 0
    m.geom_conaffinity[:] = 0
    return m


def camera_rays(fovy_deg: float, resolution: int) -> np.ndarray:
    """(R*R, 3) camera-frame ray directions through pixel centres (row 0 = top), z = -1."""
    half = np.tan(np.deg2rad(fovy_deg) / 2.0)
    c = (np.arange(resolution) + 0.5) / resolution * 2.0 - 1.0
    x = c * half  # columns, left to right
    y = -c * half  # rows, top to bottom
    X, Y = np.meshgrid(x, y)  # (rows, cols)
    return np.stack([X, Y, -np.ones_like(X)], axis=-1).reshape(-1, 3)


def _pad_chunks(tris: np.ndarray, elem: np.ndarray, chunk: int):
    n = len(tris)
    total = max(chunk, -(-n // chunk) * chunk)
    pad = total - n
    tris = np.concatenate([tris, np.zeros((pad, 3, 3), tris.dtype)])  # degenerate: never hit
    elem = np.concatenate([elem, np.zeros((pad,), elem.dtype)])
    return tris.reshape(-1, chunk, 3, 3), elem.reshape(-1, chunk)


# XLA options of the jitted batch render. GPU autotuning off: with it on, XLA's GPU backend
# autotuned the (ray, triangle) min-reduction fusion for minutes ("Very slow compile" on
# "input_reduce_fusion"; > 150 s at 64 rays x batch 256, precomputed or fused terms, H100,
# 2026-12-16); off, it compiled in 2.7 s and rendered 1449 masks/s
# (bench/mask_compile_sweep.sh, docs/DATA.md). The option exists on every backend; only the GPU
# one autotunes. LLVM's level is pinned to XLA's default (3): the render and the kinematics are
# execution-bound, and a process-wide --xla_backend_optimization_level=0 (the test suite's, to
# compile tiny models faster) made the MJX kinematics test 4.5x slower on CPU.
RENDER_COMPILER_OPTIONS = {"xla_gpu_autotune_level": 0, "xla_backend_optimization_level": 3}


class ArmMaskRenderer:
    """Batched arm masks of one MuJoCo model seen from ``camera`` at ``resolution`` rays.

    ``render(qpos (N, nq), mocap_pos=None (N, nmocap, 3), mocap_quat=None (N, nmocap, 4),
    body_pos=None ((N,) nbody, 3), body_quat=None ((N,) nbody, 4), site_xpos=None
    (N, nsite, 3)) -> np.ndarray bool (N, R, R)``; missing inputs default to the model's
    values (mocap: ``mj_resetData``'s). Arrays of shape without N are broadcast.

    Args:
      model: ``mujoco.MjModel`` (not modified; a render-only copy is made).
      camera: camera name.
      resolution: rays per side R.
      batch_size: frames per jitted call (inputs are padded to a multiple).
      max_elements: bound on frames x rays x triangle chunk per scan step (memory).
      include_head: count the Sawyer ``head`` as arm (default False; see module doc).
      rotate: rotate 180 degrees (default: True for corner* cameras, like the images).
      mesh_cell: mesh decimation cell in metres (vertex clustering); 0 (default) = full
        meshes (exact; IoU 1.000 vs GL at 32 rays); "auto" = half
        the footprint of one ray at the arm's nearest distance from the camera (in the
        reset pose, minus 0.3 m): ~2x faster, grid IoU ~0.993.
      kinematics: "jax" (:func:`make_forward_kinematics`, default) or "mjx"
        (``mjx.kinematics`` + ``mjx.camlight`` on the render-only model; slow on CPU).
      precompute_triangles: compute every triangle's ray-independent terms before the
        chunk scan instead of inside it (default: on for accelerators, off on CPU; see
        ``nearest`` below). The masks are the same either way.
      compiler_options: XLA options for the jitted batch render and kinematics (default
        :data:`RENDER_COMPILER_OPTIONS`: GPU autotuning off, without which the H100 spent
        minutes compiling it, and LLVM at its default level whatever XLA_FLAGS say);
        ``{}`` compiles with the process's XLA settings.
    """

    def __init__(self, model, camera: str = "corner4", resolution: int = 64, batch_size: int = 32,
                 max_elements: int | None = None, include_head: bool = False,
                 rotate: bool | None = None, mesh_cell: float | str = 0.0,
                 kinematics: str = "jax", precompute_triangles: bool | None = None,
                 compiler_options: dict | None = None):
        import jax
        import jax.numpy as jnp
        import mujoco

        self.camera = camera
        self.resolution = int(resolution)
        self.batch_size = int(batch_size)
        self.include_head = include_head
        self.rotate = camera.startswith("corner") if rotate is None else bool(rotate)
        self.cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self.cam_id < 0:
            raise ValueError(f"model has no camera {camera!r}")
        self.model = render_model(model)
        m = self.model
        self.nq, self.nmocap, self.nbody, self.nsite = m.nq, m.nmocap, m.nbody, m.nsite
        if max_elements is None:
            max_elements = (1 << 27) if jax.default_backend() != "cpu" else (1 << 22)
        if precompute_triangles is None:
            precompute_triangles = jax.default_backend() != "cpu"
        self.precompute_triangles = bool(precompute_triangles)
        self.max_elements = int(max_elements)

        # defaults
        d0 = mujoco.MjData(m)
        mujoco.mj_resetData(m, d0)
        self._default_mocap_pos = d0.mocap_pos.copy()
        self._default_mocap_quat = d0.mocap_quat.copy()

        fovy = float(m.cam_fovy[self.cam_id])
        if mesh_cell == "auto":
            mujoco.mj_forward(m, d0)
            arm_ids = arm_body_ids(m, include_head)
            dist = np.linalg.norm(d0.xpos[arm_ids] - d0.cam_xpos[self.cam_id], axis=-1).min()
            dist = max(0.2, float(dist) - 0.3)
            mesh_cell = 0.5 * dist * 2 * np.tan(np.deg2rad(fovy) / 2) / self.resolution
        self.mesh_cell = float(mesh_cell)

        # triangles, split arm / other
        elems = scene_elements(m, include_head, mesh_cell=self.mesh_cell)
        self.elements = [(k, i, a) for k, i, a, _ in elems]
        ngeom = m.ngeom
        groups = {True: ([], []), False: ([], [])}
        for kind, idx, is_arm, tris in elems:
            slot = idx if kind == "geom" else ngeom + idx  # index into [geoms; sites] poses
            groups[is_arm][0].append(tris)
            groups[is_arm][1].append(np.full((len(tris),), slot, np.int32))
        self.num_triangles = {k: int(sum(len(t) for t in v[0])) for k, v in
                              (("arm", groups[True]), ("other", groups[False]))}
        R2 = self.resolution ** 2
        chunk = max(64, min(8192, self.max_elements // max(1, self.batch_size * R2)))
        chunk = 1 << int(np.floor(np.log2(chunk)))
        self.chunk = chunk
        packed = {}
        for key, is_arm in (("arm", True), ("other", False)):
            tris = np.concatenate(groups[is_arm][0]) if groups[is_arm][0] else np.zeros((0, 3, 3))
            elem = np.concatenate(groups[is_arm][1]) if groups[is_arm][1] else np.zeros((0,), np.int32)
            c = min(chunk, max(64, 1 << int(np.ceil(np.log2(max(len(tris), 1))))))
            packed[key] = _pad_chunks(tris.astype(np.float32), elem, c)

        rays = jnp.asarray(camera_rays(fovy, self.resolution), jnp.float32)  # (R2, 3)
        near = float(m.vis.map.znear * m.stat.extent)
        far = float(m.vis.map.zfar * m.stat.extent)
        cam_id = self.cam_id
        res = self.resolution
        rotate_img = self.rotate
        # the scene (triangles, element ids, rays: ~2.6 MB at full meshes) is an ARGUMENT of
        # the jitted render, not a closed-over constant: closed over, it was embedded in the
        # HLO (6.1M characters at 64 rays) and the GPU backend did not finish compiling the
        # fused intersection + min-reduction in 300 s (H100, 2026-12-15); CPU compiled it in ~1 s
        self._scene = {"rays": rays,
                       "arm": (jnp.asarray(packed["arm"][0]), jnp.asarray(packed["arm"][1])),
                       "other": (jnp.asarray(packed["other"][0]), jnp.asarray(packed["other"][1]))}
        if kinematics == "mjx":
            # imported only here: mujoco.mjx pulls in trimesh (for mesh collisions), which the
            # pure-JAX path does not need (the GPU image has no trimesh)
            from mujoco import mjx

            mx = mjx.put_model(m)
            dx0 = mjx.make_data(mx)

            def kin(qpos, mocap_pos, mocap_quat, body_pos, body_quat):
                mxf = mx.replace(body_pos=body_pos, body_quat=body_quat)
                d = dx0.replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat)
                d = mjx.kinematics(mxf, d)
                d = mjx.com_pos(mxf, d)
                d = mjx.camlight(mxf, d)
                return {"geom_xpos": d.geom_xpos, "geom_xmat": d.geom_xmat.reshape(-1, 3, 3),
                        "site_xpos": d.site_xpos, "site_xmat": d.site_xmat.reshape(-1, 3, 3),
                        "cam_xpos": d.cam_xpos, "cam_xmat": d.cam_xmat.reshape(-1, 3, 3)}
        elif kinematics == "jax":
            kin = make_forward_kinematics(m)
        else:
            raise ValueError(f"kinematics must be 'jax' or 'mjx', got {kinematics!r}")
        self.kinematics = kinematics

        def triangle_terms(origin, pos, mat, tl, el):
            """Posed vertices and the ray-independent terms of the Moller-Trumbore test:
            n = e2 x e1, a = e2 x T, q = T x e1 (..., C, 3) and tnum = e2 . q (..., C)."""
            v = pos[el][..., None, :] + jnp.einsum("...ij,...kj->...ki", mat[el], tl,
                                                   precision=jax.lax.Precision.HIGHEST)
            v0, v1, v2 = v[..., 0, :], v[..., 1, :], v[..., 2, :]
            e1, e2, T = v1 - v0, v2 - v0, origin - v0
            q = jnp.cross(T, e1)
            return jnp.cross(e2, e1), jnp.cross(e2, T), q, (e2 * q).sum(-1)

        def chunk_min(tmin, dirs, n, a, q, tnum):
            """Per (ray, triangle): det = d.n, u = d.a, w = d.q, the hit test; running min."""
            dx, dy, dz = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
            det = dx * n[None, :, 0] + dy * n[None, :, 1] + dz * n[None, :, 2]
            u = dx * a[None, :, 0] + dy * a[None, :, 1] + dz * a[None, :, 2]
            w = dx * q[None, :, 0] + dy * q[None, :, 1] + dz * q[None, :, 2]
            tn = tnum[None, :]
            hit = (det > 0) & (u >= 0) & (w >= 0) & (u + w <= det) & (tn > near * det) & (tn < far * det)
            t = jnp.where(hit, tn / jnp.where(hit, det, 1.0), jnp.inf)
            return jnp.minimum(tmin, t.min(axis=1))

        def nearest(origin, dirs, pos, mat, tris, elem):
            """Nearest front-face depth per ray over all chunks: (R2,).

            Fused (CPU default): each scan step computes its chunk's triangle terms and the
            (ray, triangle) tests together. Precomputed (accelerator default): the terms of all
            triangles first, outside the scan, so the (ray, triangle) reduction kernel only
            reads them. Fused, XLA's GPU backend took 4 min 19 s to compile that kernel on an
            H100 (datagen, 2026-12-15); on 2 CPU cores the fused form is 3.6x faster (23.8 vs
            6.7 masks/s at 32 rays, ``bench/masks.py --rays 32 --batch 8 --precompute 0,1``). Both give the same masks (tests/test_masks.py).
            """
            tmin0 = jnp.full((dirs.shape[0],), jnp.inf, jnp.float32)
            if self.precompute_triangles:
                terms = triangle_terms(origin, pos, mat, tris, elem)  # (chunks, C, ...)
                tmin, _ = jax.lax.scan(lambda t, xs: (chunk_min(t, dirs, *xs), None), tmin0, terms)
                return tmin

            def step(tmin, xs):
                tl, el = xs  # (C, 3, 3), (C,)
                return chunk_min(tmin, dirs, *triangle_terms(origin, pos, mat, tl, el)), None

            tmin, _ = jax.lax.scan(step, tmin0, (tris, elem))
            return tmin

        def one_frame(qpos, mocap_pos, mocap_quat, body_pos, body_quat, site_xpos, use_site, scene):
            k = kin(qpos, mocap_pos, mocap_quat, body_pos, body_quat)
            origin = k["cam_xpos"][cam_id].astype(jnp.float32)
            cmat = k["cam_xmat"][cam_id].astype(jnp.float32)
            dirs = scene["rays"] @ cmat.T  # world-frame directions (depth units along the view axis)
            sx = jnp.where(use_site, site_xpos, k["site_xpos"])
            pos = jnp.concatenate([k["geom_xpos"], sx], 0).astype(jnp.float32)
            mat = jnp.concatenate([k["geom_xmat"], k["site_xmat"]], 0).astype(jnp.float32)
            t_arm = nearest(origin, dirs, pos, mat, *scene["arm"])
            t_other = nearest(origin, dirs, pos, mat, *scene["other"])
            mask = (t_arm < t_other).reshape(res, res)
            if rotate_img:
                mask = mask[::-1, ::-1]
            return mask

        self.compiler_options = dict(RENDER_COMPILER_OPTIONS if compiler_options is None else compiler_options)
        self._kin = jax.jit(jax.vmap(kin), compiler_options=self.compiler_options)
        self._render_batch = jax.jit(jax.vmap(one_frame, in_axes=(0, 0, 0, 0, 0, 0, None, None)),
                                     compiler_options=self.compiler_options)
        self._jnp = jnp

    # ------------------------------------------------------------------ inputs
    def _prep(self, x, default, n, shape):
        if x is None:
            x = default
        x = np.asarray(x, np.float64)
        if x.shape == shape:
            x = np.broadcast_to(x, (n,) + shape)
        if x.shape != (n,) + shape:
            raise ValueError(f"expected shape {(n,) + shape} or {shape}, got {x.shape}")
        return x

    def reference_inputs(self) -> tuple:
        """Positional inputs of the jitted batch render for ``batch_size`` copies of the model's
        reference pose (``qpos0``, ``mj_resetData``'s mocap, the model's body poses; sites from
        kinematics): ``(qpos, mocap_pos, mocap_quat, body_pos, body_quat, site_xpos, use_site,
        scene)``, for :meth:`lower` and for calling its compiled executable directly."""
        b, f32, m = self.batch_size, np.float32, self.model
        rep = lambda x: np.repeat(np.asarray(x, f32)[None], b, 0)  # noqa: E731
        return (rep(m.qpos0), rep(self._default_mocap_pos), rep(self._default_mocap_quat),
                rep(m.body_pos), rep(m.body_quat), np.zeros((b, self.nsite, 3), f32), False, self._scene)

    def lower(self):
        """The jitted batch render lowered for this renderer's batch size (``jax.stages.Lowered``:
        ``.as_text()``, ``.compile()``), e.g. to time its compilation apart from rendering."""
        return self._render_batch.lower(*self.reference_inputs())

    def render(self, qpos, mocap_pos=None, mocap_quat=None, body_pos=None, body_quat=None,
               site_xpos=None) -> np.ndarray:
        """(N, R, R) bool arm masks (see class doc)."""
        qpos = np.asarray(qpos, np.float64)
        if qpos.ndim == 1:
            qpos = qpos[None]
        n = qpos.shape[0]
        m = self.model
        args = [
            self._prep(qpos, None, n, (self.nq,)),
            self._prep(mocap_pos, self._default_mocap_pos, n, (self.nmocap, 3)),
            self._prep(mocap_quat, self._default_mocap_quat, n, (self.nmocap, 4)),
            self._prep(body_pos, m.body_pos, n, (self.nbody, 3)),
            self._prep(body_quat, m.body_quat, n, (self.nbody, 4)),
        ]
        b = self.batch_size
        out = []
        for s in range(0, n, b):
            chunk = [a[s:s + b] for a in args]
            k = len(chunk[0])
            if k < b:  # pad to the compiled batch size
                chunk = [np.concatenate([c, np.repeat(c[-1:], b - k, 0)]) for c in chunk]
            jchunk = [self._jnp.asarray(c, self._jnp.float32) for c in chunk]
            if site_xpos is None:
                sx, use = np.zeros((b, self.nsite, 3), np.float32), False
            else:
                sx, use = np.asarray(site_xpos[s:s + b], np.float32), True
                if k < b:
                    sx = np.concatenate([sx, np.repeat(sx[-1:], b - k, 0)])
            masks = self._render_batch(*jchunk, self._jnp.asarray(sx), use, self._scene)
            out.append(np.asarray(masks)[:k])
        return np.concatenate(out) if out else np.zeros((0, self.resolution, self.resolution), bool)


def renderer_for_task(task: str, camera: str = "corner4", resolution: int = 64, seed: int = 0,
                      **kwargs) -> ArmMaskRenderer:
    """An :class:`ArmMaskRenderer` on the MuJoCo model of ``task`` (layout of ``seed``)."""
    from mw_jax import envs

    env = envs.make_env(task, seed, image_size=max(8, resolution), camera=camera)
    try:
        return ArmMaskRenderer(env.model, camera, resolution, **kwargs)
    finally:
        env.close()


# ----------------------------------------------------------------------------- ground truth


def gl_arm_mask(model, data, camera: str, size: int, include_head: bool = False, renderer=None,
                rotate: bool | None = None) -> np.ndarray:
    """MuJoCo's own OpenGL segmentation -> (size, size) bool arm mask (reference).

    A pixel is arm if its nearest element is a geom or site on an arm body."""
    import mujoco

    own = renderer is None
    r = renderer or mujoco.Renderer(model, size, size)
    try:
        r.enable_segmentation_rendering()
        r.update_scene(data, camera=camera)
        seg = r.render()
    finally:
        if own:
            r.close()
    arm = np.zeros(model.nbody, bool)
    arm[arm_body_ids(model, include_head)] = True
    ids, types = seg[..., 0], seg[..., 1]
    geom_arm = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & arm[model.geom_bodyid[np.clip(ids, 0, model.ngeom - 1)]]
    site_arm = (types == int(mujoco.mjtObj.mjOBJ_SITE)) & arm[model.site_bodyid[np.clip(ids, 0, max(model.nsite - 1, 0))]]
    mask = geom_arm | site_arm
    rotate = camera.startswith("corner") if rotate is None else rotate
    return mask[::-1, ::-1].copy() if rotate else mask


# ----------------------------------------------------------------------------- targets


def area_fractions(masks: np.ndarray, grid: int) -> np.ndarray:
    """(..., R, R) masks -> (..., grid, grid) float32 fraction of arm pixels per cell."""
    masks = np.asarray(masks)
    *lead, h, w = masks.shape
    if h % grid or w % grid:
        raise ValueError(f"mask resolution {h}x{w} is not a multiple of grid {grid}")
    x = masks.reshape(*lead, grid, h // grid, grid, w // grid).astype(np.float32)
    return x.mean(axis=(-3, -1))


def motion_targets(fractions, eps: float = 1e-3):
    """(..., grid, grid) area fractions -> mu (..., grid*grid): + eps, normalised to sum 1.

    Row-major flattening, matching the visual tokens' order. Works on numpy or jax arrays.
    """
    xp = np if isinstance(fractions, np.ndarray) else _jnp()
    f = xp.asarray(fractions, dtype=xp.float32)
    f = f.reshape(f.shape[:-2] + (f.shape[-2] * f.shape[-1],)) + eps
    return f / f.sum(axis=-1, keepdims=True)


@functools.lru_cache(None)
def _jnp():
    import jax.numpy as jnp

    return jnp


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean arrays (1.0 if both are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def soft_iou(fa: np.ndarray, fb: np.ndarray) -> float:
    """IoU of area fractions: sum(min) / sum(max) (1.0 if both are zero)."""
    den = np.maximum(fa, fb).sum()
    return 1.0 if den == 0 else float(np.minimum(fa, fb).sum() / den)


def pack_masks(masks: np.ndarray) -> np.ndarray:
    """(N, R, R) bool -> (N, R, ceil(R/8)) uint8 (np.packbits along the last axis)."""
    return np.packbits(np.asarray(masks, bool), axis=-1)


def unpack_masks(packed: np.ndarray, resolution: int) -> np.ndarray:
    return np.unpackbits(packed, axis=-1, count=resolution).astype(bool)
