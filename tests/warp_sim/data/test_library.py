"""Motion library: cache round trip, the interpolation kernel vs a numpy reference, velocities,
sampling, split, and the build CLI with its JSON report."""

import json
import os
import shutil

import numpy as np
import pytest
import torch

from warp_sim.data import library, retarget
from warp_sim.data import rotations as rot
from warp_sim.data.__main__ import main as cli_main

from motiondata_helpers import SHARED_DATA


@pytest.fixture(scope="module")
def data(humanoid, shipped_clips):
    clips = []
    for f in shipped_clips:
        m, rig = retarget.read_rig_bvh(str(f))
        r = retarget.retarget_bvh(m, humanoid, rig)
        clips.append({"name": f.stem, "qpos": r.qpos, "fps": r.fps, "error": r.error_mean,
                      "split": int(library.is_test_clip(f.stem, 0.3))})
    return library.build_motion_data(humanoid, clips)


def test_body_poses_come_from_fk(humanoid, data):
    import warp_sim

    pos, quat = warp_sim.forward_kinematics(humanoid, torch.tensor(data.qpos))
    np.testing.assert_allclose(data.body_pos, pos.numpy(), atol=1e-6)
    np.testing.assert_allclose(data.body_pos[:, 0], data.qpos[:, :3], atol=1e-6)


def test_cache_round_trip_and_size(data, tmp_path):
    path = tmp_path / "lib.npz"
    size = data.save(path)
    assert sorted(os.listdir(tmp_path)) == ["lib.npz"]  # no temp file left behind
    back = library.MotionData.load(path)
    assert back.clip_names == data.clip_names
    np.testing.assert_array_equal(back.clip_len, data.clip_len)
    np.testing.assert_array_equal(back.qpos, data.qpos)  # float32 kept exactly
    np.testing.assert_array_equal(back.body_pos, data.body_pos)
    assert np.all(np.abs(np.sum(back.body_quat * data.body_quat, -1)) > 1 - 1e-5)  # float16 quats
    np.testing.assert_allclose(back.body_lin_vel, data.body_lin_vel, rtol=2e-3, atol=2e-3)
    np.testing.assert_allclose(back.dof_vel, data.dof_vel, rtol=2e-3, atol=2e-3)
    # The full ../shared/data set (Bandai 26,602 frames at 30 Hz + CMU 6,095 at 120 Hz = 1,524
    # at 30 Hz) must fit in 60 MiB: extrapolate from the bytes per frame of this cache.
    assert size / data.num_frames * (26602 + 1524) < 60 * 2 ** 20


def test_cache_errors(tmp_path):
    p = tmp_path / "broken.npz"
    np.savez(p, version=np.array(1))
    with pytest.raises(ValueError, match="lacks fields"):
        library.MotionData.load(p)


def _np_state(d, clip, t):
    n, fps, s = d.clip_len[clip], d.clip_fps[clip], d.clip_start[clip]
    f = np.clip(t * fps, 0, n - 1)
    i0 = min(int(np.floor(f)), n - 1)
    i1 = min(i0 + 1, n - 1)
    w = f - i0
    lerp = lambda a: a[s + i0] * (1 - w) + a[s + i1] * w  # noqa: E731
    return dict(dof_pos=lerp(d.qpos[:, 7:]), dof_vel=lerp(d.dof_vel), body_pos=lerp(d.body_pos),
                body_quat=rot.quat_slerp(d.body_quat[s + i0], d.body_quat[s + i1], np.full(d.body_quat.shape[1], w)),
                body_lin_vel=lerp(d.body_lin_vel), body_ang_vel=lerp(d.body_ang_vel))


def test_kernel_matches_numpy_reference(data, rng):
    lib = library.MotionLibrary(data, device="cpu")
    n = 64
    ids = torch.tensor(rng.integers(0, data.num_clips, size=n), dtype=torch.int64)
    dur = lib.clip_durations[ids].numpy()
    times = torch.tensor(rng.uniform(-0.2, 1.2, size=n) * dur, dtype=torch.float32)  # incl. clamping
    s = lib.get_state(ids, times)
    for i in range(n):
        ref = _np_state(data, int(ids[i]), float(times[i]))
        np.testing.assert_allclose(s.dof_pos[i].numpy(), ref["dof_pos"], atol=2e-5)
        np.testing.assert_allclose(s.dof_vel[i].numpy(), ref["dof_vel"], atol=2e-4)
        np.testing.assert_allclose(s.body_pos[i].numpy(), ref["body_pos"], atol=2e-5)
        np.testing.assert_allclose(s.body_lin_vel[i].numpy(), ref["body_lin_vel"], atol=2e-4)
        np.testing.assert_allclose(s.body_ang_vel[i].numpy(), ref["body_ang_vel"], atol=2e-4)
        assert np.all(np.abs(np.sum(s.body_quat[i].numpy() * ref["body_quat"], -1)) > 1 - 1e-6)
        np.testing.assert_allclose(s.root_pos[i].numpy(), ref["body_pos"][0], atol=2e-5)
        np.testing.assert_allclose(s.root_quat[i].numpy(), s.body_quat[i, 0].numpy(), atol=0)
        np.testing.assert_allclose(s.root_lin_vel[i].numpy(), ref["body_lin_vel"][0], atol=2e-4)
    # outputs are preallocated views, refreshed in place by the next call
    s2 = lib.get_state(ids, torch.zeros(n))
    assert s2.body_pos.data_ptr() == s.body_pos.data_ptr()
    first = data.clip_start[ids.numpy()]
    np.testing.assert_allclose(s2.body_pos.numpy(), data.body_pos[first], atol=1e-6)


