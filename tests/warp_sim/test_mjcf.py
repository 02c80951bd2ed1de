"""warp_sim.mjcf against MuJoCo's compiler (the oracle): every Model field, default-class
semantics, orientation and inertia rules, limits, actuators, and the error/warning contract
(messages name file, line and attribute)."""

import pathlib
import re
import warnings

import mujoco
import numpy as np
import pytest

from warp_sim.mjcf import MJCFError, MJCFWarning, load_mjcf, load_mjcf_string
from warp_sim.model import GEOM_CAPSULE, JOINT_BALL, JOINT_FREE, Model

# paths from this file, not `from conftest import`: several conftest.py files exist in tests/
TESTS = pathlib.Path(__file__).resolve().parents[1]
ASSETS = TESTS / "assets"
HUMANOID_XML = TESTS.parent / "warp_sim" / "assets" / "smpl_humanoid.xml"
RTOL, ATOL = 1e-6, 1e-9  # the loader is float64 end to end
ASSET_FILES = [ASSETS / "hinge_chain.xml", ASSETS / "ball_chain.xml"]


def xyzw(q):
    q = np.asarray(q, float)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def rotmat(q_xyzw):
    x, y, z, w = q_xyzw
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def close(a, b, what):
    np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=RTOL, atol=ATOL,
                               err_msg=what)


def assert_quat_close(ours_xyzw, mj_wxyz, what):
    ours, ref = np.asarray(ours_xyzw, float).reshape(-1, 4), xyzw(mj_wxyz).reshape(-1, 4)
    err = np.minimum(np.abs(ours - ref).max(1), np.abs(ours + ref).max(1))  # q == -q
    assert err.size == 0 or err.max() < 1e-9, f"{what}: quaternion error {err.max():.3g}"


def inertia_tensors(iquat_xyzw, inertia):
    return np.array([rotmat(q) @ np.diag(d) @ rotmat(q).T for q, d in zip(iquat_xyzw, inertia)])


def mj_qpos0_xyzw(mj):
    q = mj.qpos0.copy()
    for j in range(mj.njnt):
        a = mj.jnt_qposadr[j]
        if mj.jnt_type[j] == JOINT_FREE:
            q[a + 3:a + 7] = xyzw(q[a + 3:a + 7])
        elif mj.jnt_type[j] == JOINT_BALL:
            q[a:a + 4] = xyzw(q[a:a + 4])
    return q


