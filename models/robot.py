"""A quadruped described by its URDF plus a few overrides: `models/robots/<name>.toml`.

Everything the URDF says is read from it (numpy + stdlib XML, no Pinocchio): the joint order
(legs FL, FR, RL, RR × hip, thigh, calf, the names every Unitree-style URDF uses), the torque
limit of each joint (`<limit effort>`), the foot ball's radius (the foot link's collision
sphere), the link the legs hang from (the trunk), and the standing height: forward kinematics
of the URDF's joint origins at the standing pose puts the lowest foot centre h_s below the
base, so

    start_height   = ⌈h_s + r_foot⌉ (to the cm)   base height every run starts at, feet touching [m]
    nominal_height = start_height − 0.01          trunk height while walking [m]
    fall_height    = 0.58 · nominal_height         (to the cm) a base below this has fallen [m]

(these rules give the A1's hand-set 0.27 / 0.26 / 0.15 m). A robot file holds what the URDF is
silent on, and may override any derived value:

    urdf = "robots/go2_description/urdf/go2.urdf"   # inside example-robot-data, or a path
    foot_radius = 0.022           # [m], only where the foot has no collision sphere
    standing_joints = { hip = 0.0, thigh = 0.9, calf = -1.8 }   # [rad] (default)
    rod_mount = [0.0, 0.0, 0.05]  # [m], trunk frame (default)
    joint_armature = 0.01         # [kg m²] reflected rotor inertia (default: the A1's)
    joint_damping = 0.1           # [N m s/rad] (default)
    joint_frictionloss = 0.1      # [N m] (default)

Masses, inertias and the centroidal quantities need Pinocchio and are computed at generation
time (`codegen/robot_properties.py`, stored in `generated/manifest.json`).
"""

from __future__ import annotations

import functools
import importlib.metadata
import math
import re
import tomllib
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError, SafecoopError

ROBOT_DIR = Path(__file__).resolve().parent / "robots"
NAME = re.compile(r"[a-z][a-z0-9_]*")  # a robot's name is part of C identifiers
LEGS = ("FL", "FR", "RL", "RR")  # the URDF's and the models' leg order
PARTS = ("hip", "thigh", "calf")
JOINTS = tuple(f"{leg}_{part}_joint" for leg in LEGS for part in PARTS)  # model order
DEFAULT_STANDING = {"hip": 0.0, "thigh": 0.9, "calf": -1.8}  # [rad]
DEFAULTS = {"rod_mount": (0.0, 0.0, 0.05), "joint_armature": 0.01, "joint_damping": 0.1,
            "joint_frictionloss": 0.1}
KEYS = {"urdf", "foot_radius", "standing_joints", "rod_mount", "joint_armature", "joint_damping",
        "joint_frictionloss", "start_height", "nominal_height", "fall_height", "description"}


@dataclass(frozen=True)
class Robot:
    """One quadruped's constants (SI units; joint vectors in `JOINTS` order)."""

    name: str
    urdf: Path
    trunk: str  # the link the hips hang from (IMU and rod mount live on it)
    torque_limits: tuple  # 12 × [N m], the URDF's effort limits
    foot_radius: float  # [m]: stance foot points stand this high
    standing_joints: dict  # {"hip", "thigh", "calf"} [rad]
    start_height: float  # [m]
    nominal_height: float  # [m]
    fall_height: float  # [m]
    rod_mount: tuple  # [m], trunk frame (scene and SRB model)
    joint_armature: float  # [kg m²]
    joint_damping: float  # [N m s/rad]
    joint_frictionloss: float  # [N m]

    @property
    def torque_limit_array(self) -> np.ndarray:
        return np.array(self.torque_limits)

    @property
    def standing_joint_array(self) -> np.ndarray:
        return np.tile([self.standing_joints[p] for p in PARTS], 4)

    @property
    def library(self) -> str:
        """Name of its generated full-order library."""
        return f"safecoop_{self.name}"


def available() -> list[str]:
    return sorted(p.stem for p in ROBOT_DIR.glob("*.toml"))


def _package_file(relative: str) -> Path | None:
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        raise SafecoopError("example-robot-data is not installed: pip install example-robot-data") from None
    for file in dist.files or []:
        if str(file).endswith(relative):
            path = Path(dist.locate_file(file))
            if path.exists():
                return path
    return None


def _origin(element) -> np.ndarray:
    """4×4 transform of a URDF `<origin xyz rpy>` (fixed-axis roll, pitch, yaw)."""
    o = element.find("origin")
    xyz = [float(v) for v in (o.get("xyz", "0 0 0") if o is not None else "0 0 0").split()]
    r, p, y = [float(v) for v in (o.get("rpy", "0 0 0") if o is not None else "0 0 0").split()]
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    T = np.eye(4)
    T[:3, :3] = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                 [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                 [-sp, cp * sr, cp * cr]]
    T[:3, 3] = xyz
    return T


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """4×4 rotation about a unit axis (Rodrigues)."""
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    return T


