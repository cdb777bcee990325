"""Trot contact schedule and Raibert footholds (shared by the MPC and the whole-body layer).

Leg order FL, FR, RL, RR. Each leg's phase φ_ℓ(t) = (t/T + o_ℓ) mod 1 with period T [s] and
offsets o = (0, ½, ½, 0) (diagonal pairs together); a leg is in stance while φ_ℓ < duty
factor D, in swing otherwise, and touches down when φ_ℓ wraps to 0.

Raibert's heuristic places a swing foot at touchdown time t_td at

    r_td = c(t_td) + R_z(ψ) r_nom + (T_st / 2) v + k_v (v − v_des),     T_st = D·T

with the COM predicted as c(t_td) = c + v_des (t_td − t) [m], r_nom the standing foot offset
from the COM in the trunk frame [m], v the COM velocity [m/s] and feedback gain k_v [s];
the foot is placed on the ground (z = 0). Optionally a position term k_p (c − c_des) is added:
with a 30 ms MPC horizon and trot, a diagonal pair cannot push the COM across its support
line without rotating the body, so the MPC alone leaves position errors across that line
(measured: a 5 cm antisymmetric offset of the pair never decays); placing the feet slightly
behind an error (k_p = 0.15) lets gravity remove it in ≈1 s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TROT_OFFSETS = (0.0, 0.5, 0.5, 0.0)


@dataclass(frozen=True)
class Gait:
    period: float = 0.3  # [s]
    duty: float = 0.5  # stance fraction [-]
    offsets: tuple = TROT_OFFSETS
    raibert_gain: float = 0.03  # k_v [s]
    position_gain: float = 0.15  # k_p [-]: foothold shift per metre of COM position error

    def __post_init__(self):
        if not (self.period > 0 and 0 < self.duty <= 1):
            raise ValueError(f"gait needs period > 0 and duty in (0, 1], got {self.period}, {self.duty}")

    @property
    def stance_time(self) -> float:
        return self.duty * self.period

    def phase(self, t: float) -> np.ndarray:
        return (t / self.period + np.asarray(self.offsets)) % 1.0

    def contact(self, t: float) -> np.ndarray:
        """1.0 for stance legs, 0.0 for swing legs at time t."""
        return (self.phase(t) < self.duty).astype(float)

    def schedule(self, t0: float, dt: float, n: int) -> np.ndarray:
        """(n, 4) contact flags at t0, t0 + dt, …"""
        t = t0 + dt * np.arange(n)[:, None]
        return (((t / self.period + np.asarray(self.offsets)) % 1.0) < self.duty).astype(float)

    def time_to_touchdown(self, t: float) -> np.ndarray:
        """Per leg, time until its next touchdown [s] (for stance legs: the one after this stance)."""
        return (1.0 - self.phase(t)) * self.period

    def footholds(self, t: float, com: np.ndarray, v: np.ndarray, v_des: np.ndarray,
                  yaw: float, nominal: np.ndarray, com_error=None, lean=None) -> np.ndarray:
        """(4, 3) Raibert footholds of each leg's next touchdown [m]; `com_error` = c − c_des,
        `lean` an extra horizontal offset [m] (against a sustained external force)."""
        c, s = np.cos(yaw), np.sin(yaw)
        offsets = nominal[:, :2] @ np.array([[c, s], [-s, c]])  # rows of R_z(ψ) r_nom
        t_td = self.time_to_touchdown(t)[:, None]
        xy = (com[:2] + v_des[:2] * t_td + offsets + 0.5 * self.stance_time * v[:2]
              + self.raibert_gain * (v[:2] - v_des[:2]))
        if com_error is not None:
            xy = xy + self.position_gain * np.asarray(com_error)[:2]
        if lean is not None:
            xy = xy + np.asarray(lean)[:2]
        return np.column_stack([xy, np.zeros(4)])


def foot_horizon(gait: Gait, t: float, dt: float, n: int, feet_now: np.ndarray,
                 in_air: np.ndarray, footholds: np.ndarray):
    """(n, 12) foot positions and (n, 4) contacts over the MPC's horizon: feet on the ground
    stay where they are; a foot in the air now uses the foothold it will land on."""
    contacts = gait.schedule(t, dt, n)
    feet = np.repeat(np.asarray(feet_now, dtype=float)[None], n, axis=0)
    for k in range(n):
        landing = (contacts[k] > 0) & in_air
        feet[k, landing] = footholds[landing]
    return feet.reshape(n, 12), contacts


class FootPlan:
    """World foot positions of one robot: stance feet stay put, swing feet land at footholds."""

    def __init__(self, gait: Gait, nominal: np.ndarray, com: np.ndarray, yaw: float = 0.0):
        self.gait, self.nominal = gait, np.asarray(nominal, dtype=float)
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        self.positions = np.asarray(com, dtype=float) + self.nominal @ rot.T
        self.positions[:, 2] = 0.0
        self._contact = np.ones(4)

    def update(self, t: float, com, v, v_des, yaw: float, com_error=None) -> np.ndarray:
        """Advance to time t; legs that just touched down are placed at their footholds."""
        contact = self.gait.contact(t)
        landed = (contact > 0) & (self._contact == 0)
        if np.any(landed):
            # footholds were planned for this touchdown: evaluate them just before it
            target = self.gait.footholds(t - 1e-9, com, v, v_des, yaw, self.nominal, com_error)
            self.positions[landed] = target[landed]
        self._contact = contact
        return contact

    def horizon(self, t: float, dt: float, n: int, com, v, v_des, yaw: float, com_error=None):
        """(n, 12) foot positions and (n, 4) contacts for the MPC's horizon."""
        target = self.gait.footholds(t, com, v, v_des, yaw, self.nominal, com_error)
        return foot_horizon(self.gait, t, dt, n, self.positions, self.gait.contact(t) == 0, target)
