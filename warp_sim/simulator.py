"""The Simulator: owns the batched device state of num_worlds copies of one model, exposes it
as zero-copy torch views, and sequences the kernels.

``step()`` is one kernel launch (every world runs its substeps in one thread; the "staged"
and "compact" layouts launch the stages separately), with no host synchronisation, so it can be
captured in a CUDA graph by the caller.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings

import numpy as np
import torch
import warp as wp

from kernels.collision import MAX_CONTACTS, ContactOut
from kernels.contact import ContactModel, ContactState, PairScratch
from kernels.kinematics import fk_batch_kernel, kinematics_kernel
from kernels.step import MAX_SOLVES, forward_kernel, reset_kernel, step_kernel
from kernels.step_staged import (list_solving_kernel, pair_contacts_kernel, solve_round_kernel,
                                 solve_round_listed_kernel, substep_begin_kernel, substep_contacts_kernel,
                                 substep_end_kernel, substep_kinematics_kernel)
from kernels.step_tiled import DEFAULT_TILE_LANES, TILE_LANES, solve_tiled_kernel
from kernels.layout import DEVICE_SIZES, GEOM_TYPE_NAMES, MODEL_FIELDS
from kernels.types import PUBLIC_STATE_FIELDS, SCRATCH_FIELDS, STEP_MAX_BLOCK_DIM, ModelArrays, StateArrays
from warp_sim.model import (ACT_POSITION, GEOM_BOX, GEOM_CAPSULE, GEOM_PLANE, GEOM_SPHERE, JOINT_HINGE,
                            JOINT_SLIDE, Model)

_wp_initialized = False


# Simulator(step_layout=...): kernels/step.py, kernels/step_staged.py, kernels/step_tiled.py
STEP_LAYOUTS = ("fused", "staged", "compact", "pairs", "tiled")


def _init_warp() -> None:
    global _wp_initialized
    if not _wp_initialized:
        wp.config.quiet = True
        # WARP_SIM_CUDA_OUTPUT=cubin: load kernels precompiled by eval/precompile.py instead of
        # compiling PTX on the GPU machine
        if os.environ.get("WARP_SIM_CUDA_OUTPUT"):
            wp.config.cuda_output = os.environ["WARP_SIM_CUDA_OUTPUT"]
        wp.init()
        _wp_initialized = True


def _f32(a, dtype=float, device="cpu"):
    return wp.array(np.ascontiguousarray(a, dtype=np.float32), dtype=dtype, device=device)


def _i32(a, device="cpu"):
    return wp.array(np.ascontiguousarray(a, dtype=np.int32), dtype=int, device=device)


def model_arrays(model: Model, device, joint_limits: bool = False,
                 limit_stiffness: float = 1000.0, limit_damping: float = 10.0) -> ModelArrays:
    """Upload a host Model into the device struct the kernels read."""
    model.validate()
    m = ModelArrays()
    for size in DEVICE_SIZES:
        setattr(m, size, getattr(model, size))
    for f in MODEL_FIELDS:
        if f.device is None:
            continue
        value = getattr(model, f.name)
        if not any(isinstance(a, str) for a in f.axes):  # one value (gravity)
            setattr(m, f.name, f.device(*[float(x) for x in value]))
        elif f.kind == "float":
            setattr(m, f.name, _f32(value, f.device, device))
        else:
            setattr(m, f.name, _i32(np.asarray(value).astype(np.int32), device))

    nv = model.nv
    lim_k = np.zeros(nv, np.float32)
    lim_b = np.zeros(nv, np.float32)
    if joint_limits:
        for d in range(nv):
            j = model.dof_jnt[d]
            if model.jnt_limited[j] and model.jnt_type[j] in (JOINT_HINGE, JOINT_SLIDE):
                lim_k[d], lim_b[d] = limit_stiffness, limit_damping
    m.dof_limit_stiffness = _f32(lim_k, float, device)
    m.dof_limit_damping = _f32(lim_b, float, device)

    dof_act = np.full(nv, -1, np.int32)
    for a in range(model.nu):
        d = int(model.actuator_dof[a])
        j = model.dof_jnt[d]
        if model.jnt_type[j] not in (JOINT_HINGE, JOINT_SLIDE):
            raise ValueError(f"{model.source}: actuator {model.actuator_name[a]!r} drives joint "
                             f"{model.jnt_name[j]!r}, only hinge and slide joints can be actuated")
        if model.actuator_type[a] == ACT_POSITION:
            if dof_act[d] >= 0:
                raise ValueError(f"{model.source}: actuators {model.actuator_name[dof_act[d]]!r} and "
                                 f"{model.actuator_name[a]!r} are both position actuators on joint "
                                 f"{model.jnt_name[j]!r}; the implicit PD supports one per joint")
            dof_act[d] = a
    m.dof_actuator = _i32(dof_act, device)

    depth = np.zeros(model.nbody, np.int32)
    for b in range(model.nbody):  # parents come first (depth-first order)
        parent = int(model.body_parent[b])
        depth[b] = 0 if parent < 0 else depth[parent] + 1
    m.body_depth = _i32(depth, device)
    return m


def _check_one_actuator_per_dof(model: Model) -> None:
    """The tiled layout's lanes add actuator forces one actuator each: two on one dof would race."""
    seen = {}
    for a in range(model.nu):
        d = int(model.actuator_dof[a])
        if d in seen:
            raise ValueError(f"{model.source}: actuators {model.actuator_name[seen[d]]!r} and "
                             f"{model.actuator_name[a]!r} drive the same joint; step_layout='tiled' "
                             "needs at most one actuator per joint (use another step_layout)")
        seen[d] = a


