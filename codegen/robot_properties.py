"""A robot's quantities for the SRB model, computed from its URDF with Pinocchio at the standing pose.

mass: total mass [kg]; inertia: centroidal rotational inertia at the standing pose, in the
trunk frame [kg m²]; com_in_base: COM relative to the `base` frame [m]; feet_from_com: the
standing foot positions relative to the COM in the trunk frame [m] (Raibert footholds are
offsets from these).
"""

from __future__ import annotations

import hashlib

import numpy as np
import pinocchio as pin

from safecoop.models import robot as robots


def standing_configuration(model: pin.Model, robot: robots.Robot) -> np.ndarray:
    q = pin.neutral(model)
    for leg in robots.LEGS:
        for part, angle in robot.standing_joints.items():
            q[model.joints[model.getJointId(f"{leg}_{part}_joint")].idx_q] = angle
    return q


def srb_properties(robot: robots.Robot) -> dict:
    path = robot.urdf
    model = pin.buildModelFromXML(robots.clean_urdf(robot), pin.JointModelFreeFlyer())
    data = model.createData()
    q = standing_configuration(model, robot)
    pin.ccrba(model, data, q, np.zeros(model.nv))
    com = pin.centerOfMass(model, data, q)
    pin.framesForwardKinematics(model, data, q)
    feet = [data.oMf[model.getFrameId(f"{leg}_foot")].translation - com for leg in robots.LEGS]
    inertia = data.Ig.inertia  # about the COM, base axes (base = world at the neutral pose)
    return {
        "urdf": str(path.name),
        "urdf_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "mass": float(data.Ig.mass),
        "inertia": [[round(float(v), 12) for v in row] for row in inertia],
        "com_in_base": [round(float(v), 12) for v in com],
        "feet_from_com": [[round(float(v), 12) for v in p] for p in feet],
        "standing_joints": robot.standing_joints,
        "pinocchio": pin.__version__,
    }