class Urdf:
    """The parts of a URDF this project reads: joints (parent, child, origin, axis, limits) and
    links' collision spheres."""

    def __init__(self, path: Path):
        try:
            root = ET.parse(path).getroot()
        except (OSError, ET.ParseError) as exc:
            raise InputError(str(path), None, f"cannot read the URDF ({exc})") from None
        self.path = path
        self.joints = {j.get("name"): j for j in root.findall("joint")}
        self.links = {l.get("name"): l for l in root.findall("link")}
        self.parent_joint = {j.find("child").get("link"): j for j in self.joints.values()}
        children = {j.find("child").get("link") for j in self.joints.values()}
        roots = [name for name in self.links if name not in children]
        if len(roots) != 1:
            raise InputError(str(path), None, f"expected one root link, found {roots}")
        self.root = roots[0]

    def joint(self, name: str):
        if name not in self.joints:
            raise InputError(str(self.path), name, "no such joint (expected FL/FR/RL/RR × hip/thigh/calf)")
        return self.joints[name]

    def effort(self, name: str) -> float:
        limit = self.joint(name).find("limit")
        if limit is None or limit.get("effort") is None:
            raise InputError(str(self.path), name, "the joint has no <limit effort=…>")
        return float(limit.get("effort"))

    def foot_link(self, leg: str) -> str:
        """The link below the calf: the foot (its frame is the ball's centre)."""
        calf = self.joint(f"{leg}_calf_joint").find("child").get("link")
        feet = [j.find("child").get("link") for j in self.joints.values()
                if j.find("parent").get("link") == calf and j.get("type") == "fixed"
                and j.find("child").get("link").endswith("foot")]
        if len(feet) != 1:
            raise InputError(str(self.path), f"{leg}_foot", "expected one fixed foot link below the calf")
        return feet[0]

    def sphere_radius(self, link: str) -> float | None:
        for collision in self.links[link].findall("collision"):
            sphere = collision.find("geometry/sphere")
            if sphere is not None:
                return float(sphere.get("radius"))
        return None

    def link_in_root(self, link: str, angles: dict[str, float]) -> np.ndarray:
        """4×4 pose of `link` in the root link's frame at joint angles (by joint name; 0 if absent)."""
        T = np.eye(4)
        while link != self.root:
            j = self.parent_joint[link]
            step = _origin(j)
            if j.get("type") in ("revolute", "continuous"):
                axis = np.array([float(v) for v in j.find("axis").get("xyz").split()])
                step = step @ _axis_rotation(axis, angles.get(j.get("name"), 0.0))
            T = step @ T
            link = j.find("parent").get("link")
        return T


def _number(source: str, key: str, value, low: float = 0.0) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < low:
        raise InputError(source, key, f"must be a number ≥ {low}, got {value!r}")
    return float(value)


def _ceil_cm(x: float) -> float:
    return math.ceil(round(x * 100, 6)) / 100


@functools.cache
def load(name: str = "a1") -> Robot:
    """The robot `name` (a file of `models/robots/`)."""
    path = ROBOT_DIR / f"{name}.toml"
    if not (NAME.fullmatch(name) and path.exists()):
        raise InputError("--robot", None, f"{name!r} is not allowed: one of {', '.join(available())}")
    return from_file(path)


def from_file(path: Path) -> Robot:
    """A robot file (`models/robots/<name>.toml` layout, module docstring); its name is the stem."""
    path = Path(path)
    name = path.stem
    source = str(path)
    if not NAME.fullmatch(name):
        raise InputError(source, None, f"robot name {name!r} (the file's stem) must match "
                         f"{NAME.pattern}: it names the generated C functions")
    try:
        return _from_file(path, name, source)
    except (AttributeError, KeyError, TypeError, ValueError) as exc:  # a URDF missing a tag or a number
        raise InputError(source, "urdf", f"the URDF is malformed ({type(exc).__name__}: {exc})") from None


