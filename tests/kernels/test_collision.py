"""Narrow-phase collision funcs, called from a kernel exactly as the solver will call them."""

import numpy as np
import pytest
import warp as wp

from kernels import collision as col

SLOTS = 16  # contact slots reserved per test case (>= every pair's maximum)
PAIRS = ["sphere_plane", "capsule_plane", "box_plane", "sphere_hfield", "capsule_hfield",
         "box_hfield", "sphere_sphere", "sphere_capsule", "capsule_capsule", "sphere_box",
         "capsule_box", "box_box", "geoms"]
GEOM = {"sphere": col.GEOM_SPHERE, "capsule": col.GEOM_CAPSULE, "box": col.GEOM_BOX}


@wp.kernel
def _pair_kernel(pair: wp.array(dtype=int), type_a: wp.array(dtype=int),
                 a_pos: wp.array(dtype=wp.vec3), a_quat: wp.array(dtype=wp.quat),
                 a_size: wp.array(dtype=wp.vec3), type_b: wp.array(dtype=int),
                 b_pos: wp.array(dtype=wp.vec3), b_quat: wp.array(dtype=wp.quat),
                 b_size: wp.array(dtype=wp.vec3), heights: wp.array3d(dtype=float),
                 terrain: wp.array(dtype=int), origin: wp.vec2, spacing: float,
                 margin: wp.array(dtype=float), out_all: col.ContactOut,
                 out_n: wp.array(dtype=int), strided: int):
    i = wp.tid()
    out = out_all
    base = i * SLOTS
    if strided != 0:  # the simulator's storage: case i is world i, slots [contact, world]
        out.world = i
        base = 0
    p = pair[i]
    pa = a_pos[i]
    qa = a_quat[i]
    sa = a_size[i]
    pb = b_pos[i]
    qb = b_quat[i]
    sb = b_size[i]
    m = margin[i]
    t = terrain[i]
    n = int(0)
    # plane pairs: b_pos = point on the plane, b_size = its normal
    if p == 0:
        n = col.collide_sphere_plane(pa, qa, sa, pb, sb, m, base, out)
    elif p == 1:
        n = col.collide_capsule_plane(pa, qa, sa, pb, sb, m, base, out)
    elif p == 2:
        n = col.collide_box_plane(pa, qa, sa, pb, sb, m, base, out)
    elif p == 3:
        n = col.collide_sphere_hfield(pa, qa, sa, heights, t, origin, spacing, m, base,
                                      out)
    elif p == 4:
        n = col.collide_capsule_hfield(pa, qa, sa, heights, t, origin, spacing, m, base,
                                       out)
    elif p == 5:
        n = col.collide_box_hfield(pa, qa, sa, heights, t, origin, spacing, m, base,
                                   out)
    elif p == 6:
        n = col.collide_sphere_sphere(pa, qa, sa, pb, qb, sb, m, base, out)
    elif p == 7:
        n = col.collide_sphere_capsule(pa, qa, sa, pb, qb, sb, m, base, out)
    elif p == 8:
        n = col.collide_capsule_capsule(pa, qa, sa, pb, qb, sb, m, base, out)
    elif p == 9:
        n = col.collide_sphere_box(pa, qa, sa, pb, qb, sb, m, base, out)
    elif p == 10:
        n = col.collide_capsule_box(pa, qa, sa, pb, qb, sb, m, base, out)
    elif p == 11:
        n = col.collide_box_box(pa, qa, sa, pb, qb, sb, m, base, out)
    else:
        n = col.collide_geoms(type_a[i], pa, qa, sa, type_b[i], pb, qb, sb, m, base,
                              out)
    out_n[i] = n


def quat(axis, angle):
    """xyzw quaternion of a rotation of angle (rad) about axis."""
    axis = np.asarray(axis, float)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]])


def qmul(q1, q2):
    x1, y1, z1, w1 = q1
    x2, y2, z2, w2 = q2
    return np.array([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2, w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2, w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2])


def rotate(q, v):
    u, w = np.asarray(q[:3]), q[3]
    v = np.asarray(v, float)
    return v + 2 * w * np.cross(u, v) + 2 * np.cross(u, np.cross(u, v))


IDENT = np.array([0.0, 0.0, 0.0, 1.0])
TO_X = quat([0, 1, 0], np.pi / 2)  # capsule axis (local z) along world x
TO_Y = quat([1, 0, 0], np.pi / 2)  # capsule axis along world y


def case(pair, a_pos, a_quat, a_size, b_pos=(0, 0, 0), b_quat=IDENT, b_size=(0, 0, 1), margin=0.0,
         type_a="sphere", type_b="sphere", terrain=0):
    return dict(pair=PAIRS.index(pair), type_a=GEOM[type_a], type_b=GEOM[type_b],
                a_pos=a_pos, a_quat=a_quat, a_size=a_size, b_pos=b_pos, b_quat=b_quat,
                b_size=b_size, margin=margin, terrain=terrain)


FLAT_HEIGHT = 0.3
_SPACING = 0.05


