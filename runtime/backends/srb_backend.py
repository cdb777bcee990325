"""The interconnected single-rigid-body plant (`srb.SrbPlant`) behind the backend protocol.

read() → the plant (its p, v, R, ω and mounts are what a perfect estimator would give: the
reduced-order plant has no sensors to model); write([f (24,) N, feet (24,) m, contact (8,)]):
forces held for the step, zero on a swing foot; step() advances by dt (semi-implicit Euler,
SHAKE-refined rod multiplier, see `srb.SrbPlant`).
"""

from __future__ import annotations

import numpy as np

from ..srb import SrbPlant
from .base import Backend


class SrbPairBackend(Backend):
    def __init__(self, plant: SrbPlant, dt: float):
        self.plant, self.dt = plant, dt
        self.n_robots = plant.n
        self._f = np.zeros(12 * plant.n)
        self._feet = np.zeros(12 * plant.n)
        self._contact = np.zeros(4 * plant.n)
        self._k = 0

    def read(self) -> SrbPlant:
        return self.plant

    def truth(self) -> SrbPlant:
        return self.plant

    def write(self, commands) -> None:
        self._f[:], self._feet[:], self._contact[:] = commands

    def step(self) -> None:
        self.plant.step(self.dt, self._f, self._feet, self._contact)
        self._k += 1

    @property
    def time(self) -> float:
        return self._k * self.dt
