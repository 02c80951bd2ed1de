"""Runner: run-dir files, checkpoints, exact resume, and the wall-clock limit."""

import json
import time

import torch

from fake_tracking_env import FakeTrackingEnv, tiny_config
from train.runner import Runner


def _train(out_dir, iterations, resume=False, checkpoint_every=2, **run_fields):
    torch.manual_seed(123)  # the env is built before the runner seeds, as in the CLI
    env = FakeTrackingEnv(64)
    cfg = tiny_config(out_dir, num_worlds=64, max_iterations=iterations, resume=resume,
                      checkpoint_every=checkpoint_every, **run_fields)
    runner = Runner(env, cfg)
    runner.learn()
    return runner


def test_run_dir_contents(tmp_path):
    _train(tmp_path, 3)
    for name in ("config.json", "git.txt", "metrics.jsonl", "ckpt_000002.pt", "ckpt_000003.pt", "latest.pt"):
        assert (tmp_path / name).is_file(), name
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["run"]["max_iterations"] == 3 and config["ppo"]["horizon"] == 16
    assert config["env"]["k_pos"] == 100.0  # the env config travels with the run
    assert len((tmp_path / "git.txt").read_text().strip()) > 0
    assert not list(tmp_path.glob("*.tmp"))  # atomic writes leave no temp files
    ckpt = torch.load(tmp_path / "latest.pt", weights_only=True)
    assert ckpt["iteration"] == 3 and ckpt["samples"] == 3 * 16 * 64
    assert set(ckpt["env"]) >= {"pos", "phase", "time", "steps"}


def test_resume_continues_to_the_same_numbers(tmp_path):
    straight = _train(tmp_path / "straight", 4)
    _train(tmp_path / "split", 2)
    resumed = _train(tmp_path / "split", 4, resume=True)
    assert resumed.iteration == 4 and resumed.samples == straight.samples
    for (name, a), b in zip(straight.ppo.actor.state_dict().items(), resumed.ppo.actor.state_dict().values()):
        assert torch.equal(a, b), name
    for a, b in zip(straight.ppo.critic.state_dict().values(), resumed.ppo.critic.state_dict().values()):
        assert torch.equal(a, b)
    assert torch.equal(straight.ppo.obs_normalizer.mean, resumed.ppo.obs_normalizer.mean)
    assert torch.equal(straight.ppo.value_normalizer.var, resumed.ppo.value_normalizer.var)
    assert torch.equal(straight.env.pos, resumed.env.pos)
    m_straight = [json.loads(x) for x in (tmp_path / "straight" / "metrics.jsonl").read_text().splitlines()]
    m_split = [json.loads(x) for x in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in m_split] == [1, 2, 3, 4]
    assert [r["mean_reward"] for r in m_split] == [r["mean_reward"] for r in m_straight]
    assert [r["loss/loss"] for r in m_split] == [r["loss/loss"] for r in m_straight]


def test_resume_with_other_ppo_settings_says_which(tmp_path, capsys):
    import dataclasses

    _train(tmp_path, 2)
    capsys.readouterr()
    env = FakeTrackingEnv(64)
    cfg = tiny_config(tmp_path, num_worlds=64, max_iterations=3, resume=True, checkpoint_every=2)
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, mini_epochs=2))
    Runner(env, cfg).learn()
    out = capsys.readouterr().out
    assert "ppo.mini_epochs = 4, this run uses 2 (--ppo.mini-epochs sets it)" in out
    assert "ppo.horizon" not in out and "ppo.learning_rate" not in out
    _train(tmp_path, 4, resume=True)  # back to the checkpoint's settings: 2 again -> 4 is named
    assert "ppo.mini_epochs = 2, this run uses 4" in capsys.readouterr().out


def test_killed_between_log_lines_resumes_to_the_same_log(tmp_path, monkeypatch):
    """A run killed after a checkpoint that fell between two log lines: the resumed run's next line
    still sums the episodes of every iteration since the last line (the sums travel in the checkpoint)."""
    import pytest

    from fake_tracking_env import Killed, kill_after_save

    straight = _train(tmp_path / "straight", 6, checkpoint_every=2, log_every=3)
    restore = kill_after_save(monkeypatch, Runner, 4)  # the machine taken back right after checkpoint 4
    with pytest.raises(Killed):
        _train(tmp_path / "split", 6, checkpoint_every=2, log_every=3)
    restore()
    resumed = _train(tmp_path / "split", 6, resume=True, checkpoint_every=2, log_every=3)
    assert resumed.iteration == straight.iteration == 6
    lines = lambda d: [json.loads(x) for x in (tmp_path / d / "metrics.jsonl").read_text().splitlines()]  # noqa: E731
    m_straight, m_split = lines("straight"), lines("split")
    assert [r["iteration"] for r in m_split] == [r["iteration"] for r in m_straight] == [3, 6]
    for key in ("mean_reward", "episodes", "mean_episode_length", "mean_episode_return", "success"):
        assert [r[key] for r in m_split] == [r[key] for r in m_straight], key