def _test_heights():
    """Terrain 0: flat at FLAT_HEIGHT. Terrain 1: slope h = tan(20 deg) * x.
    Terrain 2: step of 0.2 m rising at x = 0 (nodes x >= 0 are high)."""
    n = 81
    coords = (np.arange(n) - 40) * _SPACING
    x, _ = np.meshgrid(coords, coords)
    flat = np.full((n, n), FLAT_HEIGHT)
    slope = np.tan(np.deg2rad(20.0)) * x
    step = np.where(x >= -1e-9, 0.2, 0.0)
    return np.stack([flat, slope, step]).astype(np.float32), (coords[0], coords[0])


def run(cases, strided=False):
    """Launch the kernel over the cases; returns a list of (pos, normal, depth) per case.
    strided: each case is a world of ContactOut's [contact, world] storage (contact_index), as in
    the simulator; else case i owns the flat slots i * SLOTS .. (a struct left at worlds 0)."""
    heights, origin = _test_heights()
    dev = "cpu"

    def arr(key, dtype):
        return wp.array(np.array([c[key] for c in cases]), dtype=dtype, device=dev)

    nc = len(cases)
    out = col.ContactOut()
    out.pos = wp.zeros(nc * SLOTS, dtype=wp.vec3, device=dev)
    out.normal = wp.zeros(nc * SLOTS, dtype=wp.vec3, device=dev)
    out.depth = wp.zeros(nc * SLOTS, dtype=float, device=dev)
    out_n = wp.zeros(nc, dtype=int, device=dev)
    if strided:
        out.worlds = nc
    wp.launch(_pair_kernel, dim=nc, device=dev, inputs=[
        arr("pair", int), arr("type_a", int), arr("a_pos", wp.vec3), arr("a_quat", wp.quat),
        arr("a_size", wp.vec3), arr("type_b", int), arr("b_pos", wp.vec3), arr("b_quat", wp.quat),
        arr("b_size", wp.vec3), wp.array(heights, dtype=float, device=dev), arr("terrain", int),
        wp.vec2(*origin), _SPACING, arr("margin", float),
        out, out_n, int(strided)])
    n = out_n.numpy()
    pos, nrm, dep = out.pos.numpy(), out.normal.numpy(), out.depth.numpy()
    if strided:  # [contact, world] -> [world, contact]
        pos, nrm, dep = (a.reshape(SLOTS, nc, *a.shape[1:]).swapaxes(0, 1) for a in (pos, nrm, dep))
    pos = pos.reshape(nc, SLOTS, 3)
    nrm = nrm.reshape(nc, SLOTS, 3)
    dep = dep.reshape(nc, SLOTS)
    if strided:  # nothing past a world's own contacts was written (the arrays start at zero)
        for i in range(nc):
            assert not pos[i, n[i]:].any() and not nrm[i, n[i]:].any() and not dep[i, n[i]:].any(), i
    return [(pos[i, :n[i]], nrm[i, :n[i]], dep[i, :n[i]]) for i in range(nc)]


def run1(**kw):
    return run([case(**kw)])[0]


def sort_by(pos, *arrays):
    order = np.lexsort(np.round(pos, 5).T[::-1])
    return (pos[order],) + tuple(a[order] for a in arrays)


TOL = 2e-5


# ---------------------------------------------------------------------------------- planes
def test_sphere_plane_flat_tilted_and_margin():
    r = 0.1
    a = np.deg2rad(30.0)
    n_tilt = np.array([np.sin(a), 0.0, np.cos(a)])
    p0 = np.array([0.2, -0.1, 0.5])
    tangent = np.array([np.cos(a), 0.0, -np.sin(a)])
    c_tilt = p0 + n_tilt * (r - 0.03) + 0.4 * tangent
    res = run([
        case("sphere_plane", (0.3, 0.2, 0.08), IDENT, (r, 0, 0)),
        case("sphere_plane", c_tilt, IDENT, (r, 0, 0), b_pos=p0, b_size=2.0 * n_tilt),
        case("sphere_plane", (0, 0, 0.105), IDENT, (r, 0, 0), margin=0.01),  # within margin
        case("sphere_plane", (0, 0, 0.105), IDENT, (r, 0, 0), margin=0.001),  # beyond margin
    ])
    pos, nrm, dep = res[0]
    np.testing.assert_allclose(dep, [0.02], atol=TOL)
    np.testing.assert_allclose(nrm, [[0, 0, 1]], atol=TOL)
    np.testing.assert_allclose(pos, [[0.3, 0.2, -0.02]], atol=TOL)
    pos, nrm, dep = res[1]
    np.testing.assert_allclose(dep, [0.03], atol=TOL)
    np.testing.assert_allclose(nrm, [n_tilt], atol=TOL)
    np.testing.assert_allclose(pos, [c_tilt - n_tilt * r], atol=TOL)
    np.testing.assert_allclose(res[2][2], [-0.005], atol=TOL)
    assert len(res[3][2]) == 0


