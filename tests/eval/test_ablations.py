"""eval.ablations end to end on the CPU with the real env, tiny networks and one iteration per
row: every row trains to the same samples, is evaluated on both splits (and, for PULSE, rolls
out random latents), the table lists them, a second run repeats nothing, and a time limit stops
between stages and is picked up by the next run. Also: `make demo` (eval.demo) takes any
policy file these runs write."""

import dataclasses
import json

import numpy as np
import pytest

from eval import ablations

TINY_PPO = ("--num-worlds 4 --precision fp32 --checkpoint-every 1 --ppo.horizon 4 --ppo.minibatch-size 16 "
            "--ppo.mini-epochs 1")


@pytest.fixture(scope="module")
def motions(tmp_path_factory):
    from warp_sim.data import library as L
    from warp_sim.humanoid import smpl_humanoid, standing_qpos

    model = smpl_humanoid()
    q = np.repeat(standing_qpos(model)[None], 8, axis=0)
    clips = [{"name": n, "qpos": q, "fps": 30.0, "split": s}
             for n, s in (("a", L.SPLIT_TRAIN), ("b", L.SPLIT_TEST), ("c", L.SPLIT_TRAIN))]
    path = tmp_path_factory.mktemp("abl") / "m.npz"
    L.build_motion_data(model, clips).save(path)
    return str(path)


def _phc(motions, out, *extra):
    return ablations.main(["phc", "--motions", motions, "--out", str(out), "--samples", "16", "--device", "cpu",
                           "--eval-every", "1", "--eval-worlds", "4",
                           "--extra", TINY_PPO + " --network.actor-hidden 8 --network.critic-hidden 8"
                           " --amp.disc-hidden 8 --amp.replay-capacity 64 --amp.amp-minibatch 16", *extra])


def test_phc_table_trains_evaluates_and_resumes(tmp_path, motions):
    records = _phc(motions, tmp_path)
    assert [r["row"] for r in records] == ["silu-progressive", "silu-fixed", "relu-progressive"]
    for r in records:
        assert r["samples"] == 16
        for split in ("train", "test"):
            assert set(r[split]) == set(ablations.METRICS) and 0.0 <= r[split]["succ"] <= 1.0
    config = lambda row: json.loads((tmp_path / row / "config.json").read_text())  # noqa: E731
    assert config("relu-progressive")["network"]["activation"] == "relu"
    assert config("silu-progressive")["mining"]["enabled"] and not config("silu-fixed")["mining"]["enabled"]
    assert config("silu-fixed")["run"]["eval_every"] == 0
    assert all(config(r)["amp"]["enabled"] for r in ("silu-progressive", "silu-fixed", "relu-progressive"))
    assert json.loads((tmp_path / "silu-fixed" / "eval_test.json").read_text())["split"] == "test"
    table = (tmp_path / "table.md").read_text()
    assert table.count("\n") == 2 + 3 and "| relu-progressive | 16 |" in table
    assert json.loads((tmp_path / "table.json").read_text())["complete"]
    # a second run finds every stage done and repeats nothing
    stamps = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.suffix in (".pt", ".json") and
              p.name != "table.json"}
    assert _phc(motions, tmp_path) == records
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items())


def test_time_limit_stops_and_the_next_run_goes_on(tmp_path, motions, capsys):
    # an evaluation needs more than the reserve: the first row trains, then the command stops
    first = _phc(motions, tmp_path, "--rows", "silu-fixed", "--time-limit", "3000", "--eval-reserve", "3000")
    assert first[0]["samples"] == 16 and first[0]["train"] is None
    assert not json.loads((tmp_path / "table.json").read_text())["complete"]
    assert "run the same command again" in capsys.readouterr().err
    second = _phc(motions, tmp_path, "--rows", "silu-fixed")
    assert second[0]["train"] is not None and second[0]["test"] is not None
    with pytest.raises(SystemExit, match="unknown row"):
        _phc(motions, tmp_path, "--rows", "gelu")


def test_more_samples_train_further_and_evaluate_again(tmp_path, motions):
    _phc(motions, tmp_path, "--rows", "silu-fixed")
    evals = [tmp_path / "silu-fixed" / f"eval_{s}.json" for s in ("train", "test")]
    assert [ablations.stage_samples(p) for p in evals] == [16, 16]
    more = _phc(motions, tmp_path, "--rows", "silu-fixed", "--samples", "32")  # argparse: the last one counts
    assert more[0]["samples"] == 32
    assert [ablations.stage_samples(p) for p in evals] == [32, 32]  # not the 16-sample evaluations