def assert_matches_mujoco(m: Model, mj: mujoco.MjModel):
    """Every Model field against the compiled mjModel (MuJoCo body b + 1 == our body b)."""
    assert (m.nbody, m.njnt, m.nq, m.nv, m.ngeom, m.nu) == (
        mj.nbody - 1, mj.njnt, mj.nq, mj.nv, mj.ngeom, mj.nu)
    names = lambda t, n: [mujoco.mj_id2name(mj, t, i) or "" for i in range(n)]  # noqa: E731
    assert m.body_name == names(mujoco.mjtObj.mjOBJ_BODY, mj.nbody)[1:]
    assert m.jnt_name == names(mujoco.mjtObj.mjOBJ_JOINT, mj.njnt)
    assert m.geom_name == names(mujoco.mjtObj.mjOBJ_GEOM, mj.ngeom)
    assert m.actuator_name == names(mujoco.mjtObj.mjOBJ_ACTUATOR, mj.nu)
    # options
    close(m.gravity, mj.opt.gravity, "gravity")
    close(m.timestep, mj.opt.timestep, "timestep")
    # bodies
    np.testing.assert_array_equal(m.body_parent, mj.body_parentid[1:] - 1)
    close(m.body_offset_pos, mj.body_pos[1:], "body_offset_pos")
    assert_quat_close(m.body_offset_quat, mj.body_quat[1:], "body_offset_quat")
    close(m.body_mass, mj.body_mass[1:], "body_mass")
    close(m.body_ipos, mj.body_ipos[1:], "body_ipos")
    # principal frames are ambiguous for equal moments: compare the tensor in the body frame
    close(inertia_tensors(m.body_iquat, m.body_inertia),
          inertia_tensors(xyzw(mj.body_iquat[1:]), mj.body_inertia[1:]), "body inertia tensor")
    # the moments themselves, in MuJoCo's order (a single geom keeps its own axis order)
    close(m.body_inertia, mj.body_inertia[1:], "body_inertia")
    np.testing.assert_array_equal(m.body_jnt_num, mj.body_jntnum[1:])
    np.testing.assert_array_equal(m.body_jnt_adr, np.where(mj.body_jntnum[1:] > 0, mj.body_jntadr[1:], mj.njnt))
    np.testing.assert_array_equal(m.body_dof_num, mj.body_dofnum[1:])
    np.testing.assert_array_equal(m.body_dof_adr, np.where(mj.body_dofnum[1:] > 0, mj.body_dofadr[1:], mj.nv))
    # joints and dofs
    np.testing.assert_array_equal(m.jnt_type, mj.jnt_type)
    np.testing.assert_array_equal(m.jnt_body, mj.jnt_bodyid - 1)
    np.testing.assert_array_equal(m.jnt_qpos_adr, mj.jnt_qposadr)
    np.testing.assert_array_equal(m.jnt_dof_adr, mj.jnt_dofadr)
    close(m.jnt_pos, mj.jnt_pos, "jnt_pos")
    close(m.jnt_axis, mj.jnt_axis, "jnt_axis")
    np.testing.assert_array_equal(m.jnt_limited, mj.jnt_limited.astype(bool))
    close(m.jnt_range, mj.jnt_range, "jnt_range")
    close(m.jnt_stiffness, mj.jnt_stiffness, "jnt_stiffness")
    hinge_slide = np.isin(mj.jnt_type, [mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE])
    close(m.jnt_springref[hinge_slide], mj.qpos_spring[mj.jnt_qposadr[hinge_slide]], "springref")
    np.testing.assert_array_equal(m.dof_jnt, mj.dof_jntid)
    np.testing.assert_array_equal(m.dof_body, mj.dof_bodyid - 1)
    close(m.dof_damping, mj.dof_damping, "dof_damping")
    close(m.dof_armature, mj.dof_armature, "dof_armature")
    close(m.qpos0, mj_qpos0_xyzw(mj), "qpos0")
    # geoms
    np.testing.assert_array_equal(m.geom_type, mj.geom_type)
    np.testing.assert_array_equal(m.geom_body, mj.geom_bodyid - 1)
    for g in range(m.ngeom):
        used = {2: 1, 3: 2}.get(int(mj.geom_type[g]), 3)  # sphere r; capsule r, half-length
        close(m.geom_size[g, :used], mj.geom_size[g, :used], f"geom_size {g}")
        assert np.all(m.geom_size[g, used:] == 0), "unused geom_size entries are 0"
        if m.geom_type[g] == GEOM_CAPSULE:
            # the roll about a capsule's axis is arbitrary: compare axis (up to sign) and endpoints
            a_ours = rotmat(m.geom_quat[g])[:, 2]
            a_ref = rotmat(xyzw(mj.geom_quat[g]))[:, 2]
            assert min(np.abs(a_ours - a_ref).max(), np.abs(a_ours + a_ref).max()) < 1e-9
            h = mj.geom_size[g, 1]
            ends_ours = sorted(map(tuple, [m.geom_pos[g] + h * a_ours, m.geom_pos[g] - h * a_ours]))
            ends_ref = sorted(map(tuple, [mj.geom_pos[g] + h * a_ref, mj.geom_pos[g] - h * a_ref]))
            close(ends_ours, ends_ref, f"capsule {g} endpoints")
        else:
            close(m.geom_pos[g], mj.geom_pos[g], f"geom_pos {g}")
            assert_quat_close(m.geom_quat[g], mj.geom_quat[g], f"geom_quat {g}")
    close(m.geom_friction, mj.geom_friction, "geom_friction")
    np.testing.assert_array_equal(m.geom_contype, mj.geom_contype)
    np.testing.assert_array_equal(m.geom_conaffinity, mj.geom_conaffinity)
    close(m.geom_rgba, mj.geom_rgba, "geom_rgba")
    # actuators: position = gain kp, bias (0, -kp, -kv); motor = gain 1, no bias
    position = mj.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE
    np.testing.assert_array_equal(m.actuator_type, position.astype(int))
    np.testing.assert_array_equal(m.actuator_dof, mj.jnt_dofadr[mj.actuator_trnid[:, 0]])
    close(m.actuator_gear, mj.actuator_gear[:, 0], "actuator_gear")
    close(m.actuator_kp, np.where(position, mj.actuator_gainprm[:, 0], 0), "actuator_kp")
    close(m.actuator_kv, np.where(position, -mj.actuator_biasprm[:, 2], 0), "actuator_kv")
    close(np.where(position, -m.actuator_kp, 0), np.where(position, mj.actuator_biasprm[:, 1], 0), "bias kp")
    close(mj.actuator_gainprm[~position, 0], np.ones((~position).sum()), "motor gain")
    np.testing.assert_array_equal(m.actuator_ctrllimited, mj.actuator_ctrllimited.astype(bool))
    close(m.actuator_ctrlrange, mj.actuator_ctrlrange, "actuator_ctrlrange")
    np.testing.assert_array_equal(m.actuator_forcelimited, mj.actuator_forcelimited.astype(bool))
    close(m.actuator_forcerange, mj.actuator_forcerange, "actuator_forcerange")
    # contact excludes: MuJoCo's signature is (body1 << 16) + body2 with body1 <= body2
    ref = [((s >> 16) - 1, (s & 0xFFFF) - 1) for s in mj.exclude_signature]
    assert [tuple(p) for p in m.exclude_pairs.tolist()] == ref


