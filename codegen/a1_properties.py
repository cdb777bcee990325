"""A1 quantities for the SRB model, computed from the URDF with Pinocchio at a standing pose.

mass: total mass [kg]; inertia: centroidal rotational inertia at the standing pose, in the
trunk frame [kg m²]; com_in_base: COM relative to the `base` frame [m]; feet_from_com: the
standing foot positions relative to the COM in the trunk frame [m] (Raibert footholds are
offsets from these).
"""

from __future__ import annotations

import hashlib

import numpy as np
import pinocchio as pin

from safecoop.models import a1


def standing_configuration(model: pin.Model) -> np.ndarray:
    q = pin.neutral(model)
    for leg in a1.LEGS:
        for part, angle in a1.STANDING_JOINTS.items():
            q[model.joints[model.getJointId(f"{leg}_{part}_joint")].idx_q] = angle
    return q


def srb_properties() -> dict:
    path = a1.urdf_path()
    model = pin.buildModelFromUrdf(str(path), pin.JointModelFreeFlyer())
    data = model.createData()
    q = standing_configuration(model)
    pin.ccrba(model, data, q, np.zeros(model.nv))
    com = pin.centerOfMass(model, data, q)
    pin.framesForwardKinematics(model, data, q)
    feet = [data.oMf[model.getFrameId(f"{leg}_foot")].translation - com for leg in a1.LEGS]
    inertia = data.Ig.inertia  # about the COM, base axes (base = world at the neutral pose)
    return {
        "urdf": str(path.name),
        "urdf_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "mass": float(data.Ig.mass),
        "inertia": [[round(float(v), 12) for v in row] for row in inertia],
        "com_in_base": [round(float(v), 12) for v in com],
        "feet_from_com": [[round(float(v), 12) for v in p] for p in feet],
        "standing_joints": a1.STANDING_JOINTS,
    }


def urdf_identity() -> dict:
    """What the full-order model was built from (hashed into its library)."""
    path = a1.urdf_path()
    return {"urdf": path.name, "urdf_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
            "pinocchio": pin.__version__}
