"""Fixtures for the motion-data tests: the humanoid, the shipped clips."""

import numpy as np
import pytest
from motiondata_helpers import SHIPPED


@pytest.fixture(scope="session")
def humanoid():
    import warp_sim

    return warp_sim.smpl_humanoid()


@pytest.fixture(scope="session")
def shipped_clips():
    files = sorted(SHIPPED.glob("*.bvh"))
    assert len(files) >= 5, f"shipped clips missing under {SHIPPED}"
    return files


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)
