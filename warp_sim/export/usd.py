"""Write a rollout as an animated USD stage (for usdview, Omniverse, Blender, Houdini).

Stage layout (Z up, metersPerUnit 1, one time code per control frame, ``timeCodesPerSecond`` =
``framesPerSecond`` = ``rollout.fps``)::

    /World                               Xform, default prim
      ground/<plane geom>                Mesh quad per static plane (shared by all worlds)
      world_<k>                          Xform translated by (0, k * side_by_side_spacing, 0)
        humanoid/<body>                  Xform, time-sampled xformOp:translate + xformOp:orient
          <geom>                         Sphere / Capsule / Cube at the geom's pose in the body
        reference/<body>/<geom>          the reference motion ("ghost"), displayOpacity 0.3
        static/<geom>                    other static geoms (geom_body == -1, not planes)
        terrain                          Mesh of rollout.terrain (triangulated by trimesh)
        objects/object_<j>/geom          free objects, time-sampled like the bodies

Bodies are flat children of ``humanoid`` (not nested) because the rollout stores world poses;
a body's translate/orient are its world pose in its world's frame, so world ``k``'s offset comes
only from ``world_<k>``'s translate. Everything that belongs to a world (terrain, static geoms,
objects) moves with its world; infinite ground planes are written once.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from ..model import GEOM_BOX, GEOM_CAPSULE, GEOM_HFIELD, GEOM_PLANE, GEOM_SPHERE, Model
from ..io_atomic import atomic_output, check_output_path
from warp_sim.data.rotations import quat_normalize
from ..terrain import Heightfield
from .rollout import Rollout, check_rollout_matches_model

USD_SUFFIXES = (".usd", ".usda", ".usdc")
GHOST_RGB = (0.25, 0.6, 1.0)
GHOST_OPACITY = 0.3
OBJECT_RGB = (0.85, 0.55, 0.2)
TERRAIN_RGB = (0.55, 0.5, 0.45)
INFINITE_PLANE_HALF_SIZE = 50.0  # m, drawn size of a plane whose MJCF size is 0 (infinite)


def _pxr():
    try:
        from pxr import Gf, Sdf, Tf, Usd, UsdGeom, Vt
    except ImportError as err:  # usd-core is in install_requires; say so if it is missing
        raise ImportError("warp_sim.export.usd needs the usd-core package (pip install usd-core)"
                          ) from err
    return Gf, Sdf, Tf, Usd, UsdGeom, Vt


def usd_format_for(path: str, ascii: bool | None) -> str:
    """'usda' or 'usdc' for ``path``'s extension and the ``ascii`` request; ValueError on conflict."""
    suffix = os.path.splitext(path)[1].lower()
    if suffix == ".usda":
        if ascii is False:
            raise ValueError(f"{path}: ascii=False conflicts with the text extension .usda; "
                             "use .usdc or .usd for a binary stage")
        return "usda"
    if suffix == ".usdc":
        if ascii:
            raise ValueError(f"{path}: ascii=True conflicts with the binary extension .usdc; "
                             "use .usda or .usd for a text stage")
        return "usdc"
    return "usda" if ascii else "usdc"  # .usd: crate unless text is asked for


def write_usd(path: str | os.PathLike, model: Model, rollout: Rollout, *,
              worlds: list[int] | None = None, side_by_side_spacing: float = 2.0,
              ghost: bool = True, ascii: bool | None = None) -> str:
    """Write ``rollout`` of ``model`` as a USD stage at ``path``; returns the path written.

    ``worlds``: which worlds of the rollout to write (default ``[0]``); world ``k`` is placed at
    ``(0, k * side_by_side_spacing, 0)``. ``ghost``: also write the reference motion when the
    rollout has one. Format by extension: ``.usdc`` / ``.usd`` binary crate, ``.usda`` text;
    ``ascii=True`` writes text (with ``.usd`` or ``.usda``).
    """
    path = check_output_path(path, USD_SUFFIXES, "USD stage")
    fmt = usd_format_for(path, ascii)
    rollout.validate()
    check_rollout_matches_model(rollout, model)
    worlds = _check_worlds(worlds, rollout.num_worlds)
    spacing = float(side_by_side_spacing)
    if not np.isfinite(spacing):
        raise ValueError(f"side_by_side_spacing must be finite, got {side_by_side_spacing}")

    stage = _build_stage(model, rollout, worlds, spacing, ghost)
    with atomic_output(path, USD_SUFFIXES, "USD stage") as tmp_path:
        if not stage.GetRootLayer().Export(tmp_path, args={"format": fmt}):
            raise OSError(f"{path}: USD export failed")
    return path


