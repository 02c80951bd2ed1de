"""Contact scenarios of the contact issue, with stated tolerances (CPU)."""

import mujoco
import numpy as np
import pytest
import torch

from oracle import ASSETS, HUMANOID_XML, load_ours
from warp_sim import Simulator
from warp_sim.terrain import stairs

DT = 1.0 / 120.0
G = 9.81


def _max_active_depth(sim, w=0):
    n = int(sim.contact_count[w])
    if n == 0:
        return 0.0
    depth = sim.contact_depth[w, :n]
    active = sim.contact_mode[w, :n] > 0
    return float(depth[active].max()) if bool(active.any()) else 0.0


def test_pd_humanoid_stands_10s():
    model = load_ours(HUMANOID_XML)
    sim = Simulator(model, 1, device="cpu", dt=DT, substeps=4)
    sim.ctrl.zero_()  # hold the rest pose
    root0 = sim.qpos[0, :3].clone()
    max_pen = 0.0
    for _ in range(300):  # 10 s at 30 Hz control
        sim.step()
        max_pen = max(max_pen, _max_active_depth(sim))
    assert torch.isfinite(sim.qpos).all() and sim.diverged.sum() == 0
    assert max_pen < 0.01, f"max penetration {max_pen * 100:.2f} cm"
    drift = torch.linalg.norm(sim.qpos[0, :3] - root0).item()
    assert drift < 0.02, f"root drift {drift * 100:.2f} cm"
    # the ground carries the weight
    weight = model.total_mass * G
    assert abs(sim.body_contact_force[0, :, 2].sum().item() - weight) < 0.02 * weight


def _energy(model, sim, w=0):
    """Potential + kinetic energy from body COMs and velocities (host reference)."""
    com = sim.body_com[w].numpy().astype(np.float64)
    pos = sim.body_pos[w].numpy()
    omega = sim.body_ang_vel[w].numpy()
    v_com = sim.body_lin_vel[w].numpy() + np.cross(omega, com - pos)
    e = 0.0
    quat = sim.body_quat[w].numpy()
    for b in range(model.nbody):
        m = model.body_mass[b]
        x, y, z, qw = quat[b]
        rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - qw * z), 2 * (x * z + qw * y)],
                        [2 * (x * y + qw * z), 1 - 2 * (x * x + z * z), 2 * (y * z - qw * x)],
                        [2 * (x * z - qw * y), 2 * (y * z + qw * x), 1 - 2 * (x * x + y * y)]])
        xi, yi, zi, wi = model.body_iquat[b]
        rot_i = np.array([[1 - 2 * (yi * yi + zi * zi), 2 * (xi * yi - wi * zi), 2 * (xi * zi + wi * yi)],
                          [2 * (xi * yi + wi * zi), 1 - 2 * (xi * xi + zi * zi), 2 * (yi * zi - wi * xi)],
                          [2 * (xi * zi - wi * yi), 2 * (yi * zi + wi * xi), 1 - 2 * (xi * xi + yi * yi)]])
        r = rot @ rot_i
        inertia = r @ np.diag(model.body_inertia[b]) @ r.T
        e += m * G * com[b, 2] + 0.5 * m * v_com[b] @ v_com[b] + 0.5 * omega[b] @ inertia @ omega[b]
    return e


def test_ragdoll_drop_comes_to_rest():
    # Zero PD stiffness with a light passive damping of 2 N m s/rad (PD kd is 30-100): a fully undamped limp
    # chain of 3-hinge joints passes through gimbal lock and its joint rates diverge
    # (docs/contact.md), which is a property of the coordinates, not of the contact.
    model = load_ours(HUMANOID_XML)
    model.actuator_kp[:] = 0.0
    model.actuator_kv[:] = 2.0
    sim = Simulator(model, 1, device="cpu", dt=DT, substeps=4)
    q = torch.tensor(model.qpos0, dtype=torch.float32)
    q[2] += 1.0
    sim.reset([0], q[None])
    e0 = _energy(model, sim)
    max_pen, energies = 0.0, []
    for _ in range(90):  # 3 s
        sim.step()
        max_pen = max(max_pen, _max_active_depth(sim))
        energies.append(_energy(model, sim))
    assert torch.isfinite(sim.qpos).all() and sim.diverged.sum() == 0
    assert max_pen < 0.03, f"max penetration {max_pen * 100:.2f} cm"
    assert max(energies) <= e0 + 1e-3 * abs(e0), "no energy gain"
    # at rest: every body slower than 10 cm/s over the next 0.5 s
    speeds = []
    for _ in range(15):
        sim.step()
        speeds.append(sim.body_lin_vel[0].norm(dim=-1).max().item())
    assert max(speeds) < 0.1, f"still moving at {max(speeds):.3f} m/s"


def test_box_sliding_decelerates_at_mu_g():
    model = load_ours(ASSETS / "contact_box.xml")
    mu = 1.0  # MuJoCo rule: max of the two geoms' friction (floor 1.0, box 0.5)
    sim = Simulator(model, 1, device="cpu", dt=DT, substeps=1)
    q = torch.tensor(model.qpos0, dtype=torch.float32)
    v = torch.zeros(model.nv)
    v[0] = 4.0
    sim.reset([0], q[None], v[None])
    for _ in range(3):  # let the contact settle
        sim.step()
    v_start = sim.qvel[0, 0].item()
    n = 24  # 0.2 s, the box keeps sliding
    for _ in range(n):
        sim.step()
    decel = (v_start - sim.qvel[0, 0].item()) / (n * DT)
    assert abs(decel - mu * G) < 0.05 * mu * G, f"deceleration {decel:.3f}, expected {mu * G:.3f}"


