"""BVH motion files: reader, writer and world forward kinematics of the BVH skeleton.

Reading rules (they matter for real data, see shared/data/*/README.md):

* Any channel order per joint; 0-3 position and 0-3 rotation channels per joint. The local
  rotation is the product of the elementary rotations in the order the channels are listed,
  acting on column vectors (the standard BVH reading; e.g. ``Zrotation Xrotation Yrotation``
  gives R = Rz Rx Ry).
* Position channels replace the matching component of the joint's OFFSET as the local
  translation, on every joint (root included). They are never added to the OFFSET (Bandai
  Namco stores the bone offsets again in the position channels of every joint).
* ``scale`` multiplies every length (OFFSETs and position channels): 0.01 for centimetres,
  :data:`CMU_SCALE` for CMU/ASF units, 1 for metres. Angles are degrees in the file.
* The result is in the file's own axes; :meth:`BVHMotion.to_z_up` re-expresses a Y-up file in
  the project's Z-up frame (only the root's rotation and translation change).
* The MOTION block is parsed with numpy in one pass; malformed input raises :class:`BVHError`
  naming the file and the line.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from ..io_atomic import atomic_write_text
from . import rotations as rot

CM_SCALE = 0.01
CMU_SCALE = 0.056444  # CMU/ASF length unit -> m: (1/0.45) * 2.54 / 100 (CMU FAQ)

_CHANNELS = {"xposition": "Xposition", "yposition": "Yposition", "zposition": "Zposition",
             "xrotation": "Xrotation", "yrotation": "Yrotation", "zrotation": "Zrotation"}

# Y-up, facing +Z, left = +X  ->  Z-up, facing +X, left = +Y: (x, y, z) -> (z, x, y), i.e.
# 120 degrees about (1, 1, 1). The same quaternion SMPL uses for its upright frame.
Y_UP_TO_Z_UP_QUAT = np.array([0.5, 0.5, 0.5, 0.5])


class BVHError(ValueError):
    """Malformed BVH input; the message names the file and line."""

    def __init__(self, path: str, line: int | None, msg: str):
        where = f"{path}:{line}" if line is not None else str(path)
        super().__init__(f"{where}: {msg}")
        self.path = path
        self.line = line


@dataclasses.dataclass
class BVHMotion:
    """One BVH clip. J joints (End Sites are not joints), T frames, lengths in metres.

    ``local_quat[t, j]`` (xyzw) rotates joint j's frame relative to its parent's;
    ``local_pos[t, j]`` is joint j's origin in its parent's frame (the OFFSET with position
    channels substituted). For the root it is the world translation.
    """

    joint_names: list[str]
    parents: np.ndarray  # (J,) int32, -1 for the root
    offsets: np.ndarray  # (J, 3) OFFSETs, scaled
    channels: list[list[str]]  # per joint, canonical channel names in file order
    end_sites: list[tuple[int, np.ndarray]]  # (joint index, scaled OFFSET)
    local_quat: np.ndarray  # (T, J, 4) xyzw
    local_pos: np.ndarray  # (T, J, 3)
    frame_time: float  # s
    source: str = "<memory>"
    up: str = "y"  # up axis of the stored data: "y" or "z"

    @property
    def num_frames(self) -> int:
        return int(self.local_quat.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def duration(self) -> float:
        return self.num_frames * self.frame_time

    def joint_index(self, name: str) -> int:
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"{self.source}: no joint named {name!r}") from None

    def world_fk(self) -> tuple[np.ndarray, np.ndarray]:
        """World joint positions (T, J, 3) and orientations (T, J, 4) xyzw."""
        return forward_kinematics(self.parents, self.local_pos, self.local_quat)

    def to_z_up(self) -> "BVHMotion":
        """Copy expressed in the project frame: Z up, and a Y-up file's +Z (forward) -> +X."""
        if self.up == "z":
            return dataclasses.replace(self)
        if self.up != "y":
            raise ValueError(f"{self.source}: unknown up axis {self.up!r}")
        out = dataclasses.replace(self, local_quat=self.local_quat.copy(),
                                  local_pos=self.local_pos.copy(), up="z")
        for j in np.flatnonzero(self.parents < 0):
            out.local_quat[:, j] = rot.quat_mul(Y_UP_TO_Z_UP_QUAT, self.local_quat[:, j])
            out.local_pos[:, j] = rot.quat_rotate(Y_UP_TO_Z_UP_QUAT, self.local_pos[:, j])
        return out

    def resample(self, fps: float) -> "BVHMotion":
        """Resample to ``fps`` over the same duration: slerp rotations, lerp translations.

        A Frame Time is written to 6 or 7 digits ("0.0333333" is 30.00003 fps): a rate within 1e-4
        of ``fps`` is ``fps``, its frames kept as they are, and the last output frame may fall up
        to 1/1000 of a frame period past the source's end, so that rounding in the header does
        not drop the clip's last frame."""
        if abs(fps - self.fps) < 1e-4 * fps:
            return dataclasses.replace(self, frame_time=1.0 / fps)
        t_src = np.arange(self.num_frames) * self.frame_time
        n_out = int(np.floor(t_src[-1] * fps + 1e-3)) + 1
        t_out = np.arange(n_out) / fps
        f = np.clip(t_out / self.frame_time, 0, self.num_frames - 1)
        i0 = np.minimum(np.floor(f).astype(int), self.num_frames - 1)
        i1 = np.minimum(i0 + 1, self.num_frames - 1)
        w = (f - i0)[:, None]
        quat = rot.quat_slerp(self.local_quat[i0], self.local_quat[i1], np.repeat(w, self.num_joints, 1))
        pos = self.local_pos[i0] * (1 - w[..., None]) + self.local_pos[i1] * w[..., None]
        return dataclasses.replace(self, local_quat=quat, local_pos=pos, frame_time=1.0 / fps)

    def slice(self, start: int, stop: int | None = None) -> "BVHMotion":
        return dataclasses.replace(self, local_quat=self.local_quat[start:stop],
                                   local_pos=self.local_pos[start:stop])


