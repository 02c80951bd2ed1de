"""The imitate CLI: typed overrides, and a full run (env replaced by the fake one) with export."""

import json

import pytest
import torch

import warp_sim.envs
from fake_tracking_env import FakeTrackingEnv
from train import imitate
from train.policy import load_policy


def test_cli_overrides_reach_the_config():
    args = imitate.tyro.cli(imitate.ImitateArgs, args=[
        "--motions", "m.npz", "--out", "runs/x", "--num-worlds", "8", "--time-limit", "60", "--resume",
        "--ppo.learning-rate", "1e-4", "--ppo.clip-value", "--network.actor-hidden", "32", "16",
        "--env.k-pos", "50"])
    cfg = args.config()
    assert cfg.motions == "m.npz" and cfg.run.out == "runs/x" and cfg.run.num_worlds == 8
    assert cfg.run.time_limit == 60.0 and cfg.run.resume
    assert cfg.ppo.learning_rate == 1e-4 and cfg.ppo.clip_value
    assert cfg.network.actor_hidden == (32, 16) and cfg.env.k_pos == 50.0


def test_main_trains_and_exports(tmp_path, monkeypatch):
    built = {}

    def fake_env(motions, num_worlds, device, config, seed, step_layout):
        built.update(motions=motions, num_worlds=num_worlds, k_pos=config.k_pos, seed=seed, step_layout=step_layout)
        return FakeTrackingEnv(num_worlds, device=device)

    monkeypatch.setattr(warp_sim.envs, "ImitationEnv", fake_env)
    monkeypatch.setattr(imitate, "load_training_motions", lambda path, split, device: f"{path}:{split}:{device}")
    out, export = tmp_path / "run", tmp_path / "policy.safetensors"
    imitate.main(["--motions", "m.npz", "--out", str(out), "--num-worlds", "32", "--device", "cpu",
                  "--precision", "fp32", "--max-iterations", "2", "--ppo.horizon", "4", "--ppo.minibatch-size", "64",
                  "--ppo.mini-epochs", "1", "--network.actor-hidden", "16", "--network.critic-hidden", "16",
                  "--env.k-pos", "50", "--step-layout", "compact", "--export", str(export)])
    assert built == {"motions": "m.npz:train:cpu", "num_worlds": 32, "k_pos": 50.0, "seed": 0, "step_layout": "compact"}
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 2
    assert json.loads((out / "config.json").read_text())["network"]["actor_hidden"] == [16]
    policy = load_policy(export, expect_obs_dim=4)
    assert policy.env_config["k_pos"] == 50.0
    assert policy(torch.zeros(3, 4)).shape == (3, 2)


def test_the_clip_evaluation_can_take_its_own_step_layout(tmp_path, monkeypatch):
    built = []

    def fake_env(motions, num_worlds, device, config, seed, step_layout):
        built.append((config.use_eval_rule, step_layout))
        env = FakeTrackingEnv(num_worlds, device=device)
        env.motions = Motions()
        return env

    class Motions:
        num_clips = 3

        def clip_steps(self, dt):
            return torch.tensor([4, 4, 4])

    monkeypatch.setattr(warp_sim.envs, "ImitationEnv", fake_env)
    monkeypatch.setattr(imitate, "load_training_motions", lambda path, split, device: Motions())
    for extra, evaluated_with in (([], "compact"), (["--eval-step-layout", "tiled"], "tiled")):
        built.clear()
        cfg = imitate.tyro.cli(imitate.ImitateArgs, args=[
            "--motions", "m.npz", "--device", "cpu", "--eval-every", "5", "--step-layout", "compact", *extra]).config()
        env, evaluator = imitate.make_rank_env(cfg, 0)
        assert evaluator is not None and built == [(False, "compact"), (True, evaluated_with)]
    from train.config import RunConfig

    with pytest.raises(ValueError, match="RunConfig.eval_step_layout must be"):
        RunConfig(eval_step_layout="tiles")


def test_amp_and_mining_switches():
    from train.config import ImitateConfig

    plain = imitate.tyro.cli(imitate.ImitateArgs, args=["--motions", "m.npz"]).config()
    assert not plain.amp.enabled and not plain.mining.enabled and not plain.env.compute_amp_obs
    cfg = imitate.tyro.cli(imitate.ImitateArgs, args=[
        "--motions", "m.npz", "--amp.enabled", "--amp.disc-hidden", "64", "--mining.enabled", "--mining.mode",
        "hard", "--eval-every", "10"]).config()
    assert cfg.amp.enabled and cfg.amp.disc_hidden == (64,) and cfg.env.compute_amp_obs  # switched on with AMP
    assert cfg.mining.enabled and cfg.mining.mode == "hard"
    # a config.json of a run before AMP existed has neither section: both stay off
    old = plain.to_dict()
    del old["amp"], old["mining"]
    assert ImitateConfig.from_dict(old) == plain
    import pytest

    with pytest.raises(ValueError, match=r"ImitateConfig.amp: unknown fields \['disc_size'\]"):
        ImitateConfig.from_dict({"amp": {"disc_size": 3}})


