"""What was simulated, in the form the exporters read: world-frame body poses over time.

A :class:`Rollout` holds ``T`` control frames of ``W`` worlds. Poses are world frame, Z up,
quaternions xyzw (see ``warp_sim/model.py``). The optional reference motion ("ghost") has the same
layout as the simulated bodies. ``save_rollout`` / ``load_rollout`` store it as one ``.npz``.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from ..io_atomic import atomic_output
from ..terrain import Heightfield

ROLLOUT_FORMAT_VERSION = 1




@dataclasses.dataclass
class Rollout:
    """Simulated (and optionally reference) world-frame body poses of ``W`` worlds over ``T`` frames.

    ``object_geoms[j] = (geom_type, size)`` describes free object ``j`` with the same type codes and
    size layout as ``Model.geom_type`` / ``Model.geom_size``.
    """

    body_pos: np.ndarray  # (T, W, nbody, 3) float32, world frame, m
    body_quat: np.ndarray  # (T, W, nbody, 4) float32, xyzw, world frame
    fps: float  # control frames per second
    ref_body_pos: np.ndarray | None = None  # (T, W, nbody, 3) reference motion ("ghost")
    ref_body_quat: np.ndarray | None = None  # (T, W, nbody, 4) xyzw
    terrain: Heightfield | None = None
    object_pos: np.ndarray | None = None  # (T, W, nobj, 3) world frame
    object_quat: np.ndarray | None = None  # (T, W, nobj, 4) xyzw
    object_geoms: list[tuple[int, np.ndarray]] | None = None  # nobj x (GEOM_* type, size (3,))
    model_name: str | None = None  # set by load_rollout from the file

    def __post_init__(self):
        self.validate()

    @property
    def num_frames(self) -> int:
        return int(self.body_pos.shape[0])

    @property
    def num_worlds(self) -> int:
        return int(self.body_pos.shape[1])

    @property
    def nbody(self) -> int:
        return int(self.body_pos.shape[2])

    @property
    def nobj(self) -> int:
        return 0 if self.object_pos is None else int(self.object_pos.shape[2])

    @property
    def has_reference(self) -> bool:
        return self.ref_body_pos is not None

    def validate(self) -> None:
        """Normalise dtypes and check shapes and values; raises ValueError naming the field."""
        self.body_pos = _float_array(self.body_pos, "body_pos")
        self.body_quat = _float_array(self.body_quat, "body_quat")
        if self.body_pos.ndim != 4 or self.body_pos.shape[3] != 3:
            raise ValueError(f"rollout field body_pos has shape {self.body_pos.shape}, "
                             "expected (T, W, nbody, 3)")
        T, W, nb = self.body_pos.shape[:3]
        if T == 0 or W == 0 or nb == 0:
            raise ValueError(f"rollout field body_pos is empty (T={T}, W={W}, nbody={nb}); "
                             "nothing to export")
        _expect_shape(self.body_quat, (T, W, nb, 4), "body_quat")
        try:
            self.fps = float(self.fps)
        except (TypeError, ValueError):
            raise ValueError(f"rollout field fps must be a number, got {self.fps!r}") from None
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"rollout field fps must be positive and finite, got {self.fps}")

        if (self.ref_body_pos is None) != (self.ref_body_quat is None):
            raise ValueError("rollout fields ref_body_pos and ref_body_quat must be given together")
        if self.ref_body_pos is not None:
            self.ref_body_pos = _float_array(self.ref_body_pos, "ref_body_pos")
            self.ref_body_quat = _float_array(self.ref_body_quat, "ref_body_quat")
            _expect_shape(self.ref_body_pos, (T, W, nb, 3), "ref_body_pos")
            _expect_shape(self.ref_body_quat, (T, W, nb, 4), "ref_body_quat")

        given = [self.object_pos is not None, self.object_quat is not None,
                 self.object_geoms is not None]
        if any(given) and not all(given):
            raise ValueError("rollout fields object_pos, object_quat and object_geoms must be "
                             "given together")
        if self.object_pos is not None:
            self.object_pos = _float_array(self.object_pos, "object_pos")
            self.object_quat = _float_array(self.object_quat, "object_quat")
            if self.object_pos.ndim != 4:
                raise ValueError(f"rollout field object_pos has shape {self.object_pos.shape}, "
                                 "expected (T, W, nobj, 3)")
            nobj = self.object_pos.shape[2]
            _expect_shape(self.object_pos, (T, W, nobj, 3), "object_pos")
            _expect_shape(self.object_quat, (T, W, nobj, 4), "object_quat")
            geoms = []
            for j, item in enumerate(self.object_geoms):
                try:
                    gtype, size = item
                    size = np.asarray(size, dtype=np.float32).reshape(-1)
                    gtype = int(gtype)
                except (TypeError, ValueError):
                    raise ValueError(f"rollout field object_geoms[{j}] must be (geom_type, size), "
                                     f"got {item!r}") from None
                if size.shape[0] > 3:
                    raise ValueError(f"rollout field object_geoms[{j}] size has {size.shape[0]} "
                                     "values, expected at most 3")
                size = np.pad(size, (0, 3 - size.shape[0]))
                if not np.isfinite(size).all():
                    raise ValueError(f"rollout field object_geoms[{j}] size has non-finite values")
                geoms.append((gtype, size))
            if len(geoms) != nobj:
                raise ValueError(f"rollout field object_geoms has {len(geoms)} entries, "
                                 f"object_pos has {nobj} objects")
            self.object_geoms = geoms

        if self.terrain is not None and not isinstance(self.terrain, Heightfield):
            raise ValueError(f"rollout field terrain must be a warp_sim.terrain.Heightfield, "
                             f"got {type(self.terrain).__name__}")


def _to_host(value) -> np.ndarray:
    """numpy copy of a numpy array, torch tensor (any device) or warp array."""
    if hasattr(value, "detach"):  # torch
        value = value.detach().cpu().numpy()
    elif hasattr(value, "numpy") and not isinstance(value, np.ndarray):  # warp
        value = value.numpy()
    return np.array(value, dtype=np.float32, copy=True)


class RolloutRecorder:
    """Collects per-control-step poses (e.g. ``sim.body_pos`` / ``sim.body_quat`` torch views of
    shape (num_worlds, nbody, 3 / 4)) into a :class:`Rollout`.

    Each ``append`` copies to the host, so use it for recording clips to export, not inside
    training loops. ``worlds`` keeps only those world indices (default: all).
    """

    def __init__(self, fps: float, worlds: list[int] | None = None):
        self.fps = float(fps)
        self.worlds = None if worlds is None else [int(k) for k in worlds]
        self._frames: dict[str, list[np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self._frames.get("body_pos", []))

    def append(self, body_pos, body_quat, ref_body_pos=None, ref_body_quat=None,
               object_pos=None, object_quat=None) -> None:
        given = {"body_pos": body_pos, "body_quat": body_quat, "ref_body_pos": ref_body_pos,
                 "ref_body_quat": ref_body_quat, "object_pos": object_pos,
                 "object_quat": object_quat}
        given = {k: v for k, v in given.items() if v is not None}
        if len(self) and set(given) != set(self._frames):
            raise ValueError(f"frame {len(self)} records fields {sorted(given)}, earlier frames "
                             f"recorded {sorted(self._frames)}")
        for field, value in given.items():
            arr = _to_host(value)
            if arr.ndim != 3:
                raise ValueError(f"frame {len(self)}: {field} has shape {arr.shape}, expected "
                                 "(num_worlds, n, 3 or 4)")
            if self.worlds is not None:
                arr = arr[self.worlds]
            self._frames.setdefault(field, []).append(arr)

    def to_rollout(self, terrain: Heightfield | None = None,
                   object_geoms: list | None = None, model_name: str | None = None) -> Rollout:
        if not len(self):
            raise ValueError("rollout field body_pos is empty: nothing was recorded")
        stacked = {k: np.stack(v) for k, v in self._frames.items()}
        return Rollout(fps=self.fps, terrain=terrain, object_geoms=object_geoms,
                       model_name=model_name, **stacked)


def _float_array(value, field: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError) as err:
        raise ValueError(f"rollout field {field} is not a numeric array: {err}") from None
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"rollout field {field} has non-finite values (first at index "
                         f"{tuple(int(i) for i in bad)})")
    return arr


def _expect_shape(arr: np.ndarray, shape: tuple[int, ...], field: str) -> None:
    if arr.shape != shape:
        raise ValueError(f"rollout field {field} has shape {arr.shape}, expected {shape}")


def save_rollout(path: str | os.PathLike, rollout: Rollout, model_name: str | None = None) -> None:
    """Write ``rollout`` to ``path`` (``.npz``) atomically. ``model_name`` (default
    ``rollout.model_name``) records which model the body indices refer to."""
    rollout.validate()
    name = model_name if model_name is not None else (rollout.model_name or "")
    arrays = {
        "format_version": np.int32(ROLLOUT_FORMAT_VERSION),
        "model_name": np.array(name),
        "fps": np.float64(rollout.fps),
        "body_pos": rollout.body_pos,
        "body_quat": rollout.body_quat,
    }
    if rollout.ref_body_pos is not None:
        arrays["ref_body_pos"] = rollout.ref_body_pos
        arrays["ref_body_quat"] = rollout.ref_body_quat
    if rollout.terrain is not None:
        arrays["terrain_heights"] = rollout.terrain.heights
        arrays["terrain_origin_xy"] = np.asarray(rollout.terrain.origin_xy, dtype=np.float64)
        arrays["terrain_spacing"] = np.float64(rollout.terrain.spacing)
    if rollout.object_pos is not None:
        arrays["object_pos"] = rollout.object_pos
        arrays["object_quat"] = rollout.object_quat
        arrays["object_geom_type"] = np.array([g[0] for g in rollout.object_geoms], dtype=np.int32)
        arrays["object_geom_size"] = np.array([g[1] for g in rollout.object_geoms],
                                              dtype=np.float32).reshape(-1, 3)
    with atomic_output(path, (".npz",), "rollout") as tmp_path:
        with open(tmp_path, "wb") as f:  # a file object stops numpy from appending ".npz"
            np.savez(f, **arrays)


def load_rollout(path: str | os.PathLike) -> Rollout:
    """Read a rollout written by :func:`save_rollout`; errors name the file and field."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: rollout file not found")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as err:  # zipfile / pickle errors come in many types
        raise ValueError(f"{path}: not a rollout .npz file ({err})") from None
    with data:
        for field in ("body_pos", "body_quat", "fps"):
            if field not in data.files:
                raise ValueError(f"{path}: rollout file has no field {field!r}")
        version = int(data["format_version"]) if "format_version" in data.files else 1
        if version > ROLLOUT_FORMAT_VERSION:
            raise ValueError(f"{path}: rollout format_version {version} is newer than this "
                             f"reader ({ROLLOUT_FORMAT_VERSION})")

        def get(field):
            return data[field] if field in data.files else None

        terrain = None
        if "terrain_heights" in data.files:
            terrain = Heightfield(data["terrain_heights"], data["terrain_origin_xy"],
                                  float(data["terrain_spacing"]))
        object_geoms = None
        if "object_geom_type" in data.files:
            object_geoms = [(int(t), s) for t, s in zip(data["object_geom_type"],
                                                        data["object_geom_size"])]
        try:
            return Rollout(
                body_pos=data["body_pos"], body_quat=data["body_quat"], fps=float(data["fps"]),
                ref_body_pos=get("ref_body_pos"), ref_body_quat=get("ref_body_quat"),
                terrain=terrain, object_pos=get("object_pos"), object_quat=get("object_quat"),
                object_geoms=object_geoms,
                model_name=str(data["model_name"]) if "model_name" in data.files else None,
            )
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None


def check_rollout_matches_model(rollout: Rollout, model) -> None:
    """Raise ValueError when the rollout's body count differs from the model's."""
    if rollout.nbody != model.nbody:
        raise ValueError(f"rollout has {rollout.nbody} bodies per world but model {model.name!r} "
                         f"({model.source}) has {model.nbody}")
