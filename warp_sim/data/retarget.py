"""Retargeting BVH motion onto the SMPL humanoid (rotation-based, world bone directions).

Method
------
1. The source clip is converted to the project frame (Z up, facing +X), resampled to the
   target rate (slerp / lerp) and run through its own forward kinematics: world joint
   positions ``P_j(t)`` and orientations ``S_j(t)``.
2. Calibration. Each rig has a *calibration pose* of the source skeleton in which the
   humanoid is assumed to hold every mapped bone along the source bone's direction with no
   extra twist: for a mapped body b (source joint j) with rest bone direction ``d_b`` (to the
   next mapped body along its primary chain) the humanoid's world rotation at calibration is
   ``C_b = H * swing(d_b -> H^T e_j)``, where ``e_j`` is the source bone direction and ``H``
   the calibration pose's heading. Bodies without a bone direction (toes, head, wrists)
   take their parent's. The per-joint offset ``K_j = S_j(cal)^-1 C_b`` is constant.
   The Bandai Namco zero pose is degenerate (all bones on one line), so its calibration pose is
   a standing frame of the dataset (arms down); for CMU it is the zero pose.
3. Per frame the humanoid body's world rotation is ``W_b(t) = S_j(t) K_j``. Humanoid bodies
   the source lacks get an equal share of the rotation between their mapped ancestor and
   mapped descendant (Bandai's Spine+Chest -> Torso, Spine, Chest), or follow their parent
   (hands: local rotation = rest). Local rotations -> hinge angles by the continuous intrinsic
   XYZ decomposition.
4. Root: pelvis position = source hips position * (humanoid leg length / source leg length).
   Heading canonicalization: the clip starts at xy = 0 facing +X. Height: the lowest point of
   the humanoid's foot/body geoms over the first ``height_frames`` frames is put at z = 0.

Retargeting error: the source pose rebuilt with the humanoid's bone lengths (each mapped
primary bone keeps the source's world direction and gets the humanoid's length; branch
offsets such as pelvis -> hip follow the mapped parent's orientation) vs. the humanoid FK joint
positions, mean and max over frames and mapped bodies (metres). It checks the whole chain
(calibration, distribution over missing joints, hinge decomposition, FK) but not the
proportion differences themselves, which cannot be reproduced by any pose. For context,
``scaled_mpjpe`` compares pelvis-relative joint positions with the source scaled uniformly by
the leg ratio, which includes all proportion differences (hip width, shoulder height, ...).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np

from ..humanoid import BODY_NAMES as HUMANOID_BODY_NAMES
from . import rotations as rot
from .bvh import CM_SCALE, CMU_SCALE, BVHMotion

# Child that defines a body's bone direction where there are several.
PRIMARY_CHILD = {"Pelvis": "Torso", "Chest": "Neck"}


@dataclasses.dataclass
class RigMap:
    """How one source skeleton maps onto the humanoid.

    ``joints``: humanoid body name -> source joint name (Pelvis is required).
    ``calibration``: "zero" (all local rotations zero) or source joint name -> local rotation
    (Euler degrees in ``calibration_order``, BVH convention) of the calibration pose.
    """

    name: str
    joints: dict[str, str]
    scale: float = 1.0  # file length unit -> metres
    up: str = "y"
    calibration: str | dict[str, list[float]] = "zero"
    calibration_order: str = "zxy"
    skip_frames: int = 0  # leading frames to drop (an added T-pose frame)
    # Humanoid bodies held level (heading only) at calibration instead of along the source
    # bone: the feet, so that a flat-footed calibration pose gives flat humanoid feet (the
    # humanoid's ankle->toe line is steeper than most rigs'). Only the yaw of the source bone
    # (toe-out) is kept for them.
    level_bodies: tuple[str, ...] = ("L_Ankle", "R_Ankle")
    source: str = ""  # the joint-map file it was read from ("" for a built-in map); errors name it

    def check_joints(self, motion: BVHMotion) -> None:
        """Every source joint the map names (in 'joints' and 'calibration') is in the clip, else a
        ValueError naming the clip, the map (its file) and the fields whose joints are absent."""
        names = set(motion.joint_names)
        fields = [f"joints.{body}" for body, joint in self.joints.items() if joint not in names]
        if self.calibration != "zero":
            fields += [f"calibration.{joint}" for joint in self.calibration if joint not in names]
        if fields:
            where = self.source or f"built-in rig {self.name!r}"
            raise ValueError(f"{motion.source}: the clip has no joint for field(s) {', '.join(fields)} of "
                             f"{where} (clip joints: {', '.join(motion.joint_names)})")

    def calibration_local_quat(self, motion: BVHMotion) -> np.ndarray:
        q = rot.quat_identity((motion.num_joints,))
        if self.calibration == "zero":
            return q
        for name, eul in self.calibration.items():
            j = motion.joint_index(name)
            q[j] = rot.euler_to_quat(np.deg2rad(np.asarray(eul, dtype=np.float64)), self.calibration_order)
        return q

    def matches(self, joint_names: list[str]) -> bool:
        names = set(joint_names)
        return all(src in names for src in self.joints.values())


# Standing frame (arms down, facing +Z) used as the Bandai Namco calibration pose: frame 0 of
# dataset-1_bow_normal_001.bvh, rotation channels in file order (Z, X, Y degrees).
_BANDAI_STANDING_ZXY = {
    "joint_Root": [0.0, 0.0, 0.0], "Hips": [90.21, -14.36, 0.24], "Spine": [-120.45, 86.07, 122.94],
    "Chest": [-2.76, 2.09, -0.86], "Neck": [-0.15, 4.51, -0.45], "Head": [3.97, 4.8, -0.1],
    "Shoulder_L": [-89.93, 6.86, -86.99], "UpperArm_L": [-66.4, -32.73, 9.43],
    "LowerArm_L": [0.0, 0.0, -18.77], "Hand_L": [11.45, 45.61, -0.84],
    "Shoulder_R": [89.84, 9.38, -85.54], "UpperArm_R": [-65.41, -16.37, 11.57],
    "LowerArm_R": [0.0, 0.0, -25.34], "Hand_R": [8.22, 35.39, 3.68],
    "UpperLeg_L": [179.44, -3.86, -1.38], "LowerLeg_L": [0.0, 0.0, 2.51],
    "Foot_L": [0.17, -12.01, -51.49], "Toes_L": [0.0, 0.0, -16.58],
    "UpperLeg_R": [-175.61, -14.86, -176.94], "LowerLeg_R": [0.0, 0.0, 4.67],
    "Foot_R": [-0.38, -36.91, -58.45], "Toes_R": [0.0, 0.0, -16.58],
}

BANDAI_NAMCO = RigMap(
    name="bandai_namco",
    joints={
        "Pelvis": "Hips", "L_Hip": "UpperLeg_L", "L_Knee": "LowerLeg_L", "L_Ankle": "Foot_L",
        "L_Toe": "Toes_L", "R_Hip": "UpperLeg_R", "R_Knee": "LowerLeg_R", "R_Ankle": "Foot_R",
        "R_Toe": "Toes_R", "Torso": "Spine", "Chest": "Chest", "Neck": "Neck", "Head": "Head",
        "L_Thorax": "Shoulder_L", "L_Shoulder": "UpperArm_L", "L_Elbow": "LowerArm_L",
        "L_Wrist": "Hand_L", "R_Thorax": "Shoulder_R", "R_Shoulder": "UpperArm_R",
        "R_Elbow": "LowerArm_R", "R_Wrist": "Hand_R",
    },
    scale=CM_SCALE, up="y", calibration=_BANDAI_STANDING_ZXY, calibration_order="zxy",
)

CMU_MOTIONBUILDER = RigMap(
    name="cmu_motionbuilder",
    joints={
        "Pelvis": "Hips", "L_Hip": "LeftUpLeg", "L_Knee": "LeftLeg", "L_Ankle": "LeftFoot",
        "L_Toe": "LeftToeBase", "R_Hip": "RightUpLeg", "R_Knee": "RightLeg", "R_Ankle": "RightFoot",
        "R_Toe": "RightToeBase", "Torso": "LowerBack", "Spine": "Spine", "Chest": "Spine1",
        "Neck": "Neck1", "Head": "Head", "L_Thorax": "LeftShoulder", "L_Shoulder": "LeftArm",
        "L_Elbow": "LeftForeArm", "L_Wrist": "LeftHand", "L_Hand": "LeftFingerBase",
        "R_Thorax": "RightShoulder", "R_Shoulder": "RightArm", "R_Elbow": "RightForeArm",
        "R_Wrist": "RightHand", "R_Hand": "RightFingerBase",
    },
    scale=CMU_SCALE, up="y", calibration="zero", skip_frames=1,  # frame 0 = added T-pose
)

CMU_3DSMAX = RigMap(
    name="cmu_3dsmax",
    joints={
        "Pelvis": "Hips", "L_Hip": "LeftHip", "L_Knee": "LeftKnee", "L_Ankle": "LeftAnkle",
        "L_Toe": "LeftToe", "R_Hip": "RightHip", "R_Knee": "RightKnee", "R_Ankle": "RightAnkle",
        "R_Toe": "RightToe", "Torso": "lowerback", "Spine": "Chest", "Chest": "Chest2",
        "Neck": "Neck", "Head": "Head", "L_Thorax": "LeftCollar", "L_Shoulder": "LeftShoulder",
        "L_Elbow": "LeftElbow", "L_Wrist": "LeftWrist", "L_Hand": "lhand",
        "R_Thorax": "RightCollar", "R_Shoulder": "RightShoulder", "R_Elbow": "RightElbow",
        "R_Wrist": "RightWrist", "R_Hand": "rhand",
    },
    scale=CMU_SCALE, up="y", calibration="zero",
)

BUILTIN_RIGS = {r.name: r for r in (BANDAI_NAMCO, CMU_MOTIONBUILDER, CMU_3DSMAX)}


def detect_rig(motion: BVHMotion) -> RigMap:
    """The built-in rig whose joint names all occur in the clip."""
    for rig in BUILTIN_RIGS.values():
        if rig.matches(motion.joint_names):
            return rig
    # the nearest map names what the clip lacks (a renamed or missing joint)
    names = set(motion.joint_names)
    nearest = min(BUILTIN_RIGS.values(), key=lambda r: sum(j not in names for j in r.joints.values()))
    lacks = [j for j in nearest.joints.values() if j not in names]
    raise ValueError(f"{motion.source}: no built-in joint map matches joints "
                     f"{', '.join(motion.joint_names[:8])}...; the nearest, {nearest.name!r}, needs "
                     f"{', '.join(repr(j) for j in lacks[:6])}{'...' if len(lacks) > 6 else ''}, not in the clip; "
                     "pass a JSON/YAML map (--rig)")


def load_rig_map(path: str | os.PathLike) -> RigMap:
    """Read a joint map from JSON (or YAML when PyYAML is installed).

    Keys: ``name``, ``joints`` {humanoid body: source joint}, ``scale`` (to metres), ``up``
    ("y"/"z"), ``calibration`` ("zero" or {source joint: [3 Euler degrees]}),
    ``calibration_order`` (e.g. "zxy"), ``skip_frames``, ``level_bodies`` (humanoid bodies
    held level at calibration, default the ankles).
    """
    path = str(path)
    with open(path, "r", encoding="utf-8") as fh:
        text = fh.read()
    if path.lower().endswith((".yaml", ".yml")):
        try:
            import yaml  # optional dependency, only for YAML maps
        except ImportError:
            raise ValueError(f"{path}: YAML joint maps need PyYAML; use JSON instead") from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ValueError(f"{path}: bad YAML: {e}") from None
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}:{e.lineno}: bad JSON: {e.msg}") from None
    if not isinstance(data, dict) or not isinstance(data.get("joints"), dict):
        raise ValueError(f"{path}: field 'joints' must map humanoid body names to source joints")
    unknown = [k for k in data["joints"] if k not in HUMANOID_BODY_NAMES]
    if unknown:
        raise ValueError(f"{path}: field 'joints': unknown humanoid bodies {unknown}; "
                         f"known: {', '.join(HUMANOID_BODY_NAMES)}")
    if "Pelvis" not in data["joints"]:
        raise ValueError(f"{path}: field 'joints' must map 'Pelvis'")
    allowed = {f.name for f in dataclasses.fields(RigMap)} - {"source"}
    extra = set(data) - allowed
    if extra:
        raise ValueError(f"{path}: unknown fields {sorted(extra)}")
    data.setdefault("name", os.path.splitext(os.path.basename(path))[0])
    _check_rig_fields(path, data)
    if "level_bodies" in data:
        data["level_bodies"] = tuple(data["level_bodies"])
    return RigMap(**data, source=path)


def _check_rig_fields(path: str, data: dict) -> None:
    """Each field of a joint-map file of the type and range RigMap needs, else a ValueError
    naming the file and the field (a wrong one would fail deep in the retargeting, or scale and
    turn every clip silently)."""
    for body, joint in data["joints"].items():
        if not isinstance(joint, str) or not joint:
            raise ValueError(f"{path}: field 'joints.{body}' must be a source joint name, got {joint!r}")
    scale = data.get("scale", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale) or scale <= 0:
        raise ValueError(f"{path}: field 'scale' must be a finite number > 0 (file length unit to metres), "
                         f"got {scale!r}")
    if data.get("up", "y") not in ("y", "z"):
        raise ValueError(f"{path}: field 'up' must be 'y' or 'z', got {data['up']!r}")
    skip = data.get("skip_frames", 0)
    if isinstance(skip, bool) or not isinstance(skip, int) or skip < 0:
        raise ValueError(f"{path}: field 'skip_frames' must be an integer >= 0, got {skip!r}")
    order = data.get("calibration_order", "zxy")
    if not isinstance(order, str) or len(order) != 3 or set(order) != set("xyz"):
        raise ValueError(f"{path}: field 'calibration_order' must name the axes x, y, z once each "
                         f"(e.g. 'zxy'), got {order!r}")
    calibration = data.get("calibration", "zero")
    if isinstance(calibration, dict):
        for joint, euler in calibration.items():
            ok = (isinstance(euler, (list, tuple)) and len(euler) == 3 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in euler))
            if not ok:
                raise ValueError(f"{path}: field 'calibration.{joint}' must be 3 finite Euler angles in degrees "
                                 f"(order {order}), got {euler!r}")
    elif calibration != "zero":
        raise ValueError(f"{path}: field 'calibration' must be \"zero\" or a map of source joint to 3 Euler "
                         f"degrees, got {calibration!r}")
    level = data.get("level_bodies", ("L_Ankle", "R_Ankle"))
    if not isinstance(level, (list, tuple)) or any(b not in HUMANOID_BODY_NAMES for b in level):
        raise ValueError(f"{path}: field 'level_bodies' must list humanoid bodies, got {level!r}")


# --------------------------------------------------------------------------------------------
# Hinge angles <-> rotations
# --------------------------------------------------------------------------------------------

# damped decomposition near the hinge chain's lock (rotations.quat_to_euler_xyz_sequence): on the
# shared data's runs and dashes it keeps the knees within +-2.7 rad (up to 9.6 rad exact) and
# their rates under 32 rad/s (up to 47), for at most 3.3 cm of direction error at those frames
LOCK_DAMPING = 0.2
LOCK_BAND = 0.6  # |cos| of the middle hinge below which the damping acts (0.3 left catch-up jumps at its edge)


def qpos_from_rotations(root_pos: np.ndarray, root_quat: np.ndarray,
                        local_quat: np.ndarray) -> np.ndarray:
    """(T,3), (T,4), (T,23,4) local rotations of bodies 1..23 -> qpos (T, 7 + 69).

    Hinge angles are the intrinsic XYZ decomposition, continuous over time, damped near the
    lock of the middle hinge (LOCK_DAMPING, LOCK_BAND).
    """
    T = root_pos.shape[0]
    hinge = rot.quat_to_euler_xyz_sequence(local_quat, lock_damping=LOCK_DAMPING, lock_band=LOCK_BAND)  # (T, 23, 3)
    qpos = np.empty((T, 7 + 3 * local_quat.shape[1]))
    qpos[:, 0:3] = root_pos
    qpos[:, 3:7] = rot.quat_make_continuous(rot.quat_normalize(root_quat))
    qpos[:, 7:] = hinge.reshape(T, -1)
    return qpos


def rotations_from_qpos(qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """qpos (T, 76) -> root_pos (T,3), root_quat (T,4), local_quat (T,23,4)."""
    qpos = np.asarray(qpos, dtype=np.float64)
    T = qpos.shape[0]
    hinge = qpos[:, 7:].reshape(T, -1, 3)
    return qpos[:, :3], qpos[:, 3:7], rot.euler_to_quat(hinge, "xyz")


def world_to_qpos(model, root_pos: np.ndarray, body_quat_world: np.ndarray) -> np.ndarray:
    """Humanoid body world rotations (T, nbody, 4) + root position -> qpos (T, nq)."""
    parents = np.asarray(model.body_parent)
    inv_parent = rot.quat_conj(body_quat_world[:, parents[1:]])
    local = rot.quat_mul(inv_parent, body_quat_world[:, 1:])
    rest = np.asarray(model.body_offset_quat[1:], dtype=np.float64)  # body frame in parent at qpos0
    local = rot.quat_mul(rot.quat_conj(rest)[None], local)
    return qpos_from_rotations(root_pos, body_quat_world[:, 0], local)


# --------------------------------------------------------------------------------------------
# Model helpers
# --------------------------------------------------------------------------------------------

def _check_model(model) -> None:
    if list(model.body_name) != HUMANOID_BODY_NAMES:
        raise ValueError(f"{model.source}: retargeting needs the SMPL humanoid body order")
    if model.nq != 7 + 69:
        raise ValueError(f"{model.source}: expected nq = 76, got {model.nq}")


def rest_body_pos(model) -> np.ndarray:
    """Body origins (nbody, 3) of the rest pose with the root at the origin, unrotated."""
    parents = np.asarray(model.body_parent)
    pos = np.zeros((model.nbody, 3))
    quat = rot.quat_identity((model.nbody,))
    for b in range(1, model.nbody):
        p = parents[b]
        pos[b] = pos[p] + rot.quat_rotate(quat[p], model.body_offset_pos[b])
        quat[b] = rot.quat_mul(quat[p], model.body_offset_quat[b])
    return pos


def fk_numpy_via_model(model, qpos: np.ndarray, device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Body world positions/quaternions of qpos (T, nq) with the simulator's FK kernel."""
    import torch

    import warp_sim

    pos, quat = warp_sim.forward_kinematics(model, torch.as_tensor(qpos, dtype=torch.float32), device=device)
    return pos.cpu().numpy().astype(np.float64), quat.cpu().numpy().astype(np.float64)