def test_steady_sliding_box_takes_one_solve_per_step_at_mu_g():
    """Past the launch transient a sliding box decelerates at mu g within 1 % and the friction
    predicted from the previous step's qacc is accepted by the first solve of nearly every
    step (the previous scheme took 3: a round without friction, then two re-scalings)."""
    model = load_ours(ASSETS / "contact_box.xml")
    sim = Simulator(model, 1, device="cpu", dt=DT, substeps=1)
    v = torch.zeros(model.nv)
    v[0] = 4.0
    sim.reset([0], torch.tensor(model.qpos0, dtype=torch.float32)[None], v[None])
    for _ in range(10):  # the box pitches onto its front edge and settles
        sim.step()
    v_start, solves0 = sim.qvel[0, 0].item(), sim.solve_count.sum().item()
    n = 24
    for _ in range(n):
        sim.step()
    decel = (v_start - sim.qvel[0, 0].item()) / (n * DT)
    assert sim.qvel[0, 0].item() > 0.5  # still sliding at the end
    assert abs(decel - G) < 0.01 * G, f"deceleration {decel:.4f}, expected {G:.4f}"
    solves = (sim.solve_count.sum().item() - solves0) / n
    assert solves <= 1.1, f"{solves:.2f} solves per step"


def test_ragdoll_solves_per_step_after_landing():
    """The benchmark's ragdoll (16 of its poses, kp 0, kd 2), 1-2 s after the drop, where it
    lands and settles: at most 3.0 articulated-body solves per physics step (the cap is 4; the
    previous friction scheme took 3.73 here, 2.58 is measured now with 128 contact slots, 2.60
    with 64), no divergence."""
    from eval.bench import _prepare_model, initial_state

    model = _prepare_model(load_ours(HUMANOID_XML), "ragdoll")
    q, _, _ = initial_state(model, 16, "ragdoll")
    sim = Simulator(model, 16, device="cpu", dt=DT, substeps=4)
    sim.reset(list(range(16)), torch.as_tensor(q, dtype=torch.float32))
    for _ in range(30):  # 1 s: landed (the drop takes 0.45 s)
        sim.step()
    solves0 = sim.solve_count.sum().item()
    steps = 30
    for _ in range(steps):
        sim.step()
    solves = (sim.solve_count.sum().item() - solves0) / (16 * steps * 4)
    assert sim.diverged.sum() == 0 and torch.isfinite(sim.qpos).all()
    assert solves < 3.0, f"{solves:.2f} solves per physics step"


def test_friction_warm_start_changes_only_the_cost():
    """qacc on entry only seeds the friction prediction: from the same qpos / qvel, a step with
    the previous qacc and one with qacc zeroed (a cold start: more solves) end at the same
    velocities within what the 5 % friction tolerance allows, and a step restored with its
    qacc replays bit for bit."""
    model = load_ours(ASSETS / "contact_box.xml")
    sim = Simulator(model, 1, device="cpu", dt=DT, substeps=1)
    v = torch.zeros(model.nv)
    v[0] = 2.0
    sim.reset([0], torch.tensor(model.qpos0, dtype=torch.float32)[None], v[None])
    for _ in range(12):  # sliding at ~1 m/s: a step removes 8 % of the slip
        sim.step()
    q0, v0, a0 = sim.qpos.clone(), sim.qvel.clone(), sim.qacc.clone()

    def step_from(qacc):
        sim.qpos.copy_(q0)
        sim.qvel.copy_(v0)
        sim.qacc.copy_(qacc)
        sim.kinematics()
        solves = sim.solve_count.sum().item()
        sim.step()
        return sim.qvel.clone(), sim.solve_count.sum().item() - solves

    warm, warm_solves = step_from(a0)
    again, _ = step_from(a0)
    cold, cold_solves = step_from(torch.zeros_like(a0))
    assert torch.equal(warm, again)
    assert warm_solves == 1 and cold_solves > 1
    # 5 % of the friction impulse mu g dt of one step
    assert (warm - cold).abs().max().item() < 0.05 * G * DT


def test_contact_room_is_reserved_per_pair_type():
    """A world's contact slots are reserved per pair by what that pair can write (a sphere on
    a box 1, not the 8 of a box pair): with 11 slots the crate's 4 corners and the capsule's 2
    leave room for the ball on the crate, which used to be dropped (and fell into it)."""
    from warp_sim.simulator import ContactParams

    model = load_ours(ASSETS / "contact_drop.xml")
    sim = Simulator(model, 1, device="cpu", dt=DT, substeps=4, contact_params=ContactParams(max_contacts=11))
    ball, crate = model.body_index("ball"), model.body_index("crate")
    for _ in range(60):
        sim.step()
    assert sim.check_contact_overflow(warn=False) == 0
    top = sim.body_pos[0, crate, 2].item() + 0.15
    assert abs(sim.body_pos[0, ball, 2].item() - (top + 0.06)) < 0.01


@pytest.mark.parametrize("mu,slides", [(0.5, False), (0.25, True)])
def test_box_on_slope(mu, slides):
    """20 degree slope: tan(20) = 0.36. Below the friction angle (mu 0.5) the box creeps under
    1 mm/s; above it (mu 0.25) it accelerates at g (sin - mu cos)."""
    model = load_ours(ASSETS / "contact_slope.xml")
    model.geom_friction[:, 0] = mu
    sim = Simulator(model, 1, device="cpu", dt=DT, substeps=4)
    for _ in range(30):  # 1 s to settle
        sim.step()
    p0 = sim.qpos[0, :3].clone()
    for _ in range(30):
        sim.step()
    speed = torch.linalg.norm(sim.qpos[0, :3] - p0).item() / 1.0
    if slides:
        theta = np.radians(20.0)
        expected = G * (np.sin(theta) - mu * np.cos(theta))
        v = torch.linalg.norm(sim.qvel[0, :3]).item()
        assert speed > 0.5
        assert abs(v - expected * 2.0) < 0.1 * expected * 2.0, f"speed {v:.3f} after 2 s"
    else:
        assert speed < 1e-3, f"creep {speed * 1000:.3f} mm/s"


