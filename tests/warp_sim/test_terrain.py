"""Terrain generators, heightfield queries (kernel vs numpy reference) and the height map."""

import numpy as np
import pytest
import warp as wp

from kernels import collision as col
from kernels.terrain import hfield_height, hfield_normal, height_map_kernel
from warp_sim import terrain as T


@wp.kernel
def _query_kernel(h2: wp.array2d(dtype=float), h3: wp.array3d(dtype=float), terrain: int,
                  origin: wp.vec2, spacing: float, pts: wp.array(dtype=wp.vec3), radius: float,
                  out_h2: wp.array(dtype=float), out_h3: wp.array(dtype=float),
                  out_n2: wp.array(dtype=wp.vec3), out_n3: wp.array(dtype=wp.vec3),
                  c_out: col.ContactOut, c_n: wp.array(dtype=int)):
    i = wp.tid()
    p = pts[i]
    out_h2[i] = hfield_height(h2, origin, spacing, p[0], p[1])
    out_h3[i] = hfield_height(h3, terrain, origin, spacing, p[0], p[1])
    out_n2[i] = hfield_normal(h2, origin, spacing, p[0], p[1])
    out_n3[i] = hfield_normal(h3, terrain, origin, spacing, p[0], p[1])
    c_n[i] = col.collide_sphere_hfield(p, wp.quat_identity(), wp.vec3(radius, 0.0, 0.0), h3,
                                       terrain, origin, spacing, 0.0, i, c_out)


def query(field, pts, radius=0.1, others=()):
    """Run the query kernel on field (stacked as terrain index len(others) after others)."""
    pts = np.asarray(pts, dtype=np.float32)
    if pts.shape[1] == 2:
        pts = np.concatenate([pts, np.zeros((len(pts), 1), np.float32)], axis=1)
    n = len(pts)
    h3, origin, spacing = T.stack_to_warp(list(others) + [field], device="cpu")
    h2 = wp.array(field.heights, dtype=float, device="cpu")
    outs = [wp.zeros(n, dtype=float), wp.zeros(n, dtype=float), wp.zeros(n, dtype=wp.vec3),
            wp.zeros(n, dtype=wp.vec3), wp.zeros(n, dtype=wp.vec3), wp.zeros(n, dtype=wp.vec3),
            wp.zeros(n, dtype=float), wp.zeros(n, dtype=int)]
    wp.launch(_query_kernel, dim=n, device="cpu",
              inputs=[h2, h3, len(others), origin, spacing, wp.array(pts, dtype=wp.vec3), radius],
              outputs=outs[:4] + [contact_out(*outs[4:7]), outs[7]])
    return [o.numpy() for o in outs]


def contact_out(pos, normal, depth):
    c = col.ContactOut()
    c.pos, c.normal, c.depth = pos, normal, depth
    return c


def test_queries_match_numpy_reference_with_clamping():
    rng = np.random.default_rng(0)
    field = T.Heightfield(rng.normal(size=(13, 17)) * 0.3, (-0.4, 0.7), 0.1)
    other = T.Heightfield(np.zeros((13, 17)), (-0.4, 0.7), 0.1)
    x0, x1, y0, y1 = field.extent
    pts = np.stack([rng.uniform(x0 - 0.5, x1 + 0.5, 400), rng.uniform(y0 - 0.5, y1 + 0.5, 400)], 1)
    pts[:5] = [[x0, y0], [x1, y1], [x0 + 0.1, y0 + 0.2], [x0 - 1, y0 + 0.35], [x1 + 0.2, y1 + 3]]
    h2, h3, n2, n3, *_ = query(field, pts, others=[other])
    ref_h = field.height_at(pts[:, 0], pts[:, 1])
    ref_n = field.normal_at(pts[:, 0], pts[:, 1])
    np.testing.assert_allclose(h2, ref_h, atol=1e-5)
    np.testing.assert_allclose(h3, ref_h, atol=1e-5)
    # (normals exactly on the grid border are one-sided either way: rounding picks the side)
    np.testing.assert_allclose(n2[2:], ref_n[2:], atol=1e-5)
    np.testing.assert_allclose(n3[2:], ref_n[2:], atol=1e-5)
    # nodes are interpolated exactly; outside the grid the nearest edge height is used
    np.testing.assert_allclose(h2[2], field.heights[2, 1], atol=1e-6)
    np.testing.assert_allclose(h2[4], field.heights[-1, -1], atol=1e-6)
    np.testing.assert_allclose(field.height_at(x0 - 1, y0 + 0.35),
                               0.5 * (field.heights[3, 0] + field.heights[4, 0]), atol=1e-6)
    # piecewise planar: the normal is perpendicular to the triangle edges through the point
    ix, iy = 3, 4
    p00 = np.array([x0 + ix * 0.1, y0 + iy * 0.1, field.heights[iy, ix]])
    p10 = p00 + [0.1, 0, field.heights[iy, ix + 1] - p00[2]]
    p11 = p00 + [0.1, 0.1, field.heights[iy + 1, ix + 1] - p00[2]]
    nrm = field.normal_at(p00[0] + 0.07, p00[1] + 0.02)  # lower-right triangle (fx >= fy)
    np.testing.assert_allclose([(p10 - p00) @ nrm, (p11 - p00) @ nrm], 0.0, atol=1e-9)


