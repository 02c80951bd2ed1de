"""warp_sim: a GPU-first articulated-body simulator in NVIDIA Warp for SMPL-topology humanoids.

Public API::

    model = warp_sim.smpl_humanoid()            # or warp_sim.load_mjcf("robot.xml")
    sim = warp_sim.Simulator(model, num_worlds=4096, device="cuda:0", dt=1/120, substeps=4)
    sim.ctrl[:] = targets                         # torch view (num_worlds, nu)
    sim.step()                                    # one control step = 4 physics steps
    sim.body_pos, sim.body_quat                   # torch views (num_worlds, nbody, 3 / 4 xyzw)
"""

from warp_sim._checkout import use_checkout_packages

use_checkout_packages()  # kernels/ is importable from the checkout only (setup.cfg, packaging)

from warp_sim.model import Model  # noqa: E402
from warp_sim.simulator import Simulator, forward_kinematics  # noqa: E402


def load_mjcf(path) -> Model:
    """Load an MJCF file into a Model (errors name file, line and attribute)."""
    from warp_sim.mjcf import load_mjcf as _load

    return _load(path)


def smpl_humanoid() -> Model:
    """The project's SMPL-topology humanoid (24 bodies, free root + 69 hinge dofs)."""
    from warp_sim.humanoid import smpl_humanoid as _h

    return _h()


__all__ = ["Model", "Simulator", "forward_kinematics", "load_mjcf", "smpl_humanoid"]