def test_capsule_plane_lying_flat_two_equal_contacts():
    r, h = 0.05, 0.2
    res = run([case("capsule_plane", (1.0, 0.0, r - 0.01), TO_X, (r, h, 0)),
               case("capsule_plane", (0.0, 0.0, h + r - 0.01), IDENT, (r, h, 0))])  # standing
    pos, nrm, dep = sort_by(*res[0])
    np.testing.assert_allclose(dep, [0.01, 0.01], atol=TOL)
    np.testing.assert_allclose(nrm, [[0, 0, 1]] * 2, atol=TOL)
    np.testing.assert_allclose(pos, [[1.0 - h, 0, -0.01], [1.0 + h, 0, -0.01]], atol=TOL)
    pos, nrm, dep = res[1]
    np.testing.assert_allclose(dep, [0.01], atol=TOL)
    np.testing.assert_allclose(pos, [[0, 0, -0.01]], atol=TOL)


def test_box_plane_tilted():
    size = np.array([0.1, 0.05, 0.02])
    a = np.deg2rad(15.0)
    q_plane = quat([0, 1, 0], a)
    n = rotate(q_plane, [0, 0, 1])
    p0 = np.array([0.0, 0.0, 0.2])
    # box resting on the tilted plane, bottom face 0.01 into it: exactly its 4 bottom corners
    c = p0 + n * (size[2] - 0.01) + rotate(q_plane, [0.3, 0.1, 0])
    # box in a random orientation: corners vs the analytic plane distance
    rng = np.random.default_rng(3)
    q_rand = rng.normal(size=4)
    q_rand /= np.linalg.norm(q_rand)
    c2 = p0 + n * 0.05
    margin = 0.02
    res = run([case("box_plane", c, q_plane, size, b_pos=p0, b_size=n),
               case("box_plane", c2, q_rand, size, b_pos=p0, b_size=n, margin=margin)])
    pos, nrm, dep = sort_by(*res[0])
    expect = np.array([c + rotate(q_plane, size * [sx, sy, -1]) for sx in (-1, 1) for sy in (-1, 1)])
    np.testing.assert_allclose(dep, [0.01] * 4, atol=TOL)
    np.testing.assert_allclose(nrm, [n] * 4, atol=TOL)
    np.testing.assert_allclose(pos, sort_by(expect)[0], atol=TOL)

    corners = np.array([c2 + rotate(q_rand, size * [sx, sy, sz])
                        for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    depth = -(corners - p0) @ n
    keep = depth > -margin
    assert 0 < keep.sum() < 8
    pos, nrm, dep = sort_by(*res[1])
    exp_pos, exp_dep = sort_by(corners[keep], depth[keep])
    np.testing.assert_allclose(pos, exp_pos, atol=TOL)
    np.testing.assert_allclose(dep, exp_dep, atol=TOL)


def test_box_plane_matches_mujoco_corner_for_corner():
    """MuJoCo's mjc_PlaneBox as the oracle: the corners within margin on the plane's side of the
    box centre, at most 4, in corner order. A toe-like box 4 cm high with a 5 cm margin over 64
    random poses, so that corners on the far side are within the margin too (and are left out)."""
    mujoco = pytest.importorskip("mujoco")
    size, margin = np.array([0.05, 0.048, 0.02]), 0.05
    mj = mujoco.MjModel.from_xml_string(f"""
<mujoco><worldbody><geom type="plane" size="5 5 0.1"/>
  <body><freejoint/><geom type="box" size="{size[0]} {size[1]} {size[2]}" margin="{margin}"/></body>
</worldbody></mujoco>""")
    md = mujoco.MjData(mj)
    rng = np.random.default_rng(11)
    cases, expected, far_side_within_margin = [], [], 0
    for _ in range(64):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)  # xyzw
        centre = np.array([*rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.01, 0.08)])
        md.qpos[:3], md.qpos[3:7] = centre, [q[3], q[0], q[1], q[2]]
        mujoco.mj_forward(mj, md)
        con = md.contact[:md.ncon]
        # MuJoCo's point is midway between the corner and the plane: corner = pos + n dist / 2
        expected.append((np.array([c.pos + c.frame[:3] * c.dist / 2 for c in con]).reshape(-1, 3),
                         np.array([-c.dist for c in con])))
        offsets = np.array([rotate(q, size * [sx, sy, sz]) for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)])
        far_side_within_margin += int(((offsets[:, 2] > 0) & (centre[2] + offsets[:, 2] < margin)).any())
        cases.append(case("box_plane", centre, q, size, margin=margin))
    assert far_side_within_margin > 10 and sum(len(d) for _, d in expected) > 100
    for (pos, nrm, dep), (mj_pos, mj_dep) in zip(run(cases), expected):
        assert len(dep) == len(mj_dep) <= 4
        np.testing.assert_allclose(pos, mj_pos, atol=1e-5)
        np.testing.assert_allclose(dep, mj_dep, atol=1e-5)
        np.testing.assert_allclose(nrm, np.tile([0.0, 0.0, 1.0], (len(dep), 1)), atol=1e-6)