def test_slope_angle_and_normal():
    angle = np.deg2rad(17.0)
    field = T.slope(angle, size=6.0, spacing=0.05)
    pts = np.array([[2.0, 0.3], [-2.2, 0.1], [0.2, 2.4]])
    _, h3, _, n3, *_ = query(field, pts)
    s, c = np.sin(angle), np.cos(angle)
    np.testing.assert_allclose(n3, [[-s, 0, c], [s, 0, c], [0, -s, c]], atol=1e-5)
    # constant gradient tan(angle) away from the flat centre
    h = field.height_at(np.array([2.0, 2.5]), np.array([0.3, 0.3]))
    np.testing.assert_allclose((h[1] - h[0]) / 0.5, np.tan(angle), rtol=1e-5)
    down = T.slope(-angle, size=6.0, spacing=0.05)
    assert down.height_at(2.5, 0.0) < 0


@pytest.mark.parametrize("up", [True, False])
def test_stairs_step_height_and_depth(up):
    step_h, step_d = 0.12, 0.3
    field = T.stairs(step_h, step_d, up=up, size=6.0, spacing=0.05)
    # along +x: plateaus every step_d, each step_h above (or below) the previous
    x = np.arange(1.2, 2.95, 0.01)
    h = field.height_at(x, np.zeros_like(x))
    levels = np.unique(np.round(field.heights / step_h, 6))
    np.testing.assert_allclose(levels, np.round(levels))  # all heights are whole steps
    jumps = np.diff(h)
    big = np.abs(jumps) > 1e-6
    # each riser is one cell wide (0.05 m), rising step_h over it
    rises = np.add.reduceat(jumps, np.flatnonzero(big & ~np.r_[False, big[:-1]]))
    np.testing.assert_allclose(np.abs(rises), step_h, atol=1e-5)
    assert np.all(np.sign(rises) == (1 if up else -1))
    starts = x[1:][big & ~np.r_[False, big[:-1]]]
    np.testing.assert_allclose(np.diff(starts), step_d, atol=0.051)


def test_rough_and_obstacles():
    field = T.rough(0.08, 1.5, seed=1, size=6.0)
    assert np.abs(field.heights).max() <= 0.08 + 1e-6
    assert np.abs(field.heights).max() > 0.03
    # smooth noise: neighbouring nodes differ by much less than the amplitude
    assert np.abs(np.diff(field.heights, axis=1)).max() < 0.02
    again = T.rough(0.08, 1.5, seed=1, size=6.0)
    np.testing.assert_array_equal(field.heights, again.heights)
    assert not np.array_equal(field.heights, T.rough(0.08, 1.5, seed=2, size=6.0).heights)
    obs = T.obstacles(6, 0.4, 0.15, seed=3, tile_size=6.0)
    assert set(np.unique(obs.heights)) == {0.0, np.float32(0.15)}
    assert 0.3 * 6 * 0.16 <= (obs.heights > 0).sum() * 0.05 ** 2 <= 6 * 0.45 ** 2


def _assert_flat_near(field, spawn_xy, radius=1.0, n=500, seed=0):
    rng = np.random.default_rng(seed)
    r = radius * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    h = field.height_at(spawn_xy[0] + r * np.cos(a), spawn_xy[1] + r * np.sin(a))
    h0 = field.height_at(*spawn_xy)
    np.testing.assert_allclose(h, h0, atol=1e-6)
    nrm = field.normal_at(spawn_xy[0] + r * np.cos(a), spawn_xy[1] + r * np.sin(a))
    np.testing.assert_allclose(nrm[:, 2], 1.0, atol=1e-6)


def test_generators_keep_spawn_flat():
    for f in [T.slope(0.4), T.stairs(0.2, 0.25), T.stairs(0.2, 0.25, up=False),
              T.rough(0.1, 2.0), T.obstacles(40, 0.5, 0.2)]:
        _assert_flat_near(f, (0.0, 0.0))
        assert np.ptp(f.heights) > 0.05  # and they are not flat elsewhere