def test_deep_body_body_penetration_is_resolved_gently():
    # a ball starting 5 cm deep in a free crate: the body-body spring stops growing at
    # pair_max_depth (1 cm), so it is pushed out slowly and comes to rest on top
    from warp_sim.simulator import ContactParams

    model = load_ours(ASSETS / "contact_drop.xml")
    ball_z = model.jnt_qpos_adr[model.joint_index("ball")] + 2

    def run(params):
        sim = Simulator(model, 1, device="cpu", dt=DT, substeps=4, contact_params=params)
        q = sim.qpos.clone()
        q[0, ball_z] = 0.30 + 0.06 - 0.05
        sim.reset([0], q, torch.zeros(1, model.nv))
        top_speed = 0.0
        for _ in range(30):
            sim.step()
            top_speed = max(top_speed, torch.linalg.norm(sim.qvel[0, -6:-3]).item())
        return top_speed, sim.qpos[0, ball_z].item()

    capped, z_capped = run(ContactParams())
    uncapped, _ = run(ContactParams(pair_max_depth=10.0))
    assert capped < 0.5, f"ball thrown out at {capped:.2f} m/s"
    assert capped < 0.5 * uncapped, (capped, uncapped)
    assert abs(z_capped - 0.36) < 0.01, f"ball rests at {z_capped:.3f} m, crate top + radius 0.36 m"


def test_self_collision_from_interpenetrating_legs_stays_bounded():
    # The benchmark's ragdoll poses (random hip angles, dropped from 1 m) cross the legs: these
    # four start with the ankles and toes 4-8 cm inside each other. With self-collision on, a
    # limp humanoid must push them apart without blowing up (before the body-body rows were
    # evaluated as the solve applied them, two of these diverged with contact forces of 1 MN).
    from eval.bench import _prepare_model, initial_state

    model = _prepare_model(load_ours(HUMANOID_XML), "ragdoll")  # kp 0, kd 2
    q, _, _ = initial_state(model, 64, "ragdoll")
    rows = [3, 20, 26, 63]
    sim = Simulator(model, len(rows), device="cpu", dt=DT, substeps=4, self_collision=True)
    sim.reset(list(range(len(rows))), torch.as_tensor(q[rows], dtype=torch.float32))
    max_force = max_speed = 0.0
    for _ in range(30):  # 1 s: through the landing
        sim.step()
        max_force = max(max_force, sim.contact_force.norm(dim=-1).max().item())
        max_speed = max(max_speed, sim.body_lin_vel.norm(dim=-1).max().item())
    assert sim.diverged.sum() == 0 and torch.isfinite(sim.qpos).all()
    assert max_force < 1.0e4, f"contact force {max_force:.0f} N"  # weight is 665 N
    assert max_speed < 10.0, f"a body reached {max_speed:.1f} m/s (free fall from 1 m: 4.4 m/s)"


def test_sphere_does_not_tunnel_into_box_object_or_stairs():
    # a ball dropped 1.2 m onto a free crate: it must end on top of the crate
    model = load_ours(ASSETS / "contact_drop.xml")
    sim = Simulator(model, 1, device="cpu", dt=DT, substeps=4)
    ball, crate = model.body_index("ball"), model.body_index("crate")
    for _ in range(60):
        sim.step()
    top = sim.body_pos[0, crate, 2].item() + 0.15
    z_ball = sim.body_pos[0, ball, 2].item()
    assert abs(z_ball - (top + 0.06)) < 0.01, f"ball at {z_ball:.3f}, crate top {top:.3f}"
    # a ball dropped onto stairs at the edge of a step lands on the step, not inside it
    terrain = stairs(step_height=0.15, step_depth=0.4, up=True, size=6.0, spacing=0.05)
    model = load_ours(ASSETS / "contact_ball.xml")
    sim = Simulator(model, 1, device="cpu", dt=DT, substeps=4, terrain=terrain)
    q = torch.tensor(model.qpos0, dtype=torch.float32)
    q[0], q[2] = 1.5, 2.0
    sim.reset([0], q[None])
    for _ in range(60):
        sim.step()
    ground = terrain.height_at(sim.qpos[0, 0].item(), sim.qpos[0, 1].item())
    assert sim.qpos[0, 2].item() > ground + 0.05 - 0.01


def test_dropped_capsule_rest_height_matches_mujoco():
    path = ASSETS / "contact_drop.xml"
    model = load_ours(path)
    sim = Simulator(model, 1, device="cpu", dt=DT, substeps=4)
    for _ in range(90):
        sim.step()
    cap = model.body_index("capsule")
    ours = sim.body_pos[0, cap, 2].item()
    mj = mujoco.MjModel.from_xml_path(str(path))
    d = mujoco.MjData(mj)
    mujoco.mj_step(mj, d, nstep=int(3.0 / mj.opt.timestep))
    ref = d.xpos[mj.body("capsule").id, 2]
    assert abs(ours - ref) < 0.005, f"rest height ours {ours:.4f} vs MuJoCo {ref:.4f}"


def _box_on_heightfield_xml(pos, quat_wxyz, half, field=None, friction=1.0):
    """A free box over a heightfield: ours takes the field as the Simulator's terrain, MuJoCo as an
    hfield geom over the same nodes (elevation normalised to [0, 1], scaled by the field's range)."""
    asset = geom = ""
    if field is not None:
        ny, nx = field.heights.shape
        x0, x1, y0, y1 = field.extent
        lo, hi = float(field.heights.min()), float(field.heights.max())
        asset = (f'<asset><hfield name="ground" nrow="{ny}" ncol="{nx}" '
                 f'size="{(x1 - x0) / 2} {(y1 - y0) / 2} {max(hi - lo, 1e-4)} 0.1"/></asset>')
        geom = f'<geom type="hfield" hfield="ground" pos="{(x0 + x1) / 2} {(y0 + y1) / 2} {lo}"/>'
    return (f'<mujoco model="box_hfield"><option timestep="{DT}" gravity="0 0 -9.81"/>{asset}<worldbody>{geom}'
            f'<body name="box" pos="{pos[0]} {pos[1]} {pos[2]}" quat="{" ".join(map(str, quat_wxyz))}">'
            f'<freejoint name="box"/><geom name="box" type="box" size="{half[0]} {half[1]} {half[2]}" mass="1.0" '
            f'friction="{friction} 0.005 0.0001"/>'
            '</body></worldbody></mujoco>')