def test_a_run_trains_on_the_training_split_only(tmp_path):
    """The cache's test clips are never sampled (nor evaluated) in training unless --split all."""
    import numpy as np
    import pytest

    from warp_sim.data import library as L
    from warp_sim.humanoid import smpl_humanoid, standing_qpos

    model = smpl_humanoid()
    q = np.repeat(standing_qpos(model)[None], 6, axis=0)
    clips = [{"name": n, "qpos": q, "fps": 30.0, "split": s}
             for n, s in (("a", L.SPLIT_TRAIN), ("b", L.SPLIT_TEST), ("c", L.SPLIT_TRAIN))]
    path = tmp_path / "m.npz"
    L.build_motion_data(model, clips).save(path)
    assert imitate.load_training_motions(str(path), "train", "cpu").clip_names == ["a", "c"]
    assert imitate.load_training_motions(str(path), "all", "cpu").clip_names == ["a", "b", "c"]
    only_test = tmp_path / "t.npz"
    L.build_motion_data(model, clips[1:2]).save(only_test)
    with pytest.raises(ValueError, match=r"t\.npz: no clip in the training split \(field 'clip_split'\)"):
        imitate.load_training_motions(str(only_test), "train", "cpu")
    cfg = imitate.tyro.cli(imitate.ImitateArgs, args=["--motions", "m.npz", "--split", "all"]).config()
    assert cfg.split == "all"
    with pytest.raises(ValueError, match="ImitateConfig.split must be 'train' or 'all'"):
        imitate.ImitateConfig(split="test")


def test_step_layout_choices_are_the_simulators():
    """train/ names the layouts without importing warp; they must stay the simulator's."""
    import typing

    import pytest

    from train.config import RunConfig, StepLayout
    from warp_sim.simulator import STEP_LAYOUTS

    assert typing.get_args(StepLayout) == STEP_LAYOUTS
    with pytest.raises(ValueError, match="RunConfig.step_layout"):
        RunConfig(step_layout="tiles")
    with pytest.raises(SystemExit):  # the CLI refuses it before anything loads
        imitate.tyro.cli(imitate.ImitateArgs, args=["--motions", "m.npz", "--step-layout", "tiles"])


def test_runs_from_a_policy_or_a_checkpoint_take_its_env_settings(tmp_path, monkeypatch, capsys):
    """--init-from and --resume take the file's action mode and residual clamp (the settings its
    actions mean something in) where the command gives the defaults; a value given is kept."""
    built = []

    def fake_env(motions, num_worlds, device, config, seed, step_layout):
        built.append((config.action_mode, config.residual_clamp))
        return FakeTrackingEnv(num_worlds, device=device)

    monkeypatch.setattr(warp_sim.envs, "ImitationEnv", fake_env)
    monkeypatch.setattr(imitate, "load_training_motions", lambda path, split, device: path)
    small = ["--motions", "m.npz", "--num-worlds", "16", "--device", "cpu", "--precision", "fp32", "--ppo.horizon", "4",
             "--ppo.minibatch-size", "32", "--ppo.mini-epochs", "1", "--network.actor-hidden", "16",
             "--network.critic-hidden", "16"]
    first, policy = tmp_path / "first", tmp_path / "policy.safetensors"
    imitate.main(small + ["--out", str(first), "--max-iterations", "2", "--env.action-mode", "residual",
                          "--env.residual-clamp", "0.5", "--export", str(policy)])
    assert built[-1] == ("residual", 0.5)
    capsys.readouterr()
    # a new run from the exported policy, no env flags
    imitate.main(small + ["--out", str(tmp_path / "second"), "--max-iterations", "3", "--init-from", str(policy)])
    assert built[-1] == ("residual", 0.5)
    assert "[imitate] the run takes action_mode = 'residual', residual_clamp = 0.5 from" in capsys.readouterr().out
    # the first run resumed without its flags builds the same env again, with its world count
    no_worlds = [a for i, a in enumerate(small) if a != "--num-worlds" and small[i - 1] != "--num-worlds"]
    imitate.main(no_worlds + ["--out", str(first), "--max-iterations", "3", "--resume"])
    assert built[-1] == ("residual", 0.5)
    assert "num_worlds = 16" in capsys.readouterr().out
    # a value given on purpose stays, a default value too (and a different action mode is refused)
    imitate.main(small + ["--out", str(tmp_path / "third"), "--max-iterations", "3", "--init-from", str(policy),
                          "--env.residual-clamp", "0.25"])
    assert built[-1] == ("residual", 0.25)
    with pytest.raises(ValueError, match=r"field 'policy.env_config.action_mode' is 'residual', this run's "
                                         r"ImitationConfig.action_mode is 'phc'"):
        imitate.main(small + ["--out", str(tmp_path / "fourth"), "--max-iterations", "3", "--init-from", str(policy),
                              "--env.action-mode", "phc"])


