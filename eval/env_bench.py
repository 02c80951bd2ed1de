"""Imitation-environment throughput: env control-steps/s and the cost of each stage.

    python -m eval.bench --scenario imitation --device cuda:0 --worlds 4096 16384 65536 --motions motions.npz

A control step is the whole env step (4 physics steps, observations, rewards, resets) of one
world, with actions from a fixed random policy (uniform in [-0.5, 0.5], redrawn each step on the
device; no network). Stage costs are timed with CUDA events around each stage (on the CPU with
the host clock) and reported in ns per world control-step; the physics-only figure of the same
run steps the same worlds with ``Simulator.step`` alone.
"""

from __future__ import annotations

import time

STAGES = ("physics", "rewards", "resets", "observations")


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_imitation(motions, num_worlds: int, device: str, steps: int, warmup: int = 20, seed: int = 0,
                    self_collision: bool = True, block_dim: int = 64, step_layout: str = "fused") -> dict:
    import torch

    from warp_sim.envs import ImitationConfig, ImitationEnv

    cfg = ImitationConfig(self_collision=self_collision)
    env = ImitationEnv(motions, num_worlds, device=device, config=cfg, seed=seed, block_dim=block_dim,
                       step_layout=step_layout)
    dev = env.device
    gen = torch.Generator(device=dev)
    gen.manual_seed(seed)
    actions = torch.empty(num_worlds, env.act_dim, device=dev)

    def policy():
        return actions.uniform_(-0.5, 0.5, generator=gen)

    env.reset()
    for _ in range(warmup):
        env.step(policy())
    _sync(dev)

    # whole env steps
    t0 = time.perf_counter()
    dones = torch.zeros((), device=dev)
    for _ in range(steps):
        _, reward, done, _ = env.step(policy())
        dones += done.sum()
    _sync(dev)
    env_s = time.perf_counter() - t0
    finite = bool(torch.isfinite(env.obs).all().item())

    # stage by stage, the same calls as env.step
    stage_s = dict.fromkeys(STAGES, 0.0)
    calls = {"physics": lambda: env.step_physics(policy()), "rewards": env.step_rewards,
             "resets": env.step_resets, "observations": env.step_observations}
    if dev.type == "cuda":
        ev = [torch.cuda.Event(enable_timing=True) for _ in range(len(STAGES) + 1)]
        for _ in range(steps):
            ev[0].record()
            for i, name in enumerate(STAGES):
                calls[name]()
                ev[i + 1].record()
            torch.cuda.synchronize(dev)
            for i, name in enumerate(STAGES):
                stage_s[name] += ev[i].elapsed_time(ev[i + 1]) / 1000.0
    else:
        for _ in range(steps):
            for name in STAGES:
                t = time.perf_counter()
                calls[name]()
                stage_s[name] += time.perf_counter() - t

    # physics only, same worlds and states
    sim = env.sim
    _sync(dev)
    t0 = time.perf_counter()
    for _ in range(steps):
        sim.step()
    _sync(dev)
    physics_s = time.perf_counter() - t0
    contacts_mean = float(sim.contact_count.float().mean().item())
    # last, so that a failed capture cannot spoil the figures above
    graph = _try_graph(env, policy, steps) if dev.type == "cuda" else {"cuda_graph": "not on cpu"}
    n = num_worlds * steps
    return {
        "scenario": "imitation", "worlds": num_worlds, "steps": steps, "device": str(env.sim.device),
        "self_collision": self_collision, "block_dim": block_dim, "step_layout": step_layout, "substeps": env.sim.substeps,
        # the tiled layout's threads per world (the Simulator's default here), as eval.bench records it
        "tile_lanes": getattr(env.sim, "tile_lanes", None) if step_layout == "tiled" else None,
        "env_control_steps_per_s": n / env_s,
        "physics_only_world_steps_per_s": n * env.sim.substeps / physics_s,
        "physics_only_control_steps_per_s": n / physics_s,
        "stage_ns_per_world_control_step": {k: 1e9 * v / n for k, v in stage_s.items()},
        "episodes_ended_per_control_step": float(dones.item()) / n,
        "contacts_mean": contacts_mean,
        "obs_finite": finite, "diverged_worlds_now": int(sim.diverged.sum().item()), **graph,
    }


def _try_graph(env, policy, steps: int) -> dict:
    """Capture one whole env step (torch and Warp work on one stream) in a CUDA graph and time
    its replays; reports the failure instead when capture is not possible."""
    import torch
    import warp as wp

    dev = env.device
    try:
        stream = torch.cuda.Stream(dev)
        # one Warp stream object for the scope and both capture calls: Warp finds an ongoing
        # capture by this object, not by the CUDA handle (a second wrapper of the same torch
        # stream made capture_end fail with "Graph capture is not active on this stream")
        wp_stream = wp.stream_from_torch(stream)
        actions = policy().clone()
        with torch.cuda.stream(stream), wp.ScopedStream(wp_stream):
            for _ in range(3):
                env.step(actions)
            torch.cuda.synchronize(dev)
            g = torch.cuda.CUDAGraph()
            if hasattr(g, "register_generator_state"):
                g.register_generator_state(env._gen)
            with torch.cuda.graph(g, stream=stream):
                wp.capture_begin(device=env.wp_device, stream=wp_stream, external=True)
                env.step(actions)
                wp.capture_end(device=env.wp_device, stream=wp_stream)
            g.replay()
            torch.cuda.synchronize(dev)
            t0 = time.perf_counter()
            for _ in range(steps):
                actions.uniform_(-0.5, 0.5)
                g.replay()
            torch.cuda.synchronize(dev)
            el = time.perf_counter() - t0
        ok = bool(torch.isfinite(env.obs).all().item())
        return {"cuda_graph": "captured", "graph_env_control_steps_per_s": env.num_worlds * steps / el,
                "graph_obs_finite": ok}
    except Exception as e:  # report and go on: the plain launches are measured above
        return {"cuda_graph": "failed", "cuda_graph_error": repr(e)[:300]}