def both_from_string(xml: str):
    return load_mjcf_string(xml), mujoco.MjModel.from_xml_string(xml)


# ------------------------------------------------------------------------------------------------
# the shared test models
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("path", ASSET_FILES + [HUMANOID_XML], ids=lambda p: p.stem)
def test_model_files_match_mujoco(path):
    m = load_mjcf(path)
    assert m.source == str(path)
    assert_matches_mujoco(m, mujoco.MjModel.from_xml_path(str(path)))


@pytest.mark.parametrize("path", ASSET_FILES, ids=lambda p: p.stem)
def test_test_models_are_fit_for_dynamics_parity(path):
    """The contract the dynamics tests rely on: no collisions between bodies, plausible masses,
    no active joint limits."""
    m = load_mjcf(path)
    moving = m.geom_body >= 0
    assert np.all(m.geom_contype[moving] == 0) and np.all(m.geom_conaffinity[moving] == 0)
    assert np.all((m.body_mass >= 0.1) & (m.body_mass <= 5.0)), m.body_mass
    assert not m.jnt_limited.any()
    assert m.nu >= 2 and set(m.actuator_type.tolist()) == {0, 1}


def test_hinge_chain_exercises_the_features_it_is_meant_to():
    m = load_mjcf(ASSETS / "hinge_chain.xml")
    assert m.body_parent.tolist() == [-1, 0, 1, 2, 3]
    assert m.geom_name[0] == "floor" and m.geom_body[0] == -1  # world geoms come first
    assert np.all(np.linalg.norm(m.jnt_pos, axis=1) > 0)  # every hinge has an anchor offset
    assert (m.jnt_stiffness > 0).all() and (m.dof_damping > 0).all() and (m.dof_armature > 0).all()
    # nested classes: link3/link5 are 'heavy' (armature 0.02, springref 10 deg); hinge4 picks
    # class 'link' over the inherited childclass
    assert m.dof_armature.tolist() == pytest.approx([0.01, 0.01, 0.02, 0.01, 0.02])
    assert m.jnt_springref.tolist() == pytest.approx([0, 0, np.radians(10), 0, np.radians(10)])
    # the position actuator inherits gear 2 and the ctrlrange default of <motor> in 'main'
    p3 = m.actuator_index("p3")
    assert (m.actuator_kp[p3], m.actuator_kv[p3], m.actuator_gear[p3]) == (20, 1.5, 2)
    assert m.actuator_ctrlrange[p3].tolist() == [-1.5, 1.5] and m.actuator_forcelimited[p3]