def state_arrays(model: Model, num_worlds: int, device) -> StateArrays:
    """Allocate every batched state and scratch array once, qpos at the model default."""
    W, nb, nv, nq, nu = num_worlds, model.nbody, model.nv, model.nq, model.nu
    sizes = {"nq": nq, "nv": nv, "nu": nu, "nbody": nb}
    s = StateArrays()
    for name, size, dtype, _ in PUBLIC_STATE_FIELDS:  # [world, item]
        shape = (W,) if size is None else (W, sizes[size])
        setattr(s, name, wp.zeros(shape, dtype=dtype, device=device))
    for name, size, dtype, _ in SCRATCH_FIELDS:  # [item, world]
        setattr(s, name, wp.zeros((sizes[size], W), dtype=dtype, device=device))
    s.qpos = wp.array(np.tile(model.qpos0.astype(np.float32), (W, 1)), dtype=float, device=device)
    return s


@dataclasses.dataclass
class ContactParams:
    """Contact model parameters (docs/contact.md explains the choice of values)."""

    stiffness: float = 5.0e4  # N/m per contact point: ~1 mm rest penetration for the humanoid
    damping: float = 1.0e3  # N s/m per contact point
    friction_damping: float = 2.0e4  # N s/m: viscous "stick" below the Coulomb limit
    friction_tolerance: float = 0.05  # a solve is accepted with friction within 5 % of mu * lambda_n
    # ... in a step's first solve, times this factor for each further solve of the step (1: the
    # same in every solve; 2: 5, 10, 20 % before the 2nd, 3rd, 4th; the cap's solve is accepted
    # whatever its error). An experiment for the compact layout (docs/perf-notes.md), off by default
    friction_tolerance_growth: float = 1.0
    margin: float = 0.05  # m: contacts are generated before touching (~ 6 m/s * dt at 120 Hz)
    pair_max_depth: float = 0.01  # m: body-body spring force stops growing beyond this depth
    # per world; extra contacts are dropped and counted in contact_overflow. A sprawled humanoid
    # with self-collision needs up to ~100 (docs/contact.md): 64 dropped contacts in most limp worlds
    max_contacts: int = 128

    def __post_init__(self):
        self.check()

    def check(self):
        """Also run when a simulator is built: the fields may have been set after construction."""
        g = self.friction_tolerance_growth
        if not (math.isfinite(g) and g >= 1.0):
            raise ValueError(f"ContactParams.friction_tolerance_growth must be finite and >= 1, got {g}")


def _root_of(model: Model, b: int) -> int:
    while model.body_parent[b] >= 0:
        b = int(model.body_parent[b])
    return b


def _can_collide(model: Model, g1: int, g2: int) -> bool:
    ct, ca = model.geom_contype, model.geom_conaffinity
    return bool((ct[g1] & ca[g2]) or (ct[g2] & ca[g1]))


def collision_pairs(model: Model, self_collision: bool):
    """Host-side pair lists: (plane geoms, body geoms vs planes, body geom pairs)."""
    body_geoms = [g for g in range(model.ngeom) if model.geom_body[g] >= 0
                  and model.geom_type[g] in (GEOM_SPHERE, GEOM_CAPSULE, GEOM_BOX)]
    for g in range(model.ngeom):
        if model.geom_body[g] >= 0 and model.geom_type[g] not in (GEOM_SPHERE, GEOM_CAPSULE, GEOM_BOX):
            raise ValueError(f"{model.source}: geom {model.geom_name[g]!r} of type {model.geom_type[g]} "
                             "on a moving body is not supported by the contact kernels")
    planes = [g for g in range(model.ngeom) if model.geom_body[g] < 0 and model.geom_type[g] == GEOM_PLANE]
    plane_geoms = [g for g in body_geoms if any(_can_collide(model, g, p) for p in planes)]
    excluded = {tuple(sorted(map(int, e))) for e in getattr(model, "exclude_pairs", np.zeros((0, 2)))}
    pairs = []
    for i, ga in enumerate(body_geoms):
        for gb in body_geoms[i + 1:]:
            ba, bb = int(model.geom_body[ga]), int(model.geom_body[gb])
            if ba == bb or model.body_parent[ba] == bb or model.body_parent[bb] == ba:
                continue
            if tuple(sorted((ba, bb))) in excluded or not _can_collide(model, ga, gb):
                continue
            if _root_of(model, ba) == _root_of(model, bb) and not self_collision:
                continue
            pairs.append((ga, gb))
    return planes, plane_geoms, body_geoms, pairs


