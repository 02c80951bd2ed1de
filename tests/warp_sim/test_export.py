"""Export and inspection: rollout files, USD stages read back with pxr, videos, plots, CLI."""

from __future__ import annotations

import importlib.util
import json
import os
import time
import warnings

import numpy as np
import pytest

from warp_sim.model import (GEOM_BOX, GEOM_CAPSULE, GEOM_PLANE, GEOM_SPHERE, JOINT_FREE,
                            JOINT_HINGE, Model)
from warp_sim.export import (Heightfield, Rollout, RolloutRecorder, load_rollout, plot_per_clip_errors,
                             plot_training_curves, render_frame, save_rollout, write_usd,
                             write_video)
from warp_sim.export.video import Renderer

pxr = pytest.importorskip("pxr")
from pxr import Gf, Usd, UsdGeom  # noqa: E402

TOL = 1e-5


# ------------------------------------------------------------------------------------------------
# helpers: a hand-built model and rollouts on known trajectories


def make_model(geoms, body_names, body_parent, name="tiny") -> Model:
    """A Model with the given geoms [(name, type, body, pos, quat_xyzw, size, rgba)]; body 0 has a
    free joint, every other body one hinge about y. Every field is filled with numpy arrays."""
    nb = len(body_names)
    f32, i32 = np.float32, np.int32
    jnt_type = [JOINT_FREE] + [JOINT_HINGE] * (nb - 1)
    dof_num = [6] + [1] * (nb - 1)
    dof_adr = np.concatenate([[0], np.cumsum(dof_num)[:-1]]).astype(i32)
    qpos_adr = np.concatenate([[0], 7 + np.arange(nb - 1)]).astype(i32)
    nv, nq, nu = int(sum(dof_num)), 7 + nb - 1, nb - 1
    dof_jnt = np.repeat(np.arange(nb), dof_num).astype(i32)
    ident = np.tile(np.array([0, 0, 0, 1], f32), (nb, 1))
    ng = len(geoms)
    model = Model(
        name=name, source="<test_export>", timestep=1.0 / 240.0,
        gravity=np.array([0, 0, -9.81], f32),
        body_name=list(body_names), body_parent=np.asarray(body_parent, i32),
        body_offset_pos=np.tile(np.array([0, 0, 0.3], f32), (nb, 1)), body_offset_quat=ident.copy(),
        body_mass=np.ones(nb, f32), body_ipos=np.zeros((nb, 3), f32), body_iquat=ident.copy(),
        body_inertia=np.full((nb, 3), 0.01, f32), body_jnt_adr=np.arange(nb, dtype=i32),
        body_jnt_num=np.ones(nb, i32), body_dof_adr=dof_adr, body_dof_num=np.asarray(dof_num, i32),
        jnt_name=[f"j{b}" for b in range(nb)], jnt_type=np.asarray(jnt_type, i32),
        jnt_body=np.arange(nb, dtype=i32), jnt_qpos_adr=qpos_adr, jnt_dof_adr=dof_adr.copy(),
        jnt_pos=np.zeros((nb, 3), f32), jnt_axis=np.tile(np.array([0, 1, 0], f32), (nb, 1)),
        jnt_limited=np.zeros(nb, bool), jnt_range=np.zeros((nb, 2), f32),
        jnt_stiffness=np.zeros(nb, f32), jnt_springref=np.zeros(nb, f32),
        dof_jnt=dof_jnt, dof_body=dof_jnt.copy(), dof_damping=np.zeros(nv, f32),
        dof_armature=np.zeros(nv, f32),
        qpos0=np.concatenate([[0, 0, 1, 0, 0, 0, 1], np.zeros(nb - 1)]).astype(f32),
        geom_name=[g[0] for g in geoms], geom_type=np.array([g[1] for g in geoms], i32),
        geom_body=np.array([g[2] for g in geoms], i32),
        geom_pos=np.array([g[3] for g in geoms], f32).reshape(ng, 3),
        geom_quat=np.array([g[4] for g in geoms], f32).reshape(ng, 4),
        geom_size=np.array([g[5] for g in geoms], f32).reshape(ng, 3),
        geom_friction=np.tile(np.array([1.0, 0.005, 1e-4], f32), (ng, 1)),
        geom_contype=np.ones(ng, i32), geom_conaffinity=np.ones(ng, i32),
        geom_rgba=np.array([g[6] for g in geoms], f32).reshape(ng, 4),
        actuator_name=[f"a{b}" for b in range(1, nb)], actuator_type=np.zeros(nu, i32),
        actuator_dof=dof_adr[1:].copy(), actuator_gear=np.ones(nu, f32),
        actuator_ctrllimited=np.zeros(nu, bool), actuator_ctrlrange=np.zeros((nu, 2), f32),
        actuator_forcelimited=np.zeros(nu, bool), actuator_forcerange=np.zeros((nu, 2), f32),
        actuator_kp=np.zeros(nu, f32), actuator_kv=np.zeros(nu, f32),
    )
    model.validate()
    return model


