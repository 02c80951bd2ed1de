"""eval.bench on the CPU: one record per engine, scenario, worlds, block size and step layout."""

import json

import pytest

from eval import bench
from tests.warp_sim.envs.test_imitation import motions_path  # noqa: F401 (fixture)


def test_bench_times_the_step_layouts_on_the_same_state(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert bench.main(["--device", "cpu", "--worlds", "8", "--steps", "2", "--scenario", "ragdoll",
                       "--self-collision", "--step-layouts", "fused", "staged", "compact", "--out", str(out)]) == 0
    results = json.loads(out.read_text())["results"]
    assert [(r["engine"], r["step_layout"]) for r in results] == [
        ("ours", "fused"), ("ours", "staged"), ("ours", "compact")]
    fused = results[0]
    for r in results:
        assert r["worlds"] == 8 and r["finite"] and r["diverged_worlds"] == 0 and r["world_steps_per_s"] > 0
    # the same initial state and the same arithmetic: the same end state and solve count
    for other in results[1:]:
        for key in ("root_z_mean", "contacts_mean", "solves_per_step", "qpos_sha1"):
            assert fused[key] == other[key], (other["step_layout"], key)
    assert all(r["friction_tolerance_growth"] == 1.0 for r in results)
    # memory per world: staged adds a solving flag per world, compact also the list of those
    # worlds and its length (4 bytes for all 8)
    fused_bytes, staged_bytes, compact_bytes = (r["device_bytes_per_world"] for r in results)
    assert fused_bytes > 10_000 and staged_bytes - fused_bytes == 4 and compact_bytes - fused_bytes == 8 + 4 / 8


def test_imitation_scenario_takes_the_step_layouts(motions_path, tmp_path):  # noqa: F811
    out = tmp_path / "env.json"
    assert bench.main(["--device", "cpu", "--worlds", "4", "--steps", "3", "--scenario", "imitation",
                       "--motions", str(motions_path), "--step-layouts", "fused", "staged", "--out", str(out)]) == 0
    results = json.loads(out.read_text())["results"]
    assert [r["step_layout"] for r in results] == ["fused", "staged"]
    assert all(r["worlds"] == 4 for r in results)
    with pytest.raises(SystemExit):  # nor do the env scenarios take other contact options
        bench.main(["--device", "cpu", "--scenario", "imitation", "--motions", str(motions_path),
                    "--friction-tolerance-growths", "2"])


def test_track_scenario_takes_the_step_layouts(motions_path, tmp_path):  # noqa: F811
    """The training workload (reference tracking with resets, self-collision) in each layout:
    the same targets and resets, so bitwise the same end state and solve count on the CPU."""
    out = tmp_path / "track.json"
    assert bench.main(["--device", "cpu", "--worlds", "4", "--steps", "3", "--scenario", "track",
                       "--motions", str(motions_path), "--step-layouts", "fused", "compact", "--out", str(out)]) == 0
    fused, compact = json.loads(out.read_text())["results"]
    assert (fused["step_layout"], compact["step_layout"]) == ("fused", "compact")
    # contacts, and later active-set rounds (the ones the compact layout runs over its list of
    # worlds still solving) in these steps, so the equality below says something about them
    assert fused["finite"] and fused["contacts_mean"] > 0 and fused["solves_per_step"] > 1.0
    for key in ("qpos_sha1", "solves_per_step", "resets_per_control_step", "contacts_mean"):
        assert fused[key] == compact[key], key


def test_device_bytes_count_each_allocation_once_and_grow_with_the_worlds():
    import numpy as np

    from kernels.collision import MAX_CONTACTS
    from kernels.layout import GEOM_TYPE_NAMES
    from warp_sim import Simulator, smpl_humanoid

    model = smpl_humanoid()

    def nbytes(layout, worlds):
        return bench.device_bytes(Simulator(model, worlds, device="cpu", self_collision=True, step_layout=layout))

    compact = [nbytes("compact", w) for w in (4, 8)]
    pairs = [nbytes("pairs", w) for w in (4, 8)]
    per_world = (compact[1] - compact[0]) / 4
    assert per_world > 0 and compact[0] - 4 * per_world > 0  # per-world state, and the model once
    # the pairs layout adds, per world, each body-body pair's own slots (pos, normal, depth:
    # 28 bytes) and a count per pair, counted here from the pair table, not from the arrays
    sim = Simulator(model, 1, device="cpu", self_collision=True)
    names = [GEOM_TYPE_NAMES[int(t)] for t in model.geom_type]
    pair_types = [(names[a], names[b]) for a, b in zip(sim._cm.pair_geom_a.numpy(), sim._cm.pair_geom_b.numpy())]
    slots = sum(MAX_CONTACTS.get(t) or MAX_CONTACTS[t[::-1]] for t in pair_types)
    expected = slots * 28 + len(pair_types) * 4
    assert (pairs[1] - pairs[0]) / 4 - per_world == expected
    # a Warp view, a torch view or a second reference of an array already counted adds nothing
    import warp as wp

    arr = wp.zeros(10, dtype=wp.vec3, device="cpu")
    assert bench.device_bytes(arr, arr[2:5], wp.to_torch(arr), [arr]) == 10 * 3 * np.dtype(np.float32).itemsize