def geom_bounding_radius(model: Model) -> np.ndarray:
    """(ngeom,) radius about each geom's centre of a sphere that holds the whole geom (MuJoCo's
    geom_rbound): sphere r, capsule r + half length (its end caps reach that far along the axis),
    box |half extents|; 0 for planes (never in a pair)."""
    size = np.asarray(model.geom_size, dtype=np.float64).reshape(-1, 3)
    kind = np.asarray(model.geom_type)
    rbound = np.zeros(len(size))
    rbound[kind == GEOM_SPHERE] = size[kind == GEOM_SPHERE, 0]
    rbound[kind == GEOM_CAPSULE] = size[kind == GEOM_CAPSULE, 0] + size[kind == GEOM_CAPSULE, 1]
    rbound[kind == GEOM_BOX] = np.linalg.norm(size[kind == GEOM_BOX], axis=1)
    return rbound


def contact_model(model: Model, num_worlds: int, device, params: ContactParams, terrain=None,
                  world_terrain=None, self_collision: bool = False) -> ContactModel:
    planes, plane_geoms, body_geoms, pairs = collision_pairs(model, self_collision)
    params.check()
    cm = ContactModel()
    cm.max_contacts = int(params.max_contacts)
    cm.margin = float(params.margin)
    cm.stiffness = float(params.stiffness)
    cm.damping = float(params.damping)
    cm.friction_damping = float(params.friction_damping)
    cm.friction_tolerance = float(params.friction_tolerance)
    cm.friction_tolerance_growth = float(params.friction_tolerance_growth)
    cm.pair_max_depth = float(params.pair_max_depth)
    cm.geom_type = _i32(model.geom_type, device)
    cm.body_inv_mass = _f32(1.0 / np.maximum(model.body_mass, 1e-9), float, device)
    cm.geom_body = _i32(model.geom_body, device)
    cm.geom_pos = _f32(model.geom_pos.reshape(-1, 3), wp.vec3, device)
    cm.geom_quat = _f32(model.geom_quat.reshape(-1, 4), wp.quat, device)
    cm.geom_size = _f32(model.geom_size.reshape(-1, 3), wp.vec3, device)
    cm.geom_rbound = _f32(geom_bounding_radius(model), float, device)
    cm.geom_friction = _f32(model.geom_friction[:, 0] if model.ngeom else np.zeros(0), float, device)
    plane_normals = []
    for g in planes:
        x, y, z, w_ = model.geom_quat[g]
        # third column of the rotation matrix of quaternion (x, y, z, w)
        plane_normals.append([2 * (x * z + w_ * y), 2 * (y * z - w_ * x), 1 - 2 * (x * x + y * y)])
    cm.plane_pos = _f32(model.geom_pos[planes].reshape(-1, 3), wp.vec3, device)
    cm.plane_normal = _f32(np.array(plane_normals).reshape(-1, 3), wp.vec3, device)
    cm.plane_friction = _f32(model.geom_friction[planes, 0] if planes else np.zeros(0), float, device)
    cm.plane_geoms = _i32(np.array(plane_geoms, dtype=np.int32), device)
    if terrain is not None:
        heights = np.asarray(terrain.heights, dtype=np.float32)
        if heights.ndim == 2:
            heights = heights[None]
        cm.has_terrain = 1
        cm.terrain_heights = wp.array(heights, dtype=float, device=device)
        cm.terrain_origin = wp.vec2(float(terrain.origin_xy[0]), float(terrain.origin_xy[1]))
        cm.terrain_spacing = float(terrain.spacing)
        cm.terrain_friction = float(terrain.friction)
        cm.terrain_geoms = _i32(np.array(body_geoms, dtype=np.int32), device)
        wt = np.zeros(num_worlds, np.int32) if world_terrain is None else np.asarray(world_terrain, np.int32)
        if wt.shape != (num_worlds,) or wt.min() < 0 or wt.max() >= heights.shape[0]:
            raise ValueError(f"world_terrain must be ({num_worlds},) indices into {heights.shape[0]} terrains")
        cm.world_terrain = _i32(wt, device)
    else:
        if world_terrain is not None:
            raise ValueError("world_terrain was given without a terrain; pass terrain= as well")
        cm.has_terrain = 0
        cm.terrain_heights = wp.zeros((1, 2, 2), dtype=float, device=device)
        cm.terrain_origin = wp.vec2(0.0, 0.0)
        cm.terrain_spacing = 1.0
        cm.terrain_friction = 1.0
        cm.terrain_geoms = _i32(np.zeros(0, np.int32), device)
        cm.world_terrain = _i32(np.zeros(num_worlds, np.int32), device)
    cm.pair_geom_a = _i32(np.array([p[0] for p in pairs], np.int32), device)
    cm.pair_geom_b = _i32(np.array([p[1] for p in pairs], np.int32), device)
    return cm


