"""The staged PHC+ command on the real env (CPU, 8 worlds, tiny networks, 2 iterations a stage):
stages in order with stages.json; stopped after stage 0 and re-run it starts stage 1 without
retraining stage 0; killed inside a stage it resumes to the same numbers; the mined weights
reach the env; the composed policy exports to one file and loads as a teacher in one call."""

import json

import pytest
import torch

from tests.warp_sim.envs.test_imitation import motions_path  # noqa: F401 (fixture)
from train.hard_negatives import HardNegativeMiner
from train.phc_plus.__main__ import given_settings, main
from train.phc_plus.config import PHCPlusConfig, load_config_file
from train.policy import ComposedPolicy, load_primitive_stack, load_teacher, read_checkpoint
from train.runner import Runner

CONFIG = """
num_primitives = 3
export_dtype = "fp32"
[primitive]
max_iterations = 2
[recovery]
max_iterations = 2
getup_samples = 32
[composer]
max_iterations = 2
[ppo]
horizon = 4
minibatch_size = 32
mini_epochs = 1
learning_rate = 1e-3
[network]
actor_hidden = [16]
critic_hidden = [16]
[run]
num_worlds = 8
device = "cpu"
precision = "fp32"
checkpoint_every = 1
eval_every = 1
[env]
fall_pool_size = 8
[amp]
disc_hidden = [16]
replay_capacity = 64
amp_minibatch = 16
"""


@pytest.fixture
def config_file(tmp_path, motions_path):  # noqa: F811
    path = tmp_path / "phc_plus.toml"
    path.write_text(f'motions = "{motions_path}"\n' + CONFIG)
    return path


def _completed(out):
    return [s["name"] for s in json.loads((out / "stages.json").read_text())["completed"]]


def test_config_file_and_flags(config_file, tmp_path):
    cfg = load_config_file(config_file)
    assert cfg.num_primitives == 3 and cfg.primitive.max_iterations == 2 and cfg.network.actor_hidden == (16,)
    assert cfg.amp.enabled and cfg.amp.disc_hidden == (16,)  # a table overrides PHC+'s defaults field by field
    assert cfg.primitive.max_samples == 3_000_000_000
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"primitive": {"max_iteration": 3}}))
    with pytest.raises(ValueError, match=r"bad\.json.*PHCPlusConfig\.primitive: unknown fields \['max_iteration'\]"):
        load_config_file(bad)
    # flags override the file
    from train.phc_plus.__main__ import parse_args

    flagged = parse_args(["--config", str(config_file), "--run.num-worlds", "4", "--primitive.max-iterations", "7"])
    assert flagged.run.num_worlds == 4 and flagged.primitive.max_iterations == 7
    assert flagged.network.actor_hidden == (16,) and flagged.run.device == "cpu"
    with pytest.raises(ValueError, match="num_primitives"):
        PHCPlusConfig(motions="m.npz", num_primitives=1).check()
    with pytest.raises(ValueError, match="stop_after"):
        PHCPlusConfig(motions="m.npz", stop_after="primitive_7").check()
    # a value of the wrong type is named with its field
    with pytest.raises(ValueError, match=r"PHCPlusConfig.recovery.max_samples is '1e9' \(str\); expected an integer"):
        PHCPlusConfig.from_dict({"motions": "m.npz", "recovery": {"max_samples": "1e9"}})
    bad.write_text(json.dumps({"run": {"num_worlds": "eight"}}))
    with pytest.raises(ValueError, match=r"bad\.json: PHCPlusConfig.run.num_worlds is 'eight' \(str\); expected an integer"):
        load_config_file(bad)
    bad.write_text(json.dumps({"env": {"zero_out_far": 1}, "num_primitives": 3.0}))
    with pytest.raises(ValueError, match=r"PHCPlusConfig.env.zero_out_far is 1 \(int\); expected true/false"):
        load_config_file(bad)
    assert PHCPlusConfig.from_dict({"num_primitives": 3.0, "recovery": {"max_samples": 1e9}}).recovery.max_samples == 10**9
    # an [env] table overrides PHC+'s env field by field: what it leaves out keeps its default
    env = PHCPlusConfig.from_dict({"env": {"action_mode": "residual"}}).env
    assert env.action_mode == "residual" and env.residual_clamp == PHCPlusConfig().env.residual_clamp > 0
    with pytest.raises(ValueError, match=r"PHCPlusConfig.env: unknown fields \['actoin_mode'\]"):
        PHCPlusConfig.from_dict({"env": {"actoin_mode": "residual"}})
    with pytest.raises(ValueError, match=r"PHCPlusConfig.recovery.max_samples must be a number >= 0, got -1"):
        PHCPlusConfig.from_dict({"motions": "m.npz", "recovery": {"max_samples": -1}}).check()
    with pytest.raises(ValueError, match="PHCPlusConfig.composer: set max_iterations"):
        PHCPlusConfig.from_dict({"motions": "m.npz", "composer": {"max_samples": 0}}).check()
    # the fail-state primitive starts with the code's get-up phase, which needs AMP, when the run reaches it
    assert PHCPlusConfig().recovery.getup_samples == 1000 * 1024 * 32 and PHCPlusConfig().primitive.getup_samples == 0
    no_amp = {"motions": "m.npz", "amp": {"enabled": False}}
    with pytest.raises(ValueError, match=r"PHCPlusConfig.recovery.getup_samples is 32768000.*amp.enabled "
                                         r"\(or --recovery.getup-samples 0\)"):
        PHCPlusConfig.from_dict(no_amp).check()
    PHCPlusConfig.from_dict({**no_amp, "stop_after": "primitive_0"}).check()  # P(0) alone: no get-up phase
    PHCPlusConfig.from_dict({**no_amp, "recovery": {"getup_samples": 0}}).check()
    with pytest.raises(ValueError, match=r"PHCPlusConfig.amp.getup_samples is 10: the get-up phase is set per stage"):
        PHCPlusConfig.from_dict({"motions": "m.npz", "amp": {"getup_samples": 10}}).check()
    with pytest.raises(ValueError, match=r"PHCPlusConfig.recovery.getup_samples must be an integer >= 0, got -5"):
        PHCPlusConfig.from_dict({"motions": "m.npz", "recovery": {"getup_samples": -5}}).check()


