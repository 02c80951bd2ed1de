"""Motion library: many humanoid clips in flat device arrays, sampled and interpolated on device.

Per frame (all clips back to back, F frames in total; world frame unless stated):

=================  =============  ==========================================================
array              cache dtype    meaning
=================  =============  ==========================================================
qpos               float32        (F, 76) root pos, root quat xyzw, 69 hinge angles
body_pos           float32        (F, 24, 3) body origins from ``warp_sim.forward_kinematics``
body_quat          float16        (F, 24, 4) xyzw, renormalised on load (~1e-3 per component)
body_lin_vel       float16        (F, 24, 3) m/s: central difference, Gaussian sigma 2 frames
body_ang_vel       float16        (F, 24, 3) rad/s world frame: forward quaternion difference
                                  (last frame repeated), Gaussian sigma 2 frames (as PHC's
                                  poselib; ZhengyiLuo/PHC poselib/poselib/skeleton/skeleton3d.py)
dof_vel            float16        (F, 69) rad/s: central difference of the hinge angles
=================  =============  ==========================================================

Positions and hinge angles stay float32 (float16 has 1 mm steps only up to 2 m, and hinge
angles are unwrapped); velocities and unit quaternions lose nothing that matters in float16.
On the device everything is float32. The cache is an ``.npz`` (zip, deflate) written to a
temporary file next to the target and moved into place.

Per clip: name, fps, start frame, length, split (0 train / 1 test), source file, retargeting
error. Sampling weights are a torch tensor on the device that the trainer may overwrite.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import tokenize
import zipfile
import zlib

import numpy as np

from ..io_atomic import atomic_open
from . import rotations as rot

# What np.load and its NpzFile raise on a damaged archive, besides ValueError: empty or truncated
# (OSError, EOFError), bad CRC or zip header (BadZipFile, NotImplementedError for a garbled
# compression method, UnicodeDecodeError for a garbled member name), a corrupt deflate stream
# (zlib.error), a corrupt .npy header (numpy parses it with tokenize and ast). The npz readers
# (this cache, AMASS clips) turn them into errors naming the file.
NPZ_READ_ERRORS = (OSError, EOFError, zipfile.BadZipFile, NotImplementedError, UnicodeDecodeError, zlib.error,
                   SyntaxError, tokenize.TokenError)

CACHE_VERSION = 1
SPLIT_TRAIN = 0
SPLIT_TEST = 1
SPLIT_VALID = 2  # the AMASS protocol's validation sub-datasets: neither trained on nor in the test set
SPLIT_CODES = {"train": SPLIT_TRAIN, "test": SPLIT_TEST, "valid": SPLIT_VALID}

# The AMASS split by sub-dataset of PHC / PULSE (facts.md 10.3). A sub-dataset in none of the three
# is left out, as the public conversion leaves it out.
AMASS_SPLITS = {
    "test": ("Transitions_mocap", "SSM_synced"),
    "valid": ("HumanEva", "MPI_HDM05", "SFU", "MPI_mosh"),
    "train": ("CMU", "MPI_Limits", "TotalCapture", "KIT", "EKUT", "TCD_handMocap", "BMLhandball", "DanceDB",
              "ACCAD", "BMLmovi", "BioMotionLab_NTroje", "Eyes_Japan_Dataset", "DFaust_67"),
}
# Folder names of AMASS's later (SMPL+H G) download for the same sub-datasets.
AMASS_ALIASES = {"Transitions": "Transitions_mocap", "SSM": "SSM_synced", "HDM05": "MPI_HDM05",
                 "MoSh": "MPI_mosh", "PosePrior": "MPI_Limits", "TCDHands": "TCD_handMocap",
                 "BMLrub": "BioMotionLab_NTroje", "EyesJapanDataset": "Eyes_Japan_Dataset", "DFaust": "DFaust_67"}
# AMASS sub-datasets released after the protocol was fixed, in none of its splits
AMASS_LEFT_OUT = ("GRAB", "SOMA", "CNRS", "WEIZMANN", "HUMAN4D")
_AMASS_SUBSET_SPLIT: dict[str, int | None] = {
    name.lower(): SPLIT_CODES[split] for split, names in AMASS_SPLITS.items() for name in names}
_AMASS_SUBSET_SPLIT.update({alias.lower(): _AMASS_SUBSET_SPLIT[name.lower()] for alias, name in AMASS_ALIASES.items()})
_AMASS_SUBSET_SPLIT.update({name.lower(): None for name in AMASS_LEFT_OUT})


def amass_subset_split(name: str) -> tuple[str | None, int | None]:
    """(sub-dataset, split code) of a clip name '<src folder>/<relative path>' from the first path
    part (the source folder included) that names an AMASS sub-dataset, case-insensitively: code
    None for a sub-dataset in no split (GRAB/KIT/... stays out); (None, None) when no part names one."""
    for part in name.split("/")[:-1]:
        if part.lower() in _AMASS_SUBSET_SPLIT:
            return part, _AMASS_SUBSET_SPLIT[part.lower()]
    return None, None


def split_code(split: str) -> int:
    code = SPLIT_CODES.get(split)
    if code is None:
        raise ValueError(f"split must be one of {', '.join(map(repr, SPLIT_CODES))} or None, got {split!r}")
    return code


def is_test_clip(name: str, test_fraction: float) -> bool:
    """Stable split: sha1 of the clip name mapped to [0, 1) against the test fraction."""
    h = int(hashlib.sha1(name.encode("utf-8")).hexdigest()[:8], 16) / 2.0 ** 32
    return h < test_fraction


def split_clips(names: list[str], test_fraction: float = 0.1,
                test_list: list[str] | None = None) -> np.ndarray:
    """SPLIT_TRAIN / SPLIT_TEST per clip; ``test_list`` (clip names) overrides the hash."""
    if test_list is not None:
        wanted = set(test_list)
        return np.array([SPLIT_TEST if n in wanted else SPLIT_TRAIN for n in names], dtype=np.int8)
    return np.array([SPLIT_TEST if is_test_clip(n, test_fraction) else SPLIT_TRAIN for n in names],
                    dtype=np.int8)


def clip_control_steps(clip_len, clip_fps, control_dt: float) -> np.ndarray:
    """Control steps that cover each clip: (len - 1) / fps / control_dt, floored in float64, so a
    30 fps clip at 30 Hz gives exactly len - 1 at any length (float32 durations lose that past
    about 2,000 frames); clip_fps None means one control step per frame."""
    clip_len = np.asarray(clip_len, dtype=np.int64)
    if clip_fps is None:
        return np.maximum(clip_len - 1, 0)
    duration = (clip_len - 1).clip(min=0) / np.asarray(clip_fps, dtype=np.float64)
    return np.floor(duration / control_dt + 1e-6).astype(np.int64)


def clip_velocities(qpos: np.ndarray, body_pos: np.ndarray, body_quat: np.ndarray, fps: float,
                    sigma: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference velocities of one clip, following PHC's poselib (ZhengyiLuo/PHC
    poselib/poselib/skeleton/skeleton3d.py): linear = central difference (np.gradient) then a
    Gaussian of sigma 2 frames; angular = forward quaternion difference, same Gaussian."""
    dt = 1.0 / fps
    T = qpos.shape[0]
    if T < 2:
        z = np.zeros_like(body_pos)
        return z, z.copy(), np.zeros((T, qpos.shape[1] - 7))
    lin = np.gradient(body_pos, dt, axis=0)
    lin = rot.gaussian_filter1d(lin, sigma, axis=0)
    dq = rot.quat_mul(body_quat[1:], rot.quat_conj(body_quat[:-1]))  # world-frame increment
    ang = rot.quat_to_axis_angle(dq) / dt
    ang = np.concatenate([ang, ang[-1:]], axis=0)
    ang = rot.gaussian_filter1d(ang, sigma, axis=0)
    dof_vel = np.gradient(qpos[:, 7:], dt, axis=0)
    return lin, ang, dof_vel


