"""Free objects added in code: inertia as MuJoCo computes it, simulated beside the humanoid."""

import mujoco
import numpy as np
import pytest
import torch

import warp_sim
from warp_sim.scene import add_free_body, solid_inertia


@pytest.mark.parametrize("geom,size,mj_size", [("sphere", [0.07], "0.07"),
                                               ("box", [0.1, 0.2, 0.3], "0.1 0.2 0.3"),
                                               ("capsule", [0.05, 0.2], "0.05 0.2")])
def test_solid_inertia_matches_mujoco(geom, size, mj_size):
    xml = f"""<mujoco><worldbody><body><freejoint/>
      <geom type="{geom}" size="{mj_size}" mass="2.5"/></body></worldbody></mujoco>"""
    mj = mujoco.MjModel.from_xml_string(xml)
    np.testing.assert_allclose(np.sort(solid_inertia(geom, size + [0] * (3 - len(size)), 2.5)),
                               np.sort(mj.body_inertia[1]), rtol=1e-9)


def test_humanoid_with_a_free_box_per_world():
    model = add_free_body(warp_sim.smpl_humanoid(), "target", "box", [0.15, 0.15, 0.15], 4.0,
                          pos=[1.0, 0.0, 0.6])
    assert model.nbody == 25 and model.nq == 76 + 7 and model.nv == 75 + 6
    sim = warp_sim.Simulator(model, 3, device="cpu", dt=1 / 120, substeps=4)
    box = model.body_index("target")
    for _ in range(45):  # 1.5 s
        sim.step()
    # every world's box lands and rests on the floor, the humanoid keeps standing
    np.testing.assert_allclose(sim.body_pos[:, box, 2].numpy(), 0.15, atol=0.005)
    assert (sim.qpos[:, 2] > 0.9).all() and sim.diverged.sum() == 0
    assert torch.allclose(sim.body_contact_force[:, box, 2], torch.tensor(4.0 * 9.81), rtol=0.02)
    # the object's state is part of the simulator's views (qpos slot after the humanoid)
    np.testing.assert_allclose(sim.qpos[:, 76:79].numpy(), sim.body_pos[:, box].numpy(), atol=1e-6)


def test_add_free_body_rejects_bad_input():
    model = warp_sim.smpl_humanoid()
    with pytest.raises(ValueError, match="exists already"):
        add_free_body(model, "Pelvis", "box", [0.1, 0.1, 0.1], 1.0, [0, 0, 1])
    with pytest.raises(ValueError, match="mass"):
        add_free_body(model, "x", "box", [0.1, 0.1, 0.1], 0.0, [0, 0, 1])
    with pytest.raises(ValueError, match="unsupported"):
        add_free_body(model, "x", "cylinder", [0.1, 0.1], 1.0, [0, 0, 1])