# ---------------------------------------------------------------------------------- primitives
def test_sphere_sphere_and_sphere_capsule():
    ca, cb = np.array([0.1, 0.2, 0.3]), np.array([0.1, 0.2, 0.3]) + 0.15 * np.array([0.6, 0.0, 0.8])
    res = run([
        case("sphere_sphere", ca, IDENT, (0.1, 0, 0), cb, IDENT, (0.08, 0, 0)),
        case("sphere_sphere", ca, IDENT, (0.1, 0, 0), ca + [0, 0, 0.3], IDENT, (0.08, 0, 0)),
        # sphere beside the middle of a capsule along y, and beyond its end
        case("sphere_capsule", (0.12, 0.1, 0), IDENT, (0.05, 0, 0), (0, 0, 0), TO_Y, (0.08, 0.3, 0)),
        case("sphere_capsule", (0, 0.38, 0.08), IDENT, (0.05, 0, 0), (0, 0, 0), TO_Y, (0.08, 0.3, 0)),
    ])
    pos, nrm, dep = res[0]
    n = -np.array([0.6, 0.0, 0.8])
    np.testing.assert_allclose(dep, [0.03], atol=TOL)
    np.testing.assert_allclose(nrm, [n], atol=TOL)
    np.testing.assert_allclose(pos, [ca - n * 0.1], atol=TOL)
    assert len(res[1][2]) == 0
    pos, nrm, dep = res[2]
    np.testing.assert_allclose(dep, [0.01], atol=TOL)
    np.testing.assert_allclose(nrm, [[1, 0, 0]], atol=TOL)
    np.testing.assert_allclose(pos, [[0.07, 0.1, 0]], atol=TOL)
    pos, nrm, dep = res[3]
    d = np.array([0, 0.08, 0.08])
    np.testing.assert_allclose(dep, [0.13 - np.linalg.norm(d)], atol=TOL)
    np.testing.assert_allclose(nrm, [d / np.linalg.norm(d)], atol=TOL)


def test_capsule_capsule_parallel_and_crossing():
    r = 0.1
    res = run([
        # parallel along x, B shorter and shifted: overlap x in [0.1, 0.3]
        case("capsule_capsule", (0, 0, 0.18), TO_X, (r, 0.3, 0), (0.2, 0, 0), TO_X, (r, 0.1, 0)),
        # crossing: A along x above B along y
        case("capsule_capsule", (0, 0, 0.19), TO_X, (r, 0.3, 0), (0, 0, 0), TO_Y, (r, 0.3, 0)),
        # skew, closest points in the interior of both axes
        case("capsule_capsule", (0.05, 0.0, 0.15), qmul(quat([0, 0, 1], 0.3), TO_X), (r, 0.3, 0),
             (0, 0, 0), TO_Y, (r, 0.3, 0)),
    ])
    pos, nrm, dep = sort_by(*res[0])
    np.testing.assert_allclose(dep, [0.02, 0.02], atol=TOL)
    np.testing.assert_allclose(nrm, [[0, 0, 1]] * 2, atol=TOL)
    np.testing.assert_allclose(pos, [[0.1, 0, 0.08], [0.3, 0, 0.08]], atol=TOL)
    pos, nrm, dep = res[1]
    np.testing.assert_allclose(dep, [0.01], atol=TOL)
    np.testing.assert_allclose(nrm, [[0, 0, 1]], atol=TOL)
    np.testing.assert_allclose(pos, [[0, 0, 0.09]], atol=TOL)
    pos, nrm, dep = res[2]  # both axes horizontal at z = 0.15 and 0: vertical normal
    np.testing.assert_allclose(dep, [0.05], atol=TOL)
    np.testing.assert_allclose(nrm, [[0, 0, 1]], atol=TOL)


def test_sphere_box_outside_face_corner_and_inside():
    q = quat([0, 0, 1], 0.4)
    hb = np.array([0.2, 0.1, 0.05])
    cb = np.array([1.0, 0.0, 0.5])
    corner_dir = np.array([1, 1, 1]) / np.sqrt(3)
    res = run([
        case("sphere_box", cb + rotate(q, [0.05, 0.02, 0.05 + 0.08]), IDENT, (0.1, 0, 0), cb, q, hb),
        case("sphere_box", cb + rotate(q, hb + corner_dir * 0.07), IDENT, (0.1, 0, 0), cb, q, hb),
        case("sphere_box", cb + rotate(q, [0.17, 0.0, 0.0]), IDENT, (0.1, 0, 0), cb, q, hb),
    ])
    pos, nrm, dep = res[0]
    np.testing.assert_allclose(dep, [0.02], atol=TOL)
    np.testing.assert_allclose(nrm, [rotate(q, [0, 0, 1])], atol=TOL)
    pos, nrm, dep = res[1]
    np.testing.assert_allclose(dep, [0.03], atol=TOL)
    np.testing.assert_allclose(nrm, [rotate(q, corner_dir)], atol=TOL)
    pos, nrm, dep = res[2]  # centre inside, 0.03 from the +x face
    np.testing.assert_allclose(dep, [0.13], atol=TOL)
    np.testing.assert_allclose(nrm, [rotate(q, [1, 0, 0])], atol=TOL)


