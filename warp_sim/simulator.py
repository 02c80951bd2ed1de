"""The Simulator: owns the batched device state of num_worlds copies of one model, exposes it
as zero-copy torch views, and sequences the kernels.

``step()`` is one kernel launch (every world runs its substeps in one thread), with no host
synchronisation, so it can be captured in a CUDA graph by the caller.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from kernels.kinematics import fk_batch_kernel, kinematics_kernel
from kernels.step import forward_kernel, reset_kernel, step_kernel
from kernels.types import ModelArrays, StateArrays
from warp_sim.model import ACT_POSITION, JOINT_HINGE, JOINT_SLIDE, Model

_wp_initialized = False
CONTACTS_AVAILABLE = False  # contact is being added (issue: contact, friction, terrain)


def _init_warp() -> None:
    global _wp_initialized
    if not _wp_initialized:
        wp.config.quiet = True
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
    m.nbody, m.njnt, m.nq, m.nv, m.nu = model.nbody, model.njnt, model.nq, model.nv, model.nu
    m.gravity = wp.vec3(*[float(g) for g in model.gravity])
    m.body_parent = _i32(model.body_parent, device)
    m.body_pos = _f32(model.body_pos, wp.vec3, device)
    m.body_quat = _f32(model.body_quat, wp.quat, device)
    m.body_mass = _f32(model.body_mass, float, device)
    m.body_ipos = _f32(model.body_ipos, wp.vec3, device)
    m.body_iquat = _f32(model.body_iquat, wp.quat, device)
    m.body_inertia = _f32(model.body_inertia, wp.vec3, device)
    m.body_jnt_adr = _i32(model.body_jnt_adr, device)
    m.body_jnt_num = _i32(model.body_jnt_num, device)
    m.body_dof_adr = _i32(model.body_dof_adr, device)
    m.body_dof_num = _i32(model.body_dof_num, device)
    m.qpos0 = _f32(model.qpos0, float, device)
    m.jnt_type = _i32(model.jnt_type, device)
    m.jnt_qpos_adr = _i32(model.jnt_qpos_adr, device)
    m.jnt_dof_adr = _i32(model.jnt_dof_adr, device)
    m.jnt_pos = _f32(model.jnt_pos.reshape(-1, 3), wp.vec3, device)
    m.jnt_axis = _f32(model.jnt_axis.reshape(-1, 3), wp.vec3, device)
    m.jnt_stiffness = _f32(model.jnt_stiffness, float, device)
    m.jnt_springref = _f32(model.jnt_springref, float, device)
    m.jnt_limited = _i32(model.jnt_limited.astype(np.int32), device)
    m.jnt_range = _f32(model.jnt_range.reshape(-1, 2), wp.vec2, device)
    m.dof_jnt = _i32(model.dof_jnt, device)
    m.dof_damping = _f32(model.dof_damping, float, device)
    m.dof_armature = _f32(model.dof_armature, float, device)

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

    m.actuator_type = _i32(model.actuator_type, device)
    m.actuator_dof = _i32(model.actuator_dof, device)
    m.actuator_gear = _f32(model.actuator_gear, float, device)
    m.actuator_ctrllimited = _i32(model.actuator_ctrllimited.astype(np.int32), device)
    m.actuator_ctrlrange = _f32(model.actuator_ctrlrange.reshape(-1, 2), wp.vec2, device)
    m.actuator_forcelimited = _i32(model.actuator_forcelimited.astype(np.int32), device)
    m.actuator_forcerange = _f32(model.actuator_forcerange.reshape(-1, 2), wp.vec2, device)
    m.actuator_kp = _f32(model.actuator_kp, float, device)
    m.actuator_kv = _f32(model.actuator_kv, float, device)
    return m


def state_arrays(model: Model, num_worlds: int, device) -> StateArrays:
    """Allocate every batched state and scratch array once, qpos at the model default."""
    W, nb, nv, nq, nu = num_worlds, model.nbody, model.nv, model.nq, model.nu
    s = StateArrays()
    s.qpos = wp.array(np.tile(model.qpos0.astype(np.float32), (W, 1)), dtype=float, device=device)
    z = lambda *shape, dtype=float: wp.zeros(shape, dtype=dtype, device=device)  # noqa: E731
    s.qvel = z(W, nv)
    s.qacc = z(W, nv)
    s.ctrl = z(W, max(nu, 0))
    s.qfrc_applied = z(W, nv)
    s.qfrc_actuator = z(W, nv)
    s.body_pos = z(W, nb, dtype=wp.vec3)
    s.body_quat = z(W, nb, dtype=wp.quat)
    s.body_com = z(W, nb, dtype=wp.vec3)
    s.body_lin_vel = z(W, nb, dtype=wp.vec3)
    s.body_ang_vel = z(W, nb, dtype=wp.vec3)
    s.dof_motion = z(W, nv, dtype=wp.spatial_vector)
    s.dof_bias_acc = z(W, nv, dtype=wp.spatial_vector)
    s.dof_U = z(W, nv, dtype=wp.spatial_vector)
    s.dof_D = z(W, nv)
    s.dof_u = z(W, nv)
    s.dof_tau = z(W, nv)
    s.dof_implicit = z(W, nv)
    s.dof_saturated = z(W, nv, dtype=int)
    s.body_vel = z(W, nb, dtype=wp.spatial_vector)
    s.body_IA = z(W, nb, dtype=wp.spatial_matrix)
    s.body_pA = z(W, nb, dtype=wp.spatial_vector)
    s.body_acc = z(W, nb, dtype=wp.spatial_vector)
    s.body_f_ext = z(W, nb, dtype=wp.spatial_vector)
    s.diverged = z(W, dtype=int)
    return s


class Simulator:
    """Batched simulation of ``num_worlds`` copies of ``model``.

    ``dt`` is the physics step (s, default the model's timestep); ``step()`` advances
    ``substeps`` physics steps, i.e. one control step of ``dt * substeps`` seconds.

    Torch views (zero-copy, shaped (num_worlds, ...), on the simulator's device):
    ``qpos`` (root quaternion xyzw), ``qvel``, ``qacc``, ``ctrl`` (alias ``pd_target``: joint
    position targets of position actuators, controls of motors), ``qfrc_applied``,
    ``qfrc_actuator``, ``body_pos``, ``body_quat`` (xyzw), ``body_com``, ``body_lin_vel``
    (velocity of the body frame origin), ``body_ang_vel``, ``diverged`` (int32, 1 = flagged).
    """

    def __init__(self, model: Model, num_worlds: int = 1, device: str | None = None,
                 dt: float | None = None, substeps: int = 1, *, joint_limits: bool = False,
                 limit_stiffness: float = 1000.0, limit_damping: float = 10.0,
                 max_dof_speed: float = 1000.0):
        _init_warp()
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.model = model
        self.num_worlds = int(num_worlds)
        self.device = wp.get_device(device)
        self.dt = float(model.timestep if dt is None else dt)
        if not self.dt > 0.0:
            raise ValueError(f"dt must be > 0, got {self.dt}")
        self.substeps = int(substeps)
        self.max_dof_speed = float(max_dof_speed)
        self._m = model_arrays(model, self.device, joint_limits, limit_stiffness, limit_damping)
        self._s = state_arrays(model, self.num_worlds, self.device)
        s = self._s
        t = wp.to_torch
        self.qpos = t(s.qpos)
        self.qvel = t(s.qvel)
        self.qacc = t(s.qacc)
        self.ctrl = t(s.ctrl)
        self.pd_target = self.ctrl
        self.qfrc_applied = t(s.qfrc_applied)
        self.qfrc_actuator = t(s.qfrc_actuator)
        self.body_pos = t(s.body_pos)
        self.body_quat = t(s.body_quat)
        self.body_com = t(s.body_com)
        self.body_lin_vel = t(s.body_lin_vel)
        self.body_ang_vel = t(s.body_ang_vel)
        self.body_f_ext = t(s.body_f_ext)  # (W, nbody, 6): torque then force about the COM, world
        self.diverged = t(s.diverged)
        self.kinematics()

    # --- stages -----------------------------------------------------------------------------
    def kinematics(self) -> None:
        """Body poses and velocities of the current qpos/qvel."""
        wp.launch(kinematics_kernel, dim=self.num_worlds, inputs=[self._m, self._s], device=self.device)

    def forward(self) -> None:
        """Kinematics and explicit accelerations ``qacc`` of the current state, no integration
        (the same quantities as MuJoCo's mj_forward, without contacts)."""
        wp.launch(forward_kernel, dim=self.num_worlds, inputs=[self._m, self._s], device=self.device)

    def step(self) -> None:
        """Advance every world by ``substeps`` physics steps (implicit PD, torque clamp)."""
        wp.launch(step_kernel, dim=self.num_worlds,
                  inputs=[self._m, self._s, self.dt, self.substeps, self.max_dof_speed],
                  device=self.device)

    def reset(self, world_ids, qpos=None, qvel=None) -> None:
        """Set the state of the listed worlds (default: the model's qpos0 at rest) and clear
        their divergence flags."""
        ids = torch.as_tensor(world_ids, dtype=torch.int32, device=self.qpos.device).reshape(-1)
        n = ids.numel()
        if n == 0:
            return
        if qpos is None:
            qpos = torch.as_tensor(self.model.qpos0, dtype=torch.float32).expand(n, -1)
        if qvel is None:
            qvel = torch.zeros(n, self.model.nv)
        qpos = torch.as_tensor(qpos, dtype=torch.float32, device=self.qpos.device).reshape(n, self.model.nq).contiguous()
        qvel = torch.as_tensor(qvel, dtype=torch.float32, device=self.qpos.device).reshape(n, self.model.nv).contiguous()
        wp.launch(reset_kernel, dim=n,
                  inputs=[self._m, wp.from_torch(ids), wp.from_torch(qpos), wp.from_torch(qvel), self._s],
                  device=self.device)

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
