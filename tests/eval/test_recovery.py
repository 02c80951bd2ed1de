"""The recovery metric (eval/recovery.py) against a numpy oracle on a scripted trajectory, the
--recovery CLI with a fake env, and the fail-state starts of the real env."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from eval import imitation
from tests.warp_sim.envs.test_imitation import motions_path  # noqa: F401 (fixture)
from eval.recovery import RecoveryTracker, evaluate_recovery, recovery_config
from warp_sim.envs.config import EVAL_EXCLUDE
from warp_sim.humanoid import BODY_NAMES

NB, DT = 24, 1.0 / 30.0
EVAL = np.array([n not in EVAL_EXCLUDE for n in BODY_NAMES])


def scripted(num_steps=40, seed=0):
    """(T + 1, N, 24, 3) sim and reference positions of 6 episodes. The reference is held still;
    each episode's bodies sit d_e(k) metres off along a random direction per body:
      0: 1.2 m, closing 0.05 m a step (within 0.5 m from step 14 on)
      1: 0.895 m, closing 0.01 m a step (within at step 40, the last)
      2: stays 2 m away (never)
      3: starts at 0.3 m (recovered at step 0)
      4: dips to 0.45 m at step 5 only, then moves off (the first time counts)
      5: the eval bodies close in by step 10 while toes and hands stay 3 m off (not in the mean)"""
    rng = np.random.default_rng(seed)
    ref = rng.normal(size=(6, NB, 3))
    direction = rng.normal(size=(6, NB, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    k = np.arange(num_steps + 1)[:, None]
    d = np.stack([1.2 - 0.05 * k[:, 0], 0.895 - 0.01 * k[:, 0], np.full(num_steps + 1, 2.0),
                  np.full(num_steps + 1, 0.3), np.where(k[:, 0] == 5, 0.45, 1.0),
                  np.maximum(1.5 - 0.1 * k[:, 0], 0.2)], axis=1)  # (T + 1, 6)
    per_body = np.repeat(d[:, :, None], NB, axis=2)
    per_body[:, 5, ~EVAL] = 3.0
    sim = ref[None] + per_body[..., None] * direction[None]
    return sim, np.broadcast_to(ref, sim.shape).copy()


def oracle(sim, ref, distance, dt):
    dist = np.linalg.norm(sim - ref, axis=-1)[:, :, EVAL].mean(axis=-1)  # (T + 1, N)
    within = dist <= distance
    first = np.where(within.any(axis=0), within.argmax(axis=0), -1)
    rec = first >= 0
    return first, rec.mean(), (first[rec] * dt).mean() if rec.any() else None


def test_tracker_matches_numpy_oracle():
    sim, ref = scripted()
    T = sim.shape[0] - 1
    tracker = RecoveryTracker(6, T, 0.5, DT)
    tracker.begin(torch.tensor(sim[0]), torch.tensor(ref[0]))
    for k in range(1, T + 1):
        tracker.update(torch.tensor(sim[k]), torch.tensor(ref[k]))
    tracker.update(torch.tensor(ref[0]), torch.tensor(ref[0]))  # past the time limit: ignored
    got = tracker.result()
    first, success, mean_time = oracle(sim, ref, 0.5, DT)
    assert got["recover_step"] == first.tolist()
    assert got["recover_step"][2] == -1 and got["recover_step"][3] == 0 and got["recover_step"][4] == 5
    assert got["recover_step"][0] == 14 and got["recover_step"][1] == 40 and got["recover_step"][5] == 10
    assert got["success"] == pytest.approx(success) and got["recovered"] == 5 and got["already_within"] == 1
    assert got["mean_time_s"] == pytest.approx(mean_time, rel=1e-9)
    assert got["time_limit_s"] == pytest.approx(T * DT)
    # a shorter limit: episode 1 (step 40) is cut, the mean moves accordingly
    short = RecoveryTracker(6, 20, 0.5, DT)
    short.begin(torch.tensor(sim[0]), torch.tensor(ref[0]))
    for k in range(1, 21):
        short.update(torch.tensor(sim[k]), torch.tensor(ref[k]))
    f20, s20, t20 = oracle(sim[:21], ref[:21], 0.5, DT)
    assert short.result()["recover_step"] == f20.tolist() and short.result()["success"] == pytest.approx(s20)
    assert short.result()["mean_time_s"] == pytest.approx(t20)
    none = RecoveryTracker(2, 3, 0.01, DT)
    none.update(torch.tensor(sim[1, :2]), torch.tensor(ref[1, :2]))
    assert none.result()["success"] == 0.0 and none.result()["mean_time_s"] is None


class ScriptedEnv:
    """Replays the scripted trajectory as an env (obs are the step index)."""

    def __init__(self, sim, ref):
        self.sim, self.ref, self.k = sim, ref, 0
        self.num_worlds, self.obs_dim, self.act_dim = sim.shape[1], 3, 2

    @property
    def current_body_pos(self):
        return torch.tensor(self.sim[self.k])

    @property
    def current_ref_body_pos(self):
        return torch.tensor(self.ref[self.k])

    def reset(self):
        self.k = 0
        return torch.zeros(self.num_worlds, 3)

    def step(self, actions):
        assert actions.shape == (self.num_worlds, 2)
        self.k += 1
        info = {"body_pos": torch.tensor(self.sim[self.k]), "ref_body_pos": torch.tensor(self.ref[self.k])}
        z = torch.zeros(self.num_worlds)
        return torch.full((self.num_worlds, 3), float(self.k)), z, z.bool(), info


class ZeroPolicy:
    obs_dim, act_dim, env_config = 3, 2, {"substeps": 4}

    def __call__(self, obs):
        return torch.zeros(obs.shape[0], 2)


def test_a_diverged_episode_never_counts_as_recovered():
    sim, ref = scripted()
    tracker = RecoveryTracker(6, 20, 0.5, DT)
    tracker.begin(torch.tensor(sim[0]), torch.tensor(ref[0]))
    for k in range(1, 21):
        # episode 0 diverges at step 3 (before its recovery at 14) and is then parked on the
        # reference; episode 3 (recovered at step 0) diverges later, which does not undo it
        diverged = torch.zeros(6, dtype=torch.bool)
        diverged[0] = k == 3
        diverged[3] = k == 5
        pos = torch.tensor(sim[k])
        if k >= 3:
            pos[0] = torch.tensor(ref[k][0])
        tracker.update(pos, torch.tensor(ref[k]), diverged)
    steps = tracker.recover_step.tolist()
    assert steps[0] == -1 and steps[3] == 0 and steps[5] == 10


def test_evaluate_recovery_and_cli(tmp_path, monkeypatch, capsys):
    sim, ref = scripted()
    result = evaluate_recovery(ZeroPolicy(), lambda n: ScriptedEnv(sim, ref), 6, 1.0, 0.5, DT, "cpu")
    first, success, mean_time = oracle(sim[:31], ref[:31], 0.5, DT)  # 1 s = 30 steps
    assert result["recover_step"] == first.tolist() and result["success"] == pytest.approx(success)

    built = []

    def make_env(library, n, device, config, seed, step_layout="fused"):
        assert step_layout == "fused"  # the CLI's default reaches the env
        built.append((n, config, seed))
        return ScriptedEnv(sim, ref)

    monkeypatch.setattr(imitation, "load_any_policy", lambda path, device: ZeroPolicy())
    monkeypatch.setattr(imitation, "_load_library", lambda path, device, split: object())
    monkeypatch.setattr(imitation, "_make_recovery_env", make_env)
    ckpt, motions, out = tmp_path / "p.pt", tmp_path / "m.npz", tmp_path / "rec.json"
    ckpt.write_bytes(b"x")
    motions.write_bytes(b"x")
    imitation.main(["--ckpt", str(ckpt), "--motions", str(motions), "--device", "cpu", "--recovery", "both",
                    "--episodes", "6", "--recovery-time", "1.0", "--far-distance", "2", "4", "--seed", "5",
                    "--out", str(out)])
    (n, fallen_cfg, seed), (_, far_cfg, _) = built
    assert n == 6 and seed == 5
    assert fallen_cfg.fall_init_prob == 1.0 and fallen_cfg.far_init_prob == 0.0
    assert far_cfg.far_init_prob == 1.0 and (far_cfg.far_init_min_distance, far_cfg.far_init_max_distance) == (2, 4)
    for c in (fallen_cfg, far_cfg):  # the reference held for the whole 1 s, evaluation protocol
        assert c.recovery_steps == 30 and c.use_eval_rule and not c.random_heading
    d = json.loads(out.read_text())
    assert set(d["recovery"]) == {"fallen", "far"}
    assert d["recovery"]["far"]["success"] == pytest.approx(success)
    assert d["recovery"]["far"]["mean_time_s"] == pytest.approx(mean_time)
    assert "success %" in capsys.readouterr().out


def test_real_env_fail_state_starts(motions_path):  # noqa: F811
    from warp_sim.data.library import MotionLibrary
    from warp_sim.envs import ImitationConfig, ImitationEnv

    lib = MotionLibrary.load(motions_path, "cpu")
    base = ImitationConfig(zero_out_far=True)
    for mode in ("fallen", "far"):
        cfg = recovery_config(base, mode, 6, (1.0, 3.0))
        assert cfg.zero_out_far and cfg.recovery_steps == 6

        def make_env(n, cfg=cfg):
            return ImitationEnv(lib, n, device="cpu", config=dataclasses.replace(cfg, fall_pool_size=4), seed=1)

        env = make_env(4)
        env.reset()
        start = RecoveryTracker(4, 1, 0.5, DT).mean_distance(env.current_body_pos, env.current_ref_body_pos)
        ref0 = env.current_ref_body_pos.clone()
        for _ in range(3):  # the target is fixed: fallen and far starts both hold their reference
            env.step(torch.zeros(4, 69))
        assert (env._t["progress"] == 0).all(), mode
        torch.testing.assert_close(env.current_ref_body_pos, ref0)
        env.reset()
        if mode == "far":  # standing in the reference pose, moved 1 - 3 m: every body that far
            assert ((start > 1.0 - 1e-3) & (start < 3.0 + 1e-3)).all(), start
        else:  # lying on the ground under a standing reference
            assert (env.sim.qpos[:, 2] < 0.6).all() and (start > 0.5).all(), start
        result = evaluate_recovery(lambda obs: torch.zeros(obs.shape[0], 69), make_env, 4, 0.2, 0.5, DT, "cpu")
        assert result["episodes"] == 4 and result["time_limit_s"] == pytest.approx(0.2)
        assert result["recovered"] == 0  # a zero action neither stands up nor walks 1 m in 0.2 s
