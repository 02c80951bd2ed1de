"""The contact scenarios of docs/contact.md as numbers (CPU), one JSON object per scenario.

    python -m eval.contact_figures [--only stand ragdoll ...]

The tests in tests/kernels/test_contact.py run the same scenarios and assert bounds; this
prints the figures themselves, so that a change to the contact model can be compared before
and after. Every scenario also reports our articulated-body solves per physics step.

The ragdoll_batch scenarios are chaotic: one world's maximum depends on where its trajectory
goes, so compare their medians and percentiles, over many worlds
(``--batch-worlds 256 --contact max_contacts=128`` also takes contact-slot overflow out).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
ASSETS = REPO / "tests" / "assets"
DT = 1.0 / 120.0
G = 9.81


def _humanoid():
    import warp_sim

    return warp_sim.smpl_humanoid()


def _load(name):
    import warp_sim

    return warp_sim.load_mjcf(str(ASSETS / name))


CONTACT_OPTIONS = {}  # ContactParams fields set from the command line
BATCH_WORLDS = 64  # worlds of the ragdoll_batch scenarios (--batch-worlds)


def _sim(model, worlds=1, substeps=4, **kw):
    from warp_sim import Simulator
    from warp_sim.simulator import ContactParams

    return Simulator(model, worlds, device="cpu", dt=DT, substeps=substeps,
                     contact_params=ContactParams(**CONTACT_OPTIONS), **kw)


def _solves(sim, before):
    return (sim.solve_count.sum().item() - before) / sim.num_worlds


def _max_active_depth(sim, w=0):
    n = int(sim.contact_count[w])
    if n == 0:
        return 0.0
    active = sim.contact_mode[w, :n] > 0
    return float(sim.contact_depth[w, :n][active].max()) if bool(active.any()) else 0.0


def _energy(model, sim, w=0):
    """Potential + kinetic energy of world w from body COMs, velocities and inertias."""
    com = sim.body_com[w].numpy().astype(np.float64)
    omega = sim.body_ang_vel[w].numpy().astype(np.float64)
    v_com = sim.body_lin_vel[w].numpy() + np.cross(omega, com - sim.body_pos[w].numpy())
    e = 0.0
    for b in range(model.nbody):
        r = _rot(sim.body_quat[w, b].numpy()) @ _rot(model.body_iquat[b])
        inertia = r @ np.diag(model.body_inertia[b]) @ r.T
        m = model.body_mass[b]
        e += m * G * com[b, 2] + 0.5 * m * v_com[b] @ v_com[b] + 0.5 * omega[b] @ inertia @ omega[b]
    return e


def _rot(q):
    x, y, z, w = np.asarray(q, dtype=np.float64)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def stand():
    """PD holding the rest pose on flat ground, 10 s."""
    import torch

    model = _humanoid()
    sim = _sim(model)
    root0 = sim.qpos[0, :3].clone()
    pen, s0 = 0.0, sim.solve_count.sum().item()
    for _ in range(300):
        sim.step()
        pen = max(pen, _max_active_depth(sim))
    return {"max_penetration_mm": 1e3 * pen, "root_drift_mm": 1e3 * torch.linalg.norm(sim.qpos[0, :3] - root0).item(),
            "ground_force_over_weight": sim.body_contact_force[0, :, 2].sum().item() / (model.total_mass * G),
            "finite": bool(torch.isfinite(sim.qpos).all()), "solves_per_step": _solves(sim, s0) / 1200}


def ragdoll():
    """kp 0, passive damping 2 N m s/rad, dropped from 1 m: 3 s, then 0.5 s of rest."""
    import torch

    model = _humanoid()
    model.actuator_kp[:] = 0.0
    model.actuator_kv[:] = 2.0
    sim = _sim(model)
    q = torch.tensor(model.qpos0, dtype=torch.float32)
    q[2] += 1.0
    sim.reset([0], q[None])
    e0 = _energy(model, sim)
    pen, e_max = 0.0, -np.inf
    s_land = None
    for i in range(90):
        sim.step()
        if i == 30:  # landed (1 m of free fall is 0.45 s)
            s_land = sim.solve_count.sum().item()
        pen = max(pen, _max_active_depth(sim))
        e_max = max(e_max, _energy(model, sim))
    speed = 0.0
    for _ in range(15):
        sim.step()
        speed = max(speed, sim.body_lin_vel[0].norm(dim=-1).max().item())
    return {"max_penetration_mm": 1e3 * pen, "max_body_speed_3_to_3p5s": speed,
            "energy_gain_J": e_max - e0, "finite": bool(torch.isfinite(sim.qpos).all()),
            "solves_per_step_after_landing": _solves(sim, s_land) / (74 * 4)}


def ragdoll_batch(worlds=None, self_collision=False):
    """The benchmark's ragdoll (random hinge angles, dropped from 1 m), many worlds, 3.5 s:
    per-world maximum penetration (median, 95th percentile, max), the fastest body over the
    whole run and over the last 0.5 s, and solves per physics step after landing."""
    import torch

    from eval.bench import _prepare_model, initial_state

    worlds = worlds or BATCH_WORLDS
    model = _prepare_model(_humanoid(), "ragdoll")
    q, _, _ = initial_state(model, worlds, "ragdoll")
    sim = _sim(model, worlds=worlds, self_collision=self_collision)
    sim.reset(list(range(worlds)), torch.as_tensor(q, dtype=torch.float32))
    pen = torch.zeros(worlds)
    speed = torch.zeros(worlds)
    top_speed = torch.zeros(worlds)
    overflowed = torch.zeros(worlds, dtype=torch.bool)
    s_land = None
    for i in range(105):
        sim.step()
        if i == 30:
            s_land = sim.solve_count.sum().item()
        n = sim.contact_depth.shape[1]
        active = (sim.contact_mode > 0) & (torch.arange(n)[None] < sim.contact_count[:, None])
        depth = torch.where(active, sim.contact_depth, torch.zeros(()))
        pen = torch.maximum(pen, depth.max(dim=1).values)
        overflowed |= sim.contact_overflow > 0
        top_speed = torch.maximum(top_speed, sim.body_lin_vel.norm(dim=-1).max(dim=1).values)
        if i >= 90:
            speed = torch.maximum(speed, sim.body_lin_vel.norm(dim=-1).max(dim=1).values)
    ok = (sim.diverged == 0) & torch.isfinite(sim.qpos).all(dim=1)
    mm = 1e3 * pen[ok]
    return {"worlds": worlds, "self_collision": self_collision, "diverged": int((~ok).sum()),
            "overflow_worlds": int(overflowed.sum()),
            "max_penetration_mm_median": mm.median().item(), "max_penetration_mm_p95": mm.quantile(0.95).item(),
            "max_penetration_mm_max": mm.max().item(),
            "top_speed_median": top_speed[ok].median().item(), "top_speed_max": top_speed[ok].max().item(),
            "rest_speed_median": speed[ok].median().item(), "rest_speed_max": speed[ok].max().item(),
            "solves_per_step_after_landing": _solves(sim, s_land) / (74 * 4)}


def box_sliding():
    """Box (mu 1.0) launched at 4 m/s on the plane: deceleration against mu g."""
    import torch

    model = _load("contact_box.xml")
    sim = _sim(model, substeps=1)
    v = torch.zeros(model.nv)
    v[0] = 4.0
    sim.reset([0], torch.tensor(model.qpos0, dtype=torch.float32)[None], v[None])
    for _ in range(3):
        sim.step()
    v0, s0 = sim.qvel[0, 0].item(), sim.solve_count.sum().item()
    for _ in range(24):
        sim.step()
    decel = (v0 - sim.qvel[0, 0].item()) / (24 * DT)
    return {"deceleration": decel, "mu_g": 1.0 * G, "relative_error": decel / G - 1.0,
            "solves_per_step": _solves(sim, s0) / 24}


def slope(mu):
    """Box on a 20 degree slope: creep below the friction angle, speed after 2 s above it."""
    import torch

    model = _load("contact_slope.xml")
    model.geom_friction[:, 0] = mu
    sim = _sim(model)
    for _ in range(30):
        sim.step()
    p0, s0 = sim.qpos[0, :3].clone(), sim.solve_count.sum().item()
    for _ in range(30):
        sim.step()
    out = {"mu": mu, "creep_mm_per_s": 1e3 * torch.linalg.norm(sim.qpos[0, :3] - p0).item(),
           "solves_per_step": _solves(sim, s0) / 120}
    theta = np.radians(20.0)
    out["speed_after_2s"] = torch.linalg.norm(sim.qvel[0, :3]).item()
    out["analytic_speed_after_2s"] = max(0.0, 2.0 * G * (np.sin(theta) - mu * np.cos(theta)))
    return out


def capsule_drop():
    import mujoco

    model = _load("contact_drop.xml")
    sim = _sim(model)
    for _ in range(90):
        sim.step()
    cap = model.body_index("capsule")
    mj = mujoco.MjModel.from_xml_path(str(ASSETS / "contact_drop.xml"))
    d = mujoco.MjData(mj)
    mujoco.mj_step(mj, d, nstep=int(3.0 / mj.opt.timestep))
    ball, crate = model.body_index("ball"), model.body_index("crate")
    return {"capsule_rest_z": sim.body_pos[0, cap, 2].item(), "mujoco_capsule_rest_z": float(d.xpos[mj.body("capsule").id, 2]),
            "ball_on_crate_z": sim.body_pos[0, ball, 2].item(),
            "crate_top_plus_radius": sim.body_pos[0, crate, 2].item() + 0.15 + 0.06}


def stairs_ball():
    import torch

    from warp_sim.terrain import stairs

    terrain = stairs(step_height=0.15, step_depth=0.4, up=True, size=6.0, spacing=0.05)
    model = _load("contact_ball.xml")
    sim = _sim(model, terrain=terrain)
    q = torch.tensor(model.qpos0, dtype=torch.float32)
    q[0], q[2] = 1.5, 2.0
    sim.reset([0], q[None])
    for _ in range(60):
        sim.step()
    ground = terrain.height_at(sim.qpos[0, 0].item(), sim.qpos[0, 1].item())
    return {"ball_z_minus_ground": sim.qpos[0, 2].item() - ground, "radius": 0.05}


def heightfield_stand():
    import torch

    from warp_sim.terrain import flat

    model = _humanoid()
    floor = model.geom_index("floor")
    model.geom_contype[floor] = 0
    model.geom_conaffinity[floor] = 0
    sim = _sim(model, terrain=flat(size=6.0, spacing=0.1))
    root0 = sim.qpos[0, :3].clone()
    pen, s0 = 0.0, sim.solve_count.sum().item()
    for _ in range(150):
        sim.step()
        pen = max(pen, _max_active_depth(sim))
    return {"max_penetration_mm": 1e3 * pen, "root_drift_mm": 1e3 * torch.linalg.norm(sim.qpos[0, :3] - root0).item(),
            "ground_force_over_weight": sim.body_contact_force[0, :, 2].sum().item() / (model.total_mass * G),
            "solves_per_step": _solves(sim, s0) / 600}


def hand_chest():
    import torch

    model = _humanoid()
    model.gravity[:] = 0.0
    out = {}
    for sc in (False, True):
        sim = _sim(model, self_collision=sc)
        q = torch.tensor(model.qpos0, dtype=torch.float32)
        q[2] += 1.0
        sim.reset([0], q[None])
        target = torch.zeros(model.nu)
        target[sim.actuator_index("L_Shoulder_z")] = -1.57
        target[sim.actuator_index("L_Elbow_z")] = -2.5
        sim.ctrl.copy_(target[None])
        hand, chest = model.body_index("L_Hand"), model.body_index("Chest")
        closest = 1e9
        for _ in range(30):
            sim.step()
            closest = min(closest, torch.linalg.norm(sim.body_pos[0, hand] - sim.body_com[0, chest]).item())
        out["closest_with_self_collision" if sc else "closest_without"] = closest
    return out


def crossed_legs():
    """The benchmark's crossed-leg ragdoll poses with self-collision on, 1 s through the landing."""
    import torch

    from eval.bench import _prepare_model, initial_state

    model = _prepare_model(_humanoid(), "ragdoll")
    q, _, _ = initial_state(model, 64, "ragdoll")
    rows = [3, 20, 26, 63]
    sim = _sim(model, worlds=len(rows), self_collision=True)
    sim.reset(list(range(len(rows))), torch.as_tensor(q[rows], dtype=torch.float32))
    force = speed = 0.0
    s0 = sim.solve_count.sum().item()
    for _ in range(30):
        sim.step()
        force = max(force, sim.contact_force.norm(dim=-1).max().item())
        speed = max(speed, sim.body_lin_vel.norm(dim=-1).max().item())
    return {"max_contact_force_N": force, "max_body_speed": speed, "diverged": int(sim.diverged.sum()),
            "solves_per_step": _solves(sim, s0) / 120}


