import pathlib
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
TESTS = pathlib.Path(__file__).resolve().parent
for p in (str(ROOT), str(TESTS)):
    if p not in sys.path:
        sys.path.insert(0, p)

ASSETS = TESTS / "assets"
HUMANOID_XML = ROOT / "warp_sim" / "assets" / "smpl_humanoid.xml"


def oracle_models(path, disable_contacts=True):
    """(mujoco.MjModel, our Model) built from one MJCF file: the one-line oracle fixture."""
    import mujoco

    import warp_sim

    mj = mujoco.MjModel.from_xml_path(str(path))
    if disable_contacts:
        mj.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    return mj, load_ours(path)


def load_ours(path):
    import mujoco

    import warp_sim

    try:
        return warp_sim.load_mjcf(path)
    except ModuleNotFoundError:  # TEMPORARY until warp_sim.mjcf lands
        from oracle import model_from_mujoco

        return model_from_mujoco(mujoco.MjModel.from_xml_path(str(path)))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
