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


def _random_poses(humanoid, rng, n=8):
    """FK of n random poses: any root orientation, joint angles in +-1.5 rad, root 1 m up."""
    qpos = np.zeros((n, 76))
    qpos[:, 2] = 1.0
    qpos[:, 3:7] = rot.quat_normalize(rng.normal(size=(n, 4)))
    qpos[:, 7:] = rng.uniform(-1.5, 1.5, size=(n, 69))
    return retarget.fk_numpy_via_model(humanoid, qpos)


def test_lowest_point_matches_brute_force(humanoid, rng):
    bp, bq = _random_poses(humanoid, rng)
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


def _exact_hull_distance(p, pts):
    """Distance of p outside the convex hull of pts (N, 2): monotone chain, then edges; 0 inside."""
    q = np.unique(pts, axis=0)
    if len(q) == 1:
        return float(np.linalg.norm(p - q[0]))
    q = q[np.lexsort((q[:, 1], q[:, 0]))]

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for x in q:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], x) <= 0:
            lower.pop()
        lower.append(x)
    for x in q[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], x) <= 0:
            upper.pop()
        upper.append(x)
    hull = lower[:-1] + upper[:-1]
    if len(hull) >= 3 and all(cross(hull[i], hull[(i + 1) % len(hull)], p) >= 0 for i in range(len(hull))):
        return 0.0
    best = np.inf
    for i in range(len(hull)):
        a, b = hull[i], hull[(i + 1) % len(hull)]
        ab = b - a
        t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-300), 0.0, 1.0)
        best = min(best, float(np.linalg.norm(p - (a + t * ab))))
    return best


def test_hull_distance_matches_the_exact_polygon_distance(rng):
    T, P = 300, 12
    pts = rng.normal(size=(T, P, 2)) * rng.uniform(0.05, 0.5, size=(T, 1, 1))
    valid = rng.uniform(size=(T, P)) < 0.6
    valid[:40] = False
    valid[:20, 0] = True  # one point: the distance to it
    valid[20:40, :2] = True  # two points: the distance to the segment
    valid[40] = False  # no contact: nan
    p = rng.normal(size=(T, 2)) * 0.4
    got = clean.distance_outside_hull(p, pts, valid)
    assert np.isnan(got[40])
    want = np.array([_exact_hull_distance(p[t], pts[t, valid[t]]) if valid[t].any() else np.nan for t in range(T)])
    inside = want == 0
    assert 20 < inside.sum() < T - 40  # both cases occur
    np.testing.assert_array_equal(got[inside], 0.0)
    ok = ~np.isnan(want) & ~inside
    np.testing.assert_allclose(got[ok], want[ok], rtol=1e-9, atol=1e-12)


def test_support_points_bound_the_geometry_from_below(humanoid, rng):
    bp, bq = _random_poses(humanoid, rng)
    pts = clean.geom_support_points(humanoid, bp, bq)
    np.testing.assert_allclose(pts[..., 2].min(axis=1), clean.lowest_point_z(humanoid, bp, bq), atol=1e-9)


def test_zero_moment_point_of_static_and_accelerating_poses(humanoid, clips):
    """Held still, the ZMP is the whole body's COM on the ground and the load is the weight; the
    same pose carried at a constant horizontal acceleration a shifts it by -a z_com / g (the
    cart-table model, exact for a rigid translation)."""
    q = np.repeat(clips["dataset-1_bow_normal_001"][:1], 40, axis=0)
    bp, bq = retarget.fk_numpy_via_model(humanoid, q)
    m = humanoid.body_mass
    com = np.einsum("b,tbk->tk", m, bp + rot.quat_rotate(bq, np.broadcast_to(humanoid.body_ipos, bp.shape))) / m.sum()
    zmp, load = clean.zero_moment_point(humanoid, bp, bq, 1 / 30.0)
    np.testing.assert_allclose(zmp, com[:, :2], atol=1e-9)
    np.testing.assert_allclose(load, 1.0, atol=1e-12)
    t = np.arange(40) / 30.0
    for a, v in ((2.0, 0.0), (0.0, 1.5)):  # uniform acceleration; constant speed (no acceleration
        q2 = q.copy()                      # at the clip's ends either: they were padded before)
        q2[:, 0] += v * t + 0.5 * a * t ** 2
        bp2, bq2 = retarget.fk_numpy_via_model(humanoid, q2)
        zmp2, load2 = clean.zero_moment_point(humanoid, bp2, bq2, 1 / 30.0)
        expected = com[:, 0] + v * t + 0.5 * a * t ** 2 - a * com[:, 2] / 9.81
        # the FK is float32: its rounding, differenced twice at 30 Hz, moves the ZMP by about 1e-5 m
        np.testing.assert_allclose(zmp2[:, 0], expected, atol=1e-4)
        np.testing.assert_allclose(zmp2[:, 1], com[:, 1], atol=1e-4)
        np.testing.assert_allclose(load2, 1.0, atol=1e-4)