def test_stop_after_stage_0_then_rerun_starts_stage_1(config_file, tmp_path):
    out = tmp_path / "run"
    main(["--config", str(config_file), "--out", str(out), "--stop-after", "primitive_0"])
    assert _completed(out) == ["primitive_0"]
    assert not (out / "primitive_1").exists()
    p0 = out / "primitive_0"
    latest_bytes, metrics = (p0 / "latest.pt").read_bytes(), (p0 / "metrics.jsonl").read_text()
    assert [json.loads(x)["iteration"] for x in metrics.splitlines()] == [1, 2]
    stages = json.loads((out / "stages.json").read_text())
    hard_set = stages["completed"][0]["hard_set"]
    # the next primitive's clips: the final evaluation's failures and those of the last rounds
    assert set(stages["completed"][0]["eval"]["failed_clips"]) <= set(hard_set)
    assert len(hard_set) > 0  # two iterations do not make a tracker

    # the mined weights are the env's sampling weights
    ckpt = read_checkpoint(p0 / "latest.pt")
    miner = HardNegativeMiner(ckpt["mining"]["failure_counts"].shape[0])
    miner.load_state_dict(ckpt["mining"])
    torch.testing.assert_close(ckpt["env"]["clip_weights"], miner.weights().float())
    assert "amp" in ckpt  # PHC+ trains with AMP by default

    main(["--config", str(config_file), "--out", str(out)])
    assert _completed(out) == ["primitive_0", "primitive_1", "primitive_2", "composer"]
    assert (p0 / "latest.pt").read_bytes() == latest_bytes, "stage 0 was not retrained"
    assert (p0 / "metrics.jsonl").read_text() == metrics
    stages = json.loads((out / "stages.json").read_text())
    by_name = {s["name"]: s for s in stages["completed"]}
    assert by_name["primitive_1"]["clips"] == len(hard_set)  # P(1) trains on P(0)'s hard set
    assert by_name["primitive_2"]["kind"] == "recovery" and stages["in_progress"] is None
    # the fail-state primitive's first iteration (32 samples: 4 steps x 8 worlds) is its get-up phase
    phase = [json.loads(x).get("getup_phase") for x in (out / "primitive_2" / "metrics.jsonl").read_text().splitlines()
             if "loss/loss" in json.loads(x)]
    assert phase == [1.0, 0.0]
    assert all("getup_phase" not in x for x in metrics.splitlines())  # P(0) has none
    assert stages["export"] == "phc_plus.safetensors"
    p1 = read_checkpoint(out / "primitive_1" / "latest.pt")
    assert p1["iteration"] == 2 and p1["env_config"]["fall_init_prob"] == 0.0
    assert read_checkpoint(out / "primitive_2" / "latest.pt")["env_config"]["far_init_prob"] == 0.5
    comp = read_checkpoint(out / "composer" / "latest.pt")
    assert comp["actor_kind"] == "composer" and comp["act_dim"] == 3

    # a third run has nothing left to do
    main(["--config", str(config_file), "--out", str(out)])
    assert (p0 / "latest.pt").read_bytes() == latest_bytes

    # the teacher: one call, obs -> sum_k clamp(w_k, -1, 1) mu_k of the stage checkpoints
    teacher = load_teacher(out / "phc_plus.safetensors", "cpu")
    assert isinstance(teacher, ComposedPolicy) and (teacher.obs_dim, teacher.act_dim) == (934, 69)
    assert teacher.env_config["zero_out_far"] is True
    assert not any(p.requires_grad for p in teacher.composer.parameters())
    obs = torch.randn(5, 934, generator=torch.Generator().manual_seed(0))
    stack = load_primitive_stack([out / f"primitive_{k}" / "latest.pt" for k in range(3)])
    from train.composer import Composer
    from train.normalizer import RunningNormalizer

    composer = Composer(934, 3, (16,), "silu")
    composer.load_state_dict(comp["ppo"]["actor"])
    norm = RunningNormalizer(934)
    norm.load_state_dict(comp["ppo"]["obs_normalizer"])
    with torch.no_grad():
        want = torch.einsum("bk,bka->ba", composer(norm(obs)).clamp(-1.0, 1.0), stack.means(obs))
    # float32 export: only the normalizers' float64 -> float32 rounding differs
    torch.testing.assert_close(teacher(obs), want, atol=1e-5, rtol=1e-4)


