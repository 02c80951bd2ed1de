"""Physics throughput benchmark: world-steps/s of our simulator vs MuJoCo Warp and MuJoCo C.

    python -m eval.bench --device cuda:0 --worlds 4096 16384 65536 --vs mujoco-warp mujoco

Prints one JSON object per measurement as it finishes and a final JSON summary. A world-step
is one physics step (dt) of one world. Both GPU engines run the same MJCF, dt, world count and
scenario in the same process; each engine's control step (``--substeps`` physics steps) is one
launch (ours; ``--step-layouts staged compact`` time our step's stage kernels, captured as one CUDA
graph on a GPU) or one captured CUDA graph (MuJoCo Warp), timed after warm-up.

Scenarios:
  pd-air    humanoid lifted 1 m, contacts off, PD actuators tracking random targets (issue 2)
  pd-stand  standing on the floor, PD holding the rest pose, contacts on
  ragdoll   zero gains, dropped from 1 m onto the floor, contacts on
  imitation the imitation env (eval/env_bench.py): env control-steps/s with the cost of each
            stage, next to the physics-only figure of the same worlds; needs --motions
  track     humanoids replaying reference joint targets of the motion library, reset to the
            reference when they fall, self-collision on: the training workload without a
            policy (eval/track_bench.py), for ours and MuJoCo Warp; needs --motions
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import sys
import time

import numpy as np

SCENARIOS = ("pd-air", "pd-stand", "ragdoll", "imitation", "track")
RAGDOLL_KV = 2.0  # N m s/rad
# control steps before timing: the ragdoll is timed once it has landed (1 m drop ~ 0.45 s)
WARMUP = {"pd-air": 3, "pd-stand": 3, "ragdoll": 30}


def _device_name(device: str) -> str:
    import warp as wp

    d = wp.get_device(device)
    return d.name if d.is_cuda else f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


def initial_state(model, num_worlds: int, scenario: str, seed: int = 0):
    """qpos (W, nq) in our layout (xyzw root quaternion), qvel (W, nv), ctrl (W, nu)."""
    rng = np.random.default_rng(seed)
    qpos = np.tile(model.qpos0.astype(np.float64), (num_worlds, 1))
    qvel = np.zeros((num_worlds, model.nv))
    ctrl = np.zeros((num_worlds, model.nu))
    free = model.jnt_type[0] == 0 if model.njnt else False
    if scenario == "pd-air":
        if free:
            qpos[:, 2] += 1.0
        hinge_q = [int(model.jnt_qpos_adr[j]) for j in range(model.njnt) if model.jnt_type[j] == 3]
        qpos[:, hinge_q] = rng.uniform(-0.3, 0.3, (num_worlds, len(hinge_q)))
        ctrl[:] = rng.uniform(-0.5, 0.5, ctrl.shape)
    elif scenario == "ragdoll":
        if free:
            qpos[:, 2] += 1.0
        hinge_q = [int(model.jnt_qpos_adr[j]) for j in range(model.njnt) if model.jnt_type[j] == 3]
        qpos[:, hinge_q] = rng.uniform(-0.2, 0.2, (num_worlds, len(hinge_q)))
    return qpos, qvel, ctrl


def state_digest(qpos) -> str:
    """Short digest of a state tensor: equal digests = bitwise equal states (e.g. across layouts)."""
    return hashlib.sha1(qpos.detach().cpu().numpy().tobytes()).hexdigest()[:16]


def _prepare_model(model, scenario: str):
    if scenario == "ragdoll":  # limp: no stiffness, light damping (docs/contact.md)
        model.actuator_kp[:] = 0.0
        model.actuator_kv[:] = RAGDOLL_KV
    return model


def bench_ours(model, num_worlds, device, dt, substeps, steps, scenario, block_dim=64,
               self_collision=False, step_layout="fused", friction_tolerance_growth=1.0, tile_lanes=8):
    import torch
    import warp as wp

    from warp_sim import Simulator
    from warp_sim.simulator import ContactParams

    # tile_lanes only for the tiled layout, and the helpers below read what an older tree may
    # lack: the A/B of eval/gpu_session.sh runs this file against the Simulator of another commit
    lanes = {"tile_lanes": tile_lanes} if step_layout == "tiled" else {}
    sim = Simulator(model, num_worlds, device=device, dt=dt, substeps=substeps,
                    contacts=scenario != "pd-air", block_dim=block_dim, self_collision=self_collision,
                    step_layout=step_layout, contact_params=ContactParams(
                        friction_tolerance_growth=friction_tolerance_growth), **lanes)
    qpos, qvel, ctrl = initial_state(model, num_worlds, scenario)
    sim.qpos.copy_(torch.as_tensor(qpos, dtype=torch.float32))
    sim.qvel.copy_(torch.as_tensor(qvel, dtype=torch.float32))
    sim.ctrl.copy_(torch.as_tensor(ctrl, dtype=torch.float32))
    for _ in range(WARMUP[scenario]):
        sim.step()
    wp.synchronize_device(sim.device)
    graph = None
    if sim.device.is_cuda:
        # the control step is capturable: time graph replays, and check they equal plain steps
        # (qacc too: the step warm-starts its friction from it)
        q0, v0, a0 = sim.qpos.clone(), sim.qvel.clone(), sim.qacc.clone()
        sim.step()
        q_plain = sim.qpos.clone()
        sim.qpos.copy_(q0)
        sim.qvel.copy_(v0)
        sim.qacc.copy_(a0)
        with wp.ScopedCapture(device=sim.device) as capture:
            sim.step()
        graph = capture.graph
        sim.qpos.copy_(q0)
        sim.qvel.copy_(v0)
        sim.qacc.copy_(a0)
        wp.capture_launch(graph)
        wp.synchronize_device(sim.device)
        graph_matches = bool(torch.equal(sim.qpos, q_plain))
    solves0 = sim.solve_count.sum().item()
    t0 = time.perf_counter()
    for _ in range(steps):
        if graph is not None:
            wp.capture_launch(graph)
        else:
            sim.step()
    wp.synchronize_device(sim.device)
    elapsed = time.perf_counter() - t0
    solves = (sim.solve_count.sum().item() - solves0) / (num_worlds * steps * substeps)
    finite = bool(torch.isfinite(sim.qpos).all().item())
    diverged = int(sim.diverged.sum().item())
    out = {
        "world_steps_per_s": num_worlds * steps * substeps / elapsed,
        "elapsed_s": elapsed, "finite": finite, "diverged_worlds": diverged,
        "root_z_mean": float(sim.qpos[:, 2].mean().item()) if model.nq >= 3 else None,
        "contacts_mean": float(sim.contact_count.float().mean().item()) if sim.contacts else 0.0,
        "contacts_on": sim.contacts, "self_collision": self_collision, "block_dim": block_dim, "solves_per_step": solves,
        "step_layout": step_layout, "friction_tolerance_growth": friction_tolerance_growth,
        "tile_lanes": tile_lanes if step_layout == "tiled" else None,
        "device_bytes_per_world": device_bytes(sim) / num_worlds,  # model included, shared by all
        "max_unroll": _step_max_unroll(),  # WARP_SIM_MAX_UNROLL (kernels/types.py)
        "spill_to_shared": _step_spill_to_shared(),  # WARP_SIM_SPILL_TO_SHARED (kernels/types.py)
        # the end state's digest: equal digests = bitwise equal states (e.g. across layouts)
        "qpos_sha1": state_digest(sim.qpos),
    }
    if graph is not None:
        out["cuda_graph"] = True
        out["graph_replay_equals_step"] = graph_matches
        out.update(_kernel_properties(sim))
    return out


def device_bytes(*roots) -> int:
    """Bytes of the Warp arrays that ``roots`` own, found through Warp structs, dataclasses
    (MuJoCo Warp's Model and Data), containers and plain objects' attributes (the Simulator),
    each allocation counted once (views own nothing and are skipped). Host-side bookkeeping, the
    same on every device; what the CUDA graph or the caching allocator add is not in it."""
    import dataclasses

    import warp as wp

    seen_objects, seen_ptrs, total = set(), set(), 0
    stack = list(roots)
    while stack:
        obj = stack.pop()
        if obj is None or isinstance(obj, (int, float, str, bytes, bool, np.ndarray)) or id(obj) in seen_objects:
            continue
        seen_objects.add(id(obj))
        if isinstance(obj, wp.array):
            if obj.deleter is not None and obj.ptr and obj.ptr not in seen_ptrs:
                seen_ptrs.add(obj.ptr)
                total += int(obj.capacity)
        elif hasattr(obj, "_cls") and hasattr(obj._cls, "vars"):  # a Warp struct instance
            stack += [getattr(obj, name) for name in obj._cls.vars]
        elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            stack += [getattr(obj, f.name) for f in dataclasses.fields(obj)]
        elif isinstance(obj, (list, tuple)):
            stack += list(obj)
        elif isinstance(obj, dict):
            stack += list(obj.values())
        elif hasattr(obj, "__dict__") and type(obj).__module__.startswith(("warp_sim", "kernels", "eval")):
            stack += list(vars(obj).values())
    return total


def _step_max_unroll() -> int:
    """Warp's loop-unroll limit the step kernels were built with."""
    import warp as wp

    from kernels import step

    return int(wp.get_module(step.__name__).options["max_unroll"])


def _step_spill_to_shared():
    """The launch bound of the step kernels built to spill registers to shared memory, or None."""
    from kernels import types

    return getattr(types, "STEP_MAX_BLOCK_DIM", None)


def _kernel_properties(sim):
    """Registers and local (spill) memory per thread of the step kernel (the staged layout:
    the most of its kernels), for the block size launched (asking for another, e.g. the
    occupancy calculator's suggestion, would load, and on a GPU without the precompiled cubin
    compile, the module a second time)."""
    import warp as wp

    from kernels import step, step_staged

    kernels = [step.step_kernel]
    if sim.step_layout != "fused":
        kernels = [step_staged.substep_begin_kernel, step_staged.solve_round_kernel, step_staged.substep_end_kernel]
    if sim.step_layout in ("pairs", "tiled"):
        kernels[0:1] = [step_staged.substep_kinematics_kernel, step_staged.pair_contacts_kernel,
                        step_staged.substep_contacts_kernel]
    if sim.step_layout in ("compact", "pairs"):
        kernels += [step_staged.list_solving_kernel, step_staged.solve_round_listed_kernel]
    blocks = [sim.block_dim] * len(kernels)
    if sim.step_layout == "tiled":  # its rounds: one kernel of a block of lanes per world
        from kernels import step_tiled

        kernels.remove(step_staged.solve_round_kernel)
        kernels.append(step_tiled.solve_tiled_kernel)
        blocks[-1] = step_tiled.TILE_LANES
    try:
        props = [wp.get_cuda_kernel_properties(k, device=sim.device, block_dim=b) for k, b in zip(kernels, blocks)]
        return {"registers": max(p["register_count"] for p in props),
                "local_bytes": max(p["local_memory_size"] for p in props)}
    except Exception as e:  # informational only
        return {"kernel_properties_error": repr(e)[:200]}


def _mujoco_model(mjcf_path: str, dt: float, scenario: str, integrator: str):
    import mujoco

    mjm = mujoco.MjModel.from_xml_path(mjcf_path)
    mjm.opt.timestep = dt
    mjm.opt.integrator = {"euler": mujoco.mjtIntegrator.mjINT_EULER,
                          "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST}[integrator]
    if scenario == "pd-air":
        mjm.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    if scenario == "ragdoll":
        mjm.actuator_gainprm[:, 0] = 0.0
        mjm.actuator_biasprm[:, 1] = 0.0
        mjm.actuator_biasprm[:, 2] = -RAGDOLL_KV
    return mjm


def _ours_to_mj_qpos(model, qpos):
    q = qpos.copy()
    for j in range(model.njnt):
        a = int(model.jnt_qpos_adr[j])
        if model.jnt_type[j] == 0:
            q[:, a + 3:a + 7] = q[:, [a + 6, a + 3, a + 4, a + 5]]
        elif model.jnt_type[j] == 1:
            q[:, a:a + 4] = q[:, [a + 3, a, a + 1, a + 2]]
    return q


def bench_mujoco_warp(mjcf_path, model, num_worlds, device, dt, substeps, steps, scenario,
                      integrator="implicitfast"):
    import mujoco
    import mujoco_warp as mjw
    import warp as wp

    mjm = _mujoco_model(mjcf_path, dt, scenario, integrator)
    mjd = mujoco.MjData(mjm)
    mujoco.mj_forward(mjm, mjd)
    with wp.ScopedDevice(device):
        m = mjw.put_model(mjm)
        d = mjw.make_data(mjm, nworld=num_worlds, nconmax=max(64, 4 * mjd.ncon),
                          njmax=max(256, 16 * mjd.ncon))
        qpos, qvel, ctrl = initial_state(model, num_worlds, scenario)
        wp.copy(d.qpos, wp.array(_ours_to_mj_qpos(model, qpos).astype(np.float32), dtype=float))
        wp.copy(d.qvel, wp.array(qvel.astype(np.float32), dtype=float))
        if mjm.nu:
            wp.copy(d.ctrl, wp.array(ctrl.astype(np.float32), dtype=float))
        mjw.forward(m, d)
        with wp.ScopedCapture() as capture:
            for _ in range(substeps):
                mjw.step(m, d)
        for _ in range(WARMUP[scenario]):
            wp.capture_launch(capture.graph)
        wp.synchronize()
        t0 = time.perf_counter()
        for _ in range(steps):
            wp.capture_launch(capture.graph)
        wp.synchronize()
        elapsed = time.perf_counter() - t0
        q = d.qpos.numpy()
        ncon = int(d.nacon.numpy()[0]) if hasattr(d, "nacon") else None
        nbytes = device_bytes(m, d)
    return {
        "device_bytes_per_world": nbytes / num_worlds,  # model included, as for ours
        "world_steps_per_s": num_worlds * steps * substeps / elapsed,
        "elapsed_s": elapsed, "finite": bool(np.isfinite(q).all()),
        "root_z_mean": float(q[:, 2].mean()), "contacts_total": ncon,
        "integrator": integrator, "solver": str(mujoco.mjtSolver(mjm.opt.solver).name),
        "iterations": int(mjm.opt.iterations),
    }


def bench_mujoco_c(mjcf_path, model, dt, steps, scenario, integrator="implicitfast"):
    """Single-threaded MuJoCo C: one world stepped ``steps`` times."""
    import mujoco

    mjm = _mujoco_model(mjcf_path, dt, scenario, integrator)
    mjd = mujoco.MjData(mjm)
    qpos, qvel, ctrl = initial_state(model, 1, scenario)
    mjd.qpos[:] = _ours_to_mj_qpos(model, qpos)[0]
    mjd.qvel[:] = qvel[0]
    if mjm.nu:
        mjd.ctrl[:] = ctrl[0]
    mujoco.mj_forward(mjm, mjd)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(mjm, mjd)
    elapsed = time.perf_counter() - t0
    return {"world_steps_per_s": steps / elapsed, "elapsed_s": elapsed, "threads": 1,
            "finite": bool(np.isfinite(mjd.qpos).all()), "integrator": integrator}


def _load(mjcf):
    import warp_sim

    return warp_sim.load_mjcf(mjcf)


def layout_variants(layouts, tile_lanes):
    """(step layout, tile lanes) pairs to time: the tiled layout once per lane count."""
    return [(layout, lanes) for layout in layouts for lanes in (tile_lanes if layout == "tiled" else [32])]


def main(argv=None) -> int:
    from warp_sim.simulator import STEP_LAYOUTS, ContactParams

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mjcf", default=None, help="MJCF file (default: the built-in SMPL humanoid)")
    p.add_argument("--device", default="cuda:0")
    p.add_argument("--worlds", type=int, nargs="+", default=[4096, 16384, 65536])
    p.add_argument("--steps", type=int, default=50, help="timed control steps")
    p.add_argument("--substeps", type=int, default=4, help="physics steps per control step")
    p.add_argument("--dt", type=float, default=1.0 / 120.0)
    p.add_argument("--scenario", choices=SCENARIOS, nargs="+", default=["pd-air"])
    p.add_argument("--vs", nargs="*", default=[], choices=["mujoco-warp", "mujoco"])
    p.add_argument("--block-dims", type=int, nargs="+", default=[64],
                   help="CUDA block sizes of our step launch to time (each is compared)")
    p.add_argument("--step-layouts", nargs="+", default=["fused"], choices=list(STEP_LAYOUTS),
                   help="our step's kernel layouts to time (kernels/step.py, step_staged.py, step_tiled.py)")
    # 8 as the Simulator's default (kernels/step_tiled.py DEFAULT_TILE_LANES; not imported: this file
    # also runs against older trees)
    p.add_argument("--tile-lanes", type=int, nargs="+", default=[8],
                   help="threads per world of the tiled layout to time (divisors of 32; 32: a warp per world, "
                        "8: four worlds a warp)")
    p.add_argument("--friction-tolerance-growths", type=float, nargs="+", default=[1.0],
                   help="ContactParams.friction_tolerance_growth values to time (physics scenarios, ours)")
    p.add_argument("--mujoco-steps", type=int, default=2000)
    p.add_argument("--integrator", default="implicitfast", choices=["implicitfast", "euler"],
                   help="MuJoCo's integrator (implicitfast keeps its explicit PD stable at 120 Hz)")
    p.add_argument("--self-collision", action="store_true",
                   help="ours: also collide the humanoid's own bodies (MuJoCo does by default: the "
                        "MJCF sets no contype/conaffinity, only excludes)")
    p.add_argument("--cuda-output", choices=["ptx", "cubin"], default=None,
                   help="Warp's CUDA output format (cubin: use kernels precompiled for this arch)")
    p.add_argument("--motions", default=None, help="motion cache (.npz) of the imitation scenario")
    p.add_argument("--out", default=None, help="also write the summary JSON here")
    args = p.parse_args(argv)
    try:  # the values ContactParams refuses are refused before anything runs
        for g in args.friction_tolerance_growths:
            ContactParams(friction_tolerance_growth=g)
    except ValueError as e:
        p.error(f"--friction-tolerance-growths: {e}")
    if args.friction_tolerance_growths != [1.0] and ({"track", "imitation"} & set(args.scenario)):
        p.error("--friction-tolerance-growths applies to the physics scenarios only")
    for needs_motions in ("imitation", "track"):
        if needs_motions in args.scenario and not args.motions:
            p.error(f"--scenario {needs_motions} needs --motions (a cache from python -m warp_sim.data build)")

    import warp as wp

    from warp_sim.humanoid import ASSET

    wp.config.quiet = True
    if args.cuda_output:
        wp.config.cuda_output = args.cuda_output
    wp.init()
    mjcf = args.mjcf or str(ASSET)
    results = []
    meta = {"device": args.device, "device_name": _device_name(args.device), "mjcf": os.path.basename(mjcf),
            "dt": args.dt, "substeps": args.substeps, "steps": args.steps, "warp": wp.__version__}

    def emit(rec):
        rec = {**rec}
        results.append(rec)
        print(json.dumps(rec), flush=True)

    for scenario in args.scenario:
        if scenario == "imitation":
            from eval.env_bench import bench_imitation

            for W in args.worlds:
                for bd in args.block_dims:
                    for layout in args.step_layouts:
                        emit({"engine": "ours", **bench_imitation(args.motions, W, args.device, args.steps,
                                                                  block_dim=bd, step_layout=layout)})
            continue
        if scenario == "track":
            from eval.track_bench import bench_track_mujoco_warp, bench_track_ours

            model = _load(mjcf)
            for W in args.worlds:
                for bd in args.block_dims:
                    for layout, lanes in layout_variants(args.step_layouts, args.tile_lanes):
                        r = bench_track_ours(args.motions, model, W, args.device, args.dt, args.substeps,
                                             args.steps, bd, step_layout=layout, tile_lanes=lanes)
                        emit({"engine": "ours", "scenario": scenario, "worlds": W, **r})
                if "mujoco-warp" in args.vs:
                    try:
                        r = bench_track_mujoco_warp(mjcf, args.motions, model, W, args.device, args.dt, args.substeps,
                                                    args.steps, args.integrator)
                        emit({"engine": "mujoco-warp", "scenario": scenario, "worlds": W, **r})
                    except Exception as e:  # report, keep benchmarking the rest
                        emit({"engine": "mujoco-warp", "scenario": scenario, "worlds": W, "error": repr(e)[:500]})
            continue
        for W in args.worlds:
            model = _prepare_model(_load(mjcf), scenario)
            for bd in args.block_dims:
                for layout, lanes in layout_variants(args.step_layouts, args.tile_lanes):
                    for growth in args.friction_tolerance_growths:
                        r = bench_ours(model, W, args.device, args.dt, args.substeps, args.steps, scenario, bd,
                                       args.self_collision, layout, growth, lanes)
                        emit({"engine": "ours", "scenario": scenario, "worlds": W, **r})
            if "mujoco-warp" in args.vs:
                try:
                    r = bench_mujoco_warp(mjcf, model, W, args.device, args.dt, args.substeps,
                                          args.steps, scenario, args.integrator)
                    emit({"engine": "mujoco-warp", "scenario": scenario, "worlds": W, **r})
                except Exception as e:  # report, keep benchmarking the rest
                    emit({"engine": "mujoco-warp", "scenario": scenario, "worlds": W, "error": repr(e)[:500]})
        if "mujoco" in args.vs:
            model = _prepare_model(_load(mjcf), scenario)
            r = bench_mujoco_c(mjcf, model, args.dt, args.mujoco_steps, scenario, args.integrator)
            emit({"engine": "mujoco-c", "scenario": scenario, "worlds": 1, **r})

    summary = {"meta": meta, "results": results}
    for rec in results:
        if rec["engine"] == "ours" and "world_steps_per_s" in rec:
            base = [b for b in results if b["engine"] == "mujoco-warp" and b["worlds"] == rec["worlds"]
                    and b["scenario"] == rec["scenario"] and "world_steps_per_s" in b]
            if base:
                rec["speedup_vs_mujoco_warp"] = rec["world_steps_per_s"] / base[0]["world_steps_per_s"]
    text = json.dumps(summary, indent=1)
    print(text)
    if args.out:
        from warp_sim.io_atomic import atomic_write_text

        atomic_write_text(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
