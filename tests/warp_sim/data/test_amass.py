"""AMASS npz reader on files written by the tests (AMASS itself cannot be shipped)."""

import numpy as np
import pytest

from warp_sim.data import amass, retarget
from warp_sim.data import rotations as rot


def _qpos_at(t, hands=True):
    """A smooth humanoid motion evaluated at times t (s)."""
    k = np.arange(69)
    hinge = 0.6 * np.sin(2 * np.pi * (0.3 + 0.02 * k)[None] * t[:, None] + k[None])
    if not hands:
        hinge[:, 3 * 17:3 * 18] = 0  # L_Hand (body 18)
        hinge[:, 3 * 22:3 * 23] = 0  # R_Hand (body 23)
    q = np.zeros((t.shape[0], 76))
    q[:, 0:3] = np.stack([0.9 * t, 0.2 * np.sin(t), 0.95 + 0.02 * np.cos(5 * t)], -1)
    q[:, 3:7] = rot.quat_mul(rot.quat_from_axis("z", 0.5 * t), rot.quat_from_axis("y", 0.1 * np.sin(3 * t)))
    q[:, 7:] = hinge
    return q


def _write_npz(path, qpos, fps, ncol=156, rate_key="mocap_framerate"):
    rp, rq, lq = retarget.rotations_from_qpos(qpos)
    pose = amass.sim_rotations_to_smpl_pose(rq, lq)  # (T, 24, 3) SMPL order
    T = qpos.shape[0]
    poses = np.zeros((T, ncol))
    if ncol == 72:
        poses[:] = pose.reshape(T, 72)
    else:
        poses[:, :66] = pose[:, :22].reshape(T, 66)
        poses[:, 66:] = 0.05  # SMPL-H finger joints: must be ignored
    np.savez(path, poses=poses, trans=rp - amass.SMPL_NEUTRAL_PELVIS, betas=np.ones(16),
             gender=np.array("female"), **{rate_key: np.array(float(fps))})


def _assert_qpos_close(a, b, atol):
    np.testing.assert_allclose(a[:, :3], b[:, :3], atol=atol)
    assert np.all(np.abs(np.sum(a[:, 3:7] * b[:, 3:7], -1)) > 1 - atol)
    np.testing.assert_allclose(a[:, 7:], b[:, 7:], atol=atol)


@pytest.mark.parametrize("ncol", [156, 72])
def test_reader_recovers_qpos_and_subsamples_60hz(tmp_path, ncol):
    t60 = np.arange(120) / 60.0
    qpos = _qpos_at(t60, hands=(ncol == 72))
    path = tmp_path / "clip_poses.npz"
    _write_npz(path, qpos, 60, ncol=ncol)
    got, fr = amass.read_amass(path)
    assert fr == 60.0 and got.shape == (60, 76)
    _assert_qpos_close(got, qpos[::2], 1e-6)


def test_non_integer_rate_is_resampled(tmp_path):
    t100 = np.arange(200) / 100.0
    path = tmp_path / "c.npz"
    _write_npz(path, _qpos_at(t100, hands=False), 100, rate_key="mocap_frame_rate")
    got, fr = amass.read_amass(path, fps=30)
    assert fr == 100.0
    n = got.shape[0]
    assert n == int(np.floor(1.99 * 30 + 1e-6)) + 1
    want = _qpos_at(np.arange(n) / 30.0, hands=False)
    _assert_qpos_close(got, want, 2e-3)  # slerp/lerp between 100 Hz samples


