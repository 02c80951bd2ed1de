"""Retargeting: hinge convention vs the simulator FK, exact recovery on an identical skeleton,
the shipped Bandai Namco clips (error, ground, heading, joint angles), joint-map files."""

import dataclasses
import json

import numpy as np
import pytest
import torch

import warp_sim
from warp_sim.data import bvh, clean, retarget
from warp_sim.data import rotations as rot

from motiondata_helpers import SHARED_DATA, numpy_fk


def _smooth_qpos(rng, T=60, amp=0.5):
    t = np.arange(T) / 30.0
    freq = rng.uniform(0.3, 1.5, size=69)
    phase = rng.uniform(0, 2 * np.pi, size=69)
    hinge = amp * np.sin(2 * np.pi * freq * t[:, None] + phase)
    qpos = np.zeros((T, 76))
    qpos[:, 0] = 0.8 * t
    qpos[:, 1] = 0.1 * np.sin(t)
    qpos[:, 2] = 1.0 + 0.03 * np.sin(4 * t)
    qpos[:, 3:7] = rot.quat_mul(rot.quat_from_axis("z", 0.4 * t), rot.quat_from_axis("x", 0.1 * np.sin(2 * t)))
    qpos[:, 7:] = hinge
    return qpos


def test_hinge_convention_matches_simulator_fk(humanoid, rng):
    qpos = _smooth_qpos(rng, T=20, amp=1.0)
    pos, quat = warp_sim.forward_kinematics(humanoid, torch.tensor(qpos, dtype=torch.float32))
    pos_np, quat_np = numpy_fk(humanoid, qpos)
    np.testing.assert_allclose(pos.numpy(), pos_np, atol=2e-5)
    assert np.all(np.abs(np.sum(quat.numpy() * quat_np, axis=-1)) > 1 - 1e-5)
    # rotations -> qpos -> rotations round trip: exact with the exact decomposition; the
    # retargeting's (damped near the lock) converges to the same smooth angles within its
    # early stop (steps below 1e-6 rad)
    rp, rq, lq = retarget.rotations_from_qpos(qpos)
    exact = rot.quat_to_euler_xyz_sequence(lq).reshape(qpos.shape[0], -1)
    np.testing.assert_allclose(exact, qpos[:, 7:], atol=1e-9)
    back = retarget.qpos_from_rotations(rp, rq, lq)
    np.testing.assert_allclose(back, qpos, atol=1e-6)


def _humanoid_as_bvh(model, qpos):
    """A BVH skeleton identical to the humanoid (Z up, XYZ channels) playing qpos."""
    T = qpos.shape[0]
    names = [f"src_{n}" for n in model.body_name]
    rp, rq, lq = retarget.rotations_from_qpos(qpos)
    local_quat = np.concatenate([rq[:, None], lq], axis=1)
    offsets = np.array(model.body_offset_pos, dtype=np.float64)
    offsets[0] = 0
    local_pos = np.broadcast_to(offsets, (T, 24, 3)).copy()
    local_pos[:, 0] = rp
    chans = [["Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"]] + \
        [["Xrotation", "Yrotation", "Zrotation"]] * 23
    return bvh.BVHMotion(joint_names=names, parents=np.array(model.body_parent, dtype=np.int32),
                         offsets=offsets, channels=chans, end_sites=[], local_quat=local_quat,
                         local_pos=local_pos, frame_time=1 / 30, source="humanoid-as-bvh", up="z")


