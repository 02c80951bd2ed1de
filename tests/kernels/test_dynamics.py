"""Kinematics and dynamics against MuJoCo (the oracle), plus behaviour of the implicit step."""

import mujoco
import numpy as np
import pytest
import torch

from oracle import (ASSETS, HUMANOID_XML, load_ours, oracle_models, qpos_mj_to_ours, qpos_ours_to_mj,
                    random_state, wxyz_to_xyzw)
from warp_sim import Simulator

MODELS = {
    "humanoid": HUMANOID_XML,
    "hinge_chain": ASSETS / "hinge_chain.xml",
    "ball_chain": ASSETS / "ball_chain.xml",
}
NWORLDS = 6


def _set_random(sim, mj, rng, vel_scale=1.0):
    qs, vs, cs = [], [], []
    for _ in range(sim.num_worlds):
        q, v = random_state(mj, rng, vel_scale=vel_scale)
        qs.append(q)
        vs.append(v)
        cs.append(rng.uniform(-0.5, 0.5, mj.nu))
    qs, vs, cs = np.array(qs), np.array(vs), np.array(cs).reshape(sim.num_worlds, mj.nu)
    sim.qpos.copy_(torch.tensor(qpos_mj_to_ours(mj, qs), dtype=torch.float32))
    sim.qvel.copy_(torch.tensor(vs, dtype=torch.float32))
    if mj.nu:
        sim.ctrl.copy_(torch.tensor(cs, dtype=torch.float32))
    # the float32 state is what both engines see
    return qpos_ours_to_mj(mj, sim.qpos.numpy().astype(np.float64)), sim.qvel.numpy().astype(np.float64), cs


@pytest.mark.parametrize("name", list(MODELS))
def test_kinematics_and_qacc_match_mujoco(name, rng):
    mj, model = oracle_models(MODELS[name])
    sim = Simulator(model, NWORLDS, device="cpu")
    qs, vs, cs = _set_random(sim, mj, rng)
    sim.forward()
    d = mujoco.MjData(mj)
    for w in range(NWORLDS):
        d.qpos[:], d.qvel[:] = qs[w], vs[w]
        if mj.nu:
            d.ctrl[:] = cs[w]
        mujoco.mj_forward(mj, d)
        # body frame origins within 1e-5 m, orientations within 1e-5 (up to sign)
        np.testing.assert_allclose(sim.body_pos[w].numpy(), d.xpos[1:], atol=1e-5)
        ours_q = sim.body_quat[w].numpy()
        ref_q = wxyz_to_xyzw(d.xquat[1:])
        err_q = np.minimum(np.abs(ours_q - ref_q).max(1), np.abs(ours_q + ref_q).max(1))
        assert err_q.max() < 1e-5
        np.testing.assert_allclose(sim.body_com[w].numpy(), d.xipos[1:], atol=1e-5)
        # body velocities: MuJoCo's cvel is (angular, linear at the subtree COM of body 0's
        # root); compare linear velocity of each body origin via mj_objectVelocity
        for b in range(model.nbody):
            v6 = np.zeros(6)
            mujoco.mj_objectVelocity(mj, d, mujoco.mjtObj.mjOBJ_BODY, b + 1, v6, 0)
            np.testing.assert_allclose(sim.body_ang_vel[w, b].numpy(), v6[:3], atol=2e-4, rtol=1e-4)
            omega = sim.body_ang_vel[w, b].numpy()
            lin_com = sim.body_lin_vel[w, b].numpy() + np.cross(
                omega, sim.body_com[w, b].numpy() - sim.body_pos[w, b].numpy())
            np.testing.assert_allclose(lin_com, v6[3:], atol=2e-4, rtol=1e-4)
        rel = np.linalg.norm(sim.qacc[w].numpy() - d.qacc) / np.linalg.norm(d.qacc)
        assert rel < 1e-3, f"world {w}: qacc relative error {rel:.2e}"


def test_one_step_matches_mujoco_euler(rng):
    """Passive humanoid (gains zeroed): one of our steps equals MuJoCo's semi-implicit Euler."""
    mj, model = oracle_models(HUMANOID_XML)
    mj.actuator_gainprm[:, 0] = 0.0
    mj.actuator_biasprm[:, :] = 0.0
    model.actuator_kp[:] = 0.0
    model.actuator_kv[:] = 0.0
    dt = 1.0 / 120.0
    mj.opt.timestep = dt
    sim = Simulator(model, NWORLDS, device="cpu", dt=dt, substeps=1)
    qs, vs, _ = _set_random(sim, mj, rng)
    sim.step()
    d = mujoco.MjData(mj)
    for w in range(NWORLDS):
        d.qpos[:], d.qvel[:] = qs[w], vs[w]
        mujoco.mj_step(mj, d)
        np.testing.assert_allclose(sim.qvel[w].numpy(), d.qvel, atol=2e-4, rtol=1e-4)
        q_ours = qpos_ours_to_mj(mj, sim.qpos[w].numpy().astype(np.float64))
        np.testing.assert_allclose(q_ours, d.qpos, atol=2e-5)


def _energy(mj, d, qpos_ours, qvel):
    d.qpos[:] = qpos_ours_to_mj(mj, qpos_ours.astype(np.float64))
    d.qvel[:] = qvel
    mujoco.mj_forward(mj, d)
    mujoco.mj_energyPos(mj, d)
    mujoco.mj_energyVel(mj, d)
    return d.energy[0] + d.energy[1]


