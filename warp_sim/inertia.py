"""Mass properties of uniform solid geoms, as MuJoCo computes them (mjCGeom::SetInertia): the
one implementation, used by the MJCF loader (geom-derived inertia) and by ``warp_sim.scene``
(objects added in code). Sizes follow ``kernels.layout`` (sphere (r,0,0), capsule (r, half
length, 0) along local z, box half extents)."""

from __future__ import annotations

import math

import numpy as np

from kernels.layout import GEOM_BOX, GEOM_CAPSULE, GEOM_SPHERE


def geom_volume(gtype: int, size: np.ndarray) -> float:
    """Volume of the solid (m^3); 0 for planes and heightfields."""
    if gtype == GEOM_SPHERE:
        return 4 * math.pi * size[0] ** 3 / 3
    if gtype == GEOM_CAPSULE:
        r, h = size[0], 2 * size[1]
        return math.pi * (r * r * h + 4 * r ** 3 / 3)
    if gtype == GEOM_BOX:
        return 8 * size[0] * size[1] * size[2]
    return 0.0


def geom_inertia(gtype: int, size: np.ndarray, mass: float) -> np.ndarray:
    """Diagonal inertia about the geom centre, in the geom frame (mjCGeom::SetInertia)."""
    if gtype == GEOM_SPHERE:
        return np.full(3, 2 * mass * size[0] ** 2 / 5)
    if gtype == GEOM_CAPSULE:
        r, h = size[0], 2 * size[1]
        m_sph = mass * 4 * r / (4 * r + 3 * h)  # mass share of the two hemispheres
        m_cyl = mass - m_sph
        ixy = m_cyl * (3 * r * r + h * h) / 12
        iz = m_cyl * r * r / 2
        # hemispheres: own inertia + parallel-axis shift of their centres along z
        i_sph = 2 * m_sph * r * r / 5
        ixy += i_sph + m_sph * h * (3 * r + 2 * h) / 8
        iz += i_sph
        return np.array([ixy, ixy, iz])
    if gtype == GEOM_BOX:
        s = size ** 2
        return mass * np.array([s[1] + s[2], s[0] + s[2], s[0] + s[1]]) / 3
    return np.zeros(3)
