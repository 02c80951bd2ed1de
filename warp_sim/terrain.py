"""Heightfield terrains: host-side container, procedural generators and curriculum tiling.

A :class:`Heightfield` holds ``heights[iy, ix]`` (float32, rows = y) of the grid nodes
``(x0 + ix * spacing, y0 + iy * spacing)`` with ``origin_xy = (x0, y0)`` the lower-left node.
The surface is piecewise planar over two triangles per cell (diagonal from node (ix, iy) to
(ix + 1, iy + 1)) and is clamped to the nearest edge height outside the grid; this matches
``kernels.terrain.hfield_query`` exactly (``height_at`` is its numpy reference).

Generators return a single square tile of side ``size`` centred on (0, 0), with the spawn point
at the centre and the ground flat (height 0) within ``flat_radius`` of it. Vertical features
(stair risers, obstacle walls) become one-cell-wide steep ramps, so use a fine grid (0.05 m or
less) for them. :func:`terrain_grid` tiles them into one field for a legged-gym style
curriculum: rows = difficulty, columns = terrain type.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np


@dataclasses.dataclass
class Heightfield:
    """The project's one heightfield type (simulation, curriculum tiling, rollouts, USD/video
    export): ``heights[iy, ix]`` is the ground height (m) at world
    ``(origin_xy[0] + ix * spacing, origin_xy[1] + iy * spacing)``."""

    heights: np.ndarray  # (ny, nx) float32, m
    origin_xy: np.ndarray  # (2,) world xy of node (0, 0)
    spacing: float  # m between nodes, both directions
    friction: float = 1.0  # sliding friction coefficient (contacts use the max with the geom's)

    def __post_init__(self):
        self.heights = np.ascontiguousarray(self.heights, dtype=np.float32)
        self.origin_xy = np.asarray(self.origin_xy, dtype=np.float64).reshape(2)
        self.spacing = float(self.spacing)
        self.friction = float(self.friction)
        if not (np.isfinite(self.friction) and self.friction >= 0.0):
            raise ValueError(f"Heightfield.friction must be finite and >= 0, got {self.friction}")
        if self.heights.ndim != 2 or min(self.heights.shape) < 2:
            raise ValueError(f"Heightfield.heights must be (ny, nx) with nx, ny >= 2, "
                             f"got shape {self.heights.shape}")
        if not self.spacing > 0.0:
            raise ValueError(f"Heightfield.spacing must be > 0, got {self.spacing}")
        if not np.all(np.isfinite(self.heights)):
            raise ValueError("Heightfield.heights contains non-finite values")
        if not np.all(np.isfinite(self.origin_xy)):
            raise ValueError(f"Heightfield.origin_xy has non-finite values: {self.origin_xy}")

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the grid nodes."""
        ny, nx = self.heights.shape
        x0, y0 = self.origin_xy
        return x0, x0 + (nx - 1) * self.spacing, y0, y0 + (ny - 1) * self.spacing

    def vertices_world(self) -> np.ndarray:
        """(ny * nx, 3) float64 grid points in world frame, row-major over (iy, ix)."""
        ny, nx = self.heights.shape
        xs = self.origin_xy[0] + self.spacing * np.arange(nx)
        ys = self.origin_xy[1] + self.spacing * np.arange(ny)
        gx, gy = np.meshgrid(xs, ys)  # (ny, nx)
        return np.stack([gx.ravel(), gy.ravel(), self.heights.astype(np.float64).ravel()], axis=1)

    def triangles(self) -> np.ndarray:
        """(2 * (ny-1) * (nx-1), 3) int64 vertex indices, counter-clockwise seen from +z; the
        diagonal runs from node (ix, iy) to (ix + 1, iy + 1), as in the kernels."""
        ny, nx = self.heights.shape
        idx = np.arange(ny * nx).reshape(ny, nx)
        v00, v10 = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()  # v10 = +x neighbour
        v01, v11 = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()  # v01 = +y neighbour
        lower = np.stack([v00, v10, v11], axis=1)
        upper = np.stack([v00, v11, v01], axis=1)
        return np.concatenate([lower, upper], axis=0)

    def to_warp(self, device=None):
        """Device arrays for the kernels: (heights (1, ny, nx) wp.array3d, origin wp.vec2,
        spacing float). Terrain index 0."""
        return stack_to_warp([self], device)

    def _query(self, x, y):
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        ny, nx = self.heights.shape
        gx = (x - self.origin_xy[0]) / self.spacing
        gy = (y - self.origin_xy[1]) / self.spacing
        inside_x = (gx >= 0) & (gx <= nx - 1)
        inside_y = (gy >= 0) & (gy <= ny - 1)
        gx = np.clip(gx, 0, nx - 1)
        gy = np.clip(gy, 0, ny - 1)
        ix = np.clip(np.floor(gx).astype(np.int64), 0, nx - 2)
        iy = np.clip(np.floor(gy).astype(np.int64), 0, ny - 2)
        fx = np.clip(gx - ix, 0, 1)
        fy = np.clip(gy - iy, 0, 1)
        h = self.heights.astype(np.float64)
        h00, h10 = h[iy, ix], h[iy, ix + 1]
        h01, h11 = h[iy + 1, ix], h[iy + 1, ix + 1]
        lower = fx >= fy
        sx = np.where(lower, h10 - h00, h11 - h01)
        sy = np.where(lower, h11 - h10, h01 - h00)
        height = h00 + fx * sx + fy * sy
        gradx = np.where(inside_x, sx, 0.0) / self.spacing
        grady = np.where(inside_y, sy, 0.0) / self.spacing
        return height, gradx, grady

    def height_at(self, x, y) -> np.ndarray:
        """Ground height at world (x, y) (scalars or arrays), numpy reference of the kernels."""
        return self._query(x, y)[0]

    def normal_at(self, x, y) -> np.ndarray:
        """Unit ground normal (..., 3) at world (x, y)."""
        _, gx, gy = self._query(x, y)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