def test_identical_skeleton_is_recovered_exactly(humanoid, rng, tmp_path):
    qpos = _smooth_qpos(rng)
    path = tmp_path / "humanoid.bvh"
    bvh.write_bvh(path, _humanoid_as_bvh(humanoid, qpos))
    rig_path = tmp_path / "rig.json"
    rig_path.write_text(json.dumps({"name": "identity", "joints": {n: f"src_{n}" for n in humanoid.body_name},
                                    "scale": 1.0, "up": "z", "calibration": "zero"}))
    rig = retarget.load_rig_map(rig_path)
    motion, rig = retarget.read_rig_bvh(str(path), rig)
    res = retarget.retarget_bvh(motion, humanoid, rig, canonicalize=False)
    assert res.leg_scale == pytest.approx(1.0, abs=1e-9)
    src_pos, _ = motion.world_fk()
    fk_pos, _ = retarget.fk_numpy_via_model(humanoid, res.qpos)
    dz = fk_pos[0, 0, 2] - src_pos[0, 0, 2]  # the ground fix shifts the clip in z only
    err = np.linalg.norm(fk_pos - src_pos - [0, 0, dz], axis=-1)
    assert err.max() < 2e-4, err.max()  # float32 FK and 9-digit BVH text
    np.testing.assert_allclose(res.qpos[:, 7:], qpos[:, 7:], atol=1e-4)
    assert res.error_max < 2e-4


@pytest.fixture(scope="module")
def shipped_results(humanoid, shipped_clips):
    out = {}
    for f in shipped_clips:
        m, rig = retarget.read_rig_bvh(str(f))
        out[f.stem] = (m, rig, retarget.retarget_bvh(m, humanoid, rig))
    return out


def test_shipped_clips_retarget_error(shipped_results):
    # Stated tolerance: mean < 2 cm and max < 5 cm per clip (the rebuilt-source metric of
    # retarget.py; measured ~0.3-1.2 cm mean on Bandai Namco).
    for name, (_, rig, res) in shipped_results.items():
        assert rig.name == "bandai_namco"
        assert res.qpos.shape[1] == 76 and res.fps == 30.0
        assert res.error_mean < 0.02, (name, res.error_mean)
        assert res.error_max < 0.05, (name, res.error_max)
        assert np.isfinite(res.qpos).all()


def test_a_motion_handed_over_z_up_retargets_the_same(humanoid, shipped_results):
    """The calibration pose is in the file's axes: a clip turned Z-up before retargeting (its up
    attribute says "z") gives the same humanoid motion as the clip as read."""
    name = sorted(shipped_results)[0]
    m, rig, res = shipped_results[name]
    turned = retarget.retarget_bvh(m.to_z_up(), humanoid, rig)
    assert m.up == "y" and turned.qpos.shape == res.qpos.shape
    np.testing.assert_allclose(turned.qpos, res.qpos, atol=1e-5)


def test_standing_feet_are_flat_and_upright(humanoid, shipped_results):
    """What the bone-direction error cannot see (a twist about a bone): at the first frame of
    the standing bow the ankle and toe boxes lie flat (their z axes within 20 deg of vertical)
    and the pelvis faces +X (the canonical heading). A calibration turned about the wrong
    axes rolled the feet by 90 deg with the same direction error."""
    name = next(n for n in shipped_results if "bow" in n)
    res = shipped_results[name][2]
    _, quat = warp_sim.forward_kinematics(humanoid, torch.tensor(res.qpos[:1], dtype=torch.float32))
    quat = quat.numpy()[0].astype(np.float64)
    names = list(humanoid.body_name)
    for body in ("L_Ankle", "R_Ankle", "L_Toe", "R_Toe"):
        z = rot.quat_rotate(quat[names.index(body)], np.array([0.0, 0.0, 1.0]))
        assert np.degrees(np.arccos(np.clip(z[2], -1.0, 1.0))) < 20.0, (body, z)
    x = rot.quat_rotate(quat[0], np.array([1.0, 0.0, 0.0]))
    assert np.degrees(abs(np.arctan2(x[1], x[0]))) < 20.0, x


def test_shipped_clips_grounded_and_canonical(humanoid, shipped_results):
    for name, (_, _, res) in shipped_results.items():
        q = res.qpos.astype(np.float64)
        assert abs(rot.heading_angle(q[0, 3:7])) < 1e-4, name
        np.testing.assert_allclose(q[0, :2], 0.0, atol=1e-5)
        bp, bq = retarget.fk_numpy_via_model(humanoid, q)
        low = clean.lowest_point_z(humanoid, bp, bq)
        assert abs(low[:30].min()) < 1e-3, (name, low[:30].min())
        assert low.min() > -0.03, name
        assert 0.8 < q[0, 2] < 1.05, (name, q[0, 2])  # pelvis height, standing to mid-stride


