"""Cleaning rules: exact geometry heights, and synthetic corrupt clips (one-frame jump,
rotation flip, sunk, floating) are flagged while the clean shipped clips and a ballistic jump
pass."""

import dataclasses
import itertools

import numpy as np
import pytest

from warp_sim.data import clean, retarget
from warp_sim.data import rotations as rot
from warp_sim.model import GEOM_BOX, GEOM_CAPSULE, GEOM_SPHERE


@pytest.fixture(scope="module")
def clips(humanoid, shipped_clips):
    out = {}
    for f in shipped_clips:
        m, rig = retarget.read_rig_bvh(str(f))
        out[f.stem] = retarget.retarget_bvh(m, humanoid, rig).qpos.astype(np.float64)
    return out


def _issues(model, qpos, cfg=None):
    bp, bq = retarget.fk_numpy_via_model(model, qpos)
    return clean.check_clip(model, qpos, bp, bq, 30.0, cfg)


def test_lowest_point_matches_brute_force(humanoid, rng):
    qpos = np.zeros((8, 76))
    qpos[:, 2] = 1.0
    qpos[:, 3:7] = rot.quat_normalize(rng.normal(size=(8, 4)))
    qpos[:, 7:] = rng.uniform(-1.5, 1.5, size=(8, 69))
    bp, bq = retarget.fk_numpy_via_model(humanoid, qpos)
    got = clean.geom_lowest_z(humanoid, bp, bq)
    sel = np.flatnonzero(humanoid.geom_body >= 0)
    for n, g in enumerate(sel):
        b = humanoid.geom_body[g]
        c = bp[:, b] + rot.quat_rotate(bq[:, b], np.broadcast_to(humanoid.geom_pos[g], (8, 3)))
        q = rot.quat_mul(bq[:, b], np.broadcast_to(humanoid.geom_quat[g], (8, 4)))
        s = humanoid.geom_size[g]
        t = humanoid.geom_type[g]
        if t == GEOM_BOX:
            corners = np.array(list(itertools.product([-1, 1], repeat=3))) * s
            pts = c[:, None] + rot.quat_rotate(np.repeat(q[:, None], 8, 1), np.broadcast_to(corners, (8, 8, 3)))
            want = pts[..., 2].min(1)
        elif t == GEOM_CAPSULE:
            ends = np.array([[0, 0, -s[1]], [0, 0, s[1]]])
            pts = c[:, None] + rot.quat_rotate(np.repeat(q[:, None], 2, 1), np.broadcast_to(ends, (8, 2, 3)))
            want = pts[..., 2].min(1) - s[0]
        elif t == GEOM_SPHERE:
            want = c[:, 2] - s[0]
        else:
            continue
        np.testing.assert_allclose(got[:, n], want, atol=1e-9)


def test_shipped_clips_are_clean(humanoid, clips):
    for name, q in clips.items():
        assert _issues(humanoid, q) == [], name


def test_one_frame_root_jump_is_flagged(humanoid, clips):
    q = clips["dataset-1_bow_normal_001"].copy()
    q[40, 0] += 0.25
    iss = _issues(humanoid, q)
    kinds = {i.kind for i in iss}
    assert kinds == {"discontinuity"}, iss
    assert all(40 in i.frames or 41 in i.frames for i in iss)


def test_one_frame_rotation_flip_is_flagged(humanoid, clips):
    q = clips["dataset-2_walk-turn-left_normal_024"].copy()
    q[70, 7 + 3 * 9 + 2] += 2.5  # Spine z hinge: the upper body spins 143 deg for one frame
    iss = _issues(humanoid, q)
    assert any(i.kind == "discontinuity" and "angular speed" in i.detail and 70 in i.frames for i in iss), iss


def test_sunk_clip_is_flagged_and_threshold_is_configurable(humanoid, clips):
    q = clips["dataset-1_walk_normal_002"].copy()
    q[:, 2] -= 0.10
    iss = _issues(humanoid, q)
    assert [i.kind for i in iss] == ["penetration"]
    assert len(iss[0].frames) > 10
    loose = dataclasses.replace(clean.CleanConfig(), penetration_depth=0.2)
    assert _issues(humanoid, q, loose) == []


def test_floating_clip_is_flagged(humanoid, clips):
    q = clips["dataset-1_bow_normal_001"].copy()
    lift = np.clip((np.arange(q.shape[0]) - 20) / 10.0, 0, 1) * 0.3  # rises 0.3 m, stays up
    q[:, 2] += lift
    iss = _issues(humanoid, q)
    assert [i.kind for i in iss] == ["floating"], iss
    assert iss[0].frames[0] >= 20


def test_ballistic_jump_is_not_floating(humanoid, clips):
    q = clips["dataset-1_bow_normal_001"].copy()
    t = (np.arange(q.shape[0]) - 40) / 30.0
    v0, g = 3.0, 9.81
    flight = (t >= 0) & (t <= 2 * v0 / g)  # 0.61 s, 0.46 m apex
    q[flight, 2] += v0 * t[flight] - 0.5 * g * t[flight] ** 2
    assert _issues(humanoid, q) == []
    # the same span held at constant height is not ballistic -> floating
    q2 = clips["dataset-1_bow_normal_001"].copy()
    q2[flight, 2] += 0.3
    kinds = [i.kind for i in _issues(humanoid, q2, dataclasses.replace(clean.CleanConfig(), max_root_acc=1e9,
                                                                          max_body_acc=1e9, max_body_speed=1e9,
                                                                          max_root_speed=1e9))]
    assert kinds == ["floating"]


def test_short_clip_rejected(humanoid, clips):
    q = clips["dataset-1_dash_normal_001"][:5]
    assert [i.kind for i in _issues(humanoid, q)] == ["too_short"]