def test_a_resumed_run_keeps_every_env_setting_of_its_checkpoint(tmp_path, monkeypatch, capsys):
    """--resume without the first call's --env flags builds the env it started with (fail-state
    starts, rewards, termination as well as the action contract); a flag given anew wins, and
    the run says it differs from the checkpoint's."""
    built = []

    def fake_env(motions, num_worlds, device, config, seed, step_layout):
        built.append((config.recovery_episode_prob, config.energy_coef, config.termination_distance))
        return FakeTrackingEnv(num_worlds, device=device)

    monkeypatch.setattr(warp_sim.envs, "ImitationEnv", fake_env)
    monkeypatch.setattr(imitate, "load_training_motions", lambda path, split, device: path)
    small = ["--motions", "m.npz", "--num-worlds", "16", "--device", "cpu", "--precision", "fp32", "--ppo.horizon", "4",
             "--ppo.minibatch-size", "32", "--ppo.mini-epochs", "1", "--network.actor-hidden", "16",
             "--network.critic-hidden", "16", "--out", str(tmp_path / "run")]
    imitate.main(small + ["--max-iterations", "1", "--env.recovery-episode-prob", "0.3", "--env.energy-coef", "1e-4",
                          "--env.termination-distance", "0.3"])
    capsys.readouterr()
    imitate.main(small + ["--max-iterations", "2", "--resume"])
    assert built[-1] == (0.3, 1e-4, 0.3)
    out = capsys.readouterr().out
    assert "recovery_episode_prob = 0.3" in out and "energy_coef = 0.0001" in out and "was trained with" not in out
    imitate.main(small + ["--max-iterations", "3", "--resume", "--env.energy-coef", "2e-4"])
    assert built[-1] == (0.3, 2e-4, 0.3)
    assert "was trained with env.energy_coef = 0.0001, this run uses 0.0002 (--env.energy-coef sets it)" \
        in capsys.readouterr().out


def test_resume_from_a_truncated_checkpoint_names_it(tmp_path, monkeypatch):
    """A latest.pt cut short (a full disk, a copy interrupted): a ValueError naming the file and
    the numbered checkpoint that can replace it, not torch's reader error."""
    monkeypatch.setattr(warp_sim.envs, "ImitationEnv",
                        lambda motions, num_worlds, device, config, seed, step_layout: FakeTrackingEnv(num_worlds))
    monkeypatch.setattr(imitate, "load_training_motions", lambda path, split, device: path)
    run = tmp_path / "run"
    small = ["--motions", "m.npz", "--num-worlds", "16", "--device", "cpu", "--precision", "fp32", "--ppo.horizon", "4",
             "--ppo.minibatch-size", "32", "--ppo.mini-epochs", "1", "--network.actor-hidden", "16",
             "--network.critic-hidden", "16", "--out", str(run), "--checkpoint-every", "1"]
    imitate.main(small + ["--max-iterations", "2"])
    latest = run / "latest.pt"
    latest.write_bytes(latest.read_bytes()[: latest.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"latest\.pt: not a readable training checkpoint .*ckpt_000002\.pt the last"):
        imitate.main(small + ["--max-iterations", "3", "--resume"])


def test_device_and_limit_flags_are_checked_before_any_work():
    import torch

    from train.cli import check_device
    from train.config import RunConfig

    assert check_device("cpu") == "cpu"
    with pytest.raises(ValueError, match=r"--device 'gpu7': expected cpu, cuda or cuda:N"):
        check_device("gpu7")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="finds no CUDA device here; give --device cpu"):
            check_device("cuda:0")
    else:
        with pytest.raises(ValueError, match="CUDA device"):
            check_device(f"cuda:{torch.cuda.device_count()}")
    for name, value in (("max_iterations", -5), ("max_samples", -1), ("time_limit", float("nan"))):
        with pytest.raises(ValueError, match=rf"RunConfig.{name} must be >= 0"):
            RunConfig(**{name: value})