def _seated(T):
    """Thighs forward and shins down, the trunk upright: sitting, with nothing to sit on."""
    q = np.zeros((T, 76))
    q[:, 2] = 0.6
    q[:, 6] = 1.0
    for hip, knee in ((1, 2), (5, 6)):  # L_Hip, L_Knee, R_Hip, R_Knee; hinge y is the flexion
        q[:, 7 + 3 * (hip - 1) + 1] = -np.pi / 2
        q[:, 7 + 3 * (knee - 1) + 1] = np.pi / 2
    return q


def test_sitting_on_an_unseen_chair_is_unsupported(humanoid, clips):
    q, _, _ = retarget.ground_qpos(humanoid, _seated(60))
    bp, bq = retarget.fk_numpy_via_model(humanoid, q)
    names = list(humanoid.body_name)
    knee, hip = bp[0, names.index("L_Knee")], bp[0, names.index("L_Hip")]
    assert knee[0] > hip[0] + 0.3 and abs(knee[2] - hip[2]) < 0.05  # the thigh is level, in front
    iss = _issues(humanoid, q)
    assert [i.kind for i in iss] == ["unsupported"], iss
    assert "for 2.00 s at frames 0-59" in iss[0].detail and "cm outside the ground contacts" in iss[0].detail
    # standing still for as long is supported; sitting down for less than the limit is accepted
    stand = np.repeat(clips["dataset-1_bow_normal_001"][:1], 60, axis=0)
    assert _issues(humanoid, stand) == []
    assert _issues(humanoid, q[:25]) == []
    strict = dataclasses.replace(clean.CleanConfig(), max_unsupported_time=0.5)
    assert [i.kind for i in _issues(humanoid, q[:25], strict)] == ["unsupported"]


def test_truncation_frame_keeps_what_comes_before_floating_or_unsupported_spans():
    issue = clean.ClipIssue
    assert clean.truncation_frame([issue("unsupported", "", [50, 51]), issue("floating", "", [30, 31])], 10) == 30
    assert clean.truncation_frame([issue("floating", "", [5, 6])], 10) is None  # too little before it
    assert clean.truncation_frame([issue("floating", "", [30]), issue("discontinuity", "", [80])], 10) is None
    assert clean.truncation_frame([issue("penetration", "", [40])], 10) is None
    assert clean.truncation_frame([], 10) is None


def test_planted_foot_height_is_the_ground_of_flat_still_feet(humanoid, clips):
    """A standing clip's planted feet are on the ground; lifted 3 cm they are 3 cm up; feet that
    move (a glide at 1 m/s) or are not flat (toes bent) count no frame."""
    stand = np.repeat(clips["dataset-1_bow_normal_001"][:1], 30, axis=0)
    q, bp, bq = retarget.ground_qpos(humanoid, stand)
    height, frames = clean.planted_foot_height(humanoid, bp, bq, 30.0)
    # both feet, every frame; within 5 mm of the ground (one foot of this frame stands 7 mm up)
    assert frames == 60 and abs(height) < 0.005, (height, frames)
    lifted = q.copy()
    lifted[:, 2] += 0.03
    bp2, bq2 = retarget.fk_numpy_via_model(humanoid, lifted)
    height2, _ = clean.planted_foot_height(humanoid, bp2, bq2, 30.0)
    assert height2 == pytest.approx(height + 0.03, abs=1e-6)
    glide = q.copy()
    glide[:, 0] += np.arange(30) / 30.0  # 1 m/s
    assert clean.planted_foot_height(humanoid, *retarget.fk_numpy_via_model(humanoid, glide), 30.0) == (None, 2)
    bent = q.copy()
    names = list(humanoid.body_name)
    for toe in ("L_Toe", "R_Toe"):  # hinge y of the toe: 0.5 rad of flexion
        bent[:, 7 + 3 * (names.index(toe) - 1) + 1] = 0.5
    assert clean.planted_foot_height(humanoid, *retarget.fk_numpy_via_model(humanoid, bent), 30.0)[1] == 0


def test_ground_planted_feet_lowers_a_floating_stance_within_the_sink_limit(humanoid, clips):
    """A stance floating 3 cm over one frame at the ground (as a toe-off sets the first-frames
    rule): lowered 3 cm, or 1 cm with max_sink 0.01; a stance 2 cm under the ground is raised;
    a clip without planted feet stays."""
    stand, _, _ = retarget.ground_qpos(humanoid, np.repeat(clips["dataset-1_bow_normal_001"][:1], 21, axis=0))
    base, _ = clean.planted_foot_height(humanoid, *retarget.fk_numpy_via_model(humanoid, stand), 30.0)
    floating = stand.copy()
    floating[:20, 2] += 0.03  # frame 20 alone at the ground
    bp, bq = retarget.fk_numpy_via_model(humanoid, floating)
    q, bp2, _, dz = retarget.ground_planted_feet(humanoid, floating, bp, bq, 30.0)
    # the median over both feet of 20 frames up and one down: the lower foot's 3 cm
    assert dz == pytest.approx(clean.planted_foot_height(humanoid, bp, bq, 30.0)[0]) == pytest.approx(0.03, abs=1e-6)
    np.testing.assert_allclose(q[:, 2], floating[:, 2] - dz)
    np.testing.assert_allclose(bp2[..., 2], bp[..., 2] - dz)
    assert clean.lowest_point_z(humanoid, bp2, bq).min() == pytest.approx(-dz, abs=1e-6)
    assert retarget.ground_planted_feet(humanoid, floating, bp, bq, 30.0, max_sink=0.01)[3] == pytest.approx(0.01)
    sunk = stand.copy()
    sunk[:, 2] -= 0.02
    assert retarget.ground_planted_feet(humanoid, sunk, *retarget.fk_numpy_via_model(humanoid, sunk), 30.0)[3] == \
        pytest.approx(base - 0.02, abs=1e-6)
    glide = floating.copy()
    glide[:, 0] += np.arange(21) / 30.0
    bp3, bq3 = retarget.fk_numpy_via_model(humanoid, glide)
    q3, bp4, _, dz3 = retarget.ground_planted_feet(humanoid, glide, bp3, bq3, 30.0)
    assert dz3 == 0.0 and q3 is glide and bp4 is bp3
    with pytest.raises(ValueError, match="max_sink must be a finite number >= 0"):
        retarget.ground_planted_feet(humanoid, floating, bp, bq, 30.0, max_sink=-0.01)


