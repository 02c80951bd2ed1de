"""Network-only cost of one PPO iteration per sample: the trainer's own PPO class with the
training network sizes, horizon, minibatching and epochs, fed random observations (no env).

    python -m eval.ppo_bench --device cuda:0 --worlds 16384 --precision bf16 --out x.json

One iteration = `horizon` rollout steps (actor + critic forward over all worlds, sampling,
storage writes) + GAE + `mini_epochs` x minibatches of forward + backward + Adam. Timed with
CUDA events after warm-up iterations; prints one JSON object (and writes it to --out).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import time

import torch

from train.config import NetworkConfig, PPOConfig
from train.ppo import PPO
from warp_sim.io_atomic import atomic_write_text


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


class _Timer:
    """Wall seconds of a region; on CUDA measured with events (synchronised once at the end)."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"

    def __enter__(self):
        if self.cuda:
            self.start, self.end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            self.start.record()
        else:
            self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        if self.cuda:
            self.end.record()
        else:
            self.t1 = time.perf_counter()

    def seconds(self) -> float:
        if self.cuda:
            self.end.synchronize()
            return self.start.elapsed_time(self.end) / 1000.0
        return self.t1 - self.t0


def run_bench(device: str, worlds: int, precision: str, obs_dim: int = 934, act_dim: int = 69,
              hidden: tuple[int, ...] = (2048, 1536, 1024, 1024, 512, 512), activation: str = "silu",
              horizon: int = 32, minibatch_size: int = 16384, mini_epochs: int = 6,
              warmup: int = 2, iterations: int = 3, seed: int = 0) -> dict:
    dev = torch.device(device)
    torch.manual_seed(seed)
    cfg = PPOConfig(horizon=horizon, minibatch_size=minibatch_size, mini_epochs=mini_epochs)
    ppo = PPO(obs_dim, act_dim, worlds, cfg, NetworkConfig(hidden, hidden, activation), device=dev,
              precision=precision)
    obs = torch.randn(worlds, obs_dim, device=dev)
    reward = torch.rand(worlds, device=dev)
    no = torch.zeros(worlds, dtype=torch.bool, device=dev)
    info = {"terminated": no, "truncated": no, "diverged": no}

    def rollout():
        with torch.no_grad():
            for _ in range(horizon):
                ppo.act(obs)
                ppo.process_step(reward, no, info)
            ppo.compute_returns(obs)

    rollout_s, update_s = [], []
    for i in range(warmup + iterations):
        with _Timer(dev) as t_roll:
            rollout()
        with _Timer(dev) as t_upd:
            ppo.update()
        if i >= warmup:
            rollout_s.append(t_roll.seconds())
            update_s.append(t_upd.seconds())

    samples = horizon * worlds
    rollout_mean, update_mean = sum(rollout_s) / iterations, sum(update_s) / iterations
    iteration_s = rollout_mean + update_mean
    num_minibatches = samples // min(minibatch_size, samples)
    return {
        "bench": "ppo-network",
        "device": _device_name(dev),
        "torch": torch.__version__,
        "precision": precision,
        "worlds": worlds,
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "hidden": list(hidden),
        "activation": activation,
        "horizon": horizon,
        "minibatch_size": minibatch_size,
        "mini_epochs": mini_epochs,
        "gradient_steps": mini_epochs * num_minibatches,
        "samples_per_iteration": samples,
        "iterations_timed": iterations,
        "rollout_s": rollout_mean,
        "update_s": update_mean,
        "iteration_s": iteration_s,
        "samples_per_s": samples / iteration_s,
        "us_per_sample": 1e6 * iteration_s / samples,
        "rollout_us_per_sample": 1e6 * rollout_mean / samples,
        "update_us_per_sample": 1e6 * update_mean / samples,
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="python -m eval.ppo_bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda:0")
    p.add_argument("--worlds", type=int, default=16384)
    p.add_argument("--precision", choices=("bf16", "tf32", "fp32"), default="bf16")
    p.add_argument("--obs-dim", type=int, default=934)
    p.add_argument("--act-dim", type=int, default=69)
    p.add_argument("--hidden", type=int, nargs="+", default=[2048, 1536, 1024, 1024, 512, 512])
    p.add_argument("--activation", choices=("silu", "relu"), default="silu")
    p.add_argument("--horizon", type=int, default=32)
    p.add_argument("--minibatch-size", type=int, default=16384)
    p.add_argument("--mini-epochs", type=int, default=6)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--out", type=pathlib.Path, default=None, help="also write the JSON here")
    a = p.parse_args(argv)
    result = run_bench(a.device, a.worlds, a.precision, a.obs_dim, a.act_dim, tuple(a.hidden), a.activation,
                       a.horizon, a.minibatch_size, a.mini_epochs, a.warmup, a.iterations)
    text = json.dumps(result, indent=2)
    print(text)
    if a.out is not None:
        atomic_write_text(a.out, text + "\n")
    return result


if __name__ == "__main__":
    main()
