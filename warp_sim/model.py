"""The one declaration of a model's arrays and their layout.

A :class:`Model` is a host-side (numpy) description of one articulated system plus its static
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

# Joint types (values match MuJoCo's mjtJoint).
JOINT_FREE = 0
JOINT_BALL = 1
JOINT_SLIDE = 2
JOINT_HINGE = 3
JOINT_TYPE_NAMES = {JOINT_FREE: "free", JOINT_BALL: "ball", JOINT_SLIDE: "slide", JOINT_HINGE: "hinge"}
JOINT_NQ = {JOINT_FREE: 7, JOINT_BALL: 4, JOINT_SLIDE: 1, JOINT_HINGE: 1}
JOINT_NV = {JOINT_FREE: 6, JOINT_BALL: 3, JOINT_SLIDE: 1, JOINT_HINGE: 1}

# Geom types (values match MuJoCo's mjtGeom for the ones we support).
GEOM_PLANE = 0
GEOM_HFIELD = 1
GEOM_SPHERE = 2
GEOM_CAPSULE = 3
GEOM_BOX = 6
GEOM_TYPE_NAMES = {GEOM_PLANE: "plane", GEOM_HFIELD: "hfield", GEOM_SPHERE: "sphere",
                   GEOM_CAPSULE: "capsule", GEOM_BOX: "box"}

# Actuator types.
ACT_MOTOR = 0  # force = gear * ctrl, ctrl clamped to ctrlrange
ACT_POSITION = 1  # force = kp * (ctrl - q) - kv * qdot (implicit "stable" PD in Simulator.step)
ACT_TYPE_NAMES = {ACT_MOTOR: "motor", ACT_POSITION: "position"}


@dataclasses.dataclass
class Model:
    """Host-side arrays of one model. Shapes use nbody, njnt, nq, nv, ngeom, nu."""

    name: str
    source: str  # file the model came from (for error messages), or "<string>"

    # --- options --------------------------------------------------------------------------
    timestep: float  # s, from <option timestep>; Simulator may override
    gravity: np.ndarray  # (3,) m/s^2

    # --- bodies (nbody) --------------------------------------------------------------------
    body_name: list[str]
    body_parent: np.ndarray  # (nbody,) int32, -1 = world
    body_pos: np.ndarray  # (nbody, 3) body frame origin in parent frame at qpos0 (before joints)
    body_quat: np.ndarray  # (nbody, 4) xyzw, body frame orientation in parent frame
    body_mass: np.ndarray  # (nbody,) kg
    body_ipos: np.ndarray  # (nbody, 3) centre of mass in body frame
    body_iquat: np.ndarray  # (nbody, 4) xyzw, principal inertia frame in body frame
    body_inertia: np.ndarray  # (nbody, 3) principal moments about the COM, kg m^2
    body_jnt_adr: np.ndarray  # (nbody,) int32, first joint of the body (njnt if none)
    body_jnt_num: np.ndarray  # (nbody,) int32
    body_dof_adr: np.ndarray  # (nbody,) int32, first dof of the body (nv if none)
    body_dof_num: np.ndarray  # (nbody,) int32

    # --- joints (njnt) ---------------------------------------------------------------------
    jnt_name: list[str]
    jnt_type: np.ndarray  # (njnt,) int32, JOINT_*
    jnt_body: np.ndarray  # (njnt,) int32
    jnt_qpos_adr: np.ndarray  # (njnt,) int32
    jnt_dof_adr: np.ndarray  # (njnt,) int32
    jnt_pos: np.ndarray  # (njnt, 3) anchor in body frame
    jnt_axis: np.ndarray  # (njnt, 3) unit axis in body frame (hinge, slide)
    jnt_limited: np.ndarray  # (njnt,) bool
    jnt_range: np.ndarray  # (njnt, 2) rad or m (hinge/slide); ball: (0, max angle)
    jnt_stiffness: np.ndarray  # (njnt,) N m/rad (hinge/slide only)
    jnt_springref: np.ndarray  # (njnt,) spring rest position (hinge/slide)

    # --- dofs (nv) -------------------------------------------------------------------------
    dof_jnt: np.ndarray  # (nv,) int32
    dof_body: np.ndarray  # (nv,) int32
    dof_damping: np.ndarray  # (nv,) N m s/rad, passive joint damping
    dof_armature: np.ndarray  # (nv,) kg m^2, rotor inertia added to the mass matrix diagonal

    # --- qpos0 (nq) ------------------------------------------------------------------------
    qpos0: np.ndarray  # (nq,) default configuration (free: body pos/quat; ball: identity)

    # --- geoms (ngeom) ---------------------------------------------------------------------
    geom_name: list[str]
    geom_type: np.ndarray  # (ngeom,) int32, GEOM_*
    geom_body: np.ndarray  # (ngeom,) int32, -1 = world (static)
    geom_pos: np.ndarray  # (ngeom, 3) in body frame
    geom_quat: np.ndarray  # (ngeom, 4) xyzw in body frame; a capsule's axis is its local z
    geom_size: np.ndarray  # (ngeom, 3) sphere (r,0,0); capsule (r, half length, 0);
    #                         box half extents; plane (half x, half y, grid spacing)
    geom_friction: np.ndarray  # (ngeom, 3) sliding, torsional, rolling
    geom_contype: np.ndarray  # (ngeom,) int32 bitmask
    geom_conaffinity: np.ndarray  # (ngeom,) int32 bitmask
    geom_rgba: np.ndarray  # (ngeom, 4) display colour

    # --- actuators (nu) --------------------------------------------------------------------
    actuator_name: list[str]
    actuator_type: np.ndarray  # (nu,) int32, ACT_*
    actuator_dof: np.ndarray  # (nu,) int32, the hinge/slide dof driven
    actuator_gear: np.ndarray  # (nu,) force = gear * (actuator output)
    actuator_ctrllimited: np.ndarray  # (nu,) bool
    actuator_ctrlrange: np.ndarray  # (nu, 2)
    actuator_forcelimited: np.ndarray  # (nu,) bool
    actuator_forcerange: np.ndarray  # (nu, 2) N m, the torque clamp
    actuator_kp: np.ndarray  # (nu,) position actuators: N m/rad
    actuator_kv: np.ndarray  # (nu,) position actuators: N m s/rad

    # --- contact filtering (optional) ------------------------------------------------------
    # (nexclude, 2) int32 body index pairs (lo, hi), -1 = world, from <contact><exclude>:
    # contacts between these two bodies are never generated.
    exclude_pairs: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2), np.int32))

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

    def validate(self) -> None:
        """Check array shapes and index invariants; raises ValueError naming the field."""
        nb, nj, nv, ng, nu = self.nbody, self.njnt, self.nv, self.ngeom, self.nu
        expect = {
            "gravity": (3,), "body_parent": (nb,), "body_pos": (nb, 3), "body_quat": (nb, 4),
            "body_mass": (nb,), "body_ipos": (nb, 3), "body_iquat": (nb, 4),
            "body_inertia": (nb, 3), "body_jnt_adr": (nb,), "body_jnt_num": (nb,),
            "body_dof_adr": (nb,), "body_dof_num": (nb,),
            "jnt_type": (nj,), "jnt_body": (nj,), "jnt_qpos_adr": (nj,), "jnt_dof_adr": (nj,),
            "jnt_pos": (nj, 3), "jnt_axis": (nj, 3), "jnt_limited": (nj,), "jnt_range": (nj, 2),
            "jnt_stiffness": (nj,), "jnt_springref": (nj,),
            "dof_jnt": (nv,), "dof_body": (nv,), "dof_damping": (nv,), "dof_armature": (nv,),
            "geom_type": (ng,), "geom_body": (ng,), "geom_pos": (ng, 3), "geom_quat": (ng, 4),
            "geom_size": (ng, 3), "geom_friction": (ng, 3), "geom_contype": (ng,),
            "geom_conaffinity": (ng,), "geom_rgba": (ng, 4),
            "actuator_type": (nu,), "actuator_dof": (nu,), "actuator_gear": (nu,),
            "actuator_ctrllimited": (nu,), "actuator_ctrlrange": (nu, 2),
            "actuator_forcelimited": (nu,), "actuator_forcerange": (nu, 2),
            "actuator_kp": (nu,), "actuator_kv": (nu,),
        }
        for field, shape in expect.items():
            got = np.shape(getattr(self, field))
            if got != shape:
                raise ValueError(f"{self.source}: model field {field} has shape {got}, expected {shape}")
        ex = np.asarray(self.exclude_pairs)
        if ex.ndim != 2 or ex.shape[1] != 2:
            raise ValueError(f"{self.source}: model field exclude_pairs has shape {ex.shape}, expected (n, 2)")
        if ex.size and (ex.min() < -1 or ex.max() >= nb):
            raise ValueError(f"{self.source}: model field exclude_pairs has a body index outside [-1, {nb})")
        for b in range(nb):
            if not -1 <= self.body_parent[b] < b:
                raise ValueError(f"{self.source}: body {self.body_name[b]!r} has parent index "
                                 f"{self.body_parent[b]}, bodies must be in depth-first order")
        if nb and int(self.body_dof_num.sum()) != nv:
            raise ValueError(f"{self.source}: body_dof_num sums to {self.body_dof_num.sum()}, nv is {nv}")


def _lookup(names: list[str], name: str, kind: str, source: str) -> int:
    try:
        return names.index(name)
    except ValueError:
        raise KeyError(f"{source}: no {kind} named {name!r}; known: {', '.join(names)}") from None
