"""The "track" physics scenario: humanoids replaying reference joint targets from the motion
library, reset to the reference when they fall, self-collision on.

    python -m eval.bench --scenario track --device cuda:0 --worlds 4096 --motions motions.npz --vs mujoco-warp

It is the training workload without a policy: every world starts at a random (clip, time) of
the library with the reference state (reference state initialisation), its PD targets each
control step are the reference joint angles of the next control step (the imitation env with
a zero residual action), and it starts a new random clip when it falls (a termination body
farther than ImitationConfig.termination_distance from its reference, the env's rule), when its
clip ends, or when its state diverges. So at any time some worlds stand, some step and some
fall, and resets happen every control step.

Both engines run the same driver (``ReferenceTracker``, torch on the device): it draws the
clips, queries the references, decides the resets and builds the reset states; an engine only
sets the targets, steps, and reports body positions and diverged worlds, and writes the reset
states into the worlds that ended. MuJoCo Warp steps a captured graph (``substeps`` steps and a
kinematics pass so that its body positions are those of the new state, as ours are); the
resets are written into its data outside the graph.

The timed loop is the whole control step of both engines: physics, the driver's three
reference queries and the masked resets (no host synchronisation). Reported: world-steps/s,
resets per world and control step, contacts per world (ours: candidates within the contact
margin, as the other scenarios; MuJoCo: its active contacts, margin 0), our solves per step.
"""

from __future__ import annotations

import contextlib
import time

import numpy as np
import torch
import warp as wp

WARMUP = 10  # control steps before timing: the first falls and resets have happened


class ReferenceTracker:
    """Engine-independent episode logic of the track scenario (torch tensors on the device).

    Per world: clip, start time and control steps since the start. Reference quantities come
    from ``MotionLibrary.get_state`` in the clip's own frame (no heading turn, no shift)."""

    def __init__(self, lib, model, num_worlds: int, control_dt: float, seed: int = 0):
        from warp_sim.envs.config import TERMINATION_EXCLUDE, ImitationConfig

        self.lib, self.num_worlds, self.control_dt = lib, int(num_worlds), float(control_dt)
        dev = lib.clip_fps.device
        self.gen = torch.Generator(device=dev)
        self.gen.manual_seed(int(seed))
        self.clip = torch.zeros(num_worlds, dtype=torch.long, device=dev)
        self.start = torch.zeros(num_worlds, device=dev)
        self.progress = torch.zeros(num_worlds, dtype=torch.long, device=dev)
        self.term_body = torch.tensor([n not in TERMINATION_EXCLUDE for n in model.body_name], device=dev)
        self.termination_distance = ImitationConfig().termination_distance
        # actuator a drives the hinge at qpos 7 + ref index: targets are dof_pos[:, ctrl_dof]
        self.ctrl_dof = torch.tensor([int(model.actuator_dof[a]) - 6 for a in range(model.nu)], device=dev)

    def _time(self, steps_ahead: int):
        return self.start + (self.progress + steps_ahead).float() * self.control_dt

    def begin(self, mask) -> None:
        """New episodes where mask: a clip drawn by the library weights, a start time uniform
        over the clip (floored to the control step, as the env's default)."""
        clip = self.lib.sample_clips(self.num_worlds, generator=self.gen)
        start = self.lib.sample_times(clip, generator=self.gen, quantum=self.control_dt)
        self.clip = torch.where(mask, clip, self.clip)
        self.start = torch.where(mask, start, self.start)
        self.progress = torch.where(mask, torch.zeros_like(self.progress), self.progress)

    def targets(self):
        """(W, nu) PD targets: the reference joint angles of the next control step."""
        s = self.lib.get_state(self.clip, self._time(1))
        return s.dof_pos[:, self.ctrl_dof].clone()

    def start_state(self):
        """Reference qpos (W, nq, our layout: root quat xyzw) and qvel (W, nv; free-joint angular
        velocity in the root frame, as MuJoCo's) at each world's current time."""
        from warp_sim.rotations_torch import quat_rotate_inverse

        s = self.lib.get_state(self.clip, self._time(0))
        qpos = torch.cat([s.root_pos, s.root_quat, s.dof_pos], dim=1)
        qvel = torch.cat([s.root_lin_vel, quat_rotate_inverse(s.root_quat, s.root_ang_vel), s.dof_vel], dim=1)
        return qpos, qvel

    def ended(self, body_pos, diverged):
        """After a control step: advance the clocks; the (W,) bool mask of worlds whose episode
        ends (fallen: a termination body farther than termination_distance from its
        reference; the clip has no frame left for the next step; diverged)."""
        self.progress = self.progress + 1
        t = self._time(0)
        ref = self.lib.get_state(self.clip, t).body_pos
        dist = (body_pos - ref).norm(dim=-1)
        fallen = ((dist > self.termination_distance) & self.term_body).any(dim=1)
        clip_end = t + self.control_dt > self.lib.clip_durations[self.clip] + 1.0e-4
        return fallen | clip_end | diverged