def canonicalize_qpos(qpos: np.ndarray) -> tuple[np.ndarray, float]:
    """Rotate/translate a clip about z so frame 0 faces +X (root heading 0) at xy = 0.

    Returns the new qpos and the removed heading (rad)."""
    qpos = np.array(qpos, dtype=np.float64, copy=True)
    yaw0 = float(rot.heading_angle(qpos[0, 3:7]))
    q_yaw = np.broadcast_to(rot.quat_from_axis("z", -yaw0), (qpos.shape[0], 4))
    qpos[:, 3:7] = rot.quat_mul(q_yaw, qpos[:, 3:7])
    qpos[:, 0:3] = rot.quat_rotate(q_yaw, qpos[:, 0:3])
    qpos[:, :2] -= qpos[0, :2].copy()
    return qpos, yaw0


def ground_qpos(model, qpos: np.ndarray, height_frames: int = 30, device: str = "cpu"):
    """Shift the clip in z so the lowest geom point over the first frames is at z = 0.

    Returns (qpos, body_pos, body_quat) with FK of the shifted clip (numpy float64)."""
    from .clean import lowest_point_z

    qpos = np.array(qpos, dtype=np.float64, copy=True)
    body_pos, body_quat = fk_numpy_via_model(model, qpos, device=device)
    low = lowest_point_z(model, body_pos, body_quat)
    dz = float(low[:max(1, min(height_frames, qpos.shape[0]))].min())
    qpos[:, 2] -= dz
    body_pos[..., 2] -= dz
    return qpos, body_pos, body_quat


