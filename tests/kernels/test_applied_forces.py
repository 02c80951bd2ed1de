"""User forces and joint-limit springs against MuJoCo, launch block size, contact overflow."""

import warnings

import mujoco
import numpy as np
import pytest
import torch

from oracle import ASSETS, load_ours, oracle_models, qpos_mj_to_ours, random_state
from warp_sim import Simulator
from warp_sim.simulator import ContactParams

NW = 3


def _passive_chain():
    """The hinge chain without actuator gains, springs and damping (implicit in our step,
    explicit in MuJoCo's Euler: left out so that one step compares to 1e-4)."""
    mj, model = oracle_models(ASSETS / "hinge_chain.xml")
    for m_ in (model,):
        m_.actuator_kp[:] = 0.0
        m_.actuator_kv[:] = 0.0
        m_.dof_damping[:] = 0.0
        m_.jnt_stiffness[:] = 0.0
    mj.actuator_gainprm[:, 0] = 0.0
    mj.actuator_biasprm[:, :] = 0.0
    mj.dof_damping[:] = 0.0
    mj.jnt_stiffness[:] = 0.0
    return mj, model


def _random_states(sim, mj, rng):
    qs = np.array([random_state(mj, rng)[0] for _ in range(sim.num_worlds)])
    vs = rng.normal(size=(sim.num_worlds, mj.nv))
    sim.qpos.copy_(torch.tensor(qpos_mj_to_ours(mj, qs), dtype=torch.float32))
    sim.qvel.copy_(torch.tensor(vs, dtype=torch.float32))
    return sim.qpos.numpy().astype(np.float64), sim.qvel.numpy().astype(np.float64)


def _compare(mj, sim, qs, vs, set_mj, dt):
    """qacc of forward() and qvel after one step, ours vs MuJoCo, per world."""
    sim.forward()
    qacc = sim.qacc.numpy().copy()
    sim.qpos.copy_(torch.tensor(qs, dtype=torch.float32))
    sim.qvel.copy_(torch.tensor(vs, dtype=torch.float32))
    sim.step()
    d = mujoco.MjData(mj)
    mj.opt.timestep = dt
    for w in range(sim.num_worlds):
        d.qpos[:], d.qvel[:] = qs[w], vs[w]  # hinge chain: no quaternions in qpos
        set_mj(d, w)
        mujoco.mj_forward(mj, d)
        np.testing.assert_allclose(qacc[w], d.qacc, rtol=1e-3, atol=2e-3)
        mujoco.mj_step(mj, d)
        np.testing.assert_allclose(sim.qvel[w].numpy(), d.qvel, rtol=1e-4, atol=2e-4)


def test_qfrc_applied_matches_mujoco(rng):
    mj, model = _passive_chain()
    dt = 1e-3
    sim = Simulator(model, NW, device="cpu", dt=dt, contacts=False)
    qs, vs = _random_states(sim, mj, rng)
    f = rng.uniform(-3.0, 3.0, (NW, model.nv))
    sim.qfrc_applied = torch.tensor(f, dtype=torch.float32)

    def set_mj(d, w):
        d.qfrc_applied[:] = sim.qfrc_applied[w].numpy()
    _compare(mj, sim, qs, vs, set_mj, dt)
    # the forces matter: without them the step differs by far more than the tolerance
    sim.qfrc_applied = 0.0
    sim.qpos.copy_(torch.tensor(qs, dtype=torch.float32))
    sim.qvel.copy_(torch.tensor(vs, dtype=torch.float32))
    sim.forward()
    d = mujoco.MjData(mj)
    d.qpos[:], d.qvel[:], d.qfrc_applied[:] = qs[0], vs[0], f[0]
    mujoco.mj_forward(mj, d)
    assert np.abs(sim.qacc[0].numpy() - d.qacc).max() > 1.0