def test_capsule_box_lying_and_across_edge():
    hb = np.array([0.5, 0.5, 0.1])
    r, h = 0.05, 0.2
    # tilted 0.3 rad about y, lower end hanging past the +x edge (x = 0.5): deepest at the edge
    tilt = 0.3
    q_tilt = qmul(quat([0, 1, 0], tilt), TO_X)
    axis = rotate(q_tilt, [0, 0, 1])
    edge = np.array([0.5, 0.0, 0.1])
    # put the axis 0.04 above the edge (perpendicular), edge contact depth 0.01
    perp = np.cross([0, 1, 0], axis)
    perp *= np.sign(perp[2])
    centre = edge + perp * 0.04 - axis * 0.05
    res = run([
        case("capsule_box", (0.1, 0.2, 0.1 + r - 0.01), TO_X, (r, h, 0), (0, 0, 0), IDENT, hb),
        case("capsule_box", centre, q_tilt, (r, h, 0), (0, 0, 0), IDENT, hb),
    ])
    pos, nrm, dep = sort_by(*res[0])
    np.testing.assert_allclose(dep, [0.01, 0.01], atol=TOL)
    np.testing.assert_allclose(nrm, [[0, 0, 1]] * 2, atol=TOL)
    np.testing.assert_allclose(pos, [[-0.1, 0.2, 0.09], [0.3, 0.2, 0.09]], atol=TOL)
    pos, nrm, dep = res[1]
    assert 1 <= len(dep) <= 2
    k = np.argmax(dep)
    np.testing.assert_allclose(dep[k], 0.01, atol=1e-4)
    np.testing.assert_allclose(nrm[k], perp, atol=1e-3)


def test_box_box_face_contacts():
    small = np.array([0.1, 0.1, 0.05])
    big = np.array([0.5, 0.5, 0.1])
    cube = np.array([0.2, 0.2, 0.2])
    q45 = quat([0, 0, 1], np.pi / 4)
    res = run([
        # small box resting 0.01 into the top of a big box: its 4 bottom corners
        case("box_box", (0.1, -0.2, 0.1 + 0.05 - 0.01), IDENT, small, (0, 0, 0), IDENT, big),
        # big box on a small box: the small box's top face corners, witness on the big box
        case("box_box", (0.0, 0.0, 0.1 + 0.05 - 0.01), IDENT, big, (0.1, 0.05, 0), IDENT, small),
        # equal cubes, the upper one turned 45 deg: an octagon of 8 contacts
        case("box_box", (0.0, 0.0, 0.4 - 0.02), q45, cube, (0, 0, 0), IDENT, cube),
        # separated by 0.005, within a 0.01 margin
        case("box_box", (0.1, -0.2, 0.1 + 0.05 + 0.005), IDENT, small, (0, 0, 0), IDENT, big,
             margin=0.01),
    ])
    pos, nrm, dep = sort_by(*res[0])
    np.testing.assert_allclose(dep, [0.01] * 4, atol=TOL)
    np.testing.assert_allclose(nrm, [[0, 0, 1]] * 4, atol=TOL)
    expect = [[0.1 + sx * 0.1, -0.2 + sy * 0.1, 0.09] for sx in (-1, 1) for sy in (-1, 1)]
    np.testing.assert_allclose(pos, sort_by(np.array(expect))[0], atol=TOL)

    pos, nrm, dep = sort_by(*res[1])
    np.testing.assert_allclose(dep, [0.01] * 4, atol=TOL)
    np.testing.assert_allclose(nrm, [[0, 0, 1]] * 4, atol=TOL)
    expect = [[0.1 + sx * 0.1, 0.05 + sy * 0.1, 0.04] for sx in (-1, 1) for sy in (-1, 1)]
    np.testing.assert_allclose(pos, sort_by(np.array(expect))[0], atol=TOL)

    pos, nrm, dep = res[2]
    assert len(dep) == 8
    np.testing.assert_allclose(dep, [0.02] * 8, atol=TOL)
    np.testing.assert_allclose(nrm, [[0, 0, 1]] * 8, atol=TOL)
    np.testing.assert_allclose(pos[:, 2], 0.18, atol=TOL)
    # octagon vertices lie on both squares' boundaries (Chebyshev radius 0.2 in either frame)
    np.testing.assert_allclose(np.abs(pos[:, :2]).max(axis=1), 0.2, atol=1e-4)
    local = np.array([rotate(qmul(q45 * [-1, -1, -1, 1], [0, 0, 0, 1]), p) for p in pos])
    np.testing.assert_allclose(np.abs(local[:, :2]).max(axis=1), 0.2, atol=1e-4)

    np.testing.assert_allclose(res[3][2], [-0.005] * 4, atol=TOL)


def test_box_box_edge_edge():
    h = 0.1
    qa = quat([1, 0, 0], np.pi / 4)  # lowest edge along x
    qb = quat([0, 1, 0], np.pi / 4)  # highest edge along y
    za = 2 * h * np.sqrt(2) - 0.01
    pos, nrm, dep = run1(pair="box_box", a_pos=(0, 0, za), a_quat=qa, a_size=(h, h, h),
                         b_pos=(0, 0, 0), b_quat=qb, b_size=(h, h, h))
    np.testing.assert_allclose(dep, [0.01], atol=TOL)
    np.testing.assert_allclose(nrm, [[0, 0, 1]], atol=TOL)
    np.testing.assert_allclose(pos, [[0, 0, za - h * np.sqrt(2)]], atol=TOL)


