"""Stall detection for the CBF-QP planner.

A CBF-QP deadlock is a configuration where the safe velocity vanishes (or circulates)
although the nominal still asks for motion: the obstacle rows cancel k_d. The detector
compares, over a sliding window of T seconds, the displacement of φ with the path length
the nominal asked for, ∫‖k_d‖dt, and reports a stall when

    ‖φ(t) − φ(t − T)‖ < progress · ∫_{t−T}^{t} ‖k_d‖ dt.

It samples φ every `SAMPLE_PERIOD` only, so a tick costs one norm.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

SAMPLE_PERIOD = 0.25  # [s]


class StallDetector:
    def __init__(self, dt: float, window_s: float, progress: float):
        self._every = max(1, round(SAMPLE_PERIOD / dt))
        self._dt = dt
        self._progress = progress
        self._samples: deque = deque(maxlen=max(2, round(window_s / SAMPLE_PERIOD) + 1))
        self.reset()

    def reset(self) -> None:
        self._samples.clear()
        self._tick = 0
        self._asked = 0.0  # ∫‖k_d‖dt since reset [m]

    def update(self, phi: np.ndarray, kd: np.ndarray) -> bool:
        """Feed one tick; True when the window is full and progress is below the threshold."""
        self._asked += math.sqrt(kd.dot(kd)) * self._dt
        self._tick += 1
        if self._tick % self._every:
            return False
        self._samples.append((phi.copy(), self._asked))
        if len(self._samples) < self._samples.maxlen:
            return False
        phi_old, asked_old = self._samples[0]
        moved = float(np.linalg.norm(phi - phi_old))
        return moved < self._progress * (self._asked - asked_old)