def _one_stream(device):
    """On CUDA, torch (references, resets) and Warp (the engine's launches and graph) on one
    stream, so that they are ordered without host synchronisation."""
    if not device.is_cuda:
        return contextlib.nullcontext()
    stream = torch.cuda.Stream(wp.device_to_torch(device))
    stack = contextlib.ExitStack()
    stack.enter_context(torch.cuda.stream(stream))
    stack.enter_context(wp.ScopedStream(wp.stream_from_torch(stream)))
    return stack


def _run(tracker, engine, steps: int, warmup: int = WARMUP) -> dict:
    """Drive an engine through warmup + steps control steps; returns the timed figures."""
    engine.synchronize()
    with _one_stream(engine.device):
        return _drive(tracker, engine, steps, warmup)


def _drive(tracker, engine, steps: int, warmup: int) -> dict:
    everyone = torch.ones(tracker.num_worlds, dtype=torch.bool, device=tracker.clip.device)
    tracker.begin(everyone)
    engine.reset(everyone, *tracker.start_state())
    resets = torch.zeros((), device=tracker.clip.device)
    contacts = torch.zeros((), device=tracker.clip.device)
    t0 = None
    for i in range(warmup + steps):
        if i == warmup:
            engine.synchronize()
            resets.zero_()
            contacts.zero_()
            engine.mark()
            t0 = time.perf_counter()
        engine.set_targets(tracker.targets())
        engine.step()
        done = tracker.ended(engine.body_pos(), engine.diverged())
        resets += done.sum()
        contacts += engine.contacts_per_world()
        tracker.begin(done)
        engine.reset(done, *tracker.start_state())
    engine.synchronize()
    elapsed = time.perf_counter() - t0
    W, n = tracker.num_worlds, steps
    return {"world_steps_per_s": W * n * engine.substeps / elapsed, "elapsed_s": elapsed,
            "resets_per_control_step": float(resets.item()) / (W * n),
            "contacts_mean": float(contacts.item()) / n, **engine.summary(n)}


class _Ours:
    def __init__(self, model, num_worlds, device, dt, substeps, block_dim, step_layout="fused", tile_lanes=8):
        from warp_sim import Simulator

        self.sim = Simulator(model, num_worlds, device=device, dt=dt, substeps=substeps, self_collision=True,
                             block_dim=block_dim, step_layout=step_layout, tile_lanes=tile_lanes)
        self.substeps, self.device = substeps, self.sim.device

    def set_targets(self, targets):
        self.sim.ctrl.copy_(targets)

    def step(self):
        self.sim.step()

    def body_pos(self):
        return self.sim.body_pos

    def diverged(self):
        return self.sim.diverged != 0

    def contacts_per_world(self):
        return self.sim.contact_count.float().mean()

    def reset(self, mask, qpos, qvel):
        """What Simulator.reset does, for a mask (no host sync): the state, a zero qacc (the
        friction warm start) and the flag; the step's kinematics start from the new state."""
        sim, m = self.sim, mask[:, None]
        sim.qpos.copy_(torch.where(m, qpos, sim.qpos))
        sim.qvel.copy_(torch.where(m, qvel, sim.qvel))
        sim.qacc.masked_fill_(m, 0.0)
        sim.diverged.masked_fill_(mask, 0)

    def mark(self):
        self.solves0 = self.sim.solve_count.sum()

    def synchronize(self):
        wp.synchronize_device(self.sim.device)

    def summary(self, steps):
        from eval.bench import device_bytes, state_digest

        sim = self.sim
        solves = (sim.solve_count.sum() - self.solves0).item() / (sim.num_worlds * steps * self.substeps)
        return {"solves_per_step": solves, "finite": bool(torch.isfinite(sim.qpos).all().item()),
                "device_bytes_per_world": device_bytes(sim) / sim.num_worlds,
                "self_collision": True, "contact_overflow_worlds_now": int((sim.contact_overflow > 0).sum().item()),
                "step_layout": sim.step_layout, "qpos_sha1": state_digest(sim.qpos),
                "tile_lanes": sim.tile_lanes if sim.step_layout == "tiled" else None}