def test_world_strided_storage_gives_each_world_its_own_contacts():
    # the simulator's [contact, world] storage (collision.contact_index): every narrow-phase path
    # (emit, swap of a reversed pair, heightfield samples, box-box clipping) writes world i's
    # slot k at k * worlds + i, and nothing of another world's
    r = 0.05
    cap = ((0, 0, 0), TO_Y, (0.08, 0.3, 0))
    sph = ((0.12, 0.1, 0), IDENT, (r, 0, 0))
    cases = [
        case("box_plane", (0.0, 0.0, 0.03), quat([1, 1, 0], 0.3), (0.1, 0.05, 0.04)),
        case("geoms", *cap, *sph, type_a="capsule", type_b="sphere"),  # reversed: swap_contacts
        case("box_hfield", (0.1, 0.0, FLAT_HEIGHT + 0.03), quat([0, 1, 1], 0.2), (0.1, 0.08, 0.05)),
        case("geoms", (0.1, -0.2, 0.14), IDENT, (0.1, 0.1, 0.05), (0, 0, 0), IDENT, (0.5, 0.5, 0.1),
             type_a="box", type_b="box"),
        case("sphere_plane", (0, 0, 0.5), IDENT, (r, 0, 0)),  # none: a world with no contacts
    ]
    flat, strided = run(cases), run(cases, strided=True)
    assert [len(c[2]) for c in flat][:4] == [len(c[2]) for c in strided][:4] and min(len(c[2]) for c in flat[:4]) > 0
    for a, b in zip(flat, strided):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)


def test_collide_geoms_dispatch_and_swap():
    r = 0.05
    cap = ((0, 0, 0), TO_Y, (0.08, 0.3, 0))
    sph = ((0.12, 0.1, 0), IDENT, (r, 0, 0))
    res = run([
        case("geoms", *sph, *cap, type_a="sphere", type_b="capsule"),
        case("geoms", *cap, *sph, type_a="capsule", type_b="sphere"),
        case("geoms", (0.1, -0.2, 0.14), IDENT, (0.1, 0.1, 0.05), (0, 0, 0), IDENT, (0.5, 0.5, 0.1),
             type_a="box", type_b="box"),
    ])
    (p0, n0, d0), (p1, n1, d1) = res[0], res[1]
    np.testing.assert_allclose(d0, [0.01], atol=TOL)
    np.testing.assert_allclose(d1, d0, atol=TOL)
    np.testing.assert_allclose(n1, -n0, atol=TOL)
    np.testing.assert_allclose(p1, [[0.08, 0.1, 0]], atol=TOL)  # witness on the capsule
    assert len(res[2][2]) == 4


# ---------------------------------------------------------------------------------- heightfield
def test_shapes_on_flat_heightfield_match_plane():
    r, h = 0.05, 0.2
    hb = np.array([0.1, 0.05, 0.02])
    q_box = quat([0.3, 1.0, 0.2], 0.5)
    plane = dict(b_pos=(0, 0, FLAT_HEIGHT), b_size=(0, 0, 1), margin=0.03)
    a_cases = [("sphere", (0.1, 0.2, FLAT_HEIGHT + 0.04), IDENT, (r, 0, 0)),
               ("capsule", (0.3, -0.2, FLAT_HEIGHT + 0.04), qmul(quat([0, 1, 0], 0.1), TO_X),
                (r, h, 0)),
               ("box", (-0.2, 0.1, FLAT_HEIGHT + 0.06), q_box, hb)]
    cases = []
    for kind, p, q, s in a_cases:
        cases.append(case(f"{kind}_plane", p, q, s, **plane))
        cases.append(case(f"{kind}_hfield", p, q, s, margin=0.03, terrain=0))
    res = run(cases)
    for i in range(0, len(cases), 2):
        pp, pn, pd = sort_by(*res[i])
        hp, hn, hd = res[i + 1]
        assert len(hd) >= len(pd) > 0
        np.testing.assert_allclose(hn, np.tile([0, 0, 1], (len(hd), 1)), atol=TOL)
        # every plane contact (corners / end spheres) appears among the heightfield samples
        for p, d in zip(pp, pd):
            k = np.argmin(np.linalg.norm(hp - p, axis=1))
            np.testing.assert_allclose(hp[k], p, atol=TOL)
            np.testing.assert_allclose(hd[k], d, atol=TOL)
        # the extra samples (capsule middle, bottom-face points) are no deeper than the deepest
        assert hd.max() <= pd.max() + TOL


def test_sphere_on_slope_and_step_edge():
    a = np.deg2rad(20.0)
    n_slope = np.array([-np.sin(a), 0.0, np.cos(a)])
    r = 0.1
    ground = np.array([0.3, 0.1, np.tan(a) * 0.3])
    c = ground + n_slope * (r - 0.02)
    res = run([
        case("sphere_hfield", c, IDENT, (r, 0, 0), terrain=1),
        # the step rises between x = -0.05 and 0; centre above the riser cells, low
        case("sphere_hfield", (-0.02, 0.0, 0.1), IDENT, (r, 0, 0), terrain=2),
        # well above the top of the step: no contact
        case("sphere_hfield", (0.5, 0.0, 0.35), IDENT, (r, 0, 0), terrain=2, margin=0.01),
    ])
    pos, nrm, dep = res[0]
    np.testing.assert_allclose(dep, [0.02], atol=TOL)
    np.testing.assert_allclose(nrm, [n_slope], atol=TOL)
    np.testing.assert_allclose(pos, [c - n_slope * r], atol=TOL)
    pos, nrm, dep = res[1]
    assert len(dep) == 1 and dep[0] > 0
    # pushed back off the step (-x) and up, not into it
    assert nrm[0, 0] < -0.9 and nrm[0, 2] > 0
    np.testing.assert_allclose(np.linalg.norm(nrm[0]), 1.0, atol=TOL)
    assert len(res[2][2]) == 0