@pytest.mark.parametrize("case", ["slope", "rough_a", "rough_b", "rough_c"])
def test_box_on_a_heightfield_comes_to_rest_where_mujoco_puts_it(tmp_path, case):
    """Box-heightfield contacts against MuJoCo's hfield collision: a box set down on a 12 degree
    incline (planar, so both triangulations give the same surface) stays put, and a box dropped
    tilted from 7 cm onto smooth rough ground settles at MuJoCo's height and tilt. Tolerances:
    rest height 1 mm, up axis 0.5 degree (measured 0.16 mm, 0.001 degree on the incline; 0.5 mm,
    0.25 degree on rough ground); where it lands after the tumble 3 cm (measured 10-15 mm)."""
    from warp_sim.terrain import Heightfield, rough

    half = (0.1, 0.08, 0.05)
    if case == "slope":
        angle = np.radians(12.0)
        nodes = -1.0 + 0.05 * np.arange(41)
        field = Heightfield(np.tan(angle) * np.meshgrid(nodes, nodes)[0], (-1.0, -1.0), 0.05)
        pos = (0.0, 0.0, half[2] / np.cos(angle) + 0.01)
        axis, tilt, seconds = (0.0, 1.0, 0.0), -angle, 2.0  # the box's faces parallel to the incline
    else:
        field = rough(amplitude=0.05, frequency=1.0, seed=3, size=3.0, spacing=0.05, flat_radius=0.0)
        x, y = {"rough_a": (0.7, -0.4), "rough_b": (-0.6, 0.5), "rough_c": (0.3, 0.8)}[case]
        pos = (x, y, float(field.height_at(x, y)) + 0.12)
        axis, tilt, seconds = np.array([1.0, 0.5, 0.0]) / np.sqrt(1.25), np.radians(15.0), 3.0
    quat_wxyz = (np.cos(tilt / 2), *(np.sin(tilt / 2) * np.asarray(axis)))
    path = tmp_path / "box.xml"
    path.write_text(_box_on_heightfield_xml(pos, quat_wxyz, half))
    sim = Simulator(load_ours(path), 1, device="cpu", dt=DT, substeps=4, terrain=field)
    for _ in range(int(seconds * 30)):
        sim.step()
    assert sim.diverged.sum() == 0
    ours_pos = sim.qpos[0, :3].double().numpy()
    x, y, z, w = sim.qpos[0, 3:7].double().tolist()  # ours x y z w

    mj = mujoco.MjModel.from_xml_string(_box_on_heightfield_xml(pos, quat_wxyz, half, field))
    heights = field.heights.astype(np.float64)
    mj.hfield_data[:] = ((heights - heights.min()) / max(np.ptp(heights), 1e-4)).ravel()
    d = mujoco.MjData(mj)
    mujoco.mj_step(mj, d, nstep=int(round(seconds / DT)))
    mw, mx, my, mz = d.qpos[3:7]

    def up(qx, qy, qz, qw):
        return np.array([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy)])

    angle_deg = np.degrees(np.arccos(np.clip(up(x, y, z, w) @ up(mx, my, mz, mw), -1.0, 1.0)))
    assert abs(ours_pos[2] - d.qpos[2]) < 1e-3, f"rest height ours {ours_pos[2]:.4f} vs MuJoCo {d.qpos[2]:.4f}"
    assert angle_deg < 0.5, f"up axes {angle_deg:.2f} degrees apart"
    assert np.linalg.norm(ours_pos[:2] - d.qpos[:2]) < (0.005 if case == "slope" else 0.03)
    if case == "slope":  # friction 1 holds it on a 12 degree incline (tan = 0.21): no creep to speak of
        assert np.linalg.norm(ours_pos[:2] - np.asarray(pos[:2])) < 0.002


def test_box_slides_down_a_heightfield_incline_as_coulomb_friction_says(tmp_path):
    """The contact normals of the box-heightfield pair: a box with mu 0.1 on a 12 degree incline
    (tan 12 = 0.21) slides down it at g (sin - mu cos); along the incline after 0.33 s and 1 s the
    distance is within 5 % of that (measured +3.9 %, +1.5 %: the first contact's transient) and the
    box stays on the surface. A vertical normal would hold it nearly in place. (MuJoCo's soft
    friction slides the same box 33 % less in 1 s, so the analytic law is the oracle here.)"""
    from warp_sim.terrain import Heightfield

    half, mu, angle = (0.1, 0.08, 0.05), 0.1, np.radians(12.0)
    nodes = -1.5 + 0.05 * np.arange(61)
    field = Heightfield(np.tan(angle) * np.meshgrid(nodes, nodes)[0], (-1.5, -1.5), 0.05, friction=mu)
    x0 = 0.9
    pos = (x0, 0.0, np.tan(angle) * x0 + half[2] / np.cos(angle) + 0.002)
    path = tmp_path / "box.xml"
    path.write_text(_box_on_heightfield_xml(pos, (np.cos(-angle / 2), 0.0, np.sin(-angle / 2), 0.0), half,
                                            friction=mu))
    sim = Simulator(load_ours(path), 1, device="cpu", dt=DT, substeps=4, terrain=field)
    accel = G * (np.sin(angle) - mu * np.cos(angle))
    for step in range(1, 31):
        sim.step()
        if step in (10, 30):
            t = step / 30.0
            x, _, z = sim.qpos[0, :3].double().tolist()
            along = (x0 - x) / np.cos(angle)
            expect = 0.5 * accel * t * t
            assert abs(along - expect) < 0.05 * expect, f"t {t:.2f} s: slid {along:.4f} m, Coulomb {expect:.4f} m"
            height = z - float(field.height_at(x, 0.0))
            assert abs(height - half[2] / np.cos(angle)) < 0.002, f"t {t:.2f} s: {height:.4f} m above the incline"
    assert sim.diverged.sum() == 0