def _axis_angle_quat(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    angle = np.asarray(angle, float)[..., None]
    return np.concatenate([np.sin(angle / 2) * axis, np.cos(angle / 2)], axis=-1)


def _quat_matrix(q):
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


TILT = _axis_angle_quat([1, 0, 0], 0.3).tolist()  # geom-local rotations, not identities


@pytest.fixture(scope="module")
def tiny_model() -> Model:
    """torso (sphere) <- leg (capsule) <- foot (box), plus a world plane."""
    geoms = [
        ("floor", GEOM_PLANE, -1, [0, 0, 0], [0, 0, 0, 1], [0, 0, 1], [0.8, 0.8, 0.8, 1]),
        ("torso_geom", GEOM_SPHERE, 0, [0.0, 0.0, 0.05], [0, 0, 0, 1], [0.15, 0, 0],
         [0.9, 0.3, 0.3, 1]),
        ("leg_geom", GEOM_CAPSULE, 1, [0.0, 0.02, -0.2], TILT, [0.06, 0.18, 0],
         [0.3, 0.9, 0.3, 1]),
        ("foot_geom", GEOM_BOX, 2, [0.05, 0.0, -0.03], _axis_angle_quat([0, 0, 1], 0.4).tolist(),
         [0.12, 0.05, 0.03], [0.3, 0.3, 0.9, 1]),
    ]
    return make_model(geoms, ["torso", "leg", "foot"], [-1, 0, 1])


def make_rollout(T=12, W=3, nbody=3, fps=30.0, ref=True, shift=(0.0, 0.0, 0.0)) -> Rollout:
    """Bodies on known trajectories: stacked at heights 1.0 / 0.6 / 0.15, walking +x at 1 m/s,
    world k shifted 0.1 k in x, each body turning about its own tilted axis at 1 + b rad/s."""
    t = np.arange(T) / fps
    base = np.array([[0.0, 0.0, 1.0], [0.0, 0.05, 0.6], [0.05, 0.05, 0.15]])[:nbody]
    pos = np.broadcast_to(base, (T, W, nbody, 3)).copy()
    pos[..., 0] += t[:, None, None] + 0.1 * np.arange(W)[None, :, None]
    pos += np.asarray(shift)
    ang = t[:, None, None] * (1.0 + np.arange(nbody))[None, None, :] + 0.2 * np.arange(W)[None, :, None]
    quat = _axis_angle_quat([0.3, 0.2, 1.0], ang)
    kw = {}
    if ref:
        kw = dict(ref_body_pos=pos + np.array([0.0, 0.3, 0.0]),
                  ref_body_quat=_axis_angle_quat([0, 0, 1], ang))
    return Rollout(body_pos=pos, body_quat=quat, fps=fps, **kw)


# ------------------------------------------------------------------------------------------------
# rollout files and validation


def test_rollout_roundtrip(tmp_path):
    terrain = Heightfield(np.arange(12, dtype=np.float32).reshape(3, 4) * 0.01, (-1.0, -2.0), 0.5)
    r = make_rollout()
    r.terrain = terrain
    r.object_pos = r.body_pos[:, :, :1] + 1.0
    r.object_quat = r.body_quat[:, :, :1]
    r.object_geoms = [(GEOM_BOX, [0.1, 0.2, 0.3])]
    r.validate()
    path = tmp_path / "roll.npz"
    save_rollout(path, r, model_name="tiny")
    assert sorted(os.listdir(tmp_path)) == ["roll.npz"]  # no temp file left behind
    back = load_rollout(path)
    assert back.model_name == "tiny" and back.fps == 30.0
    for field in ("body_pos", "body_quat", "ref_body_pos", "ref_body_quat", "object_pos",
                  "object_quat"):
        np.testing.assert_array_equal(getattr(back, field), getattr(r, field), err_msg=field)
    np.testing.assert_array_equal(back.terrain.heights, terrain.heights)
    assert tuple(back.terrain.origin_xy) == (-1.0, -2.0) and back.terrain.spacing == 0.5
    assert back.object_geoms[0][0] == GEOM_BOX
    np.testing.assert_allclose(back.object_geoms[0][1], [0.1, 0.2, 0.3], rtol=1e-6)


def test_rollout_recorder_keeps_selected_worlds():
    torch = pytest.importorskip("torch")
    r = make_rollout(T=5, W=4)
    rec = RolloutRecorder(fps=30.0, worlds=[1, 3])
    for t in range(5):  # torch tensors as the Simulator exposes them, (num_worlds, nbody, 3/4)
        rec.append(torch.from_numpy(r.body_pos[t]), torch.from_numpy(r.body_quat[t]),
                   ref_body_pos=r.ref_body_pos[t], ref_body_quat=r.ref_body_quat[t])
    out = rec.to_rollout(model_name="tiny")
    assert out.body_pos.shape == (5, 2, 3, 3) and out.fps == 30.0
    np.testing.assert_array_equal(out.body_pos, r.body_pos[:, [1, 3]])
    np.testing.assert_array_equal(out.ref_body_quat, r.ref_body_quat[:, [1, 3]])
    with pytest.raises(ValueError, match="earlier frames"):
        rec.append(r.body_pos[0], r.body_quat[0])
    with pytest.raises(ValueError, match="nothing was recorded"):
        RolloutRecorder(30.0).to_rollout()


@pytest.mark.parametrize("T,W", [(0, 2), (4, 0)])
def test_empty_rollout_is_rejected(T, W):
    with pytest.raises(ValueError, match="body_pos.*empty"):
        Rollout(np.zeros((T, W, 3, 3)), np.zeros((T, W, 3, 4)), fps=30.0)


def test_rollout_validation_names_the_field():
    r = make_rollout()
    with pytest.raises(ValueError, match="body_quat"):
        Rollout(r.body_pos, r.body_quat[:, :, :2], fps=30.0)
    bad = r.ref_body_pos.copy()
    bad[3, 1, 2, 0] = np.nan
    with pytest.raises(ValueError, match=r"ref_body_pos.*non-finite.*\(3, 1, 2, 0\)"):
        Rollout(r.body_pos, r.body_quat, 30.0, ref_body_pos=bad, ref_body_quat=r.ref_body_quat)
    with pytest.raises(ValueError, match="ref_body_quat"):
        Rollout(r.body_pos, r.body_quat, 30.0, ref_body_pos=r.ref_body_pos)
    with pytest.raises(ValueError, match="fps"):
        Rollout(r.body_pos, r.body_quat, fps=0.0)
    with pytest.raises(ValueError, match="object_geoms"):
        Rollout(r.body_pos, r.body_quat, 30.0, object_pos=r.body_pos[:, :, :2],
                object_quat=r.body_quat[:, :, :2], object_geoms=[(GEOM_SPHERE, [0.1])])
    with pytest.raises(ValueError, match="heights"):
        Heightfield(np.zeros(5), (0, 0), 0.1)


def test_load_rollout_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        load_rollout(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", something=np.zeros(3))
    with pytest.raises(ValueError, match=r"other.npz.*body_pos"):
        load_rollout(tmp_path / "other.npz")
    with pytest.raises(FileNotFoundError, match="no_such_dir"):
        save_rollout(tmp_path / "no_such_dir" / "r.npz", make_rollout())


# ------------------------------------------------------------------------------------------------
# USD


def _open(path):
    stage = Usd.Stage.Open(str(path))
    assert stage is not None
    return stage


def _xyzw(gf_quat):
    im = gf_quat.GetImaginary()
    return np.array([im[0], im[1], im[2], gf_quat.GetReal()])


def _same_rotation(q1, q2, tol=TOL):
    return min(np.abs(q1 - q2).max(), np.abs(q1 + q2).max()) < tol


def test_usd_stage_readback(tmp_path, tiny_model):
    r = make_rollout()
    path = write_usd(tmp_path / "out.usdc", tiny_model, r)
    assert sorted(os.listdir(tmp_path)) == ["out.usdc"]
    with open(path, "rb") as f:
        assert f.read(8) == b"PXR-USDC"  # crate binary
    stage = _open(path)
    T = r.num_frames
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 30.0 and stage.GetFramesPerSecond() == 30.0
    assert stage.GetStartTimeCode() == 0 and stage.GetEndTimeCode() == T - 1
    assert stage.GetDefaultPrim().GetPath() == "/World"
    assert stage.GetDefaultPrim().IsA(UsdGeom.Xform)
    # only world 0 by default
    assert stage.GetPrimAtPath("/World/world_0").IsValid()
    assert not stage.GetPrimAtPath("/World/world_1").IsValid()

    humanoid = stage.GetPrimAtPath("/World/world_0/humanoid")
    bodies = [p for p in humanoid.GetChildren() if p.IsA(UsdGeom.Xform)]
    assert [p.GetName() for p in bodies] == tiny_model.body_name
    for b, prim in enumerate(bodies):
        translate = prim.GetAttribute("xformOp:translate")
        orient = prim.GetAttribute("xformOp:orient")
        assert translate.GetNumTimeSamples() == T and orient.GetNumTimeSamples() == T
        assert list(UsdGeom.Xformable(prim).GetXformOpOrderAttr().Get()) == [
            "xformOp:translate", "xformOp:orient"]
        for t in (0, 5, T - 1):
            np.testing.assert_allclose(np.array(translate.Get(t)), r.body_pos[t, 0, b], atol=TOL)
            q = _xyzw(orient.Get(t))
            assert _same_rotation(q, r.body_quat[t, 0, b]), (b, t, q, r.body_quat[t, 0, b])

    sphere = UsdGeom.Sphere(stage.GetPrimAtPath("/World/world_0/humanoid/torso/torso_geom"))
    assert sphere and abs(sphere.GetRadiusAttr().Get() - 0.15) < TOL
    capsule = UsdGeom.Capsule(stage.GetPrimAtPath("/World/world_0/humanoid/leg/leg_geom"))
    assert capsule and abs(capsule.GetRadiusAttr().Get() - 0.06) < TOL
    assert abs(capsule.GetHeightAttr().Get() - 0.36) < TOL and capsule.GetAxisAttr().Get() == "Z"
    cube = UsdGeom.Cube(stage.GetPrimAtPath("/World/world_0/humanoid/foot/foot_geom"))
    assert cube and cube.GetSizeAttr().Get() == 2.0
    np.testing.assert_allclose(np.array(cube.GetPrim().GetAttribute("xformOp:scale").Get()),
                               [0.12, 0.05, 0.03], atol=TOL)
    np.testing.assert_allclose(np.array(capsule.GetDisplayColorAttr().Get()[0]), [0.3, 0.9, 0.3],
                               atol=TOL)
    ground = stage.GetPrimAtPath("/World/ground/floor")
    assert ground.IsA(UsdGeom.Mesh) and len(UsdGeom.Mesh(ground).GetPointsAttr().Get()) == 4

    # Composed world transforms: geom centre and axis = body pose o geom local pose.
    for t in (0, 7):
        cache = UsdGeom.XformCache(Usd.TimeCode(t))
        m = cache.GetLocalToWorldTransform(capsule.GetPrim())
        R_body = _quat_matrix(r.body_quat[t, 0, 1].astype(np.float64))
        centre = R_body @ tiny_model.geom_pos[2] + r.body_pos[t, 0, 1]
        axis = R_body @ _quat_matrix(tiny_model.geom_quat[2]) @ [0, 0, 1]
        np.testing.assert_allclose(np.array(m.Transform(Gf.Vec3d(0, 0, 0))), centre, atol=1e-5)
        np.testing.assert_allclose(np.array(m.TransformDir(Gf.Vec3d(0, 0, 1))), axis, atol=1e-5)
        m = cache.GetLocalToWorldTransform(cube.GetPrim())
        R_body = _quat_matrix(r.body_quat[t, 0, 2].astype(np.float64))
        corner = (R_body @ (_quat_matrix(tiny_model.geom_quat[3]) @ tiny_model.geom_size[3]
                            + tiny_model.geom_pos[3]) + r.body_pos[t, 0, 2])
        np.testing.assert_allclose(np.array(m.Transform(Gf.Vec3d(1, 1, 1))), corner, atol=1e-5)


ORACLE_MJCF = """
<mujoco>
  <worldbody>
    <geom type="plane" size="5 5 0.1"/>
    <body name="root" pos="0 0 1">
      <freejoint/>
      <geom name="root_box" type="box" size="0.1 0.08 0.05" euler="10 20 30" pos="0.02 0 0.01"/>
      <body name="arm" pos="0.1 0.05 0" euler="0 40 0">
        <joint type="ball"/>
        <geom name="arm_cap" type="capsule" fromto="0 0 0 0.05 0.25 -0.1" size="0.04"/>
        <body name="hand" pos="0.05 0.25 -0.1">
          <joint type="hinge" axis="0 1 1"/>
          <geom name="hand_ball" type="sphere" size="0.05" pos="0.03 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_usd_geom_poses_match_mujoco(tmp_path):
    """Oracle: composed USD geom transforms equal MuJoCo's geom_xpos / geom_xmat at random poses
    (checks the xyzw <-> Gf.Quatf conversion and the translate/orient/scale op order)."""
    mujoco = pytest.importorskip("mujoco")
    mj = mujoco.MjModel.from_xml_string(ORACLE_MJCF)
    data = mujoco.MjData(mj)
    wxyz_to_xyzw = [1, 2, 3, 0]
    geoms = [(mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_GEOM, g) or f"g{g}", int(mj.geom_type[g]),
              int(mj.geom_bodyid[g]) - 1, mj.geom_pos[g], mj.geom_quat[g][wxyz_to_xyzw],
              mj.geom_size[g], [0.5, 0.5, 0.5, 1.0]) for g in range(mj.ngeom)]
    model = make_model(geoms, ["root", "arm", "hand"], [-1, 0, 1], name="oracle")
    rng = np.random.default_rng(3)
    T = 5
    pos, quat, geom_xpos, geom_xmat = [], [], [], []
    for _ in range(T):
        data.qpos[:3] = rng.normal(0, 0.5, 3)
        for adr in (3, 7):  # free and ball joint quaternions (wxyz)
            q = rng.normal(size=4)
            data.qpos[adr:adr + 4] = q / np.linalg.norm(q)
        data.qpos[11] = rng.uniform(-2, 2)
        mujoco.mj_kinematics(mj, data)
        pos.append(data.xpos[1:].copy())
        quat.append(data.xquat[1:][:, wxyz_to_xyzw].copy())
        geom_xpos.append(data.geom_xpos.copy())
        geom_xmat.append(data.geom_xmat.reshape(-1, 3, 3).copy())
    rollout = Rollout(np.array(pos)[:, None], np.array(quat)[:, None], fps=10.0)
    stage = _open(write_usd(tmp_path / "oracle.usdc", model, rollout))
    for t in range(T):
        cache = UsdGeom.XformCache(Usd.TimeCode(t))
        for g in range(1, mj.ngeom):  # geom 0 is the static plane
            body = model.body_name[model.geom_body[g]]
            prim = stage.GetPrimAtPath(f"/World/world_0/humanoid/{body}/{model.geom_name[g]}")
            m = cache.GetLocalToWorldTransform(prim)
            np.testing.assert_allclose(np.array(m.Transform(Gf.Vec3d(0, 0, 0))), geom_xpos[t][g],
                                       atol=1e-5)
            for axis in range(3):
                unit = np.eye(3)[axis]
                got = np.array(m.TransformDir(Gf.Vec3d(*unit)))
                if model.geom_type[g] == GEOM_BOX:  # the Cube is scaled by its half extents
                    got /= model.geom_size[g, axis]
                np.testing.assert_allclose(got, geom_xmat[t][g][:, axis], atol=1e-5)


def test_usd_side_by_side_worlds_and_ghost(tmp_path, tiny_model):
    r = make_rollout(W=3)
    path = write_usd(tmp_path / "multi.usd", tiny_model, r, worlds=[0, 2],
                     side_by_side_spacing=3.0)
    stage = _open(path)
    assert not stage.GetPrimAtPath("/World/world_1").IsValid()
    for k in (0, 2):
        for t in (0, 11):
            cache = UsdGeom.XformCache(Usd.TimeCode(t))
            for b, name in enumerate(tiny_model.body_name):
                prim = stage.GetPrimAtPath(f"/World/world_{k}/humanoid/{name}")
                world_pos = np.array(cache.GetLocalToWorldTransform(prim).ExtractTranslation())
                np.testing.assert_allclose(world_pos, r.body_pos[t, k, b] + [0, 3.0 * k, 0],
                                           atol=TOL)
        ghost = stage.GetPrimAtPath(f"/World/world_{k}/reference/leg")
        assert ghost.IsValid()
        np.testing.assert_allclose(np.array(ghost.GetAttribute("xformOp:translate").Get(4)),
                                   r.ref_body_pos[4, k, 1], atol=TOL)
        gq = _xyzw(ghost.GetAttribute("xformOp:orient").Get(4))
        assert _same_rotation(gq, r.ref_body_quat[4, k, 1])
        gprim = UsdGeom.Gprim(stage.GetPrimAtPath(f"/World/world_{k}/reference/leg/leg_geom"))
        np.testing.assert_allclose(gprim.GetDisplayOpacityAttr().Get()[0], 0.3, atol=TOL)
    # No ghost when asked, or when the rollout has no reference.
    stage = _open(write_usd(tmp_path / "noghost.usdc", tiny_model, r, ghost=False))
    assert not stage.GetPrimAtPath("/World/world_0/reference").IsValid()
    stage = _open(write_usd(tmp_path / "noref.usdc", tiny_model, make_rollout(ref=False)))
    assert not stage.GetPrimAtPath("/World/world_0/reference").IsValid()


def test_usd_text_formats(tmp_path, tiny_model):
    r = make_rollout(T=4, W=1)
    for name, ascii_flag, text in [("a.usda", None, True), ("b.usd", True, True),
                                   ("c.usd", None, False), ("d.usdc", None, False)]:
        path = write_usd(tmp_path / name, tiny_model, r, ascii=ascii_flag)
        with open(path, "rb") as f:
            head = f.read(10)
        assert head.startswith(b"#usda 1.0") == text, (name, head)
        assert head.startswith(b"PXR-USDC") == (not text), (name, head)
        assert _open(path).GetEndTimeCode() == 3
    with pytest.raises(ValueError, match=r"e\.usdc.*ascii=True"):
        write_usd(tmp_path / "e.usdc", tiny_model, r, ascii=True)


def test_usd_terrain_and_objects(tmp_path, tiny_model):
    r = make_rollout(T=6, W=1)
    heights = np.random.default_rng(1).uniform(0, 0.1, (4, 5)).astype(np.float32)
    r.terrain = Heightfield(heights, (-1.0, -0.5), 0.25)
    r.object_pos = np.broadcast_to([2.0, 0.0, 0.1], (6, 1, 1, 3)).copy()
    r.object_pos[:, 0, 0, 0] += np.arange(6) * 0.1
    r.object_quat = np.broadcast_to([0.0, 0.0, 0.0, 1.0], (6, 1, 1, 4)).copy()
    r.object_geoms = [(GEOM_SPHERE, [0.2, 0, 0])]
    r.validate()
    stage = _open(write_usd(tmp_path / "scene.usdc", tiny_model, r))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/world_0/terrain"))
    points = np.array(mesh.GetPointsAttr().Get())
    assert points.shape == (20, 3)
    counts = np.array(mesh.GetFaceVertexCountsAttr().Get())
    assert len(counts) == 2 * 3 * 4 and (counts == 3).all()
    np.testing.assert_allclose(points[7], [-1.0 + 2 * 0.25, -0.5 + 0.25, heights[1, 2]], atol=TOL)
    obj = stage.GetPrimAtPath("/World/world_0/objects/object_0")
    assert obj.GetAttribute("xformOp:translate").GetNumTimeSamples() == 6
    np.testing.assert_allclose(np.array(obj.GetAttribute("xformOp:translate").Get(3)),
                               [2.3, 0.0, 0.1], atol=TOL)
    assert UsdGeom.Sphere(stage.GetPrimAtPath("/World/world_0/objects/object_0/geom"))


def test_usd_bad_inputs(tmp_path, tiny_model):
    r = make_rollout()
    with pytest.raises(FileNotFoundError, match="nowhere"):
        write_usd(tmp_path / "nowhere" / "x.usdc", tiny_model, r)
    with pytest.raises(ValueError, match=r"x\.obj.*extension"):
        write_usd(tmp_path / "x.obj", tiny_model, r)
    with pytest.raises(ValueError, match="world 3 is out of range"):
        write_usd(tmp_path / "x.usdc", tiny_model, r, worlds=[0, 3])
    with pytest.raises(ValueError, match="2 bodies"):
        write_usd(tmp_path / "x.usdc", tiny_model, make_rollout(nbody=2))
    assert os.listdir(tmp_path) == []  # failed exports leave nothing behind


# ------------------------------------------------------------------------------------------------
# video


def _orange_mask(img):
    """Pixels of the simulated humanoid (orange; ground is grey, sky blue-grey)."""
    img = img.astype(np.int32)
    return (img[..., 0] - img[..., 2]) > 40


def test_render_frame_tracks_the_body(tiny_model):
    r = make_rollout(W=1, ref=False)
    img = render_frame(tiny_model, r, frame=0, overlay_text=False)
    assert img.shape == (360, 480, 3) and img.dtype == np.uint8
    assert img.reshape(-1, 3).std(axis=0).min() > 5.0  # not a uniform image
    mask = _orange_mask(img)
    assert 500 < mask.sum() < 0.5 * mask.size
    ys, xs = np.nonzero(mask)

    # Lift the humanoid 0.3 m: the camera tracks xy only, so its pixels move up the image.
    up = render_frame(tiny_model, make_rollout(W=1, ref=False, shift=(0, 0, 0.3)), 0,
                      overlay_text=False)
    ys_up, xs_up = np.nonzero(_orange_mask(up))
    assert ys.mean() - ys_up.mean() > 15.0, (ys.mean(), ys_up.mean())

    # Move it 0.7 m in x (not a multiple of the 1 m checker period): the camera follows, the humanoid stays put on screen, the ground moves.
    moved = render_frame(tiny_model, make_rollout(W=1, ref=False, shift=(0.7, 0, 0)), 0,
                         overlay_text=False)
    ys_m, xs_m = np.nonzero(_orange_mask(moved))
    assert abs(xs_m.mean() - xs.mean()) < 2.0 and abs(ys_m.mean() - ys.mean()) < 2.0
    assert (moved != img).any(axis=-1).sum() > 1000  # the checker shifted under it

    # Bend the leg (only body 1 and 2 move relative to the root): its pixels shift sideways.
    r2 = make_rollout(W=1, ref=False)
    r2.body_pos[:, :, 1:, 1] -= 0.4  # sideways on screen for the default 3/4 view
    bent = render_frame(tiny_model, r2, 0, overlay_text=False)
    _, xs_b = np.nonzero(_orange_mask(bent))
    assert abs(xs_b.mean() - xs.mean()) > 10.0


def test_render_frame_ghost(tiny_model):
    r = make_rollout(W=1)
    with_ghost = render_frame(tiny_model, r, 3, overlay_text=False)
    without = render_frame(tiny_model, r, 3, ghost=False, overlay_text=False)
    diff = (with_ghost.astype(int) - without.astype(int)).any(axis=-1)
    assert diff.sum() > 300
    # The ghost is translucent: where it covers the sky/ground, the background still shows.
    blend = with_ghost[diff].astype(int)
    assert blend[:, 2].mean() > blend[:, 0].mean()  # blue tint
    no_ref = render_frame(tiny_model, make_rollout(W=1, ref=False), 3, overlay_text=False)
    plain = render_frame(tiny_model, make_rollout(W=1, ref=False), 3, ghost=False,
                         overlay_text=False)
    np.testing.assert_array_equal(no_ref, plain)
    with pytest.raises(ValueError, match="frame 99"):
        render_frame(tiny_model, r, 99)


def test_render_frame_terrain_and_objects(tiny_model):
    r = make_rollout(W=1, ref=False)
    bare = render_frame(tiny_model, r, 0, overlay_text=False)
    gx = np.arange(40) * 0.1 - 2.0
    heights = np.where(gx > 0.8, 0.4, 0.0)[None, :].repeat(30, axis=0)  # a 0.4 m step ahead
    r.terrain = Heightfield(heights.astype(np.float32), (-2.0, -1.5), 0.1)
    r.validate()
    terrain = render_frame(tiny_model, r, 0, overlay_text=False)
    assert (terrain != bare).any(axis=-1).sum() > 2000
    r.object_pos = np.broadcast_to([0.6, -0.6, 0.3], (r.num_frames, 1, 1, 3)).copy()
    r.object_quat = np.broadcast_to([0.0, 0.0, 0.0, 1.0], (r.num_frames, 1, 1, 4)).copy()
    r.object_geoms = [(GEOM_BOX, [0.15, 0.15, 0.15])]
    r.validate()
    scene = render_frame(tiny_model, r, 0, overlay_text=False)

    def yellow(img):  # the object's colour: red and green well above blue, red close to green
        img = img.astype(int)
        return ((img[..., 1] - img[..., 2] > 40) & (np.abs(img[..., 0] - img[..., 1]) < 30)).sum()

    assert yellow(scene) - yellow(terrain) > 200


def test_write_video_mp4_and_gif(tmp_path, tiny_model):
    import imageio.v2 as imageio
    import imageio.v3 as iio

    r = make_rollout(T=20, W=2)
    n = write_video(tmp_path / "clip.mp4", tiny_model, r, world=1, width=160, height=120)
    assert n == 20
    reader = imageio.get_reader(tmp_path / "clip.mp4")
    try:
        assert reader.count_frames() == 20
        assert reader.get_meta_data()["size"] == (160, 120)
        assert abs(reader.get_meta_data()["fps"] - 30.0) < 1e-6
    finally:
        reader.close()
    n = write_video(tmp_path / "clip.gif", tiny_model, r, width=96, height=72)
    frames = iio.imread(tmp_path / "clip.gif", index=None)
    assert n == 20 and frames.shape[0] == 20 and frames.shape[1:3] == (72, 96)
    from PIL import Image
    with Image.open(tmp_path / "clip.gif") as gif:  # 30 fps; GIF stores whole centiseconds
        assert 30 <= gif.info["duration"] <= 40 and gif.info["loop"] == 0
    assert sorted(os.listdir(tmp_path)) == ["clip.gif", "clip.mp4"]


def test_write_video_bad_inputs(tmp_path, tiny_model):
    r = make_rollout(T=3, W=1)
    with pytest.raises(ValueError, match=r"clip\.avi.*extension"):
        write_video(tmp_path / "clip.avi", tiny_model, r)
    with pytest.raises(FileNotFoundError, match="missing_dir"):
        write_video(tmp_path / "missing_dir" / "clip.mp4", tiny_model, r)
    with pytest.raises(ValueError, match="even"):
        write_video(tmp_path / "clip.mp4", tiny_model, r, width=161, height=120)
    with pytest.raises(ValueError, match="world 1 is out of range"):
        write_video(tmp_path / "clip.mp4", tiny_model, r, world=1)
    assert os.listdir(tmp_path) == []


def test_render_speed_humanoid_sized():
    """>= 15 frames/s at 480x360 for a 24-body model with its ghost (spec; ~5x margin here)."""
    nb = 24
    geoms = [("floor", GEOM_PLANE, -1, [0, 0, 0], [0, 0, 0, 1], [0, 0, 1], [1, 1, 1, 1])]
    for b in range(nb):
        gtype = (GEOM_SPHERE, GEOM_CAPSULE, GEOM_CAPSULE, GEOM_BOX)[b % 4]
        geoms.append((f"g{b}", gtype, b, [0, 0, -0.1], [0, 0, 0, 1], [0.05, 0.1, 0.04],
                      [1, 1, 1, 1]))
    model = make_model(geoms, [f"b{b}" for b in range(nb)], np.arange(-1, nb - 1))
    T = 30
    pos = np.zeros((T, 1, nb, 3))
    pos[..., 0] = 0.2 * np.cos(np.arange(nb))
    pos[..., 1] = 0.2 * np.sin(np.arange(nb))
    pos[..., 2] = np.linspace(1.6, 0.1, nb)
    pos[..., 0] += np.linspace(0, 1, T)[:, None, None]
    quat = _axis_angle_quat([1, 0, 0], np.linspace(0, 1, T)[:, None, None] * np.ones((1, 1, nb)))
    r = Rollout(pos, quat, 30.0, ref_body_pos=pos + [0, 0.2, 0], ref_body_quat=quat)
    renderer = Renderer(model, 480, 360)
    renderer.render(r, 0)
    start = time.perf_counter()
    for f in range(T):
        renderer.render(r, f)
    fps = T / (time.perf_counter() - start)
    assert fps >= 15.0, f"{fps:.1f} frames/s"


# ------------------------------------------------------------------------------------------------
# plots


def _write_log(path, lines):
    path.write_text("\n".join(lines) + "\n")
    return path


def test_plot_training_curves(tmp_path):
    import imageio.v3 as iio

    lines = [json.dumps({"iter": i, "samples": 1000 * i, "time_s": 0.5 * i,
                         "reward": 0.1 * i, "success": i / 10, "mpjpe_g_mm": 80.0 - i,
                         "note": "text is ignored"}) for i in range(10)]
    lines.insert(3, '{"iter": 3, "samples": 30')  # truncated line (e.g. a crash mid-write)
    log = _write_log(tmp_path / "train.jsonl", lines)
    with pytest.warns(UserWarning, match=r"train\.jsonl:4: skipped malformed"):
        keys = plot_training_curves(log, tmp_path / "curves.png")
    assert keys == ["reward", "success", "mpjpe_g_mm"]
    img = iio.imread(tmp_path / "curves.png")
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    assert img[..., :3].reshape(-1, 3).std(axis=0).max() > 10  # something was drawn
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert plot_training_curves(log, tmp_path / "one.png", keys=["reward"]) == ["reward"]
        with pytest.raises(ValueError, match="nope"):
            plot_training_curves(log, tmp_path / "bad.png", keys=["nope"])


def test_plot_training_curves_all_malformed(tmp_path):
    log = _write_log(tmp_path / "broken.jsonl", ["not json", "[1, 2]", '{"iter": 1}'])
    with pytest.warns(UserWarning):
        with pytest.raises(ValueError, match=r"broken\.jsonl: no valid log line"):
            plot_training_curves(log, tmp_path / "curves.png")
    assert not (tmp_path / "curves.png").exists()


def test_plot_per_clip_errors(tmp_path):
    results = [{"clip": f"clip_{i}", "success": i != 2, "mpjpe_g_mm": float(30 + 7 * i)}
               for i in range(6)]
    assert plot_per_clip_errors(results, tmp_path / "clips.png") == 6
    assert (tmp_path / "clips.png").stat().st_size > 1000
    (tmp_path / "results.json").write_text(json.dumps(results))
    assert plot_per_clip_errors(str(tmp_path / "results.json"), tmp_path / "clips2.png") == 6
    many = [{"clip": f"c{i}", "success": i % 50 != 7, "mpjpe_g_mm": float(i % 97)}
            for i in range(500)]
    assert plot_per_clip_errors(many, tmp_path / "many.png", max_clips=40) == 40
    with pytest.raises(ValueError, match="entry 0 has no field 'e_mpjpe'"):
        plot_per_clip_errors(results, tmp_path / "x.png", metric="e_mpjpe")
    with pytest.raises(ValueError, match="non-empty"):
        plot_per_clip_errors([], tmp_path / "x.png")
    # eval.imitation's own output: {"summary", "per_clip": [{"name", "success", "e_g_mpjpe", ...}]}
    per_clip = [{"name": f"clip_{i}", "success": i != 1, "e_g_mpjpe": None if i == 3 else 20.0 + i,
                 "e_mpjpe": 10.0} for i in range(4)]
    (tmp_path / "metrics.json").write_text(json.dumps({"summary": {"succ": 0.75}, "per_clip": per_clip}))
    assert plot_per_clip_errors(str(tmp_path / "metrics.json"), tmp_path / "eval.png") == 4
    assert plot_per_clip_errors(str(tmp_path / "metrics.json"), tmp_path / "eval2.png", metric="e_mpjpe") == 4


# ------------------------------------------------------------------------------------------------
# CLI


def test_cli(tmp_path, tiny_model, monkeypatch, capsys):
    from eval import export as cli

    monkeypatch.setattr(cli, "load_model", lambda mjcf: tiny_model)
    save_rollout(tmp_path / "r.npz", make_rollout(T=6, W=3), model_name=tiny_model.name)
    assert cli.main(["usd", "--rollout", str(tmp_path / "r.npz"), "--out",
                     str(tmp_path / "o.usda"), "--worlds", "0", "2", "--ascii"]) == 0
    stage = _open(tmp_path / "o.usda")
    assert stage.GetPrimAtPath("/World/world_2/humanoid/foot").IsValid()
    assert cli.main(["video", "--rollout", str(tmp_path / "r.npz"), "--out",
                     str(tmp_path / "o.gif"), "--width", "64", "--height", "48"]) == 0
    assert (tmp_path / "o.gif").exists()
    log = _write_log(tmp_path / "t.jsonl", [json.dumps({"iter": i, "samples": i, "time_s": i,
                                                        "reward": i}) for i in range(3)])
    assert cli.main(["plot", "--log", str(log), "--out", str(tmp_path / "c.png")]) == 0
    assert (tmp_path / "c.png").exists()
    # the CLI makes the output folder, as eval.demo does
    assert cli.main(["plot", "--log", str(log), "--out", str(tmp_path / "new" / "dir" / "c.png")]) == 0
    assert (tmp_path / "new" / "dir" / "c.png").exists()
    capsys.readouterr()
    assert cli.main(["usd", "--rollout", str(tmp_path / "missing.npz"), "--out",
                     str(tmp_path / "m.usdc")]) == 2
    assert "missing.npz" in capsys.readouterr().err
    if importlib.util.find_spec("warp_sim.data.library") is None:
        assert cli.main(["usd", "--motion", "m.npz", "--clip", "walk", "--out",
                         str(tmp_path / "m.usdc")]) == 2
        assert "not available yet" in capsys.readouterr().err
