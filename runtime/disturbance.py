"""A sustained external force on a trunk, from what the robot measures, and the lean it asks for.

The trunk's accelerometer measures the specific force a − g in the trunk frame. With the
single-rigid-body model m a = Σ_ℓ f_ℓ + F_ext + m g, so

    F_ext = m R a_imu − Σ_ℓ f_ℓ                                  (world frame [N])

with R the estimated orientation and Σ f the ground forces the whole-body QP applied on the
previous tick. A first-order low-pass (time constant TAU [s]) keeps what lasts — a push, a
rod pulling — and averages out the gait's oscillation (the legs' own momentum, ≈ ±10 N at a
trot, before the filter) and the sensor noise. Everything that is not a ground force is in
F_ext — in the pair also the rod's pull, which the feet have to carry as much as a push.

Lean: to carry a horizontal force F at COM height h without tipping, the resultant ground
force has to pass through the COM, so the feet stand h F / (m g) downwind of it:

    lean = h F_xy (1 − F_0 / |F_xy|)⁺ / (m g),   |lean| ≤ LEAN_MAX

added to the Raibert footholds (`gait.Gait.footholds`). With the feet under the hips instead
(±0.13 m), a trotting diagonal can hold at most m g · 0.13 / h ≈ 60 N sideways on one A1
before its downwind foot unloads. Measured on one A1 pushed sideways for 1 s (controller on
the simulator's state, no dead band): 45 N survived without the lean, 60 N with it; on the
filter and with the dead band one A1 survives 50 N and the pair 60 N. The dead band
F_0 = DEADBAND keeps the footholds where they were for what the MPC carries anyway: walking,
the filtered observer reads 2 ± 3 N (the legs' momentum, the IMU's bias), and leaning into
that raised the estimator's drift over 30 s at 0.3 m/s from 0.02–0.05 m to 0.04–0.07 m (two
noise seeds, measured before the estimator's rolling radius and landing delay were re-fitted).

What the MPC and the friction pyramids are told (`push`, `friction_axis`): the push is what the
observer reads beyond the force the controllers already model (in the pair, the rods' planned
(p_i − p_j)λ, seen through the same low-pass: `stacks.team`), horizontal and dead-banded like
the lean, F_push = F_xy (1 − F_0/|F_xy|)⁺. The MPC takes it as a known force at the COM (its
model's F_i, `codegen/srb_model.py`), so it plans the ground forces that cancel it instead of
correcting the drift it causes, and both the MPC's and the whole-body QP's friction pyramids
turn their axis onto it (`models.world.friction_pyramid`): a square pyramid inscribed in the
Coulomb cone holds all of μ f_z only along its axes, 71 % of it halfway between. With the axes
fixed on the world's x and y, a 46–58 N push 30–45° off them was beyond what μ = 0.5 let an A1
carrying a share of the payload resist, and three of the certificate's 1000 runs hit an
obstacle (README, "Certificate"); turned onto the push, the same three stay 2–11 cm clear.
"""

from __future__ import annotations

import numpy as np

TAU = 0.05  # [s]
LEAN_MAX = 0.12  # [m], within the leg's reach around the nominal foothold
DEADBAND = 10.0  # [N]


class ExternalForceObserver:
    """F̂_ext of one trunk (module docstring) and the lean it asks for at COM height `height` [m]."""

    def __init__(self, mass: float, dt: float, height: float, gravity: float, tau: float = TAU):
        if not tau >= dt > 0:
            raise ValueError(f"observer needs tau ≥ dt > 0, got tau {tau}, dt {dt}")
        self.mass, self.height, self.gravity, self._gain = mass, height, gravity, dt / tau
        self.force = np.zeros(3)  # F̂_ext, world frame [N]

    def update(self, accelerometer: np.ndarray, R: np.ndarray, ground_forces: np.ndarray) -> np.ndarray:
        """One tick: IMU specific force (trunk frame [m/s²]), world ← trunk R, the (12,) foot forces [N]."""
        measured = self.mass * (R @ accelerometer) - ground_forces.reshape(4, 3).sum(axis=0)
        self.force += self._gain * (measured - self.force)
        return self.force

    def lean(self) -> np.ndarray:
        """The foothold offset [m] against the current F̂_ext (`lean`)."""
        return lean(self.force, self.height, self.mass, self.gravity)


def push(force: np.ndarray) -> np.ndarray:
    """The horizontal part of `force` [N] beyond the dead band, F_xy (1 − F_0 / |F_xy|)⁺: what the
    MPC is told as a known force (`SrbMpc.set_known_forces`)."""
    magnitude = float(np.hypot(force[0], force[1]))
    if magnitude <= DEADBAND:
        return np.zeros(3)
    return np.array([force[0], force[1], 0.0]) * (1.0 - DEADBAND / magnitude)


def friction_axis(push: np.ndarray) -> np.ndarray:
    """The friction pyramid's axis (cos θ, sin θ) for a robot observing `push` (`push`'s output,
    [N]): along the push, so that its pyramid (`models.world.friction_pyramid`) holds the whole
    μ f_z against it; the world's x while nothing is pushing."""
    magnitude = float(np.hypot(push[0], push[1]))
    return np.array([push[0] / magnitude, push[1] / magnitude]) if magnitude > 0.0 else np.array([1.0, 0.0])


def lean(force: np.ndarray, height: float, mass: float, gravity: float) -> np.ndarray:
    """Horizontal foothold offset [m] that carries `force` [N] at COM height `height` [m]."""
    magnitude = float(np.hypot(force[0], force[1]))
    if magnitude <= DEADBAND:
        return np.zeros(3)
    length = min((magnitude - DEADBAND) * height / (mass * gravity), LEAN_MAX)
    return np.array([force[0], force[1], 0.0]) * (length / magnitude)