def test_collision_pair_filtering():
    """Self-collision pairs: off by default; on, they skip same-body and parent-child pairs,
    <exclude> pairs and geoms whose contype/conaffinity do not match."""
    from warp_sim.simulator import collision_pairs

    model = load_ours(HUMANOID_XML)
    _, plane_geoms, body_geoms, pairs = collision_pairs(model, self_collision=False)
    assert pairs == [] and len(plane_geoms) == 24 and len(body_geoms) == 24
    _, _, _, pairs = collision_pairs(model, self_collision=True)
    body_pairs = {tuple(sorted((int(model.geom_body[a]), int(model.geom_body[b])))) for a, b in pairs}
    name = model.body_index
    for b in range(model.nbody):
        p = int(model.body_parent[b])
        if p >= 0:
            assert tuple(sorted((b, p))) not in body_pairs, "parent-child pair generated"
    for a, b in [("Torso", "Chest"), ("L_Knee", "R_Toe"), ("R_Shoulder", "Chest")]:
        assert tuple(sorted((name(a), name(b)))) not in body_pairs, f"excluded pair {a}-{b} generated"
    assert tuple(sorted((name("L_Hand"), name("Chest")))) in body_pairs
    assert tuple(sorted((name("L_Ankle"), name("R_Ankle")))) in body_pairs
    # a geom that no longer matches anything by contype/conaffinity drops out of every pair
    g = model.geom_index("L_Hand")
    model.geom_contype[g] = 2
    model.geom_conaffinity[g] = 2
    _, plane_geoms, _, pairs = collision_pairs(model, self_collision=True)
    assert g not in plane_geoms and all(g not in pr for pr in pairs)


def test_self_collision_keeps_the_hand_out_of_the_chest():
    """PD drives the left arm through the torso; with self-collision on the hand stops at it."""
    model = load_ours(HUMANOID_XML)
    model.gravity[:] = 0.0

    def run(self_collision):
        sim = Simulator(model, 1, device="cpu", dt=DT, substeps=4, self_collision=self_collision)
        q = torch.tensor(model.qpos0, dtype=torch.float32)
        q[2] += 1.0  # in the air: only self contacts
        sim.reset([0], q[None])
        target = torch.zeros(model.nu)
        target[sim.actuator_index("L_Shoulder_z")] = -1.57  # upper arm forward
        target[sim.actuator_index("L_Elbow_z")] = -2.5  # forearm folds back across the chest
        sim.ctrl.copy_(target[None])
        hand, chest = model.body_index("L_Hand"), model.body_index("Chest")
        closest = 1e9
        for _ in range(30):
            sim.step()
            d = torch.linalg.norm(sim.body_pos[0, hand] - sim.body_com[0, chest]).item()
            closest = min(closest, d)
        return closest, sim

    free, _ = run(False)
    blocked, sim = run(True)
    assert torch.isfinite(sim.qpos).all() and sim.diverged.sum() == 0
    # the chest capsule has radius 0.1 m: without self-collision the hand passes through it
    assert free < 0.08
    assert blocked > free + 0.03


def test_humanoid_stands_on_a_heightfield_and_reports_local_heights():
    from warp_sim.terrain import flat, rough

    model = load_ours(HUMANOID_XML)
    floor = model.geom_index("floor")
    model.geom_contype[floor] = 0  # the terrain replaces the plane
    model.geom_conaffinity[floor] = 0
    terrain = flat(size=6.0, spacing=0.1)
    sim = Simulator(model, 1, device="cpu", dt=DT, substeps=4, terrain=terrain)
    root0 = sim.qpos[0, :3].clone()
    max_pen = 0.0
    for _ in range(150):  # 5 s
        sim.step()
        max_pen = max(max_pen, _max_active_depth(sim))
    assert sim.diverged.sum() == 0 and max_pen < 0.01
    assert torch.linalg.norm(sim.qpos[0, :3] - root0).item() < 0.02
    assert abs(sim.body_contact_force[0, :, 2].sum().item() - model.total_mass * G) < 0.02 * model.total_mass * G
    # on rough ground a dropped ball settles at the local terrain height
    bumpy = rough(amplitude=0.1, frequency=1.0, seed=3, size=6.0, spacing=0.05)
    ball = load_ours(ASSETS / "contact_ball.xml")
    sim = Simulator(ball, 1, device="cpu", dt=DT, substeps=4, terrain=bumpy)
    q = torch.tensor(ball.qpos0, dtype=torch.float32)
    q[0], q[1] = 1.7, -1.3
    sim.reset([0], q[None])
    for _ in range(90):
        sim.step()
    x, y, z = sim.qpos[0, :3].tolist()
    assert abs(z - 0.05 - bumpy.height_at(x, y)) < 0.02