def test_pulse_table_distils_trains_and_samples(tmp_path, motions):
    _phc(motions, tmp_path / "phc", "--rows", "silu-fixed")
    teacher = tmp_path / "phc" / "silu-fixed" / "latest.pt"
    net = ("--net.latent-dim 8 --net.vq-partitions 2 --net.vq-codebook-size 4 --net.encoder-hidden 8 "
           "--net.prior-hidden 8 --net.decoder-hidden 8")
    records = ablations.main([
        "pulse", "--teacher", str(teacher), "--motions", motions, "--out", str(tmp_path / "pulse"), "--samples", "16",
        "--device", "cpu", "--eval-every", "1", "--eval-worlds", "4", "--gen-worlds", "2", "--gen-seconds", "0.2",
        "--extra", "--num-worlds 4 --precision fp32 --checkpoint-every 1 " + net,
        "--distill-extra", "--distill.horizon 4 --distill.minibatch-size 16 --distill.mini-epochs 1",
        "--scratch-extra", "--ppo.horizon 4 --ppo.minibatch-size 16 --ppo.mini-epochs 1 --critic-hidden 8"])
    assert [r["row"] for r in records] == ["vae", "sphere", "vq", "no-distill"]
    for r in records:
        assert r["samples"] == 16 and r["train"] is not None and r["test"] is not None
        assert 0.0 <= r["generate"]["seconds_up_mean"] <= 0.2 + 1e-9
        assert np.isfinite(r["generate"]["joint_acc_mean"]) and r["generate"]["joint_acc_mean"] >= 0.0
    gen = lambda row: json.loads((tmp_path / "pulse" / row / "generate.json").read_text())  # noqa: E731
    assert [gen(r)["latent"] for r in ("vae", "sphere", "vq", "no-distill")] == ["vae", "sphere", "vq", "vae"]
    vq = json.loads((tmp_path / "pulse" / "vq" / "config.json").read_text())["net"]
    assert vq["latent"] == "vq" and vq["latent_dim"] == 8 and vq["vq_partitions"] == 2  # --extra wins
    assert "random z: s up" in (tmp_path / "pulse" / "table.md").read_text()
    assert gen("vae")["start_clip"] == ablations.start_clip(motions, "0")[1]
    # another start clip (by a part of its name) makes the rollouts again, and only them
    other = ablations.start_clip(motions, "1")[1]
    evals = {r: (tmp_path / "pulse" / r / "eval_train.json").stat().st_mtime_ns for r in ("vae", "vq")}
    again = ablations.main([
        "pulse", "--teacher", str(teacher), "--motions", motions, "--out", str(tmp_path / "pulse"), "--samples", "16",
        "--device", "cpu", "--eval-worlds", "4", "--gen-worlds", "2", "--gen-seconds", "0.2", "--rows", "vae,vq",
        "--gen-clip", other.split("/")[-1], "--extra", "--num-worlds 4 --precision fp32 " + net])
    assert [gen(r)["start_clip"] for r in ("vae", "vq")] == [other, other] and len(again) == 4
    assert all((tmp_path / "pulse" / r / "eval_train.json").stat().st_mtime_ns == t for r, t in evals.items())
    assert gen("sphere")["start_clip"] != other  # a row not asked for keeps its file
    with pytest.raises(SystemExit, match=r"--gen-clip 'no-such-clip': no clip name contains it"):
        ablations.main(["pulse", "--teacher", str(teacher), "--motions", motions, "--out", str(tmp_path / "pulse"),
                        "--samples", "16", "--gen-clip", "no-such-clip"])
    with pytest.raises(SystemExit, match="--teacher"):
        ablations.main(["pulse", "--motions", motions, "--out", str(tmp_path / "x"), "--samples", "16"])


def test_demo_runs_any_policy_file(tmp_path, motions, capsys):
    """make demo's --ckpt takes what eval.imitation takes: here a training checkpoint and a
    PULSE model of the ablation runs above (tiny, untrained: only that it runs and reports)."""
    from eval import demo

    _phc(motions, tmp_path / "phc", "--rows", "silu-fixed")
    ckpt = tmp_path / "phc" / "silu-fixed" / "latest.pt"
    out = tmp_path / "demo"
    assert demo.main(["--ckpt", str(ckpt), "--worlds", "1", "--fallen", "1", "--out", str(out),
                      "--pulse", "none"]) == 0
    assert (out / "demo.usdc").is_file()
    printed = capsys.readouterr().out
    summary = json.loads(printed[printed.index("{\n"):printed.index("\n}\n") + 2])
    assert len(summary["per_world"]) == 1 and len(summary["fallen_starts"]) == 1
    start = summary["fallen_starts"][0]
    # an untrained policy: whether it got up is its own business; the record says which
    assert 0.0 < start["limit_s"] <= 5.0 and (start["time_s"] is None) == (not start["recovered"])
    from pxr import Usd

    stage = Usd.Stage.Open(str(out / "demo.usdc"))
    worlds = [p.GetName() for p in stage.GetPseudoRoot().GetChildren()[0].GetChildren() if p.GetName().startswith("world")]
    assert len(worlds) == 2, worlds  # the tracking world and the fallen one
    assert demo.main(["--ckpt", str(tmp_path / "junk.pt"), "--worlds", "1", "--out", str(out)]) == 2
    (tmp_path / "junk.pt").write_bytes(b"no checkpoint")
    assert demo.main(["--ckpt", str(tmp_path / "junk.pt"), "--worlds", "1", "--out", str(out)]) == 2


def test_demo_fallen_worlds_get_the_policys_training_config(tmp_path, motions, monkeypatch):
    """recovery_config makes the evaluation protocol itself and keeps the policy's goal masking
    (zero_out_far): the demo must hand it the config the policy trained with, not an evaluation one."""
    from eval import demo
    from warp_sim.envs import ImitationConfig

    _phc(motions, tmp_path / "phc", "--rows", "silu-fixed")
    seen = []
    real = demo.FallenWorlds
    monkeypatch.setattr(demo, "FallenWorlds", lambda policy, lib, n, cfg, *a: seen.append(cfg) or real(
        policy, lib, n, cfg, *a))
    ckpt = tmp_path / "phc" / "silu-fixed" / "latest.pt"
    assert demo.main(["--ckpt", str(ckpt), "--worlds", "1", "--fallen", "1", "--out", str(tmp_path / "d"),
                      "--pulse", "none"]) == 0
    trained = ImitationConfig.from_dict(json.loads((tmp_path / "phc" / "silu-fixed" / "config.json").read_text())["env"])
    assert seen == [trained] and trained.random_heading  # not eval_config's (which turns it off)
    fallen = real(None, motions, 1, dataclasses.replace(trained, zero_out_far=True), "cpu", 30)
    assert fallen.env.config.zero_out_far and fallen.env.config.fall_init_prob == 1.0
