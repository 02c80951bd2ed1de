"""Headless MP4 / GIF of a rollout and its reference motion, rendered in software (no display,
no GPU, no OpenGL).

The renderer is deliberately simple and fast: every geom is tessellated once into quads in its
body's frame; per frame the quads are posed by the body's world pose, projected by a pinhole
camera, back-face culled, flat Lambert shaded and drawn far-to-near (painter's algorithm) with
Pillow's polygon fill. The ground is a ray-cast checkerboard (per pixel, numpy) with soft blob
shadows; a heightfield terrain is drawn as shaded quads around the humanoid. The camera tracks
the root body in xy from a fixed 3/4 front-side direction. The simulated humanoid is drawn opaque
in one colour; the reference ("ghost") is composited on top in translucent blue, so tracking
error shows as a visible offset.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from ..model import GEOM_BOX, GEOM_CAPSULE, GEOM_PLANE, GEOM_SPHERE, Model
from ..io_atomic import atomic_output, check_output_path
from warp_sim.data.rotations import quat_normalize, quat_rotate
from ..terrain import Heightfield
from .rollout import Rollout, check_rollout_matches_model

VIDEO_SUFFIXES = (".mp4", ".gif")

SIM_RGB = np.array([0.92, 0.55, 0.28])
GHOST_RGB = np.array([0.30, 0.62, 1.00])
GHOST_ALPHA = 0.45
OBJECT_RGB = np.array([0.80, 0.75, 0.30])
SKY_TOP_RGB = np.array([0.55, 0.70, 0.90])
SKY_HORIZON_RGB = np.array([0.86, 0.90, 0.95])
GROUND_RGB = (np.array([0.78, 0.78, 0.76]), np.array([0.62, 0.63, 0.62]))  # checker colours
TERRAIN_RGB = np.array([0.60, 0.57, 0.52])
LIGHT_DIR = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])
AMBIENT, DIFFUSE = 0.38, 0.62


@dataclasses.dataclass
class Camera:
    """Tracking camera: looks at the root body's xy at ``target_height`` from a fixed direction.

    ``azimuth_deg`` is measured about +z from +x (the direction the humanoid faces at rest), so
    -55 looks at it from its front-right; ``elevation_deg`` lifts the camera above the target.
    """

    distance: float = 3.6  # m from the target
    azimuth_deg: float = -55.0
    elevation_deg: float = 14.0
    fov_deg: float = 45.0  # vertical field of view
    target_height: float = 0.85  # m, z of the look-at point
    track_body: int = 0  # body whose xy the camera follows (the root)
    near: float = 0.05  # m, quads closer than this are dropped

    def basis(self):
        """Unit (offset from target to camera, right, up, forward) vectors in world frame."""
        az, el = np.radians(self.azimuth_deg), np.radians(self.elevation_deg)
        offset = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        forward = -offset
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        return offset, right, up, forward


# ------------------------------------------------------------------------------------------------
# tessellation (once per model)


def _ring_profile(radius: float, half_length: float, n_cap: int):
    """(radius, z) rings of a capsule from bottom pole to top pole; a sphere is half_length 0."""
    rings = []
    for i in range(n_cap + 1):  # bottom hemisphere, pole to equator
        phi = -0.5 * np.pi + 0.5 * np.pi * i / n_cap
        rings.append((radius * np.cos(phi), -half_length + radius * np.sin(phi)))
    for i in range(0 if half_length > 0 else 1, n_cap + 1):  # top hemisphere, equator to pole
        phi = 0.5 * np.pi * i / n_cap
        rings.append((radius * np.cos(phi), half_length + radius * np.sin(phi)))
    return rings


def _revolve(rings, n_around: int):
    """Vertices (n_rings * n_around, 3) and quads (k, 4) of a surface of revolution about z."""
    ang = 2.0 * np.pi * np.arange(n_around) / n_around
    verts = np.array([[r * np.cos(a), r * np.sin(a), z] for r, z in rings for a in ang])
    quads = []
    for i in range(len(rings) - 1):
        for j in range(n_around):
            j1 = (j + 1) % n_around
            quads.append([i * n_around + j, i * n_around + j1,
                          (i + 1) * n_around + j1, (i + 1) * n_around + j])
    return verts, np.array(quads, dtype=np.int64)


_BOX_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
_BOX_QUADS = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4],
                       [1, 5, 7, 3]], dtype=np.int64)


def geom_quads(gtype: int, size, n_around: int = 12, n_cap: int = 3):
    """Local-frame vertices and outward-facing quads of one geom, or None if not drawable."""
    size = np.asarray(size, dtype=np.float64)
    if gtype == GEOM_SPHERE:
        verts, quads = _revolve(_ring_profile(size[0], 0.0, n_cap), n_around)
    elif gtype == GEOM_CAPSULE:
        verts, quads = _revolve(_ring_profile(size[0], size[1], n_cap), n_around)
    elif gtype == GEOM_BOX:
        verts, quads = _BOX_CORNERS * size[:3], _BOX_QUADS.copy()
    else:
        return None
    # Make every quad wind counter-clockwise seen from outside (normal away from the centre).
    p = verts[quads]
    normal = np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 1])
    inward = np.einsum("ij,ij->i", normal, p.mean(axis=1)) < 0
    quads[inward] = quads[inward][:, ::-1]
    return verts, quads


@dataclasses.dataclass
class _Mesh:
    """Quads of all geoms of a set of bodies, vertices in their body's frame."""

    verts_local: np.ndarray  # (nv, 3)
    vert_body: np.ndarray  # (nv,) which pose moves the vertex
    quads: np.ndarray  # (nq, 4)
    quad_rgb: np.ndarray  # (nq, 3) base colour

    @staticmethod
    def build(parts, rgb_default=None):
        """parts: iterable of (body, gtype, size, pos, quat_xyzw, rgb)."""
        verts, vbody, quads, rgbs = [], [], [], []
        offset = 0
        for body, gtype, size, pos, quat, rgb in parts:
            tess = geom_quads(int(gtype), size)
            if tess is None:
                continue
            v, q = tess
            q_unit = quat_normalize(np.asarray(quat, dtype=np.float64))
            v = quat_rotate(np.broadcast_to(q_unit, v.shape[:-1] + (4,)), v) + np.asarray(pos)
            verts.append(v)
            vbody.append(np.full(len(v), body))
            quads.append(q + offset)
            rgbs.append(np.broadcast_to(rgb if rgb_default is None else rgb_default, (len(q), 3)))
            offset += len(v)
        if not verts:
            return _Mesh(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 4), np.int64),
                         np.zeros((0, 3)))
        return _Mesh(np.concatenate(verts), np.concatenate(vbody).astype(np.int64),
                     np.concatenate(quads), np.concatenate(rgbs).astype(np.float64))

    def posed(self, body_pos, body_quat):
        """World-frame vertices for bodies at (nb, 3) / (nb, 4) xyzw."""
        q = quat_normalize(np.asarray(body_quat, dtype=np.float64))[self.vert_body]
        return quat_rotate(q, self.verts_local) + np.asarray(body_pos, dtype=np.float64)[self.vert_body]