def test_capsule_and_box_on_step():
    r, h = 0.05, 0.2
    hb = np.array([0.1, 0.05, 0.04])
    res = run([
        # capsule along x lying across the step: the high end rests on the top at 0.2
        case("capsule_hfield", (0.15, 0.0, 0.2 + r - 0.01), TO_X, (r, h, 0), terrain=2, margin=0.0),
        # box straddling the step edge, resting on the top
        case("box_hfield", (0.06, 0.0, 0.2 + 0.04 - 0.01), IDENT, hb, terrain=2),
    ])
    pos, nrm, dep = res[0]
    # end sphere at x = 0.35 and the middle at x = 0.15 touch the top; the low end at -0.05
    # hangs above the riser (its plane is steep) but is reported only if penetrating
    top = np.abs(nrm[:, 2] - 1) < 1e-5
    np.testing.assert_allclose(dep[top], 0.01, atol=TOL)
    assert top.sum() == 2
    pos, nrm, dep = res[1]
    top = np.abs(nrm[:, 2] - 1) < 1e-5
    # box spans x in [-0.04, 0.16]: the 2 corners and the edge midpoint at x = 0.16, the face
    # centre and the 2 side midpoints at x = 0.06 rest on the top; the x = -0.04 samples lie
    # above the steep riser cell, outside its plane
    assert top.sum() == 6 and len(dep) == 6
    np.testing.assert_allclose(dep[top], 0.01, atol=TOL)


# ---------------------------------------------------------------------------------- properties
def _sdf(kind, pos, q, size, p):
    """Numpy signed distance of world points p (..., 3) to a geom."""
    local = rotate(np.r_[-np.asarray(q[:3]), q[3]], np.atleast_2d(p) - pos)
    if kind == "sphere":
        return np.linalg.norm(local, axis=1) - size[0]
    if kind == "capsule":
        z = np.clip(local[:, 2], -size[1], size[1])
        return np.linalg.norm(local - np.stack([0 * z, 0 * z, z], 1), axis=1) - size[0]
    qd = np.abs(local) - np.asarray(size)
    return np.linalg.norm(np.maximum(qd, 0), axis=1) + np.minimum(qd.max(axis=1), 0)


def _random_geom(kind, rng):
    if kind == "sphere":
        size = (rng.uniform(0.03, 0.15), 0, 0)
    elif kind == "capsule":
        size = (rng.uniform(0.03, 0.1), rng.uniform(0.05, 0.3), 0)
    else:
        size = tuple(rng.uniform(0.03, 0.3, 3))
    q = rng.normal(size=4)
    return q / np.linalg.norm(q), size


def _bound(kind, size):
    return size[0] if kind == "sphere" else size[0] + size[1] if kind == "capsule" else np.linalg.norm(size)


@pytest.mark.parametrize("kinds", [("sphere", "capsule"), ("capsule", "capsule"), ("sphere", "box"),
                                   ("capsule", "box"), ("box", "box"), ("box", "capsule")])
def test_random_pairs_witnesses_on_both_surfaces(kinds):
    """Random overlapping poses: normals are unit, pos lies on A's surface (inside for the
    sphere-swept capsule ends), pos + normal * depth on B's surface, and every overlap that
    interior sampling can prove gets a contact; exact pairs report the true deepest depth."""
    ka, kb = kinds
    rng = np.random.default_rng(["sphere", "capsule", "box"].index(ka) * 3 + len(kb))
    cases, geoms = [], []
    margin = 0.01
    for _ in range(150):
        qa, sa = _random_geom(ka, rng)
        qb, sb = _random_geom(kb, rng)
        d = rng.normal(size=3)
        pa = d / np.linalg.norm(d) * rng.uniform(0.2, 1.0) * (_bound(ka, sa) + _bound(kb, sb))
        geoms.append((pa, qa, sa, np.zeros(3), IDENT if kb == "sphere" else qb, sb))
        cases.append(case("geoms", pa, qa, sa, np.zeros(3), geoms[-1][4], sb, margin=margin,
                          type_a=ka, type_b=kb))
    res = run(cases)
    exact = kinds in [("sphere", "capsule"), ("capsule", "capsule"), ("sphere", "box")]
    tol = 2e-4
    for (pa, qa, sa, pb, qb, sb), (pos, nrm, dep) in zip(geoms, res):
        # points inside A: does A provably overlap B?
        if ka == "box":
            inner = pa + rotate(qa, sa * rng.uniform(-1, 1, (400, 3)))
        else:
            t = rng.uniform(-1, 1, 400) * (sa[1] if ka == "capsule" else 0)
            inner = pa + rotate(qa, np.stack([0 * t, 0 * t, t], 1)) + \
                rng.normal(size=(400, 3)) * sa[0] * 0.3
            inner = inner[_sdf(ka, pa, qa, sa, inner) < 0]
        if (_sdf(kb, pb, qb, sb, inner) < -1e-3).any():
            assert len(dep) > 0
        assert len(dep) <= col.MAX_CONTACTS[tuple(sorted(kinds, key=list(GEOM).index))]
        if len(dep) == 0:
            continue
        np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
        assert np.all(dep > -margin)
        sda = _sdf(ka, pa, qa, sa, pos)
        sdb = _sdf(kb, pb, qb, sb, pos + nrm * dep[:, None])
        # witnesses on a capsule from its end spheres may lie inside it (capsule-box ends)
        assert np.all(sda < tol), sda
        assert np.all(sdb < tol), sdb
        if ka != "capsule":
            np.testing.assert_allclose(sda, 0.0, atol=tol)
        if kb != "capsule" or ka == "capsule":
            np.testing.assert_allclose(sdb, 0.0, atol=tol)
        if exact:
            # deepest contact = true penetration (dense sampling of A's axis)
            t = np.linspace(-1, 1, 2001) * (sa[1] if ka == "capsule" else 0)
            axis = pa + rotate(qa, np.stack([0 * t, 0 * t, t], 1))
            true_depth = sa[0] - _sdf(kb, pb, qb, sb, axis).min()
            np.testing.assert_allclose(dep.max(), true_depth, atol=1e-3)


