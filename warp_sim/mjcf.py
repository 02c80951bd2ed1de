"""MJCF loader: parse a MuJoCo XML model into a :class:`warp_sim.model.Model`.

The loader reproduces MuJoCo's compiler (checked against MuJoCo 4.0.1) for the subset of MJCF
the simulator models: kinematic trees of free/ball/hinge/slide joints, sphere/capsule/box/plane
geoms, explicit or geom-derived inertia, motor/position actuators on hinge/slide joints, default
classes and contact excludes. Anything that would change the physics and is not modelled raises
:class:`MJCFError` naming ``file:line``, the element and the attribute; elements and attributes
that only affect rendering or solver details are ignored with one warning each.

Internally quaternions are MuJoCo's wxyz (so every formula mirrors the compiler); they are
converted to the project's xyzw only when the :class:`Model` arrays are built.

Public API: :func:`load_mjcf`, :func:`load_mjcf_string`, :class:`MJCFError`, :class:`MJCFWarning`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import warnings
import xml.parsers.expat
from typing import Any

import numpy as np

from warp_sim import model as _m
from warp_sim.inertia import geom_inertia, geom_volume

__all__ = ["MJCFError", "MJCFWarning", "load_mjcf", "load_mjcf_string"]

MJ_EPS = 1e-14  # mjEPS: "too small" threshold for norms, volumes, geom masses
MJ_MINVAL = 1e-15  # mjMINVAL: minimum mass/inertia of a moving body
_DEG = math.pi / 180.0


MAX_REAL = 1e10  # largest magnitude accepted for a real attribute (MuJoCo's mjMAXVAL)


class MJCFError(ValueError):
    """Bad or unsupported MJCF input. The message starts with ``FILE:LINE:``."""


class MJCFWarning(UserWarning):
    """Something in the MJCF file was ignored because it does not affect the modelled physics."""


# ------------------------------------------------------------------------------------------------
# XML tree with line numbers
# ------------------------------------------------------------------------------------------------


class _Elem:
    __slots__ = ("tag", "attrib", "line", "children", "parent")

    def __init__(self, tag: str, attrib: dict[str, str], line: int, parent: "_Elem | None"):
        self.tag = tag
        self.attrib = attrib
        self.line = line
        self.children: list[_Elem] = []
        self.parent = parent

    def label(self) -> str:
        name = self.attrib.get("name")
        return f"<{self.tag} name='{name}'>" if name else f"<{self.tag}>"


def _parse_xml(text: str | bytes, source: str) -> _Elem:
    parser = xml.parsers.expat.ParserCreate()
    stack: list[_Elem] = []
    roots: list[_Elem] = []

    def start(tag: str, attrs: dict[str, str]) -> None:
        parent = stack[-1] if stack else None
        elem = _Elem(tag, dict(attrs), parser.CurrentLineNumber, parent)
        if parent is None:
            roots.append(elem)
        else:
            parent.children.append(elem)
        stack.append(elem)

    def end(tag: str) -> None:
        stack.pop()

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    try:
        parser.Parse(text, True)
    except xml.parsers.expat.ExpatError as exc:
        msg = xml.parsers.expat.errors.messages.get(exc.code, str(exc))
        raise MJCFError(f"{source}:{exc.lineno}: XML syntax error: {msg}") from None
    if not roots:
        raise MJCFError(f"{source}:1: empty XML document")
    return roots[0]


# ------------------------------------------------------------------------------------------------
# attribute specifications
# ------------------------------------------------------------------------------------------------

# policies: what to do with an attribute that is present on an element that gets instantiated
USE = "use"  # parsed and used
SILENT = "silent"  # parsed (format checked) and ignored: rendering / bookkeeping only
WARN = "warn"  # parsed and ignored with one warning when it differs from MuJoCo's default
ONLY = "only"  # must equal one of `allowed` (MuJoCo default), else MJCFError
FORBID = "forbid"  # any use is an MJCFError (feature not supported)


@dataclasses.dataclass(frozen=True)
class _A:
    kind: str  # real | int | str | bool | tri | enum
    n: int = 1  # (max) number of values for real/int
    nmin: int | None = None  # min number of values; None = exactly n
    default: Any = None  # MuJoCo's default (also fills partially given arrays)
    policy: str = USE
    choices: tuple = ()
    allowed: tuple | None = None  # for ONLY; default (default,)
    why: str = ""  # extra explanation for ONLY / FORBID errors


def _real(n=1, default=None, nmin=None, policy=USE, allowed=None, why=""):
    return _A("real", n, nmin, default, policy, (), allowed, why)


def _int(default=None, policy=USE, allowed=None, why=""):
    return _A("int", 1, None, default, policy, (), allowed, why)


def _str(policy=USE, why=""):
    return _A("str", policy=policy, why=why)


def _enum(choices, default, policy=USE, allowed=None, why=""):
    return _A("enum", 1, None, default, policy, tuple(choices), allowed, why)


def _bool(default=False, policy=USE, allowed=None, why=""):
    return _A("bool", 1, None, default, policy, ("false", "true"), allowed, why)


def _tri(default="auto", policy=USE, allowed=None, why=""):
    return _A("tri", 1, None, default, policy, ("false", "true", "auto"), allowed, why)


_ORIENT_ATTRS = {"quat": 4, "euler": 3, "axisangle": 4, "xyaxes": 6, "zaxis": 3}
_SOLREF = (0.02, 1.0)
_SOLIMP = (0.9, 0.95, 0.001, 0.5, 2.0)

_GEOM_TYPES = ("plane", "hfield", "sphere", "capsule", "ellipsoid", "cylinder", "box", "mesh", "sdf")
_GEOM_SUPPORTED = {"plane": _m.GEOM_PLANE, "sphere": _m.GEOM_SPHERE, "capsule": _m.GEOM_CAPSULE,
                   "box": _m.GEOM_BOX}
_JOINT_TYPES = {"free": _m.JOINT_FREE, "ball": _m.JOINT_BALL, "slide": _m.JOINT_SLIDE,
                "hinge": _m.JOINT_HINGE}

_GEOM = {
    "name": _str(), "class": _str(),
    "type": _enum(_GEOM_TYPES, "sphere"),
    "size": _real(3, (0.0, 0.0, 0.0), nmin=1),
    "fromto": _real(6),
    "pos": _real(3, (0.0, 0.0, 0.0)),
    "density": _real(1, 1000.0), "mass": _real(1),
    "friction": _real(3, (1.0, 0.005, 0.0001), nmin=1),
    "contype": _int(1), "conaffinity": _int(1),
    "rgba": _real(4, (0.5, 0.5, 0.5, 1.0)),
    "group": _int(0),
    "material": _str(SILENT), "castshadow": _bool(True, SILENT), "user": _str(SILENT),
    "fitscale": _real(1, 1.0, policy=SILENT),
    "condim": _int(3, WARN), "margin": _real(1, 0.0, policy=WARN), "gap": _real(1, 0.0, policy=WARN),
    "solref": _real(2, _SOLREF, nmin=1, policy=WARN), "solimp": _real(5, _SOLIMP, nmin=1, policy=WARN),
    "solmix": _real(1, 1.0, policy=WARN), "priority": _int(0, WARN),
    "fluidcoef": _real(5, (0.5, 0.25, 1.5, 1.0, 1.0), nmin=1, policy=WARN),
    "fluidshape": _enum(("none", "ellipsoid"), "none", ONLY, why="fluid forces are not modelled"),
    "shellinertia": _bool(False, ONLY, why="shell inertia is not supported"),
    "adhesion": _real(1, 0.0, policy=ONLY, why="adhesion is not modelled"),
    "surfacevel": _real(3, (0.0, 0.0, 0.0), policy=ONLY, why="surface velocity is not modelled"),
    "mesh": _str(FORBID, "mesh geoms are not supported"),
    "hfield": _str(FORBID, "height fields are not supported"),
}

_JOINT = {
    "name": _str(), "class": _str(),
    "type": _enum(tuple(_JOINT_TYPES), "hinge"),
    "pos": _real(3, (0.0, 0.0, 0.0)),
    "axis": _real(3, (0.0, 0.0, 1.0)),
    "range": _real(2, (0.0, 0.0)),
    "limited": _tri(),
    "stiffness": _real(3, (0.0, 0.0, 0.0), nmin=1),
    "springref": _real(1, 0.0),
    "damping": _real(3, (0.0, 0.0, 0.0), nmin=1),
    "armature": _real(1, 0.0),
    "ref": _real(1, 0.0, policy=ONLY, why="only ref=0 is supported"),
    "frictionloss": _real(1, 0.0, policy=ONLY, why="joint friction loss is not modelled"),
    "group": _int(0, SILENT), "user": _str(SILENT),
    "margin": _real(1, 0.0, policy=WARN),
    "solreflimit": _real(2, _SOLREF, nmin=1, policy=WARN),
    "solimplimit": _real(5, _SOLIMP, nmin=1, policy=WARN),
    "solreffriction": _real(2, _SOLREF, nmin=1, policy=WARN),
    "solimpfriction": _real(5, _SOLIMP, nmin=1, policy=WARN),
    "actuatorfrclimited": _tri(),
    "actuatorfrcrange": _real(2, (0.0, 0.0)),
    "actuatorgravcomp": _bool(False, ONLY, why="actuator gravity compensation is not modelled"),
    "springdamper": _real(2, (0.0, 0.0), policy=ONLY, why="springdamper is not supported"),
    "springyield": _str(FORBID, "plastic joints are not supported"),
}

_FREEJOINT = {
    "name": _str(), "group": _int(0, SILENT),
    "align": _enum(("false", "true", "auto"), "auto", ONLY, allowed=("false", "auto"),
                   why="free-joint alignment changes the body frame and is not supported"),
}

_BODY = {
    "name": _str(), "childclass": _str(),
    "pos": _real(3, (0.0, 0.0, 0.0)),
    "mocap": _bool(False, ONLY, why="mocap bodies are not supported"),
    "gravcomp": _real(1, 0.0, policy=ONLY, why="gravity compensation is not modelled"),
    "user": _str(SILENT), "simple": _str(SILENT), "sleep": _str(SILENT),
    "fuse": _enum(("false", "true", "auto"), "auto", ONLY, allowed=("false", "auto"),
                  why="fusing bodies is not supported"),
}

_INERTIAL = {
    "pos": _real(3), "mass": _real(1), "diaginertia": _real(3), "fullinertia": _real(6),
}

_ACT_COMMON = {
    "name": _str(), "class": _str(), "joint": _str(),
    "gear": _real(6, (1.0, 0, 0, 0, 0, 0), nmin=1),
    "ctrllimited": _tri(), "ctrlrange": _real(2, (0.0, 0.0)),
    "forcelimited": _tri(), "forcerange": _real(2, (0.0, 0.0)),
    "group": _int(0, SILENT), "user": _str(SILENT),
    "lengthrange": _real(2, (0.0, 0.0), policy=WARN),
    "interp": _str(WARN),
    "armature": _real(1, 0.0, policy=ONLY, why="actuator armature is not modelled"),
    "damping": _real(3, (0.0, 0.0, 0.0), nmin=1, policy=ONLY, why="actuator damping is not modelled"),
    "delay": _real(1, 0.0, policy=ONLY, why="actuator delays are not modelled"),
    "nsample": _int(0, ONLY, why="actuator history is not modelled"),
    "cranklength": _real(1, 0.0, policy=ONLY, why="slider-crank transmissions are not supported"),
}
for _t in ("tendon", "site", "body", "jointinparent", "cranksite", "slidersite", "refsite"):
    _ACT_COMMON[_t] = _str(FORBID, "only joint transmissions are supported")

_MOTOR = dict(_ACT_COMMON)
_POSITION = dict(_ACT_COMMON)
_POSITION.update({
    "kp": _real(1), "kv": _real(1),
    "dampratio": _real(1, policy=FORBID, why="dampratio is not supported, give kv"),
    "timeconst": _real(1, 0.0, policy=ONLY, why="activation dynamics are not modelled"),
    "inheritrange": _real(1, 0.0, policy=ONLY, why="inheritrange is not supported, give ctrlrange"),
})
_GENERAL = dict(_ACT_COMMON)
_GENERAL.update({
    "gaintype": _enum(("fixed", "affine", "muscle", "user"), "fixed"),
    "biastype": _enum(("none", "affine", "muscle", "user"), "none"),
    "dyntype": _enum(("none", "integrator", "filter", "filterexact", "muscle", "user"), "none"),
    "gainprm": _real(10, (1.0,) + (0.0,) * 9, nmin=1),
    "biasprm": _real(10, (0.0,) * 10, nmin=1),
    "dynprm": _real(10, (1.0,) + (0.0,) * 9, nmin=1),
    "actdim": _int(-1, ONLY, why="activation states are not modelled"),
    "actearly": _bool(False, ONLY, why="activation dynamics are not modelled"),
    "actlimited": _tri("auto", ONLY, allowed=("auto", "false"), why="activation states are not modelled"),
    "actrange": _real(2, (0.0, 0.0), policy=SILENT),
    "inheritrange": _real(1, 0.0, policy=ONLY, why="inheritrange is not supported, give ctrlrange"),
    "ffrange": _str(FORBID, "not supported"),
    "velrange": _str(FORBID, "not supported"),
    "input": _str(FORBID, "not supported"),
})
_ACT_TABLES = {"motor": _MOTOR, "position": _POSITION, "general": _GENERAL}
_ACT_UNSUPPORTED = ("velocity", "intvelocity", "damper", "cylinder", "muscle", "adhesion", "plugin",
                    "dcmotor", "pid", "orientation")
# attributes that exist only on the element, not inside <default>
_NOT_IN_DEFAULT = {"name", "class", "joint", "tendon", "site", "body", "jointinparent", "cranksite",
                   "slidersite", "refsite", "lengthrange"}

_COMPILER = {
    "angle": _enum(("degree", "radian"), "degree"),
    "inertiafromgeom": _enum(("false", "true", "auto"), "auto"),
    "coordinate": _enum(("local", "global"), "local", ONLY,
                        why="coordinate='global' was removed from MuJoCo; only 'local' is supported"),
    "autolimits": _bool(True),
    "eulerseq": _str(),
    "boundmass": _real(1, 0.0), "boundinertia": _real(1, 0.0),
    "balanceinertia": _bool(False),
    "inertiagrouprange": _A("int", 2, None, (0, 5)),
    "settotalmass": _real(1, -1.0),
    "fusestatic": _bool(False, ONLY, why="fusestatic changes the body list and is not supported"),
    "discardvisual": _bool(False, ONLY, why="discardvisual changes the geom list and is not supported"),
    "alignfree": _bool(False, ONLY, why="free-joint alignment is not supported"),
    "meshdir": _str(SILENT), "texturedir": _str(SILENT), "assetdir": _str(SILENT),
    "strippath": _bool(False, SILENT), "usethread": _bool(True, SILENT),
    "saveinertial": _bool(False, SILENT), "savecompiled": _str(SILENT), "savecanonical": _str(SILENT),
    "fitaabb": _bool(False, SILENT),
    "passthrough": _str(FORBID, "not supported"), "conflict": _str(FORBID, "not supported"),
}

_OPTION = {
    "timestep": _real(1, 0.002),
    "gravity": _real(3, (0.0, 0.0, -9.81)),
    "density": _real(1, 0.0, policy=ONLY, why="fluid forces are not modelled"),
    "viscosity": _real(1, 0.0, policy=ONLY, why="fluid forces are not modelled"),
    "wind": _real(3, (0.0, 0.0, 0.0), policy=ONLY, why="fluid forces are not modelled"),
    "magnetic": _real(3, (0.0, -0.5, 0.0), policy=SILENT),
}
for _t in ("integrator", "iterations", "ls_iterations", "solver", "tolerance", "ls_tolerance",
           "noslip_iterations", "noslip_tolerance", "ccd_iterations", "ccd_tolerance",
           "sdf_iterations", "sdf_initpoints", "cone", "impratio", "jacobian", "o_margin", "o_solref",
           "o_solimp", "o_friction", "sleep_tolerance", "actuatorgroupdisable"):
    _OPTION[_t] = _str(WARN)

# <flag> attributes that change the modelled physics when set away from MuJoCo's default
_FLAG_PHYSICS = {"constraint": "enable", "equality": "enable", "frictionloss": "enable",
                 "limit": "enable", "contact": "enable", "spring": "enable", "damper": "enable",
                 "gravity": "enable", "clampctrl": "enable", "actuation": "enable",
                 "filterparent": "enable", "override": "disable", "sleep": "disable"}
_FLAG_OTHER = {"warmstart", "energy", "fwdinv", "invdiscrete", "multiccd", "island", "nativeccd",
               "midphase", "eulerdamp", "autoreset", "sensor", "refsafe", "diagexact", "ipc",
               "speculative"}

# elements ignored with one warning: they do not change the simulated physics
_IGNORED_TOP = {"visual", "statistic", "size", "sensor", "keyframe", "custom"}
_IGNORED_IN_BODY = {"site", "camera", "light"}
_IGNORED_ASSETS = {"texture", "material"}
_IGNORED_DEFAULTS = {"site", "camera", "light", "material", "texture", "mesh", "pair", "equality",
                     "tendon"}


@dataclasses.dataclass
class _V:
    """A parsed attribute value with where it was written (for error messages)."""

    value: Any
    elem: _Elem | None  # None: MuJoCo's built-in default
    attr: str
    text: str = ""


@dataclasses.dataclass
class _Class:
    name: str
    elem: _Elem | None
    joint: dict
    geom: dict
    actuator: dict


@dataclasses.dataclass
class _Joint:
    elem: _Elem
    name: str
    type: int
    pos: np.ndarray
    axis: np.ndarray
    limited: bool
    range: np.ndarray
    stiffness: float
    springref: float
    damping: float
    armature: float


@dataclasses.dataclass
class _Geom:
    elem: _Elem
    name: str
    type: int
    pos: np.ndarray
    quat: np.ndarray  # wxyz
    size: np.ndarray
    friction: np.ndarray
    contype: int
    conaffinity: int
    rgba: np.ndarray
    mass: float  # compiled mass (0 if it does not contribute)
    inertia: np.ndarray  # diagonal inertia in the geom frame
    group: int


@dataclasses.dataclass
class _Body:
    elem: _Elem
    name: str
    parent: int  # our index, -1 = world
    pos: np.ndarray
    quat: np.ndarray  # wxyz
    static: bool  # welded to the world (no joint on the path to the world)
    joints: list = dataclasses.field(default_factory=list)
    geoms: list = dataclasses.field(default_factory=list)
    children: list = dataclasses.field(default_factory=list)
    mass: float = 0.0
    ipos: np.ndarray | None = None
    iquat: np.ndarray | None = None
    inertia: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))


# ------------------------------------------------------------------------------------------------
# quaternion / rotation helpers (wxyz, as MuJoCo)
# ------------------------------------------------------------------------------------------------


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw])


def _qmat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _mat2quat(r: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (Shepperd's method, numerically robust)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    if q[0] < 0:
        q = -q
    return q / np.linalg.norm(q)


def _z2quat(vec: np.ndarray) -> np.ndarray:
    """Minimal rotation taking +z to `vec` (mjuu_z2quat); 180 deg about x for vec = -z."""
    v = np.asarray(vec, float) / np.linalg.norm(vec)
    axis = np.cross([0.0, 0.0, 1.0], v)
    s = np.linalg.norm(axis)
    axis = np.array([1.0, 0.0, 0.0]) if s < 1e-10 else axis / s
    ang = math.atan2(s, v[2])
    return np.concatenate([[math.cos(ang / 2)], axis * math.sin(ang / 2)])


def _eig_inertia(full: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric 3x3 inertia -> (principal moments in decreasing order, frame quat wxyz)."""
    vals, vecs = np.linalg.eigh(full)
    order = np.argsort(vals)[::-1]
    vals = vals[order]
    vecs = vecs[:, order]
    if np.linalg.det(vecs) < 0:
        vecs[:, 2] = -vecs[:, 2]
    return vals, _mat2quat(vecs)