# ------------------------------------------------------------------------------------------------
# renderer


class Renderer:
    """Renders frames of one model's rollouts; tessellation and per-pixel ground rays are cached."""

    def __init__(self, model: Model, width: int = 480, height: int = 360,
                 camera: Camera | None = None, use_geom_colors: bool = False):
        if int(width) < 16 or int(height) < 16:
            raise ValueError(f"video size {width}x{height} is too small (at least 16x16)")
        self.model = model
        self.width, self.height = int(width), int(height)
        self.camera = camera or Camera()
        body_geoms = [g for g in range(model.ngeom) if model.geom_body[g] >= 0]
        parts = [(int(model.geom_body[g]), model.geom_type[g], model.geom_size[g],
                  model.geom_pos[g], model.geom_quat[g], model.geom_rgba[g, :3])
                 for g in body_geoms]
        self.body_mesh = _Mesh.build(parts, None if use_geom_colors else SIM_RGB)
        self.ghost_mesh = _Mesh.build(parts, GHOST_RGB)
        static = [g for g in range(model.ngeom) if model.geom_body[g] < 0
                  and model.geom_type[g] in (GEOM_SPHERE, GEOM_CAPSULE, GEOM_BOX)]
        # Static geoms are posed by one identity "body" 0 with their world-frame pose.
        self.static_mesh = _Mesh.build([(0, model.geom_type[g], model.geom_size[g],
                                         model.geom_pos[g], model.geom_quat[g],
                                         model.geom_rgba[g, :3]) for g in static])
        planes = [g for g in range(model.ngeom) if model.geom_body[g] < 0
                  and model.geom_type[g] == GEOM_PLANE]
        self.ground_z = float(model.geom_pos[planes[0], 2]) if planes else 0.0
        self._object_meshes: dict = {}
        self._terrain_cache: dict = {}
        self._setup_camera()

    # camera and ground rays are fixed up to a translation of the camera in xy
    def _setup_camera(self):
        cam = self.camera
        offset, self.right, self.up, self.forward = cam.basis()
        self.cam_offset = offset * cam.distance
        self.focal_px = 0.5 * self.height / np.tan(0.5 * np.radians(cam.fov_deg))
        jj, ii = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        dx = (jj - 0.5 * self.width) / self.focal_px
        dy = (ii - 0.5 * self.height) / self.focal_px
        rays = (self.forward[None, None] + dx[..., None] * self.right[None, None]
                - dy[..., None] * self.up[None, None])
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        cam_z = cam.target_height + self.cam_offset[2]
        hits = rays[..., 2] < -1e-6
        t = np.where(hits, (self.ground_z - cam_z) / np.where(hits, rays[..., 2], -1.0), np.inf)
        self._ground_hit = hits & (t > 0)
        self._ground_xy_offset = np.where(self._ground_hit[..., None], t[..., None] * rays[..., :2],
                                          0.0)
        dist = np.where(self._ground_hit, t, 1e9)
        # Fade the checker with distance (no aliasing at the horizon) and fog towards the sky;
        # both depend only on the pixel, so the two tile colours are baked per pixel once.
        contrast = np.clip(1.6 - dist / 9.0, 0.0, 1.0)[..., None]
        fog = (1.0 - np.exp(-np.maximum(dist - 4.0, 0.0) / 14.0))[..., None]
        sky_w = np.clip(rays[..., 2], 0.0, 1.0)[..., None] ** 0.6
        sky = (1.0 - sky_w) * SKY_HORIZON_RGB + sky_w * SKY_TOP_RGB
        light, dark = GROUND_RGB
        mid = 0.5 * (light + dark)
        baked = []
        for tile_rgb in (mid + contrast * (light - mid), mid + contrast * (dark - mid)):
            rgb = (1.0 - fog) * tile_rgb + fog * SKY_HORIZON_RGB
            rgb = np.where(self._ground_hit[..., None], rgb, sky)
            baked.append(np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8))
        self._ground_light_u8, self._ground_dark_u8 = baked
        self._ground_xy_offset = self._ground_xy_offset.astype(np.float32)

    def _camera_position(self, target_xy) -> np.ndarray:
        target = np.array([target_xy[0], target_xy[1], self.camera.target_height])
        return target + self.cam_offset

    def _project(self, pts_world, cam_pos):
        rel = pts_world - cam_pos
        xc, yc, zc = rel @ self.right, rel @ self.up, rel @ self.forward
        safe = np.where(zc > 1e-6, zc, 1e-6)
        px = 0.5 * self.width + self.focal_px * xc / safe
        py = 0.5 * self.height - self.focal_px * yc / safe
        return np.stack([px, py], axis=-1), zc

    def _ground_image(self, cam_pos, tile: float = 0.5) -> np.ndarray:
        """(H, W, 3) uint8 checkerboard ground and sky for a camera at ``cam_pos``."""
        inv = np.float32(1.0 / tile)
        gx = np.floor((self._ground_xy_offset[..., 0] + np.float32(cam_pos[0])) * inv)
        gy = np.floor((self._ground_xy_offset[..., 1] + np.float32(cam_pos[1])) * inv)
        dark = ((gx + gy).astype(np.int32) & 1).astype(bool)
        return np.where(dark[..., None], self._ground_dark_u8, self._ground_light_u8)

    def _shaded_quads(self, verts_world, quads, quad_rgb, cam_pos):
        """Screen polygons, colours (0..255) and depths of the visible quads, far first."""
        if len(quads) == 0:
            return np.zeros((0, 4, 2)), np.zeros((0, 3), np.uint8)
        p = verts_world[quads]  # (nq, 4, 3)
        normal = np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 1])
        centre = p.mean(axis=1)
        facing = np.einsum("ij,ij->i", normal, cam_pos - centre) > 0
        screen, depth = self._project(verts_world, cam_pos)
        in_front = (depth[quads] > self.camera.near).all(axis=1)
        keep = facing & in_front
        if not keep.any():
            return np.zeros((0, 4, 2)), np.zeros((0, 3), np.uint8)
        normal, centre = normal[keep], centre[keep]
        n_unit = normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        shade = AMBIENT + DIFFUSE * np.clip(n_unit @ LIGHT_DIR, 0.0, 1.0)
        rgb = np.clip(quad_rgb[keep] * shade[:, None] * 255.0, 0, 255).astype(np.uint8)
        dist = np.linalg.norm(centre - cam_pos, axis=1)
        order = np.argsort(-dist, kind="stable")
        return screen[quads[keep][order]], rgb[order]

    def _terrain_quads(self, terrain: Heightfield, target_xy, radius: float = 6.0,
                       max_cells: int = 1600):
        """World-frame quads of the terrain cells within ``radius`` of the target, subsampled."""
        ny, nx = terrain.heights.shape
        s = terrain.spacing
        (x0, y0) = terrain.origin_xy
        ix0 = int(np.clip(np.floor((target_xy[0] - radius - x0) / s), 0, nx - 1))
        ix1 = int(np.clip(np.ceil((target_xy[0] + radius - x0) / s), 0, nx - 1))
        iy0 = int(np.clip(np.floor((target_xy[1] - radius - y0) / s), 0, ny - 1))
        iy1 = int(np.clip(np.ceil((target_xy[1] + radius - y0) / s), 0, ny - 1))
        if ix1 <= ix0 or iy1 <= iy0:
            return np.zeros((0, 3)), np.zeros((0, 4), np.int64)
        cells = (ix1 - ix0) * (iy1 - iy0)
        stride = max(1, int(np.ceil(np.sqrt(cells / max_cells))))
        xs = np.arange(ix0, ix1 + 1, stride)
        ys = np.arange(iy0, iy1 + 1, stride)
        gx, gy = np.meshgrid(xs, ys)
        verts = np.stack([x0 + s * gx, y0 + s * gy, terrain.heights[gy, gx]], axis=-1).reshape(-1, 3)
        idx = np.arange(len(xs) * len(ys)).reshape(len(ys), len(xs))
        quads = np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]], axis=-1)
        return verts.astype(np.float64), quads.reshape(-1, 4)

    def _object_mesh(self, rollout: Rollout) -> _Mesh:
        key = id(rollout.object_geoms)
        if key not in self._object_meshes:
            self._object_meshes = {key: _Mesh.build(
                [(j, gtype, size, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), OBJECT_RGB)
                 for j, (gtype, size) in enumerate(rollout.object_geoms)])}
        return self._object_meshes[key]

    def render(self, rollout: Rollout, frame: int, world: int = 0, ghost: bool = True,
               ghost_offset=(0.0, 0.0, 0.0), overlay_text: bool = True) -> np.ndarray:
        """One frame as an (H, W, 3) uint8 image."""
        from PIL import Image, ImageDraw

        T, W = rollout.num_frames, rollout.num_worlds
        if not 0 <= frame < T:
            raise ValueError(f"frame {frame} is out of range: the rollout has {T} frames")
        if not 0 <= world < W:
            raise ValueError(f"world {world} is out of range: the rollout has {W} worlds")
        check_rollout_matches_model(rollout, self.model)
        body_pos = rollout.body_pos[frame, world].astype(np.float64)
        body_quat = rollout.body_quat[frame, world]
        track = min(self.camera.track_body, rollout.nbody - 1)
        cam_pos = self._camera_position(body_pos[track, :2])

        sim_verts = self.body_mesh.posed(body_pos, body_quat)
        draw_ghost = ghost and rollout.has_reference and len(self.ghost_mesh.quads)
        if draw_ghost:
            ghost_verts = self.ghost_mesh.posed(
                rollout.ref_body_pos[frame, world].astype(np.float64) + np.asarray(ghost_offset),
                rollout.ref_body_quat[frame, world])

        # Opaque scene: humanoid, objects, static geoms and terrain sorted together.
        meshes = [(sim_verts, self.body_mesh.quads, self.body_mesh.quad_rgb)]
        if len(self.static_mesh.quads):
            meshes.append((self.static_mesh.posed(np.zeros((1, 3)), np.array([[0, 0, 0, 1.0]])),
                           self.static_mesh.quads, self.static_mesh.quad_rgb))
        if rollout.nobj:
            om = self._object_mesh(rollout)
            meshes.append((om.posed(rollout.object_pos[frame, world],
                                    rollout.object_quat[frame, world]), om.quads, om.quad_rgb))
        if rollout.terrain is not None:
            tv, tq = self._terrain_quads(rollout.terrain, cam_pos[:2] - self.cam_offset[:2])
            # Same 0.5 m checker as the flat ground, so slopes and steps read at a glance.
            centre = tv[tq].mean(axis=1) if len(tq) else np.zeros((0, 3))
            dark = (np.floor(centre[:, 0] / 0.5) + np.floor(centre[:, 1] / 0.5)).astype(int) & 1
            meshes.append((tv, tq, TERRAIN_RGB * np.where(dark[:, None] == 1, 0.8, 1.0)))
        offsets, verts_all, quads_all, rgb_all = 0, [], [], []
        for v, q, c in meshes:
            verts_all.append(v)
            quads_all.append(q + offsets)
            rgb_all.append(c)
            offsets += len(v)
        verts_all = np.concatenate(verts_all)
        polys, colors = self._shaded_quads(verts_all, np.concatenate(quads_all),
                                           np.concatenate(rgb_all), cam_pos)

        image = self._ground_image(cam_pos)
        if rollout.terrain is None:  # blob shadows: the humanoid squashed onto the ground
            image = self._apply_shadow(image, sim_verts, cam_pos)
        canvas = Image.fromarray(image, "RGB")
        draw = ImageDraw.Draw(canvas)
        for poly, color in zip(polys.reshape(len(polys), 8).tolist(), map(tuple, colors.tolist())):
            draw.polygon(poly, fill=color)

        out = np.asarray(canvas).copy()
        if draw_ghost:
            out = self._composite_ghost(out, ghost_verts, cam_pos)
        if overlay_text:
            out = self._overlay(out, frame, rollout.fps, world, draw_ghost)
        return out

    def _apply_shadow(self, image, verts_world, cam_pos):
        from PIL import Image, ImageDraw
        flat = verts_world.copy()
        flat[:, 2] = self.ground_z + 1e-3
        p = flat[self.body_mesh.quads]
        normal = np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 1])
        up = normal[:, 2] > 1e-9  # the squashed quads that still face up cover the footprint
        screen, depth = self._project(flat, cam_pos)
        ok = up & (depth[self.body_mesh.quads] > self.camera.near).all(axis=1)
        if not ok.any():
            return image
        mask = Image.new("L", (self.width, self.height), 0)
        draw = ImageDraw.Draw(mask)
        for poly in screen[self.body_mesh.quads[ok]].reshape(-1, 8).tolist():
            draw.polygon(poly, fill=255)
        box = mask.getbbox()
        if box is None:
            return image
        x0, y0, x1, y1 = box
        # Fade the shadow with the body's height above the ground.
        height = np.clip(verts_world[:, 2].min() - self.ground_z, 0.0, 2.0)
        strength = 0.35 * (1.0 - 0.4 * height)
        m = np.asarray(mask, dtype=np.float32)[y0:y1, x0:x1, None] * np.float32(strength / 255.0)
        region = image[y0:y1, x0:x1].astype(np.float32)
        image[y0:y1, x0:x1] = (region * (1.0 - m) + 0.5).astype(np.uint8)
        return image

    def _composite_ghost(self, out, ghost_verts, cam_pos):
        from PIL import Image, ImageDraw
        polys, colors = self._shaded_quads(ghost_verts, self.ghost_mesh.quads,
                                           self.ghost_mesh.quad_rgb, cam_pos)
        if len(polys) == 0:
            return out
        layer = Image.new("RGB", (self.width, self.height), 0)
        mask = Image.new("L", (self.width, self.height), 0)
        draw, draw_mask = ImageDraw.Draw(layer), ImageDraw.Draw(mask)
        for poly, color in zip(polys.reshape(len(polys), 8).tolist(), map(tuple, colors.tolist())):
            draw.polygon(poly, fill=color)
            draw_mask.polygon(poly, fill=255)
        # Blend only inside the ghost's bounding box (most of the frame is untouched).
        box = mask.getbbox()
        if box is None:
            return out
        x0, y0, x1, y1 = box
        a = np.asarray(mask, dtype=np.float32)[y0:y1, x0:x1, None] * (GHOST_ALPHA / 255.0)
        g = np.asarray(layer, dtype=np.float32)[y0:y1, x0:x1]
        region = out[y0:y1, x0:x1].astype(np.float32)
        out[y0:y1, x0:x1] = np.clip(region * (1.0 - a) + g * a + 0.5, 0, 255).astype(np.uint8)
        return out

    def _overlay(self, out, frame, fps, world, has_ghost):
        from PIL import Image, ImageDraw
        canvas = Image.fromarray(out)
        draw = ImageDraw.Draw(canvas)
        draw.text((6, 4), f"t = {frame / fps:6.2f} s   frame {frame}   world {world}",
                  fill=(20, 20, 20))
        y = self.height - 14
        draw.rectangle([6, y, 14, y + 8], fill=tuple(int(c * 255) for c in SIM_RGB))
        draw.text((18, y - 2), "simulated", fill=(20, 20, 20))
        if has_ghost:
            draw.rectangle([84, y, 92, y + 8], fill=tuple(int(c * 255) for c in GHOST_RGB))
            draw.text((96, y - 2), "reference", fill=(20, 20, 20))
        return np.asarray(canvas).copy()


