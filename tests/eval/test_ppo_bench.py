"""eval.ppo_bench on CPU with tiny sizes: the JSON has consistent figures."""

import json

import torch

from eval import ppo_bench


def test_ppo_bench_cpu_json(tmp_path):
    torch.set_num_threads(1)
    out = tmp_path / "bench.json"
    r = ppo_bench.main(["--device", "cpu", "--worlds", "64", "--precision", "fp32", "--hidden", "32", "32",
                        "--obs-dim", "10", "--act-dim", "3", "--horizon", "4", "--minibatch-size", "128",
                        "--mini-epochs", "2", "--warmup", "1", "--iterations", "1", "--out", str(out)])
    assert json.loads(out.read_text()) == r
    assert r["samples_per_iteration"] == 256 and r["gradient_steps"] == 4
    assert r["rollout_s"] > 0 and r["update_s"] > 0
    assert abs(r["iteration_s"] - (r["rollout_s"] + r["update_s"])) < 1e-12
    assert abs(r["us_per_sample"] * r["samples_per_s"] - 1e6) < 1e-3