def ground_planted_feet(model, qpos: np.ndarray, body_pos: np.ndarray, body_quat: np.ndarray, fps: float,
                        max_sink: float = 0.04):
    """Shift a grounded clip in z so that its planted feet (``clean.planted_foot_height``: flat
    and still) stand at z = 0: up where they stand below it; down where they float, but no
    frame's lowest point below -``max_sink`` m (a clip already deeper stays).

    ``ground_qpos`` puts the lowest point of the first frames at 0; where a toe-off there reaches
    below the flat stance, the stance floats (up to 8 cm on our data, docs/training.md). Returns
    (qpos, body_pos, body_quat, dz), the clip moved down by dz (0: too few planted frames)."""
    from .clean import lowest_point_z, planted_foot_height

    if not 0.0 <= max_sink < float("inf"):
        raise ValueError(f"ground_planted_feet: max_sink must be a finite number >= 0, got {max_sink}")
    height, _ = planted_foot_height(model, body_pos, body_quat, fps)
    if height is None:
        return qpos, body_pos, body_quat, 0.0
    dz = height
    if height > 0.0:
        dz = max(0.0, min(height, float(lowest_point_z(model, body_pos, body_quat).min()) + max_sink))
    qpos = np.array(qpos, dtype=np.float64, copy=True)
    body_pos = np.array(body_pos, dtype=np.float64, copy=True)
    qpos[:, 2] -= dz
    body_pos[..., 2] -= dz
    return qpos, body_pos, body_quat, float(dz)