def _from_file(path: Path, name: str, source: str) -> Robot:
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise InputError(source, None, f"not valid TOML ({exc})") from None
    unknown = set(data) - KEYS
    if unknown:
        raise InputError(source, sorted(unknown)[0], f"unknown key; allowed: {', '.join(sorted(KEYS))}")
    if not isinstance(data.get("urdf"), str):
        raise InputError(source, "urdf", "required: a path inside example-robot-data or a file")
    urdf_path = Path(data["urdf"]).expanduser()
    if not urdf_path.is_absolute():
        urdf_path = (path.parent / urdf_path) if (path.parent / urdf_path).exists() else _package_file(data["urdf"])
    if urdf_path is None or not urdf_path.is_file():
        raise InputError(source, "urdf", f"{data['urdf']!r}: no such file (absolute, beside the robot "
                         "file, or inside example-robot-data)")
    urdf = Urdf(urdf_path)

    standing = dict(DEFAULT_STANDING)
    given = data.get("standing_joints", {})
    if not isinstance(given, dict) or set(given) - set(PARTS):
        raise InputError(source, "standing_joints", f"a table with keys among {PARTS}, got {given!r}")
    standing.update({k: _number(source, f"standing_joints.{k}", v, -math.pi) for k, v in given.items()})

    foot_radius = data.get("foot_radius")
    if foot_radius is None:
        radii = {urdf.sphere_radius(urdf.foot_link(leg)) for leg in LEGS}
        if None in radii or len(radii) != 1:
            raise InputError(source, "foot_radius", f"{urdf_path.name}'s feet have no (common) collision "
                             "sphere: set foot_radius [m]")
        foot_radius = radii.pop()
    foot_radius = _number(source, "foot_radius", foot_radius)

    trunks = {urdf.joint(f"{leg}_hip_joint").find("parent").get("link") for leg in LEGS}
    if len(trunks) != 1:
        raise InputError(str(urdf_path), "hip joints", f"hips hang from several links {sorted(trunks)}")
    angles = {f"{leg}_{part}_joint": standing[part] for leg in LEGS for part in PARTS}
    foot_depth = -min(urdf.link_in_root(urdf.foot_link(leg), angles)[2, 3] for leg in LEGS)
    start = _number(source, "start_height", data.get("start_height", _ceil_cm(foot_depth + foot_radius)))
    nominal = _number(source, "nominal_height", data.get("nominal_height", round(start - 0.01, 6)))
    fall = _number(source, "fall_height", data.get("fall_height", round(0.58 * nominal, 2)))
    if not fall < nominal <= start:
        raise InputError(source, "nominal_height", f"need fall < nominal ≤ start, got {fall}, {nominal}, {start}")

    mount = data.get("rod_mount", DEFAULTS["rod_mount"])
    if not (isinstance(mount, (list, tuple)) and len(mount) == 3):
        raise InputError(source, "rod_mount", f"three numbers [m], got {mount!r}")
    mount = tuple(_number(source, "rod_mount", v, -1.0) for v in mount)
    return Robot(
        name=name, urdf=urdf_path, trunk=trunks.pop(),
        torque_limits=tuple(urdf.effort(j) for j in JOINTS), foot_radius=foot_radius,
        standing_joints=standing, start_height=start, nominal_height=nominal, fall_height=fall,
        rod_mount=mount,
        **{k: _number(source, k, data.get(k, DEFAULTS[k]))
           for k in ("joint_armature", "joint_damping", "joint_frictionloss")})


def rod_mounts(team: list[Robot]) -> tuple:
    """The rod's mount on each robot of a team (trunk frames [m]): each robot's `rod_mount`,
    with the posts of the shorter robots raised so that every mount is at the same height
    standing (start_height + b_z equal; also while walking when the robots' start − nominal
    gaps agree, as the derived heights' do), which keeps the rod level: the planner is planar,
    and a 2 cm step between the mounts would shorten the rod's planar length by 0.2 mm, eight
    times the planner's rod band."""
    top = max(r.start_height + r.rod_mount[2] for r in team)
    return tuple((r.rod_mount[0], r.rod_mount[1], round(top - r.start_height, 9)) for r in team)


def clean_urdf(robot: Robot) -> str:
    """The robot's URDF as the models and the simulator load it (Pinocchio and MuJoCo read the
    same text): no visuals and no mesh collisions (neither is needed, and mesh files need
    package paths), a sphere of the robot's foot radius on each foot, and the inertias of
    negligible dummy links (Go1's 1 µg `base`, whose 1e-6 kg m² off-diagonals make it
    indefinite, which MuJoCo rejects) made diagonal."""
    root = ET.parse(robot.urdf).getroot()
    urdf = Urdf(robot.urdf)
    feet = {urdf.foot_link(leg) for leg in LEGS}
    for link in root.findall("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
        for collision in link.findall("collision"):
            if collision.find("geometry/mesh") is not None or link.get("name") in feet:
                link.remove(collision)
        if link.get("name") in feet:
            collision = ET.SubElement(link, "collision")
            ET.SubElement(ET.SubElement(collision, "geometry"), "sphere", radius=repr(robot.foot_radius))
        inertia = link.find("inertial/inertia")
        mass = link.find("inertial/mass")
        if inertia is not None and mass is not None and float(mass.get("value")) < 1e-3:
            for key in ("ixy", "ixz", "iyz"):
                inertia.set(key, "0")
    return ET.tostring(root, encoding="unicode")