def stack_to_warp(fields: Sequence[Heightfield], device=None):
    """Upload terrains sharing shape, origin and spacing as one (num_terrains, ny, nx) stack.

    Returns (heights wp.array3d(dtype=float), origin wp.vec2, spacing float) for
    ``kernels.terrain`` / ``kernels.collision`` (index a terrain with a per-world int).
    """
    import warp as wp

    if not fields:
        raise ValueError("stack_to_warp: no heightfields given")
    f0 = fields[0]
    for i, f in enumerate(fields[1:], start=1):
        if (f.heights.shape != f0.heights.shape or not np.allclose(f.origin_xy, f0.origin_xy)
                or f.spacing != f0.spacing):
            raise ValueError(f"stack_to_warp: heightfield {i} has shape {f.heights.shape}, origin "
                             f"{f.origin_xy}, spacing {f.spacing}; expected those of heightfield 0 "
                             f"({f0.heights.shape}, {f0.origin_xy}, {f0.spacing})")
    stack = np.stack([f.heights for f in fields]).astype(np.float32)
    heights = wp.array(stack, dtype=wp.float32, device=device)
    return heights, wp.vec2(float(f0.origin_xy[0]), float(f0.origin_xy[1])), float(f0.spacing)


def height_map_points(root_xy, yaw, num_x: int, num_y: int, side: float):
    """World xy (N, num_y, num_x, 2) of the samples of ``kernels.terrain.height_map_kernel``:
    a ``linspace(-side/2, side/2)`` grid, x forward along the heading, rotated by ``yaw``."""
    root_xy = np.atleast_2d(np.asarray(root_xy, dtype=np.float64))
    yaw = np.atleast_1d(np.asarray(yaw, dtype=np.float64))
    u = np.linspace(-side / 2, side / 2, num_x) if num_x > 1 else np.zeros(1)
    v = np.linspace(-side / 2, side / 2, num_y) if num_y > 1 else np.zeros(1)
    uu, vv = np.meshgrid(u, v)
    c, s = np.cos(yaw)[:, None, None], np.sin(yaw)[:, None, None]
    x = root_xy[:, 0, None, None] + c * uu - s * vv
    y = root_xy[:, 1, None, None] + s * uu + c * vv
    return np.stack([x, y], axis=-1)


