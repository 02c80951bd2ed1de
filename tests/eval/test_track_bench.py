"""The track scenario of eval.bench on CPU with a few worlds: it runs for ours, resets fallen
worlds to their reference, reports finite figures; and the MuJoCo Warp side's conversions
(qpos layout, body order, velocity frames) checked against MuJoCo C, which runs here."""

import json

import mujoco
import numpy as np
import pytest
import torch

from eval import bench
from eval.track_bench import ReferenceTracker, _Ours, bench_track_ours, ours_to_mj_qpos_index
from tests.warp_sim.envs.test_imitation import motions_path  # noqa: F401 (fixture)
from warp_sim.data.library import MotionLibrary
from warp_sim.humanoid import ASSET

DT = 1.0 / 120.0


@pytest.fixture(scope="module")
def humanoid():
    import warp_sim

    return warp_sim.smpl_humanoid()


def test_track_scenario_runs_resets_and_reports(motions_path, tmp_path):  # noqa: F811
    out = tmp_path / "track.json"
    rc = bench.main(["--device", "cpu", "--worlds", "6", "--steps", "12", "--scenario", "track",
                     "--motions", str(motions_path), "--out", str(out)])
    assert rc == 0
    (r,) = json.loads(out.read_text())["results"]
    assert r["engine"] == "ours" and r["scenario"] == "track" and r["worlds"] == 6 and r["self_collision"]
    assert r["finite"]
    for key in ("world_steps_per_s", "resets_per_control_step", "contacts_mean", "solves_per_step"):
        assert np.isfinite(r[key]), key
    assert r["world_steps_per_s"] > 0 and 1.0 <= r["solves_per_step"] <= 4.0
    assert 0.0 <= r["resets_per_control_step"] <= 1.0
    assert r["contacts_mean"] > 2.0  # feet on the ground at least


def test_fallen_worlds_restart_at_their_reference(motions_path, humanoid):  # noqa: F811
    """A world pushed 1 m off its reference ends its episode at the next control step and
    restarts at the reference state of its new (clip, time); the others go on."""
    engine = _Ours(humanoid, 4, "cpu", DT, 4, 64)
    lib = MotionLibrary.load(motions_path, device="cpu")
    tracker = ReferenceTracker(lib, humanoid, 4, 4 * DT, seed=3)
    everyone = torch.ones(4, dtype=torch.bool)
    tracker.begin(everyone)
    engine.reset(everyone, *tracker.start_state())
    engine.sim.kinematics()
    ref0 = lib.get_state(tracker.clip, tracker._time(0)).body_pos.clone()
    # reference state initialisation (the library interpolates positions and angles separately)
    assert (engine.sim.body_pos - ref0).norm(dim=-1).max() < 1e-3
    engine.set_targets(tracker.targets())
    engine.step()
    engine.sim.qpos[2, 0] += 1.0  # world 2 "falls": far from its reference
    engine.sim.kinematics()
    clip_before, progress_before = tracker.clip.clone(), tracker.progress.clone()
    done = tracker.ended(engine.body_pos(), engine.diverged())
    assert done[2]
    tracker.begin(done)
    engine.reset(done, *tracker.start_state())
    assert tracker.progress[2] == 0
    keep = ~done
    assert torch.equal(tracker.clip[keep], clip_before[keep])
    assert torch.equal(tracker.progress[keep], progress_before[keep] + 1)
    engine.sim.kinematics()
    ref = lib.get_state(tracker.clip, tracker._time(0)).body_pos
    assert (engine.sim.body_pos[2] - ref[2]).norm(dim=-1).max() < 1e-3
    assert engine.sim.qacc[2].abs().max() == 0.0


def test_mujoco_layout_of_the_reference_state(motions_path, humanoid):  # noqa: F811
    """What the MuJoCo Warp engine writes and reads: a reference qpos permuted to MuJoCo's layout
    gives MuJoCo's body positions (xpos[1:], body 0 is its world) equal to ours, and the same
    qvel gives the same body velocities (free-joint angular velocity in the root frame in both)."""
    lib = MotionLibrary.load(motions_path, device="cpu")
    tracker = ReferenceTracker(lib, humanoid, 3, 4 * DT, seed=5)
    tracker.begin(torch.ones(3, dtype=torch.bool))
    qpos, qvel = tracker.start_state()
    engine = _Ours(humanoid, 3, "cpu", DT, 4, 64)
    engine.reset(torch.ones(3, dtype=torch.bool), qpos, qvel)
    engine.sim.kinematics()
    mjm = mujoco.MjModel.from_xml_path(str(ASSET))
    mjd = mujoco.MjData(mjm)
    perm = ours_to_mj_qpos_index(humanoid)
    for w in range(3):
        mjd.qpos[:] = qpos[w, perm].double().numpy()
        mjd.qvel[:] = qvel[w].double().numpy()
        mujoco.mj_forward(mjm, mjd)
        np.testing.assert_allclose(mjd.xpos[1:], engine.sim.body_pos[w].numpy(), atol=2e-5)
        vel = np.zeros((humanoid.nbody, 6))
        for b in range(humanoid.nbody):
            mujoco.mj_objectVelocity(mjm, mjd, mujoco.mjtObj.mjOBJ_BODY, b + 1, vel[b], 0)  # world frame
        # mj_objectVelocity gives the velocity at the body's COM; ours is at the body origin
        omega = engine.sim.body_ang_vel[w].double().numpy()
        v_com = engine.sim.body_lin_vel[w].double().numpy() + np.cross(omega, mjd.xipos[1:] - mjd.xpos[1:])
        np.testing.assert_allclose(vel[:, :3], omega, atol=1e-4)
        np.testing.assert_allclose(vel[:, 3:], v_com, atol=1e-4)