def test_init_from_starts_primitive_0_alone(config_file, tmp_path, capsys):
    first = tmp_path / "first"
    main(["--config", str(config_file), "--out", str(first), "--stop-after", "primitive_0",
          "--env.residual-clamp", "1.0"])
    source = first / "primitive_0" / "latest.pt"
    from train.warm_start import export_warm_start

    warm = export_warm_start(source, tmp_path / "p0.warm.safetensors")
    capsys.readouterr()
    out = tmp_path / "run"
    main(["--config", str(config_file), "--out", str(out), "--run.init-from", str(warm)])
    printed = capsys.readouterr().out
    assert printed.count("starts from") == 1 and "primitive_0 starts from" in printed
    assert _completed(out) == ["primitive_0", "primitive_1", "primitive_2", "composer"]
    # every stage acts as the file's policy was trained to: its residual clamp, not the default
    assert "[phc_plus] the run takes residual_clamp = 1.0" in printed
    for stage in ("primitive_0", "primitive_2", "composer"):
        assert read_checkpoint(out / stage / "latest.pt")["env_config"]["residual_clamp"] == 1.0, stage
    for stage in ("primitive_0", "primitive_1", "composer"):  # every stage trained its own budget
        rows = [json.loads(x) for x in (out / stage / "metrics.jsonl").read_text().splitlines()]
        assert [r["iteration"] for r in rows] == [1, 2], stage
    # P(0) went on from the file: its observation statistics hold the file's samples and its own
    # (the same seed without --init-from would repeat the first run's P(0) exactly)
    src, p0 = read_checkpoint(source), read_checkpoint(out / "primitive_0" / "latest.pt")
    count = lambda c: float(c["ppo"]["obs_normalizer"]["count"])  # noqa: E731
    assert p0["samples"] == src["samples"] and abs(count(p0) - 2 * count(src)) < 1e-3
    assert not torch.equal(p0["ppo"]["actor"]["net.0.weight"], src["ppo"]["actor"]["net.0.weight"])
    # a value given on the command line, or in the config file, stays
    given = tmp_path / "given"
    main(["--config", str(config_file), "--out", str(given), "--run.init-from", str(warm), "--stop-after",
          "primitive_0", "--env.residual-clamp", "0.5"])
    assert read_checkpoint(given / "primitive_0" / "latest.pt")["env_config"]["residual_clamp"] == 0.5
    assert "env.residual-clamp" in given_settings(["--config", str(config_file), "--env.residual-clamp", "0.5"])
    in_file = tmp_path / "clamp.toml"
    in_file.write_text(config_file.read_text().replace("[env]\n", "[env]\nresidual_clamp = 1.5707963267948966\n"))
    assert "env.residual-clamp" in given_settings(["--config", str(in_file)])
    assert "env.residual-clamp" not in given_settings(["--config", str(config_file)])
    with pytest.raises(ValueError, match=r"recovery_clips must be a list.*\['walk'\]"):
        PHCPlusConfig(motions="m.npz", recovery_clips="walk")