def test_terrain_grid_tiles_and_spawns():
    field, spawn, tile_rc = T.terrain_grid(num_rows=3, num_cols=6, tile_size=4.0, spacing=0.05,
                                           num_worlds=20, seed=0, max_step_height=0.2)
    assert field.heights.shape == (3 * 80 + 1, 6 * 80 + 1)
    assert spawn.shape == (20, 2) and tile_rc.shape == (20, 2)
    np.testing.assert_array_equal(tile_rc[7], [1, 1])
    np.testing.assert_allclose(spawn[7], [6.0, 6.0])
    for xy in spawn:
        _assert_flat_near(field, xy, n=100)
    # difficulty grows with the row: stairs-up (column 2) step height
    steps = []
    for r in range(3):
        c = np.array([2.5 * 4.0, (r + 0.5) * 4.0])
        steps.append(field.height_at(c[0] + 1.5, c[1]) - field.height_at(*c))
    assert steps[0] > 0 and np.all(np.diff(steps) > 0)
    np.testing.assert_allclose(steps[-1], 0.2 * np.round(steps[-1] / 0.2), atol=1e-5)
    with pytest.raises(ValueError, match="unknown terrain type"):
        T.terrain_grid(types=("lava",))
    with pytest.raises(ValueError, match="heights"):
        T.Heightfield(np.zeros(5), (0, 0), 0.1)


def test_sphere_contact_on_stairs_edge():
    step_h, step_d = 0.15, 0.3
    field = T.stairs(step_h, step_d, size=4.0, spacing=0.05)
    # first riser along +x: find where the height jumps
    x = np.arange(1.0, 1.5, 0.001)
    hx = field.height_at(x, np.zeros_like(x))
    x_lo, x_hi = x[np.flatnonzero(hx > 1e-6)[0] - 1], x[np.flatnonzero(hx > step_h - 1e-6)[0]]
    r = 0.1
    # sphere against the riser from the low side, centre above the riser cells
    centre = [0.5 * (x_lo + x_hi), 0.2, 0.06]
    # and resting on the top, 0.01 deep
    top = [x_hi + 0.1, -0.3, step_h + r - 0.01]
    *_, c_pos, c_normal, c_depth, c_n = query(field, [centre, top], radius=r)
    assert c_n[0] == 1 and c_depth[0] > 0
    assert c_normal[0, 0] < -0.9 and c_normal[0, 2] > 0  # away from the step (-x), upward
    assert c_n[1] == 1
    np.testing.assert_allclose(c_depth[1], 0.01, atol=1e-5)
    np.testing.assert_allclose(c_normal[1], [0, 0, 1], atol=1e-6)


def test_height_map_kernel_rotated():
    rng = np.random.default_rng(5)
    fields = [T.rough(0.2, 1.0, seed=s, size=6.0, flat_radius=0.0) for s in (0, 1)]
    heights, origin, spacing = T.stack_to_warp(fields, device="cpu")
    n, gy, gx, side = 3, 5, 4, 2.0
    root = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(0.8, 1.0, n)], 1)
    yaw = np.array([0.0, np.pi / 2, 2.3])
    world_terrain = np.array([0, 1, 1])
    out = wp.zeros((n, gy, gx), dtype=float, device="cpu")
    wp.launch(height_map_kernel, dim=(n, gy, gx), device="cpu",
              inputs=[wp.array(root, dtype=wp.vec3), wp.array(yaw, dtype=float),
                      wp.array(world_terrain, dtype=int), heights, origin, spacing, side],
              outputs=[out])
    got = out.numpy()
    u = np.linspace(-side / 2, side / 2, gx)
    v = np.linspace(-side / 2, side / 2, gy)
    uu, vv = np.meshgrid(u, v)  # (gy, gx)
    for w in range(n):
        c, s = np.cos(yaw[w]), np.sin(yaw[w])
        x = root[w, 0] + c * uu - s * vv
        y = root[w, 1] + s * uu + c * vv
        ref = fields[world_terrain[w]].height_at(x, y) - root[w, 2]
        np.testing.assert_allclose(got[w], ref, atol=1e-5)
    np.testing.assert_allclose(
        got, T.height_map_reference(fields, world_terrain, root, yaw, gx, gy, side), atol=1e-5)
    # yaw pi/2: the forward row (u = +side/2, last column) lies along world +y
    f = fields[1]
    ahead = f.height_at(root[1, 0], root[1, 1] + side / 2) - root[1, 2]
    np.testing.assert_allclose(got[1, gy // 2, -1], ahead, atol=1e-5)
    # a length-1 terrain index array is shared by all worlds (through the launch wrapper)
    T.launch_height_map(heights, origin, spacing, wp.array(root, dtype=wp.vec3),
                        wp.array(yaw, dtype=float), wp.array([1], dtype=int), out, side)
    np.testing.assert_allclose(
        out.numpy(), T.height_map_reference(fields, 1, root, yaw, gx, gy, side), atol=1e-5)
    x = root[0, 0] + uu
    y = root[0, 1] + vv
    np.testing.assert_allclose(out.numpy()[0], fields[1].height_at(x, y) - root[0, 2], atol=1e-5)
    with pytest.raises(ValueError, match="world_terrain"):
        T.launch_height_map(heights, origin, spacing, wp.array(root, dtype=wp.vec3),
                            wp.array(yaw, dtype=float), wp.array([0, 1], dtype=int), out, side)
