"""The training loop: rollout -> update -> logging -> checkpoint, with exact resume and a
wall-clock limit. The env is anything that follows warp_sim/envs/protocol.py; if it also has
state_dict() / load_state_dict(), its state travels in the checkpoints.

Two switches of the config add to the loop (both off by default, leaving the loop and the
checkpoints of the plain imitator as they were):
- ``cfg.amp.enabled``: an AMP discriminator (train/amp.py) scores every step, the PPO reward
  becomes 0.5 * env reward + 0.5 * style reward, and the discriminator trains in PPO's gradient
  steps; it, its normalizer and its replay buffer are checkpointed (its Adam state is in PPO's).
- ``cfg.mining.enabled``: every clip evaluation (``run.eval_every``) updates a hard-negative
  miner (train/hard_negatives.py), whose weights go to ``env.set_clip_weights``; |Q_hard| and
  its clip names are logged in metrics.jsonl.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import subprocess
import time

import torch

from train import distributed
from train.amp import AMP
from train.hard_negatives import HardNegativeMiner, mining_round
from train.ppo import PPO
from warp_sim.io_atomic import atomic_open, atomic_write_text

CHECKPOINT_KIND = "warp-humanoid-ppo-checkpoint"
CHECKPOINT_VERSION = 1


# ---------------------------------------------------------------------------- file helpers
def note_step_layout_change(path, ckpt: dict, run_cfg, who: str) -> None:
    """Say so when a run resumes with another --step-layout than its checkpoint was written with:
    the layouts compute the same step, but on a GPU their rounding may differ, so the
    continuation need not be bitwise that of the original run."""
    saved = (ckpt.get("config") or {}).get("run", {}).get("step_layout", "fused")
    layout = getattr(run_cfg, "step_layout", "fused")
    if saved != layout:
        print(f"[{who}] note: {path} was written with --step-layout {saved}, this run uses {layout}: "
              "on a GPU the continuation need not be bitwise that of the original run")


def note_config_changes(path, ckpt: dict, section: str, current, who: str) -> None:
    """Say which fields of the config section (e.g. "ppo", "distill") a resumed run sets otherwise
    than its checkpoint's run did: on purpose at the resume, or by a changed default. Either way
    the run no longer continues as it started."""
    saved = (ckpt.get("config") or {}).get(section) or {}
    try:  # a field the checkpoint predates ran at its default then: say when this run sets it otherwise
        defaults = _to_plain(type(current)()) if dataclasses.is_dataclass(current) else {}
    except TypeError:  # required fields
        defaults = {}
    for key, value in (_to_plain(current) or {}).items():
        if key in saved and saved[key] != value:
            print(f"[{who}] note: {path} was trained with {section}.{key} = {saved[key]!r}, this run uses "
                  f"{value!r} (--{section}.{key.replace('_', '-')} sets it)")
        elif saved and key not in saved and key in defaults and defaults[key] != value:
            print(f"[{who}] note: {path} predates {section}.{key} (it ran as {defaults[key]!r}), this run uses "
                  f"{value!r} (--{section}.{key.replace('_', '-')} sets it)")


def save_atomic(path: pathlib.Path, obj) -> None:
    """torch.save through a temp file in the same folder, moved into place when complete."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as f:
        torch.save(obj, f)


def git_revision() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=pathlib.Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=10)
        return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def checkpoint_name(iteration: int) -> str:
    return f"ckpt_{iteration:06d}.pt"


def best_eval_checkpoint(run_dir) -> pathlib.Path | None:
    """The numbered checkpoint of the run's best periodic evaluation: the highest finite eval/succ
    in metrics.jsonl among the evaluations whose ckpt_<iteration>.pt is on disk (the later one on
    a tie), or None when that is the run's last iteration (latest.pt holds it) or there is none.
    A half-written last line (a killed call) is skipped. Training past a peak can lose what it
    reached (hard-negative mining did on 2026-12-21), and latest.pt alone would not show it."""
    run_dir = pathlib.Path(run_dir)
    metrics = run_dir / "metrics.jsonl"
    if not metrics.is_file():
        return None
    lines = metrics.read_text().splitlines()
    best, last = None, -1
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as e:
            if number == len(lines):  # the line a killed writer left
                break
            raise ValueError(f"{metrics}:{number}: not a JSON record ({e.msg})") from None
        last = max(last, int(record["iteration"]))
        succ = record.get("eval/succ")
        if succ is None or not math.isfinite(succ):
            continue
        if not (run_dir / checkpoint_name(int(record["iteration"]))).is_file():
            continue
        if best is None or succ >= best[0]:
            best = (succ, int(record["iteration"]))
    if best is None or best[1] == last:
        return None
    return run_dir / checkpoint_name(best[1])


def rank_state_path(checkpoint_path: pathlib.Path, rank: int) -> pathlib.Path:
    """Where rank > 0 of a multi-process run keeps its own env state and RNG beside a checkpoint."""
    checkpoint_path = pathlib.Path(checkpoint_path)
    return checkpoint_path.with_name(f"{checkpoint_path.stem}.rank{rank}.pt")


def read_rank_state(checkpoint_path, rank: int, checkpoint: dict, device) -> dict | None:
    """This rank's part of a multi-process checkpoint: rank 0's is the checkpoint itself, the
    others' latest.rank<r>.pt beside it (None where that file is missing)."""
    if rank == 0:
        return checkpoint
    path = rank_state_path(checkpoint_path, rank)
    return torch.load(path, map_location=device, weights_only=True) if path.exists() else None