def test_ball_chain_exercises_the_features_it_is_meant_to():
    m = load_mjcf(ASSETS / "ball_chain.xml")
    assert m.jnt_type.tolist() == [JOINT_FREE, JOINT_BALL, 3, JOINT_BALL, 3, JOINT_BALL]
    root = m.jnt_qpos_adr[0]
    assert m.qpos0[root:root + 3].tolist() == [0.1, -0.2, 1.5]
    np.testing.assert_allclose(m.qpos0[root + 3:root + 7], m.body_offset_quat[0], atol=1e-15)
    shoulder = m.jnt_qpos_adr[m.joint_index("shoulder")]
    assert m.qpos0[shoulder:shoulder + 4].tolist() == [0, 0, 0, 1]  # identity, xyzw
    hand = m.body_index("hand")
    assert m.body_dof_num[hand] == 0 and m.body_jnt_adr[hand] == m.njnt and m.body_dof_adr[hand] == m.nv
    # forearm: explicit fullinertia, so its capsule does not add mass
    assert m.body_mass[m.body_index("forearm")] == 0.8
    assert m.exclude_pairs.tolist() == [[0, 4], [1, 3]]


def test_model_constructed_without_exclude_pairs_gets_an_empty_array():
    from oracle import model_from_mujoco

    m = model_from_mujoco(mujoco.MjModel.from_xml_path(str(ASSETS / "hinge_chain.xml")))
    assert m.exclude_pairs.shape == (0, 2) and m.exclude_pairs.dtype == np.int32
    m.validate()


# ------------------------------------------------------------------------------------------------
# compiler semantics on small models
# ------------------------------------------------------------------------------------------------

DEFAULTS_XML = """
<mujoco>
  <default>
    <joint damping="1" armature="0.1" axis="1 0 0"/>
    <geom density="500" friction="0.7 0.01 0.001" size="0.1 0.2 0.3" euler="0 0 90"/>
    <motor gear="3" ctrlrange="-2 2"/>
    <default class="A">
      <joint damping="2" stiffness="4"/>
      <geom type="box" friction="0.9" quat="1 0 0 0"/>
      <position kp="5" kv="2"/>
      <default class="B">
        <joint armature="0.3" axis="0 1 0"/>
        <geom size="0.05" rgba="1 0 0 1"/>
        <motor forcerange="-1 1"/>
        <default class="C">
          <position kp="7"/>
          <geom type="capsule" size="0.02 0.1"/>
        </default>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="b0" childclass="A">
      <joint name="j0"/>
      <geom name="g0"/>
      <body name="b1" pos="0 0 -0.5">
        <joint name="j1" class="B" damping="5"/>
        <geom name="g1" class="B" axisangle="0 0 1 45"/>
        <body name="b2" pos="0 0 -0.5" childclass="C">
          <joint name="j2"/>
          <geom name="g2"/>
          <geom name="g3" class="main" type="sphere"/>
        </body>
      </body>
    </body>
    <body name="b3" pos="1 0 0">
      <joint name="j3"/>
      <geom name="g4" type="sphere"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="a0" joint="j0"/>
    <position name="a1" joint="j1" class="A"/>
    <position name="a2" joint="j2" class="C"/>
    <motor name="a3" joint="j3" class="C"/>
    <general name="a4" joint="j3" class="A"/>
  </actuator>
</mujoco>
"""


def test_default_classes_childclass_and_overrides_match_mujoco():
    m, mj = both_from_string(DEFAULTS_XML)
    assert_matches_mujoco(m, mj)
    # spot checks of the inheritance rules themselves (MuJoCo agrees, see above)
    assert m.dof_damping.tolist() == [2, 5, 2, 1]  # class A, element override, childclass C, main
    assert m.jnt_stiffness.tolist() == [4, 4, 4, 0]
    a2 = m.actuator_index("a2")
    assert (m.actuator_kp[a2], m.actuator_kv[a2], m.actuator_gear[a2]) == (7, 2, 3)  # kv from A
    assert m.actuator_type[m.actuator_index("a4")] == 1  # <general> built on A's position default
    np.testing.assert_allclose(m.geom_friction[m.geom_index("g2")], [0.9, 0.01, 0.001])  # partial


@pytest.mark.parametrize("seq", ["xyz", "XYZ", "zyx", "ZYX", "xZy", "yxz"])
@pytest.mark.parametrize("angle", ["degree", "radian"])
def test_orientations_match_mujoco(seq, angle):
    a = "30 -50 120" if angle == "degree" else "0.5 -0.9 2.1"
    xml = f"""
    <mujoco><compiler angle="{angle}" eulerseq="{seq}"/><worldbody>
      <body euler="{a}"><joint/><geom size="0.1"/>
        <body axisangle="1 -2 0.5 {a.split()[2]}"><joint/><geom type="box" size=".1 .2 .3" euler="{a}"/>
          <body xyaxes="1 0.2 0 -0.3 1 0.4"><joint/><geom size="0.1" zaxis="0 0 -1"/>
            <body zaxis="0.3 -1 0.2"><joint/><geom type="box" size=".1 .1 .2" quat="2 0.1 0 -1"/>
              <body quat="0 0 0 3"><joint/><geom type="box" size=".1 .1 .2" zaxis="1 0 0"/></body>
            </body>
          </body>
        </body>
      </body>
    </worldbody></mujoco>"""
    m, mj = both_from_string(xml)
    assert_matches_mujoco(m, mj)