TOES = ("L_Toe", "R_Toe")
FLAT_TOE_SLOPE = 0.035  # sin(2 deg): the toe's forward axis counts as level up to this slope


def level_toes(model, qpos: np.ndarray, body_pos: np.ndarray, body_quat: np.ndarray, ground: float = 0.0,
               tolerance: float = 0.002, max_pitch_deg: int = 90, device: str = "cpu"):
    """Pitch up, about its own lateral axis, every toe whose geometry reaches below ``ground`` (m):
    by the least whole degree that lifts its lowest point to within ``tolerance`` of it, or where
    none does, to the pitch that lifts it highest; never past level (FLAT_TOE_SLOPE) nor by more
    than ``max_pitch_deg``.

    A toe below the ground is a toe on it, and one there lies flat. The rigs' toe joints bend less
    than the humanoid's ankle -> toe geometry needs at a toe-off, so its tip reaches 3-5 cm below
    the flat stance (docs/training.md); the grounding then floats the stance by as much. The toes
    are leaves, so only their hinge angles change. Returns (qpos, body_pos, body_quat, frames):
    FK of the new qpos and the number of toe-frames changed."""
    from .clean import geom_lowest_z

    names = list(model.body_name)
    parents = np.asarray(model.body_parent)
    toes = [names.index(t) for t in TOES]
    if any(np.any(parents == t) for t in toes):
        raise ValueError(f"{model.source}: level_toes needs the toes to be leaf bodies")
    gb = np.asarray(model.geom_body)
    body_of_column = gb[gb >= 0]
    angles = np.deg2rad(np.arange(max_pitch_deg + 1, dtype=np.float64))
    K = angles.size
    # local pitch about y by -angle raises the tip (the body's +x points forward from the joint)
    tip_up = rot.quat_from_axis("y", -angles)  # (K, 4)
    world = np.array(body_quat, dtype=np.float64, copy=True)
    frames = {}  # toe -> the frames it changes at
    low_now = geom_lowest_z(model, body_pos, body_quat)
    for t in toes:
        cols = body_of_column == t
        low0 = low_now[:, cols].min(axis=1)
        sunk = np.flatnonzero(low0 < ground - tolerance)
        if sunk.size == 0:
            continue
        n = sunk.size
        trial_pos = np.repeat(body_pos[sunk], K, axis=0)  # (n K, nbody, 3)
        trial_quat = np.repeat(body_quat[sunk], K, axis=0)
        trial_quat[:, t] = rot.quat_mul(trial_quat[:, t], np.tile(tip_up, (n, 1)))
        low = geom_lowest_z(model, trial_pos, trial_quat)[:, cols].min(axis=1).reshape(n, K)
        # no further than flat: a tip raised above the joint would put the heel of the toe box down
        forward_z = rot.quat_rotate(trial_quat[:, t], np.broadcast_to([1.0, 0.0, 0.0], (n * K, 3)))[:, 2]
        allowed = (forward_z.reshape(n, K) <= FLAT_TOE_SLOPE) | (np.arange(K) == 0)
        low = np.where(allowed, low, -np.inf)
        ok = low >= ground - tolerance
        k = np.where(ok.any(axis=1), ok.argmax(axis=1), low.argmax(axis=1))
        sunk, k = sunk[k > 0], k[k > 0]  # k = 0: a toe already level (its joint is low) stays
        if sunk.size == 0:
            continue
        world[sunk, t] = rot.quat_mul(body_quat[sunk, t], tip_up[k])
        frames[t] = sunk
    if not frames:
        return qpos, body_pos, body_quat, 0
    hinge = world_to_qpos(model, qpos[:, :3], world)
    qpos = np.array(qpos, dtype=np.float64, copy=True)
    for t, f in frames.items():  # only there: elsewhere the angles stay bit for bit
        c = 7 + 3 * (t - 1)
        qpos[f, c:c + 3] = hinge[f, c:c + 3]
    body_pos, body_quat = fk_numpy_via_model(model, qpos, device=device)
    return qpos, body_pos, body_quat, int(sum(f.size for f in frames.values()))