def ranks_restore_together(checkpoint: dict, state: dict | None, world_size: int, iteration: int, device) -> bool:
    """Whether every rank can restore its own env state and RNG exactly: the checkpoint is from
    world_size processes and each rank's state is of its iteration. A collective: all ranks
    decide alike (all restore, or all start fresh envs)."""
    ok = (state is not None and int(checkpoint.get("world_size", 1)) == world_size
          and int(state["iteration"]) == iteration)
    flag = torch.tensor([0 if ok else 1], dtype=torch.int64, device=device)
    return int(distributed.all_reduce_max_(flag).item()) == 0


def fresh_rank_envs(env, miner, seed: int) -> torch.Tensor:
    """A resume whose ranks cannot restore their envs: torch reseeded (seed moves on with the
    rank and iteration, so no random stream repeats), the miner's clip weights (a fresh env
    samples clips uniformly), new episodes. Returns the first observation."""
    torch.manual_seed(seed)
    if miner is not None:
        env.set_clip_weights(miner.weights().to(torch.float32))
    return env.reset()


def append_jsonl(path: pathlib.Path, record: dict) -> dict:
    """Append one record as a line of JSON; returns it as written (NaN, e.g. no episode ended
    yet, becomes null: strict JSON readers reject NaN)."""
    plain = {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in record.items()}
    with open(path, "a") as f:
        f.write(json.dumps(plain) + "\n")
    return plain


def trim_jsonl(path: pathlib.Path, iteration: int) -> int:
    """Before a resumed run logs: keep the records of iterations up to ``iteration`` (the
    checkpoint's) and drop the rest, and a torn last line. A run killed between a log line and its
    next checkpoint would otherwise log those iterations twice, and a torn line would swallow the
    next record. Rewritten atomically; returns how many lines were dropped."""
    if not path.is_file():
        return 0
    kept, dropped = [], 0
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except ValueError:
            record = None
        if isinstance(record, dict) and isinstance(record.get("iteration", 0), int) \
                and record.get("iteration", 0) <= iteration:
            kept.append(line)
        else:
            dropped += 1
    if dropped:
        atomic_write_text(path, "".join(line + "\n" for line in kept))
    return dropped


def resume_metrics_log(out_dir: pathlib.Path, iteration: int, who: str) -> None:
    """A resumed run's metrics.jsonl cut back to its checkpoint (trim_jsonl), said when it was."""
    dropped = trim_jsonl(out_dir / "metrics.jsonl", iteration)
    if dropped:
        print(f"[{who}] dropped {dropped} line(s) of metrics.jsonl past iteration {iteration} "
              f"(logged after the checkpoint; this run logs them again)")


def eval_due_seconds(run, iteration: int, slowest_eval: float) -> float:
    """The time to allow for an evaluation after iteration ``iteration + 1``: the slowest so far
    (with its mining round) when RunConfig ``run`` evaluates then, else 0."""
    return slowest_eval if run.eval_every and (iteration + 1) % run.eval_every == 0 else 0.0


def local_stop_reason(run, iteration: int, samples: int, iteration_seconds: list[float], start_time: float,
                      save_seconds: float, extra_seconds: float = 0.0) -> str | None:
    """Why this process should stop now under RunConfig ``run`` (None: go on). The time limit
    leaves room for the next iteration, the work due after it (``extra_seconds``: an evaluation)
    and a checkpoint, estimated from the slowest recent iteration, evaluation and checkpoint (one
    second for a checkpoint before any was timed)."""
    if run.max_iterations and iteration >= run.max_iterations:
        return "max_iterations"
    if run.max_samples and samples >= run.max_samples:
        return "max_samples"
    if run.time_limit and iteration_seconds:
        estimate = 1.25 * (max(iteration_seconds[-5:]) + extra_seconds) + (save_seconds or 1.0)
        if time.monotonic() - start_time + estimate > run.time_limit:
            return "time_limit"
    return None


def _to_plain(x):
    """Dataclass config -> dict of JSON-able values."""
    if dataclasses.is_dataclass(x):
        return {k: _to_plain(v) for k, v in dataclasses.asdict(x).items()}
    if isinstance(x, dict):
        return {k: _to_plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_to_plain(v) for v in x]
    return x


