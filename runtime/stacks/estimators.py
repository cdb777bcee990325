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


# What a simulated robot's filter is told (MuJoCo in-process, the twin), fitted on the pair's
# randomized MuJoCo runs (`estimation`'s module docstring, notebooks/estimator.ipynb): the robot
# starts exactly at `start_position` (only its legs' kinematics are uncertain) [m]; a stance foot
# creeps less [m/√s]; the odometry's scale, ρ_roll = h_c − the trim [m]. A real robot's filter
# keeps `KfNoise`'s defaults (a start placed by hand to 1 cm, the wider creep) and ρ_roll = h_c:
# nothing here was fitted on hardware, and the wider values keep its margin wider.
SIMULATED_START_SIGMA = 0.001
SIMULATED_STANCE_CREEP = 0.002
SIMULATED_ROLLING_TRIM = 0.0008
# The odometry's error over the distance walked (`estimation`: σ_o of the speed, correlated over
# λ [m]) and what is left of the position's random walk in time [m/√s]: chosen on 200 draws of
# the certificate's envelope under another seed (2023) and checked on 60 more; the figures, per
# robot, are in notebooks/estimator.ipynb ("The odometry's error over the distance walked").
SIMULATED_ODOMETRY = 0.0021
SIMULATED_ODOMETRY_LENGTH = 1.5
SIMULATED_POSITION_WALK = 0.0003


def make(kind: str, backend, robot: int, dt: float, start_position, model: str = "a1", *, simulated: bool):
    """The estimator `kind` ("kf" or "truth") for robot number `robot` (a `model`, e.g. "go1"),
    starting at `start_position` [m]; `simulated`: a simulator runs the robot (and put it exactly
    there), so the filter gets the simulated calibration above."""
    if kind == "truth":
        return TruthEstimator(backend, robot)
    if kind == "kf":
        from safecoop.models import robot as robot_models

        from ..estimation import KfNoise, LegKalmanFilter, stance_foot_height
        from ..library import RobotTerms, load_robot_library

        start = np.asarray(start_position, dtype=float)
        terms = RobotTerms(load_robot_library(model))
        if not simulated:  # h_c and ρ_roll = h_c: the robot the terms belong to
            return LegKalmanFilter(terms, dt, start)
        noise = KfNoise(stance_foot=SIMULATED_STANCE_CREEP, initial_position=SIMULATED_START_SIGMA,
                        position=SIMULATED_POSITION_WALK, odometry=SIMULATED_ODOMETRY,
                        odometry_length=SIMULATED_ODOMETRY_LENGTH)
        rolling = stance_foot_height(robot_models.load(model)) - SIMULATED_ROLLING_TRIM
        return LegKalmanFilter(terms, dt, start, noise, rolling_radius=rolling)
    raise InputError("--estimator", None, f"{kind!r} is not allowed: one of {', '.join(ESTIMATORS)}")