SCENARIOS = {"stand": stand, "ragdoll": ragdoll, "ragdoll_batch": ragdoll_batch,
             "ragdoll_batch_self": lambda: ragdoll_batch(self_collision=True), "box_sliding": box_sliding,
             "slope_mu0.5": lambda: slope(0.5), "slope_mu0.25": lambda: slope(0.25),
             "capsule_drop": capsule_drop, "stairs_ball": stairs_ball, "heightfield_stand": heightfield_stand,
             "hand_chest": hand_chest, "crossed_legs": crossed_legs}


def main(argv=None) -> int:
    global BATCH_WORLDS
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", nargs="+", choices=list(SCENARIOS), default=list(SCENARIOS))
    p.add_argument("--contact", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="ContactParams fields to override, e.g. friction_tolerance=0.1")
    p.add_argument("--batch-worlds", type=int, default=BATCH_WORLDS, help="worlds of the ragdoll_batch scenarios")
    args = p.parse_args(argv)
    BATCH_WORLDS = args.batch_worlds
    for item in args.contact:
        field, value = item.split("=", 1)
        CONTACT_OPTIONS[field] = int(value) if field == "max_contacts" else float(value)
    import warp as wp

    wp.config.quiet = True
    for name in args.only:
        t0 = time.perf_counter()
        rec = {"scenario": name, **SCENARIOS[name]()}
        rec["wall_s"] = round(time.perf_counter() - t0, 2)
        print(json.dumps(rec), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
