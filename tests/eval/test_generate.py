"""Random generation with a PULSE model (eval/generate.py): the statistics against a numpy oracle
on a scripted trajectory, and the CLI end to end on the real env with a tiny random model."""

import json

import numpy as np
import pytest
import torch

from eval import generate
from train.normalizer import RunningNormalizer
from train.pulse import PULSE_CHECKPOINT_KIND, PulseNetConfig, PulseNets, _net_meta, export_pulse, load_pulse


def test_stats_match_numpy_oracle():
    """3 worlds, 10 steps, dt 0.1: world 0 stands still, world 1 walks 0.2 m a step along x,
    world 2 falls (head below 1 m) from step 4 on and slides 0.1 m a step along y."""
    T, W, NB, dt = 10, 3, 24, 0.1
    pos = np.zeros((T + 1, W, NB, 3))
    pos[..., 2] = 1.5  # every body, the head included, 1.5 m up
    k = np.arange(T + 1)
    pos[:, 1, :, 0] = 0.2 * k[:, None]
    pos[:, 2, :, 1] = 0.1 * k[:, None]
    pos[4:, 2, generate.HEAD, 2] = 0.2
    jv = np.random.default_rng(0).normal(size=(T, W, 69))
    got = generate.generation_stats(pos, jv, dt)
    rows = got["per_world"]
    # up time over frames 1..10: worlds 0, 1 always up; world 2 up at frames 1, 2, 3 only
    assert [r["seconds_up"] for r in rows] == pytest.approx([1.0, 1.0, 0.3])
    assert [r["path_length_m"] for r in rows] == pytest.approx([0.0, 2.0, 1.0])
    assert [r["displacement_m"] for r in rows] == pytest.approx([0.0, 2.0, 1.0])
    for w in range(W):
        assert rows[w]["joint_vel_mean"] == pytest.approx(np.abs(jv[:, w]).mean())
        assert rows[w]["joint_vel_max"] == pytest.approx(np.abs(jv[:, w]).max())
        acc = [abs(jv[t, w, d] - jv[t - 1, w, d]) / dt for t in range(1, T) for d in range(69)]
        assert rows[w]["joint_acc_mean"] == pytest.approx(np.mean(acc))
    # pairwise horizontal root distances per frame: (0,1) 0.2k, (0,2) 0.1k, (1,2) sqrt(0.05) k
    d01, d02, d12 = (0.2 * k).mean(), (0.1 * k).mean(), (np.sqrt(0.05) * k).mean()
    assert got["diversity_root_m"] == pytest.approx((d01 + d02 + d12) / 3)
    assert generate.generation_stats(pos[:, :1], jv[:, :1], dt)["diversity_root_m"] is None
    # world 2 flagged by the simulator at step 6: only frames 0..5 count, and not in the diversity
    cut = generate.generation_stats(pos, jv, dt, diverged_step=[0, 0, 6])
    r2 = cut["per_world"][2]
    assert r2["diverged_step"] == 6 and r2["seconds_simulated"] == pytest.approx(0.5)
    assert r2["seconds_up"] == pytest.approx(0.3) and r2["path_length_m"] == pytest.approx(0.5)
    assert r2["displacement_m"] == pytest.approx(0.5)
    assert r2["joint_vel_max"] == pytest.approx(np.abs(jv[:5, 2]).max())
    assert r2["joint_acc_mean"] == pytest.approx(np.abs(np.diff(jv[:5, 2], axis=0)).mean() / dt)
    assert cut["per_world"][0]["diverged_step"] is None
    assert cut["diversity_root_m"] == pytest.approx(d01)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A standing-clip motion file and a tiny random PULSE export of the real env's dimensions."""
    from warp_sim.data import library as L
    from warp_sim.envs import ImitationEnv
    from warp_sim.humanoid import smpl_humanoid, standing_qpos

    tmp = tmp_path_factory.mktemp("generate")
    model = smpl_humanoid()
    q = standing_qpos(model)
    motions = tmp / "m.npz"
    L.build_motion_data(model, [{"name": "stand", "qpos": np.repeat(q[None], 10, axis=0), "fps": 30.0}]).save(motions)
    probe = ImitationEnv(str(motions), 1, device="cpu")
    obs_dim, act_dim, self_slice = probe.obs_dim, probe.act_dim, probe.obs_layout["self"]
    del probe
    torch.manual_seed(0)
    nets = PulseNets(obs_dim, act_dim, self_slice,
                     PulseNetConfig(latent_dim=4, encoder_hidden=(16,), prior_hidden=(16,), decoder_hidden=(16,)))
    with torch.no_grad():  # small actions (a random decoder's full range makes the sim diverge)
        nets.decoder[-1].weight.mul_(0.1)
        nets.decoder[-1].bias.zero_()
    norm = RunningNormalizer(obs_dim)
    ckpt = {"kind": PULSE_CHECKPOINT_KIND, "nets": nets.state_dict(), "net_meta": _net_meta(nets),
            "obs_normalizer": norm.state_dict(), "normalize_obs": True, "iteration": 0, "samples": 0,
            "env_config": {}}
    torch.save(ckpt, tmp / "pulse.pt")
    export = export_pulse(tmp / "pulse.pt", tmp / "pulse.safetensors", dtype=torch.float32)
    return motions, export


