"""The host model: one articulated system plus its static scene geometry, as numpy arrays.

Its fields are declared once, in ``kernels.layout.MODEL_FIELDS`` (name, shape axes, dtype,
default, meaning); :class:`Model` is generated from that table and ``validate`` checks shapes
against it. A :class:`Model` is a host-side (numpy) description of one articulated system plus its static
scene geometry. ``warp_sim.mjcf`` fills it from an MJCF file; ``warp_sim.Simulator`` uploads it
once to the device and batches it over ``num_worlds`` identical worlds.

Conventions (shared by every module of the project):

* Z up, SI units (m, kg, s, rad, N, N m).
* Quaternions are **xyzw** everywhere (MuJoCo's wxyz is converted by the loader).
* Bodies are numbered 0..nbody-1 in depth-first (MJCF document) order, the world is not a body:
  ``body_parent[b] == -1`` means the parent is the world, and ``body_parent[b] < b`` always.
  MuJoCo's body ``b + 1`` is our body ``b``.
* Joints belong to bodies and are applied in document order inside a body, exactly as MuJoCo
  chains them: each joint's axis and anchor are expressed in the body frame as already rotated
  by the joints before it in that body.
* ``qpos`` layout per joint: free = pos(3) + quat xyzw(4); ball = quat xyzw(4); hinge/slide = 1.
  ``qvel`` layout per joint: free = linear velocity of the body origin in world frame (3) +
  angular velocity in the body's local frame (3) (MuJoCo's convention); ball = angular velocity
  in the joint's (child) frame (3); hinge/slide = 1.
* Geoms with ``geom_body == -1`` are static scene geometry attached to the world (planes, ...).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kernels.layout import (ACT_MOTOR, ACT_POSITION, ACT_TYPE_NAMES, GEOM_BOX, GEOM_CAPSULE,  # noqa: F401
                            GEOM_HFIELD, GEOM_PLANE, GEOM_SPHERE, GEOM_TYPE_NAMES, JOINT_BALL,
                            JOINT_FREE, JOINT_HINGE, JOINT_NQ, JOINT_NV, JOINT_SLIDE,
                            JOINT_TYPE_NAMES, MODEL_FIELDS, SIZES, Field)

_HOST_DTYPE = {"float": np.float64, "int": np.int32, "bool": bool}
_FIELDS_BY_NAME = {f.name: f for f in MODEL_FIELDS}


class _ModelBase:
    """Methods of :class:`Model`; its fields are the rows of ``kernels.layout.MODEL_FIELDS``."""

    source: str

    def __post_init__(self):
        # Omitted fields that have a default are filled per element, once the sizes are known.
        sizes = None
        for f in MODEL_FIELDS:
            if getattr(self, f.name) is not None:
                continue
            if f.default is None:
                raise TypeError(f"{self.source}: model field {f.name} is required")
            sizes = sizes or self.sizes()
            shape = tuple(sizes.get(a, 0) if isinstance(a, str) else a for a in f.axes)
            setattr(self, f.name, np.full(shape, f.default, dtype=_HOST_DTYPE[f.kind]))

    def __getattr__(self, name):
        # Model.body_pos / body_quat were renamed so that they cannot be read as world poses.
        if name in ("body_pos", "body_quat"):
            raise AttributeError(f"Model.{name} was renamed body_offset_{name[5:]} (the offset in the "
                                 "parent frame); world poses are the Simulator's body_pos/body_quat")
        raise AttributeError(name)

    def sizes(self) -> dict[str, int]:
        """{"nbody": .., "njnt": .., "nv": .., "nq": .., "ngeom": .., "nu": ..}"""
        return {size: len(getattr(self, field)) for size, field in SIZES.items()}

    # --- derived sizes ---------------------------------------------------------------------
    @property
    def nbody(self) -> int:
        return len(self.body_name)

    @property
    def njnt(self) -> int:
        return len(self.jnt_name)

    @property
    def nq(self) -> int:
        return int(self.qpos0.shape[0])

    @property
    def nv(self) -> int:
        return int(self.dof_jnt.shape[0])

    @property
    def ngeom(self) -> int:
        return len(self.geom_name)

    @property
    def nu(self) -> int:
        return len(self.actuator_name)

    # --- name lookups ----------------------------------------------------------------------
    def body_index(self, name: str) -> int:
        return _lookup(self.body_name, name, "body", self.source)

    def joint_index(self, name: str) -> int:
        return _lookup(self.jnt_name, name, "joint", self.source)

    def actuator_index(self, name: str) -> int:
        return _lookup(self.actuator_name, name, "actuator", self.source)

    def geom_index(self, name: str) -> int:
        return _lookup(self.geom_name, name, "geom", self.source)

    @property
    def total_mass(self) -> float:
        return float(self.body_mass.sum())

    def expected_shape(self, field: Field, sizes: dict[str, int] | None = None) -> tuple:
        """The shape ``field`` must have in this model (a free axis takes the array's length)."""
        sizes = sizes or self.sizes()
        got = np.shape(getattr(self, field.name))
        return tuple(sizes[a] if a in sizes else (got[i] if i < len(got) else -1) if isinstance(a, str) else a
                     for i, a in enumerate(field.axes))

    def validate(self) -> None:
        """Check array shapes (from MODEL_FIELDS) and index invariants; raises ValueError
        naming the field."""
        sizes = self.sizes()
        for f in MODEL_FIELDS:
            got = np.shape(getattr(self, f.name))
            shape = self.expected_shape(f, sizes)
            if got != shape:
                raise ValueError(f"{self.source}: model field {f.name} has shape {got}, expected {shape} "
                                 f"{f.axes}")
        nb, nv = sizes["nbody"], sizes["nv"]
        ex = np.asarray(self.exclude_pairs)
        if ex.size and (ex.min() < -1 or ex.max() >= nb):
            raise ValueError(f"{self.source}: model field exclude_pairs has a body index outside [-1, {nb})")
        for b in range(nb):
            if not -1 <= self.body_parent[b] < b:
                raise ValueError(f"{self.source}: body {self.body_name[b]!r} has parent index "
                                 f"{self.body_parent[b]}, bodies must be in depth-first order")
        if nb and int(self.body_dof_num.sum()) != nv:
            raise ValueError(f"{self.source}: body_dof_num sums to {self.body_dof_num.sum()}, nv is {nv}")


def _field_type(f: Field):
    return list[str] if f.kind == "str" else np.ndarray


# The host model: name, source, timestep, then one keyword field per MODEL_FIELDS row
# (numpy arrays; a row with a default may be omitted). Shapes use nbody, njnt, nq, nv, ngeom, nu.
Model = dataclasses.make_dataclass(
    "Model",
    [("name", str), ("source", str), ("timestep", float)]
    + [(f.name, _field_type(f), dataclasses.field(default=None)) for f in MODEL_FIELDS],
    bases=(_ModelBase,), kw_only=True,
)
Model.__module__ = __name__
Model.__doc__ = ("Host-side arrays of one model: ``name``, ``source`` (the file, for error messages), "
                 "``timestep`` (s) and the fields of ``kernels.layout.MODEL_FIELDS``.")


def append_rows(model, size: str, count: int, **values) -> None:
    """Append ``count`` elements along ``size`` ("nbody", "njnt", "nv", "ngeom", ...) to every
    field indexed by it, in place: ``values[field]`` is the new element (repeated ``count``
    times), fields left out take their MODEL_FIELDS default. Callers validate afterwards."""
    unknown = set(values) - set(_FIELDS_BY_NAME)
    if unknown:
        raise KeyError(f"not model fields: {sorted(unknown)}")
    for f in MODEL_FIELDS:
        if not f.axes or f.axes[0] != size:
            continue
        value = values.get(f.name, f.default)
        if value is None:
            raise ValueError(f"{model.source}: append_rows({size!r}) needs a value for {f.name}")
        old = getattr(model, f.name)
        if f.kind == "str":
            setattr(model, f.name, list(old) + [value] * count)
        else:
            row = np.broadcast_to(np.asarray(value, dtype=_HOST_DTYPE[f.kind]), f.axes[1:])
            new = np.repeat(row[None], count, axis=0)
            setattr(model, f.name, np.concatenate([np.asarray(old).astype(new.dtype, copy=False), new]))


def _lookup(names: list[str], name: str, kind: str, source: str) -> int:
    try:
        return names.index(name)
    except ValueError:
        raise KeyError(f"{source}: no {kind} named {name!r}; known: {', '.join(names)}") from None
