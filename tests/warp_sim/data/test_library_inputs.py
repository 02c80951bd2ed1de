"""Motion library against bad input: per-clip failures in the build, damaged or inconsistent
caches, query buffers of several sizes, the time quantum of sample_times."""

import json
import re
import shutil

import numpy as np
import pytest
import torch

from warp_sim.data import library
from warp_sim.data.__main__ import main as cli_main


def _tiny_data(C=2, T=5, nb=3, nd=4):
    F = C * T
    rng = np.random.default_rng(0)
    q = rng.normal(size=(F, nb, 4))
    return library.MotionData(
        clip_names=[f"c{i}" for i in range(C)], clip_fps=np.full(C, 30.0, np.float32),
        clip_start=np.arange(C, dtype=np.int32) * T, clip_len=np.full(C, T, np.int32),
        clip_split=np.zeros(C, np.int8), clip_source=[""] * C, clip_error=np.zeros(C, np.float32),
        qpos=rng.normal(size=(F, 7 + nd)).astype(np.float32),
        body_pos=rng.normal(size=(F, nb, 3)).astype(np.float32),
        body_quat=(q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(np.float32),
        body_lin_vel=np.zeros((F, nb, 3), np.float32), body_ang_vel=np.zeros((F, nb, 3), np.float32),
        dof_vel=np.zeros((F, nd), np.float32))


def test_cli_build_rejects_every_bad_clip_and_goes_on(tmp_path, shipped_clips, monkeypatch):
    from warp_sim.data import amass

    src = tmp_path / "src"
    src.mkdir()
    shutil.copy(shipped_clips[0], src / shipped_clips[0].name)
    np.save(tmp_path / "x.npy", np.zeros((4, 156)))
    shutil.copy(tmp_path / "x.npy", src / "renamed.npz")
    (src / "empty.npz").write_bytes(b"")
    np.savez(src / "hungry.npz", poses=np.zeros((4, 156)), trans=np.zeros((4, 3)), mocap_framerate=np.array(30.0))
    real = amass.read_amass

    def read(path, fps=30.0):
        if str(path).endswith("hungry.npz"):
            raise MemoryError("simulated")
        return real(path, fps)
    monkeypatch.setattr(amass, "read_amass", read)
    out, rep = tmp_path / "m.npz", tmp_path / "r.json"
    assert cli_main(["build", "--src", str(src), "--out", str(out), "--report", str(rep)]) == 0
    rejected = {r["name"]: r["reasons"][0] for r in json.loads(rep.read_text())["rejected"]}
    assert set(rejected) == {"src/renamed", "src/empty", "src/hungry"}
    assert "MemoryError" in rejected["src/hungry"]["detail"]
    assert library.MotionLibrary.load(out).num_clips == 1


def test_cli_build_with_every_clip_rejected_says_why(tmp_path, capsys):
    src = tmp_path / "src"
    src.mkdir()
    (src / "empty.npz").write_bytes(b"")
    (src / "short.bvh").write_text("HIERARCHY\nROOT Hips\n{\n")
    out, rep = tmp_path / "m.npz", tmp_path / "r.json"
    with pytest.raises(SystemExit, match=r"every clip was rejected \(2, reasons above and in .*r\.json\)"):
        cli_main(["build", "--src", str(src), "--out", str(out), "--report", str(rep)])
    err = capsys.readouterr().err
    assert "short.bvh:3: no MOTION section" in err  # the reader's own words, per clip
    report = json.loads(rep.read_text())
    assert report["summary"]["clips_rejected"] == 2 and not out.exists()
    assert {r["name"] for r in report["rejected"]} == {"src/empty", "src/short"}


def test_cli_build_keeps_the_motion_before_a_floating_span(tmp_path, shipped_clips):
    """PHC truncates clips flagged airborne or sitting at the flagged frame: a clip that rises off
    the ground (root lifted 30 cm over 10 frames from frame 60, in the BVH itself) keeps its first
    frames, passing every rule; with truncation impossible (min_frames above them) it is rejected."""
    bow = next(f for f in shipped_clips if "bow" in f.name)
    lines = bow.read_text().splitlines()
    first = lines.index(next(ln for ln in lines if ln.startswith("Frame Time"))) + 1
    for k in range(first, len(lines)):
        values = lines[k].split()
        values[1] = f"{float(values[1]) + 30.0 * min(max((k - first - 60) / 10.0, 0.0), 1.0):.4f}"  # cm
        lines[k] = " ".join(values)
    src = tmp_path / "src"
    src.mkdir()
    (src / "lifted.bvh").write_text("\n".join(lines) + "\n")
    out, rep = tmp_path / "m.npz", tmp_path / "r.json"
    assert cli_main(["build", "--src", str(src), "--out", str(out), "--report", str(rep)]) == 0
    report = json.loads(rep.read_text())
    (clip,) = report["accepted"]
    t = clip["truncated"]
    assert [r["kind"] for r in t["reasons"]] == ["floating"]
    assert 60 <= t["frames_kept"] <= 70 and clip["frames"] == t["frames_kept"]
    assert t["frames_kept"] + t["frames_dropped"] == len(lines) - first
    assert report["summary"]["clips_truncated"] == 1
    lib = library.MotionLibrary.load(out)
    assert int(lib.data.clip_len[0]) == t["frames_kept"]
    # the retarget errors reported are those of the frames kept: the retarget's own per-frame
    # errors over them (independently: the mean over the whole clip must match too)
    from warp_sim.data import retarget
    from warp_sim.humanoid import smpl_humanoid

    motion, rig = retarget.read_rig_bvh(str(src / "lifted.bvh"))
    res = retarget.retarget_bvh(motion, smpl_humanoid(), rig, fps=30.0, name="lifted")
    assert res.error_frame_mean.shape == (len(res.qpos),)
    np.testing.assert_allclose(res.errors_until(len(res.qpos))[:2], (res.error_mean, res.error_max), rtol=1e-6)
    kept = t["frames_kept"]
    np.testing.assert_allclose(clip["retarget_error_mean_m"], res.error_frame_mean[:kept].mean(), rtol=1e-6)
    np.testing.assert_allclose(clip["retarget_error_max_m"], res.error_frame_max[:kept].max(), rtol=1e-6)
    np.testing.assert_allclose(clip["scaled_mpjpe_m"], res.scaled_mpjpe_frame[:kept].mean(), rtol=1e-6)
    # the whole take's mean and scaled MPJPE are other numbers (its max happens to lie in the kept frames)
    assert abs(clip["retarget_error_mean_m"] - res.error_mean) > 1e-5
    assert abs(clip["scaled_mpjpe_m"] - res.scaled_mpjpe) > 1e-5
    with pytest.raises(ValueError, match="lifted: no per-frame retarget errors for 0 frames"):
        res.errors_until(0)
    with pytest.raises(SystemExit, match="every clip was rejected"):
        cli_main(["build", "--src", str(src), "--out", str(out), "--report", str(rep), "--clean", "min_frames=80"])
    assert json.loads(rep.read_text())["rejected"][0]["reasons"][0]["kind"] == "floating"


def test_cli_build_clean_overrides_reach_the_rules_and_the_report(tmp_path, shipped_clips, capsys):
    src = tmp_path / "src"
    src.mkdir()
    shutil.copy(shipped_clips[0], src / shipped_clips[0].name)
    out, rep = tmp_path / "m.npz", tmp_path / "r.json"
    # a minimum length above the clip's rejects it: the override reaches check_clip
    with pytest.raises(SystemExit, match="every clip was rejected"):
        cli_main(["build", "--src", str(src), "--out", str(out), "--report", str(rep),
                  "--clean", "min_frames=100000", "max_unsupported_time=inf"])
    assert json.loads(rep.read_text())["rejected"][0]["reasons"][0]["kind"] == "too_short"
    # two --clean flags add up (the second one replaced the first)
    assert cli_main(["build", "--src", str(src), "--out", str(out), "--report", str(rep),
                     "--clean", "max_unsupported_time=inf", "--clean", "support_margin=0.3"]) == 0
    text = rep.read_text()
    assert "Infinity" not in text  # strict JSON: a switched-off bound is the string "inf"
    config = json.loads(text)["summary"]["clean_config"]
    assert config["max_unsupported_time"] == "inf" and config["support_margin"] == 0.3
    assert config["min_frames"] == 10
    for item, message in (("support_margin=nan", r"field 'support_margin' must be a number >= 0"),
                          ("min_frames=0", r"field 'min_frames' must be an integer >= 1"),
                          ("gravity=0", r"field 'gravity' must be a number > 0"),
                          ("max_unsupported=2", r"--clean 'max_unsupported=2': expected FIELD=VALUE with FIELD one "
                                                r"of .*max_unsupported_time"),
                          ("min_frames=1.5", r"--clean 'min_frames=1.5': field 'min_frames' takes an integer"),
                          ("support_margin", r"expected FIELD=VALUE")):
        with pytest.raises(SystemExit):
            cli_main(["build", "--src", str(src), "--out", str(out), "--clean", item])
        assert re.search(message, capsys.readouterr().err), item


@pytest.mark.parametrize("field, value, match", [
    ("qpos", lambda d: d.qpos[:, :10], "qpos"),
    ("body_pos", lambda d: d.body_pos[:-2], "body_pos"),
    ("body_quat", lambda d: d.body_quat[:, :2], "body_quat"),
    ("dof_vel", lambda d: d.dof_vel[:, :3], "dof_vel"),
    ("clip_fps", lambda d: d.clip_fps[:1], "clip_fps"),
    ("clip_start", lambda d: d.clip_start + 1, "clip_start"),
])
def test_load_checks_every_field(tmp_path, field, value, match):
    d = _tiny_data()
    setattr(d, field, value(d))
    path = tmp_path / "bad.npz"
    d.save(path)
    with pytest.raises(ValueError, match=match) as ei:
        library.MotionLibrary.load(path)
    assert str(path) in str(ei.value)


@pytest.mark.parametrize("case", ["empty", "truncated", "bad_crc", "npy"])
def test_damaged_cache_names_the_file(tmp_path, case):
    path = tmp_path / "c.npz"
    _tiny_data().save(path)
    raw = path.read_bytes()
    if case == "empty":
        raw = b""
    elif case == "truncated":
        raw = raw[: len(raw) // 2]
    elif case == "bad_crc":
        i = len(raw) // 3
        raw = raw[:i] + bytes([raw[i] ^ 0xFF]) + raw[i + 1:]
    else:
        np.save(tmp_path / "a.npy", np.zeros(3))
        raw = (tmp_path / "a.npy").read_bytes()
    path.write_bytes(raw)
    with pytest.raises(ValueError, match="motion cache") as ei:
        library.MotionData.load(path)
    assert str(path) in str(ei.value)


def test_any_flipped_byte_loads_the_same_data_or_names_the_file(tmp_path):
    """One flipped byte anywhere (a bad copy): the cache loads unchanged or the error names it,
    never a reader error of zipfile or zlib without the path."""
    path = tmp_path / "c.npz"
    _tiny_data().save(path)
    raw, good = path.read_bytes(), library.MotionData.load(path)
    for i in range(0, len(raw), 5):  # every fifth byte (every byte passes too, in 10 s)
        path.write_bytes(raw[:i] + bytes([raw[i] ^ 0x5A]) + raw[i + 1:])
        try:
            d = library.MotionData.load(path)
        except ValueError as e:
            assert str(path) in str(e), (i, e)
        else:
            np.testing.assert_array_equal(d.qpos, good.qpos)
            np.testing.assert_array_equal(d.body_quat, good.body_quat)


@pytest.mark.parametrize("field, frame, value, match", [
    ("qpos", 7, np.nan, r"field qpos holds NaN or inf at frame 7 \(clip 'c1', its frame 2\)"),
    ("body_pos", 3, np.inf, r"field body_pos holds NaN or inf at frame 3 \(clip 'c0', its frame 3\)"),
    ("dof_vel", 0, -np.inf, r"field dof_vel holds NaN or inf at frame 0"),
    ("body_quat", 9, 0.0, r"field body_quat holds a quaternion of norm below 0.5 \(or NaN\) at frame 9 "
                          r"\(clip 'c1', its frame 4\)"),
])
def test_non_finite_frames_name_the_field_and_clip(tmp_path, field, frame, value, match):
    d = _tiny_data()
    getattr(d, field)[frame] = value  # a whole frame's row (for body_quat: every body's zero quaternion)
    path = tmp_path / "bad.npz"
    d.save(path)
    with pytest.raises(ValueError, match=match) as ei:
        library.MotionLibrary.load(path)
    assert str(path) in str(ei.value)


def test_an_empty_split_names_the_file(tmp_path):
    path = tmp_path / "c.npz"
    _tiny_data().save(path)  # every clip in the training split
    with pytest.raises(ValueError, match=r"c\.npz: the motion cache has no clips in split 'test'"):
        library.MotionLibrary.load(path, split="test")


def test_views_of_other_query_sizes_stay_valid():
    lib = library.MotionLibrary(_tiny_data(), device="cpu")
    all_ids = torch.tensor([0, 1, 1], dtype=torch.long)
    s_all = lib.get_state(all_ids, torch.tensor([0.0, 0.05, 0.1]))
    keep = s_all.body_pos.clone()
    s_sub = lib.get_state(torch.tensor([0]), torch.tensor([0.1]))  # a subset reset
    assert s_all.body_pos.shape[0] == 3 and s_sub.body_pos.shape[0] == 1
    assert torch.equal(s_all.body_pos, keep)
    again = lib.get_state(all_ids, torch.tensor([0.0, 0.05, 0.1]))
    assert again.body_pos.data_ptr() == s_all.body_pos.data_ptr()  # same buffers per size


def test_sample_times_quantum():
    lib = library.MotionLibrary(_tiny_data(T=50), device="cpu")
    ids = torch.zeros(400, dtype=torch.long)
    g = torch.Generator().manual_seed(0)
    t30 = lib.sample_times(ids, generator=g)
    assert torch.allclose(t30 * 30, torch.round(t30 * 30), atol=1e-3)
    t10 = lib.sample_times(ids, generator=g, quantum=0.1)
    assert torch.allclose(t10 * 10, torch.round(t10 * 10), atol=1e-3)
    free = lib.sample_times(ids, generator=g, quantum=None)
    assert not torch.allclose(free * 30, torch.round(free * 30), atol=1e-3)
    assert torch.all(free >= 0) and torch.all(free <= lib.clip_durations[0])


def test_library_built_from_data_checks_shapes_too():
    from warp_sim.data.library import MotionLibrary

    MotionLibrary(_tiny_data())  # a consistent one loads
    data = _tiny_data()
    data.body_pos = data.body_pos[:-1]  # fewer frames than the clips cover
    with pytest.raises(ValueError, match="body_pos"):
        MotionLibrary(data)


def test_cli_subset_keeps_the_named_clips(tmp_path):
    src = tmp_path / "all.npz"
    _tiny_data(C=3).save(src)
    out = tmp_path / "one.npz"
    assert cli_main(["subset", "--in", str(src), "--out", str(out), "--clip", "c1"]) == 0
    part = library.MotionData.load(out)
    full = library.MotionData.load(src)
    assert part.clip_names == ["c1"]
    np.testing.assert_array_equal(part.qpos, full.qpos[full.clip_start[1]:full.clip_start[1] + full.clip_len[1]])
    assert cli_main(["subset", "--in", str(src), "--out", str(out), "--clip", "missing"]) == 2
    # --clips-of: the clips that another cache holds (exact names), with or without --clip
    other = tmp_path / "other.npz"
    full.subset(np.array([True, False, True])).save(other)
    assert cli_main(["subset", "--in", str(src), "--out", str(out), "--clips-of", str(other)]) == 0
    assert library.MotionData.load(out).clip_names == ["c0", "c2"]
    assert cli_main(["subset", "--in", str(src), "--out", str(out), "--clips-of", str(other), "--clip", "c1"]) == 0
    assert library.MotionData.load(out).clip_names == ["c0", "c1", "c2"]
    with pytest.raises(SystemExit):
        cli_main(["subset", "--in", str(src), "--out", str(out)])


@pytest.mark.parametrize("cmd", ["build", "subset"])
def test_cli_names_a_missing_output_folder_before_any_work(tmp_path, capsys, cmd):
    src = tmp_path / "all.npz"
    _tiny_data(C=1).save(src)
    out = tmp_path / "no-such-folder" / "motions.npz"
    args = (["build", "--src", str(tmp_path)] if cmd == "build" else ["subset", "--in", str(src), "--clip", "c0"])
    with pytest.raises(SystemExit) as e:
        cli_main(args + ["--out", str(out)])
    assert e.value.code == 2
    assert "no-such-folder" in capsys.readouterr().err and not out.parent.exists()
    with pytest.raises(SystemExit):  # and a report of the wrong kind is named as well
        cli_main(["build", "--src", str(tmp_path), "--out", str(src), "--report", str(tmp_path / "r.txt")])
    assert "r.txt" in capsys.readouterr().err


def test_split_by_amass_subdataset(tmp_path):
    """--split-by amass: the sub-dataset folder decides (facts.md 10.3), the later release's folder
    names included; a sub-dataset in no split is left out and named in the report."""
    root = tmp_path / "AMASS"
    T = 40
    trans = np.zeros((T, 3))
    trans[:, 0] = np.linspace(0.0, 0.4, T)  # a slow walk forward, upright (zero pose)
    trans[:, 2] = 0.95
    clip = dict(poses=np.zeros((T, 156)), trans=trans, betas=np.zeros(16), gender="neutral",
                mocap_framerate=np.array(30.0))
    for rel in ("ACCAD/Male1/walk_poses.npz", "Transitions/mazen/t1_poses.npz", "HumanEva/S1/box_poses.npz",
                "GRAB/s1/apple_poses.npz", "CMU/01/01_01_poses.npz", "CMU/01/shape.npz"):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        np.savez(root / rel, **clip)
    out, rep = tmp_path / "m.npz", tmp_path / "r.json"
    assert cli_main(["build", "--src", str(root), "--out", str(out), "--report", str(rep), "--split-by", "amass"]) == 0
    report = json.loads(rep.read_text())
    split = {c["name"]: c["split"] for c in report["accepted"]}
    assert split == {"AMASS/ACCAD/Male1/walk_poses": "train", "AMASS/CMU/01/01_01_poses": "train",
                     "AMASS/Transitions/mazen/t1_poses": "test", "AMASS/HumanEva/S1/box_poses": "valid"}
    assert [r["name"] for r in report["rejected"]] == ["AMASS/GRAB/s1/apple_poses"]
    assert report["rejected"][0]["reasons"][0]["kind"] == "split"
    assert "sub-dataset GRAB is in no split" in report["rejected"][0]["reasons"][0]["detail"]
    assert (report["summary"]["clips_found"], report["summary"]["clips_rejected"]) == (5, 1)
    s = report["summary"]["split"]
    assert (s["by"], s["train"], s["test"], s["valid"]) == ("amass", 2, 1, 1)
    assert library.MotionLibrary.load(out, split="valid").num_clips == 1
    assert library.MotionLibrary.load(out, split="train").num_clips == 2
    # a sub-dataset folder given as the source itself
    assert cli_main(["build", "--src", str(root / "HumanEva"), "--out", str(tmp_path / "h.npz"),
                     "--split-by", "amass"]) == 0
    assert library.MotionLibrary.load(tmp_path / "h.npz", split="valid").num_clips == 1
    with pytest.raises(SystemExit, match="no clip under .* AMASS sub-dataset"):
        cli_main(["build", "--src", str(root / "GRAB"), "--out", str(tmp_path / "g.npz"), "--split-by", "amass"])
    for extra in (["--test-list", str(rep)], ["--test-fraction", "0.2"]):
        with pytest.raises(SystemExit):
            cli_main(["build", "--src", str(root), "--out", str(tmp_path / "x.npz"), "--split-by", "amass", *extra])


def test_split_names():
    assert library.amass_subset_split("AMASS/BMLrub/rub001/a_poses") == ("BMLrub", library.SPLIT_TRAIN)
    assert library.amass_subset_split("data/ssm_synced/x/y") == ("ssm_synced", library.SPLIT_TEST)
    assert library.amass_subset_split("CMU") == (None, None)  # the file name is not a folder
    # the first folder that names a sub-dataset decides, a left-out one included
    assert library.amass_subset_split("AMASS/GRAB/KIT/x_poses") == ("GRAB", None)
    assert library.amass_subset_split("data/mine/x_poses") == (None, None)
    with pytest.raises(ValueError, match="split must be one of 'train', 'test', 'valid'"):
        library.split_code("val")


def test_a_cache_of_another_humanoid_is_named_by_the_env(tmp_path):
    """A cache that loads (its shapes agree with each other) but holds 3 bodies: the env says
    which file does not fit its humanoid."""
    from warp_sim.envs import ImitationEnv

    path = tmp_path / "three_bodies.npz"
    _tiny_data().save(path)
    with pytest.raises(ValueError, match=r"three_bodies\.npz: 3 bodies / 4 dofs, the model 24 / 69"):
        ImitationEnv(str(path), 1, device="cpu")


def _build_pair(tmp_path, shipped_clips, *options):
    """Two shipped clips built plainly and with ``options``: (source folder, plain cache, other
    cache, the other build's report)."""
    src = tmp_path / "src"
    src.mkdir()
    for f in shipped_clips[:2]:
        shutil.copy(f, src / f.name)
    plain, other, rep = tmp_path / "a.npz", tmp_path / "b.npz", tmp_path / "r.json"
    assert cli_main(["build", "--src", str(src), "--out", str(plain)]) == 0
    assert cli_main(["build", "--src", str(src), "--out", str(other), "--report", str(rep), *options]) == 0
    return src, plain, other, json.loads(rep.read_text())


def test_cli_build_grounds_planted_feet_and_reports_the_shift(tmp_path, shipped_clips, capsys):
    src, plain, planted, report = _build_pair(tmp_path, shipped_clips, "--ground", "planted")
    shifts = {c["name"]: c["ground_shift_m"] for c in report["accepted"]}
    assert report["summary"]["ground"]["mode"] == "planted" and report["summary"]["ground"]["max_sink_m"] == 0.04
    a, b = library.MotionData.load(plain), library.MotionData.load(planted)
    assert list(a.clip_names) == list(b.clip_names)
    for i, name in enumerate(a.clip_names):  # the same clip, moved down by its reported shift
        s, n = int(a.clip_start[i]), int(a.clip_len[i])
        assert 0.0 <= shifts[name] <= 0.04
        np.testing.assert_allclose(b.qpos[s:s + n, 2], a.qpos[s:s + n, 2] - shifts[name], atol=1e-5)
        np.testing.assert_allclose(b.qpos[s:s + n, 3:], a.qpos[s:s + n, 3:], atol=1e-6)
    assert "clips lowered" in capsys.readouterr().out
    with pytest.raises(SystemExit):  # as deep as the cleaning's penetration limit: refused
        cli_main(["build", "--src", str(src), "--out", str(planted), "--ground", "planted", "--ground-max-sink", "0.05"])
    assert "--ground-max-sink 0.05: must be >= 0 and below the cleaning's penetration_depth" in capsys.readouterr().err


def test_cli_build_levels_toes_only_where_they_reach_below_the_stance(tmp_path, shipped_clips, capsys):
    """--level-toes changes only toe angles (then the clip's height, grounded again), counts the
    toe-frames per clip in the report, and leaves no toe of the cache below the flat stance."""
    from warp_sim import smpl_humanoid
    from warp_sim.data import clean, retarget
    from warp_sim.data import rotations as rot

    _, plain, levelled, report = _build_pair(tmp_path, shipped_clips, "--level-toes")
    counts = {c["name"]: c["toe_frames_levelled"] for c in report["accepted"]}
    assert report["summary"]["toes"]["levelled"] and report["summary"]["toes"]["toe_frames_changed"] == sum(counts.values()) > 0
    assert "toes levelled" in capsys.readouterr().out
    model = smpl_humanoid()
    names = list(model.body_name)
    toe_cols = [c for t in retarget.TOES for c in range(7 + 3 * (names.index(t) - 1), 7 + 3 * names.index(t))]
    a, b = library.MotionData.load(plain), library.MotionData.load(levelled)
    gb = np.asarray(model.geom_body)
    col = gb[gb >= 0]
    for i, name in enumerate(a.clip_names):
        s, n = int(a.clip_start[i]), int(a.clip_len[i])
        qa, qb = a.qpos[s:s + n].astype(np.float64), b.qpos[s:s + n].astype(np.float64)
        np.testing.assert_allclose(np.delete(qb, toe_cols + [2], axis=1), np.delete(qa, toe_cols + [2], axis=1), atol=1e-6)
        dz = qb[:, 2] - qa[:, 2]
        np.testing.assert_allclose(dz, dz[0], atol=1e-5)  # one shift for the whole clip
        changed = np.any(np.abs(qb[:, toe_cols] - qa[:, toe_cols]) > 1e-5, axis=1)
        assert changed.sum() <= counts[name] <= 2 * changed.sum()  # a frame counts once per toe
        bp, bq = retarget.fk_numpy_via_model(model, qb)
        stance, _ = clean.planted_foot_height(model, bp, bq, 30.0)
        low = clean.geom_lowest_z(model, bp, bq)
        for t in retarget.TOES:
            toe_low = low[:, col == names.index(t)].min(axis=1)
            forward_z = rot.quat_rotate(bq[:, names.index(t)], np.broadcast_to([1.0, 0.0, 0.0], (n, 3)))[:, 2]
            # a toe under the stance lies flat (it could go no higher) or is within the 2 mm tolerance
            under = toe_low < (stance or 0.0) - 0.0025
            assert np.all(forward_z[under] > -retarget.FLAT_TOE_SLOPE - 0.02), (name, t, forward_z[under].min())