def height_map_reference(fields: Sequence[Heightfield], world_terrain, root_pos, yaw, num_x: int,
                         num_y: int, side: float) -> np.ndarray:
    """Numpy reference of ``height_map_kernel``: (N, num_y, num_x) heights minus the root z."""
    root_pos = np.atleast_2d(np.asarray(root_pos, dtype=np.float64))
    world_terrain = np.broadcast_to(np.asarray(world_terrain), (len(root_pos),))
    pts = height_map_points(root_pos[:, :2], yaw, num_x, num_y, side)
    return np.stack([fields[t].height_at(p[..., 0], p[..., 1]) - z
                     for t, p, z in zip(world_terrain, pts, root_pos[:, 2])])


def launch_height_map(heights, origin, spacing: float, root_pos, root_heading_yaw, world_terrain,
                      out_height, side: float):
    """Launch ``height_map_kernel`` over ``out_height`` (N, gy, gx) (all Warp arrays on one
    device; ``world_terrain`` of length N or 1)."""
    import warp as wp

    from kernels.terrain import height_map_kernel

    n, gy, gx = out_height.shape
    if root_pos.shape[0] != n or root_heading_yaw.shape[0] != n:
        raise ValueError(f"launch_height_map: root_pos {root_pos.shape} and root_heading_yaw "
                         f"{root_heading_yaw.shape} must have out_height's {n} worlds")
    if world_terrain.shape[0] not in (1, n):
        raise ValueError(f"launch_height_map: world_terrain has {world_terrain.shape[0]} entries, "
                         f"expected 1 or {n}")
    wp.launch(height_map_kernel, dim=(n, gy, gx), device=out_height.device,
              inputs=[root_pos, root_heading_yaw, world_terrain, heights, origin, spacing, side],
              outputs=[out_height])


# --------------------------------------------------------------------------------------------
# tile height functions: heights at tile-local node coordinates (x, y), spawn at (0, 0)
# --------------------------------------------------------------------------------------------
def _flat_half(flat_radius: float, spacing: float) -> float:
    # nodes within flat_radius + 2 cells stay at 0 so every triangle touching the disc is flat
    return flat_radius + 2.0 * spacing


def _slope_heights(x, y, angle, flat_radius, spacing):
    r = np.maximum(np.abs(x), np.abs(y))  # pyramid: climbs away from the spawn in every direction
    return np.tan(angle) * np.maximum(r - _flat_half(flat_radius, spacing), 0.0)


def _stairs_heights(x, y, step_height, step_depth, up, flat_radius, spacing):
    r = np.maximum(np.abs(x), np.abs(y))
    level = np.where(r >= _flat_half(flat_radius, spacing),
                     np.floor((r - _flat_half(flat_radius, spacing)) / step_depth) + 1.0, 0.0)
    return (1.0 if up else -1.0) * step_height * level


def _smoothstep(t):
    return t * t * (3.0 - 2.0 * t)


def _flat_blend(x, y, flat_radius, spacing):
    # 0 inside the flat disc (plus 2 cells), ramping smoothly to 1 over the next 0.5 m
    r = np.hypot(x, y)
    return _smoothstep(np.clip((r - _flat_half(flat_radius, spacing)) / 0.5, 0.0, 1.0))


def _rough_heights(x, y, amplitude, frequency, rng, size, flat_radius, spacing):
    # value noise: uniform values on a lattice of period 1/frequency, smoothstep-interpolated
    period = 1.0 / frequency
    n = int(np.ceil(size / period)) + 2
    lattice = rng.uniform(-1.0, 1.0, size=(n + 1, n + 1))
    gx = (x + size / 2) / period
    gy = (y + size / 2) / period
    ix = np.clip(np.floor(gx).astype(np.int64), 0, n - 1)
    iy = np.clip(np.floor(gy).astype(np.int64), 0, n - 1)
    tx = _smoothstep(np.clip(gx - ix, 0, 1))
    ty = _smoothstep(np.clip(gy - iy, 0, 1))
    v = ((lattice[iy, ix] * (1 - tx) + lattice[iy, ix + 1] * tx) * (1 - ty)
         + (lattice[iy + 1, ix] * (1 - tx) + lattice[iy + 1, ix + 1] * tx) * ty)
    return amplitude * v * _flat_blend(x, y, flat_radius, spacing)