# ------------------------------------------------------------------------------------------------
# public API


def render_frame(model: Model, rollout: Rollout, frame: int = 0, world: int = 0,
                 width: int = 480, height: int = 360, ghost: bool = True,
                 camera: Camera | None = None, ghost_offset=(0.0, 0.0, 0.0),
                 overlay_text: bool = True) -> np.ndarray:
    """Render frame ``frame`` of world ``world`` as an (height, width, 3) uint8 RGB image."""
    rollout.validate()
    renderer = Renderer(model, width, height, camera)
    return renderer.render(rollout, frame, world, ghost, ghost_offset, overlay_text)


def write_video(path: str | os.PathLike, model: Model, rollout: Rollout, world: int = 0,
                width: int = 480, height: int = 360, ghost: bool = True, *,
                camera: Camera | None = None, fps: float | None = None,
                ghost_offset=(0.0, 0.0, 0.0), frame_step: int = 1) -> int:
    """Render world ``world`` of ``rollout`` to ``path`` (.mp4: H.264 yuv420p; .gif: Pillow).

    Returns the number of frames written. ``fps`` defaults to ``rollout.fps / frame_step``;
    ``frame_step`` > 1 keeps every n-th frame (smaller GIFs).
    """
    import imageio.v2 as imageio

    path = check_output_path(path, VIDEO_SUFFIXES, "video")
    suffix = os.path.splitext(path)[1].lower()
    if suffix == ".mp4" and (int(width) % 2 or int(height) % 2):
        raise ValueError(f"{path}: MP4 (yuv420p) needs even frame sizes, got {width}x{height}")
    rollout.validate()
    check_rollout_matches_model(rollout, model)
    if not 0 <= world < rollout.num_worlds:
        raise ValueError(f"world {world} is out of range: the rollout has "
                         f"{rollout.num_worlds} worlds")
    if int(frame_step) < 1:
        raise ValueError(f"frame_step must be >= 1, got {frame_step}")
    frames = range(0, rollout.num_frames, int(frame_step))
    out_fps = float(fps) if fps is not None else rollout.fps / int(frame_step)
    if not (np.isfinite(out_fps) and out_fps > 0):
        raise ValueError(f"fps must be positive, got {out_fps}")
    renderer = Renderer(model, width, height, camera)

    def images():
        for f in frames:
            yield renderer.render(rollout, f, world, ghost, ghost_offset)

    with atomic_output(path, VIDEO_SUFFIXES, "video") as tmp_path:
        if suffix == ".mp4":
            writer = imageio.get_writer(tmp_path, format="FFMPEG", mode="I", fps=out_fps,
                                        codec="libx264", pixelformat="yuv420p",
                                        macro_block_size=2, ffmpeg_log_level="error",
                                        quality=None, output_params=["-crf", "20"])
            try:
                try:
                    for img in images():
                        writer.append_data(img)
                finally:
                    writer.close()
            except (OSError, RuntimeError, BrokenPipeError) as e:  # ffmpeg died (full disk, ...)
                raise OSError(f"{path}: writing the MP4 failed ({type(e).__name__}: {e}); "
                              "the previous file, if any, is unchanged") from e
            _check_written(path, tmp_path, b"ftyp", 4)
        else:
            # GIF frame delays are in ms; loop=0 repeats forever.
            imageio.mimwrite(tmp_path, list(images()), format="GIF", duration=1000.0 / out_fps,
                             loop=0)
            _check_written(path, tmp_path, b"GIF8", 0)
    return len(frames)


def _check_written(path: str, tmp_path: str, magic: bytes, offset: int) -> None:
    """The writer may return without an error although its output is empty or cut (ffmpeg on a
    full disk): check the file's header before it replaces ``path``."""
    with open(tmp_path, "rb") as fh:
        head = fh.read(offset + len(magic))
    if head[offset:] != magic:
        raise OSError(f"{path}: the video writer produced no valid file ({os.path.getsize(tmp_path)} "
                      "bytes); the previous file, if any, is unchanged")