def _children(parents) -> dict[int, list[int]]:
    ch: dict[int, list[int]] = {b: [] for b in range(len(parents))}
    for b, p in enumerate(parents):
        if p >= 0:
            ch[int(p)].append(b)
    return ch


# --------------------------------------------------------------------------------------------
# Retargeting
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class RetargetResult:
    name: str
    qpos: np.ndarray  # (T, 76) float32
    fps: float
    error_mean: float  # m, see module docstring
    error_max: float  # m
    leg_scale: float  # humanoid leg length / source leg length
    rig: str
    error_per_body: dict[str, float] = dataclasses.field(default_factory=dict)  # mean (m)
    scaled_mpjpe: float = float("nan")  # m, pelvis-relative vs uniformly scaled source (context)
    # per frame (T,): the mean and max of the error over the compared bodies, and the scaled
    # MPJPE, so that a clip cut short (the build's truncation) reports the frames it keeps
    error_frame_mean: np.ndarray | None = None
    error_frame_max: np.ndarray | None = None
    scaled_mpjpe_frame: np.ndarray | None = None

    def errors_until(self, frames: int) -> tuple[float, float, float]:
        """(error_mean, error_max, scaled_mpjpe) over the first ``frames`` frames."""
        if self.error_frame_mean is None or not 0 < frames <= len(self.error_frame_mean):
            raise ValueError(f"{self.name}: no per-frame retarget errors for {frames} frames")
        return (float(self.error_frame_mean[:frames].mean()), float(self.error_frame_max[:frames].max()),
                float(self.scaled_mpjpe_frame[:frames].mean()))