def pair_scratch(model: Model, cm: ContactModel, num_worlds: int, device) -> PairScratch:
    """The pairs layout's scratch: each body-body pair's own contact slots (as many as its
    types can write, collision.MAX_CONTACTS), [slot, world] as the contact state's. Allocated
    with the layout even where contacts are off: 642 slots of 28 bytes per world for the
    humanoid with self-collision (1.2 GB at 65,536 worlds)."""
    name = [GEOM_TYPE_NAMES[int(t)] for t in model.geom_type]
    widths = [MAX_CONTACTS.get((name[a], name[b])) or MAX_CONTACTS[(name[b], name[a])]
              for a, b in zip(cm.pair_geom_a.numpy(), cm.pair_geom_b.numpy())]
    slots = max(int(sum(widths)), 1)
    ps = PairScratch()
    ps.points = ContactOut()
    ps.points.pos = wp.zeros(slots * num_worlds, dtype=wp.vec3, device=device)
    ps.points.normal = wp.zeros(slots * num_worlds, dtype=wp.vec3, device=device)
    ps.points.depth = wp.zeros(slots * num_worlds, dtype=float, device=device)
    ps.points.worlds = num_worlds
    ps.slot = _i32(np.concatenate([[0], np.cumsum(widths)[:-1]]).astype(np.int32) if widths
                   else np.zeros(0, np.int32), device)
    ps.count = wp.zeros((len(widths), num_worlds), dtype=int, device=device)
    return ps


def contact_state(model: Model, num_worlds: int, max_contacts: int, device) -> ContactState:
    W, C = num_worlds, max_contacts
    cs = ContactState()
    cs.count = wp.zeros(W, dtype=int, device=device)
    cs.overflow = wp.zeros(W, dtype=int, device=device)
    # [contact, world] storage (kernels/contact.py ContactState); the views transpose it back
    cs.points = ContactOut()
    cs.points.pos = wp.zeros(C * W, dtype=wp.vec3, device=device)
    cs.points.normal = wp.zeros(C * W, dtype=wp.vec3, device=device)
    cs.points.depth = wp.zeros(C * W, dtype=float, device=device)
    cs.points.worlds = W
    cs.body_a = wp.zeros((C, W), dtype=int, device=device)
    cs.body_b = wp.zeros((C, W), dtype=int, device=device)
    cs.mu = wp.zeros((C, W), dtype=float, device=device)
    cs.mode = wp.zeros((C, W), dtype=int, device=device)
    cs.force = wp.zeros((C, W), dtype=wp.vec3, device=device)
    cs.friction_coef = wp.zeros((C, W), dtype=float, device=device)
    cs.slide_force = wp.zeros((C, W), dtype=wp.vec3, device=device)
    cs.flags = wp.zeros((C, W), dtype=int, device=device)
    cs.body_force = wp.zeros((model.nbody, W), dtype=wp.vec3, device=device)
    return cs


class _View:
    """A torch view of a state array as a Simulator attribute. Assigning to a writable view
    (``sim.ctrl = t``) copies into it, so the kernels see the new values; rebinding the name
    would silently leave the kernels reading the old array. Read-only views refuse assignment."""

    def __init__(self, writable: bool):
        self.writable = writable

    def __set_name__(self, owner, name):
        self.name = name
        self.slot = "_view_" + name

    def __get__(self, sim, owner=None):
        if sim is None:
            return self
        return getattr(sim, self.slot)

    def __set__(self, sim, value):
        if self.slot not in sim.__dict__:  # first binding, in __init__
            sim.__dict__[self.slot] = value
            return
        if not self.writable:
            raise AttributeError(f"Simulator.{self.name} is a result of the step; it cannot be assigned "
                                 f"(write the inputs qpos, qvel, ctrl, qfrc_applied, body_f_ext)")
        view = sim.__dict__[self.slot]
        t = torch.as_tensor(value, dtype=view.dtype, device=view.device)
        if t.ndim > 0 and t.shape != view.shape:
            raise ValueError(f"Simulator.{self.name} must have shape {tuple(view.shape)}, "
                             f"got {tuple(t.shape)}")
        view.copy_(t)