def _check_worlds(worlds, num_worlds: int) -> list[int]:
    if worlds is None:
        return [0]
    out = []
    for k in worlds:
        if isinstance(k, bool) or int(k) != k:
            raise ValueError(f"worlds must be integers, got {k!r}")
        k = int(k)
        if not 0 <= k < num_worlds:
            raise ValueError(f"world {k} is out of range: the rollout has {num_worlds} worlds")
        if k in out:
            raise ValueError(f"world {k} is listed twice in worlds")
        out.append(k)
    if not out:
        raise ValueError("worlds is empty; pass at least one world index")
    return out


def _build_stage(model: Model, rollout: Rollout, worlds: list[int], spacing: float, ghost: bool):
    Gf, Sdf, Tf, Usd, UsdGeom, Vt = _pxr()
    T = rollout.num_frames
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(rollout.fps)
    stage.SetFramesPerSecond(rollout.fps)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(T - 1)
    root = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(root.GetPrim())
    stage.GetRootLayer().customLayerData = {
        "warp_sim:model": model.name, "warp_sim:worlds": Vt.IntArray(worlds),
        "warp_sim:side_by_side_spacing": spacing}

    static = [g for g in range(model.ngeom) if model.geom_body[g] < 0]
    planes = [g for g in static if model.geom_type[g] == GEOM_PLANE]
    others = [g for g in static if model.geom_type[g] != GEOM_PLANE]
    if planes:
        UsdGeom.Scope.Define(stage, "/World/ground")
        names = _unique_names([_geom_label(model, g) for g in planes], Tf)
        for g, name in zip(planes, names):
            _define_plane(stage, f"/World/ground/{name}", model, g)

    body_names = _unique_names(model.body_name, Tf)
    geoms_of_body = [[g for g in range(model.ngeom) if model.geom_body[g] == b]
                     for b in range(model.nbody)]
    geom_names = {}
    for b in range(model.nbody):
        geom_names.update(zip(geoms_of_body[b],
                              _unique_names([_geom_label(model, g) for g in geoms_of_body[b]], Tf)))
    write_ghost = ghost and rollout.has_reference
    times = [Usd.TimeCode(float(t)) for t in range(T)]

    for k in worlds:
        wpath = f"/World/world_{k}"
        wx = UsdGeom.Xform.Define(stage, wpath)
        wx.AddTranslateOp().Set(Gf.Vec3d(0.0, k * spacing, 0.0))
        parts = [("humanoid", rollout.body_pos, rollout.body_quat, None, 1.0)]
        if write_ghost:
            parts.append(("reference", rollout.ref_body_pos, rollout.ref_body_quat, GHOST_RGB,
                          GHOST_OPACITY))
        for part, pos, quat, rgb, opacity in parts:
            UsdGeom.Xform.Define(stage, f"{wpath}/{part}")
            for b in range(model.nbody):
                bpath = f"{wpath}/{part}/{body_names[b]}"
                _define_animated_xform(stage, bpath, pos[:, k, b], quat[:, k, b], times)
                for g in geoms_of_body[b]:
                    color = rgb if rgb is not None else tuple(model.geom_rgba[g, :3])
                    alpha = opacity if rgb is not None else float(model.geom_rgba[g, 3])
                    _define_shape(stage, f"{bpath}/{geom_names[g]}", int(model.geom_type[g]),
                                  model.geom_size[g], model.geom_pos[g], model.geom_quat[g],
                                  color, alpha, label=f"geom {_geom_label(model, g)!r}")
        if others:
            UsdGeom.Scope.Define(stage, f"{wpath}/static")
            names = _unique_names([_geom_label(model, g) for g in others], Tf)
            for g, name in zip(others, names):
                if model.geom_type[g] == GEOM_HFIELD:
                    if rollout.terrain is None:
                        warnings.warn(f"{model.source}: hfield geom {_geom_label(model, g)!r} "
                                      "skipped: the rollout carries no terrain heights")
                    continue  # the rollout's terrain is written below
                _define_shape(stage, f"{wpath}/static/{name}", int(model.geom_type[g]),
                              model.geom_size[g], model.geom_pos[g], model.geom_quat[g],
                              tuple(model.geom_rgba[g, :3]), float(model.geom_rgba[g, 3]),
                              label=f"geom {_geom_label(model, g)!r}")
        if rollout.terrain is not None:
            _define_terrain(stage, f"{wpath}/terrain", rollout.terrain)
        if rollout.nobj:
            UsdGeom.Xform.Define(stage, f"{wpath}/objects")
            for j, (gtype, size) in enumerate(rollout.object_geoms):
                opath = f"{wpath}/objects/object_{j}"
                _define_animated_xform(stage, opath, rollout.object_pos[:, k, j],
                                       rollout.object_quat[:, k, j], times)
                _define_shape(stage, f"{opath}/geom", gtype, size, np.zeros(3),
                              np.array([0.0, 0.0, 0.0, 1.0]), OBJECT_RGB, 1.0,
                              label=f"object {j}")
    return stage