INERTIA_CASES = {
    "single_rotated_box_keeps_geom_frame":
        '<body><joint/><geom type="box" size=".3 .2 .1" pos="1 2 3" euler="10 20 30"/></body>',
    "several_geoms_combined":
        '<body><joint/><geom type="box" size=".1 .2 .3" euler="10 20 30" pos="1 2 3"/>'
        '<geom size=".1" pos="0 0 1"/><geom type="capsule" fromto="0 0 0 .3 .1 .4" size=".05"/></body>',
    "capsule_mass_attribute":
        '<body><joint/><geom type="capsule" size=".1 .2" mass="2"/>'
        '<geom size=".05" pos=".3 0 0" mass=".5"/></body>',
    "zero_mass_geoms_do_not_count":
        '<body><joint/><geom size=".1" pos="1 0 0" mass="0"/><geom size=".1" pos="0 1 0" density="0"/>'
        '<geom type="box" size=".3 .2 .1" pos="0 0 1" euler="10 0 0"/></body>',
    "inertial_overrides_geoms":
        '<body><joint/><inertial pos="0 0 .1" mass="2" diaginertia=".1 .2 .25" euler="0 30 0"/>'
        '<geom size=".3"/></body>',
    "fullinertia":
        '<body><joint/><inertial pos=".1 0 0" mass="1" fullinertia="2 2.5 3 0.1 0.2 0.3"/></body>',
    "massless_static_body_copies_body_frame":
        '<body pos="1 2 3" euler="0 0 90"><body pos="0 1 0"><joint/><geom size=".1"/></body></body>',
    "welded_child_carries_mass":
        '<body><joint/><body pos="0 0 1"><geom size=".1"/></body></body>',
    "geoms_in_static_bodies":
        '<body pos="0 0 1"><geom type="plane" size="1 1 .1"/><geom size=".2"/></body>',
    "static_body_with_massless_geom":
        '<body pos="1 2 3" euler="0 90 0"><geom type="plane" size="1 1 .1" pos="0 1 0"/></body>',
    "box_fromto":
        '<body><joint/><geom type="box" fromto="0 0 0 .3 .1 .4" size=".05 .07"/>'
        '<geom type="box" fromto="0 0 .4 0 0 0" size=".02"/></body>',
}


@pytest.mark.parametrize("case", list(INERTIA_CASES))
def test_inertia_rules_match_mujoco(case):
    m, mj = both_from_string(f"<mujoco><worldbody>{INERTIA_CASES[case]}</worldbody></mujoco>")
    assert_matches_mujoco(m, mj)


@pytest.mark.parametrize("compiler", [
    'inertiafromgeom="true"', 'inertiafromgeom="false"', 'boundmass="2" boundinertia="0.5"',
    'inertiagrouprange="1 3"', 'balanceinertia="true"'])
def test_inertia_compiler_options_match_mujoco(compiler):
    # with inertiafromgeom="false" the geom-only body would be massless (MuJoCo rejects that)
    extra = '<inertial pos="0 0 0" mass=".5" diaginertia=".01 .01 .01"/>' if "false" in compiler else ""
    xml = f"""<mujoco><compiler {compiler}/><worldbody>
      <body><joint/><inertial pos="0 0 .1" mass="1" diaginertia="1 1 1.5"/>
        <geom size=".1" group="2" pos=".2 0 0"/><geom type="box" size=".1 .2 .3" group="0"/></body>
      <body pos="1 0 0"><joint/>{extra}<geom size=".1" group="1"/><geom size=".2" group="4" pos="0 0 .5"/></body>
    </worldbody></mujoco>"""
    m, mj = both_from_string(xml)
    assert_matches_mujoco(m, mj)