def _angle(u, v):
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    return np.arccos(np.clip(np.sum(u * v, axis=-1), -1, 1))


def test_shipped_clips_reproduce_source_joint_angles(humanoid, shipped_results):
    # Rotation-invariant check of the source pose: knee and elbow flexion (angle between the two
    # bones) of the humanoid FK vs the source skeleton, within 1 degree on every frame.
    b = humanoid.body_name.index
    pairs = [("L_Hip", "L_Knee", "L_Ankle", "UpperLeg_L", "LowerLeg_L", "Foot_L"),
             ("R_Hip", "R_Knee", "R_Ankle", "UpperLeg_R", "LowerLeg_R", "Foot_R"),
             ("L_Shoulder", "L_Elbow", "L_Wrist", "UpperArm_L", "LowerArm_L", "Hand_L"),
             ("R_Shoulder", "R_Elbow", "R_Wrist", "UpperArm_R", "LowerArm_R", "Hand_R")]
    for name, (m, _, res) in shipped_results.items():
        src, _ = m.resample(30).world_fk()
        fk, _ = retarget.fk_numpy_via_model(humanoid, res.qpos)
        T = min(src.shape[0], fk.shape[0])
        for h0, h1, h2, s0, s1, s2 in pairs:
            j = [m.joint_index(s) for s in (s0, s1, s2)]
            a_src = _angle(src[:T, j[1]] - src[:T, j[0]], src[:T, j[2]] - src[:T, j[1]])
            a_hum = _angle(fk[:T, b(h1)] - fk[:T, b(h0)], fk[:T, b(h2)] - fk[:T, b(h1)])
            assert np.rad2deg(np.abs(a_src - a_hum)).max() < 1.0, (name, h1)


def test_loop_clips_travel_from_joint_root(shipped_results):
    # dash/walk loop clips store travel on joint_Root; the humanoid must move forward (+X)
    dash = shipped_results["dataset-1_dash_normal_001"][2].qpos
    assert dash[-1, 0] - dash[0, 0] > 1.5  # ~3 m in 0.63 s
    assert abs(dash[-1, 1] - dash[0, 1]) < 0.3
    back = shipped_results["dataset-1_walk-back_normal_001"][2].qpos
    assert back[-1, 0] - back[0, 0] < -0.3  # walks backwards while facing +X


def test_rig_detection_and_map_errors(tmp_path, shipped_clips):
    m = bvh.read_bvh(shipped_clips[0], scale=0.01)
    assert retarget.detect_rig(m).name == "bandai_namco"
    m.joint_names = [f"x{i}" for i in range(m.num_joints)]
    with pytest.raises(ValueError, match="no built-in joint map"):
        retarget.detect_rig(m)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"joints": {"Pelvis": "Hips", "L_Femur": "UpperLeg_L"}}))
    with pytest.raises(ValueError, match="unknown humanoid bodies.*L_Femur"):
        retarget.load_rig_map(bad)
    bad.write_text('{"joints": {"Pelvis": "Hips",}}')
    with pytest.raises(ValueError, match="bad.json:1: bad JSON"):
        retarget.load_rig_map(bad)
    bad.write_text(json.dumps({"joints": {"L_Hip": "UpperLeg_L"}}))
    with pytest.raises(ValueError, match="must map 'Pelvis'"):
        retarget.load_rig_map(bad)
    m = bvh.read_bvh(shipped_clips[0], scale=0.01)
    m.joint_names = [("Foot_Left" if n == "Foot_L" else n) for n in m.joint_names]  # one joint renamed
    with pytest.raises(ValueError, match="the nearest, 'bandai_namco', needs 'Foot_L', not in the clip"):
        retarget.detect_rig(m)