def test_velocities_of_known_motion(humanoid):
    T, fps = 40, 30.0
    t = np.arange(T) / fps
    qpos = np.zeros((T, 76))
    qpos[:, 0] = 1.5 * t  # 1.5 m/s along x
    qpos[:, 2] = 1.0
    qpos[:, 3:7] = rot.quat_from_axis("z", 0.8 * t)  # 0.8 rad/s yaw
    qpos[:, 7 + 3 * 1 + 1] = 0.5 * t  # L_Knee y hinge at 0.5 rad/s
    d = library.build_motion_data(humanoid, [{"name": "spin", "qpos": qpos, "fps": fps}])
    mid = slice(8, 32)  # away from the smoothing edges
    np.testing.assert_allclose(d.body_ang_vel[mid, 0], np.broadcast_to([0, 0, 0.8], (24, 3)), atol=1e-4)
    np.testing.assert_allclose(d.body_lin_vel[mid, 0], np.broadcast_to([1.5, 0, 0], (24, 3)), atol=1e-4)
    np.testing.assert_allclose(d.dof_vel[mid, 4], 0.5, atol=1e-4)
    # a point off the axis moves with v = v_root + w x r
    r = d.body_pos[mid, 9] - d.body_pos[mid, 0]
    want = np.array([1.5, 0, 0]) + np.cross([0, 0, 0.8], r)
    np.testing.assert_allclose(d.body_lin_vel[mid, 9], want, atol=2e-3)


def test_sampling_weights_and_times(data):
    lib = library.MotionLibrary(data, device="cpu")
    g = torch.Generator().manual_seed(0)
    lib.weights.zero_()
    lib.weights[2] = 1.0  # the trainer edits the weights in place
    ids = lib.sample_clips(500, generator=g)
    assert ids.dtype == torch.int64 and torch.all(ids == 2)
    lib.weights.fill_(1.0)
    ids = lib.sample_clips(6000, generator=torch.Generator().manual_seed(1))
    counts = torch.bincount(ids, minlength=lib.num_clips).float() / 6000
    assert torch.all((counts - 1 / lib.num_clips).abs() < 0.03)
    ts = lib.sample_times(ids, generator=g)
    assert torch.all(ts >= 0) and torch.all(ts <= lib.clip_durations[ids] + 1e-6)
    assert torch.allclose(ts * 30, torch.round(ts * 30), atol=1e-3)  # floored to 1/30 s


def test_split_is_stable_and_honours_fraction():
    names = [f"clip_{i:04d}" for i in range(2000)]
    a = library.split_clips(names, 0.1)
    b = library.split_clips(list(reversed(names)), 0.1)[::-1]
    np.testing.assert_array_equal(a, b)  # depends on the name only
    assert 0.08 < a.mean() < 0.12
    assert library.split_clips(names, 0.0).sum() == 0
    forced = library.split_clips(names, 0.5, test_list=["clip_0003"])
    assert forced.sum() == 1 and forced[3] == library.SPLIT_TEST


def test_load_split_subset(data, tmp_path):
    path = tmp_path / "lib.npz"
    data.save(path)
    n_test = int((data.clip_split == library.SPLIT_TEST).sum())
    train = library.MotionLibrary.load(path, split="train")
    assert train.num_clips == data.num_clips - n_test
    keep = [i for i in range(data.num_clips) if data.clip_split[i] == library.SPLIT_TRAIN]
    np.testing.assert_array_equal(train.data.qpos, np.concatenate(
        [data.qpos[data.clip_start[i]:data.clip_start[i] + data.clip_len[i]] for i in keep]))
    s = train.get_state(torch.zeros(3, dtype=torch.int64), torch.tensor([0.0, 0.5, 100.0]))
    last = data.clip_start[keep[0]] + data.clip_len[keep[0]] - 1
    np.testing.assert_allclose(s.body_pos[2].numpy(), data.body_pos[last], atol=1e-6)