def _geom_label(model: Model, g: int) -> str:
    name = model.geom_name[g] if g < len(model.geom_name) else ""
    return name or f"geom_{g}"


def _unique_names(names, Tf) -> list[str]:
    """Valid, unique USD prim names for ``names`` (order kept)."""
    out, seen = [], set()
    for i, name in enumerate(names):
        base = Tf.MakeValidIdentifier(str(name) or f"item_{i}")
        cand, n = base, 1
        while cand in seen:
            cand, n = f"{base}_{n}", n + 1
        seen.add(cand)
        out.append(cand)
    return out


def _gf_quat(q_xyzw):
    from pxr import Gf
    x, y, z, w = (float(c) for c in q_xyzw)
    return Gf.Quatf(w, Gf.Vec3f(x, y, z))  # Gf takes (real, imaginary)


def _define_animated_xform(stage, prim_path: str, pos: np.ndarray, quat_xyzw: np.ndarray, times):
    """Xform with one translate (double3) and orient (quatf) sample per time code."""
    from pxr import Gf, Sdf, UsdGeom
    xf = UsdGeom.Xform.Define(stage, prim_path)
    translate = xf.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble)
    orient = xf.AddOrientOp(UsdGeom.XformOp.PrecisionFloat)
    quat_xyzw = quat_normalize(quat_xyzw.astype(np.float64))
    pos_list = pos.astype(np.float64).tolist()
    # Only values of existing attributes change inside the block, which batches notifications.
    with Sdf.ChangeBlock():
        for t, p, q in zip(times, pos_list, quat_xyzw.tolist()):
            translate.Set(Gf.Vec3d(*p), t)
            orient.Set(Gf.Quatf(q[3], Gf.Vec3f(q[0], q[1], q[2])), t)
    return xf


def _set_static_pose(xformable, pos, quat_xyzw):
    from pxr import Gf, UsdGeom
    xformable.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*map(float, pos)))
    q = quat_normalize(np.asarray(quat_xyzw, dtype=np.float64))
    xformable.AddOrientOp(UsdGeom.XformOp.PrecisionFloat).Set(_gf_quat(q))


def _set_display(gprim, rgb, opacity: float):
    from pxr import Gf
    gprim.CreateDisplayColorAttr([Gf.Vec3f(*map(float, rgb))])
    if opacity < 1.0:
        gprim.CreateDisplayOpacityAttr([float(opacity)])


