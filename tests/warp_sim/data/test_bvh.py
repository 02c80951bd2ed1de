"""BVH reader/writer: round trips on synthetic files, channel semantics, malformed input."""

import numpy as np
import pytest

from warp_sim.data import bvh
from warp_sim.data import rotations as rot


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _synthetic(rng, T=7):
    """A small skeleton with mixed channel orders, 3- and 6-channel joints and End Sites."""
    names = ["Root", "A", "B", "C", "D"]
    parents = np.array([-1, 0, 1, 0, 3], dtype=np.int32)
    channels = [
        ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"],
        ["Zrotation", "Yrotation", "Xrotation"],
        ["Yrotation", "Xposition", "Zrotation", "Yposition", "Xrotation", "Zposition"],
        ["Xrotation", "Zrotation", "Yrotation"],
        [],
    ]
    offsets = rng.uniform(-0.5, 0.5, size=(5, 3))
    quat = rot.quat_normalize(rng.normal(size=(T, 5, 4)))
    quat[:, 4] = [0, 0, 0, 1]  # no rotation channels on D
    pos = np.broadcast_to(offsets, (T, 5, 3)).copy()
    pos[:, 0] = rng.uniform(-2, 2, size=(T, 3))
    pos[:, 2] = rng.uniform(-1, 1, size=(T, 3))  # position channels on a non-root joint
    return bvh.BVHMotion(joint_names=names, parents=parents, offsets=offsets, channels=channels,
                         end_sites=[(2, np.array([0.1, 0.2, 0.3])), (4, np.array([0.0, -0.1, 0.0]))],
                         local_quat=quat, local_pos=pos, frame_time=1 / 60, source="synthetic")


def _quat_close(a, b, atol):
    d = np.abs(np.sum(a * b, axis=-1))
    return np.all(d > 1 - atol)


def test_round_trip_synthetic(tmp_path, rng):
    m = _synthetic(rng)
    path = tmp_path / "syn.bvh"
    bvh.write_bvh(path, m, scale=0.01)  # written in cm
    r = bvh.read_bvh(path, scale=0.01)
    assert r.joint_names == m.joint_names
    np.testing.assert_array_equal(r.parents, m.parents)
    assert r.channels == m.channels
    np.testing.assert_allclose(r.offsets, m.offsets, atol=1e-6)
    np.testing.assert_allclose(r.local_pos, m.local_pos, atol=1e-6)
    assert _quat_close(r.local_quat, m.local_quat, 1e-9)
    assert r.frame_time == pytest.approx(m.frame_time, rel=1e-8)
    assert len(r.end_sites) == 2 and r.end_sites[0][0] == 2
    np.testing.assert_allclose(r.end_sites[0][1], [0.1, 0.2, 0.3], atol=1e-7)
    # second round trip is byte-identical
    path2 = tmp_path / "syn2.bvh"
    bvh.write_bvh(path2, r, scale=0.01)
    assert path.read_text() == path2.read_text()


def test_crlf_and_tabs_read_identically(tmp_path, rng):
    m = _synthetic(rng)
    path = tmp_path / "a.bvh"
    bvh.write_bvh(path, m)
    text = path.read_text()
    crlf = tmp_path / "b.bvh"
    crlf.write_bytes(text.replace("  ", "\t").replace("\n", "\r\n").encode())
    bom = tmp_path / "c.bvh"  # a UTF-8 byte-order mark, as some exporters write
    bom.write_bytes(b"\xef\xbb\xbf" + text.encode())
    a, b, c = bvh.read_bvh(path), bvh.read_bvh(crlf), bvh.read_bvh(bom)
    for other in (b, c):
        np.testing.assert_array_equal(a.local_quat, other.local_quat)
        np.testing.assert_array_equal(a.local_pos, other.local_pos)


SIMPLE = """HIERARCHY
ROOT Hips
{{
  OFFSET 0 90 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {{
    OFFSET 10 0 0
    CHANNELS {spine_channels}
    End Site
    {{
      OFFSET 0 5 0
    }}
  }}
}}
MOTION
Frames: 2
Frame Time: 0.0333333
{frames}
"""


def test_rotation_order_is_channel_order():
    a, b, c = 30.0, -50.0, 70.0
    text = SIMPLE.format(spine_channels="3 Zrotation Xrotation Yrotation",
                         frames=f"0 0 0 0 0 0 {a} {b} {c}\n1 2 3 0 0 0 0 0 0")
    m = bvh.parse_bvh(text)
    want = _rz(np.deg2rad(a)) @ _rx(np.deg2rad(b)) @ _ry(np.deg2rad(c))
    np.testing.assert_allclose(rot.quat_to_matrix(m.local_quat[0, 1]), want, atol=1e-12)
    # root translation comes from the channels, replacing the root OFFSET
    np.testing.assert_allclose(m.local_pos[1, 0], [1, 2, 3])


