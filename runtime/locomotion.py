"""Feet and references of a walking robot, shared by every stack (beside `gait.py`).

Swing feet follow Bézier curves from their lift-off point to the Raibert foothold: smoothstep
in x, y (cubic Bézier 0, 0, 1, 1) and a quartic bump of SWING_HEIGHT in z, both with zero
velocity at the ends. `horizon_reference` is the MPC's reference, the one place it is built:

    p_k = anchor + k Δt v,  v_k = v,  ξ_k = log(R_nowᵀ R_z(ψ + k Δt ω_z)),  ω_k = R_nowᵀ (0, 0, ω_z)

for k = 1 … N (positions [m], velocities [m/s], ξ the SRB's rotation-error coordinates).
"""

from __future__ import annotations

import numpy as np

from .gait import Gait, foot_horizon
from .srb import log_so3, rot_z

SWING_HEIGHT = 0.08  # [m]


def bezier_swing(p0, p1, s, T):
    """Position, velocity, acceleration along the swing at phase s ∈ [0, 1] of duration T."""
    s = min(max(s, 0.0), 1.0)
    b, db, ddb = 3 * s**2 - 2 * s**3, (6 * s - 6 * s**2) / T, (6 - 12 * s) / T**2
    z, dz, ddz = (16 * SWING_HEIGHT * s**2 * (1 - s) ** 2,
                  32 * SWING_HEIGHT * s * (1 - s) * (1 - 2 * s) / T,
                  32 * SWING_HEIGHT * (1 - 6 * s + 6 * s**2) / T**2)
    d = p1 - p0
    pos = p0 + d * b
    pos[2] += z
    vel = d * db
    vel[2] += dz
    acc = d * ddb
    acc[2] += ddz
    return pos, vel, acc


class Legs:
    """One robot's feet: lift-off points, Raibert footholds, swing targets, the MPC's foot horizon."""

    def __init__(self, gait: Gait, nominal: np.ndarray):
        self.gait, self.nominal = gait, nominal
        self._lift = np.zeros((4, 3))
        self.contact = np.ones(4)
        self.footholds = np.zeros((4, 3))

    def update(self, t, feet_now, com, com_vel, v_ref, yaw, com_error) -> np.ndarray:
        """Contacts at t; records lift-off points and this tick's footholds."""
        contact = self.gait.contact(t)
        lifted = (contact == 0) & (self.contact > 0)
        self._lift[lifted] = feet_now[lifted]
        self.contact = contact
        self.footholds = self.gait.footholds(t, com, com_vel, v_ref, yaw, self.nominal, com_error)
        return contact

    def horizon(self, t: float, dt: float, n: int, feet_now: np.ndarray):
        """(n, 12) feet and (n, 4) contacts: stance feet stay, landing feet use their footholds."""
        return foot_horizon(self.gait, t, dt, n, feet_now, self.contact == 0, self.footholds)

    def swing_targets(self, t: float):
        """(4, 3) position, velocity, acceleration targets of the swing feet (zeros for stance)."""
        pos, vel, acc = np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((4, 3))
        duty = self.gait.duty
        swing_time = (1 - duty) * self.gait.period
        phase = self.gait.phase(t)
        for leg in np.flatnonzero(self.contact == 0):
            s = (phase[leg] - duty) / (1 - duty)
            pos[leg], vel[leg], acc[leg] = bezier_swing(self._lift[leg], self.footholds[leg], s, swing_time)
        return pos, vel, acc


def horizon_reference(x_des: np.ndarray, agent: int, anchor, v, R_now: np.ndarray, dt: float,
                      yaw: float = 0.0, wz: float = 0.0) -> None:
    """Fill agent's 12 columns of the (N, 12·n) reference in place (see the module docstring)."""
    N = x_des.shape[0]
    block = x_des[:, 12 * agent:12 * agent + 12]
    tk = dt * np.arange(1, N + 1)
    block[:, 0:3] = np.asarray(anchor) + np.outer(tk, v)
    block[:, 3:6] = v
    if wz == 0.0:
        block[:, 6:9] = log_so3(R_now.T @ rot_z(yaw))
    else:
        for k in range(N):
            block[k, 6:9] = log_so3(R_now.T @ rot_z(yaw + wz * tk[k]))
    block[:, 9:12] = R_now.T @ np.array([0.0, 0.0, wz])


def com_acceleration(forces: np.ndarray, mass: float, gravity: float, external=None) -> np.ndarray:
    """c̈ [m/s²] that the MPC's foot forces (and a known external force [N]) imply for one robot."""
    a = forces.reshape(4, 3).sum(axis=0)
    if external is not None:
        a = a + external
    a = a / mass
    a[2] -= gravity
    return a
