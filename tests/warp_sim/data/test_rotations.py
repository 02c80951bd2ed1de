"""Rotation utilities: conversions, slerp, and the continuous intrinsic-XYZ decomposition."""

import numpy as np

from warp_sim.data import rotations as rot


def test_matrix_quat_axis_angle_round_trips(rng):
    q = rot.quat_normalize(rng.normal(size=(200, 4)))
    q2 = rot.matrix_to_quat(rot.quat_to_matrix(q))
    assert np.all(np.abs(np.sum(q * q2, axis=-1)) > 1 - 1e-12)
    r = rng.uniform(-1, 1, size=(200, 3)) * 2.0
    np.testing.assert_allclose(rot.quat_to_axis_angle(rot.axis_angle_to_quat(r)), r, atol=1e-10)
    v = rng.normal(size=(200, 3))
    np.testing.assert_allclose(rot.quat_rotate(q, v), np.einsum("nij,nj->ni", rot.quat_to_matrix(q), v),
                               atol=1e-12)


def test_euler_xyz_principal_round_trip(rng):
    ang = rng.uniform([-np.pi, -np.pi / 2 + 0.01, -np.pi], [np.pi, np.pi / 2 - 0.01, np.pi], size=(500, 3))
    m = rot.quat_to_matrix(rot.euler_to_quat(ang, "xyz"))
    np.testing.assert_allclose(rot.matrix_to_euler_xyz(m), ang, atol=1e-9)


def test_euler_sequence_is_continuous_through_large_angles():
    # knee-like flexion beyond 90 deg plus a spinning x angle beyond pi: needs both the
    # second branch (a + pi, pi - b, c + pi) and 2 pi unwrapping to be recovered.
    t = np.linspace(0, 1, 301)
    ang = np.stack([0.3 + 4.0 * t, 2.2 * np.sin(np.pi * t) + 0.1, -0.2 + 0.5 * np.cos(3 * t)], axis=-1)
    cos_b = np.abs(np.cos(ang[:, 1]))
    assert cos_b.min() > 1e-3  # this sequence stays clear of the exact lock
    got = rot.quat_to_euler_xyz_sequence(rot.euler_to_quat(ang, "xyz"))
    np.testing.assert_allclose(got, ang, atol=1e-8)


def test_euler_sequence_starts_on_the_solution_nearer_zero():
    """A knee bent 115 deg about y, with small x and z: the first frame is (x, 2.0, z), not the
    principal (x + pi, pi - 2.0, z + pi) whose x and z no PD target pi * a (|a| <= 1) holds; a
    first frame whose principal solution is the nearer keeps it."""
    knee = np.array([[0.05, np.radians(115.0), -0.04]])
    got = rot.quat_to_euler_xyz_sequence(rot.euler_to_quat(knee, "xyz"))
    np.testing.assert_allclose(got, knee, atol=1e-9)
    seq = np.stack([np.full(20, 0.3), np.linspace(np.radians(115.0), np.radians(40.0), 20), np.full(20, -0.2)], -1)
    got = rot.quat_to_euler_xyz_sequence(rot.euler_to_quat(seq, "xyz"))
    np.testing.assert_allclose(got, seq, atol=1e-8)  # continuous from there on
    bent_back = np.array([[2.5, 0.4, -0.3]])  # principal (2.5, 0.4, -0.3) vs (-0.64, 2.74, 2.84)
    got = rot.quat_to_euler_xyz_sequence(rot.euler_to_quat(bent_back, "xyz"))
    np.testing.assert_allclose(got, bent_back, atol=1e-9)


def test_euler_sequence_through_exact_gimbal_lock_stays_continuous_and_exact():
    t = np.linspace(0, 1, 101)
    ang = np.stack([0.4 * t, np.pi / 2 * (0.5 + t), 0.3 - 0.2 * t], axis=-1)  # b hits pi/2 exactly
    q = rot.euler_to_quat(ang, "xyz")
    got = rot.quat_to_euler_xyz_sequence(q)
    # the rotation is always reproduced
    back = rot.euler_to_quat(got, "xyz")
    assert np.all(np.abs(np.sum(back * q, axis=-1)) > 1 - 1e-6)
    # and no angle jumps between frames (a wrong branch or a lock flip would jump by ~pi)
    assert np.abs(np.diff(got, axis=0)).max() < 0.1


def test_slerp_and_swing(rng):
    a = rot.quat_normalize(rng.normal(size=(50, 4)))
    b = rot.quat_normalize(rng.normal(size=(50, 4)))
    mid = rot.quat_slerp(a, b, 0.5)
    # midpoint is equidistant from both ends and half the total angle away
    d_am = rot.quat_angle(rot.quat_mul(rot.quat_conj(a), mid))
    d_mb = rot.quat_angle(rot.quat_mul(rot.quat_conj(mid), b))
    d_ab = rot.quat_angle(rot.quat_mul(rot.quat_conj(a), b))
    np.testing.assert_allclose(d_am, d_mb, atol=1e-9)
    np.testing.assert_allclose(d_am, d_ab / 2, atol=1e-9)
    u = rng.normal(size=(50, 3))
    v = rng.normal(size=(50, 3))
    v[0] = -u[0]  # opposite directions
    s = rot.swing_between(u, v)
    np.testing.assert_allclose(rot.quat_rotate(s, u / np.linalg.norm(u, axis=-1, keepdims=True)),
                               v / np.linalg.norm(v, axis=-1, keepdims=True), atol=1e-9)


def test_gaussian_filter_preserves_constants_and_lines():
    x = np.stack([np.full(40, 3.0), np.arange(40.0)], axis=1)
    y = rot.gaussian_filter1d(x, 2.0, axis=0)
    np.testing.assert_allclose(y[:, 0], 3.0)
    np.testing.assert_allclose(y[10:30, 1], x[10:30, 1], atol=1e-9)  # interior of a line unchanged


def test_damped_decomposition_near_the_lock_bounds_the_rates():
    """A knee flexing through 90 deg twice with a 0.15 rad twist about the parent's z: exactly
    decomposed, x and z swing to 1.16 rad at 35 rad/s; with lock_damping the rates stay under
    15 rad/s for at most max_lock_error of rotation error, and frames away from the lock
    (|cos b| >= lock_band) are the exact solution."""
    t = np.linspace(0, 2, 61)
    b = 0.4 + 1.5 * np.sin(np.pi * t / 2) ** 2
    q = rot.quat_mul(rot.quat_from_axis("z", 0.15 * np.sin(3 * np.pi * t)), rot.quat_from_axis("y", b))
    exact = rot.quat_to_euler_xyz_sequence(q)
    damped = rot.quat_to_euler_xyz_sequence(q, lock_damping=0.2, lock_band=0.6)

    def rate(ang):
        return np.abs(np.diff(ang, axis=0)).max() * 30.0

    def error(ang):
        back = rot.euler_to_quat(ang, "xyz")
        return 2.0 * np.arccos(np.clip(np.abs(np.sum(back * q, axis=-1)), 0.0, 1.0))

    assert rate(exact) > 25.0 and error(exact).max() < 1e-6
    assert rate(damped) < 15.0 and error(damped).max() <= 0.1
    far = np.abs(np.cos(exact[:, 1])) >= 0.6
    first_near = int(np.argmin(far))
    assert first_near > 0
    np.testing.assert_allclose(damped[:first_near], exact[:first_near], atol=1e-12)