def _mapped_descendant(b, names, mapped, children, src_index, cal_pos):
    """Next mapped body along b's primary chain whose source joint is apart from b's."""
    j = src_index[b]
    cur = b
    while True:
        ch = children[cur]
        if not ch:
            return None
        prim = PRIMARY_CHILD.get(names[cur])
        cur = names.index(prim) if prim else ch[0]
        if cur in mapped and np.linalg.norm(cal_pos[src_index[cur]] - cal_pos[j]) > 1e-4:
            return cur


def retarget_bvh(motion: BVHMotion, model, rig: RigMap | None = None, fps: float = 30.0,
                 canonicalize: bool = True, height_frames: int = 30, device: str = "cpu",
                 name: str | None = None) -> RetargetResult:
    """Retarget one BVH clip onto the humanoid; returns 30 Hz (``fps``) qpos and the error.

    ``motion`` must be in metres (read it with :func:`read_rig_bvh`, or ``read_bvh`` with the
    rig's scale); its ``up`` attribute says which axis is up. ``rig`` defaults to the built-in
    map matching the joint names. ``canonicalize``: start at xy = 0 facing +X. The clip is
    always put on the ground (lowest geom point over the first ``height_frames`` at z = 0).
    FK runs through ``warp_sim.forward_kinematics`` on ``device``.
    """
    _check_model(model)
    rig = rig or detect_rig(motion)
    names = HUMANOID_BODY_NAMES
    nb = len(names)
    parents = np.asarray(model.body_parent)
    children = _children(parents)
    if not np.allclose(model.body_offset_quat, [0, 0, 0, 1], atol=1e-6):
        raise ValueError(f"{model.source}: retargeting assumes parent-aligned body frames (body_offset_quat = identity)")

    # --- source: skip added frames, project frame, target rate, world FK ---------------------
    m = motion
    if rig.skip_frames:
        if motion.num_frames <= rig.skip_frames:
            raise ValueError(f"{motion.source}: {motion.num_frames} frame(s), and rig {rig.name!r} skips the first "
                             f"{rig.skip_frames}: no frame left")
        m = m.slice(rig.skip_frames)
    if m.up != "z":
        m = m.to_z_up()
    m = m.resample(fps)
    rig.check_joints(m)
    src_pos, src_quat = m.world_fk()  # (T, J, 3), (T, J, 4)
    T = m.num_frames

    src_index = {}
    for body, joint in rig.joints.items():
        src_index[names.index(body)] = m.joint_index(joint)
    mapped = set(src_index)
    if 0 not in mapped:
        raise ValueError(f"rig {rig.name}: Pelvis must be mapped")

    # --- calibration pose of the source ------------------------------------------------------
    cal_local = rig.calibration_local_quat(m)
    cal_lpos = m.offsets.copy()
    roots = m.parents < 0
    cal_lpos[roots] = 0.0
    # the calibration angles and OFFSETs are in the file's axes (the rig's up), whatever axes the
    # motion was handed over in (a motion already turned by to_z_up says up = "z")
    cal_local[roots] = rot.quat_mul(
        np.broadcast_to([0.5, 0.5, 0.5, 0.5], cal_local[roots].shape) if rig.up == "y"
        else rot.quat_identity(cal_local[roots].shape[:-1]), cal_local[roots])
    cal_pos, cal_quat = _fk_single(m.parents, cal_lpos, cal_local)

    rest = rest_body_pos(model)
    li, ri = names.index("L_Hip"), names.index("R_Hip")
    if li in mapped and ri in mapped:
        # yaw that turns the humanoid's rest hip line onto the calibration pose's hip line
        lat = cal_pos[src_index[li]] - cal_pos[src_index[ri]]
        lat_rest = rest[li] - rest[ri]
        yaw = np.arctan2(lat[1], lat[0]) - np.arctan2(lat_rest[1], lat_rest[0])
    else:
        yaw = 0.0
    heading = rot.quat_from_axis("z", yaw)

    cal_world = rot.quat_identity((nb,))  # humanoid body world rotations at calibration
    direct = {}  # body -> mapped descendant used for its direction
    for b in range(nb):
        if b not in mapped:
            cal_world[b] = cal_world[parents[b]] if b > 0 else heading
            continue
        d = _mapped_descendant(b, names, mapped, children, src_index, cal_pos)
        if names[b] in rig.level_bodies:
            # level: keep only the yaw of the source bone (toe-out), not its pitch
            if d is None:
                cal_world[b] = heading
            else:
                d_h = (rest[d] - rest[b]) * [1.0, 1.0, 0.0]
                e_h = (cal_pos[src_index[d]] - cal_pos[src_index[b]]) * [1.0, 1.0, 0.0]
                cal_world[b] = rot.swing_between(d_h, e_h)
            continue
        if d is None:
            cal_world[b] = cal_world[parents[b]] if b > 0 else heading
            continue
        direct[b] = d
        d_rest = rest[d] - rest[b]
        e_src = cal_pos[src_index[d]] - cal_pos[src_index[b]]
        e_local = rot.quat_rotate(rot.quat_conj(heading), e_src)
        cal_world[b] = rot.quat_mul(heading, rot.swing_between(d_rest, e_local))

    # --- per-frame humanoid world rotations --------------------------------------------------
    world = np.empty((T, nb, 4))
    for b in sorted(mapped):
        j = src_index[b]
        k = rot.quat_mul(rot.quat_conj(cal_quat[j]), cal_world[b])
        world[:, b] = rot.quat_mul(src_quat[:, j], np.broadcast_to(k, (T, 4)))
    # Missing bodies: share the rotation between mapped ancestor and mapped descendant, or
    # follow the parent when nothing below is mapped.
    filled = set(mapped)
    for b in range(1, nb):
        if b not in mapped:
            continue
        chain = []
        a = parents[b]
        while a not in mapped:
            chain.append(a)
            a = parents[a]
        if not chain:
            continue
        chain.reverse()  # from just below a down to b's parent
        # Share the deviation from the calibration relation, D = rel * rel_cal^-1, so that the
        # missing bodies are at rest (the humanoid's own shape) in the calibration pose.
        rel_cal = rot.quat_mul(rot.quat_conj(cal_world[a]), cal_world[b])
        rel = rot.quat_mul(rot.quat_conj(world[:, a]), world[:, b])
        dev = rot.quat_mul(rel, np.broadcast_to(rot.quat_conj(rel_cal), rel.shape))
        step = rot.quat_pow(dev, 1.0 / (len(chain) + 1))
        cur = world[:, a]
        for u in chain:
            cur = rot.quat_mul(cur, step)
            world[:, u] = cur
            filled.add(u)
    for b in range(1, nb):
        if b not in filled:
            world[:, b] = world[:, parents[b]]
            filled.add(b)
    world = rot.quat_make_continuous(rot.quat_normalize(world))

    # --- root translation scaled by leg length -----------------------------------------------
    def leg_len(pos, idx):
        total, n = 0.0, 0
        for side in ("L", "R"):
            chain = [names.index(f"{side}_{s}") for s in ("Hip", "Knee", "Ankle")]
            if all(c in idx for c in chain):
                p = [pos[idx[c]] for c in chain]
                total += np.linalg.norm(p[1] - p[0]) + np.linalg.norm(p[2] - p[1])
                n += 1
        return total / n if n else None

    src_leg = leg_len(cal_pos, src_index)
    hum_leg = leg_len(rest, {b: b for b in range(nb)})
    scale = hum_leg / src_leg if src_leg else 1.0
    root_pos = src_pos[:, src_index[0]] * scale

    qpos = world_to_qpos(model, root_pos, world)
    yaw0 = 0.0
    if canonicalize:
        qpos, yaw0 = canonicalize_qpos(qpos)
    src_dir_rot = rot.quat_from_axis("z", -yaw0)
    qpos, body_pos, body_quat = ground_qpos(model, qpos, height_frames, device=device)

    # --- error vs the source rebuilt with humanoid bone lengths ------------------------------
    src_rot_pos = rot.quat_rotate(np.broadcast_to(src_dir_rot, src_pos.shape[:-1] + (4,)), src_pos)
    target = np.empty_like(body_pos)
    target[:, 0] = body_pos[:, 0]
    compared = []
    world_fk = body_quat
    for b in range(1, nb):
        if b not in mapped:
            continue
        a = parents[b]
        while a not in mapped:
            a = parents[a]
        seg = rest[b] - rest[a]
        if direct.get(a) == b:
            e = src_rot_pos[:, src_index[b]] - src_rot_pos[:, src_index[a]]
            e /= np.maximum(np.linalg.norm(e, axis=-1, keepdims=True), 1e-9)
            target[:, b] = target[:, a] + np.linalg.norm(seg) * e
            compared.append(b)
        else:
            # branch offset (pelvis -> hip, chest -> thorax): the mapped parent's orientation
            target[:, b] = target[:, a] + rot.quat_rotate(world_fk[:, a], np.broadcast_to(seg, (T, 3)))
            compared.append(b)
    err = np.linalg.norm(body_pos[:, compared] - target[:, compared], axis=-1)
    # For context: pelvis-relative joint positions against the source scaled uniformly by the
    # leg ratio; this includes every proportion difference of the two skeletons.
    src_idx = [src_index[b] for b in compared]
    rel_h = body_pos[:, compared] - body_pos[:, :1]
    rel_s = (src_rot_pos[:, src_idx] - src_rot_pos[:, src_index[0]][:, None]) * scale
    raw = np.linalg.norm(rel_h - rel_s, axis=-1)
    return RetargetResult(name=name or os.path.splitext(os.path.basename(motion.source))[0],
                          qpos=qpos.astype(np.float32), fps=float(fps),
                          error_mean=float(err.mean()), error_max=float(err.max()),
                          leg_scale=float(scale), rig=rig.name,
                          error_per_body={names[b]: float(err[:, i].mean()) for i, b in enumerate(compared)},
                          scaled_mpjpe=float(raw.mean()), error_frame_mean=err.mean(axis=1),
                          error_frame_max=err.max(axis=1), scaled_mpjpe_frame=raw.mean(axis=1))