@dataclasses.dataclass
class MotionData:
    """Host-side library content (what the cache file holds)."""

    clip_names: list[str]
    clip_fps: np.ndarray  # (C,) float32
    clip_start: np.ndarray  # (C,) int32
    clip_len: np.ndarray  # (C,) int32
    clip_split: np.ndarray  # (C,) int8
    clip_source: list[str]
    clip_error: np.ndarray  # (C,) float32 mean retargeting error (m), nan if unknown
    qpos: np.ndarray  # (F, nq)
    body_pos: np.ndarray  # (F, nbody, 3)
    body_quat: np.ndarray  # (F, nbody, 4)
    body_lin_vel: np.ndarray
    body_ang_vel: np.ndarray
    dof_vel: np.ndarray  # (F, ndof)

    @property
    def num_clips(self) -> int:
        return len(self.clip_names)

    @property
    def num_frames(self) -> int:
        return int(self.qpos.shape[0])

    def subset(self, keep: np.ndarray) -> "MotionData":
        keep = np.flatnonzero(np.asarray(keep))
        frames = np.concatenate([np.arange(self.clip_start[c], self.clip_start[c] + self.clip_len[c])
                                 for c in keep]) if keep.size else np.zeros(0, dtype=np.int64)
        lens = self.clip_len[keep]
        start = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int32) if keep.size else lens
        return MotionData(
            clip_names=[self.clip_names[c] for c in keep], clip_fps=self.clip_fps[keep],
            clip_start=start, clip_len=lens, clip_split=self.clip_split[keep],
            clip_source=[self.clip_source[c] for c in keep], clip_error=self.clip_error[keep],
            qpos=self.qpos[frames], body_pos=self.body_pos[frames], body_quat=self.body_quat[frames],
            body_lin_vel=self.body_lin_vel[frames], body_ang_vel=self.body_ang_vel[frames],
            dof_vel=self.dof_vel[frames])

    # --- cache file --------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> int:
        """Write the compact cache atomically; returns its size in bytes."""
        path = str(path)
        arrays = dict(
            version=np.array(CACHE_VERSION, dtype=np.int32),
            clip_names=np.array(self.clip_names, dtype=np.str_),
            clip_source=np.array(self.clip_source, dtype=np.str_),
            clip_fps=self.clip_fps.astype(np.float32), clip_start=self.clip_start.astype(np.int32),
            clip_len=self.clip_len.astype(np.int32), clip_split=self.clip_split.astype(np.int8),
            clip_error=self.clip_error.astype(np.float32),
            qpos=self.qpos.astype(np.float32), body_pos=self.body_pos.astype(np.float32),
            body_quat=self.body_quat.astype(np.float16),
            body_lin_vel=self.body_lin_vel.astype(np.float16),
            body_ang_vel=self.body_ang_vel.astype(np.float16),
            dof_vel=self.dof_vel.astype(np.float16),
        )
        with atomic_open(path, "wb") as fh:
            np.savez_compressed(fh, **arrays)
        return os.path.getsize(path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "MotionData":
        path = str(path)
        try:
            data = cls._read(path)
        except ValueError as e:
            if path in str(e):  # ours, naming the file and field
                raise
            raise ValueError(f"{path}: cannot read motion cache: {e}") from None  # numpy's, on a damaged member
        except NPZ_READ_ERRORS as e:
            raise ValueError(f"{path}: cannot read motion cache: {type(e).__name__}: {e}") from None
        data._check(path)
        return data

    def _check(self, path: str) -> None:
        """Every field's shape against the clip table and the frame count (the kernels index
        with clip_start + frame, unchecked)."""
        C, F = self.num_clips, self.qpos.shape[0] if self.qpos.ndim == 2 else -1
        if self.qpos.ndim != 2 or self.qpos.shape[1] < 7:
            raise ValueError(f"{path}: motion cache field qpos has shape {self.qpos.shape}, expected (F, 7 + ndof)")
        nd = self.qpos.shape[1] - 7
        nb = self.body_pos.shape[1] if self.body_pos.ndim == 3 else -1
        expect = {"clip_fps": (C,), "clip_start": (C,), "clip_len": (C,), "clip_split": (C,),
                  "clip_error": (C,), "body_pos": (F, nb, 3), "body_quat": (F, nb, 4),
                  "body_lin_vel": (F, nb, 3), "body_ang_vel": (F, nb, 3), "dof_vel": (F, nd)}
        for field, shape in expect.items():
            got = np.shape(getattr(self, field))
            if got != shape or nb < 1:
                raise ValueError(f"{path}: motion cache field {field} has shape {got}, expected {shape} "
                                 f"({C} clips, {F} frames, qpos {self.qpos.shape[1]} wide, body_pos {self.body_pos.shape})")
        if len(self.clip_source) != C:
            raise ValueError(f"{path}: motion cache field clip_source has {len(self.clip_source)} entries, expected {C}")
        if C and (self.clip_len.min() < 1 or not np.array_equal(
                self.clip_start, np.concatenate([[0], np.cumsum(self.clip_len)[:-1]]))):
            raise ValueError(f"{path}: motion cache fields clip_start/clip_len are not back-to-back clips of >= 1 frame")
        if not np.all(np.isfinite(self.clip_fps) & (self.clip_fps >= 1.0) & (self.clip_fps <= 1000.0)):
            raise ValueError(f"{path}: motion cache field clip_fps must be finite frame rates of 1 to 1000 fps")
        # NaN or inf in a reference would reach every reward and observation of its worlds unnoticed
        for field in ("qpos", "body_pos", "body_quat", "body_lin_vel", "body_ang_vel", "dof_vel"):
            finite = np.isfinite(getattr(self, field)).reshape(F, -1).all(axis=1)
            if not finite.all():
                self._raise_at_frame(path, field, int(np.flatnonzero(~finite)[0]), "holds NaN or inf")

    def _raise_at_frame(self, path: str, field: str, frame: int, what: str) -> None:
        clip = int(np.searchsorted(self.clip_start, frame, side="right")) - 1
        raise ValueError(f"{path}: motion cache field {field} {what} at frame {frame} (clip "
                         f"{self.clip_names[clip]!r}, its frame {frame - int(self.clip_start[clip])})")

    @classmethod
    def _read(cls, path: str) -> "MotionData":
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise ValueError(f"{path}: cannot read motion cache: {e}") from None
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError(f"{path}: cannot read motion cache: not an npz archive")
        with z:
            need = ["version", "clip_names", "clip_fps", "clip_start", "clip_len", "clip_split", "qpos",
                    "body_pos", "body_quat", "body_lin_vel", "body_ang_vel", "dof_vel"]
            missing = [k for k in need if k not in z]
            if missing:
                raise ValueError(f"{path}: motion cache lacks fields {missing}")
            try:
                version = int(z["version"])
            except (TypeError, ValueError) as e:
                raise ValueError(f"{path}: motion cache field version is not an integer ({e})") from None
            if version != CACHE_VERSION:
                raise ValueError(f"{path}: motion cache version {version}, expected {CACHE_VERSION}")
            names = [str(s) for s in z["clip_names"]]
            C = len(names)
            f32 = lambda k: np.asarray(z[k], dtype=np.float32)  # noqa: E731
            quat = f32("body_quat")
            data = cls(
                clip_names=names, clip_fps=f32("clip_fps"),
                clip_start=np.asarray(z["clip_start"], dtype=np.int32),
                clip_len=np.asarray(z["clip_len"], dtype=np.int32),
                clip_split=np.asarray(z["clip_split"], dtype=np.int8),
                clip_source=[str(s) for s in z["clip_source"]] if "clip_source" in z else [""] * C,
                clip_error=f32("clip_error") if "clip_error" in z else np.full(C, np.nan, np.float32),
                qpos=f32("qpos"), body_pos=f32("body_pos"),
                body_quat=rot.quat_normalize(quat).astype(np.float32),
                body_lin_vel=f32("body_lin_vel"), body_ang_vel=f32("body_ang_vel"), dof_vel=f32("dof_vel"))
        F = data.qpos.shape[0]
        if int(data.clip_len.sum()) != F or (C and int(data.clip_start[-1] + data.clip_len[-1]) != F):
            raise ValueError(f"{path}: clip_start/clip_len do not cover the {F} frames")
        if quat.ndim == 3 and quat.shape[0] == F:  # a zero quaternion normalises to garbage: say where
            with np.errstate(invalid="ignore"):
                degenerate = ~(np.linalg.norm(quat, axis=-1) > 0.5).all(axis=1)
            if degenerate.any():
                data._raise_at_frame(path, "body_quat", int(np.flatnonzero(degenerate)[0]),
                                     "holds a quaternion of norm below 0.5 (or NaN)")
        return data


def build_motion_data(model, clips: list[dict], device: str = "cpu") -> MotionData:
    """Clips -> MotionData with body poses from the simulator's FK and finite-difference velocities.

    Each clip dict: ``name``, ``qpos`` (T, nq), ``fps``, optional ``split``, ``source``, ``error``.
    """
    import torch

    import warp_sim

    parts = {k: [] for k in ("qpos", "body_pos", "body_quat", "body_lin_vel", "body_ang_vel", "dof_vel")}
    names, fps, lens, splits, sources, errors = [], [], [], [], [], []
    for c in clips:
        qpos = np.asarray(c["qpos"], dtype=np.float64)
        if qpos.ndim != 2 or qpos.shape[1] != model.nq:
            raise ValueError(f"clip {c['name']}: qpos must be (T, {model.nq}), got {qpos.shape}")
        bp, bq = warp_sim.forward_kinematics(model, torch.as_tensor(qpos, dtype=torch.float32), device=device)
        bp = bp.cpu().numpy().astype(np.float64)
        bq = rot.quat_make_continuous(bq.cpu().numpy().astype(np.float64))
        lin, ang, dv = clip_velocities(qpos, bp, bq, float(c["fps"]))
        for k, v in (("qpos", qpos), ("body_pos", bp), ("body_quat", bq), ("body_lin_vel", lin),
                     ("body_ang_vel", ang), ("dof_vel", dv)):
            parts[k].append(v.astype(np.float32))
        names.append(c["name"])
        fps.append(float(c["fps"]))
        lens.append(qpos.shape[0])
        splits.append(int(c.get("split", SPLIT_TRAIN)))
        sources.append(str(c.get("source", "")))
        errors.append(float(c.get("error", np.nan)))
    lens_a = np.asarray(lens, dtype=np.int32)
    nb = model.nbody
    cat = lambda k, shape: np.concatenate(parts[k]) if parts[k] else np.zeros((0,) + shape, np.float32)  # noqa: E731
    return MotionData(
        clip_names=names, clip_fps=np.asarray(fps, dtype=np.float32),
        clip_start=(np.concatenate([[0], np.cumsum(lens_a)[:-1]]) if lens else np.zeros(0)).astype(np.int32),
        clip_len=lens_a, clip_split=np.asarray(splits, dtype=np.int8), clip_source=sources,
        clip_error=np.asarray(errors, dtype=np.float32),
        qpos=cat("qpos", (model.nq,)), body_pos=cat("body_pos", (nb, 3)), body_quat=cat("body_quat", (nb, 4)),
        body_lin_vel=cat("body_lin_vel", (nb, 3)), body_ang_vel=cat("body_ang_vel", (nb, 3)),
        dof_vel=cat("dof_vel", (model.nq - 7,)))


@dataclasses.dataclass
class MotionState:
    """Torch views of the library's preallocated query outputs (overwritten by the next query)."""

    root_pos: "object"  # (N, 3)
    root_quat: "object"  # (N, 4) xyzw
    root_lin_vel: "object"  # (N, 3) world
    root_ang_vel: "object"  # (N, 3) world
    dof_pos: "object"  # (N, 69)
    dof_vel: "object"  # (N, 69)
    body_pos: "object"  # (N, 24, 3)
    body_quat: "object"  # (N, 24, 4)
    body_lin_vel: "object"  # (N, 24, 3)
    body_ang_vel: "object"  # (N, 24, 3) world


class MotionLibrary:
    """Device-resident clips with sampling and one-launch interpolated reference states.

    >>> lib = MotionLibrary.load("motions.npz", device="cuda:0", split="train")
    >>> ids = lib.sample_clips(4096)                 # torch.long on the device
    >>> t = lib.sample_times(ids)                     # uniform over each clip
    >>> s = lib.get_state(ids, t)                     # MotionState of torch views
    """

    def __init__(self, data: MotionData, device: str = "cpu"):
        import torch
        import warp as wp

        self.source = "motion data"  # the cache file's path when load() made it, for messages
        if data.num_clips == 0:
            raise ValueError("motion library has no clips")
        data._check("motion data")  # the same shape checks as a cache file gets: kernels index by them
        self.data = data
        self.device = str(wp.get_device(device))
        self._wp_device = wp.get_device(device)
        dev = self._wp_device
        nb = data.body_pos.shape[1]
        nd = data.dof_vel.shape[1]
        self.num_bodies, self.num_dofs = nb, nd
        self.clip_names = list(data.clip_names)
        f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
        self._clip_start = wp.array(data.clip_start.astype(np.int32), dtype=wp.int32, device=dev)
        self._clip_len = wp.array(data.clip_len.astype(np.int32), dtype=wp.int32, device=dev)
        self._clip_fps = wp.array(f32(data.clip_fps), dtype=wp.float32, device=dev)
        self._dof_pos = wp.array(f32(data.qpos[:, 7:]), dtype=wp.float32, device=dev)
        self._dof_vel = wp.array(f32(data.dof_vel), dtype=wp.float32, device=dev)
        self._body_pos = wp.array(f32(data.body_pos), dtype=wp.vec3, device=dev)
        self._body_quat = wp.array(f32(data.body_quat), dtype=wp.quat, device=dev)
        self._body_lin_vel = wp.array(f32(data.body_lin_vel), dtype=wp.vec3, device=dev)
        self._body_ang_vel = wp.array(f32(data.body_ang_vel), dtype=wp.vec3, device=dev)
        tdev = wp.device_to_torch(dev)
        self.clip_lengths = torch.as_tensor(data.clip_len.astype(np.int64), device=tdev)
        self.clip_fps = torch.as_tensor(f32(data.clip_fps), device=tdev)
        # duration of the interpolable span, (len - 1) / fps
        self.clip_durations = (self.clip_lengths.float() - 1.0).clamp(min=0.0) / self.clip_fps
        self.weights = torch.ones(data.num_clips, dtype=torch.float32, device=tdev)
        self._n = -1
        self._buffers: dict = {}  # query size -> its preallocated outputs
        self._torch_device = tdev

    # --- construction ------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | os.PathLike, device: str = "cpu", split: str | None = None) -> "MotionLibrary":
        """Load a cache; ``split`` = "train" / "test" / "valid" keeps only that split."""
        data = MotionData.load(path)
        if split is not None:
            data = data.subset(data.clip_split == split_code(split))
            if data.num_clips == 0:
                raise ValueError(f"{path}: the motion cache has no clips in split {split!r}")
        lib = cls(data, device=device)
        lib.source = str(path)
        return lib

    @property
    def num_clips(self) -> int:
        return self.data.num_clips

    def clip_steps(self, control_dt: float):
        """Control steps that cover each clip (clip_control_steps), an int64 tensor on the device."""
        import torch

        steps = clip_control_steps(self.data.clip_len, self.data.clip_fps, control_dt)
        return torch.as_tensor(steps, device=self._torch_device)

    @property
    def total_duration(self) -> float:
        return float((self.data.clip_len / self.data.clip_fps).sum())

    # --- sampling ----------------------------------------------------------------------------
    def sample_clips(self, n: int, generator=None):
        """n clip indices drawn with replacement proportional to ``self.weights`` (on device)."""
        import torch

        return torch.multinomial(self.weights, n, replacement=True, generator=generator)

    def sample_times(self, clip_ids, generator=None, truncate: float = 0.0,
                     quantum: float | None = 1.0 / 30.0):
        """Uniform start times in [0, duration - truncate] of each clip (s), floored to a
        multiple of ``quantum`` seconds (default 1/30 s, the usual control step; None = no
        flooring, e.g. for clips or controls at other rates)."""
        import torch

        u = torch.rand(clip_ids.shape[0], generator=generator, device=self._torch_device)
        span = (self.clip_durations[clip_ids] - truncate).clamp(min=0.0)
        if quantum is None:
            return u * span
        if not quantum > 0.0:
            raise ValueError(f"sample_times: quantum must be > 0 s or None, got {quantum}")
        return torch.floor(u * span / quantum) * quantum

    # --- interpolated states -----------------------------------------------------------------
    def _alloc(self, n: int) -> None:
        import warp as wp

        dev = self._wp_device
        nb, nd = self.num_bodies, self.num_dofs
        self._out = dict(
            root_pos=wp.zeros(n, dtype=wp.vec3, device=dev), root_quat=wp.zeros(n, dtype=wp.quat, device=dev),
            root_lin_vel=wp.zeros(n, dtype=wp.vec3, device=dev), root_ang_vel=wp.zeros(n, dtype=wp.vec3, device=dev),
            dof_pos=wp.zeros((n, nd), dtype=wp.float32, device=dev), dof_vel=wp.zeros((n, nd), dtype=wp.float32, device=dev),
            body_pos=wp.zeros((n, nb), dtype=wp.vec3, device=dev), body_quat=wp.zeros((n, nb), dtype=wp.quat, device=dev),
            body_lin_vel=wp.zeros((n, nb), dtype=wp.vec3, device=dev),
            body_ang_vel=wp.zeros((n, nb), dtype=wp.vec3, device=dev))
        self._q_clip = wp.zeros(n, dtype=wp.int32, device=dev)
        self._q_time = wp.zeros(n, dtype=wp.float32, device=dev)
        self.state = MotionState(**{k: wp.to_torch(v) for k, v in self._out.items()})
        self._q_clip_t = wp.to_torch(self._q_clip)
        self._q_time_t = wp.to_torch(self._q_time)
        self._n = n
        self._buffers[n] = (self._out, self._q_clip, self._q_time, self.state, self._q_clip_t, self._q_time_t)

    def get_state(self, clip_ids, times) -> MotionState:
        """Reference state at (clip_ids[i], times[i]) for all i in one kernel launch.

        clip_ids: int tensor (N,), times: float tensor (N,) seconds (clamped to the clip).
        Returns torch views of buffers preallocated once per query size N (a dict keyed by N):
        they stay valid until the next call with the same N, so an env may hold the views of
        an all-worlds query while it queries a subset for resets.
        """
        import warp as wp

        from kernels.motion import motion_state_kernel

        n = int(clip_ids.shape[0])
        if n != self._n:
            if n in self._buffers:
                (self._out, self._q_clip, self._q_time, self.state, self._q_clip_t,
                 self._q_time_t) = self._buffers[n]
                self._n = n
            else:
                self._alloc(n)
        self._q_clip_t.copy_(clip_ids)
        self._q_time_t.copy_(times)
        o = self._out
        wp.launch(motion_state_kernel, dim=(n, max(self.num_dofs, self.num_bodies)),
                  inputs=[self._clip_start, self._clip_len, self._clip_fps, self._dof_pos, self._dof_vel,
                          self._body_pos, self._body_quat, self._body_lin_vel, self._body_ang_vel,
                          self._q_clip, self._q_time],
                  outputs=[o["root_pos"], o["root_quat"], o["root_lin_vel"], o["root_ang_vel"],
                           o["dof_pos"], o["dof_vel"], o["body_pos"], o["body_quat"], o["body_lin_vel"],
                           o["body_ang_vel"]],
                  device=self._wp_device)
        return self.state
