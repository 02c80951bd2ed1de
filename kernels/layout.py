"""The model's layout, declared once: the type enums and the table of model fields.

Both sides read this module: ``warp_sim.model.Model`` (host, numpy) is generated from
:data:`MODEL_FIELDS` and validated against it, ``kernels.types.ModelArrays`` (device) is
generated from the rows that have a device dtype, and ``warp_sim.simulator.model_arrays``
uploads those rows in one loop. A new model field is one row here (plus the code that fills it,
e.g. the MJCF loader); docs/architecture.md says how.

This module lives in ``kernels/`` because kernels may not import ``warp_sim``; it imports only
warp, so host code may import it freely.
"""

from __future__ import annotations

from typing import NamedTuple

import warp as wp

# --- enums (one definition; warp_sim.model re-exports them) -------------------------------------
# wp.constant returns the plain int, so host code compares against the same values.

# Joint types (values match MuJoCo's mjtJoint).
JOINT_FREE = wp.constant(0)
JOINT_BALL = wp.constant(1)
JOINT_SLIDE = wp.constant(2)
JOINT_HINGE = wp.constant(3)
JOINT_TYPE_NAMES = {JOINT_FREE: "free", JOINT_BALL: "ball", JOINT_SLIDE: "slide", JOINT_HINGE: "hinge"}
JOINT_NQ = {JOINT_FREE: 7, JOINT_BALL: 4, JOINT_SLIDE: 1, JOINT_HINGE: 1}
JOINT_NV = {JOINT_FREE: 6, JOINT_BALL: 3, JOINT_SLIDE: 1, JOINT_HINGE: 1}

# Geom types (values match MuJoCo's mjtGeom for the ones we support).
GEOM_PLANE = wp.constant(0)
GEOM_HFIELD = wp.constant(1)
GEOM_SPHERE = wp.constant(2)
GEOM_CAPSULE = wp.constant(3)
GEOM_BOX = wp.constant(6)
GEOM_TYPE_NAMES = {GEOM_PLANE: "plane", GEOM_HFIELD: "hfield", GEOM_SPHERE: "sphere",
                   GEOM_CAPSULE: "capsule", GEOM_BOX: "box"}

# Actuator types.
ACT_MOTOR = wp.constant(0)  # force = gear * ctrl, ctrl clamped to ctrlrange
ACT_POSITION = wp.constant(1)  # force = kp * (ctrl - q) - kv * qdot (implicit "stable" PD)
ACT_TYPE_NAMES = {ACT_MOTOR: "motor", ACT_POSITION: "position"}


# --- the model field table -----------------------------------------------------------------------


class Field(NamedTuple):
    """One model array. ``axes``: size names (see :data:`SIZES`) or fixed ints; an axis name
    that is not a size (``"nexclude"``) is free. ``kind``: the host dtype ("float", "int",
    "bool", "str" for name lists). ``device``: the warp dtype of its ``ModelArrays`` array, or
    None for host-only fields; a field without size axes (gravity) is uploaded as one value.
    ``default``: the per-element value a builder may omit (None: the field is required)."""

    name: str
    axes: tuple
    kind: str
    device: object
    default: object
    doc: str


