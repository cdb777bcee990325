"""The Unitree A1 as shipped by `example-robot-data` (located through the package, stdlib only).

Numbers that need kinematics (SRB mass and inertia, nominal foot positions) are computed from
this URDF with Pinocchio at generation time (`codegen/a1_properties.py`) and read by the
runtime from `generated/manifest.json`.
"""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

from .errors import SafecoopError

URDF_IN_PACKAGE = "robots/a1_description/urdf/a1.urdf"
LEGS = ("FL", "FR", "RL", "RR")  # the URDF's and the model's leg order
STANDING_JOINTS = {"hip": 0.0, "thigh": 0.9, "calf": -1.8}  # [rad], trunk ≈ 0.25 m above feet
NOMINAL_HEIGHT = 0.26  # trunk height during locomotion (paper Sec. V) [m]
PAPER_MASS = 12.45  # [kg], paper Sec. V; the URDF says 13.741 kg
TORQUE_LIMIT = 33.5  # [N m], URDF effort
FOOT_RADIUS = 0.02  # [m], the URDF's collision sphere: foot points stand this high in stance
START_HEIGHT = 0.27  # base height every run starts at, feet just touching [m]
FALL_HEIGHT = 0.15  # a base below this height has fallen [m]
ROD_MOUNT = (0.0, 0.0, 0.05)  # rod mount on the trunk, trunk frame [m] (scene and SRB model)
# The leg actuators beyond the URDF's links (the MuJoCo scene models them, the whole-body QP
# compensates armature and damping): the rotor's inertia reflected through the 9.1:1 gearbox
# is 3–5× a calf's own inertia about its joint, so a swing leg planned without it lags ≈25 ms.
JOINT_ARMATURE = 0.01  # [kg m²], reflected rotor inertia (≈1.1e-4 kg m² × 9.1² gear ratio)
JOINT_DAMPING = 0.1  # [N m s/rad], viscous loss in the gearbox
JOINT_FRICTIONLOSS = 0.1  # [N m], dry friction of the gearbox


def urdf_path() -> Path:
    """Path of a1.urdf inside the installed example-robot-data distribution."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        raise SafecoopError("example-robot-data is not installed: pip install example-robot-data") from None
    for file in dist.files or []:
        if str(file).endswith(URDF_IN_PACKAGE):
            path = Path(dist.locate_file(file))
            if path.exists():
                return path
    raise SafecoopError(f"example-robot-data {dist.version} has no {URDF_IN_PACKAGE}")
