"""The planner alone: every planner tick the measured φ in, the safe velocity φ̇_s out."""

from __future__ import annotations

import time

import numpy as np

from ..planner import Planner


class PlannerStack:
    def __init__(self, planner: Planner, every: int = 1):
        self.planner, self.every = planner, every
        self.u = np.zeros(4)
        self.tick_ns = 0  # wall time of the last planner tick [ns]

    def step(self, k: int, t: float, phi: np.ndarray) -> list:
        if k % self.every == 0:
            t0 = time.perf_counter_ns()
            self.u[:] = self.planner.step(phi)
            self.tick_ns = time.perf_counter_ns() - t0
        return [self.u]