def test_non_root_position_channels_replace_offset():
    # Bandai Namco style: position channels hold the offset again; never add them.
    text = SIMPLE.format(spine_channels="6 Xposition Yposition Zposition Zrotation Xrotation Yrotation",
                         frames="0 90 0 0 0 0 10 0 0 0 0 0\n0 90 0 0 0 0 12 0 0 0 0 0")
    m = bvh.parse_bvh(text, scale=0.01)
    np.testing.assert_allclose(m.local_pos[:, 1], [[0.10, 0, 0], [0.12, 0, 0]], atol=1e-12)
    pos, _ = m.world_fk()
    np.testing.assert_allclose(pos[0, 1], [0.10, 0.90, 0.0], atol=1e-12)


def test_world_fk_and_z_up():
    # root rotated 90 deg about its Y (up) axis: the Spine offset +X goes to -Z
    text = SIMPLE.format(spine_channels="3 Zrotation Xrotation Yrotation",
                         frames="0 90 0 0 0 90 0 0 0\n0 90 0 0 0 0 0 0 0")
    m = bvh.parse_bvh(text, scale=0.01)
    pos, quat = m.world_fk()
    np.testing.assert_allclose(pos[0, 1], [0.0, 0.9, -0.1], atol=1e-12)
    np.testing.assert_allclose(pos[1, 1], [0.1, 0.9, 0.0], atol=1e-12)
    z = m.to_z_up()
    pz, _ = z.world_fk()
    # Y-up (x, y, z) -> Z-up (z, x, y): up stays up, +Z forward becomes +X
    np.testing.assert_allclose(pz[..., [1, 2, 0]], pos, atol=1e-12)
    assert z.up == "z"


@pytest.mark.parametrize("frame_time, src_frames, want", [("0.0333333", 20, 20), ("0.00833333", 13, 4),
                                                          ("0.0166667", 21, 11)])
def test_rounded_frame_times_keep_the_last_frame(rng, frame_time, src_frames, want):
    """Headers round 1/30, 1/120, 1/60 s to 6 or 7 digits: the resampled clip keeps the source's
    last frame (a 30 fps file is its own frames)."""
    m = _synthetic(rng, T=src_frames)
    m.frame_time = float(frame_time)
    r = m.resample(30)
    assert r.num_frames == want and r.fps == pytest.approx(30, abs=1e-9)
    if src_frames == want:
        np.testing.assert_array_equal(r.local_quat, m.local_quat)


def test_resample_120_to_30(rng):
    m = _synthetic(rng, T=13)
    m.frame_time = 1 / 120
    m.local_pos[:, 0] = np.arange(13)[:, None] * np.array([0.01, 0.0, 0.02])
    r = m.resample(30)
    assert r.num_frames == 4 and r.fps == pytest.approx(30)
    np.testing.assert_allclose(r.local_pos[:, 0], m.local_pos[::4, 0], atol=1e-12)
    assert _quat_close(r.local_quat, m.local_quat[::4], 1e-9)
    # halfway frame of 120->80 Hz is the slerp midpoint
    h = m.resample(80)
    mid = rot.quat_slerp(m.local_quat[1], m.local_quat[2], 0.5)
    assert _quat_close(h.local_quat[1], mid, 1e-9)


GOOD = SIMPLE.format(spine_channels="3 Zrotation Xrotation Yrotation",
                     frames="0 0 0 0 0 0 1 2 3\n0 0 0 0 0 0 4 5 6")


def _line_of(text, needle):
    for n, line in enumerate(text.splitlines(), start=1):
        if needle in line:
            return n
    raise AssertionError(needle)


@pytest.mark.parametrize("case", [
    "truncated", "extra_value", "missing_value", "bad_number", "nan", "unknown_channel",
    "zero_frames", "no_hierarchy", "no_motion", "bad_frame_time", "zero_frame_time",
    "unclosed_joint", "bad_offset", "blank_frame_line", "wrapped_frame"])