def test_cli_build_with_report(tmp_path, shipped_clips, capsys):
    src = tmp_path / "src"
    src.mkdir()
    for f in shipped_clips[:3]:
        shutil.copy(f, src / f.name)
    # a clip with a one-frame Hips jump of 40 cm at frame 15, and a truncated file
    lines = (shipped_clips[-1]).read_text().splitlines()
    first = lines.index("MOTION") + 3
    vals = lines[first + 15].split()
    vals[6] = str(float(vals[6]) + 40.0)  # Hips Xposition (cm)
    lines[first + 15] = " ".join(vals)
    (src / "jumpy.bvh").write_text("\n".join(lines) + "\n")
    (src / "truncated.bvh").write_text("\n".join(lines[:first + 5]) + "\n")
    out, rep = tmp_path / "m.npz", tmp_path / "r.json"
    rc = cli_main(["build", "--src", str(src), "--out", str(out), "--report", str(rep), "--test-fraction", "0.5"])
    assert rc == 0
    report = json.loads(rep.read_text())
    rejected = {r["name"]: r for r in report["rejected"]}
    assert set(rejected) == {"src/jumpy", "src/truncated"}
    jump = rejected["src/jumpy"]["reasons"]
    assert any(r["kind"] == "discontinuity" and 15 in r["frames"] for r in jump), jump
    trunc = rejected["src/truncated"]["reasons"][0]
    assert trunc["kind"] == "read_error" and "truncated" in trunc["detail"]
    assert report["summary"]["clips_accepted"] == 3
    lib = library.MotionLibrary.load(out)
    assert lib.num_clips == 3
    assert sorted(lib.clip_names) == sorted(f"src/{f.stem}" for f in shipped_clips[:3])
    text = capsys.readouterr().out
    assert "rejected: 2" in text and "cache:" in text


def test_cli_test_list_names_its_unknown_entries(tmp_path, shipped_clips):
    src = tmp_path / "src"
    src.mkdir()
    for f in shipped_clips[:2]:
        shutil.copy(f, src / f.name)
    names = tmp_path / "test.txt"
    good = f"src/{shipped_clips[0].stem}"
    names.write_text(f"# held out\n{good}\n{shipped_clips[1].stem}\n")  # the second lacks its src/ root
    with pytest.raises(SystemExit, match=r"test\.txt: 1 name\(s\) match no clip .*line 3: '" + shipped_clips[1].stem):
        cli_main(["build", "--src", str(src), "--out", str(tmp_path / "m.npz"), "--test-list", str(names)])
    names.write_text(f"# held out\n{good}\n")
    assert cli_main(["build", "--src", str(src), "--out", str(tmp_path / "m.npz"), "--test-list", str(names)]) == 0
    lib = library.MotionLibrary.load(tmp_path / "m.npz")
    split = dict(zip(lib.clip_names, lib.data.clip_split))
    assert split[good] == library.SPLIT_TEST and list(split.values()).count(library.SPLIT_TEST) == 1


@pytest.mark.skipif(not (SHARED_DATA / "cmu").is_dir(), reason="../shared/data/cmu not present")
def test_cli_builds_real_cmu_clips(tmp_path):
    out = tmp_path / "cmu.npz"
    rc = cli_main(["build", "--src", str(SHARED_DATA / "cmu"), "--out", str(out), "--report", str(tmp_path / "r.json")])
    assert rc == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["summary"]["clips_found"] == 4
    assert report["summary"]["clips_accepted"] + report["summary"]["clips_rejected"] == 4
    for c in report["accepted"]:
        assert c["retarget_error_mean_m"] < 0.03


def test_interpolation_takes_the_short_way_between_sign_flipped_frames(data):
    """q and -q are one rotation: a library whose stored quaternions change sign from frame to
    frame (a cache from another writer) interpolates the same rotations as a continuous one."""
    import copy

    flipped = copy.deepcopy(data)
    flipped.body_quat[1::2] *= -1.0
    lib, ref_lib = library.MotionLibrary(flipped, device="cpu"), library.MotionLibrary(data, device="cpu")
    ids = torch.zeros(8, dtype=torch.int64)
    times = torch.tensor([(k + 0.5) / float(data.clip_fps[0]) for k in range(8)])  # between frames
    got, want = lib.get_state(ids, times).body_quat.clone(), ref_lib.get_state(ids, times).body_quat
    assert float(torch.abs((got * want).sum(-1)).min()) > 1 - 1e-6