_F = Field
MODEL_FIELDS: tuple[Field, ...] = (
    _F("gravity", (3,), "float", wp.vec3, None, "m/s^2, from <option gravity>"),
    # bodies
    _F("body_name", ("nbody",), "str", None, None, "body names, depth-first order"),
    _F("body_parent", ("nbody",), "int", int, None, "parent body, -1 = world; always < the body"),
    _F("body_offset_pos", ("nbody", 3), "float", wp.vec3, None,
       "body frame origin in the PARENT frame at qpos0 (before joints)"),
    _F("body_offset_quat", ("nbody", 4), "float", wp.quat, None,
       "xyzw, body frame orientation in the PARENT frame"),
    _F("body_mass", ("nbody",), "float", float, None, "kg"),
    _F("body_ipos", ("nbody", 3), "float", wp.vec3, None, "centre of mass in the body frame"),
    _F("body_iquat", ("nbody", 4), "float", wp.quat, None, "xyzw, principal inertia frame in the body frame"),
    _F("body_inertia", ("nbody", 3), "float", wp.vec3, None, "principal moments about the COM, kg m^2"),
    _F("body_jnt_adr", ("nbody",), "int", int, None, "first joint of the body (njnt if none)"),
    _F("body_jnt_num", ("nbody",), "int", int, None, "joints of the body"),
    _F("body_dof_adr", ("nbody",), "int", int, None, "first dof of the body (nv if none)"),
    _F("body_dof_num", ("nbody",), "int", int, None, "dofs of the body"),
    # joints
    _F("jnt_name", ("njnt",), "str", None, None, "joint names"),
    _F("jnt_type", ("njnt",), "int", int, None, "JOINT_*"),
    _F("jnt_body", ("njnt",), "int", None, None, "the body the joint belongs to"),
    _F("jnt_qpos_adr", ("njnt",), "int", int, None, "first qpos entry"),
    _F("jnt_dof_adr", ("njnt",), "int", int, None, "first dof"),
    _F("jnt_pos", ("njnt", 3), "float", wp.vec3, 0.0, "anchor in the body frame"),
    _F("jnt_axis", ("njnt", 3), "float", wp.vec3, 0.0, "unit axis in the body frame (hinge, slide)"),
    _F("jnt_limited", ("njnt",), "bool", int, False, "range is enforced (joint_limits=True)"),
    _F("jnt_range", ("njnt", 2), "float", wp.vec2, 0.0, "rad or m (hinge/slide); ball: (0, max angle)"),
    _F("jnt_stiffness", ("njnt",), "float", float, 0.0, "N m/rad (hinge/slide only)"),
    _F("jnt_springref", ("njnt",), "float", float, 0.0, "spring rest position (hinge/slide)"),
    # dofs
    _F("dof_jnt", ("nv",), "int", int, None, "joint of the dof"),
    _F("dof_body", ("nv",), "int", None, None, "body of the dof"),
    _F("dof_damping", ("nv",), "float", float, 0.0, "N m s/rad, passive joint damping"),
    _F("dof_armature", ("nv",), "float", float, 0.0, "kg m^2, rotor inertia added to the mass matrix"),
    # default configuration
    _F("qpos0", ("nq",), "float", float, None, "default qpos (free: body pos/quat; ball: identity)"),
    # geoms (uploaded by the contact model, not ModelArrays)
    _F("geom_name", ("ngeom",), "str", None, None, "geom names"),
    _F("geom_type", ("ngeom",), "int", None, None, "GEOM_*"),
    _F("geom_body", ("ngeom",), "int", None, None, "-1 = world (static scene geometry)"),
    _F("geom_pos", ("ngeom", 3), "float", None, 0.0, "in the body frame"),
    _F("geom_quat", ("ngeom", 4), "float", None, None, "xyzw in the body frame; a capsule's axis is its local z"),
    _F("geom_size", ("ngeom", 3), "float", None, None,
       "sphere (r,0,0); capsule (r, half length, 0); box half extents; plane (half x, half y, grid)"),
    _F("geom_friction", ("ngeom", 3), "float", None, None, "sliding, torsional, rolling"),
    _F("geom_contype", ("ngeom",), "int", None, 1, "bitmask"),
    _F("geom_conaffinity", ("ngeom",), "int", None, 1, "bitmask"),
    _F("geom_rgba", ("ngeom", 4), "float", None, 1.0, "display colour"),
    # actuators
    _F("actuator_name", ("nu",), "str", None, None, "actuator names"),
    _F("actuator_type", ("nu",), "int", int, None, "ACT_*"),
    _F("actuator_dof", ("nu",), "int", int, None, "the hinge/slide dof driven"),
    _F("actuator_gear", ("nu",), "float", float, 1.0, "force = gear * (actuator output)"),
    _F("actuator_ctrllimited", ("nu",), "bool", int, False, "ctrl is clamped to ctrlrange"),
    _F("actuator_ctrlrange", ("nu", 2), "float", wp.vec2, 0.0, "ctrl range"),
    _F("actuator_forcelimited", ("nu",), "bool", int, False, "force is clamped to forcerange"),
    _F("actuator_forcerange", ("nu", 2), "float", wp.vec2, 0.0, "N m, the torque clamp"),
    _F("actuator_kp", ("nu",), "float", float, 0.0, "position actuators: N m/rad"),
    _F("actuator_kv", ("nu",), "float", float, 0.0, "position actuators: N m s/rad"),
    # contact filtering: body index pairs (lo, hi), -1 = world, from <contact><exclude>
    _F("exclude_pairs", ("nexclude", 2), "int", None, 0, "body pairs that never collide"),
)

# Each size is the length of one field.
SIZES = {"nbody": "body_name", "njnt": "jnt_name", "nv": "dof_jnt", "nq": "qpos0",
         "ngeom": "geom_name", "nu": "actuator_name"}

# Device-only ModelArrays fields that model_arrays() derives from the model and its options.
DERIVED_DEVICE_FIELDS = (
    ("dof_limit_stiffness", float, "0 where the joint is unlimited or limits are off"),
    ("dof_limit_damping", float, "limit spring damping"),
    ("dof_actuator", int, "the position actuator driving this dof, or -1"),
    ("body_depth", int, "ancestors of the body (0: a child of the world): its tree level"),
)

# Scalar ModelArrays members: the sizes the kernels loop over.
DEVICE_SIZES = ("nbody", "njnt", "nq", "nv", "nu")


def device_struct_annotations() -> dict:
    """The ``ModelArrays`` members, in table order: sizes, then device fields, then derived."""
    ann = {n: int for n in DEVICE_SIZES}
    for f in MODEL_FIELDS:
        if f.device is None:
            continue
        sized = any(isinstance(a, str) for a in f.axes)
        ann[f.name] = wp.array(dtype=f.device) if sized else f.device
    for name, dtype, _ in DERIVED_DEVICE_FIELDS:
        ann[name] = wp.array(dtype=dtype)
    return ann