def _run(files, out, seed, *extra):
    motions, model = files
    rc = generate.main(["--model", str(model), "--motions", str(motions), "--seconds", "1", "--seed", str(seed),
                        "--out", str(out), "--worlds", "2", "--device", "cpu", "--no-video", *extra])
    assert rc == 0
    return json.loads((out / "stats.json").read_text())


def test_cli_end_to_end_and_determinism(tmp_path, files):
    a = _run(files, tmp_path / "a", 3)
    assert (tmp_path / "a" / "generate.usdc").is_file() and a["video"] is None
    assert a["control_steps"] == 30 and len(a["per_world"]) == 2
    for r in a["per_world"]:
        assert 0.0 <= r["seconds_up"] <= 1.0 + 1e-9
        for key in ("path_length_m", "displacement_m", "joint_vel_mean", "joint_vel_max"):
            assert r[key] is not None and np.isfinite(r[key]) and r[key] >= 0.0, key
        assert r["displacement_m"] <= r["path_length_m"] + 1e-6
        assert r["joint_vel_mean"] <= r["joint_vel_max"]
        assert r["diverged_step"] is None and r["seconds_simulated"] == pytest.approx(1.0)
    assert np.isfinite(a["diversity_root_m"]) and a["diversity_root_m"] >= 0.0
    assert "head height" in a["up_rule"]
    b = _run(files, tmp_path / "b", 3)
    c = _run(files, tmp_path / "c", 4)
    assert a["per_world"] == b["per_world"] and a["diversity_root_m"] == b["diversity_root_m"]
    assert a["per_world"] != c["per_world"]
    assert (a["clip"], a["clip_name"]) == (0, "stand")
    by_name = _run(files, tmp_path / "d", 3, "--clip", "tan")  # a part of the clip's name
    assert (by_name["clip"], by_name["clip_name"]) == (0, "stand") and by_name["per_world"] == a["per_world"]
    no_usd = _run(files, tmp_path / "e", 3, "--no-usd")  # a machine without usd-core: the statistics alone
    assert no_usd["usd"] is None and not (tmp_path / "e" / "generate.usdc").exists()
    assert no_usd["per_world"] == a["per_world"]


def test_cli_without_usd_core_says_no_usd_before_the_rollout(tmp_path, files, monkeypatch):
    """Asked for a USD stage where pxr cannot be imported, the CLI stops before any rollout and
    names --no-usd (a GPU machine without usd-core once lost its rollouts' statistics so)."""
    import sys

    called = []
    monkeypatch.setitem(sys.modules, "pxr", None)  # an import of pxr raises ImportError
    monkeypatch.setattr(generate, "generate", lambda *a, **k: called.append(1))
    motions, model = files
    with pytest.raises(SystemExit, match="--no-usd"):
        generate.main(["--model", str(model), "--motions", str(motions), "--seconds", "1", "--out",
                       str(tmp_path / "x"), "--no-video"])
    assert not called and not (tmp_path / "x").exists()


def test_ablation_latent_models_generate(tmp_path, files):
    """A "sphere" and a "vq" model (no prior) sample their own latents through the same CLI."""
    motions, vae = files
    for latent, dim in (("sphere", 4), ("vq", 8)):
        meta = dict(load_pulse(vae).meta)
        torch.manual_seed(1)
        nets = PulseNets(meta["obs_dim"], meta["act_dim"], slice(meta["self_start"], meta["self_stop"]),
                         PulseNetConfig(latent_dim=dim, latent=latent, vq_partitions=4, vq_codebook_size=8,
                                        encoder_hidden=(16,), decoder_hidden=(16,)))
        with torch.no_grad():
            nets.decoder[-1].weight.mul_(0.1)
            nets.decoder[-1].bias.zero_()
        ckpt = {"kind": PULSE_CHECKPOINT_KIND, "nets": nets.state_dict(), "net_meta": _net_meta(nets),
                "obs_normalizer": RunningNormalizer(meta["obs_dim"]).state_dict(), "normalize_obs": True,
                "iteration": 0, "samples": 0, "env_config": {}}
        torch.save(ckpt, tmp_path / f"{latent}.pt")
        d = _run((motions, tmp_path / f"{latent}.pt"), tmp_path / latent, 0, "--seconds", "0.2")
        assert d["latent"] == latent and d["control_steps"] == 6
        assert all(r["diverged_step"] is None for r in d["per_world"])
        assert np.isfinite(d["diversity_root_m"])