@pytest.mark.parametrize("field, value, match", [
    ("scale", "abc", "field 'scale' must be a finite number > 0"),
    ("scale", -1.0, "field 'scale' must be a finite number > 0"),
    ("skip_frames", "a", "field 'skip_frames' must be an integer >= 0"),
    ("skip_frames", -2, "field 'skip_frames' must be an integer >= 0"),
    ("calibration_order", "xxz", "field 'calibration_order' must name the axes x, y, z once each"),
    ("calibration", {"Hips": [1.0, 2.0]}, r"field 'calibration.Hips' must be 3 finite Euler angles"),
    ("calibration", "tpose", "field 'calibration' must be \"zero\" or a map"),
    ("level_bodies", ["L_Foot"], "field 'level_bodies' must list humanoid bodies"),
    ("joints", {"Pelvis": 3}, r"field 'joints.Pelvis' must be a source joint name"),
])
def test_rig_map_fields_are_checked(tmp_path, field, value, match):
    rig = {"joints": {"Pelvis": "Hips"}, field: value}
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(rig))
    with pytest.raises(ValueError, match=match) as e:
        retarget.load_rig_map(path)
    assert str(path) in str(e.value)


def test_a_clip_shorter_than_the_rigs_skipped_frames_is_named(shipped_clips, humanoid):
    m = bvh.read_bvh(shipped_clips[0], scale=0.01)
    m = m.slice(0, 1)  # one frame, and the rig skips it
    rig = dataclasses.replace(retarget.detect_rig(m), skip_frames=1)
    with pytest.raises(ValueError, match=r"1 frame\(s\), and rig 'bandai_namco' skips the first 1: no frame left"):
        retarget.retarget_bvh(m, humanoid, rig=rig)


def test_a_map_joint_the_clip_lacks_names_the_clip_map_file_and_fields(tmp_path, shipped_clips, humanoid):
    """A --rig file naming a joint the BVH does not have failed with the BVH path only; the error
    now names the map file and each field whose joint is absent (joints and calibration)."""
    m = bvh.read_bvh(shipped_clips[0], scale=0.01)
    builtin = retarget.detect_rig(m)
    joints = dict(builtin.joints, L_Hand="Hand_Left")
    path = tmp_path / "my_rig.json"
    path.write_text(json.dumps({"joints": joints, "scale": builtin.scale, "up": builtin.up,
                                "calibration": {"Hips": [0, 0, 0], "Neck": [0, 0, 0], "Chest9": [0, 0, 0]}}))
    rig = retarget.load_rig_map(path)
    assert rig.source == str(path)
    with pytest.raises(ValueError) as e:
        retarget.retarget_bvh(m, humanoid, rig=rig)
    message = str(e.value)
    assert message.startswith(f"{shipped_clips[0]}: the clip has no joint for field(s) joints.L_Hand, "
                              f"calibration.Chest9 of {path}")
    assert "Hand_L" in message  # the clip's own joint names, to pick from
    with pytest.raises(ValueError, match="joints.L_Hand of built-in rig 'bandai_namco'"):
        retarget.retarget_bvh(m, humanoid, rig=dataclasses.replace(builtin, joints=joints))
    with pytest.raises(ValueError, match="unknown fields"):  # 'source' is not a field of the file
        path.write_text(json.dumps({"joints": {"Pelvis": "Hips"}, "source": "x"}))
        retarget.load_rig_map(path)


CMU_CLIPS = [SHARED_DATA / "cmu" / "cgspeed-3dsmax" / "131_01.bvh",
             SHARED_DATA / "cmu" / "cgspeed-motionbuilder" / "01_01.bvh"]


@pytest.mark.skipif(not all(p.exists() for p in CMU_CLIPS), reason="../shared/data/cmu not present")
def test_real_cmu_clips_both_rigs(humanoid):
    for path in CMU_CLIPS:
        m, rig = retarget.read_rig_bvh(str(path))
        res = retarget.retarget_bvh(m, humanoid, rig)
        assert rig.name.startswith("cmu_")
        assert res.fps == 30.0
        assert res.qpos.shape[0] == pytest.approx((m.num_frames - rig.skip_frames) / 4, abs=1)
        assert res.error_mean < 0.03, (path.name, res.error_mean)