def _obstacle_heights(x, y, count, box_size, box_height, rng, size, flat_radius, spacing):
    h = np.zeros_like(x)
    keep_out = _flat_half(flat_radius, spacing) + box_size * np.sqrt(0.5)
    placed, tries = 0, 0
    while placed < count and tries < 100 * max(count, 1):
        tries += 1
        c = rng.uniform(-size / 2 + box_size / 2, size / 2 - box_size / 2, size=2)
        if np.hypot(*c) < keep_out:
            continue
        inside = (np.abs(x - c[0]) <= box_size / 2) & (np.abs(y - c[1]) <= box_size / 2)
        h = np.where(inside, np.maximum(h, box_height), h)
        placed += 1
    return h


def _tile_nodes(size: float, spacing: float):
    n = int(round(size / spacing)) + 1
    if n < 2:
        raise ValueError(f"terrain size {size} is smaller than the spacing {spacing}")
    coords = (np.arange(n) - (n - 1) / 2.0) * spacing
    x, y = np.meshgrid(coords, coords)  # (ny, nx), rows = y
    return x, y, np.array([coords[0], coords[0]])


def _check_positive(name, value):
    if not value > 0:
        raise ValueError(f"terrain parameter {name} must be > 0, got {value}")


def flat(size: float = 8.0, spacing: float = 0.05) -> Heightfield:
    x, y, origin = _tile_nodes(size, spacing)
    return Heightfield(np.zeros_like(x), origin, spacing)


def slope(angle: float, size: float = 8.0, spacing: float = 0.05,
          flat_radius: float = 1.0) -> Heightfield:
    """Pyramid slope of ``angle`` rad climbing away from the flat centre (negative: descending)."""
    x, y, origin = _tile_nodes(size, spacing)
    return Heightfield(_slope_heights(x, y, angle, flat_radius, spacing), origin, spacing)


def stairs(step_height: float, step_depth: float, up: bool = True, size: float = 8.0,
           spacing: float = 0.05, flat_radius: float = 1.0) -> Heightfield:
    """Pyramid stairs around the flat centre: square rings of depth ``step_depth`` (m),
    each ``step_height`` (m) higher (``up``) or lower than the previous."""
    _check_positive("step_depth", step_depth)
    x, y, origin = _tile_nodes(size, spacing)
    return Heightfield(_stairs_heights(x, y, step_height, step_depth, up, flat_radius, spacing),
                       origin, spacing)


def rough(amplitude: float, frequency: float, seed: int = 0, size: float = 8.0,
          spacing: float = 0.05, flat_radius: float = 1.0) -> Heightfield:
    """Smooth uneven ground: value noise of peak ``amplitude`` (m), ``frequency`` (1/m)."""
    _check_positive("frequency", frequency)
    x, y, origin = _tile_nodes(size, spacing)
    rng = np.random.default_rng(seed)
    return Heightfield(_rough_heights(x, y, amplitude, frequency, rng, size, flat_radius, spacing),
                       origin, spacing)


def obstacles(count: int, size: float, height: float, seed: int = 0, tile_size: float = 8.0,
              spacing: float = 0.05, flat_radius: float = 1.0) -> Heightfield:
    """``count`` square boxes of side ``size`` and ``height`` (m) at random places outside the
    flat spawn area (fewer if they do not fit)."""
    _check_positive("size", size)
    x, y, origin = _tile_nodes(tile_size, spacing)
    rng = np.random.default_rng(seed)
    return Heightfield(_obstacle_heights(x, y, count, size, height, rng, tile_size, flat_radius,
                                         spacing), origin, spacing)


TERRAIN_TYPES = ("flat", "slope", "stairs_up", "stairs_down", "rough", "obstacles")