def test_killed_inside_a_stage_resumes_to_the_same_numbers(config_file, tmp_path, monkeypatch):
    straight = tmp_path / "straight"
    main(["--config", str(config_file), "--out", str(straight), "--stop-after", "primitive_0"])

    killed = tmp_path / "killed"
    real_save = Runner.save

    def save_then_die(self):
        path = real_save(self)
        raise KeyboardInterrupt("killed after the first checkpoint")

    monkeypatch.setattr(Runner, "save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        main(["--config", str(config_file), "--out", str(killed), "--stop-after", "primitive_0"])
    monkeypatch.setattr(Runner, "save", real_save)
    assert _completed(killed) == []
    assert read_checkpoint(killed / "primitive_0" / "latest.pt")["iteration"] == 1

    main(["--config", str(config_file), "--out", str(killed), "--stop-after", "primitive_0"])
    assert _completed(killed) == ["primitive_0"]
    a = read_checkpoint(straight / "primitive_0" / "latest.pt")
    b = read_checkpoint(killed / "primitive_0" / "latest.pt")
    assert b["iteration"] == 2
    for part in ("actor", "critic", "obs_normalizer", "value_normalizer"):
        for k in a["ppo"][part]:
            assert torch.equal(a["ppo"][part][k], b["ppo"][part][k]), (part, k)
    for k in a["amp"]["disc"]:
        assert torch.equal(a["amp"]["disc"][k], b["amp"]["disc"][k]), k
    ma = [json.loads(x) for x in (straight / "primitive_0" / "metrics.jsonl").read_text().splitlines()]
    mb = [json.loads(x) for x in (killed / "primitive_0" / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in mb] == [1, 2]
    for key in ("mean_reward", "loss/loss", "amp/disc_loss", "eval/succ", "mining/q_hard_size"):
        assert [r[key] for r in mb] == [r[key] for r in ma], key


@pytest.mark.parametrize("stage", ["primitive_2", "composer"])
def test_killed_in_the_recovery_or_composer_stage_resumes_to_the_same_numbers(config_file, tmp_path, monkeypatch,
                                                                               stage):
    """The fail-state primitive (its fall pool, its clip subset) and the composer (its env wrapped
    in ComposedActionEnv, the frozen primitives) resume as primitive_0 does: a run killed after its
    first checkpoint there and run again ends with the uninterrupted run's weights and log."""
    straight = tmp_path / "straight"
    main(["--config", str(config_file), "--out", str(straight), "--stop-after", stage])

    killed = tmp_path / "killed"
    real_save = Runner.save

    def save_then_die(self):
        path = real_save(self)
        if self.out_dir.name == stage:
            raise KeyboardInterrupt(f"killed after {stage}'s first checkpoint")
        return path

    monkeypatch.setattr(Runner, "save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        main(["--config", str(config_file), "--out", str(killed), "--stop-after", stage])
    monkeypatch.setattr(Runner, "save", real_save)
    assert stage not in _completed(killed)
    assert read_checkpoint(killed / stage / "latest.pt")["iteration"] == 1

    main(["--config", str(config_file), "--out", str(killed), "--stop-after", stage])
    assert _completed(killed)[-1] == stage
    a = read_checkpoint(straight / stage / "latest.pt")
    b = read_checkpoint(killed / stage / "latest.pt")
    assert a["iteration"] == b["iteration"] == 2
    for part in ("actor", "critic", "obs_normalizer", "value_normalizer"):
        for k in a["ppo"][part]:
            assert torch.equal(a["ppo"][part][k], b["ppo"][part][k]), (part, k)
    ma = [json.loads(x) for x in (straight / stage / "metrics.jsonl").read_text().splitlines()]
    mb = [json.loads(x) for x in (killed / stage / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in mb] == [1, 2]
    # the composer evaluates every 500 iterations (not in 2), the primitives every eval_every
    keys = ("mean_reward", "loss/loss") + (("eval/succ",) if stage != "composer" else ())
    for key in keys:
        assert [r[key] for r in mb] == [r[key] for r in ma], key


def test_stage_time_budget_sums_over_runs_and_the_tighter_limit_binds(tmp_path):
    import time

    from train.phc_plus.config import StageBudget
    from train.phc_plus.stages import StageContext, StagesRecord

    def ctx(process_limit):
        cfg = PHCPlusConfig(motions="m.npz", time_limit=process_limit, primitive=StageBudget(time_limit=100.0))
        return StageContext(cfg=cfg, out=tmp_path, library=None, record=record, process_start=time.monotonic())

    record = StagesRecord(tmp_path, 3)
    record.add_train_seconds("primitive_0", 70.0)  # an earlier run trained stage 0 for 70 s
    record.add_train_seconds("primitive_0", 5.0)
    assert json.loads((tmp_path / "stages.json").read_text())["in_progress"] == {"name": "primitive_0",
                                                                                  "train_seconds": 75.0}
    limit, binds = ctx(0.0).stage_time_limit("primitive_0")
    assert limit == pytest.approx(25.0) and binds  # the stage's own budget: reaching it completes the stage
    limit, binds = ctx(10.0).stage_time_limit("primitive_0")
    assert limit == pytest.approx(10.0, abs=0.5) and not binds  # this run's limit: the stage resumes next time
    assert ctx(0.0).stage_time_limit("composer") == (0.0, False)  # a samples budget only: no time limit
    with pytest.raises(ValueError, match="num_primitives"):
        StagesRecord(tmp_path, 4)


def test_without_mining_the_composer_samples_every_clip(tmp_path, motions_path):  # noqa: F811
    """The stages share one library: the fail-state primitive's clip subset must not stay the
    composer's sampling weights."""
    config = tmp_path / "phc_plus.toml"
    text = CONFIG.replace("num_primitives = 3", 'num_primitives = 2\nrecovery_clips = ["bow"]')
    config.write_text(f'motions = "{motions_path}"\n' + text + "[mining]\nenabled = false\n")
    out = tmp_path / "run"
    main(["--config", str(config), "--out", str(out)])
    recovery = read_checkpoint(out / "primitive_1" / "latest.pt")["env"]["clip_weights"]
    assert 0 < int((recovery > 0).sum()) < recovery.numel(), "the fail-state primitive trains on the bow clips"
    composer = read_checkpoint(out / "composer" / "latest.pt")["env"]["env"]["clip_weights"]  # inside ComposedActionEnv
    torch.testing.assert_close(composer, torch.full_like(composer, 1.0 / composer.numel()))


def test_the_composer_evaluates_every_500_iterations_the_primitives_every_1500(tmp_path):
    """facts 6.1: im_pnn_big's save_frequency 1500 for the primitives, im_mcp_big's 500 for the
    composer; a stage's eval_every overrides the run's, 0 keeps it."""
    import time

    from train.phc_plus.config import StageBudget
    from train.phc_plus.stages import StageContext, StagesRecord
    from warp_sim.envs import ImitationConfig

    cfg = PHCPlusConfig(motions="m.npz")
    ctx = StageContext(cfg=cfg, out=tmp_path, library=None, record=StagesRecord(tmp_path, 3),
                       process_start=time.monotonic())
    every = {name: ctx.imitate_config(name, i, ImitationConfig(), cfg.mining, 0.0).run.eval_every
             for i, name in enumerate(("primitive_0", "primitive_2", "composer"))}
    assert every == {"primitive_0": 1500, "primitive_2": 1500, "composer": 500}
    with pytest.raises(ValueError, match="composer.eval_every"):
        PHCPlusConfig(motions="m.npz", composer=StageBudget(max_samples=10, eval_every=-1)).check()