def test_joint_limits_and_units_match_mujoco():
    xml = """<mujoco><worldbody>
      <body><joint name="h1" range="-90 45"/><joint name="h2" range="-90 45" limited="false"/>
        <joint name="h3" range="30 -90"/><joint name="h4" springref="30" stiffness="2"/><geom size=".1"/>
        <body><joint name="b1" type="ball" range="0 60"/><geom size=".1"/>
          <body><joint name="s1" type="slide" range="-0.5 0.5" springref="0.2" stiffness="3" axis="0 2 0"/><geom size=".1"/></body>
        </body>
      </body>
    </worldbody></mujoco>"""
    m, mj = both_from_string(xml)
    assert_matches_mujoco(m, mj)
    assert m.jnt_limited.tolist() == [True, False, False, False, True, True]
    np.testing.assert_allclose(m.jnt_range[0], np.radians([-90, 45]))
    np.testing.assert_allclose(m.jnt_range[1], [-90, 45])  # unlimited ranges stay raw, as in MuJoCo


def test_actuator_limits_and_general_actuators_match_mujoco():
    xml = """<mujoco><worldbody><body><joint name="j"/><geom size=".1"/></body></worldbody>
      <actuator>
        <motor joint="j" ctrlrange="1 -1"/>
        <motor joint="j" forcerange="-3 3" ctrllimited="false" ctrlrange="-1 1"/>
        <position joint="j" kp="10" kv="1" gear="-2" forcelimited="true" forcerange="-5 5"/>
        <general joint="j"/>
        <general joint="j" biastype="affine" gainprm="4" biasprm="0 -4 -0.5"/>
      </actuator></mujoco>"""
    m, mj = both_from_string(xml)
    assert_matches_mujoco(m, mj)
    assert m.actuator_type.tolist() == [0, 0, 1, 0, 1]


def test_exclude_pairs_match_mujoco_order():
    xml = """<mujoco><worldbody>
      <body name="a"><joint/><geom size=".1"/><body name="b"><joint/><geom size=".1"/></body></body>
      <body name="c"><joint/><geom size=".1"/></body></worldbody>
      <contact><exclude body1="c" body2="a"/><exclude body1="b" body2="world"/></contact></mujoco>"""
    m, mj = both_from_string(xml)
    assert_matches_mujoco(m, mj)
    assert m.exclude_pairs.tolist() == [[-1, 1], [0, 2]]


# ------------------------------------------------------------------------------------------------
# errors name file, line and attribute
# ------------------------------------------------------------------------------------------------


def _xml(body_lines: list[str], head: str = "", tail: str = "") -> str:
    # line 1: <mujoco>, line 2: head, line 3: <worldbody>, lines 4..: body_lines
    return "\n".join(["<mujoco>", head, "<worldbody>", *body_lines, "</worldbody>", tail, "</mujoco>"])


GOOD_BODY = ['<body name="b">', '<joint name="j"/>', '<geom size="0.1"/>', '</body>']