def terrain_grid(num_rows: int = 5, num_cols: int = len(TERRAIN_TYPES),
                 types: Sequence[str] = TERRAIN_TYPES, tile_size: float = 8.0,
                 spacing: float = 0.05, num_worlds: int = 1, seed: int = 0,
                 max_slope: float = np.deg2rad(25.0), max_step_height: float = 0.2,
                 step_depth: float = 0.3, max_rough_amplitude: float = 0.1,
                 rough_frequency: float = 1.0, obstacle_count: int = 12,
                 obstacle_size: float = 0.5, max_obstacle_height: float = 0.2,
                 flat_radius: float = 1.0):
    """Tile ``num_rows x num_cols`` terrains into one heightfield.

    Row r has difficulty ``(r + 1) / num_rows`` (scales slope angle, step height, roughness
    amplitude, obstacle height); column c has type ``types[c % len(types)]``. Tile (r, c) covers
    x in [c * tile_size, (c + 1) * tile_size), y in [r * tile_size, (r + 1) * tile_size) with its
    spawn at the tile centre, flat within ``flat_radius``. World w spawns on tile
    (row (w // num_cols) % num_rows, column w % num_cols).

    Returns (Heightfield, spawn_xy (num_worlds, 2) float32, tile_rc (num_worlds, 2) int32).
    """
    for t in types:
        if t not in TERRAIN_TYPES:
            raise ValueError(f"terrain_grid: unknown terrain type {t!r}; known: {TERRAIN_TYPES}")
    if num_rows < 1 or num_cols < 1 or num_worlds < 1:
        raise ValueError(f"terrain_grid: num_rows, num_cols, num_worlds must be >= 1, got "
                         f"{num_rows}, {num_cols}, {num_worlds}")
    cells = int(round(tile_size / spacing))
    if abs(cells * spacing - tile_size) > 1e-6 * tile_size:
        raise ValueError(f"terrain_grid: tile_size {tile_size} must be a multiple of spacing "
                         f"{spacing}")
    nx, ny = num_cols * cells + 1, num_rows * cells + 1
    gx = np.arange(nx) * spacing
    gy = np.arange(ny) * spacing
    x, y = np.meshgrid(gx, gy)
    col = np.minimum((x / tile_size + 1e-9).astype(np.int64), num_cols - 1)
    row = np.minimum((y / tile_size + 1e-9).astype(np.int64), num_rows - 1)
    heights = np.zeros_like(x)
    rng = np.random.default_rng(seed)
    for r in range(num_rows):
        difficulty = (r + 1) / num_rows
        for c in range(num_cols):
            kind = types[c % len(types)]
            # boundary nodes belong to the tile above/right; tiles share nothing else
            mask = (row == r) & (col == c)
            lx = x[mask] - (c + 0.5) * tile_size
            ly = y[mask] - (r + 0.5) * tile_size
            if kind == "flat":
                h = np.zeros_like(lx)
            elif kind == "slope":
                h = _slope_heights(lx, ly, difficulty * max_slope, flat_radius, spacing)
            elif kind in ("stairs_up", "stairs_down"):
                h = _stairs_heights(lx, ly, 0.05 + difficulty * (max_step_height - 0.05),
                                    step_depth, kind == "stairs_up", flat_radius, spacing)
            elif kind == "rough":
                h = _rough_heights(lx, ly, difficulty * max_rough_amplitude, rough_frequency, rng,
                                   tile_size, flat_radius, spacing)
            else:
                h = _obstacle_heights(lx, ly, obstacle_count, obstacle_size,
                                      difficulty * max_obstacle_height, rng, tile_size,
                                      flat_radius, spacing)
            heights[mask] = h
    w = np.arange(num_worlds)
    tile_rc = np.stack([(w // num_cols) % num_rows, w % num_cols], axis=1).astype(np.int32)
    spawn_xy = ((tile_rc[:, ::-1] + 0.5) * tile_size).astype(np.float32)
    return Heightfield(heights, (0.0, 0.0), spacing), spawn_xy, tile_rc