def test_malformed_files_name_file_and_line(tmp_path, case):
    text = GOOD
    if case == "blank_frame_line":  # between the two frames: named there, not at the end
        text = text.replace("0 0 0 0 0 0 1 2 3\n", "0 0 0 0 0 0 1 2 3\n\n")
        line, msg = _line_of(text, "0 0 0 0 0 0 1 2 3") + 1, "frame 1 has 0 values, expected 9"
    elif case == "wrapped_frame":
        text = text.replace("0 0 0 0 0 0 1 2 3\n", "0 0 0 0 0 0\n1 2 3\n")
        line, msg = _line_of(text, "0 0 0 0 0 0"), "frame 0 has 6 values, expected 9"
    elif case == "truncated":
        text = text.replace("0 0 0 0 0 0 4 5 6\n", "")
        line = _line_of(text, "0 0 0 0 0 0 1 2 3") + 1
        msg = "truncated"
    elif case == "extra_value":
        text = text.replace("4 5 6", "4 5 6 7")
        line, msg = _line_of(text, "4 5 6 7"), "has 10 values, expected 9"
    elif case == "missing_value":
        text = text.replace("1 2 3", "1 2")
        line, msg = _line_of(text, "0 0 0 0 0 0 1 2"), "has 8 values"
    elif case == "bad_number":
        text = text.replace("4 5 6", "4 x5 6")
        line, msg = _line_of(text, "x5"), "bad number 'x5'"
    elif case == "nan":
        text = text.replace("1 2 3", "1 nan 3")
        line, msg = _line_of(text, "nan"), "bad number 'nan'"
    elif case == "unknown_channel":
        text = text.replace("Zrotation Xrotation Yrotation\n    End", "Zrotation Xrotation Wrotation\n    End")
        line, msg = _line_of(text, "Wrotation"), "unknown channel name 'Wrotation'"
    elif case == "zero_frames":
        text = text.replace("Frames: 2", "Frames: 0")
        line, msg = _line_of(text, "Frames: 0"), "zero frames"
    elif case == "no_hierarchy":
        text = text.replace("HIERARCHY\n", "")
        line, msg = 1, "HIERARCHY"
    elif case == "no_motion":
        text = text[:text.index("MOTION")]
        line, msg = len(text.splitlines()), "no MOTION"
    elif case == "bad_frame_time":
        text = text.replace("Frame Time: 0.0333333", "Frame Time: fast")
        line, msg = _line_of(text, "Frame Time"), "bad Frame Time"
    elif case == "zero_frame_time":
        text = text.replace("Frame Time: 0.0333333", "Frame Time: 0")
        line, msg = _line_of(text, "Frame Time"), "Frame Time must be 0.001 to 1 s"
    elif case == "unclosed_joint":
        text = text.replace("  }\n}\nMOTION", "  }\nMOTION")
        line, msg = _line_of(text, "MOTION") - 1, "unexpected end of file"
    elif case == "bad_offset":
        text = text.replace("OFFSET 10 0 0", "OFFSET 10 zero 0")
        line, msg = _line_of(text, "OFFSET 10 zero"), "bad number 'zero'"
    path = tmp_path / f"{case}.bvh"
    path.write_text(text)
    with pytest.raises(bvh.BVHError) as ei:
        bvh.read_bvh(path)
    assert ei.value.line == line, str(ei.value)
    assert str(path) in str(ei.value)
    assert msg in str(ei.value)


def test_good_text_parses():
    m = bvh.parse_bvh(GOOD)
    assert m.num_frames == 2 and m.joint_names == ["Hips", "Spine"]


def test_missing_file_raises_bvherror(tmp_path):
    with pytest.raises(bvh.BVHError, match="cannot read"):
        bvh.read_bvh(tmp_path / "nope.bvh")


def test_long_file_parses(tmp_path, rng):
    # a long file goes through the vectorised frame parser; its speed (~0.3 s for 20000 frames
    # on one CPU core) is a benchmark figure, not asserted: a shared CPU makes wall clocks flaky
    m = _synthetic(rng, T=20000)
    path = tmp_path / "long.bvh"
    bvh.write_bvh(path, m)
    r = bvh.read_bvh(path)
    assert r.num_frames == 20000
    np.testing.assert_allclose(r.local_pos[:, 0], m.local_pos[:, 0], atol=1e-4)
    assert _quat_close(r.local_quat[-1], m.local_quat[-1], 1e-5)


@pytest.mark.parametrize("frame_time", ["1e6", "1e-9"])
def test_absurd_frame_time_is_rejected(tmp_path, frame_time):
    # resampling a 2-frame clip written with Frame Time 1e6 to 30 fps would need 6e7 frames
    path = tmp_path / "slow.bvh"
    path.write_text(GOOD.replace("Frame Time: 0.0333333", f"Frame Time: {frame_time}"))
    with pytest.raises(bvh.BVHError, match=r"Frame Time .*1 to 1000 fps") as ei:
        bvh.read_bvh(path)
    assert str(path) in str(ei.value)
