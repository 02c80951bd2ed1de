"""Argument checks and writable views of warp_sim.Simulator (bad input raises a clear error)."""

import numpy as np
import pytest
import torch

from oracle import ASSETS, load_ours
from warp_sim import Simulator
from warp_sim.mjcf import MJCFError, load_mjcf_string


@pytest.fixture(scope="module")
def chain():
    return load_ours(ASSETS / "hinge_chain.xml")


@pytest.fixture(scope="module")
def sim3(chain):
    return Simulator(chain, 3, device="cpu", contacts=False)


@pytest.mark.parametrize("ids, match", [
    ([3], "world id"), ([1 << 40], "world id"), ([-1], "world id"),
    ([0.0], "integer"), (np.array([1.5]), "integer"), ([[0, 1]], "1-D"),
])
def test_reset_rejects_bad_world_ids(sim3, ids, match):
    before = sim3.qpos.clone()
    with pytest.raises(ValueError, match=match):
        sim3.reset(ids)
    assert torch.equal(sim3.qpos, before)


def test_reset_rejects_bad_state_shapes_and_values(sim3, chain):
    nq, nv = chain.nq, chain.nv
    with pytest.raises(ValueError, match=r"qpos must have shape \(2, 5\)"):
        sim3.reset([0, 1], torch.zeros(nq, 2))  # transposed
    with pytest.raises(ValueError, match="qvel must have shape"):
        sim3.reset([0, 1], torch.zeros(2, nq), torch.zeros(2 * nv))
    with pytest.raises(ValueError, match="qpos.*finite"):
        sim3.reset([0], torch.full((1, nq), float("nan")))
    with pytest.raises(ValueError, match="qvel.*finite"):
        sim3.reset([0], None, torch.full((1, nv), float("inf")))


def test_reset_accepts_valid_ids_and_one_flat_state(sim3, chain):
    q = torch.arange(chain.nq, dtype=torch.float32) * 0.1
    sim3.reset(torch.tensor([2]), q)  # (nq,) for a single id
    assert torch.allclose(sim3.qpos[2], q)
    sim3.reset(np.array([0, 1], np.int64), q.expand(2, -1), torch.ones(2, chain.nv))
    assert torch.allclose(sim3.qpos[:2], q.expand(2, -1)) and torch.all(sim3.qvel[:2] == 1)
    sim3.reset(range(3))
    assert torch.allclose(sim3.qpos, torch.as_tensor(chain.qpos0, dtype=torch.float32).expand(3, -1))
    sim3.reset([])  # nothing to do


def test_empty_worldbody_raises_at_simulator_construction():
    model = load_mjcf_string('<mujoco><worldbody><geom type="plane" size="1 1 1"/></worldbody></mujoco>')
    with pytest.raises(ValueError, match="no bodies"):
        Simulator(model, 1, device="cpu")


def test_assigning_a_view_copies_into_it(chain):
    sim = Simulator(chain, 2, device="cpu", contacts=False)
    ctrl_view = sim.ctrl
    target = torch.full((2, chain.nu), 0.25)
    sim.ctrl = target
    assert sim.ctrl is ctrl_view and torch.equal(ctrl_view, target)
    sim.pd_target = target * 2  # alias of ctrl
    assert torch.equal(ctrl_view, target * 2)
    sim.ctrl = 0.5  # a scalar broadcasts
    assert torch.all(ctrl_view == 0.5)
    sim.qfrc_applied = torch.ones(2, chain.nv)
    sim.qpos = torch.zeros(2, chain.nq)
    sim.qvel = torch.ones(2, chain.nv)
    assert torch.all(sim.qfrc_applied == 1) and torch.all(sim.qpos == 0) and torch.all(sim.qvel == 1)
    with pytest.raises(ValueError, match=r"ctrl must have shape \(2, 3\)"):
        sim.ctrl = torch.zeros(3, 2)
    with pytest.raises(AttributeError):
        sim.body_pos = torch.zeros_like(sim.body_pos)  # read-only result
    # in-place writes stay zero-copy
    sim.ctrl[:] = 0.125
    sim.ctrl.copy_(torch.full((2, chain.nu), 0.375))
    assert torch.all(ctrl_view == 0.375)
    assert ctrl_view.data_ptr() == sim._s.ctrl.ptr  # still the kernels' array


def test_world_terrain_without_terrain_raises(chain):
    with pytest.raises(ValueError, match="world_terrain"):
        Simulator(chain, 2, device="cpu", world_terrain=[0, 0])


BOX_ON_TERRAIN = """<mujoco><option timestep="0.008333333333333333"/><worldbody>
  <body name="box" pos="0 0 0.05"><freejoint/>
    <geom type="box" size="0.2 0.2 0.05" mass="2" friction="0.2 0.005 0.0001"/></body>
</worldbody></mujoco>"""


def test_heightfield_friction_reaches_the_contacts():
    from warp_sim.terrain import Heightfield

    model = load_mjcf_string(BOX_ON_TERRAIN)
    travelled = {}
    for mu in (1.0, 0.2):
        field = Heightfield(np.zeros((5, 5), np.float32), (-10.0, -10.0), 5.0, friction=mu)
        sim = Simulator(model, 1, device="cpu", dt=1 / 120, substeps=1, terrain=field)
        assert sim._cm.terrain_friction == pytest.approx(mu)
        v = torch.zeros(model.nv)
        v[0] = 3.0
        sim.reset([0], torch.as_tensor(model.qpos0, dtype=torch.float32), v)
        for _ in range(60):  # 0.5 s
            sim.step()
        travelled[mu] = sim.qpos[0, 0].item()
    # mu = max(box 0.2, terrain) at 3 m/s: 1.0 stops the box within ~0.46 m, 0.2 lets it slide
    # ~1.25 m in 0.5 s (the default 1.0 for every terrain made both equal)
    assert travelled[0.2] > travelled[1.0] + 0.5, travelled
    with pytest.raises(ValueError, match="friction"):
        Heightfield(np.zeros((2, 2)), (0, 0), 1.0, friction=-1.0)
