"""The shipped imitation policy (checkpoints/imitator): the repository's size and format rules,
its model card, and what the card claims of it, checked on the CPU against the clips of
data/bandai-namco (the ones `make demo` tracks)."""

import hashlib
import json
import pathlib

import pytest
from shipped_files import safetensors_header
import torch

ROOT = pathlib.Path(__file__).resolve().parents[2]
CKPT_DIR = ROOT / "checkpoints"
POLICY = CKPT_DIR / "imitator" / "policy.safetensors"
CARD = CKPT_DIR / "imitator" / "MODEL_CARD.md"
# clips of data/bandai-namco that the card says the shipped policy tracks to the end
TRACKED = ("dataset-1_bow_normal_001", "dataset-2_walk-turn-left_normal_024")

pytestmark = pytest.mark.skipif(not POLICY.is_file(), reason="no shipped policy")



def test_size_format_and_card():
    sizes = [p.stat().st_size for p in CKPT_DIR.rglob("*") if p.is_file()]
    assert max(sizes) <= 20_000_000 and sum(sizes) <= 60_000_000
    header = safetensors_header(POLICY)
    meta = json.loads(header.pop("__metadata__")["policy"])
    assert meta["kind"] == "ppo-mlp" and meta["obs_dim"] == 934 and meta["act_dim"] == 69
    weights = {k: v for k, v in header.items() if k.startswith("actor.")}
    assert weights and all(v["dtype"] == "BF16" for v in weights.values())
    # the card describes this very file
    card = CARD.read_text()
    assert hashlib.sha256(POLICY.read_bytes()).hexdigest() in card
    assert "CC BY-NC 4.0" in card



def _evaluate(ckpt, motions, out):
    from eval import imitation
    imitation.main(["--ckpt", str(ckpt), "--motions", str(motions), "--split", "all", "--device", "cpu",
                    "--worlds", "6", "--out", str(out)])
    return {r["name"].split("/")[-1]: r for r in json.loads(out.read_text())["per_clip"]}


def test_tracks_what_the_card_says_and_beats_replay(demo_motions, tmp_path):
    from safetensors.torch import save_file

    from train.networks import Actor
    from train.policy import load_policy

    policy = load_policy(POLICY)
    shipped = _evaluate(POLICY, demo_motions, tmp_path / "shipped.json")
    for name in TRACKED:
        assert shipped[name]["success"], name
        assert shipped[name]["e_g_mpjpe"] < 40.0, (name, shipped[name]["e_g_mpjpe"])
    # the card's two other tracked clips of the demo, at 43 and 51 mm on the CPU
    for name in ("dataset-1_run_happy_001", "dataset-1_walk-back_normal_001"):
        assert shipped[name]["success"], name
        assert shipped[name]["e_g_mpjpe"] < 70.0, (name, shipped[name]["e_g_mpjpe"])

    # the same env settings with actions ~0: the residual mode then replays the reference
    # open loop, which is what the policy has to beat
    actor = Actor(policy.obs_dim, policy.act_dim, (16,), "silu")
    tensors = {f"actor.{k}": v.contiguous() for k, v in actor.state_dict().items()}
    tensors["obs_mean"], tensors["obs_var"] = torch.zeros(policy.obs_dim), torch.ones(policy.obs_dim)
    meta = {**policy.meta, "actor_hidden": [16]}
    replay_path = tmp_path / "replay.safetensors"
    save_file(tensors, str(replay_path), metadata={"policy": json.dumps(meta)})
    replay = _evaluate(replay_path, demo_motions, tmp_path / "replay.json")
    n_shipped = sum(r["success"] for r in shipped.values())
    n_replay = sum(r["success"] for r in replay.values())
    assert n_shipped >= len(TRACKED) and n_shipped > n_replay, (n_shipped, n_replay)
