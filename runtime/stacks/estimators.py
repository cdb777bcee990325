"""Where a legged stack's base state comes from: the Kalman filter, or (debug) the simulator.

`kf`: `estimation.LegKalmanFilter` on what the robot measures (the default, and the only one
a real A1 can use). `truth`: `TruthEstimator` reads the simulator's state — for debugging a
controller apart from its estimator, never for claims about the robots.
"""

from __future__ import annotations

import numpy as np

from safecoop.models.errors import InputError

ESTIMATORS = ("kf", "truth")


class TruthEstimator:
    """Debug only: the backend's true state of `robot`, ignoring the measurement."""

    def __init__(self, backend, robot: int):
        self.backend, self.robot = backend, robot

    def update(self, measurement, contact: np.ndarray):
        return self.backend.truth()[self.robot]


# [m] how well a filter knows where its robot starts: a simulated robot (MuJoCo, the twin) is
# put exactly at `start_position`, so only its legs' kinematics are uncertain; a real one is
# placed there by hand (`KfNoise.initial_position`, 1 cm)
SIMULATED_START_SIGMA = 0.001


def make(kind: str, backend, robot: int, dt: float, start_position, model: str = "a1",
         simulated: bool = False):
    """The estimator `kind` ("kf" or "truth") for robot number `robot` (a `model`, e.g. "go1"),
    starting at `start_position` [m]; `simulated`: a simulator put it exactly there."""
    if kind == "truth":
        return TruthEstimator(backend, robot)
    if kind == "kf":
        from ..estimation import KfNoise, LegKalmanFilter
        from ..library import RobotTerms, load_robot_library

        noise = KfNoise(initial_position=SIMULATED_START_SIGMA) if simulated else KfNoise()
        # h_c and the rolling radius default to the robot the terms belong to
        return LegKalmanFilter(RobotTerms(load_robot_library(model)), dt,
                               np.asarray(start_position, dtype=float), noise)
    raise InputError("--estimator", None, f"{kind!r} is not allowed: one of {', '.join(ESTIMATORS)}")
