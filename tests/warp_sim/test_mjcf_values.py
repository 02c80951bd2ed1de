"""Real attributes beyond MuJoCo's mjMAXVAL (1e10) are rejected at load, naming file and line."""

import pytest

from warp_sim.mjcf import MJCFError, load_mjcf_string

BOX = """<mujoco>
<worldbody>
  <body name="b">
    <freejoint/>
    <geom type="box" size="{size}" mass="{mass}"/>
  </body>
</worldbody>
</mujoco>"""


@pytest.mark.parametrize("size, mass, attr", [("0.1 0.1 1e30", "1", "size"), ("0.1 0.1 0.1", "1e300", "mass"),
                                              ("0.1 0.1 0.1", "-2e10", "mass")])
def test_values_beyond_float32_range_are_rejected(size, mass, attr):
    with pytest.raises(MJCFError, match=rf"box.xml:5: .*attribute '{attr}': .*out of range"):
        load_mjcf_string(BOX.format(size=size, mass=mass), source="box.xml")


def test_large_but_sane_values_load():
    m = load_mjcf_string(BOX.format(size="0.1 0.1 0.1", mass="1e4"), source="box.xml")
    assert m.body_mass[0] == pytest.approx(1e4)