def _define_shape(stage, prim_path: str, gtype: int, size, pos, quat_xyzw, rgb, opacity: float,
                  label: str):
    """One geom as a USD gprim, posed by translate + orient (+ scale for boxes)."""
    from pxr import Gf, UsdGeom
    size = np.asarray(size, dtype=np.float64)
    if gtype == GEOM_SPHERE:
        prim = UsdGeom.Sphere.Define(stage, prim_path)
        r = size[0]
        prim.CreateRadiusAttr(r)
        prim.CreateExtentAttr([Gf.Vec3f(-r, -r, -r), Gf.Vec3f(r, r, r)])
    elif gtype == GEOM_CAPSULE:
        prim = UsdGeom.Capsule.Define(stage, prim_path)
        r, half = size[0], size[1]
        prim.CreateRadiusAttr(r)
        prim.CreateHeightAttr(2.0 * half)  # USD height = cylinder part only, like MuJoCo's 2*h
        prim.CreateAxisAttr(UsdGeom.Tokens.z)
        prim.CreateExtentAttr([Gf.Vec3f(-r, -r, -half - r), Gf.Vec3f(r, r, half + r)])
    elif gtype == GEOM_BOX:
        prim = UsdGeom.Cube.Define(stage, prim_path)
        prim.CreateSizeAttr(2.0)  # unit half extent, scaled to the box's half extents below
        prim.CreateExtentAttr([Gf.Vec3f(-1, -1, -1), Gf.Vec3f(1, 1, 1)])
    elif gtype == GEOM_PLANE:
        prim = _define_plane_mesh(stage, prim_path, size)
    else:
        warnings.warn(f"{label}: geom type {gtype} is not supported by the USD writer; skipped")
        return None
    _set_static_pose(prim, pos, quat_xyzw)
    if gtype == GEOM_BOX:
        prim.AddScaleOp(UsdGeom.XformOp.PrecisionFloat).Set(Gf.Vec3f(*map(float, size[:3])))
    _set_display(prim, rgb, opacity)
    return prim


def _define_plane_mesh(stage, prim_path: str, size):
    from pxr import Gf, UsdGeom, Vt
    hx = size[0] if size[0] > 0 else INFINITE_PLANE_HALF_SIZE
    hy = size[1] if size[1] > 0 else INFINITE_PLANE_HALF_SIZE
    mesh = UsdGeom.Mesh.Define(stage, prim_path)
    pts = [(-hx, -hy, 0.0), (hx, -hy, 0.0), (hx, hy, 0.0), (-hx, hy, 0.0)]  # CCW seen from +z
    mesh.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*p) for p in pts]))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([4]))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([0, 1, 2, 3]))
    mesh.CreateNormalsAttr(Vt.Vec3fArray([Gf.Vec3f(0, 0, 1)] * 4))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateExtentAttr([Gf.Vec3f(-hx, -hy, 0), Gf.Vec3f(hx, hy, 0)])
    return mesh


def _define_plane(stage, prim_path: str, model: Model, g: int):
    return _define_shape(stage, prim_path, GEOM_PLANE, model.geom_size[g], model.geom_pos[g],
                         model.geom_quat[g], tuple(model.geom_rgba[g, :3]),
                         float(model.geom_rgba[g, 3]), label=f"geom {_geom_label(model, g)!r}")


def terrain_trimesh(terrain: Heightfield):
    """The heightfield as a ``trimesh.Trimesh`` (world frame, triangles CCW seen from +z)."""
    import trimesh
    return trimesh.Trimesh(vertices=terrain.vertices_world(), faces=terrain.triangles(),
                           process=False)


def _heightfield_normals(terrain: Heightfield) -> np.ndarray:
    """(ny * nx, 3) float32 unit vertex normals from the height gradient (central differences);
    computed here because trimesh's vertex normals need scipy."""
    dh_dy, dh_dx = np.gradient(terrain.heights.astype(np.float64), terrain.spacing)
    n = np.stack([-dh_dx, -dh_dy, np.ones_like(dh_dx)], axis=-1).reshape(-1, 3)
    return np.ascontiguousarray(n / np.linalg.norm(n, axis=1, keepdims=True), dtype=np.float32)


def _define_terrain(stage, prim_path: str, terrain: Heightfield):
    from pxr import UsdGeom, Vt
    tm = terrain_trimesh(terrain)
    verts = np.ascontiguousarray(tm.vertices, dtype=np.float32)
    faces = np.ascontiguousarray(tm.faces, dtype=np.int32)
    mesh = UsdGeom.Mesh.Define(stage, prim_path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(verts))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1)))
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(_heightfield_normals(terrain)))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([lo, hi])))
    _set_display(mesh, TERRAIN_RGB, 1.0)
    return mesh