# ---------------------------------------------------------------------------- episode statistics
class EpisodeStats:
    """Per-iteration sums kept on device (no host reads during the rollout)."""

    def __init__(self, num_worlds: int, device: torch.device):
        self.device = device
        self.episode_return = torch.zeros(num_worlds, device=device)  # running return of each world
        self.reward_term_names: list[str] | None = None
        self.clear()

    def clear(self):
        z = lambda: torch.zeros((), dtype=torch.float64, device=self.device)  # noqa: E731
        self.reward_sum, self.steps = z(), 0
        self.finished, self.truncated, self.length_sum, self.return_sum = z(), z(), z(), z()
        # world-steps that diverged (flagged and reset) and whose contacts overflowed their slots
        self.diverged, self.overflowed = z(), z()
        self.term_sums: dict[str, torch.Tensor] = {}

    @torch.no_grad()
    def add(self, reward: torch.Tensor, done: torch.Tensor, info: dict) -> None:
        ended = done | info["diverged"] if "diverged" in info else done
        ended_f = ended.to(torch.float64)
        self.reward_sum += reward.sum(dtype=torch.float64)
        self.steps += reward.shape[0]
        self.episode_return += reward
        self.return_sum += (self.episode_return.to(torch.float64) * ended_f).sum()
        self.episode_return *= ~ended
        self.finished += ended_f.sum()
        # success = the episode ran out of time (or clip) rather than failing
        success = info["truncated"] & ~info["terminated"] & ended
        if "diverged" in info:
            success = success & ~info["diverged"]
        self.truncated += success.to(torch.float64).sum()
        if "episode_length" in info:
            self.length_sum += info["episode_length"].to(torch.float64).sum()
        if "diverged" in info:
            self.diverged += info["diverged"].sum(dtype=torch.float64)
        if "contact_overflow" in info:
            self.overflowed += info["contact_overflow"].sum(dtype=torch.float64)
        for name, term in info.get("reward_terms", {}).items():
            if name not in self.term_sums:
                self.term_sums[name] = torch.zeros((), dtype=torch.float64, device=self.device)
            self.term_sums[name] += term.sum(dtype=torch.float64)

    _SUMS = ("reward_sum", "finished", "truncated", "length_sum", "return_sum", "diverged", "overflowed")

    def pending_state(self) -> dict:
        """The sums since the last log line, so a resume between two log lines logs what an
        uninterrupted run logs (checkpoint_every need not be a multiple of log_every)."""
        return {"steps": self.steps, **{k: getattr(self, k).clone() for k in self._SUMS},
                "term_sums": {k: v.clone() for k, v in self.term_sums.items()}}

    def load_pending_state(self, state: dict) -> None:
        self.clear()
        self.steps = int(state["steps"])
        for k in self._SUMS:
            getattr(self, k).copy_(state[k].to(self.device))
        self.term_sums = {k: v.to(self.device, torch.float64).clone() for k, v in state["term_sums"].items()}

    def read(self) -> dict:
        """One host read for everything of this iteration."""
        names = sorted(self.term_sums)
        packed = torch.stack([self.reward_sum, self.finished, self.truncated, self.length_sum, self.return_sum,
                              self.diverged, self.overflowed] + [self.term_sums[n] for n in names])
        # summed over ranks (every rank has the same reward terms and steps): the statistics of all worlds
        packed = distributed.all_reduce_sum_(packed).cpu().tolist()
        reward_sum, finished, truncated, length_sum, return_sum, diverged, overflowed = packed[:7]
        steps = max(self.steps * distributed.world_size(), 1)
        out = {
            "mean_reward": reward_sum / steps,
            "episodes": int(finished),
            # NaN when no episode ended in this iteration
            "mean_episode_length": length_sum / finished if finished else float("nan"),
            "mean_episode_return": return_sum / finished if finished else float("nan"),
            "success": truncated / finished if finished else float("nan"),
            # fractions of the iteration's world-steps
            "diverged": diverged / steps,
            "contact_overflow": overflowed / steps,
        }
        for n, v in zip(names, packed[7:]):
            out[f"reward_terms/{n}"] = v / steps
        return out


# ---------------------------------------------------------------------------- runner
def _sum_of_losses(parts: list):
    """One minibatch loss (idx -> (loss, stats)) summing parts; None for none, the part for one."""
    if len(parts) <= 1:
        return parts[0] if parts else None

    def summed(idx):
        loss, stats = parts[0](idx)
        for part in parts[1:]:
            more, more_stats = part(idx)
            loss, stats = loss + more, {**stats, **more_stats}
        return loss, stats

    return summed


