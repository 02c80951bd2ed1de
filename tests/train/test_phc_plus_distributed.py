"""The staged PHC+ command under torchrun's path: two CPU processes with gloo on the real env
(tiny networks, 2 iterations a stage, AMP and mining on as PHC+ trains). Both ranks train every
stage together and end each with identical networks and discriminator while their rollouts
differ; rank 0 alone evaluates and writes; both ranks follow rank 0's hard sets; the composed
export loads as a teacher."""

import json
import os
import pathlib
import socket

import torch
import torch.multiprocessing as mp

from tests.train.test_phc_plus import CONFIG
from tests.warp_sim.envs.test_imitation import motions_path  # noqa: F401 (fixture)
from train import distributed

WORLD_SIZE = 2
STAGES = ["primitive_0", "primitive_1", "primitive_2", "composer"]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank, port, config, out, result_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(WORLD_SIZE), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    import train.phc_plus.stages as stages
    from train.phc_plus.__main__ import main

    class Capture(stages.Runner):
        """Each stage's trained state on this rank, for the comparison across ranks."""

        def learn(self):
            record = super().learn()
            state = {"actor": self.ppo.actor.state_dict(), "critic": self.ppo.critic.state_dict(),
                     "obs_normalizer": self.ppo.obs_normalizer.state_dict(),
                     "disc": self.amp.disc.state_dict() if self.amp is not None else {},
                     "rollout_obs": self.ppo.storage.obs_norm.clone(), "samples": self.samples}
            torch.save(state, os.path.join(result_dir, f"rank{rank}_{pathlib.Path(self.out_dir).name}.pt"))
            return record

    stages.Runner = Capture
    record = main(["--config", config, "--out", out])
    (pathlib.Path(result_dir) / f"rank{rank}_record.json").write_text(json.dumps(record))
    assert not distributed.is_distributed()  # run() left the group it joined


def test_two_ranks_train_every_stage_together(tmp_path, motions_path):  # noqa: F811
    config = tmp_path / "phc_plus.toml"
    config.write_text(f'motions = "{motions_path}"\n' + CONFIG)
    out, results = tmp_path / "run", tmp_path / "results"
    results.mkdir()
    mp.spawn(_worker, args=(_free_port(), str(config), str(out), str(results)), nprocs=WORLD_SIZE, join=True)

    stages = json.loads((out / "stages.json").read_text())
    assert [s["name"] for s in stages["completed"]] == STAGES and stages["export"] == "phc_plus.safetensors"
    records = [json.loads((results / f"rank{r}_record.json").read_text()) for r in range(WORLD_SIZE)]
    # rank 1 kept rank 0's record (hard sets, evaluations) apart from its own stage clocks
    strip = lambda rec: [{k: v for k, v in s.items() if k not in ("train_seconds", "finished_at")}  # noqa: E731
                         for s in rec["completed"]]
    assert strip(records[0]) == strip(records[1]) == strip(stages)
    by_name = {s["name"]: s for s in stages["completed"]}
    assert by_name["primitive_1"]["clips"] == len(by_name["primitive_0"]["hard_set"])
    for name in STAGES:
        r0, r1 = (torch.load(results / f"rank{r}_{name}.pt", weights_only=True) for r in range(WORLD_SIZE))
        for part in ("actor", "critic", "obs_normalizer", "disc"):
            for key in r0[part]:
                assert torch.equal(r0[part][key], r1[part][key]), (name, part, key)
        assert (r0["rollout_obs"] - r1["rollout_obs"]).abs().max() > 0.1, name  # their own episodes
        assert r0["samples"] == r1["samples"] == 2 * 4 * 8 * WORLD_SIZE  # 2 iterations of 4 steps x 8 worlds
        lines = [json.loads(x) for x in (out / name / "metrics.jsonl").read_text().splitlines()]
        assert [x["iteration"] for x in lines] == [1, 2], name  # one writer
    assert not list(out.rglob("*.rank0.pt"))
    from train.policy import load_teacher

    teacher = load_teacher(out / "phc_plus.safetensors", "cpu")
    assert (teacher.obs_dim, teacher.act_dim) == (934, 69)