def test_box_hfield_bottom_face_samples_follow_orientation():
    hb = np.array([0.1, 0.05, 0.04])
    q = qmul(quat([0, 0, 1], 0.3), quat([1, 0, 0], np.pi / 2))  # local y up/down, then yawed
    c = np.array([0.2, -0.1, FLAT_HEIGHT + hb[1] - 0.01])
    pos, nrm, dep = run1(pair="box_hfield", a_pos=c, a_quat=q, a_size=hb, terrain=0)
    # the bottom face is local -y: its 4 corners, 4 edge midpoints and centre, 0.01 deep
    expect = np.array([c + rotate(q, [sx * hb[0], -hb[1], sz * hb[2]])
                       for sx in (-1, 0, 1) for sz in (-1, 0, 1)])
    assert len(dep) == 9
    np.testing.assert_allclose(dep, 0.01, atol=TOL)
    np.testing.assert_allclose(sort_by(pos)[0], sort_by(expect)[0], atol=TOL)


def test_type_enums_match_mujoco_and_contact_limits_match_table():
    mujoco = pytest.importorskip("mujoco")
    from kernels import layout

    G, J = mujoco.mjtGeom, mujoco.mjtJoint
    assert (layout.GEOM_PLANE, layout.GEOM_HFIELD, layout.GEOM_SPHERE, layout.GEOM_CAPSULE, layout.GEOM_BOX) == (
        int(G.mjGEOM_PLANE), int(G.mjGEOM_HFIELD), int(G.mjGEOM_SPHERE), int(G.mjGEOM_CAPSULE), int(G.mjGEOM_BOX))
    assert (layout.JOINT_FREE, layout.JOINT_BALL, layout.JOINT_SLIDE, layout.JOINT_HINGE) == (
        int(J.mjJNT_FREE), int(J.mjJNT_BALL), int(J.mjJNT_SLIDE), int(J.mjJNT_HINGE))
    assert col.MAX_CONTACTS_PRIMITIVE_PAIR == max(
        v for (a, b), v in col.MAX_CONTACTS.items() if b not in ("plane", "hfield"))
    assert col.MAX_CONTACTS_PLANE == max(v for (a, b), v in col.MAX_CONTACTS.items() if b == "plane")
    assert col.MAX_CONTACTS_HFIELD == max(v for (a, b), v in col.MAX_CONTACTS.items() if b == "hfield")


@wp.kernel
def _max_contacts_kernel(types: wp.array(dtype=int), plane: wp.array(dtype=int), hfield: wp.array(dtype=int),
                         pair: wp.array2d(dtype=int)):
    i = wp.tid()
    plane[i] = col.max_contacts_plane(types[i])
    hfield[i] = col.max_contacts_hfield(types[i])
    for j in range(types.shape[0]):
        pair[i, j] = col.max_contacts_pair(types[i], types[j])


def test_per_type_contact_limits_match_table():
    """The per-type limits that detect_contacts reserves room with are the MAX_CONTACTS table."""
    names = list(GEOM)
    types = wp.array([GEOM[n] for n in names], dtype=int, device="cpu")
    k = len(names)
    plane, hfield = wp.zeros(k, dtype=int, device="cpu"), wp.zeros(k, dtype=int, device="cpu")
    pair = wp.zeros((k, k), dtype=int, device="cpu")
    wp.launch(_max_contacts_kernel, dim=k, inputs=[types, plane, hfield, pair], device="cpu")
    for i, a in enumerate(names):
        assert plane.numpy()[i] == col.MAX_CONTACTS[(a, "plane")], a
        assert hfield.numpy()[i] == col.MAX_CONTACTS[(a, "hfield")], a
        for j, b in enumerate(names):
            key = (a, b) if (a, b) in col.MAX_CONTACTS else (b, a)
            assert pair.numpy()[i, j] == col.MAX_CONTACTS[key], (a, b)