class Runner:
    """Owns the loop. cfg has .ppo (PPOConfig), .network (NetworkConfig), .run (RunConfig) and
    optionally .env (a config with to_dict(), stored for export) and .to_dict()."""

    def __init__(self, env, cfg, out_dir: str | os.PathLike | None = None, start_time: float | None = None,
                 evaluator=None, actor=None, mining_support: torch.Tensor | None = None):
        """actor: the policy module in place of the MLP actor (the PHC+ composer).
        mining_support: (clips,) bool, the clips the miner may weight (all when None)."""
        # start_time (time.monotonic()) is when the time limit's clock started: the CLI passes its
        # own start so that building the env counts too.
        self.start_time = time.monotonic() if start_time is None else start_time
        # evaluator(policy) -> {"succ": float, ...}: every clip once with the deterministic
        # policy (train/clip_eval.py), run every cfg.run.eval_every iterations
        self.evaluator = evaluator
        self.last_eval: dict | None = None
        self.env, self.cfg = env, cfg
        self.run_cfg = cfg.run
        self.out_dir = pathlib.Path(out_dir if out_dir is not None else cfg.run.out)
        self.device = torch.device(cfg.run.device)
        # Under torchrun (train/distributed.py): every rank initialises the networks from the same
        # seed (and takes rank 0's parameters to be sure), then draws from its own seed + rank.
        self.rank, self.world_size = distributed.rank(), distributed.world_size()
        self.is_main = self.rank == 0
        torch.manual_seed(cfg.run.seed)
        self.ppo = PPO(env.obs_dim, env.act_dim, env.num_worlds, cfg.ppo, cfg.network, device=self.device,
                       precision=cfg.run.precision, actor=actor)
        # built after PPO, so the actor and critic draw the same initial weights with AMP on or off
        self.amp = self._make_amp(env, cfg)
        self._init_getup(env, cfg)
        if self.world_size > 1:
            distributed.broadcast_module_(self.ppo.actor)
            distributed.broadcast_module_(self.ppo.critic)
            if self.amp is not None:
                distributed.broadcast_module_(self.amp.disc)
            torch.manual_seed(cfg.run.seed + self.rank)
        self.clip_names: list[str] | None = None
        self.miner = self._make_miner(env, cfg, evaluator, mining_support)
        if cfg.run.compile:  # in place, so state_dict keys stay those of the plain modules
            self.ppo.actor.compile()
            self.ppo.critic.compile()
        self.stats = EpisodeStats(env.num_worlds, self.device)
        self.iteration, self.samples = 0, 0
        # the actor learns from this iteration on (later than 0 after a warm start from a policy
        # file, whose critic starts fresh: RunConfig.critic_warmup)
        self.actor_frozen_until = 0
        # the clips this policy has been trained on (this run's and, after --init-from, its
        # source's), recorded in checkpoints and exports so an evaluation can tell a held-out
        # clip from a trained one; partial: the source had no record, so there are more
        motions = getattr(env, "motions", None)
        names = getattr(motions, "clip_names", None) or getattr(env, "clip_names", None)
        self.trained_clips: list[str] | None = sorted(names) if names else None
        self.trained_clips_partial = False
        # samples of all ranks together (each rank steps env.num_worlds worlds)
        self.samples_per_iteration = cfg.ppo.horizon * env.num_worlds * self.world_size
        self.iteration_seconds: list[float] = []
        self.obs = None
        self._writer = None
        self._save_seconds = 0.0  # the slowest checkpoint write so far
        self._eval_seconds = 0.0  # the slowest evaluation (and mining round) so far

    # -- AMP and mining
    def _make_amp(self, env, cfg) -> AMP | None:
        amp_cfg = getattr(cfg, "amp", None)
        if amp_cfg is None or not amp_cfg.enabled:
            return None
        # the discriminator's input: amp_steps frames of amp_obs_dim features each
        amp_obs_dim = int(getattr(env, "amp_obs_dim", 0) or 0) * int(getattr(env, "amp_steps", 1))
        if amp_obs_dim <= 0:
            raise ValueError("ImitateConfig.amp.enabled needs the env's AMP observations "
                             "(ImitateConfig.env.compute_amp_obs = True)")
        env_cfg = getattr(cfg, "env", None)
        task_weight = getattr(env_cfg, "task_reward_weight", 1.0)
        if task_weight != 1.0 and amp_cfg.task_reward_w != 1.0:
            raise ValueError(f"ImitateConfig.env.task_reward_weight is {task_weight} and "
                             f"ImitateConfig.amp.task_reward_w is {amp_cfg.task_reward_w}: the task reward "
                             "would be weighted twice; set one of them to 1")
        amp = AMP(amp_obs_dim, cfg.ppo.horizon, env.num_worlds, amp_cfg, device=self.device,
                  demo_source=getattr(env, "sample_amp_demo", None))
        self.ppo.add_auxiliary(amp.disc)
        return amp

    def _init_getup(self, env, cfg) -> None:
        """AMPConfig.getup_samples: the get-up phase's settings, checked against the env."""
        amp_cfg = getattr(cfg, "amp", None)
        self.getup_samples = int(getattr(amp_cfg, "getup_samples", 0) or 0)
        self._getup_on: bool | None = None  # the phase the env was last set to (None: not yet)
        if not self.getup_samples:
            return
        if self.amp is None:
            raise ValueError("ImitateConfig.amp.getup_samples needs AMP (amp.enabled): the get-up phase's reward "
                             "is the style reward (and amp.getup_task_reward_w times the task reward)")
        env_cfg = getattr(env, "config", None)
        if not hasattr(env, "set_fail_state_starts") or env_cfg is None:
            raise ValueError("ImitateConfig.amp.getup_samples needs an env with fail-state starts "
                             "(ImitationEnv.set_fail_state_starts)")
        # the env's own probabilities, for after the phase
        self._fail_state_after = (env_cfg.recovery_episode_prob, env_cfg.fall_init_prob, env_cfg.far_init_prob)

    def _apply_getup_phase(self) -> bool:
        """Whether this rollout is in the get-up phase; sets the env's fail-state starts when the
        phase changes (a resumed run sets them from its sample count, as the run it continues)."""
        if not self.getup_samples:
            return False
        on = self.samples < self.getup_samples
        if on != self._getup_on:
            self.env.set_fail_state_starts(*((0.0, 1.0, 0.0) if on else self._fail_state_after))
            self._getup_on = on
            if self.is_main:
                w = self.amp.cfg.getup_task_reward_w
                what = ("the env's fail-state starts and the reward mix from here on" if not on else
                        f"every new episode starts fallen, reward {w:g} task + style" if w else
                        "every new episode starts fallen, style reward alone")
                print(f"[runner] get-up phase {'until' if on else 'over at'} {self.getup_samples} samples: {what}",
                      flush=True)
        return on

    def _make_miner(self, env, cfg, evaluator, support) -> HardNegativeMiner | None:
        mining = getattr(cfg, "mining", None)
        if mining is None or not mining.enabled:
            return None
        if not cfg.run.eval_every or (self.is_main and evaluator is None):
            raise ValueError("ImitateConfig.mining.enabled needs the periodic clip evaluation "
                             "(ImitateConfig.run.eval_every > 0 and a clip evaluator)")
        motions = getattr(env, "motions", None)
        names = getattr(motions, "clip_names", None) or getattr(env, "clip_names", None)
        if not names:
            raise ValueError("ImitateConfig.mining.enabled needs an env with clip names (env.motions.clip_names)")
        self.clip_names = list(names)
        return HardNegativeMiner(len(self.clip_names), device=self.device, mode=mining.mode, support=support,
                                 uniform_mix=mining.uniform_mix)

    def _mine(self, failed: torch.Tensor | None) -> dict:
        """One mining round after an evaluation (rank 0's failures; all ranks get its weights)."""
        return mining_round(self.miner, failed, self.env, self.clip_names, self.device)

    # -- config record
    def config_dict(self) -> dict:
        return _to_plain(self.cfg.to_dict() if hasattr(self.cfg, "to_dict") else self.cfg)

    def env_config_dict(self) -> dict:
        env_cfg = getattr(self.cfg, "env", None)
        if env_cfg is None:
            return {}
        return _to_plain(env_cfg.to_dict() if hasattr(env_cfg, "to_dict") else env_cfg)

    # -- checkpoints
    def _rng_state(self) -> dict:
        rng = {"torch_cpu": torch.get_rng_state()}
        if torch.cuda.is_available() and torch.cuda.is_initialized():
            rng["torch_cuda"] = torch.cuda.get_rng_state_all()
        return rng

    def rank_state(self) -> dict:
        """This rank's own part of a multi-process checkpoint (rank 0's is in the checkpoint itself)."""
        state = {"iteration": self.iteration, "world_size": self.world_size, "rank": self.rank,
                 "rng": self._rng_state(), "obs": self.obs.detach().clone() if self.obs is not None else None,
                 "episode_return": self.stats.episode_return.clone(), "stats_pending": self.stats.pending_state()}
        if hasattr(self.env, "state_dict"):
            state["env"] = self.env.state_dict()
        if self.amp is not None:  # each rank keeps its own replay of its own rollouts
            state["amp_replay"] = self.amp.replay.state_dict()
        return state

    def checkpoint(self) -> dict:
        rng = self._rng_state()
        ckpt = {
            "kind": CHECKPOINT_KIND,
            "version": CHECKPOINT_VERSION,
            "iteration": self.iteration,
            "samples": self.samples,
            "world_size": self.world_size,  # the env state, obs and RNG below are rank 0's
            "obs_dim": self.env.obs_dim,
            "act_dim": self.env.act_dim,
            "ppo": self.ppo.state_dict(),
            "network": _to_plain(self.cfg.network),
            "ppo_config": _to_plain(self.cfg.ppo),
            "config": self.config_dict(),
            "env_config": self.env_config_dict(),
            "rng": rng,
            "obs": self.obs.detach().clone() if self.obs is not None else None,
            "episode_return": self.stats.episode_return.clone(),
            "stats_pending": self.stats.pending_state(),  # rank 0's sums since the last log line
        }
        if self.actor_frozen_until:  # a run started from a policy file (RunConfig.critic_warmup)
            ckpt["actor_frozen_until"] = self.actor_frozen_until
        if self.trained_clips is not None:
            ckpt["trained_clips"] = list(self.trained_clips)
            ckpt["trained_clips_partial"] = self.trained_clips_partial
        if hasattr(self.env, "state_dict"):
            ckpt["env"] = self.env.state_dict()
        if self.amp is not None:
            ckpt["amp"] = self.amp.state_dict()
        if self.miner is not None:
            ckpt["mining"] = self.miner.state_dict()
        if self.actor_kind != "mlp":
            ckpt["actor_kind"] = self.actor_kind
        return ckpt

    @property
    def actor_kind(self) -> str:
        """"mlp" (train.networks.Actor) or the custom actor's ``kind`` (the composer's "composer")."""
        return getattr(self.ppo.actor, "kind", "mlp")

    def save(self) -> pathlib.Path:
        """Write ckpt_<iteration>.pt and latest.pt, each atomically (rank 0 only)."""
        path = self.out_dir / checkpoint_name(self.iteration)
        if not self.is_main:  # latest.rank<r>.pt: what an exact resume with the same N needs of this rank
            save_atomic(rank_state_path(self.out_dir / "latest.pt", self.rank), self.rank_state())
            return path
        ckpt = self.checkpoint()
        if self.amp is not None:
            # the AMP replay (1.6 GB at the default 200k x 1960 floats) goes to latest.pt only, what a
            # resume reads; the numbered history keeps everything else
            save_atomic(path, {**ckpt, "amp": self.amp.state_dict(include_replay=False)})
        else:
            save_atomic(path, ckpt)
        save_atomic(self.out_dir / "latest.pt", ckpt)
        return path

    def warm_start(self, path: str | os.PathLike) -> None:
        """Networks, normalisers, learning rate and counts from a warm-start file; the optimizer's
        moments start at zero (train/warm_start.py). From an act-only policy file: its actor and
        observation statistics, a fresh critic that learns alone for run.critic_warmup iterations."""
        from train.warm_start import read_init_source

        meta, parts = read_init_source(path)
        field = "warm_start" if "critic" in parts else "policy"
        if self.actor_kind != "mlp":
            raise ValueError(f"{path}: a warm start holds an MLP actor, this run's actor is {self.actor_kind!r}")
        if meta["obs_dim"] != self.env.obs_dim or meta["act_dim"] != self.env.act_dim:
            raise ValueError(f"{path}: field '{field}.obs_dim'/'act_dim' is {meta['obs_dim']}/{meta['act_dim']}, "
                             f"the env has {self.env.obs_dim}/{self.env.act_dim}")
        network = _to_plain(self.cfg.network)
        # a policy file holds no critic: its network fields are the actor's alone
        keys = network if field == "warm_start" else ("actor_hidden", "activation")
        for key in keys:
            if meta["network"].get(key) != network[key]:
                raise ValueError(f"{path}: field '{field}.network.{key}' is {meta['network'].get(key)!r}, "
                                 f"this run's NetworkConfig.{key} is {network[key]!r}")
        # the same obs_dim/act_dim with another action mode would act on a different PD target
        run_env = self.env_config_dict()
        saved_mode, run_mode = (meta.get("env_config") or {}).get("action_mode"), run_env.get("action_mode")
        if saved_mode is not None and run_mode is not None and saved_mode != run_mode:
            raise ValueError(f"{path}: field 'policy.env_config.action_mode' is {saved_mode!r}, this run's "
                             f"ImitationConfig.action_mode is {run_mode!r}")
        # load_state_dict copies into the existing fp32 parameters and float64 buffers
        self.ppo.actor.load_state_dict(parts["actor"])
        self.ppo.obs_normalizer.load_state_dict(parts["obs_normalizer"])
        if "critic" in parts:
            self.ppo.critic.load_state_dict(parts["critic"])
            self.ppo.value_normalizer.load_state_dict(parts["value_normalizer"])
        if meta["learning_rate"] is not None:
            self.ppo.set_learning_rate(float(meta["learning_rate"]))
        self.iteration, self.samples = int(meta["iteration"]), int(meta["samples"])
        inherited = meta.get("trained_clips")
        if self.trained_clips is not None:
            if inherited is None:
                self.trained_clips_partial = True
            else:
                self.trained_clips = sorted(set(self.trained_clips) | set(inherited))
                self.trained_clips_partial = bool(meta.get("trained_clips_partial", False))
        if "critic" not in parts:
            self.actor_frozen_until = self.iteration + self.run_cfg.critic_warmup

    def load(self, path: str | os.PathLike) -> None:
        from train.policy import read_checkpoint  # validates and names the file on errors

        ckpt = read_checkpoint(path, map_location=self.device)
        for key in ("optimizer", "critic", "value_normalizer"):
            if key not in ckpt["ppo"]:
                raise ValueError(f"{path}: field 'ppo.{key}' missing: not a resumable training checkpoint")
        if ckpt["obs_dim"] != self.env.obs_dim or ckpt["act_dim"] != self.env.act_dim:
            raise ValueError(f"{path}: field 'obs_dim'/'act_dim' is {ckpt['obs_dim']}/{ckpt['act_dim']}, "
                             f"the env has {self.env.obs_dim}/{self.env.act_dim}")
        if ckpt.get("actor_kind", "mlp") != self.actor_kind:
            raise ValueError(f"{path}: field 'actor_kind' is {ckpt.get('actor_kind', 'mlp')!r}, "
                             f"this run's actor is {self.actor_kind!r}")
        self.check_resume_checkpoint(path, ckpt)
        for key, part, switch in (("amp", self.amp, "amp"), ("mining", self.miner, "mining")):
            if (key in ckpt) != (part is not None):
                raise ValueError(f"{path}: field {key!r} is {'present' if key in ckpt else 'missing'} but "
                                 f"ImitateConfig.{switch}.enabled is {part is not None}: resume with the "
                                 "switches the run was started with")
        if self.is_main:
            note_step_layout_change(path, ckpt, self.run_cfg, "runner")
            for section in ("ppo", "amp"):
                if getattr(self.cfg, section, None) is not None:
                    note_config_changes(path, ckpt, section, getattr(self.cfg, section), "runner")
        saved_net, run_net = (ckpt.get("config") or {}).get("network") or {}, _to_plain(self.cfg.network)
        for key in sorted(set(saved_net) & set(run_net)):
            if saved_net[key] != run_net[key]:
                raise ValueError(f"{path}: field 'config.network.{key}' is {saved_net[key]!r}, this run's "
                                 f"NetworkConfig.{key} is {run_net[key]!r}: resume with the run's network")
        try:  # a changed network size, replay capacity or clip count: say which file and what
            self.ppo.load_state_dict(ckpt["ppo"])
            if self.amp is not None:
                self.amp.load_state_dict(ckpt["amp"], where=str(path))
            if self.miner is not None:
                self.miner.load_state_dict(ckpt["mining"])
        except (RuntimeError, ValueError, KeyError) as e:
            raise ValueError(f"{path}: does not fit this run's configuration (resume with the settings the run "
                             f"was started with): {type(e).__name__}: {e}") from e
        self.iteration, self.samples = int(ckpt["iteration"]), int(ckpt["samples"])
        self.actor_frozen_until = int(ckpt.get("actor_frozen_until", 0))  # absent before critic warm-ups
        if "trained_clips" in ckpt:
            self.trained_clips = list(ckpt["trained_clips"])
            self.trained_clips_partial = bool(ckpt.get("trained_clips_partial", False))
        if self.world_size > 1:
            # Several ranks: the networks, optimizer and normalizers above are rank 0's and now every
            # rank's. The env state and RNG are per rank: rank 0's in the checkpoint, the others'
            # in latest.rank<r>.pt. With the same N (and all files of this iteration) each rank
            # restores its own, exactly; otherwise every rank starts fresh envs from its own seed,
            # moved on by the iteration so no random stream repeats (correct, not bitwise).
            state = read_rank_state(path, self.rank, ckpt, self.device)
            if ranks_restore_together(ckpt, state, self.world_size, self.iteration, self.device):
                self._restore_rank_state(state, path)
            else:
                if self.is_main:
                    print(f"[runner] note: {path} is from {ckpt.get('world_size', 1)} process(es) (or a rank's "
                          f"state file is missing); {self.world_size} ranks start fresh envs")
                self._apply_getup_phase()  # fresh episodes of a get-up phase start fallen
                self.obs = fresh_rank_envs(self.env, self.miner, self.cfg.run.seed + self.rank + 1_000_003 * self.iteration)
                self.stats.episode_return.zero_()
            return
        self._restore_rank_state(ckpt, path)

    def check_resume_checkpoint(self, path, ckpt: dict) -> None:
        """A subclass's own checks of a checkpoint it resumes (a ValueError naming path and field)."""

    def _restore_rank_state(self, ckpt: dict, path) -> None:
        """Env state, observation, running returns, then the RNG states (of a checkpoint or a rank file)."""
        if "env" in ckpt and hasattr(self.env, "load_state_dict"):
            try:
                self.env.load_state_dict(ckpt["env"])
            except (RuntimeError, ValueError, KeyError) as e:
                raise ValueError(f"{path}: field 'env' does not fit this run's env (another --num-worlds or "
                                 f"motion set?): {e}") from e
        if ckpt.get("obs") is not None:
            self.obs = ckpt["obs"].to(self.device)
        else:
            self._apply_getup_phase()  # fresh episodes of a get-up phase start fallen
            self.obs = self.env.reset()
        self.stats.episode_return.copy_(ckpt["episode_return"].to(self.device))
        if "stats_pending" in ckpt:  # absent in checkpoints written before it was kept
            self.stats.load_pending_state(ckpt["stats_pending"])
        if self.amp is not None and "amp_replay" in ckpt:  # a rank file (rank 0's replay is in ckpt["amp"])
            self.amp.replay.load_state_dict(ckpt["amp_replay"])
        # RNG last: everything above may have drawn random numbers.
        torch.set_rng_state(ckpt["rng"]["torch_cpu"].cpu())
        if "torch_cuda" in ckpt["rng"] and torch.cuda.is_available():
            states = ckpt["rng"]["torch_cuda"]
            if len(states) == torch.cuda.device_count():
                torch.cuda.set_rng_state_all([s.cpu() for s in states])
            else:
                print(f"[runner] note: {path} holds {len(states)} CUDA RNG states, this machine has "
                      f"{torch.cuda.device_count()} devices; CUDA RNG not restored")

    # -- logging
    def _open_logs(self) -> None:
        if not self.is_main:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.out_dir / "config.json", json.dumps(self.config_dict(), indent=2) + "\n")
        atomic_write_text(self.out_dir / "git.txt", git_revision() + "\n")
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            print("[runner] note: tensorboard is not installed; writing metrics.jsonl only")
        else:
            # a resumed run purges the events logged after its checkpoint, as it does metrics.jsonl
            purge = self.samples + 1 if self.run_cfg.resume else None
            self._writer = SummaryWriter(str(self.out_dir / "tb"), purge_step=purge)

    @torch.no_grad()
    def act_deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The policy's mean action for obs, with the current (frozen) normalizer."""
        with self.ppo._autocast():
            return self.ppo.actor(self.ppo.normalize_obs(obs)).float()

    def _log(self, record: dict) -> None:
        if not self.is_main:
            return
        plain = append_jsonl(self.out_dir / "metrics.jsonl", record)
        if self._writer is not None:
            for k, v in plain.items():
                if isinstance(v, (int, float)) and k != "iteration":
                    self._writer.add_scalar(k, v, record["samples"])
            self._writer.flush()
        print(f"it {record['iteration']:6d} | samples {record['samples']:.3e} | "
              f"{record['samples_per_s']:9.0f} samples/s (rollout {record['rollout_s']:.2f} s, "
              f"update {record['update_s']:.2f} s) | reward {record['mean_reward']:.4f} | "
              f"ep len {record['mean_episode_length']:.1f} | success {record['success']:.3f} | "
              f"loss {record['loss/loss']:.4f} (surr {record['loss/surrogate']:.4f}, "
              f"value {record['loss/value']:.4f}, bounds {record['loss/bounds']:.4f})"
              + "".join(f" | {k} {record[k]:.2e}" for k in ("diverged", "contact_overflow") if record.get(k)),
              flush=True)

    # -- profiling (RunConfig.profile_iteration)
    def _start_profiler(self):
        from torch.profiler import ProfilerActivity, profile

        activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if self.device.type == "cuda" else [])
        profiler = profile(activities=activities)
        profiler.__enter__()
        return profiler

    def _write_profile(self, profiler, rollout_s: float, update_s: float) -> None:
        profiler.__exit__(None, None, None)
        if not self.is_main:
            return
        sort = "self_cuda_time_total" if self.device.type == "cuda" else "self_cpu_time_total"
        table = profiler.key_averages().table(sort_by=sort, row_limit=40)
        header = (f"iteration {self.iteration + 1}: rollout {rollout_s:.3f} s, update {update_s:.3f} s "
                  f"(wall, profiler on)\n")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.out_dir / "profile.txt", header + table + "\n")
        print(f"[runner] wrote {self.out_dir / 'profile.txt'}")

    # -- loop
    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    _STOP_REASONS = (None, "max_iterations", "max_samples", "time_limit")

    def _should_stop(self) -> str | None:
        reason = self._local_stop_reason()
        if self.world_size > 1:
            # the ranks' clocks differ: all stop together when any one would
            code = torch.tensor([self._STOP_REASONS.index(reason)], dtype=torch.int64, device=self.device)
            reason = self._STOP_REASONS[int(distributed.all_reduce_max_(code).item())]
        return reason

    def _local_stop_reason(self) -> str | None:
        return local_stop_reason(self.run_cfg, self.iteration, self.samples, self.iteration_seconds,
                                 self.start_time, self._save_seconds,
                                 eval_due_seconds(self.run_cfg, self.iteration, self._eval_seconds))

    def collect_rollout(self) -> None:
        """horizon env steps with the sampling policy, then the returns (GAE)."""
        obs = self.obs
        getup = self._apply_getup_phase()
        with torch.no_grad():
            for _ in range(self.ppo.cfg.horizon):
                actions = self.ppo.act(obs)
                obs, reward, done, info = self.env.step(actions)
                # PPO learns the mixed reward; the episode statistics keep the env's own
                train_reward = reward if self.amp is None else self.amp.mix_step(self.ppo.storage.step, reward, info,
                                                                                 getup=getup)
                self.ppo.process_step(train_reward, done, info)
                self.stats.add(reward, done, info)
            self.ppo.compute_returns(obs)
        self.obs = obs

    def extra_minibatch_loss(self):
        """A subclass's own loss added to every minibatch: None, or aux_loss(idx) -> (loss,
        stats) as PPO.update takes it (it comes before the discriminator's)."""
        return None

    def update(self) -> dict[str, torch.Tensor]:
        """The PPO update (with the discriminator's loss when AMP is on, and a subclass's
        extra_minibatch_loss); 0-d device tensors."""
        train_actor = self.iteration >= self.actor_frozen_until
        parts = [f for f in (self.extra_minibatch_loss(), self.amp.minibatch_loss if self.amp else None) if f]
        aux_loss = _sum_of_losses(parts)
        if self.amp is not None:
            self.amp.prepare_update()
        losses = self.ppo.update(aux_loss=aux_loss, train_actor=train_actor)
        if self.amp is not None:
            self.amp.finish_update()
            losses.update(self.amp.rollout_stats())
        return losses

    def learn(self) -> dict:
        """Train until a limit is reached; returns the last logged record (plus 'stop_reason')."""
        run = self.run_cfg
        latest = self.out_dir / "latest.pt"
        if run.resume:
            if not latest.exists():
                raise ValueError(f"{latest}: no checkpoint to resume from")
            self.env.reset()  # let the env initialise itself; load() then overwrites its state
            self.load(latest)
            if self.is_main:
                print(f"[runner] resumed from {latest} at iteration {self.iteration}, {self.samples} samples")
                resume_metrics_log(self.out_dir, self.iteration, "runner")
        else:
            if run.init_from:
                self.warm_start(run.init_from)
                if self.is_main:
                    print(f"[runner] warm start from {run.init_from} at iteration {self.iteration}, "
                          f"{self.samples} samples" + (f"; critic alone until iteration {self.actor_frozen_until}"
                                                       if self.actor_frozen_until > self.iteration else ""))
                # the counts go on from the warm start: a limit already reached would train nothing
                for limit, name, what, count in ((run.max_iterations, "max_iterations", "iteration", self.iteration),
                                                 (run.max_samples, "max_samples", "samples", self.samples)):
                    if limit and count >= limit:
                        raise ValueError(f"{run.init_from}: the warm start is at {what} {count}, "
                                         f"RunConfig.{name} is {limit}: nothing would train (the counts go on "
                                         f"from the warm start); give --{name.replace('_', '-')} above {count}")
            if self.miner is not None:  # the first episodes already sample the miner's clips
                self.env.set_clip_weights(self.miner.weights().to(torch.float32))
            self._apply_getup_phase()  # and the first episodes of a get-up phase start fallen
            self.obs = self.env.reset()
        self._open_logs()
        record: dict = {}
        last_log_time, last_log_samples = time.perf_counter(), self.samples
        stop = self._should_stop()
        iterations_here = 0
        while stop is None:
            iterations_here += 1
            profiler = self._start_profiler() if iterations_here == run.profile_iteration else None
            t0 = time.perf_counter()
            self.collect_rollout()
            self._sync()
            t1 = time.perf_counter()
            losses = self.update()
            self._sync()
            t2 = time.perf_counter()
            if profiler is not None:
                self._write_profile(profiler, t1 - t0, t2 - t1)
            self.iteration += 1
            self.samples += self.samples_per_iteration
            self.iteration_seconds.append(t2 - t0)

            eval_record = {}
            t_eval = time.perf_counter()
            # only rank 0 evaluates (it alone is given an evaluator under torchrun)
            if self.evaluator is not None and run.eval_every and self.iteration % run.eval_every == 0:
                te = time.perf_counter()
                self.last_eval = self.evaluator(self.act_deterministic)
                eval_record = {f"eval/{k}": v for k, v in self.last_eval.items() if isinstance(v, (int, float))}
                eval_record["eval/seconds"] = time.perf_counter() - te
                print(f"[runner] eval at iteration {self.iteration}: " +
                      ", ".join(f"{k} {v:.4f}" for k, v in eval_record.items()))
            if self.miner is not None and self.iteration % run.eval_every == 0:
                eval_record.update(self._mine(self.last_eval["failed"] if self.is_main else None))
                if self.is_main:
                    print(f"[runner] hard negatives: |Q_hard| = {eval_record['mining/q_hard_size']}")
            if eval_record:
                self._eval_seconds = max(self._eval_seconds, time.perf_counter() - t_eval)

            if self.iteration % run.log_every == 0 or self._should_stop() is not None:
                now = time.perf_counter()
                # end to end since the last log line (logging and checkpoints included)
                record = {"iteration": self.iteration, "samples": self.samples,
                          "samples_per_s": (self.samples - last_log_samples) / (now - last_log_time),
                          "rollout_s": t1 - t0, "update_s": t2 - t1,
                          "wall_s": time.monotonic() - self.start_time}
                if self.getup_samples:
                    record["getup_phase"] = float(bool(self._getup_on))
                record.update(self.stats.read())
                loss_stack = distributed.all_reduce_sum_(torch.stack(list(losses.values())).float()) / self.world_size
                loss_values = loss_stack.cpu().tolist()  # mean over ranks
                # PPO's own terms as loss/<name>; others (amp/...) keep their prefixed names
                record.update({(k if "/" in k else f"loss/{k}"): v for k, v in zip(losses, loss_values)})
                record.update(eval_record)
                self._log(record)
                eval_record = {}
                self.stats.clear()
                last_log_time, last_log_samples = time.perf_counter(), self.samples
            if eval_record and self.is_main:  # an evaluation in an iteration that logged nothing else
                append_jsonl(self.out_dir / "metrics.jsonl",
                             {"iteration": self.iteration, "samples": self.samples, **eval_record})
            if run.checkpoint_every and self.iteration % run.checkpoint_every == 0:
                ts = time.perf_counter()
                self.save()
                self._save_seconds = max(self._save_seconds, time.perf_counter() - ts)
            stop = self._should_stop()
        # the final state is always on disk (a no-op rewrite if the last iteration just saved)
        if not (run.checkpoint_every and self.iteration % run.checkpoint_every == 0 and self.iteration_seconds):
            self.save()
        if self._writer is not None:
            self._writer.close()
        if self.is_main:
            print(f"[runner] stopped ({stop}) at iteration {self.iteration}, {self.samples} samples")
        record = dict(record)
        record["stop_reason"] = stop
        return record
