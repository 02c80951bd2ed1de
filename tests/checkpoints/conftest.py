"""The motion cache of data/bandai-namco (the clips `make demo` uses), built once for the tests
of the shipped checkpoints."""

import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def demo_motions(tmp_path_factory):
    from warp_sim.data.__main__ import main as build_main
    out = tmp_path_factory.mktemp("shipped") / "m.npz"
    assert build_main(["build", "--src", str(ROOT / "data" / "bandai-namco"), "--out", str(out),
                       "--test-fraction", "0"]) == 0
    return out
