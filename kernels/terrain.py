"""Heightfield queries (``@wp.func``) and the local height-map observation kernel.

Heightfield layout (shared with ``warp_sim.terrain.Heightfield``):

* ``heights[iy, ix]`` (row-major, rows = y) is the ground height of grid node
  ``(x0 + ix * spacing, y0 + iy * spacing)``; ``origin = (x0, y0)`` is the lower-left node.
  Per-world terrains are stacked as ``wp.array3d(dtype=float)`` of shape
  ``(num_terrains, ny, nx)`` plus a terrain index; all terrains of a stack share origin and
  spacing. ``nx, ny >= 2``.
* Each cell is split into two triangles along the diagonal from node ``(ix, iy)`` to node
  ``(ix + 1, iy + 1)``; the surface is the piecewise-planar interpolation over those triangles,
  so every point has a well-defined plane (height + normal). With local cell coordinates
  ``fx, fy`` in [0, 1]: ``fx >= fy`` is the triangle (00, 10, 11), otherwise (00, 01, 11).
* Outside the grid the ground continues at the nearest edge height (x and y are clamped to the
  grid), so the surface there is extruded horizontally: the slope along a clamped direction is 0.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})  # forward simulation only: halves compile time


@wp.func
def _hfield_interp(h00: float, h10: float, h01: float, h11: float, fx: float, fy: float,
                   spacing: float, inside_x: float, inside_y: float):
    """Height and unit normal on the triangle of a cell holding local point (fx, fy)."""
    lower = fx >= fy
    # slopes (per cell) of the triangle's plane along x and y
    sx = wp.where(lower, h10 - h00, h11 - h01)
    sy = wp.where(lower, h11 - h10, h01 - h00)
    h = h00 + fx * sx + fy * sy
    gx = sx * inside_x / spacing
    gy = sy * inside_y / spacing
    n = wp.normalize(wp.vec3(-gx, -gy, 1.0))
    return h, n


@wp.func
def _hfield_cell(nx: int, ny: int, origin: wp.vec2, spacing: float, x: float, y: float):
    """Cell index, local coordinates and 'inside the grid' flags of world point (x, y)."""
    gx = (x - origin[0]) / spacing
    gy = (y - origin[1]) / spacing
    max_x = float(nx - 1)
    max_y = float(ny - 1)
    inside_x = wp.where(gx >= 0.0 and gx <= max_x, 1.0, 0.0)
    inside_y = wp.where(gy >= 0.0 and gy <= max_y, 1.0, 0.0)
    gx = wp.clamp(gx, 0.0, max_x)
    gy = wp.clamp(gy, 0.0, max_y)
    ix = wp.clamp(int(wp.floor(gx)), 0, nx - 2)
    iy = wp.clamp(int(wp.floor(gy)), 0, ny - 2)
    fx = wp.clamp(gx - float(ix), 0.0, 1.0)
    fy = wp.clamp(gy - float(iy), 0.0, 1.0)
    return ix, iy, fx, fy, inside_x, inside_y


@wp.func
def hfield_query(heights: wp.array3d(dtype=float), terrain: int, origin: wp.vec2, spacing: float,
                 x: float, y: float):
    """(height, unit normal) of terrain ``terrain`` of a stack at world (x, y)."""
    ix, iy, fx, fy, inside_x, inside_y = _hfield_cell(heights.shape[2], heights.shape[1], origin,
                                                      spacing, x, y)
    h00 = heights[terrain, iy, ix]
    h10 = heights[terrain, iy, ix + 1]
    h01 = heights[terrain, iy + 1, ix]
    h11 = heights[terrain, iy + 1, ix + 1]
    return _hfield_interp(h00, h10, h01, h11, fx, fy, spacing, inside_x, inside_y)


@wp.func
def hfield_query(heights: wp.array2d(dtype=float), origin: wp.vec2, spacing: float,
                 x: float, y: float):
    """(height, unit normal) of a single heightfield at world (x, y)."""
    ix, iy, fx, fy, inside_x, inside_y = _hfield_cell(heights.shape[1], heights.shape[0], origin,
                                                      spacing, x, y)
    h00 = heights[iy, ix]
    h10 = heights[iy, ix + 1]
    h01 = heights[iy + 1, ix]
    h11 = heights[iy + 1, ix + 1]
    return _hfield_interp(h00, h10, h01, h11, fx, fy, spacing, inside_x, inside_y)


@wp.func
def hfield_height(heights: wp.array2d(dtype=float), origin: wp.vec2, spacing: float,
                  x: float, y: float) -> float:
    """Height at world (x, y) (see hfield_query)."""
    h, n = hfield_query(heights, origin, spacing, x, y)
    return h


@wp.func
def hfield_height(heights: wp.array3d(dtype=float), terrain: int, origin: wp.vec2, spacing: float,
                  x: float, y: float) -> float:
    """Height at world (x, y) (see hfield_query)."""
    h, n = hfield_query(heights, terrain, origin, spacing, x, y)
    return h


@wp.func
def hfield_normal(heights: wp.array2d(dtype=float), origin: wp.vec2, spacing: float,
                  x: float, y: float) -> wp.vec3:
    """Unit normal at world (x, y) (see hfield_query)."""
    h, n = hfield_query(heights, origin, spacing, x, y)
    return n


@wp.func
def hfield_normal(heights: wp.array3d(dtype=float), terrain: int, origin: wp.vec2, spacing: float,
                  x: float, y: float) -> wp.vec3:
    """Unit normal at world (x, y) (see hfield_query)."""
    h, n = hfield_query(heights, terrain, origin, spacing, x, y)
    return n


@wp.kernel
def height_map_kernel(root_pos: wp.array(dtype=wp.vec3), root_heading_yaw: wp.array(dtype=float),
                      world_terrain: wp.array(dtype=int), heights: wp.array3d(dtype=float),
                      origin: wp.vec2, spacing: float, side: float,
                      out_height: wp.array3d(dtype=float)):
    """Local height map around each root, heights relative to the root z.

    Launch with ``dim=(num_worlds, gy, gx)``; ``out_height`` is ``(num_worlds, gy, gx)``.
    Sample ``(j, i)`` sits at heading-frame offset ``u = side * (i / (gx - 1) - 0.5)`` (forward,
    along the heading) and ``v = side * (j / (gy - 1) - 0.5)`` (left), i.e. a ``linspace`` over the
    square of side ``side`` centred at the root xy (a single sample sits at the centre), rotated
    by the root yaw about world z. ``world_terrain`` holds each world's terrain index into
    ``heights``; pass a length-1 array to share terrain ``world_terrain[0]`` by all worlds.
    """
    w, j, i = wp.tid()
    gy = out_height.shape[1]
    gx = out_height.shape[2]
    u = wp.where(gx > 1, side * (float(i) / float(wp.max(gx - 1, 1)) - 0.5), 0.0)
    v = wp.where(gy > 1, side * (float(j) / float(wp.max(gy - 1, 1)) - 0.5), 0.0)
    yaw = root_heading_yaw[w]
    c = wp.cos(yaw)
    s = wp.sin(yaw)
    p = root_pos[w]
    x = p[0] + c * u - s * v
    y = p[1] + s * u + c * v
    t = world_terrain[wp.min(w, world_terrain.shape[0] - 1)]
    out_height[w, j, i] = hfield_height(heights, t, origin, spacing, x, y) - p[2]