def test_killed_after_a_log_line_logs_each_iteration_once(tmp_path, monkeypatch, capsys):
    """Killed after logging iteration 3 (a torn line half-written after it) with the last
    checkpoint at 2: the resumed run drops the records past 2 and the torn line, and logs 3 again."""
    import pytest

    import train.runner
    from fake_tracking_env import Killed, kill_after_log

    _train(tmp_path / "straight", 5, checkpoint_every=2)
    restore = kill_after_log(monkeypatch, train.runner, 3, torn_line='{"iteration": 4, "samp')
    with pytest.raises(Killed):
        _train(tmp_path / "split", 5, checkpoint_every=2)
    restore()
    _train(tmp_path / "split", 5, checkpoint_every=2, resume=True)
    assert "dropped 2 line(s) of metrics.jsonl past iteration 2" in capsys.readouterr().out
    lines = lambda d: [json.loads(x) for x in (tmp_path / d / "metrics.jsonl").read_text().splitlines()]  # noqa: E731
    m_straight, m_split = lines("straight"), lines("split")
    assert [r["iteration"] for r in m_split] == [1, 2, 3, 4, 5]
    for key in ("mean_reward", "loss/loss", "samples"):
        assert [r[key] for r in m_split] == [r[key] for r in m_straight], key


def test_resume_with_another_step_layout_says_so(tmp_path, capsys):
    _train(tmp_path, 2)  # the default, fused
    capsys.readouterr()
    _train(tmp_path, 3, resume=True, step_layout="compact")
    out = capsys.readouterr().out
    assert "written with --step-layout fused, this run uses compact" in out
    _train(tmp_path, 4, resume=True, step_layout="compact")  # the latest checkpoint is compact's now
    assert "--step-layout" not in capsys.readouterr().out


def test_time_limit_stops_with_a_checkpoint(tmp_path):
    limit = 3.0
    t0 = time.monotonic()
    env = FakeTrackingEnv(64)
    runner = Runner(env, tiny_config(tmp_path, num_worlds=64, max_iterations=100000, time_limit=limit,
                                     checkpoint_every=0))
    record = runner.learn()
    elapsed = time.monotonic() - t0
    assert record["stop_reason"] == "time_limit"
    assert runner.iteration >= 2
    # the runner predicts the next iteration; allow scheduling noise of the shared machine
    assert elapsed < limit + 1.0, elapsed
    ckpt = torch.load(tmp_path / "latest.pt", weights_only=True)
    assert ckpt["iteration"] == runner.iteration


def test_time_limit_leaves_room_for_a_due_evaluation(tmp_path):
    """An evaluation of 3 s every 4 iterations of a few hundredths of a second: once one was
    timed, the run stops before an iteration that ends in one would pass the limit (the old
    estimate, one iteration and a checkpoint, let the second evaluation start near 5 s and end
    near 8 s)."""
    limit, eval_s = 7.0, 3.0

    def slow_evaluator(act):
        time.sleep(eval_s)
        return {"succ": 1.0}

    runner = Runner(FakeTrackingEnv(64), tiny_config(tmp_path, num_worlds=64, max_iterations=100000,
                                                     time_limit=limit, checkpoint_every=0, eval_every=4),
                    evaluator=slow_evaluator)
    record = runner.learn()
    elapsed = time.monotonic() - runner.start_time
    assert record["stop_reason"] == "time_limit" and runner.iteration >= 4
    assert elapsed < limit, elapsed


def test_profile_iteration_writes_the_operator_table(tmp_path):
    torch.manual_seed(0)
    runner = Runner(FakeTrackingEnv(64), tiny_config(tmp_path, num_worlds=64, max_iterations=3, profile_iteration=2))
    runner.learn()
    text = (tmp_path / "profile.txt").read_text()
    assert text.startswith("iteration 2: rollout ") and "aten::addmm" in text


def test_resume_with_another_network_names_the_file(tmp_path):
    import pytest

    from train.config import NetworkConfig

    _train(tmp_path, 1)
    torch.manual_seed(123)
    cfg = tiny_config(tmp_path, num_worlds=64, max_iterations=2, resume=True)
    cfg.network = NetworkConfig(actor_hidden=(32,), critic_hidden=(64, 64))
    with pytest.raises(ValueError, match=r"latest\.pt: field 'config.network.actor_hidden' is \[64, 64\], this "
                                         r"run's NetworkConfig.actor_hidden is \[32\]"):
        Runner(FakeTrackingEnv(64), cfg).learn()