# ------------------------------------------------------------------------------------------------
# the loader
# ------------------------------------------------------------------------------------------------

_NUM_RE = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?\Z")
_INT_RE = re.compile(r"[+-]?\d+\Z")


class _Loader:
    def __init__(self, source: str, base_dir: str | None):
        self.source = source
        self.base_dir = base_dir
        self.warned: set = set()
        # compiler
        self.degree = True
        self.inertiafromgeom = "auto"
        self.autolimits = True
        self.eulerseq = "xyz"
        self.boundmass = 0.0
        self.boundinertia = 0.0
        self.balanceinertia = False
        self.inertiagrouprange = (0, 5)
        self.alignfree = False
        # option
        self.timestep = 0.002
        self.gravity = np.array([0.0, 0.0, -9.81])
        self.model_name = "MuJoCo Model"
        # tree
        self.classes: dict[str, _Class] = {}
        self.bodies: list[_Body] = []
        self.world_geoms: list[_Geom] = []
        self.actuators: list[dict] = []
        self.excludes: list[tuple[int, int]] = []

    # ---- messages ------------------------------------------------------------------------------
    def _where(self, elem: _Elem | None) -> str:
        return f"{self.source}:{elem.line if elem is not None else 0}"

    def fail(self, elem: _Elem | None, msg: str, attr: str | None = None) -> None:
        label = elem.label() if elem is not None else "<mujoco>"
        if attr is not None:
            raise MJCFError(f"{self._where(elem)}: {label} attribute '{attr}': {msg}")
        raise MJCFError(f"{self._where(elem)}: {label}: {msg}")

    def fail_v(self, v: _V, msg: str, at: _Elem) -> None:
        """Error about value `v`; names where it was written (a default class or the element)."""
        if v.elem is None:
            self.fail(at, msg, v.attr)
        elif v.elem is not at:
            self.fail(v.elem, f"{msg} (inherited by {at.label()} at line {at.line})", v.attr)
        self.fail(at, msg, v.attr)

    def warn_once(self, key: Any, elem: _Elem, msg: str) -> None:
        if key in self.warned:
            return
        self.warned.add(key)
        warnings.warn(f"{self._where(elem)}: {msg} (further occurrences not reported)", MJCFWarning,
                      stacklevel=4)

    # ---- attribute parsing ---------------------------------------------------------------------
    def parse_value(self, elem: _Elem, name: str, spec: _A, text: str, base: _V | None) -> Any:
        kind = spec.kind
        if kind == "str":
            return text
        if kind in ("enum", "bool", "tri"):
            word = text.strip()
            if word not in spec.choices:
                self.fail(elem, f"invalid value {text!r}; expected one of {', '.join(spec.choices)}", name)
            if kind == "bool":
                return word == "true"
            return word
        tokens = text.split()
        nmin = spec.n if spec.nmin is None else spec.nmin
        if not nmin <= len(tokens) <= spec.n:
            want = f"{spec.n}" if nmin == spec.n else f"{nmin} to {spec.n}"
            self.fail(elem, f"expected {want} number{'s' if spec.n > 1 else ''}, got {len(tokens)} "
                            f"({text!r})", name)
        regex = _INT_RE if kind == "int" else _NUM_RE
        vals = []
        for tok in tokens:
            if not regex.match(tok):
                what = "an integer" if kind == "int" else "a finite number"
                self.fail(elem, f"{tok!r} is not {what} (in {text!r})", name)
            val = int(tok) if kind == "int" else float(tok)
            if kind != "int" and abs(val) > MAX_REAL:
                # float32 overflows at 3.4e38 and mass/inertia grow as size^5: a world built from
                # such a value diverges on its first step
                self.fail(elem, f"{tok!r} is out of range (|value| <= {MAX_REAL:g}, MuJoCo's "
                                f"mjMAXVAL)", name)
            vals.append(val)
        if spec.n == 1:
            return vals[0]
        if len(vals) < spec.n:  # partially given arrays keep the inherited tail (MuJoCo semantics)
            tail = base.value if base is not None else spec.default
            vals = vals + list(tail[len(vals):])
        return tuple(vals)

    def read_attrs(self, elem: _Elem, table: dict, base: dict, in_default: bool = False,
                   orient: bool = False) -> dict:
        """Overlay `elem`'s attributes on a copy of `base` (the class values)."""
        out = dict(base)
        orient_seen = []
        for name, text in elem.attrib.items():
            if orient and name in _ORIENT_ATTRS:
                orient_seen.append(name)
                vals = self.parse_value(elem, name, _real(_ORIENT_ATTRS[name]), text, None)
                out["orientation"] = _V((name, np.array(vals, float)), elem, name, text)
                continue
            spec = table.get(name)
            if spec is None or (in_default and name in _NOT_IN_DEFAULT):
                where = " inside <default>" if spec is not None else ""
                self.fail(elem, f"unknown attribute{where} for <{elem.tag}>", name)
            out[name] = _V(self.parse_value(elem, name, spec, text, base.get(name)), elem, name, text)
        if len(orient_seen) > 1:
            self.fail(elem, f"multiple orientation specifiers are not allowed "
                            f"({', '.join(orient_seen)})", orient_seen[1])
        return out

    def check_policies(self, attrs: dict, table: dict, at: _Elem) -> None:
        for name, v in attrs.items():
            spec = table.get(name)
            if spec is None or v.elem is None:
                continue
            if spec.policy == WARN:
                if spec.default is None or v.value != spec.default:
                    self.warn_once((at.tag, name), v.elem,
                                   f"<{v.elem.tag}> attribute '{name}' is ignored "
                                   f"(solver detail not modelled)")
            elif spec.policy == ONLY:
                allowed = spec.allowed if spec.allowed is not None else (spec.default,)
                if v.value not in allowed:
                    if spec.kind in ("bool",):
                        allowed_txt = " or ".join("true" if a else "false" for a in allowed)
                    elif spec.kind == "real" and spec.n > 1:
                        allowed_txt = " or ".join(" ".join(f"{x:g}" for x in a) for a in allowed)
                    else:
                        allowed_txt = " or ".join(f"{a}" if isinstance(a, str) else f"{a:g}"
                                                  for a in allowed)
                    self.fail_v(v, f"value {v.text!r} is not supported ({spec.why}; only "
                                   f"{allowed_txt} is accepted)", at)
            elif spec.policy == FORBID:
                self.fail_v(v, f"not supported: {spec.why}", at)

    def get(self, attrs: dict, table: dict, name: str) -> Any:
        v = attrs.get(name)
        return v.value if v is not None else table[name].default

    def resolve_orientation(self, v: _V | None, at: _Elem) -> np.ndarray:
        """MuJoCo's ResolveOrientation (compiler angle units and eulerseq apply)."""
        if v is None:
            return np.array([1.0, 0.0, 0.0, 0.0])
        kind, vals = v.value
        if kind == "quat":
            n = np.linalg.norm(vals)
            if n < MJ_EPS:
                self.fail_v(v, "zero quaternion is not allowed", at)
            return vals / n
        if kind == "axisangle":
            axis = vals[:3]
            ang = vals[3] * (_DEG if self.degree else 1.0)
            n = np.linalg.norm(axis)
            if n < MJ_EPS:
                self.fail_v(v, "axisangle axis is too small", at)
            axis = axis / n
            return np.concatenate([[math.cos(ang / 2)], axis * math.sin(ang / 2)])
        if kind == "xyaxes":
            x = vals[:3].copy()
            y = vals[3:].copy()
            n = np.linalg.norm(x)
            if n < MJ_EPS:
                self.fail_v(v, "x axis is too small", at)
            x /= n
            y -= x * np.dot(x, y)
            n = np.linalg.norm(y)
            if n < MJ_EPS:
                self.fail_v(v, "y axis is too small (parallel to x?)", at)
            y /= n
            z = np.cross(x, y)
            z /= np.linalg.norm(z)
            return _mat2quat(np.column_stack([x, y, z]))
        if kind == "zaxis":
            if np.linalg.norm(vals) < MJ_EPS:
                self.fail_v(v, "zaxis is too small", at)
            return _z2quat(vals)
        # euler: lower-case = intrinsic (moving axes, post-multiply), upper-case = extrinsic
        q = np.array([1.0, 0.0, 0.0, 0.0])
        for ang, axis_char in zip(vals, self.eulerseq):
            ang = ang * (_DEG if self.degree else 1.0)
            rot = np.array([math.cos(ang / 2), 0.0, 0.0, 0.0])
            rot["xyz".index(axis_char.lower()) + 1] = math.sin(ang / 2)
            q = _qmul(q, rot) if axis_char.islower() else _qmul(rot, q)
        return q / np.linalg.norm(q)

    def lookup_class(self, elem: _Elem, attrs: dict, childclass: str | None) -> _Class:
        name = elem.attrib.get("class")
        if name is not None:
            if name not in self.classes:
                self.fail(elem, f"unknown default class {name!r}", "class")
            return self.classes[name]
        return self.classes[childclass or "main"]

    def resolve_limit(self, limited: _V | None, rng: _V | None, rng_default, at: _Elem,
                      what: str) -> bool:
        """MuJoCo's islimited + checklimited for joint ranges and actuator ranges."""
        lim = limited.value if limited is not None else "auto"
        r = rng.value if rng is not None else rng_default
        if lim == "auto":
            hasrange = not (r[0] == 0 and r[1] == 0)
            if not self.autolimits and hasrange:
                self.fail_v(rng, f"{what}range is given but {what}limited is not; set "
                                 f"<compiler autolimits='true'> or give {what}limited explicitly", at)
            return r[0] < r[1]
        return lim == "true"

    # ---- top level -----------------------------------------------------------------------------
    def load(self, root: _Elem) -> _m.Model:
        if root.tag != "mujoco":
            self.fail(root, "the root element must be <mujoco>")
        for name, text in root.attrib.items():
            if name != "model":
                self.fail(root, "unknown attribute for <mujoco>", name)
            self.model_name = text
        known = {"compiler", "option", "default", "worldbody", "contact", "actuator", "asset"}
        forbidden = {"include": "<include> is not supported; inline the included file",
                     "tendon": "tendons are not supported", "equality": "equality constraints are "
                     "not supported", "deformable": "deformables are not supported",
                     "extension": "plugins are not supported"}
        sections: dict[str, list[_Elem]] = {k: [] for k in known}
        for child in root.children:
            if child.tag in known:
                sections[child.tag].append(child)
            elif child.tag in forbidden:
                self.fail(child, forbidden[child.tag])
            elif child.tag in _IGNORED_TOP:
                self.warn_once(("elem", child.tag), child,
                               f"<{child.tag}> is ignored (no effect on the simulated physics)")
            else:
                self.fail(child, f"unknown element <{child.tag}> in <mujoco>")
        # MuJoCo reads sections by kind, not document order (compiler settings apply everywhere)
        for e in sections["compiler"]:
            self.read_compiler(e)
        for e in sections["option"]:
            self.read_option(e)
        self.classes["main"] = _Class("main", None, {}, {}, self.actuator_builtin())
        for e in sections["default"]:
            self.read_default(e, None)
        for e in sections["asset"]:
            self.read_asset(e)
        for e in sections["worldbody"]:
            self.read_worldbody(e)
        self.check_names()
        for e in sections["contact"]:
            self.read_contact(e)
        for e in sections["actuator"]:
            for child in e.children:
                self.read_actuator(child)
        self.check_moving_masses()
        return self.build()

    def read_compiler(self, elem: _Elem) -> None:
        if elem.attrib.get("coordinate") == "global":
            self.fail(elem, "coordinate='global' is not supported (removed from MuJoCo); use "
                            "local coordinates", "coordinate")
        a = self.read_attrs(elem, _COMPILER, {})
        self.check_policies(a, _COMPILER, elem)
        if "angle" in a:
            self.degree = a["angle"].value == "degree"
        if "inertiafromgeom" in a:
            self.inertiafromgeom = a["inertiafromgeom"].value
        if "autolimits" in a:
            self.autolimits = a["autolimits"].value
        if "eulerseq" in a:
            seq = a["eulerseq"].value
            if len(seq) != 3 or any(c not in "xyzXYZ" for c in seq):
                self.fail(elem, f"must be 3 characters from x, y, z, X, Y, Z (got {seq!r})", "eulerseq")
            self.eulerseq = seq
        if "settotalmass" in a and a["settotalmass"].value > 0:
            self.fail(elem, "settotalmass is not supported (deprecated in MuJoCo); scale the masses",
                      "settotalmass")
        if "boundmass" in a:
            self.boundmass = a["boundmass"].value
        if "boundinertia" in a:
            self.boundinertia = a["boundinertia"].value
        if "balanceinertia" in a:
            self.balanceinertia = a["balanceinertia"].value
        if "inertiagrouprange" in a:
            self.inertiagrouprange = a["inertiagrouprange"].value
        for child in elem.children:
            if child.tag == "lengthrange":
                self.warn_once(("elem", "lengthrange"), child, "<lengthrange> is ignored")
            else:
                self.fail(child, f"unknown element <{child.tag}> in <compiler>")

    def read_option(self, elem: _Elem) -> None:
        a = self.read_attrs(elem, _OPTION, {})
        self.check_policies(a, _OPTION, elem)
        if "timestep" in a:
            if not a["timestep"].value > 0:
                self.fail(elem, "timestep must be positive", "timestep")
            self.timestep = a["timestep"].value
        if "gravity" in a:
            self.gravity = np.array(a["gravity"].value, float)
        for child in elem.children:
            if child.tag != "flag":
                self.fail(child, f"unknown element <{child.tag}> in <option>")
            for name, text in child.attrib.items():
                if name not in _FLAG_PHYSICS and name not in _FLAG_OTHER:
                    self.fail(child, "unknown attribute for <flag>", name)
                if text not in ("enable", "disable"):
                    self.fail(child, f"invalid value {text!r}; expected enable or disable", name)
                if name in _FLAG_PHYSICS:
                    if text != _FLAG_PHYSICS[name]:
                        self.fail(child, f"'{text}' changes the physics and is not supported "
                                         f"(only the default '{_FLAG_PHYSICS[name]}' is)", name)
                else:
                    self.warn_once(("flag", name), child, f"<flag> attribute '{name}' is ignored")

    def read_asset(self, elem: _Elem) -> None:
        for child in elem.children:
            if child.tag in _IGNORED_ASSETS:
                self.warn_once(("elem", child.tag), child,
                               f"<asset><{child.tag}> is ignored (rendering only)")
            elif child.tag in ("mesh", "hfield", "skin", "model"):
                self.fail(child, f"<{child.tag}> assets are not supported")
            else:
                self.fail(child, f"unknown element <{child.tag}> in <asset>")

    # ---- defaults ------------------------------------------------------------------------------
    def actuator_builtin(self) -> dict:
        out = {}
        for name in ("gear", "ctrllimited", "ctrlrange", "forcelimited", "forcerange", "gaintype",
                     "biastype", "dyntype", "gainprm", "biasprm", "dynprm"):
            out[name] = _V(_GENERAL[name].default, None, name)
        return out

    def read_default(self, elem: _Elem, parent: _Class | None) -> None:
        for name in elem.attrib:
            if name != "class":
                self.fail(elem, "unknown attribute for <default>", name)
        if parent is None:
            cname = elem.attrib.get("class", "main")
            if cname != "main":
                self.fail(elem, "the top-level default class is 'main' and cannot be renamed", "class")
            cls = self.classes["main"]
            cls.elem = cls.elem or elem
        else:
            cname = elem.attrib.get("class")
            if not cname:
                self.fail(elem, "a nested <default> needs a class name", "class")
            if cname in self.classes:
                self.fail(elem, f"default class {cname!r} is defined twice", "class")
            cls = _Class(cname, elem, dict(parent.joint), dict(parent.geom), dict(parent.actuator))
            self.classes[cname] = cls
        seen: dict[str, _Elem] = {}
        # MuJoCo fills a class from its own elements first, then builds the nested classes
        for child in elem.children:
            tag = child.tag
            if tag == "default":
                continue
            if tag in seen and tag in ("joint", "geom", "motor", "position", "general"):
                self.fail(child, f"<{tag}> appears twice in this <default> (first at line "
                                 f"{seen[tag].line})")
            seen[tag] = child
            if tag == "joint":
                cls.joint = self.read_attrs(child, _JOINT, cls.joint, in_default=True)
            elif tag == "geom":
                cls.geom = self.read_attrs(child, _GEOM, cls.geom, in_default=True, orient=True)
            elif tag in _ACT_TABLES:
                cls.actuator = self.actuator_op(child, cls.actuator, in_default=True)
            elif tag in _ACT_UNSUPPORTED:
                # poisons the class's actuator defaults; reported only if an actuator uses them
                cls.actuator = dict(cls.actuator)
                cls.actuator["_unsupported"] = _V(tag, child, tag)
            elif tag in _IGNORED_DEFAULTS:
                pass  # defaults of elements that are ignored or rejected where they are used
            else:
                self.fail(child, f"unknown element <{tag}> in <default>")
        for child in elem.children:
            if child.tag == "default":
                self.read_default(child, cls)

    # ---- bodies --------------------------------------------------------------------------------
    def read_worldbody(self, elem: _Elem) -> None:
        for name in elem.attrib:
            self.fail(elem, "the world body cannot have attributes", name)
        for child in elem.children:
            tag = child.tag
            if tag == "body":
                self.read_body(child, -1, None, True)
            elif tag == "geom":
                self.world_geoms.append(self.read_geom(child, None, None))
            elif tag in _IGNORED_IN_BODY:
                self.warn_once(("elem", tag), child, f"<{tag}> is ignored (no effect on physics)")
            elif tag in ("joint", "freejoint"):
                self.fail(child, "the world body cannot have joints")
            elif tag == "inertial":
                self.fail(child, "the world body cannot have an <inertial>")
            elif tag in ("frame", "plugin", "attach", "composite", "flexcomp", "replicate", "skin"):
                self.fail(child, f"<{tag}> is not supported")
            else:
                self.fail(child, f"unknown element <{tag}> in <worldbody>")

    def read_body(self, elem: _Elem, parent: int, childclass: str | None, parent_static: bool) -> None:
        a = self.read_attrs(elem, _BODY, {}, orient=True)
        self.check_policies(a, _BODY, elem)
        if "childclass" in a:
            cc = a["childclass"].value
            if cc not in self.classes:
                self.fail(elem, f"unknown default class {cc!r}", "childclass")
            childclass = cc
        has_joint = any(c.tag in ("joint", "freejoint") for c in elem.children)
        body = _Body(elem=elem, name=self.get(a, _BODY, "name") or "", parent=parent,
                     pos=np.array(self.get(a, _BODY, "pos"), float),
                     quat=self.resolve_orientation(a.get("orientation"), elem),
                     static=parent_static and not has_joint)
        index = len(self.bodies)
        self.bodies.append(body)
        if parent >= 0:
            self.bodies[parent].children.append(index)
        inertial = None
        for child in elem.children:
            tag = child.tag
            if tag == "joint":
                body.joints.append(self.read_joint(child, childclass))
            elif tag == "freejoint":
                body.joints.append(self.read_freejoint(child))
            elif tag == "geom":
                body.geoms.append(self.read_geom(child, body, childclass))
            elif tag == "inertial":
                if inertial is not None:
                    self.fail(child, f"a body can have only one <inertial> (first at line {inertial.line})")
                inertial = child
            elif tag == "body":
                self.read_body(child, index, childclass, body.static)
            elif tag in _IGNORED_IN_BODY:
                self.warn_once(("elem", tag), child, f"<{tag}> is ignored (no effect on physics)")
            elif tag in ("frame", "plugin", "attach", "composite", "flexcomp", "replicate"):
                self.fail(child, f"<{tag}> is not supported")
            else:
                self.fail(child, f"unknown element <{tag}> in <body>")
        self.check_body_joints(body)
        self.compute_body_inertia(body, inertial)

    def check_body_joints(self, body: _Body) -> None:
        ndof = sum(_m.JOINT_NV[j.type] for j in body.joints)
        if ndof > 6:
            self.fail(body.elem, f"more than 6 degrees of freedom in one body ({ndof})")
        seen_ball = False
        for j in body.joints:
            if j.type == _m.JOINT_FREE and body.parent != -1:
                self.fail(j.elem, "a free joint can only be used in a top-level body (child of the world)")
            if j.type in (_m.JOINT_BALL, _m.JOINT_HINGE) and seen_ball:
                self.fail(j.elem, "a ball joint cannot be followed by another rotational joint in the "
                                  "same body")
            seen_ball = seen_ball or j.type == _m.JOINT_BALL

    def read_freejoint(self, elem: _Elem) -> _Joint:
        # MuJoCo does not apply default classes to <freejoint>
        a = self.read_attrs(elem, _FREEJOINT, {})
        self.check_policies(a, _FREEJOINT, elem)
        if self.get(a, _FREEJOINT, "align") == "auto" and self.alignfree:
            self.fail(elem, "free-joint alignment (compiler alignfree) is not supported", "align")
        return _Joint(elem, self.get(a, _FREEJOINT, "name") or "", _m.JOINT_FREE, np.zeros(3),
                      np.array([0.0, 0.0, 1.0]), False, np.zeros(2), 0.0, 0.0, 0.0, 0.0)

    def read_joint(self, elem: _Elem, childclass: str | None) -> _Joint:
        cls = self.lookup_class(elem, {}, childclass)
        a = self.read_attrs(elem, _JOINT, cls.joint)
        self.check_policies(a, _JOINT, elem)
        g = lambda n: self.get(a, _JOINT, n)  # noqa: E731
        jtype = _JOINT_TYPES[g("type")]
        rng = np.array(g("range"), float)
        if jtype == _m.JOINT_FREE:
            limited = False
        else:
            limited = self.resolve_limit(a.get("limited"), a.get("range"), (0.0, 0.0), elem, "")
        if limited:
            rv = a.get("range") or _V((0.0, 0.0), None, "range")
            if jtype != _m.JOINT_BALL and rng[0] >= rng[1]:
                self.fail_v(rv, f"range[0] must be smaller than range[1] for a limited joint "
                                f"(got {rng[0]:g} {rng[1]:g})", elem)
            if jtype == _m.JOINT_BALL and rng[0] != 0:
                self.fail_v(rv, "range[0] must be 0 for a ball joint (range = 0 max_angle)", elem)
            if self.degree and jtype in (_m.JOINT_HINGE, _m.JOINT_BALL):
                rng = rng * _DEG  # MuJoCo converts only limited ranges; unlimited ones stay raw
        if jtype not in (_m.JOINT_FREE, _m.JOINT_BALL):
            if self.resolve_limit(a.get("actuatorfrclimited"), a.get("actuatorfrcrange"), (0.0, 0.0),
                                  elem, "actuatorfrc"):
                v = a.get("actuatorfrcrange") or a.get("actuatorfrclimited")
                self.fail_v(v, "joint actuator-force limits are not supported (use the actuator's "
                               "forcerange)", elem)
        if jtype in (_m.JOINT_FREE, _m.JOINT_BALL):
            axis = np.array([0.0, 0.0, 1.0])
        else:
            axis = np.array(g("axis"), float)
            n = np.linalg.norm(axis)
            if n < MJ_EPS:
                self.fail_v(a["axis"], "axis is too small", elem)
            axis = axis / n
        pos = np.zeros(3) if jtype == _m.JOINT_FREE else np.array(g("pos"), float)
        stiffness = g("stiffness")
        damping = g("damping")
        for name, vals in (("stiffness", stiffness), ("damping", damping)):
            if any(x != 0 for x in vals[1:]):
                self.fail_v(a[name], f"polynomial {name} (more than one coefficient) is not supported",
                            elem)
        if jtype in (_m.JOINT_FREE, _m.JOINT_BALL) and stiffness[0] != 0:
            self.fail_v(a["stiffness"], f"joint stiffness on a {g('type')} joint is not supported "
                                        "(hinge and slide only)", elem)
        springref = g("springref")
        if jtype == _m.JOINT_HINGE and self.degree:
            springref *= _DEG
        elif jtype in (_m.JOINT_FREE, _m.JOINT_BALL):
            springref = 0.0
        return _Joint(elem, g("name") or "", jtype, pos, axis, bool(limited), rng, float(stiffness[0]),
                      float(springref), float(damping[0]), float(g("armature")))

    def read_geom(self, elem: _Elem, body: _Body | None, childclass: str | None) -> _Geom:
        cls = self.lookup_class(elem, {}, childclass)
        a = self.read_attrs(elem, _GEOM, cls.geom, orient=True)
        self.check_policies(a, _GEOM, elem)
        g = lambda n: self.get(a, _GEOM, n)  # noqa: E731
        tname = g("type")
        if tname not in _GEOM_SUPPORTED:
            tv = a.get("type") or _V(tname, None, "type")
            self.fail_v(tv, f"geom type '{tname}' is not supported (supported: plane, sphere, capsule, "
                            "box)", elem)
        gtype = _GEOM_SUPPORTED[tname]
        if gtype == _m.GEOM_PLANE and body is not None and not body.static:
            self.fail(elem, "a plane is only allowed in the world or in static bodies", "type")
        size = np.array(g("size"), float)
        pos = np.array(g("pos"), float)
        if "fromto" in a:
            ft = a["fromto"]
            if gtype not in (_m.GEOM_CAPSULE, _m.GEOM_BOX):
                self.fail_v(ft, f"fromto requires a capsule or box geom (got {tname})", elem)
            if np.any(pos != 0):
                self.fail_v(a["pos"], "pos and fromto cannot both be given", elem)
            p = np.array(ft.value, float)
            vec = p[:3] - p[3:]  # MuJoCo orients the local z axis from 'to' towards 'from'
            half = np.linalg.norm(vec) / 2
            if half < MJ_EPS:
                self.fail_v(ft, "fromto points are too close", elem)
            if gtype == _m.GEOM_BOX:
                size = np.array([size[0], size[0], half])
            else:
                size[1] = half
            pos = (p[:3] + p[3:]) / 2
            quat = _z2quat(vec)
            if "orientation" in a:
                self.warn_once(("fromto-orient",), a["orientation"].elem,
                               "geom orientation is ignored when fromto is given (as in MuJoCo)")
        else:
            quat = self.resolve_orientation(a.get("orientation"), elem)
        need = {_m.GEOM_SPHERE: 1, _m.GEOM_CAPSULE: 2, _m.GEOM_BOX: 3}.get(gtype)
        if gtype == _m.GEOM_PLANE:
            if size[2] <= 0:
                self.fail(elem, "plane size[2] (grid spacing) must be positive", "size")
        else:
            for i in range(need):
                if size[i] <= 0:
                    what = {_m.GEOM_SPHERE: "radius", _m.GEOM_CAPSULE: "radius half-length",
                            _m.GEOM_BOX: "three half-extents"}[gtype]
                    self.fail(elem, f"{tname} needs {what} > 0 (size[{i}] = {size[i]:g})", "size")
            size[need:] = 0.0
        # geom mass / inertia (mjCGeom::Compile); only geoms that can contribute to the body
        mass_ = 0.0
        inertia = np.zeros(3)
        group = int(g("group"))
        infer = (body is not None
                 and (self.inertiafromgeom == "true"
                      or (self.inertiafromgeom == "auto"
                          and not any(c.tag == "inertial" for c in body.elem.children)))
                 and self.inertiagrouprange[0] <= group <= self.inertiagrouprange[1])
        if infer:
            volume = geom_volume(gtype, size)
            density = g("density")
            if "mass" in a:
                m = a["mass"].value
                if m == 0:
                    density = 0.0
                elif volume > MJ_EPS:
                    density = m / volume
                    mass_ = m
                    inertia = geom_inertia(gtype, size, mass_)
            elif density != 0:
                mass_ = density * volume
                inertia = geom_inertia(gtype, size, mass_)
            if mass_ < 0 or density < 0 or np.any(inertia < 0):
                bad = a.get("mass") or a.get("density")
                self.fail_v(bad, "mass, inertia or density are negative", elem)
        return _Geom(elem, g("name") or "", gtype, pos, quat, size, np.array(g("friction"), float),
                     int(g("contype")), int(g("conaffinity")), np.array(g("rgba"), float),
                     float(mass_), inertia, group)

    def compute_body_inertia(self, body: _Body, inertial: _Elem | None) -> None:
        """mjCBody::Compile's inertial part: explicit inertial, geom inertia, bounds, checks."""
        ipos = iquat = None
        mass = 0.0
        inertia = np.zeros(3)
        if inertial is not None:
            a = self.read_attrs(inertial, _INERTIAL, {}, orient=True)
            for req in ("pos", "mass"):
                if req not in a:
                    self.fail(inertial, "required attribute is missing", req)
            ipos = np.array(a["pos"].value, float)
            mass = float(a["mass"].value)
            if "fullinertia" in a:
                if "diaginertia" in a:
                    self.fail(inertial, "fullinertia and diaginertia cannot both be given", "fullinertia")
                if "orientation" in a:
                    self.fail(inertial, "fullinertia and an inertial orientation cannot both be given",
                              a["orientation"].attr)
                ixx, iyy, izz, ixy, ixz, iyz = a["fullinertia"].value
                full = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
                inertia, iquat = _eig_inertia(full)
                if inertia[2] < MJ_EPS:
                    self.fail(inertial, "inertia must have positive eigenvalues", "fullinertia")
            else:
                if "diaginertia" in a:
                    inertia = np.array(a["diaginertia"].value, float)
                iquat = self.resolve_orientation(a.get("orientation"), inertial)
        if self.inertiafromgeom == "true" or (self.inertiafromgeom == "auto" and inertial is None):
            sel = [gm for gm in body.geoms if gm.mass > MJ_EPS]  # group filter applied at the geom
            if len(sel) == 1:
                gm = sel[0]
                ipos, iquat, mass, inertia = gm.pos.copy(), gm.quat.copy(), gm.mass, gm.inertia.copy()
            elif len(sel) > 1:
                mass = sum(gm.mass for gm in sel)
                ipos = sum(gm.mass * gm.pos for gm in sel) / mass
                full = np.zeros((3, 3))
                for gm in sel:
                    r = _qmat(gm.quat)
                    d = gm.pos - ipos
                    full += r @ np.diag(gm.inertia) @ r.T
                    full += gm.mass * (np.dot(d, d) * np.eye(3) - np.outer(d, d))
                inertia, iquat = _eig_inertia(full)
                if inertia[2] < MJ_EPS:
                    self.fail(body.elem, "the geoms' combined inertia has a zero principal moment")
        if ipos is None:  # no inertial information: MuJoCo copies the body frame
            ipos, iquat = body.pos.copy(), body.quat.copy()
        mass = max(mass, self.boundmass)
        inertia = np.maximum(inertia, self.boundinertia)
        at = inertial if inertial is not None else body.elem
        if mass < 0 or np.any(inertia < 0):
            self.fail(at, "mass and inertia cannot be negative")
        i0, i1, i2 = inertia
        if i0 + i1 < i2 or i0 + i2 < i1 or i1 + i2 < i0:
            if self.balanceinertia:
                inertia = np.full(3, inertia.sum() / 3)
            else:
                self.fail(at, f"principal inertia {i0:g} {i1:g} {i2:g} violates the triangle "
                              "inequality A + B >= C (use <compiler balanceinertia='true'> to fix)")
        body.mass, body.ipos, body.iquat, body.inertia = float(mass), ipos, iquat / np.linalg.norm(iquat), inertia

    def check_moving_masses(self) -> None:
        """MuJoCo's CheckBodyMassInertia: a body with joints needs mass and inertia, its own or
        that of a static (jointless) descendant."""
        def valid(b: int) -> bool:
            body = self.bodies[b]
            if body.mass >= MJ_MINVAL and np.all(body.inertia >= MJ_MINVAL):
                return True
            return any(valid(c) for c in body.children if not self.bodies[c].joints)

        for b, body in enumerate(self.bodies):
            if body.joints and not valid(b):
                self.fail(body.elem, f"mass and inertia of a moving body must be larger than "
                                     f"{MJ_MINVAL:g} (mass {body.mass:g}, principal inertia "
                                     f"{' '.join(f'{x:g}' for x in body.inertia)}); give it geoms "
                                     "with mass or an <inertial>")

    def check_names(self) -> None:
        def unique(items, kind, reserved=()):
            seen: dict[str, _Elem] = {}
            for name, elem in items:
                if not name:
                    continue
                if name in reserved:
                    self.fail(elem, f"the {kind} name {name!r} is reserved", "name")
                if name in seen:
                    self.fail(elem, f"duplicate {kind} name {name!r} (first at line {seen[name].line})",
                              "name")
                seen[name] = elem
        unique([(b.name, b.elem) for b in self.bodies], "body", reserved=("world",))
        unique([(j.name, j.elem) for b in self.bodies for j in b.joints], "joint")
        unique([(gm.name, gm.elem) for gm in self.all_geoms()], "geom")

    def all_geoms(self) -> list[_Geom]:
        # MuJoCo orders geoms by body (world first), then document order inside each body
        return self.world_geoms + [gm for b in self.bodies for gm in b.geoms]

    # ---- contact / actuators -------------------------------------------------------------------
    def body_index(self, elem: _Elem, attr: str) -> int:
        name = elem.attrib.get(attr)
        if name is None:
            self.fail(elem, "required attribute is missing", attr)
        if name == "world":
            return -1
        for i, b in enumerate(self.bodies):
            if b.name == name:
                return i
        self.fail(elem, f"no body named {name!r}", attr)
        return -2

    def read_contact(self, elem: _Elem) -> None:
        for name in elem.attrib:
            self.fail(elem, "unknown attribute for <contact>", name)
        for child in elem.children:
            if child.tag == "exclude":
                for name in child.attrib:
                    if name not in ("body1", "body2", "name"):
                        self.fail(child, "unknown attribute for <exclude>", name)
                b1 = self.body_index(child, "body1")
                b2 = self.body_index(child, "body2")
                self.excludes.append((min(b1, b2), max(b1, b2)))
            elif child.tag == "pair":
                self.fail(child, "explicit contact <pair> is not supported")
            else:
                self.fail(child, f"unknown element <{child.tag}> in <contact>")

    def actuator_op(self, elem: _Elem, rec: dict, in_default: bool) -> dict:
        """Apply one <motor>/<position>/<general> element to an actuator record, as MuJoCo's
        parser does for both defaults and actuators (motor/position rewrite gain and bias)."""
        tag = elem.tag
        table = _ACT_TABLES[tag]
        out = self.read_attrs(elem, table, rec, in_default=in_default)
        if tag == "motor":
            gain = list(out["gainprm"].value)
            gain[0] = 1.0
            out["gainprm"] = _V(tuple(gain), elem, "gainprm")
            out["gaintype"] = _V("fixed", elem, "gaintype")
            out["biastype"] = _V("none", elem, "biastype")
            out["dyntype"] = _V("none", elem, "dyntype")
        elif tag == "position":
            gain = list(out["gainprm"].value)
            bias = list(out["biasprm"].value)
            kp = out["kp"].value if "kp" in elem.attrib else gain[0]
            gain[0] = kp
            bias[1] = -kp
            if "kv" in elem.attrib:
                if out["kv"].value < 0:
                    self.fail(elem, "kv cannot be negative", "kv")
                bias[2] = -out["kv"].value
            if "dampratio" in elem.attrib:
                bias[2] = out["dampratio"].value  # MuJoCo stores dampratio as a positive bias[2]
            if "timeconst" in elem.attrib and out["timeconst"].value > 0:
                out["dyntype"] = _V("filterexact", elem, "timeconst")
            out["gainprm"] = _V(tuple(gain), elem, "gainprm")
            out["biasprm"] = _V(tuple(bias), elem, "biasprm")
            out["gaintype"] = _V("fixed", elem, "gaintype")
            out["biastype"] = _V("affine", elem, "biastype")
        return out

    def read_actuator(self, elem: _Elem) -> None:
        tag = elem.tag
        if tag in _ACT_UNSUPPORTED:
            self.fail(elem, f"<{tag}> actuators are not supported (motor, position and simple general "
                            "only)")
        if tag not in _ACT_TABLES:
            self.fail(elem, f"unknown element <{tag}> in <actuator>")
        cls = self.lookup_class(elem, {}, None)
        rec = self.actuator_op(elem, cls.actuator, in_default=False)
        if "_unsupported" in rec:
            v = rec["_unsupported"]
            self.fail(v.elem, f"<{v.value}> defaults are not supported (used by {elem.label()} at line "
                              f"{elem.line})")
        self.check_policies(rec, _ACT_TABLES[tag], elem)
        # classify the general actuator: only motor-like and position-like ones are modelled
        gain, bias = rec["gainprm"].value, rec["biasprm"].value
        for key, ok in (("dyntype", "none"), ("gaintype", "fixed")):
            if rec[key].value != ok:
                self.fail_v(rec[key], f"{key}='{rec[key].value}' is not supported (only '{ok}')", elem)
        btype = rec["biastype"].value
        if btype == "none":
            if gain[0] != 1:
                self.fail_v(rec["gainprm"], f"a motor-like actuator must have gain 1 (got {gain[0]:g}); "
                                            "use gear to scale", elem)
            act_type, kp, kv = _m.ACT_MOTOR, 0.0, 0.0
        elif btype == "affine":
            if bias[0] != 0 or bias[1] != -gain[0] or bias[2] > 0:
                self.fail_v(rec["biasprm"], f"biasprm {bias[0]:g} {bias[1]:g} {bias[2]:g} with gain "
                                            f"{gain[0]:g} is not a position servo (need 0 -kp -kv)",
                            elem)
            act_type, kp, kv = _m.ACT_POSITION, float(gain[0]), float(-bias[2])
        else:
            self.fail_v(rec["biastype"], f"biastype='{btype}' is not supported", elem)
        # transmission
        if "joint" not in rec:
            self.fail(elem, "a joint is required (only joint transmissions are supported)", "joint")
        jname = rec["joint"].value
        dof = -1
        for b in self.bodies:
            for j in b.joints:
                if j.name == jname:
                    if j.type not in (_m.JOINT_HINGE, _m.JOINT_SLIDE):
                        self.fail(elem, f"joint {jname!r} is a {_m.JOINT_TYPE_NAMES[j.type]} joint; "
                                        "actuators are supported on hinge and slide joints only", "joint")
                    dof = self.dof_of(j)
        if dof < 0:
            self.fail(elem, f"no joint named {jname!r}", "joint")
        ctrllimited = self.resolve_limit(rec["ctrllimited"], rec["ctrlrange"], (0.0, 0.0), elem, "ctrl")
        cr = rec["ctrlrange"].value
        if ctrllimited and cr[0] >= cr[1]:
            self.fail_v(rec["ctrlrange"], f"invalid control range {cr[0]:g} {cr[1]:g}", elem)
        forcelimited = self.resolve_limit(rec["forcelimited"], rec["forcerange"], (0.0, 0.0), elem,
                                          "force")
        fr = rec["forcerange"].value
        if forcelimited and fr[0] >= fr[1]:
            self.fail_v(rec["forcerange"], f"invalid force range {fr[0]:g} {fr[1]:g}", elem)
        name = rec["name"].value if "name" in rec else ""
        if name:
            for other in self.actuators:
                if other["name"] == name:
                    self.fail(elem, f"duplicate actuator name {name!r} (first at line "
                                    f"{other['elem'].line})", "name")
        self.actuators.append(dict(elem=elem, name=name, type=act_type, dof=dof,
                                   gear=float(rec["gear"].value[0]), ctrllimited=ctrllimited,
                                   ctrlrange=cr, forcelimited=forcelimited, forcerange=fr, kp=kp, kv=kv))

    def dof_of(self, joint: _Joint) -> int:
        dof = 0
        for b in self.bodies:
            for j in b.joints:
                if j is joint:
                    return dof
                dof += _m.JOINT_NV[j.type]
        return -1

    # ---- output --------------------------------------------------------------------------------
    def build(self) -> _m.Model:
        def xyzw(q):
            return np.array([q[1], q[2], q[3], q[0]], float)

        bodies = self.bodies
        nb = len(bodies)
        joints = [j for b in bodies for j in b.joints]
        nj = len(joints)
        jnt_body, jnt_qadr, jnt_dadr, dof_jnt, dof_body, dof_damp, dof_arm, qpos0 = [], [], [], [], [], [], [], []
        body_jadr = np.full(nb, nj, np.int32)
        body_jnum = np.zeros(nb, np.int32)
        body_dadr = np.zeros(nb, np.int32)
        body_dnum = np.zeros(nb, np.int32)
        ji = 0
        for bi, b in enumerate(bodies):
            body_dadr[bi] = len(dof_jnt)
            if b.joints:
                body_jadr[bi] = ji
            body_jnum[bi] = len(b.joints)
            for j in b.joints:
                jnt_body.append(bi)
                jnt_qadr.append(len(qpos0))
                jnt_dadr.append(len(dof_jnt))
                if j.type == _m.JOINT_FREE:
                    qpos0 += list(b.pos) + list(xyzw(b.quat))
                elif j.type == _m.JOINT_BALL:
                    qpos0 += [0.0, 0.0, 0.0, 1.0]
                else:
                    qpos0.append(0.0)  # ref is always 0
                for _ in range(_m.JOINT_NV[j.type]):
                    dof_jnt.append(ji)
                    dof_body.append(bi)
                    dof_damp.append(j.damping)
                    dof_arm.append(j.armature)
                ji += 1
            body_dnum[bi] = len(dof_jnt) - body_dadr[bi]
        nv = len(dof_jnt)
        for bi in range(nb):
            if body_dnum[bi] == 0:
                body_dadr[bi] = nv  # mirrors body_jnt_adr: "none" is the array length
        geoms = self.all_geoms()
        geom_body = [-1] * len(self.world_geoms) + [bi for bi, b in enumerate(bodies) for _ in b.geoms]
        acts = self.actuators
        excl = sorted(self.excludes)  # MuJoCo sorts excludes by (body1, body2) signature
        f3 = lambda rows: np.array(rows, float).reshape(-1, 3)  # noqa: E731
        f4 = lambda rows: np.array(rows, float).reshape(-1, 4)  # noqa: E731
        f2 = lambda rows: np.array(rows, float).reshape(-1, 2)  # noqa: E731
        i32 = lambda rows: np.array(rows, np.int32).reshape(-1)  # noqa: E731
        model = _m.Model(
            name=self.model_name, source=self.source,
            timestep=float(self.timestep), gravity=np.array(self.gravity, float),
            body_name=[b.name for b in bodies],
            body_parent=i32([b.parent for b in bodies]),
            body_offset_pos=f3([b.pos for b in bodies]),
            body_offset_quat=f4([xyzw(b.quat) for b in bodies]),
            body_mass=np.array([b.mass for b in bodies], float),
            body_ipos=f3([b.ipos for b in bodies]),
            body_iquat=f4([xyzw(b.iquat) for b in bodies]),
            body_inertia=f3([b.inertia for b in bodies]),
            body_jnt_adr=body_jadr, body_jnt_num=body_jnum,
            body_dof_adr=body_dadr, body_dof_num=body_dnum,
            jnt_name=[j.name for j in joints],
            jnt_type=i32([j.type for j in joints]),
            jnt_body=i32(jnt_body), jnt_qpos_adr=i32(jnt_qadr), jnt_dof_adr=i32(jnt_dadr),
            jnt_pos=f3([j.pos for j in joints]), jnt_axis=f3([j.axis for j in joints]),
            jnt_limited=np.array([j.limited for j in joints], bool).reshape(-1),
            jnt_range=f2([j.range for j in joints]),
            jnt_stiffness=np.array([j.stiffness for j in joints], float),
            jnt_springref=np.array([j.springref for j in joints], float),
            dof_jnt=i32(dof_jnt), dof_body=i32(dof_body),
            dof_damping=np.array(dof_damp, float), dof_armature=np.array(dof_arm, float),
            qpos0=np.array(qpos0, float),
            geom_name=[gm.name for gm in geoms],
            geom_type=i32([gm.type for gm in geoms]),
            geom_body=i32(geom_body),
            geom_pos=f3([gm.pos for gm in geoms]),
            geom_quat=f4([xyzw(gm.quat) for gm in geoms]),
            geom_size=f3([gm.size for gm in geoms]),
            geom_friction=f3([gm.friction for gm in geoms]),
            geom_contype=i32([gm.contype for gm in geoms]),
            geom_conaffinity=i32([gm.conaffinity for gm in geoms]),
            geom_rgba=f4([gm.rgba for gm in geoms]),
            actuator_name=[a["name"] for a in acts],
            actuator_type=i32([a["type"] for a in acts]),
            actuator_dof=i32([a["dof"] for a in acts]),
            actuator_gear=np.array([a["gear"] for a in acts], float),
            actuator_ctrllimited=np.array([a["ctrllimited"] for a in acts], bool).reshape(-1),
            actuator_ctrlrange=f2([a["ctrlrange"] for a in acts]),
            actuator_forcelimited=np.array([a["forcelimited"] for a in acts], bool).reshape(-1),
            actuator_forcerange=f2([a["forcerange"] for a in acts]),
            actuator_kp=np.array([a["kp"] for a in acts], float),
            actuator_kv=np.array([a["kv"] for a in acts], float),
            exclude_pairs=np.array(excl, np.int32).reshape(-1, 2),
        )
        model.validate()
        return model


# ------------------------------------------------------------------------------------------------
# public API
# ------------------------------------------------------------------------------------------------


def load_mjcf_string(text: str | bytes, source: str = "<string>", base_dir: str | None = None) -> _m.Model:
    """Parse MJCF text into a :class:`Model`. `source` names the text in error messages;
    `base_dir` is where relative file references would resolve (none are supported yet)."""
    root = _parse_xml(text, source)
    return _Loader(source, base_dir).load(root)


def load_mjcf(path: str | os.PathLike) -> _m.Model:
    """Load an MJCF file into a :class:`Model`; errors name ``path:line``."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as exc:
        raise MJCFError(f"{path}: cannot read MJCF file: {exc.strerror}") from None
    return load_mjcf_string(data, source=path, base_dir=os.path.dirname(os.path.abspath(path)))