def test_level_toes_lifts_a_sunk_toe_by_the_least_pitch_and_leaves_the_rest(humanoid, clips):
    """Toes flexed 0.5 rad on the ground (tips about 4 cm under it) are pitched up by the least
    whole degree that brings them within the tolerance; the same toes in the air (the clip 20 cm up)
    and every other body stay; a stance sunk 2 cm gets its toes flat, as high as they go."""
    names = list(humanoid.body_name)
    toes = [names.index(t) for t in retarget.TOES]
    q, _, _ = retarget.ground_qpos(humanoid, np.repeat(clips["dataset-1_bow_normal_001"][:1], 10, axis=0))
    for t in toes:
        q[:, 7 + 3 * (t - 1) + 1] = 0.5  # hinge y: tip down
    q[5:, 2] += 0.2
    bp, bq = retarget.fk_numpy_via_model(humanoid, q)
    gb = np.asarray(humanoid.geom_body)
    col = gb[gb >= 0]

    def toe_low(bp_, bq_, t):
        return clean.geom_lowest_z(humanoid, bp_, bq_)[:, col == t].min(axis=1)

    assert all(toe_low(bp, bq, t)[:5].max() < -0.02 for t in toes)
    q2, bp2, bq2, changed = retarget.level_toes(humanoid, q, bp, bq, ground=0.0, tolerance=0.002)
    assert changed == 10  # 5 frames x 2 toes
    others = [b for b in range(humanoid.nbody) if b not in toes]
    np.testing.assert_allclose(bp2[:, others], bp[:, others], atol=1e-6)
    np.testing.assert_allclose(bq2[:, others], bq[:, others], atol=1e-6)
    toe_cols = [c for t in toes for c in range(7 + 3 * (t - 1), 7 + 3 * t)]
    np.testing.assert_array_equal(np.delete(q2, toe_cols, axis=1), np.delete(q, toe_cols, axis=1))
    np.testing.assert_allclose(q2[5:], q[5:], atol=1e-9)  # the toes in the air are untouched
    for t in toes:
        low = toe_low(bp2, bq2, t)[:5]
        assert np.all(low >= -0.002 - 1e-6) and np.all(low < 0.0), low
        # a whole number of degrees about the toe's own y axis, and one degree less stays too low
        rel = rot.quat_mul(rot.quat_conj(bq[:5, t]), bq2[:5, t])
        deg = np.rad2deg(rot.quat_angle(rel))
        np.testing.assert_allclose(deg, np.round(deg), atol=0.05)
        np.testing.assert_allclose(np.abs(rot.quat_normalize(rel)[:, 1]), np.sin(np.deg2rad(deg) / 2), atol=1e-4)
        back = bq2[:5].copy()
        back[:, t] = rot.quat_mul(bq2[:5, t], rot.quat_from_axis("y", np.deg2rad(np.ones(5))))
        assert np.all(toe_low(bp2[:5], back, t) < -0.002)
    # sunk 2 cm: even a flat toe is under the ground, so the toe ends level (not tipped back)
    sunk = q[:5].copy()
    sunk[:, 2] -= 0.02
    q3, bp3, bq3, _ = retarget.level_toes(humanoid, sunk, *retarget.fk_numpy_via_model(humanoid, sunk), ground=0.0)
    for t in toes:
        forward = rot.quat_rotate(bq3[:, t], np.broadcast_to([1.0, 0.0, 0.0], (5, 3)))
        assert np.all(np.abs(forward[:, 2]) <= retarget.FLAT_TOE_SLOPE + 0.02), forward
    with pytest.raises(ValueError, match="leaf bodies"):
        bad = dataclasses.replace(humanoid) if dataclasses.is_dataclass(humanoid) else None
        if bad is None:
            pytest.skip("model is not a dataclass")
        parents = np.array(bad.body_parent)
        parents[-1] = toes[0]
        bad = dataclasses.replace(bad, body_parent=parents)
        retarget.level_toes(bad, q, bp, bq)