class Simulator:
    """Batched simulation of ``num_worlds`` copies of ``model``.

    ``dt`` is the physics step (s, default the model's timestep); ``step()`` advances
    ``substeps`` physics steps, i.e. one control step of ``dt * substeps`` seconds.

    Torch views (zero-copy, shaped (num_worlds, ...), on the simulator's device):
    ``qpos`` (root quaternion xyzw), ``qvel``, ``qacc``, ``ctrl`` (alias ``pd_target``: joint
    position targets of position actuators, controls of motors), ``qfrc_applied``,
    ``qfrc_actuator``, ``body_pos``, ``body_quat`` (xyzw), ``body_com``, ``body_lin_vel``
    (velocity of the body frame origin), ``body_ang_vel``, ``diverged`` (int32, 1 = flagged).
    The inputs ``qpos``, ``qvel``, ``ctrl``/``pd_target``, ``qfrc_applied`` and ``body_f_ext``
    may be written in place (``sim.ctrl[:] = t``, ``sim.ctrl.copy_(t)``) or assigned
    (``sim.ctrl = t``: copied into the view after a shape check, scalars broadcast); the results
    (``qacc``, ``qfrc_actuator``, ``body_*``) refuse assignment. ``qacc`` is also read by the
    next step: the contact model predicts its friction from the previous step's accelerations
    (docs/contact.md), so a step is a function of qpos, qvel, qacc and the inputs, and a replay
    or checkpoint that must match bit for bit restores qacc too (``reset`` sets it to 0).

    Contacts: ``contact_count`` (W,), ``contact_overflow`` (W,) candidates dropped in the last
    physics step because ``ContactParams.max_contacts`` was full (see
    ``check_contact_overflow``), ``contact_pos``/``contact_normal``/``contact_depth``/
    ``contact_force`` (W, max_contacts, ...), ``body_contact_force`` (W, nbody, 3): transposed
    views of [contact, world] storage, so not contiguous (index them, or ``.contiguous()``).

    ``step_layout``: "fused" (a control step is one kernel launch), "staged" (a launch per
    stage, substep and active-set round, fewer register spills), "compact" (staged, with the
    rounds after the first over a list of the worlds still solving), "pairs" (compact, with
    the body-body narrow phase a thread per pair and world) or "tiled" (pairs' detection, then
    every active-set round of a world by ``tile_lanes`` threads, 8 by default: 4 worlds a
    warp; 32 is a warp per world; kernels/step_tiled.py); all give
    the same states on the CPU (bitwise; on a GPU the compiler may round a fused kernel
    differently from separate ones).
    """

    # writable inputs: assignment copies into the kernels' arrays (zero-copy views stay valid)
    qpos = _View(True)
    qvel = _View(True)
    ctrl = _View(True)
    qfrc_applied = _View(True)
    body_f_ext = _View(True)
    # results of a step: assignment raises (write into them with [:] if you really mean to)
    qacc = _View(False)
    qfrc_actuator = _View(False)
    body_pos = _View(False)
    body_quat = _View(False)
    body_com = _View(False)
    body_lin_vel = _View(False)
    body_ang_vel = _View(False)

    @property
    def pd_target(self) -> torch.Tensor:
        """Alias of ``ctrl`` (joint position targets of position actuators)."""
        return self.ctrl

    @pd_target.setter
    def pd_target(self, value) -> None:
        self.ctrl = value

    def __init__(self, model: Model, num_worlds: int = 1, device: str | None = None,
                 dt: float | None = None, substeps: int = 1, *, joint_limits: bool = False,
                 limit_stiffness: float = 1000.0, limit_damping: float = 10.0,
                 max_dof_speed: float = 1000.0, contacts: bool = True,
                 contact_params: ContactParams | None = None, terrain=None, world_terrain=None,
                 self_collision: bool = False, block_dim: int = 64, step_layout: str = "fused",
                 tile_lanes: int = DEFAULT_TILE_LANES):
        _init_warp()
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        if model.nbody == 0:
            # the kernels index body 0 unconditionally; an empty worldbody would crash them
            raise ValueError(f"{model.source}: the model has no bodies (empty <worldbody>); "
                             "Simulator needs at least one moving body")
        self.model = model
        self.num_worlds = int(num_worlds)
        self.device = wp.get_device(device)
        self.dt = float(model.timestep if dt is None else dt)
        if not self.dt > 0.0:
            raise ValueError(f"dt must be > 0, got {self.dt}")
        self.substeps = int(substeps)
        self.max_dof_speed = float(max_dof_speed)
        # threads per CUDA block of the step launch (one thread per world); a tuning knob only
        self.block_dim = int(block_dim)
        if self.block_dim < 1:
            raise ValueError(f"block_dim must be >= 1, got {block_dim}")
        if STEP_MAX_BLOCK_DIM is not None and self.block_dim > STEP_MAX_BLOCK_DIM:
            raise ValueError(f"block_dim {block_dim} exceeds the step kernels' launch bounds of "
                             f"{STEP_MAX_BLOCK_DIM} threads (WARP_SIM_SPILL_TO_SHARED={STEP_MAX_BLOCK_DIM}; "
                             "kernels/types.py)")
        # "fused": a control step is one launch; "staged": a launch per stage, substep and
        # active-set round (fewer register spills, more launches; kernels/step_staged.py);
        # "compact": staged, later rounds over the worlds still solving; "pairs": compact, with
        # the body-body narrow phase a thread per (pair, world). Same states.
        if step_layout not in STEP_LAYOUTS:
            raise ValueError(f"step_layout must be one of {STEP_LAYOUTS}, got {step_layout!r}")
        self._step_layout = step_layout
        self._m = model_arrays(model, self.device, joint_limits, limit_stiffness, limit_damping)
        self._s = state_arrays(model, self.num_worlds, self.device)
        self.contact_params = contact_params or ContactParams()
        self._cm = contact_model(model, self.num_worlds, self.device, self.contact_params, terrain,
                                 world_terrain, self_collision)
        self._cs = contact_state(model, self.num_worlds, self.contact_params.max_contacts, self.device)
        # staged layouts: one flag per world, still in the active-set loop, and (compact) the
        # list of those worlds with its length (allocated here, so that a CUDA graph capture of
        # step() allocates nothing)
        staged = step_layout != "fused"
        self._solving = wp.zeros(self.num_worlds, dtype=int, device=self.device) if staged else None
        compact = step_layout in ("compact", "pairs")
        self._pairs = (pair_scratch(model, self._cm, self.num_worlds, self.device)
                       if step_layout in ("pairs", "tiled") else None)
        # tiled: threads per world of the solve (a divisor of its block of TILE_LANES), and each
        # world's change count of the round
        self.tile_lanes = int(tile_lanes)
        self._world_changes = None
        if step_layout == "tiled":
            _check_one_actuator_per_dof(model)
            if self.tile_lanes < 1 or TILE_LANES % self.tile_lanes != 0:
                raise ValueError(f"tile_lanes must divide the tiled solve's block of {TILE_LANES} threads, "
                                 f"got {tile_lanes}")
            self._world_changes = wp.zeros(self.num_worlds, dtype=int, device=self.device)
            self._depth_max = int(self._m.body_depth.numpy().max())  # the solve's deepest tree level
        self._solving_worlds = wp.zeros(self.num_worlds, dtype=int, device=self.device) if compact else None
        self._solving_count = wp.zeros(1, dtype=int, device=self.device) if compact else None
        has_geometry = (self._cm.plane_geoms.shape[0] > 0 or self._cm.has_terrain != 0
                        or self._cm.pair_geom_a.shape[0] > 0)
        self.contacts = bool(contacts and has_geometry)
        self.terrain = terrain
        s = self._s
        t = wp.to_torch
        self.qpos = t(s.qpos)
        self.qvel = t(s.qvel)
        self.qacc = t(s.qacc)
        self.ctrl = t(s.ctrl)
        self.qfrc_applied = t(s.qfrc_applied)
        self.qfrc_actuator = t(s.qfrc_actuator)
        self.body_pos = t(s.body_pos)
        self.body_quat = t(s.body_quat)
        self.body_com = t(s.body_com)
        self.body_lin_vel = t(s.body_lin_vel)
        self.body_ang_vel = t(s.body_ang_vel)
        self.body_f_ext = t(s.body_f_ext)  # (W, nbody, 6): torque then force about the COM, world
        self.diverged = t(s.diverged)
        self.solve_count = t(s.solve_count)  # solves per world so far (active-set rounds)
        self._qpos0 = torch.as_tensor(model.qpos0, dtype=torch.float32, device=self.qpos.device)
        cs = self._cs
        self.contact_count = t(cs.count)  # (W,) contacts found in the last physics step
        self.contact_overflow = t(cs.overflow)  # (W,) candidates dropped for lack of room
        # (world, ...) views of the [contact, world] storage: transposed, so not contiguous
        self.body_contact_force = t(cs.body_force).transpose(0, 1)  # (W, nbody, 3) N, world: sum on each body
        C = self.contact_params.max_contacts
        self.contact_pos = t(cs.points.pos).view(C, self.num_worlds, 3).transpose(0, 1)  # (W, C, 3)
        self.contact_normal = t(cs.points.normal).view(C, self.num_worlds, 3).transpose(0, 1)
        self.contact_depth = t(cs.points.depth).view(C, self.num_worlds).transpose(0, 1)  # (W, C)
        self.contact_body = t(cs.body_a).transpose(0, 1)  # (W, C) body index of side a
        self.contact_mode = t(cs.mode).transpose(0, 1)  # 0 off, 1 stick, 2 slide
        self.contact_force = t(cs.force).transpose(0, 1)  # (W, C, 3) force on body a, N
        self.kinematics()

    # --- stages -----------------------------------------------------------------------------
    def kinematics(self) -> None:
        """Body poses and velocities of the current qpos/qvel."""
        wp.launch(kinematics_kernel, dim=self.num_worlds, inputs=[self._m, self._s], device=self.device)

    def forward(self) -> None:
        """Kinematics and explicit accelerations ``qacc`` of the current state, no integration
        (the same quantities as MuJoCo's mj_forward, without contacts)."""
        wp.launch(forward_kernel, dim=self.num_worlds, inputs=[self._m, self._s], device=self.device,
                  block_dim=self.block_dim)  # every step-module launch at one block size: one module build

    @property
    def step_layout(self) -> str:
        """The step's kernel layout, fixed at construction (the staged layout's flags are allocated then)."""
        return self._step_layout

    def step(self) -> None:
        """Advance every world by ``substeps`` physics steps (implicit PD, torque clamp)."""
        if self._step_layout != "fused":
            self._step_staged()
            return
        wp.launch(step_kernel, dim=self.num_worlds,
                  inputs=[self._m, self._cm, self._s, self._cs, self.dt, self.substeps,
                          int(self.contacts), self.max_dof_speed],
                  device=self.device, block_dim=self.block_dim)

    def _step_staged(self) -> None:
        W, m, cm, s, cs, contacts = self.num_worlds, self._m, self._cm, self._s, self._cs, int(self.contacts)
        launch = dict(dim=W, device=self.device, block_dim=self.block_dim)
        compact = self._step_layout in ("compact", "pairs")
        pairs = self._pairs
        for _sub in range(self.substeps):
            if pairs is None:
                wp.launch(substep_begin_kernel, inputs=[m, cm, s, cs, self.dt, contacts, self._solving], **launch)
            else:
                wp.launch(substep_kinematics_kernel, inputs=[m, s, self._solving], **launch)
                if contacts and cm.pair_geom_a.shape[0] > 0:
                    wp.launch(pair_contacts_kernel, dim=cm.pair_geom_a.shape[0] * W, inputs=[m, cm, s, pairs],
                              device=self.device, block_dim=self.block_dim)
                wp.launch(substep_contacts_kernel, inputs=[m, cm, s, cs, pairs, self.dt, contacts,
                                                           self._solving], **launch)
            if self._step_layout == "tiled":
                # with Warp's CPU blocks off a CPU block is one thread: one lane per world there
                block = TILE_LANES if self.device.is_cuda or wp.config.enable_cpu_blocks else 1
                lanes = min(self.tile_lanes, block)
                per_block = block // lanes
                wp.launch_tiled(solve_tiled_kernel, dim=[(W + per_block - 1) // per_block],
                                inputs=[m, cm, s, cs, self.dt, contacts, self._solving, lanes, self._depth_max,
                                        self._world_changes],
                                block_dim=TILE_LANES, device=self.device)
            for solve_round in range(MAX_SOLVES if self._step_layout != "tiled" else 0):
                if compact and solve_round > 0:  # every live world solves the first round
                    self._solving_count.zero_()
                    wp.launch(list_solving_kernel, inputs=[self._solving, self._solving_count,
                                                           self._solving_worlds], **launch)
                    wp.launch(solve_round_listed_kernel,
                              inputs=[m, cm, s, cs, self.dt, contacts, solve_round, self._solving,
                                      self._solving_count, self._solving_worlds], **launch)
                else:
                    wp.launch(solve_round_kernel, inputs=[m, cm, s, cs, self.dt, contacts, solve_round,
                                                          self._solving], **launch)
            wp.launch(substep_end_kernel, inputs=[m, cm, s, cs, self.dt, contacts, self.max_dof_speed], **launch)
        wp.launch(kinematics_kernel, inputs=[m, s], **launch)

    def reset(self, world_ids, qpos=None, qvel=None) -> None:
        """Set the state of the listed worlds (default: the model's qpos0 at rest) and clear
        their divergence flags.

        ``world_ids``: 1-D integers in [0, num_worlds); ``qpos`` (n, nq) and ``qvel`` (n, nv),
        finite (a single id also takes a flat (nq,) / (nv,) state). Anything else raises
        ValueError: the kernel writes wherever the ids point, so they are checked here, on the
        host, once per call (the env's masked reset kernel is the hot path, not this).
        """
        dev = self.qpos.device
        ids = torch.as_tensor(np.asarray(world_ids) if not torch.is_tensor(world_ids) else world_ids)
        if ids.numel() == 0:
            return
        if ids.dtype.is_floating_point or ids.dtype.is_complex or ids.dtype == torch.bool:
            raise ValueError(f"reset: world ids must be integers, got dtype {ids.dtype}")
        if ids.ndim != 1:
            raise ValueError(f"reset: world ids must be 1-D, got shape {tuple(ids.shape)}")
        ids_host = ids.cpu()
        lo, hi = int(ids_host.min()), int(ids_host.max())
        if lo < 0 or hi >= self.num_worlds:
            bad = lo if lo < 0 else hi
            raise ValueError(f"reset: world id {bad} is outside [0, {self.num_worlds})")
        n = ids.numel()
        ids = ids.to(device=dev, dtype=torch.int32).contiguous()
        qpos = self._reset_state("qpos", qpos, n, self.model.nq,
                                 None if qpos is not None else self._qpos0.expand(n, -1))
        qvel = self._reset_state("qvel", qvel, n, self.model.nv,
                                 None if qvel is not None else torch.zeros(n, self.model.nv, device=dev))
        wp.launch(reset_kernel, dim=n,
                  inputs=[self._m, wp.from_torch(ids), wp.from_torch(qpos), wp.from_torch(qvel), self._s],
                  device=self.device, block_dim=self.block_dim)

    def _reset_state(self, name, value, n, width, default):
        if default is not None:
            return default.contiguous()
        t = torch.as_tensor(value, dtype=torch.float32, device=self.qpos.device)
        if n == 1 and t.shape == (width,):
            t = t.reshape(1, width)
        if t.shape != (n, width):
            raise ValueError(f"reset: {name} must have shape ({n}, {width}) for {n} world id(s), "
                             f"got {tuple(t.shape)}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"reset: {name} has non-finite values (NaN or inf); it must be finite")
        return t.contiguous()

    def check_contact_overflow(self, warn: bool = True) -> int:
        """Contacts dropped for lack of room (``max_contacts`` per world) in the last physics
        step: returns the worst world's count and, if any and ``warn``, issues a RuntimeWarning
        naming that world. It reads ``contact_overflow`` on the host (one sync), so call it
        every so many steps, not every step; ``contact_overflow`` itself is the (W,) view."""
        overflow = self.contact_overflow.cpu()
        worst = int(overflow.argmax()) if overflow.numel() else 0
        count = int(overflow[worst]) if overflow.numel() else 0
        if count > 0 and warn:
            warnings.warn(f"contact overflow: world {worst} dropped {count} contact candidate(s) in the "
                          f"last physics step ({int((overflow > 0).sum())} of {self.num_worlds} worlds "
                          f"overflowed); raise ContactParams.max_contacts "
                          f"(now {self.contact_params.max_contacts})", RuntimeWarning, stacklevel=2)
        return count

    # --- name lookups -----------------------------------------------------------------------
    def body_index(self, name: str) -> int:
        return self.model.body_index(name)

    def joint_index(self, name: str) -> int:
        return self.model.joint_index(name)

    def actuator_index(self, name: str) -> int:
        return self.model.actuator_index(name)

    def joint_qpos_slice(self, name: str) -> slice:
        j = self.model.joint_index(name)
        from warp_sim.model import JOINT_NQ
        a = int(self.model.jnt_qpos_adr[j])
        return slice(a, a + JOINT_NQ[int(self.model.jnt_type[j])])


def forward_kinematics(model: Model, qpos, device: str | None = None):
    """Body poses of a batch of configurations with the simulator's FK kernel.

    ``qpos``: (N, nq) array or tensor. Returns torch tensors ``body_pos`` (N, nbody, 3) and
    ``body_quat`` (N, nbody, 4, xyzw) on ``device``.
    """
    qpos = torch.as_tensor(qpos, dtype=torch.float32)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise ValueError(f"qpos must have shape (N, {model.nq}), got {tuple(qpos.shape)}")
    n = qpos.shape[0]
    _init_warp()
    dev = wp.get_device(device)
    m = model_arrays(model, dev)
    s = state_arrays(model, max(n, 1), dev)
    if n == 0:
        return torch.zeros(0, model.nbody, 3), torch.zeros(0, model.nbody, 4)
    wp.to_torch(s.qpos).copy_(qpos)
    wp.launch(fk_batch_kernel, dim=n, inputs=[m, s], device=dev)
    return wp.to_torch(s.body_pos).clone(), wp.to_torch(s.body_quat).clone()