def test_staged_step_layouts_equal_the_fused_kernel():
    """Simulator(step_layout="staged") launches the fused kernel's stages separately (kernels/
    step.py), "compact" also lists the worlds still solving before each later round, "pairs"
    runs the body-body narrow phase a thread per (pair, world) and copies the contacts into the
    world's slots afterwards, "tiled" solves a world's rounds by a block of lanes (one lane on
    Warp's default CPU; 32 in the test below): the humanoid dropped limp with self-collision on (contacts,
    stick/slide rounds up to the cap, body-body pairs) and two worlds made to diverge (one at
    the start, one in a later control step while the others go on) give
    bitwise equal states, contacts and solve counts after every control step (a world listed
    once too often or too rarely would change its solve count), also with too few contact
    slots (the pairs that find no room must be the same ones, and so the overflow counts)."""
    from eval.bench import _prepare_model, initial_state

    from warp_sim.simulator import STEP_LAYOUTS, ContactParams

    model = _prepare_model(load_ours(HUMANOID_XML), "ragdoll")
    q, _, _ = initial_state(model, 6, "ragdoll")
    # the growing friction tolerance makes each round's own index matter, not only the last flag
    configs = [ContactParams(friction_tolerance_growth=1.0), ContactParams(friction_tolerance_growth=2.0),
               ContactParams(max_contacts=40)]
    L = len(STEP_LAYOUTS)
    sims = [Simulator(model, 6, device="cpu", dt=DT, substeps=4, self_collision=True, step_layout=layout,
                      contact_params=params)
            for params in configs for layout in STEP_LAYOUTS]
    for sim in sims:
        sim.reset(list(range(6)), torch.as_tensor(q, dtype=torch.float32))
        sim.qvel[5, 6:] = 5.0e4  # over max_dof_speed: world 5 diverges in its first substep
    overflowed = 0
    for step in range(45):  # falls, lands at ~0.45 s, settles
        for sim in sims:
            if step == 40:  # world 4 diverges in the first substep of a control step: the rest skip it
                sim.qfrc_applied[4, 6:] = 1.0e9
            sim.step()
        overflowed += int(sims[2 * L].contact_overflow.sum())
        for fused, *others in (sims[k * L:(k + 1) * L] for k in range(len(configs))):
            for other in others:
                for name in ("qpos", "qvel", "qacc", "qfrc_actuator", "body_pos", "body_lin_vel", "diverged",
                             "contact_count", "contact_overflow", "contact_pos", "contact_normal",
                             "contact_depth", "contact_body", "contact_mode", "contact_force", "solve_count"):
                    assert torch.equal(getattr(fused, name), getattr(other, name)), \
                        f"{other.step_layout}, growth {other.contact_params.friction_tolerance_growth}: " \
                        f"{name} at control step {step}"
    fused = sims[0]
    assert not torch.equal(sims[0].solve_count, sims[L].solve_count)  # the growth did change the rounds
    assert overflowed > 0  # and the 40 slots did overflow
    assert fused.diverged.tolist() == [0, 0, 0, 0, 1, 1]
    assert int(fused.contact_count[:4].min()) > 0  # landed: the comparison covered contacts
    assert int(fused.solve_count[:4].min()) > 45 * 4  # and active-set rounds past the first
    with pytest.raises(ValueError, match="step_layout"):
        Simulator(model, 1, device="cpu", step_layout="tiles")
    with pytest.raises(AttributeError):  # fixed at construction: the staged flags are allocated then
        fused.step_layout = "staged"


def test_friction_tolerance_growth_accepts_later_solves_sooner():
    """ContactParams.friction_tolerance_growth: the k-th solve of a physics step accepts friction
    within friction_tolerance * growth**k of Coulomb. 1 is the plain rule (the default); 2 lets
    the limp ragdoll's steps that need several solves stop earlier: fewer solves over the same
    drop, every world finite and none diverged."""
    from eval.bench import _prepare_model, initial_state
    from warp_sim.simulator import ContactParams

    model = _prepare_model(load_ours(HUMANOID_XML), "ragdoll")
    q, _, _ = initial_state(model, 6, "ragdoll")
    solves = {}
    for growth in (1.0, 2.0):
        sim = Simulator(model, 6, device="cpu", dt=DT, substeps=4, self_collision=True,
                        contact_params=ContactParams(friction_tolerance_growth=growth))
        sim.reset(list(range(6)), torch.as_tensor(q, dtype=torch.float32))
        for _ in range(40):  # falls, lands at ~0.45 s, settles
            sim.step()
        assert torch.isfinite(sim.qpos).all() and int(sim.diverged.sum()) == 0
        solves[growth] = int(sim.solve_count.sum())
    assert solves[2.0] < 0.97 * solves[1.0], solves
    for bad in (0.5, float("nan")):
        with pytest.raises(ValueError, match="friction_tolerance_growth"):
            Simulator(model, 1, device="cpu", contact_params=ContactParams(friction_tolerance_growth=bad))
    params = ContactParams()
    params.friction_tolerance_growth = 0.5  # set after construction: the simulator checks again
    with pytest.raises(ValueError, match="friction_tolerance_growth"):
        Simulator(model, 1, device="cpu", contact_params=params)


@pytest.fixture
def cpu_lanes():
    """Warp's CPU blocks on (cooperative fibers): a tiled launch runs its 32 lanes per block as
    a GPU would, so a missing barrier between the lanes' phases changes the results."""
    import warp as wp

    before = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    yield
    wp.config.enable_cpu_blocks = before


def _fused_and_tiled_agree(model, q, steps, self_collision, lanes, ctrl=None, diverge_at=None):
    """Step a fused and a tiled Simulator (lanes threads per world) from the states q in
    lockstep and assert bitwise equal states, contacts and solve counts after every control
    step; the tiled one back."""
    W = q.shape[0]
    sims = [Simulator(model, W, device="cpu", dt=DT, substeps=4, self_collision=self_collision, step_layout="fused"),
            Simulator(model, W, device="cpu", dt=DT, substeps=4, self_collision=self_collision, step_layout="tiled",
                      tile_lanes=lanes)]
    for sim in sims:
        sim.reset(list(range(W)), torch.as_tensor(q, dtype=torch.float32))
        if ctrl is not None:
            sim.ctrl = ctrl
    saturated = 0
    for step in range(steps):
        for sim in sims:
            if step == diverge_at:
                sim.qfrc_applied[W - 1, 6:] = 1.0e9  # the last world diverges: its lanes only meet the barriers
            sim.step()
        fused, tiled = sims
        saturated += int((tiled._s.dof_saturated.numpy() != 0).sum())
        for name in ("qpos", "qvel", "qacc", "qfrc_actuator", "diverged", "contact_count", "contact_mode",
                     "contact_force", "body_contact_force", "solve_count"):
            assert torch.equal(getattr(fused, name), getattr(tiled, name)), f"{name} at control step {step}"
    return tiled, saturated