ERROR_CASES = {
    # name: (xml, line, attribute or None, words that must appear)
    "unknown_attribute": (_xml(['<body>', '<joint/>', '<geom size="0.1" colour="red"/>', '</body>']),
                          6, "colour", ["unknown attribute"]),
    "bad_number_count": (_xml(['<body pos="1 2">', '<joint/>', '<geom size="0.1"/>', '</body>']),
                         4, "pos", ["expected 3"]),
    "not_a_number": (_xml(['<body>', '<joint/>', '<geom size="abc"/>', '</body>']),
                     6, "size", ["abc"]),
    "unknown_joint_type": (_xml(['<body>', '<joint type="spiral"/>', '<geom size="0.1"/>', '</body>']),
                           5, "type", ["spiral"]),
    "actuator_on_missing_joint": (_xml(GOOD_BODY, tail='<actuator>\n<motor joint="nope"/>\n</actuator>'),
                                  10, "joint", ["nope"]),
    "unknown_element": (_xml(['<body>', '<joint/>', '<widget/>', '<geom size="0.1"/>', '</body>']),
                        6, None, ["widget"]),
    "compiler_coordinate_global": (_xml(GOOD_BODY, head='<compiler coordinate="global"/>'),
                                   2, "coordinate", ["global"]),
    "joint_ref_nonzero": (_xml(['<body>', '<joint ref="10"/>', '<geom size="0.1"/>', '</body>']),
                          5, "ref", ["ref=0"]),
    "duplicate_body_name": (_xml(GOOD_BODY + ['<body name="b">', '<joint/>', '<geom size="0.1"/>', '</body>']),
                            8, "name", ["duplicate", "line 4"]),
    "mesh_geom": (_xml(['<body>', '<joint/>', '<geom type="mesh" mesh="m"/>', '</body>']),
                  6, "mesh", ["mesh"]),
    "cylinder_geom": (_xml(['<body>', '<joint/>', '<geom type="cylinder" size=".1 .1"/>', '</body>']),
                      6, "type", ["cylinder"]),
    "mesh_asset": (_xml(GOOD_BODY, head='<asset><mesh name="m" file="m.stl"/></asset>'),
                   2, None, ["mesh"]),
    "include": (_xml(GOOD_BODY, tail='<include file="other.xml"/>'), 9, None, ["include"]),
    "tendon": (_xml(GOOD_BODY, tail='<tendon/>'), 9, None, ["tendon"]),
    "multiple_orientations": (_xml(['<body euler="0 0 1" quat="1 0 0 0">', '<joint/>', '<geom size="0.1"/>', '</body>']),
                              4, "quat", ["orientation"]),
    "zero_mass_moving_body": (_xml(['<body name="m">', '<joint/>', '</body>']), 4, None, ["mass"]),
    "nested_free_joint": (_xml(['<body>', '<joint/>', '<geom size="0.1"/>', '<body>', '<freejoint/>',
                                '<geom size="0.1"/>', '</body>', '</body>']), 8, None, ["free joint"]),
    "world_joint": (_xml(['<joint/>']), 4, None, ["world"]),
    "limited_bad_range": (_xml(['<body>', '<joint limited="true" range="10 -10"/>', '<geom size="0.1"/>', '</body>']),
                          5, "range", ["range[0]"]),
    "autolimits_false_needs_limited": (_xml(['<body>', '<joint range="-10 10"/>', '<geom size="0.1"/>', '</body>'],
                                            head='<compiler autolimits="false"/>'), 5, "range", ["limited"]),
    "capsule_without_length": (_xml(['<body>', '<joint/>', '<geom type="capsule" size="0.1"/>', '</body>']),
                               6, "size", ["half-length"]),
    "plane_in_moving_body": (_xml(['<body>', '<joint/>', '<geom size=".1"/>', '<geom type="plane" size="1 1 1"/>', '</body>']),
                             7, "type", ["plane"]),
    "unknown_class": (_xml(['<body>', '<joint class="nope"/>', '<geom size="0.1"/>', '</body>']),
                      5, "class", ["nope"]),
    "ball_actuator": (_xml(['<body>', '<joint name="j" type="ball"/>', '<geom size="0.1"/>', '</body>'],
                           tail='<actuator>\n<motor joint="j"/>\n</actuator>'), 10, "joint", ["ball"]),
    "general_with_dynamics": (_xml(GOOD_BODY, tail='<actuator>\n<general joint="j" dyntype="filter"/>\n</actuator>'),
                              10, "dyntype", ["filter"]),
    "frictionloss": (_xml(['<body>', '<joint frictionloss="0.5"/>', '<geom size="0.1"/>', '</body>']),
                     5, "frictionloss", ["not supported"]),
    "ball_stiffness": (_xml(['<body>', '<joint type="ball" stiffness="2"/>', '<geom size="0.1"/>', '</body>']),
                       5, "stiffness", ["ball"]),
    "contact_disabled_flag": (_xml(GOOD_BODY, head='<option><flag contact="disable"/></option>'),
                              2, "contact", ["physics"]),
    "inertia_triangle": (_xml(['<body>', '<joint/>', '<inertial pos="0 0 0" mass="1" diaginertia="1 1 3"/>', '</body>']),
                         6, None, ["triangle"]),
    "exclude_missing_body": (_xml(GOOD_BODY, tail='<contact>\n<exclude body1="b" body2="zz"/>\n</contact>'),
                             10, "body2", ["zz"]),
}