def test_fallen_start(tmp_path, files):
    d = _run(files, tmp_path / "f", 0, "--start", "fallen", "--seconds", "0.2")
    assert d["start"] == "fallen" and d["control_steps"] == 6
    # lying in a pooled fallen pose: a random 0.2 s does not stand the humanoid up
    assert all(r["seconds_up"] == 0.0 for r in d["per_world"])


def test_bad_inputs_name_the_file(tmp_path, files):
    motions, model = files
    base = ["--motions", str(motions), "--out", str(tmp_path / "o"), "--seconds", "0.1", "--no-video"]
    with pytest.raises(SystemExit, match="missing.safetensors"):
        generate.main(["--model", str(tmp_path / "missing.safetensors"), *base])
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit, match="junk.pt"):
        generate.main(["--model", str(tmp_path / "junk.pt"), *base])
    with pytest.raises(SystemExit, match="nope.npz"):
        generate.main(["--model", str(model), "--motions", str(tmp_path / "nope.npz"), "--out", str(tmp_path)])
    # a model acting in residual mode would only replay its start clip: refused, naming the file
    ckpt = torch.load(model.with_suffix(".pt"), weights_only=False)
    ckpt["env_config"] = {"action_mode": "residual"}
    torch.save(ckpt, tmp_path / "residual.pt")
    with pytest.raises(SystemExit, match=r"error: \S*residual.pt acts in action mode 'residual'"):
        generate.main(["--model", str(tmp_path / "residual.pt"), *base])
    # a recorded env config that does not build names the model file
    for bad, says in (({"tracked_bodies": ["Head", "Tail"]}, "Tail"), ({"substeps": "four"}, "substeps"),
                      ({"no_such_field": 1}, "no_such_field")):
        ckpt["env_config"] = bad
        torch.save(ckpt, tmp_path / "badenv.pt")
        with pytest.raises(SystemExit) as e:
            generate.main(["--model", str(tmp_path / "badenv.pt"), *base])
        assert str(e.value).startswith(f"error: {tmp_path / 'badenv.pt'}: field 'env_config': ") and says in str(e.value)
    # a clip index past the motion set names the motion file, not the model
    with pytest.raises(SystemExit) as e:
        generate.main(["--model", str(model), *base, "--clip", "99"])
    assert str(e.value).startswith(f"error: {motions}: --clip 99 is out of range: it has ")
    assert str(model) not in str(e.value)
    with pytest.raises(SystemExit, match=r"--clip 'no-such-clip': no clip name contains it"):
        generate.main(["--model", str(model), *base, "--clip", "no-such-clip"])
    for scale in ("nan", "inf", "-1"):  # NaN passed a "< 0" check and ran, writing noise_scale null
        with pytest.raises(SystemExit, match="--noise-scale >= 0"):
            generate.main(["--model", str(model), *base, "--noise-scale", scale])
    with pytest.raises(SystemExit, match=r"--device 'gpu7': expected cpu, cuda or cuda:N"):
        generate.main(["--model", str(model), *base, "--device", "gpu7"])


def test_demo_shows_random_motion_from_a_pulse_model(tmp_path, files):
    """make demo's stage 4: two humanoids on prior samples of the PULSE model, written out; a
    missing model file is an error before any work."""
    from eval import demo

    _, model = files
    out = tmp_path / "demo"
    assert demo.main(["--ckpt", "none", "--worlds", "1", "--pulse", str(model), "--pulse-seconds", "0.5",
                      "--out", str(out)]) == 0
    summary = json.loads((out / "generate.json").read_text())
    assert summary["seconds"] == 0.5 and len(summary["per_world"]) == demo.PULSE_WORLDS
    assert all(r["seconds_simulated"] == pytest.approx(0.5) for r in summary["per_world"])
    assert (out / "generate.usdc").is_file() and (out / "generate.mp4").stat().st_size > 0
    assert demo.main(["--ckpt", "none", "--pulse", str(tmp_path / "missing.safetensors"), "--out", str(out)]) == 2