@pytest.mark.parametrize("block, lanes", [(32, 32), (32, 8), (5, 5)])
def test_tiled_layout_lanes_equal_the_fused_kernel(cpu_lanes, monkeypatch, block, lanes):
    """step_layout="tiled" (kernels/step_tiled.py) solves each world with lanes threads that
    split dofs, bodies, tree levels and contacts between barriers, block / lanes worlds to a
    block. With the threads really running side by side (CPU fibers) it gives bitwise the fused
    kernel's states, contacts and solve counts: the limp humanoid with self-collision (body-body
    rows on both bodies, stick/slide rounds to the cap, worlds of one block leaving the rounds at
    different times) with a world that diverges in a later control step; the humanoid holding
    targets its torque limits cannot reach (the clamp's active set); free bodies stacked on the
    floor (several tree roots). The fibers run threads 0, 1, ... in turn between barriers, so a
    missing barrier shows only where a lane reads what a higher lane writes: with 32 lanes a
    parent body is always on a lower lane than its child; with 8 or 5 a lane holds several
    bodies and the order mixes (each barrier of step_tiled.py taken out fails this test at 5).
    With 8 lanes the 6 worlds fill one block of 4 and half of another."""
    import warp_sim.simulator as simulator
    from eval.bench import _prepare_model, initial_state

    monkeypatch.setattr(simulator, "TILE_LANES", block)
    ragdoll = _prepare_model(load_ours(HUMANOID_XML), "ragdoll")
    q, _, _ = initial_state(ragdoll, 6, "ragdoll")
    tiled, _ = _fused_and_tiled_agree(ragdoll, q, 40, True, lanes, diverge_at=30)  # falls, lands at ~0.45 s
    assert int(tiled.diverged.sum()) == 1 and int(tiled.contact_count[:5].min()) > 10
    solves = tiled.solve_count[:5]
    assert float(solves.sum()) > 1.5 * 5 * 40 * 4 and int(solves.max()) > int(solves.min())

    humanoid = load_ours(HUMANOID_XML)
    q, _, _ = initial_state(humanoid, 2, "pd-stand")
    ctrl = torch.full((2, humanoid.nu), 0.8)
    ctrl[1] = -0.8
    _, saturated = _fused_and_tiled_agree(humanoid, q, 15, True, lanes, ctrl=ctrl)
    assert saturated > 0  # torque clamps were set, and read again in the next rounds

    drop = load_ours(ASSETS / "contact_drop.xml")
    q = np.repeat(drop.qpos0[None].astype(np.float32), 2, axis=0)
    q[1, 2] += 0.3
    tiled, _ = _fused_and_tiled_agree(drop, q, 40, False, lanes)
    assert int(tiled.contact_count.min()) > 0


def test_tiled_layout_refuses_two_actuators_on_one_joint():
    # its lanes add actuator forces an actuator each: two on one dof would race
    model = load_ours(ASSETS / "hinge_chain.xml")
    Simulator(model, 1, device="cpu", step_layout="tiled")
    for lanes in (0, 3, 64):
        with pytest.raises(ValueError, match="tile_lanes must divide"):
            Simulator(model, 1, device="cpu", step_layout="tiled", tile_lanes=lanes)
    model.actuator_dof[2] = model.actuator_dof[0]  # m5 onto hinge1, beside m1
    with pytest.raises(ValueError, match="'m1' and 'm5' drive the same joint.*tiled"):
        Simulator(model, 1, device="cpu", step_layout="tiled")
    Simulator(model, 1, device="cpu", step_layout="fused")  # the other layouts add them in turn


def test_each_world_gets_the_contacts_a_one_world_simulator_gives_it():
    # the contact arrays are stored [contact, world] (kernels/collision.py contact_index); each
    # world's rows of the (world, contact) views must be what a simulator of that world alone
    # (storage index = slot) finds and applies, bit for bit
    from eval.bench import _prepare_model, initial_state

    model = _prepare_model(load_ours(HUMANOID_XML), "ragdoll")
    q, _, _ = initial_state(model, 3, "ragdoll")
    q = torch.as_tensor(q, dtype=torch.float32)
    many = Simulator(model, 3, device="cpu", dt=DT, substeps=4, self_collision=True)
    many.reset([0, 1, 2], q)
    alone = []
    for w in range(3):
        sim = Simulator(model, 1, device="cpu", dt=DT, substeps=4, self_collision=True)
        sim.reset([0], q[w:w + 1])
        alone.append(sim)
    for _ in range(20):  # lands at ~0.45 s: contacts with the ground and between the limbs
        many.step()
        for sim in alone:
            sim.step()
    assert int(many.contact_count.min()) > 0
    for w, sim in enumerate(alone):
        n = int(sim.contact_count[0])
        assert int(many.contact_count[w]) == n
        for name in ("contact_pos", "contact_normal", "contact_depth", "contact_body", "contact_mode",
                     "contact_force", "body_contact_force"):
            a, b = getattr(many, name)[w], getattr(sim, name)[0]
            if name != "body_contact_force":
                a, b = a[:n], b[:n]
            assert torch.equal(a, b), f"world {w}: {name}"
        assert torch.equal(many.qpos[w], sim.qpos[0])