def test_body_f_ext_matches_mujoco_xfrc_applied(rng):
    """body_f_ext is (torque, force) about the body COM in world frame; MuJoCo's xfrc_applied
    is (force, torque) at the COM, world frame."""
    mj, model = _passive_chain()
    dt = 1e-3
    sim = Simulator(model, NW, device="cpu", dt=dt, contacts=False)
    qs, vs = _random_states(sim, mj, rng)
    xfrc = rng.uniform(-5.0, 5.0, (NW, model.nbody, 6))  # MuJoCo order
    ours = np.concatenate([xfrc[..., 3:], xfrc[..., :3]], axis=-1)
    sim.body_f_ext = torch.tensor(ours, dtype=torch.float32)

    def set_mj(d, w):
        d.xfrc_applied[1:] = xfrc[w].astype(np.float32)
    _compare(mj, sim, qs, vs, set_mj, dt)


def test_joint_limit_spring_has_the_documented_stiffness_and_restores_the_range():
    mj, model = _passive_chain()
    model.gravity[:] = 0.0
    mj.opt.gravity[:] = 0.0
    model.jnt_limited[:] = True
    model.jnt_range[:] = [-0.5, 0.5]
    k, b = 400.0, 5.0
    sim = Simulator(model, 1, device="cpu", dt=1 / 240, substeps=4, contacts=False,
                    joint_limits=True, limit_stiffness=k, limit_damping=b)
    q = np.array([0.7, -0.6, 0.2, 0.0, 0.55])  # hinges 1, 2, 5 past the range
    qd = np.array([0.5, 0.0, 0.0, 0.0, -0.2])
    sim.reset([0], torch.tensor(q, dtype=torch.float32), torch.tensor(qd, dtype=torch.float32))
    sim.forward()
    # the explicit spring-damper on the violated side equals a MuJoCo applied force
    bound = np.clip(q, -0.5, 0.5)
    spring = np.where(q != bound, -k * (q - bound) - b * qd, 0.0)
    d = mujoco.MjData(mj)
    d.qpos[:], d.qvel[:], d.qfrc_applied[:] = q, qd, spring
    mujoco.mj_forward(mj, d)
    np.testing.assert_allclose(sim.qacc[0].numpy(), d.qacc, rtol=1e-3, atol=1e-2)
    # and it pushes the chain back inside its range (damped, no overshoot beyond 0.05 rad)
    for _ in range(240):  # 4 s
        sim.step()
    assert np.abs(sim.qpos[0].numpy()).max() < 0.5 + 0.05
    # off by default: the same state then stays outside
    free = Simulator(model, 1, device="cpu", dt=1 / 240, substeps=4, contacts=False)
    free.reset([0], torch.tensor(q, dtype=torch.float32), torch.zeros(model.nv))
    for _ in range(30):
        free.step()
    assert abs(free.qpos[0, 0].item()) > 0.6


def test_block_dim_does_not_change_results(rng):
    model = load_ours(ASSETS / "contact_drop.xml")
    sims = [Simulator(model, 5, device="cpu", dt=1 / 120, substeps=2, block_dim=bd) for bd in (32, 256)]
    q = torch.as_tensor(model.qpos0, dtype=torch.float32).expand(5, -1).clone()
    q[:, 2] += torch.tensor(rng.uniform(0.0, 0.3, 5), dtype=torch.float32)
    for s in sims:
        s.reset(range(5), q)
    for _ in range(20):
        for s in sims:
            s.step()
    assert torch.equal(sims[0].qpos, sims[1].qpos) and torch.equal(sims[0].qvel, sims[1].qvel)
    assert sims[0].contact_count.sum().item() > 0  # the contact path ran


def test_contact_overflow_is_reported_per_world():
    model = load_ours(ASSETS / "contact_box.xml")
    tiny = Simulator(model, 2, device="cpu", contact_params=ContactParams(max_contacts=2))
    tiny.step()
    # a box on the floor needs room for a box-plane pair's maximum; with 2 slots it is dropped
    assert (tiny.contact_count <= 2).all() and (tiny.contact_overflow > 0).all()
    with pytest.warns(RuntimeWarning, match=r"world \d+ dropped \d+ contact"):
        worst = tiny.check_contact_overflow()
    assert worst == tiny.contact_overflow.max().item()
    roomy = Simulator(model, 2, device="cpu")
    roomy.step()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert roomy.check_contact_overflow() == 0