@pytest.mark.parametrize("case", list(ERROR_CASES))
def test_errors_name_file_line_and_attribute(case, tmp_path):
    xml, line, attr, words = ERROR_CASES[case]
    path = tmp_path / f"{case}.xml"
    path.write_text(xml)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MJCFWarning)
        with pytest.raises(MJCFError) as info:
            load_mjcf(path)
    msg = str(info.value)
    assert isinstance(info.value, ValueError)
    assert msg.startswith(f"{path}:{line}: "), msg
    if attr is not None:
        assert f"attribute '{attr}'" in msg, msg
    for w in words:
        assert w.lower() in msg.lower(), msg


def test_mujoco_also_rejects_the_malformed_models():
    """Sanity of the error cases: MuJoCo refuses the ones it considers invalid too, so our
    errors are not stricter than needed there (the rest are unsupported features)."""
    for case in ["bad_number_count", "not_a_number", "unknown_joint_type", "actuator_on_missing_joint",
                 "unknown_element", "duplicate_body_name", "multiple_orientations", "zero_mass_moving_body",
                 "nested_free_joint", "limited_bad_range", "autolimits_false_needs_limited",
                 "capsule_without_length", "plane_in_moving_body", "unknown_class", "inertia_triangle",
                 "exclude_missing_body"]:
        with pytest.raises(ValueError):
            mujoco.MjModel.from_xml_string(ERROR_CASES[case][0])


def test_error_from_a_default_class_names_the_default_line(tmp_path):
    xml = _xml(['<body>', '<joint/>', '<geom size="0.1"/>', '</body>'],
               head='<default><joint frictionloss="1"/></default>')
    path = tmp_path / "m.xml"
    path.write_text(xml)
    with pytest.raises(MJCFError, match=rf"^{re.escape(str(path))}:2: .*'frictionloss'.*line 5"):
        load_mjcf(path)


def test_xml_syntax_error_names_the_line():
    with pytest.raises(MJCFError, match=r"^<string>:3: XML syntax error"):
        load_mjcf_string("<mujoco>\n<worldbody>\n<body></worldbody>\n</mujoco>")


def test_string_source_is_used_in_messages():
    with pytest.raises(MJCFError, match=r"^robot\.xml:1: "):
        load_mjcf_string('<mujoco foo="1"/>', source="robot.xml")


def test_missing_file_is_an_mjcf_error(tmp_path):
    with pytest.raises(MJCFError, match="cannot read"):
        load_mjcf(tmp_path / "absent.xml")


# ------------------------------------------------------------------------------------------------
# ignored elements and attributes warn once, and do not change the model
# ------------------------------------------------------------------------------------------------


def test_harmless_elements_warn_once_and_are_ignored(tmp_path):
    extras = _xml(['<body name="b">', '<joint name="j"/>', '<geom size="0.1" condim="1" group="2" material="x"/>',
                   '<site name="s1"/>', '<site name="s2"/>', '</body>'],
                  head='<visual/><statistic extent="2"/><asset><texture name="t" type="2d" builtin="checker" '
                       'width="8" height="8"/></asset>',
                  tail='<sensor><jointpos joint="j"/></sensor>')
    path = tmp_path / "extras.xml"
    path.write_text(extras)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = load_mjcf(path)
    msgs = [str(w.message) for w in caught if issubclass(w.category, MJCFWarning)]
    assert sum("<site>" in s for s in msgs) == 1, msgs  # two sites, one warning
    assert any(s.startswith(f"{path}:7:") and "<site>" in s for s in msgs), msgs
    assert any("'condim'" in s and s.startswith(f"{path}:6:") for s in msgs), msgs
    assert any("<sensor>" in s for s in msgs) and any("<visual>" in s for s in msgs)
    assert not any("group" in s or "material" in s for s in msgs)  # pure rendering: silent
    plain = load_mjcf_string(_xml(['<body name="b">', '<joint name="j"/>', '<geom size="0.1"/>', '</body>']))
    for f in ("body_mass", "body_inertia", "geom_size", "geom_friction", "jnt_axis"):
        np.testing.assert_array_equal(getattr(m, f), getattr(plain, f))


def test_assets_load_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error", MJCFWarning)
        for path in ASSET_FILES:
            load_mjcf(path)


def test_loader_package_entry_point():
    import warp_sim

    m = warp_sim.load_mjcf(pathlib.Path(ASSETS / "hinge_chain.xml"))
    assert isinstance(m, Model) and m.name == "hinge_chain"