CAPSULE_TIPS_XML = """
<mujoco>
  <option timestep="0.008333333" gravity="0 0 0"/>
  <worldbody>
    <body name="lower" pos="0 0 1">
      <freejoint/>
      <geom name="lower" type="capsule" size="0.04 0.3" mass="1"/>
    </body>
    <body name="upper" pos="0.01 0 {z}">
      <freejoint/>
      <geom name="upper" type="capsule" size="0.04 0.3" mass="1"/>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.mark.parametrize("gap", [-0.004, 0.02])
def test_capsules_touching_end_to_end_make_the_contact_mujoco_makes(tmp_path, gap):
    """Two long capsules along z, tip to tip (1 cm apart sideways): their only contact is
    between the end caps, 0.34 m from either centre. The pair's bounding-sphere reject must
    hold the whole capsule (r + half length = 0.34 m, not |(r, half length)| = 0.303 m, which
    dropped this contact). Oracle: MuJoCo's contact of the same pair (margin set to ours);
    4 mm deep and 2 cm apart (inside our 5 cm margin)."""
    from warp_sim.simulator import ContactParams

    z = 1.0 + 2 * (0.3 + 0.04) + gap
    path = tmp_path / "tips.xml"
    path.write_text(CAPSULE_TIPS_XML.format(z=z))
    margin = ContactParams().margin
    mj = mujoco.MjModel.from_xml_path(str(path))
    mj.geom_margin[:] = margin / 2  # MuJoCo adds both geoms' margins
    d = mujoco.MjData(mj)
    mujoco.mj_forward(mj, d)
    assert d.ncon >= 1  # MuJoCo writes this one contact twice (its near-parallel capsule case)
    mj_depth = -min(d.contact[i].dist for i in range(d.ncon))
    sim = Simulator(load_ours(path), 1, device="cpu", dt=DT, substeps=1)
    sim.step()  # contacts of the start state (zero gravity, nothing moves before detection)
    n = int(sim.contact_count[0])
    assert n >= 1, "no contact between the capsule tips"
    k = int(torch.argmax(sim.contact_depth[0, :n]))
    assert sim.contact_depth[0, k].item() == pytest.approx(mj_depth, abs=1e-4)
    np.testing.assert_allclose(np.abs(sim.contact_normal[0, k].numpy()), np.abs(d.contact[0].frame[:3]), atol=1e-3)


def test_self_collision_contacts_of_random_poses_match_mujoco():
    """128 random humanoid poses in the air (hinges uniform in +-1.2 rad, so limbs cross the
    body and each other): the body pairs that MuJoCo finds within the contact margin, with
    the same pair filtering, against ours, and the depth of each pair's deepest contact.
    Every pair MuJoCo reports we report, except box-box pairs that are still apart (a
    corner-to-corner near miss inside the margin, collide_box_box's documented gap); none
    beyond MuJoCo's. Where MuJoCo's depth is under 1 cm both compute the same geometry and the
    depths agree within 0.1 mm (capsule pairs) and 0.5 mm (box-box); deeper overlaps have no
    unique depth and are not compared. (Before the capsule bound of 7e8954a, 17 % of the pairs
    in contact, all still apart, were missed.)"""
    from oracle import qpos_ours_to_mj
    from warp_sim.model import GEOM_BOX
    from warp_sim.simulator import ContactParams

    W = 128
    rng = np.random.default_rng(1)
    model = load_ours(HUMANOID_XML)
    mj = mujoco.MjModel.from_xml_path(str(HUMANOID_XML))
    mj.geom_margin[:] = ContactParams().margin / 2  # MuJoCo adds the margins of both geoms
    d = mujoco.MjData(mj)
    q = np.tile(model.qpos0, (W, 1))
    q[:, 2] += 1.0  # off the floor: body-body contacts only
    hinges = [int(model.jnt_qpos_adr[j]) for j in range(model.njnt) if model.jnt_type[j] == 3]
    q[:, hinges] = rng.uniform(-1.2, 1.2, (W, len(hinges)))
    sim = Simulator(model, W, device="cpu", dt=DT, substeps=1, self_collision=True)
    sim.reset(list(range(W)), torch.as_tensor(q, dtype=torch.float32), torch.zeros(W, model.nv))
    sim.step()  # detection sees the reset state; the contacts stay in the views
    box = {int(model.geom_body[g]) for g in range(model.ngeom) if model.geom_type[g] == GEOM_BOX}
    matched, missed = 0, []
    for w in range(W):
        ours = {}
        for k in range(int(sim.contact_count[w])):
            a, b = int(sim.contact_body[w, k]), int(sim._cs.body_b.numpy()[k, w])
            if b >= 0:
                key = tuple(sorted((a, b)))
                ours[key] = max(ours.get(key, -1.0), float(sim.contact_depth[w, k]))
        d.qpos[:] = qpos_ours_to_mj(mj, q[w])
        mujoco.mj_forward(mj, d)
        theirs = {}
        for c in d.contact[:d.ncon]:
            a, b = int(mj.geom_bodyid[c.geom1]) - 1, int(mj.geom_bodyid[c.geom2]) - 1  # ours has no world body
            if a >= 0 and b >= 0:
                key = tuple(sorted((a, b)))
                theirs[key] = max(theirs.get(key, -1.0), -float(c.dist))
        assert set(ours) <= set(theirs), f"world {w}: pairs MuJoCo does not find: {set(ours) - set(theirs)}"
        for key, depth in theirs.items():
            both_boxes = key[0] in box and key[1] in box
            if key not in ours:
                missed.append((w, key, depth))
                assert both_boxes and depth < 0.0, f"world {w}: missed pair {key}, MuJoCo depth {depth:.4f} m"
                continue
            matched += 1
            if depth < 0.01:
                tol = 5e-4 if both_boxes else 1e-4
                assert abs(ours[key] - depth) < tol, (w, key, ours[key], depth)
    assert matched > 1000 and len(missed) <= 0.01 * matched, (matched, missed)