def bench_track_ours(motions, model, num_worlds, device, dt, substeps, steps, block_dim=64, seed=0,
                     warmup=WARMUP, step_layout="fused", tile_lanes=8) -> dict:
    from warp_sim.data.library import MotionLibrary

    engine = _Ours(model, num_worlds, device, dt, substeps, block_dim, step_layout, tile_lanes)
    lib = MotionLibrary.load(motions, device=str(engine.sim.device))
    tracker = ReferenceTracker(lib, model, num_worlds, dt * substeps, seed)
    return {"block_dim": block_dim, **_run(tracker, engine, steps, warmup)}


def ours_to_mj_qpos_index(model) -> np.ndarray:
    """Index array p with mj_qpos = ours_qpos[:, p]: quaternions xyzw -> wxyz."""
    p = np.arange(model.nq)
    for j in range(model.njnt):
        a = int(model.jnt_qpos_adr[j])
        if model.jnt_type[j] == 0:  # free: xyz, then the quaternion
            p[a + 3:a + 7] = [a + 6, a + 3, a + 4, a + 5]
        elif model.jnt_type[j] == 1:  # ball
            p[a:a + 4] = [a + 3, a, a + 1, a + 2]
    return p


class _MujocoWarp:
    """MuJoCo Warp with the same MJCF, dt and worlds; a control step is one captured graph."""

    def __init__(self, mjcf_path, model, num_worlds, device, dt, substeps, integrator):
        import mujoco
        import mujoco_warp as mjw

        from eval.bench import _mujoco_model

        self.substeps = substeps
        self.device = wp.get_device(device)
        mjm = _mujoco_model(mjcf_path, dt, "track", integrator)
        self.integrator, self.solver = integrator, str(mujoco.mjtSolver(mjm.opt.solver).name)
        with wp.ScopedDevice(self.device):
            self.m = mjw.put_model(mjm)
            # room for ground and self contacts of a tracking humanoid (MuJoCo's defaults: all
            # body pairs but parent-child and <exclude>)
            self.d = mjw.make_data(mjm, nworld=num_worlds, nconmax=128, njmax=640)
            mjw.forward(self.m, self.d)
            with wp.ScopedCapture() as capture:
                for _ in range(substeps):
                    mjw.step(self.m, self.d)
                mjw.kinematics(self.m, self.d)  # body positions of the new state, as ours
            self.graph = capture.graph
        t = wp.to_torch
        self.qpos, self.qvel, self.ctrl, self.xpos = t(self.d.qpos), t(self.d.qvel), t(self.d.ctrl), t(self.d.xpos)
        warm = getattr(self.d, "qacc_warmstart", None)
        self.qacc_warmstart = t(warm) if warm is not None else None
        self.to_mj = torch.as_tensor(ours_to_mj_qpos_index(model), device=self.qpos.device)
        self.num_worlds = num_worlds

    def set_targets(self, targets):
        self.ctrl.copy_(targets)

    def step(self):
        wp.capture_launch(self.graph)

    def body_pos(self):
        return self.xpos[:, 1:]  # body 0 is MuJoCo's world body

    def diverged(self):
        return ~torch.isfinite(self.qpos).all(dim=1) | ~torch.isfinite(self.qvel).all(dim=1)

    def contacts_per_world(self):
        return wp.to_torch(self.d.nacon)[0].float() / self.num_worlds

    def reset(self, mask, qpos, qvel):
        """The reset states, written outside the graph: qpos (quaternions to wxyz), qvel (same
        layout in both engines), and a zero solver warm start, as mj_resetData leaves it."""
        m = mask[:, None]
        self.qpos.copy_(torch.where(m, qpos[:, self.to_mj], self.qpos))
        self.qvel.copy_(torch.where(m, qvel, self.qvel))
        if self.qacc_warmstart is not None:
            self.qacc_warmstart.masked_fill_(m, 0.0)

    def mark(self):
        pass

    def synchronize(self):
        wp.synchronize_device(self.device)

    def summary(self, steps):
        from eval.bench import device_bytes

        return {"finite": bool(torch.isfinite(self.qpos).all().item()), "integrator": self.integrator,
                "solver": self.solver, "self_collision": True,
                "device_bytes_per_world": device_bytes(self.m, self.d) / self.num_worlds}


def bench_track_mujoco_warp(mjcf_path, motions, model, num_worlds, device, dt, substeps, steps,
                            integrator="implicitfast", seed=0, warmup=WARMUP) -> dict:
    from warp_sim.data.library import MotionLibrary

    engine = _MujocoWarp(mjcf_path, model, num_worlds, device, dt, substeps, integrator)
    lib = MotionLibrary.load(motions, device=str(engine.device))
    tracker = ReferenceTracker(lib, model, num_worlds, dt * substeps, seed)
    return _run(tracker, engine, steps, warmup)
