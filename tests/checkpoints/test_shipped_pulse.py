"""The shipped PULSE model (checkpoints/pulse): its two files and model card, and what the card
claims of it on the CPU: tracking the clips of data/bandai-namco through the latent, and random
motion from its prior that keeps the humanoid walking (the start of `make demo`'s stage 4)."""

import hashlib
import json
import pathlib

import pytest
from shipped_files import safetensors_header

ROOT = pathlib.Path(__file__).resolve().parents[2]
PULSE_DIR = ROOT / "checkpoints" / "pulse"
MODEL = PULSE_DIR / "pulse.safetensors"
CARD = PULSE_DIR / "MODEL_CARD.md"
# clips of data/bandai-namco the card says it tracks through the latent, with its E_g-mpjpe (mm)
TRACKED = {"dataset-2_walk-turn-left_normal_024": 58.7, "dataset-1_run_happy_001": 63.0,
           "dataset-1_bow_normal_001": 32.7, "dataset-1_walk-back_normal_001": 61.5,
           "dataset-1_walk_normal_002": 77.5}

pytestmark = pytest.mark.skipif(not MODEL.is_file(), reason="no shipped PULSE model")



def test_files_format_and_card():
    from train.policy import export_files

    files = export_files(MODEL)
    assert len(files) == 2 and sorted(PULSE_DIR.glob("*.safetensors")) == sorted(files)  # no stray shard
    header, shard = safetensors_header(MODEL), safetensors_header(files[1])
    meta = header.pop("__metadata__")
    pulse = json.loads(meta["pulse"])
    assert pulse["kind"] == "pulse" and pulse["latent_dim"] == 32 and pulse["latent"] == "vae"
    assert (pulse["obs_dim"], pulse["act_dim"]) == (934, 69)
    assert shard.pop("__metadata__")["shard_of"] == MODEL.name
    weights = {**header, **shard}
    nets = {k: v for k, v in weights.items() if not k.startswith("obs_")}
    assert {k.split(".")[0] for k in nets} == {"encoder", "prior", "decoder"}
    assert all(v["dtype"] == "BF16" for v in nets.values())
    card = CARD.read_text()
    for path in files:  # the card describes these very files
        assert path.name in card
        assert hashlib.sha256(path.read_bytes()).hexdigest() in card, path.name
    assert "CC BY-NC 4.0" in card



def test_tracks_what_the_card_says(demo_motions, tmp_path):
    from eval import imitation

    out = tmp_path / "pulse.json"
    imitation.main(["--ckpt", str(MODEL), "--motions", str(demo_motions), "--split", "all", "--device", "cpu",
                    "--worlds", "6", "--out", str(out)])
    rows = {r["name"].split("/")[-1]: r for r in json.loads(out.read_text())["per_clip"]}
    for name, e_g in TRACKED.items():
        assert rows[name]["success"], name
        # the card's CPU figure; 15 % leaves room for another CPU's rounding, not another model
        assert rows[name]["e_g_mpjpe"] < 1.15 * e_g, (name, rows[name]["e_g_mpjpe"])


def test_random_motion_from_a_walking_start_keeps_walking(demo_motions, tmp_path):
    """Stage 4 of `make demo`: z from the prior every step, no reference, from frame 0 of the
    walk-turn clip: the card says both humanoids stay up for the 10 s and walk about 10 m."""
    from eval.generate import generate, generation_stats
    from train.pulse import load_pulse
    from warp_sim.data.library import MotionLibrary

    names = [n.split("/")[-1] for n in MotionLibrary.load(demo_motions, device="cpu").clip_names]
    clip = names.index("dataset-2_walk-turn-left_normal_024")
    run = generate(load_pulse(MODEL), str(demo_motions), 10.0, 0, 2, start="standing", clip=clip, device="cpu",
                   model_name=str(MODEL))
    stats = generation_stats(run["body_pos"], run["joint_vel"], run["dt"], run["diverged_step"])
    for w in stats["per_world"]:
        assert w["diverged_step"] is None
        assert w["seconds_up"] >= 9.5, w
        assert w["path_length_m"] > 5.0, w  # walking (a still stance moves its root 0.2 m a minute)


def test_a_task_policy_acting_through_the_latent_starts_from_a_walking_prior(demo_motions):
    """train.pulse_tasks on the real env: a task policy that outputs a = 0 acts as the prior's
    mean, so from the demo's walking start the humanoid walks on, up for the 5 s."""
    import torch

    from eval.generate import HEAD, HEAD_UP_HEIGHT, generation_config
    from train.pulse import load_pulse
    from train.pulse_tasks import LatentActionEnv
    from warp_sim.data.library import MotionLibrary
    from warp_sim.envs import ImitationEnv

    model = load_pulse(MODEL)
    names = [n.split("/")[-1] for n in MotionLibrary.load(demo_motions, device="cpu").clip_names]
    clip = names.index("dataset-2_walk-turn-left_normal_024")
    cfg = generation_config(model.env_config, "standing", 2, str(MODEL))
    env = LatentActionEnv(ImitationEnv(str(demo_motions), 2, device="cpu", config=cfg, seed=0, auto_reset=False),
                          model)
    assert env.act_dim == 32
    env.start_clips(torch.full((2,), clip, dtype=torch.long))
    start = env.sim.body_pos[:, 0, :2].clone()
    heads = []
    for _ in range(150):
        env.step(torch.zeros(2, 32))
        heads.append(env.sim.body_pos[:, HEAD, 2].clone())
    assert torch.stack(heads).min().item() >= HEAD_UP_HEIGHT
    assert (env.sim.body_pos[:, 0, :2] - start).norm(dim=1).min().item() > 1.0  # it walked off
