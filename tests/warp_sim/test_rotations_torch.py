"""The torch rotations against their numpy counterparts (warp_sim.data.rotations)."""

import numpy as np
import torch

from warp_sim import rotations_torch as rt
from warp_sim.data import rotations as rn


def _random(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True), rng.normal(size=(n, 3))


def test_matches_numpy_rotations():
    rng = np.random.default_rng(3)
    q, v = _random(rng, 64)
    q2, _ = _random(rng, 64)
    tq, tv, tq2 = (torch.tensor(x, dtype=torch.float64) for x in (q, v, q2))
    tol = dict(atol=1e-12, rtol=0)
    np.testing.assert_allclose(rt.quat_mul(tq, tq2).numpy(), rn.quat_mul(q, q2), **tol)
    np.testing.assert_allclose(rt.quat_conj(tq).numpy(), rn.quat_conj(q), **tol)
    np.testing.assert_allclose(rt.quat_rotate(tq, tv).numpy(), rn.quat_rotate(q, v), **tol)
    np.testing.assert_allclose(rt.quat_rotate_inverse(tq, tv).numpy(), rn.quat_rotate(rn.quat_conj(q), v), **tol)
    np.testing.assert_allclose(rt.quat_to_axis_angle(tq).numpy(), rn.quat_to_axis_angle(q), atol=1e-10)
    rv = rng.normal(size=(64, 3))
    rv[0] = 0.0  # the small-angle branch
    np.testing.assert_allclose(rt.axis_angle_to_quat(torch.tensor(rv)).numpy(), rn.axis_angle_to_quat(rv), **tol)
    np.testing.assert_allclose(rt.heading_angle(tq).numpy(), rn.heading_angle(q), atol=1e-12)


def test_yaw_to_quat_round_trips_through_heading():
    yaw = torch.linspace(-3.1, 3.1, 25, dtype=torch.float64)
    np.testing.assert_allclose(rt.heading_angle(rt.yaw_to_quat(yaw)).numpy(), yaw.numpy(), atol=1e-12)