def forward_kinematics(parents: np.ndarray, local_pos: np.ndarray,
                       local_quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World FK of a tree with parents[j] < j: returns (T, J, 3) positions, (T, J, 4) quats."""
    T, J = local_quat.shape[:2]
    pos = np.empty((T, J, 3))
    quat = np.empty((T, J, 4))
    for j in range(J):
        p = parents[j]
        if p < 0:
            pos[:, j] = local_pos[:, j]
            quat[:, j] = local_quat[:, j]
        else:
            pos[:, j] = pos[:, p] + rot.quat_rotate(quat[:, p], local_pos[:, j])
            quat[:, j] = rot.quat_mul(quat[:, p], local_quat[:, j])
    return pos, rot.quat_normalize(quat)


# --------------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------------

class _Tokens:
    def __init__(self, path: str, lines: list[str]):
        self.path = path
        self.items: list[tuple[str, int]] = []
        for n, line in enumerate(lines, start=1):
            for tok in line.split():
                self.items.append((tok, n))
        self.i = 0
        self.last_line = len(lines)

    def peek(self) -> tuple[str | None, int]:
        if self.i < len(self.items):
            return self.items[self.i]
        return None, self.last_line

    def next(self, what: str) -> tuple[str, int]:
        tok, line = self.peek()
        if tok is None:
            raise BVHError(self.path, line, f"unexpected end of file, expected {what}")
        self.i += 1
        return tok, line

    def expect(self, word: str) -> int:
        tok, line = self.next(repr(word))
        if tok.upper() != word.upper():
            raise BVHError(self.path, line, f"expected {word!r}, found {tok!r}")
        return line

    def number(self, what: str) -> float:
        tok, line = self.next(what)
        try:
            v = float(tok)
        except ValueError:
            raise BVHError(self.path, line, f"bad number {tok!r} for {what}") from None
        if not np.isfinite(v):
            raise BVHError(self.path, line, f"non-finite number {tok!r} for {what}")
        return v


def read_bvh(path: str | os.PathLike, scale: float = 1.0, up: str = "y") -> BVHMotion:
    """Read a BVH file. ``scale`` converts file lengths to metres; ``up`` is the file's up axis."""
    path = str(path)
    if up not in ("y", "z"):
        raise ValueError(f"{path}: up must be 'y' or 'z', got {up!r}")
    try:
        with open(path, "r", encoding="utf-8-sig", errors="replace") as fh:  # -sig: a byte-order mark is not text
            text = fh.read()
    except OSError as e:
        raise BVHError(path, None, f"cannot read file: {e}") from None
    return parse_bvh(text, path=path, scale=scale, up=up)


def parse_bvh(text: str, path: str = "<string>", scale: float = 1.0, up: str = "y") -> BVHMotion:
    lines = text.splitlines()  # handles \n, \r\n and \r
    # Split at the MOTION keyword so the hierarchy tokenizer never sees the (large) data block.
    motion_line = None
    for n, line in enumerate(lines):
        if line.strip().upper() == "MOTION":
            motion_line = n
            break
    if motion_line is None:
        raise BVHError(path, len(lines), "no MOTION section")
    toks = _Tokens(path, lines[:motion_line])
    tok, line = toks.peek()
    if tok is None or tok.upper() != "HIERARCHY":
        raise BVHError(path, line, f"file must start with HIERARCHY, found {tok!r}")
    toks.next("HIERARCHY")

    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    end_sites: list[tuple[int, np.ndarray]] = []

    def parse_joint(parent: int, keyword_line: int) -> None:
        name, nline = toks.next("joint name")
        if name == "{":
            raise BVHError(path, nline, "joint without a name")
        if name in names:
            raise BVHError(path, nline, f"duplicate joint name {name!r}")
        idx = len(names)
        names.append(name)
        parents.append(parent)
        offsets.append([0.0, 0.0, 0.0])
        channels.append([])
        toks.expect("{")
        while True:
            tok, tline = toks.next("OFFSET, CHANNELS, JOINT, End Site or '}'")
            key = tok.upper()
            if key == "OFFSET":
                offsets[idx] = [toks.number("OFFSET x"), toks.number("OFFSET y"), toks.number("OFFSET z")]
            elif key == "CHANNELS":
                ntok, cline = toks.next("channel count")
                try:
                    count = int(ntok)
                except ValueError:
                    raise BVHError(path, cline, f"bad channel count {ntok!r}") from None
                if not 0 <= count <= 6:
                    raise BVHError(path, cline, f"channel count {count} out of range 0..6")
                chans = []
                for _ in range(count):
                    ctok, cl = toks.next("channel name")
                    canon = _CHANNELS.get(ctok.lower())
                    if canon is None:
                        raise BVHError(path, cl, f"unknown channel name {ctok!r} on joint {name!r}")
                    if canon in chans:
                        raise BVHError(path, cl, f"channel {canon} repeated on joint {name!r}")
                    chans.append(canon)
                channels[idx] = chans
            elif key == "JOINT":
                parse_joint(idx, tline)
            elif key == "END":
                toks.expect("Site")
                toks.expect("{")
                toks.expect("OFFSET")
                off = np.array([toks.number("End Site x"), toks.number("End Site y"),
                                toks.number("End Site z")])
                toks.expect("}")
                end_sites.append((idx, off * scale))
            elif key == "}":
                return
            else:
                raise BVHError(path, tline, f"unexpected token {tok!r} in joint {name!r}")

    tok, line = toks.next("ROOT")
    if tok.upper() != "ROOT":
        raise BVHError(path, line, f"expected ROOT, found {tok!r}")
    parse_joint(-1, line)
    tok, line = toks.peek()
    if tok is not None:
        raise BVHError(path, line, f"unexpected {tok!r} after the skeleton (only one ROOT supported)")

    # --- MOTION header -----------------------------------------------------------------------
    def header(n: int, label: str) -> str:
        if n >= len(lines):
            raise BVHError(path, len(lines), f"missing '{label}' line")
        s = lines[n].strip()
        if not s.upper().startswith(label.upper()):
            raise BVHError(path, n + 1, f"expected '{label}', found {s[:40]!r}")
        return s[len(label):].strip()

    n_frames_txt = header(motion_line + 1, "Frames:")
    try:
        n_frames = int(n_frames_txt)
    except ValueError:
        raise BVHError(path, motion_line + 2, f"bad frame count {n_frames_txt!r}") from None
    if n_frames <= 0:
        raise BVHError(path, motion_line + 2, f"zero frames (Frames: {n_frames})")
    ft_txt = header(motion_line + 2, "Frame Time:")
    try:
        frame_time = float(ft_txt)
    except ValueError:
        raise BVHError(path, motion_line + 3, f"bad Frame Time {ft_txt!r}") from None
    # 1 to 1000 fps: beyond, resampling would allocate absurd frame counts (Frame Time 1e6)
    if not np.isfinite(frame_time) or not 1e-3 <= frame_time <= 1.0:
        raise BVHError(path, motion_line + 3, f"Frame Time must be 0.001 to 1 s (1 to 1000 fps), "
                                              f"got {ft_txt!r}")

    # --- MOTION data: one numpy conversion over the whole block ------------------------------
    first = motion_line + 3  # 0-based index of the first data line
    data_lines = lines[first:]
    while data_lines and not data_lines[-1].strip():
        data_lines.pop()
    n_chan = sum(len(c) for c in channels)
    # values per line first: a blank line or a frame wrapped over two lines is named where it is,
    # not as a line count that is off at the end of the file
    split = [ln.split() for ln in data_lines]
    counts = np.fromiter((len(s) for s in split), dtype=np.int64, count=len(split))
    bad = np.flatnonzero(counts != n_chan)
    if bad.size:
        k = int(bad[0])
        raise BVHError(path, first + k + 1,
                       f"frame {k} has {counts[k]} values, expected {n_chan} (sum of CHANNELS)")
    if len(data_lines) < n_frames:
        raise BVHError(path, first + len(data_lines) + 1,
                       f"truncated MOTION block: header says {n_frames} frames, found {len(data_lines)}")
    if len(data_lines) > n_frames:
        raise BVHError(path, first + n_frames + 1,
                       f"MOTION block has {len(data_lines)} lines, header says {n_frames} frames")
    flat = [t for s in split for t in s]
    try:
        values = np.array(flat, dtype=np.float64).reshape(n_frames, n_chan)
        ok = bool(np.isfinite(values).all())
    except ValueError:
        ok = False
    if not ok:
        for k, s in enumerate(split):
            for t in s:
                try:
                    v = float(t)
                except ValueError:
                    v = np.nan
                if not np.isfinite(v):
                    raise BVHError(path, first + k + 1, f"bad number {t!r} in frame {k}")
        raise BVHError(path, first + 1, "bad numbers in MOTION block")  # not reached

    return _assemble(names, parents, offsets, channels, end_sites, values, frame_time,
                     scale, path, up)


def _assemble(names, parents, offsets, channels, end_sites, values, frame_time, scale, path, up):
    J = len(names)
    T = values.shape[0]
    offsets = np.asarray(offsets, dtype=np.float64) * scale
    local_pos = np.broadcast_to(offsets, (T, J, 3)).copy()
    local_quat = rot.quat_identity((T, J))
    col = 0
    for j, chans in enumerate(channels):
        rot_axes = ""
        rot_cols = []
        for c in chans:
            axis = "xyz".index(c[0].lower())
            if c.endswith("position"):
                local_pos[:, j, axis] = values[:, col] * scale
            else:
                rot_axes += c[0].lower()
                rot_cols.append(col)
            col += 1
        if rot_axes:
            q = rot.quat_identity((T,))
            for a, c in zip(rot_axes, rot_cols):
                q = rot.quat_mul(q, rot.quat_from_axis(a, np.deg2rad(values[:, c])))
            local_quat[:, j] = q
    return BVHMotion(joint_names=list(names), parents=np.asarray(parents, dtype=np.int32),
                     offsets=offsets, channels=[list(c) for c in channels], end_sites=end_sites,
                     local_quat=rot.quat_normalize(local_quat), local_pos=local_pos,
                     frame_time=float(frame_time), source=path, up=up)


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------

def quat_to_euler(q: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic Tait-Bryan angles (rad) for R = R_order[0] R_order[1] R_order[2]."""
    i, j, k = ("xyz".index(a) for a in order)
    if len({i, j, k}) != 3:
        raise ValueError(f"unsupported rotation order {order!r} (need three distinct axes)")
    sign = 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
    m = rot.quat_to_matrix(q)
    b = np.arcsin(np.clip(sign * m[..., i, k], -1.0, 1.0))
    a = np.arctan2(-sign * m[..., j, k], m[..., k, k])
    c = np.arctan2(-sign * m[..., i, j], m[..., i, i])
    return np.stack([a, b, c], axis=-1)


def write_bvh(path: str | os.PathLike, motion: BVHMotion, scale: float = 1.0,
              precision: int = 9) -> None:
    """Write ``motion`` as BVH (lengths divided by ``scale``), atomically.

    Rotation channels must be all three axes or none per joint.
    """
    path = str(path)
    T, J = motion.num_frames, motion.num_joints
    children: dict[int, list[int]] = {j: [] for j in range(-1, J)}
    for j, p in enumerate(motion.parents):
        children[int(p)].append(j)
    ends: dict[int, list[np.ndarray]] = {}
    for j, off in motion.end_sites:
        ends.setdefault(j, []).append(off)
    fmt = f"{{:.{precision}g}}"
    out: list[str] = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        ind = "  " * depth
        out.append(f"{ind}{'ROOT' if motion.parents[j] < 0 else 'JOINT'} {motion.joint_names[j]}")
        out.append(f"{ind}{{")
        out.append(f"{ind}  OFFSET " + " ".join(fmt.format(v / scale) for v in motion.offsets[j]))
        if motion.channels[j]:
            out.append(f"{ind}  CHANNELS {len(motion.channels[j])} " + " ".join(motion.channels[j]))
        for c in children[j]:
            emit(c, depth + 1)
        for off in ends.get(j, []):
            out.append(f"{ind}  End Site")
            out.append(f"{ind}  {{")
            out.append(f"{ind}    OFFSET " + " ".join(fmt.format(v / scale) for v in off))
            out.append(f"{ind}  }}")
        out.append(f"{ind}}}")

    for r in children[-1]:
        emit(r, 0)
    cols = []
    for j, chans in enumerate(motion.channels):
        rot_order = "".join(c[0].lower() for c in chans if c.endswith("rotation"))
        if rot_order and len(rot_order) != 3:
            raise ValueError(f"{path}: writer needs 0 or 3 rotation channels on {motion.joint_names[j]!r}")
        eul = np.rad2deg(quat_to_euler(motion.local_quat[:, j], rot_order)) if rot_order else None
        for c in chans:
            axis = "xyz".index(c[0].lower())
            if c.endswith("position"):
                cols.append(motion.local_pos[:, j, axis] / scale)
            else:
                cols.append(eul[:, rot_order.index(c[0].lower())])
    values = np.stack(cols, axis=1) if cols else np.zeros((T, 0))
    out += ["MOTION", f"Frames: {T}", f"Frame Time: {motion.frame_time:.9g}"]
    body = "\n".join(" ".join(fmt.format(v) for v in row) for row in values)
    atomic_write_text(path, "\n".join(out) + "\n" + body + "\n")