def test_passive_chain_energy_drift_bounded(rng):
    """Undamped pendulum chain under gravity: semi-implicit Euler keeps energy bounded."""
    mj, model = oracle_models(ASSETS / "hinge_chain.xml")
    model.dof_damping[:] = 0.0
    model.jnt_stiffness[:] = 0.0
    model.actuator_kp[:] = 0.0
    model.actuator_kv[:] = 0.0
    mj.dof_damping[:] = 0.0
    mj.jnt_stiffness[:] = 0.0
    mj.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
    dt = 1.0 / 2000.0  # MuJoCo's own Euler drifts 3.9 % on this chaotic chain at 1 ms, 2.0 % at 0.5 ms
    sim = Simulator(model, 1, device="cpu", dt=dt, substeps=100)
    q0, _ = random_state(mj, rng, angle_scale=1.0)
    sim.qpos.copy_(torch.tensor(qpos_mj_to_ours(mj, q0[None]), dtype=torch.float32))
    d = mujoco.MjData(mj)
    e0 = _energy(mj, d, sim.qpos[0].numpy(), sim.qvel[0].numpy())
    scale = abs(e0) + 1e-9
    energies = []
    kinetic = []
    for _ in range(60):  # 3 s
        sim.step()
        energies.append(_energy(mj, d, sim.qpos[0].numpy(), sim.qvel[0].numpy()))
        kinetic.append(d.energy[1])
    energies = np.array(energies)
    assert max(kinetic) > 0.05 * scale, "the chain should swing"
    drift = np.abs(energies - e0).max() / max(max(kinetic), 1e-9)
    assert drift < 0.03, f"energy drift {drift:.3%} of peak kinetic energy"
    # no energy gain beyond 1 % of the peak kinetic energy
    assert energies.max() - e0 < 0.01 * max(kinetic)


def _humanoid_sim(num_worlds, kp, kd, gravity=(0.0, 0.0, 0.0), torque_limit=500.0):
    model = load_ours(HUMANOID_XML)
    model.gravity[:] = gravity
    model.actuator_kp[:] = kp
    model.actuator_kv[:] = kd
    model.actuator_forcerange[:] = [-torque_limit, torque_limit]
    return model, Simulator(model, num_worlds, device="cpu", dt=1.0 / 120.0, substeps=4)


def test_pd_hold_converges_without_oscillation_growth(rng):
    """kp 1000 / kd 100 at dt 1/120 (explicitly unstable for the light wrist/hand links)."""
    model, sim = _humanoid_sim(2, 1000.0, 100.0)
    hinge = slice(7, model.nq)
    target = torch.tensor(rng.uniform(-0.6, 0.6, (2, model.nu)), dtype=torch.float32)
    sim.ctrl.copy_(target)
    errors = []
    for _ in range(60):  # 2 s of control at 30 Hz
        sim.step()
        errors.append((sim.qpos[:, hinge] - target).abs().max().item())
    errors = np.array(errors)
    assert np.isfinite(errors).all()
    assert sim.diverged.sum().item() == 0
    assert errors[-1] < 0.02, f"final joint error {errors[-1]:.3g} rad"
    assert errors[-15:].max() < 0.2 * errors[:5].max()
    assert sim.qvel[:, 6:].abs().max().item() < 0.5


def test_torque_clamp_holds(rng):
    model, sim = _humanoid_sim(2, 5000.0, 50.0, torque_limit=100.0)
    sim.ctrl.copy_(torch.tensor(rng.choice([-3.0, 3.0], (2, model.nu)), dtype=torch.float32))
    saturated = 0
    for _ in range(10):
        sim.step()
        tau = sim.qfrc_actuator[:, 6:].abs()
        assert tau.max().item() <= 100.0 + 1e-3
        saturated += int((tau > 99.9).sum().item())
    assert saturated > 0, "targets of 3 rad at kp 5000 must hit the clamp"


def test_guard_flags_nan_world_and_leaves_others_identical(rng):
    mj, model = oracle_models(HUMANOID_XML)
    sims = [Simulator(model, 4, device="cpu", dt=1 / 120, substeps=2) for _ in range(2)]
    qs, vs, cs = _set_random(sims[0], mj, rng, vel_scale=0.3)
    for s in sims:
        s.qpos.copy_(torch.tensor(qpos_mj_to_ours(mj, qs), dtype=torch.float32))
        s.qvel.copy_(torch.tensor(vs, dtype=torch.float32))
        s.ctrl.copy_(torch.tensor(cs, dtype=torch.float32))
    sims[1].qvel[2, 10] = float("nan")
    for _ in range(3):
        for s in sims:
            s.step()
    assert sims[1].diverged.tolist() == [0, 0, 1, 0]
    assert sims[0].diverged.sum().item() == 0
    others = [0, 1, 3]
    assert torch.equal(sims[0].qpos[others], sims[1].qpos[others])
    assert torch.equal(sims[0].qvel[others], sims[1].qvel[others])
    assert torch.isfinite(sims[1].qpos).all() and torch.isfinite(sims[1].body_pos).all()
    # reset clears the flag and restarts the world
    sims[1].reset([2])
    assert sims[1].diverged.tolist() == [0, 0, 0, 0]
    sims[1].step()
    assert sims[1].diverged.sum().item() == 0