def test_upright_fix_semantics(tmp_path):
    # AMASS standing pose: root Rx(+90 deg) takes SMPL's Y-up body to the Z-up world; SMPL faces
    # +Z, which Rx(90) sends to -Y. A knee bend about SMPL's x (left) axis is our y hinge.
    poses = np.zeros((2, 72))
    poses[:, 0] = np.pi / 2
    poses[:, 3 * 4] = 0.5  # SMPL joint 4 = L_Knee
    path = tmp_path / "s.npz"
    np.savez(path, poses=poses, trans=np.zeros((2, 3)), mocap_framerate=np.array(30.0))
    q, _ = amass.read_amass(path)
    up = rot.quat_rotate(q[0, 3:7], [0, 0, 1.0])
    fwd = rot.quat_rotate(q[0, 3:7], [1.0, 0, 0])
    np.testing.assert_allclose(up, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(fwd, [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(q[0, 7 + 3:7 + 6], [0, 0.5, 0], atol=1e-12)  # L_Knee = body 2
    np.testing.assert_allclose(q[0, 7:10], 0, atol=1e-12)


@pytest.mark.parametrize("case,msg", [
    ("no_poses", "missing field 'poses'"), ("no_rate", "no mocap_framerate"),
    ("bad_shape", "poses must be"), ("bad_trans", "trans must be"), ("nan", "non-finite"),
    ("not_npz", "cannot read npz")])
def test_reader_errors(tmp_path, case, msg):
    path = tmp_path / f"{case}.npz"
    good = dict(poses=np.zeros((4, 156)), trans=np.zeros((4, 3)), mocap_framerate=np.array(120.0))
    if case == "no_poses":
        good.pop("poses")
    elif case == "no_rate":
        good.pop("mocap_framerate")
    elif case == "bad_shape":
        good["poses"] = np.zeros((4, 30))
    elif case == "bad_trans":
        good["trans"] = np.zeros((3, 3))
    elif case == "nan":
        good["poses"][1, 5] = np.nan
    if case == "not_npz":
        path.write_text("not a zip")
    else:
        np.savez(path, **good)
    with pytest.raises(amass.AMASSError, match=msg) as ei:
        amass.read_amass(path)
    assert str(path) in str(ei.value)


@pytest.mark.parametrize("rate", [1e-9, 0.5, 1e6])
def test_absurd_frame_rate_is_rejected_before_resampling(tmp_path, rate):
    # 1e-9 fps would resample 4 frames into ~1e10 output frames (tens of GiB)
    path = tmp_path / "rate.npz"
    np.savez(path, poses=np.zeros((4, 156)), trans=np.zeros((4, 3)), mocap_framerate=np.array(rate))
    with pytest.raises(amass.AMASSError, match=r"mocap_framerate .*between 1 and 1000") as ei:
        amass.read_amass(path)
    assert str(path) in str(ei.value)


def _good_npz_bytes(tmp_path):
    p = tmp_path / "good.npz"
    np.savez(p, poses=np.zeros((40, 156)), trans=np.zeros((40, 3)), mocap_framerate=np.array(30.0))
    return p.read_bytes()


@pytest.mark.parametrize("case", ["empty", "truncated", "bad_crc", "npy_renamed"])
def test_damaged_npz_gives_amass_error(tmp_path, case):
    raw = _good_npz_bytes(tmp_path)
    path = tmp_path / f"{case}.npz"
    if case == "empty":
        raw = b""
    elif case == "truncated":
        raw = raw[: len(raw) // 2]
    elif case == "bad_crc":
        i = raw.index(b"poses.npy") + 200  # inside the stored (uncompressed) member data
        raw = raw[:i] + bytes([raw[i] ^ 0xFF]) + raw[i + 1:]
    else:
        np.save(tmp_path / "a.npy", np.zeros((4, 156)))
        raw = (tmp_path / "a.npy").read_bytes()
    path.write_bytes(raw)
    with pytest.raises(amass.AMASSError) as ei:
        amass.read_amass(path)
    assert str(path) in str(ei.value)


@pytest.mark.parametrize("field, value, match", [
    ("mocap_framerate", np.zeros(0), r"field mocap_framerate must be one number .*0 value\(s\)"),
    ("mocap_framerate", np.array("30"), r"field mocap_framerate must be one number .*dtype <U2"),
    ("poses", np.zeros((4, 156), np.complex128), r"field poses must hold real numbers, got dtype complex128"),
    ("trans", np.full((4, 3), "a"), r"field trans must hold real numbers, got dtype <U1"),
])
def test_fields_of_the_wrong_kind_are_named(tmp_path, field, value, match):
    clip = dict(poses=np.zeros((4, 156)), trans=np.zeros((4, 3)), mocap_framerate=np.array(30.0))
    clip[field] = value
    path = tmp_path / "odd.npz"
    np.savez(path, **clip)
    with pytest.raises(amass.AMASSError, match=match) as ei:
        amass.read_amass(path)
    assert str(path) in str(ei.value)


def test_any_flipped_byte_of_a_compressed_clip_reads_the_same_or_names_the_file(tmp_path):
    """AMASS ships np.savez_compressed archives: a flipped byte in a deflate stream is zlib's
    error, in a zip header zipfile's; both are AMASSError naming the file."""
    path = tmp_path / "c.npz"
    rng = np.random.default_rng(1)
    np.savez_compressed(path, poses=rng.normal(size=(8, 156)) * 0.1, trans=rng.normal(size=(8, 3)),
                        mocap_framerate=np.array(30.0))
    raw = path.read_bytes()
    good, _ = amass.read_amass(path)
    for i in range(0, len(raw), 3):
        path.write_bytes(raw[:i] + bytes([raw[i] ^ 0x5A]) + raw[i + 1:])
        try:
            q, _ = amass.read_amass(path)
        except amass.AMASSError as e:
            assert str(path) in str(e), (i, e)
        else:
            assert q.shape == good.shape, i  # a flip in a value that still reads: same layout