def _fk_single(parents, local_pos, local_quat):
    from .bvh import forward_kinematics

    pos, quat = forward_kinematics(parents, local_pos[None], local_quat[None])
    return pos[0], quat[0]


def read_rig_bvh(path: str, rig: RigMap | None = None) -> tuple[BVHMotion, RigMap]:
    """Read a BVH with its rig's units and up axis (detected from the joint names if None)."""
    from .bvh import read_bvh

    probe = read_bvh(path, scale=1.0)
    rig = rig or detect_rig(probe)
    if rig.scale != 1.0:
        probe = dataclasses.replace(probe, offsets=probe.offsets * rig.scale,
                                    local_pos=probe.local_pos * rig.scale,
                                    end_sites=[(j, o * rig.scale) for j, o in probe.end_sites])
    probe.up = rig.up
    return probe, rig


__all__ = ["RigMap", "BANDAI_NAMCO", "CMU_MOTIONBUILDER", "CMU_3DSMAX", "BUILTIN_RIGS", "detect_rig",
           "load_rig_map", "retarget_bvh", "read_rig_bvh", "RetargetResult", "qpos_from_rotations",
           "rotations_from_qpos", "world_to_qpos", "canonicalize_qpos", "ground_qpos", "ground_planted_feet", "HUMANOID_BODY_NAMES", "CMU_SCALE"]
