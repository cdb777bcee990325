"""The backend interface: read state, write torques, step, time (simulation or hardware).

State and torques use the model's conventions (Pinocchio's): per robot
  q = (base position [m] in the world, base quaternion (x, y, z, w), 12 joints [rad])
  v = (base linear velocity [m/s] and angular velocity [rad/s], both in the base frame,
       12 joint velocities [rad/s])
with legs in the order FL, FR, RL, RR (hip, thigh, calf). Each backend converts from its own
conventions in exactly one place.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


@dataclass
class RobotState:
    q: np.ndarray  # (19,)
    v: np.ndarray  # (18,)

    @property
    def base_position(self) -> np.ndarray:
        return self.q[0:3]

    @property
    def base_quaternion_xyzw(self) -> np.ndarray:
        return self.q[3:7]

    @property
    def joints(self) -> np.ndarray:
        return self.q[7:19]


class Backend(ABC):
    n_robots: int
    dt: float  # control period = physics step [s]

    @abstractmethod
    def read(self) -> list[RobotState]:
        """Current state of every robot."""

    @abstractmethod
    def write(self, torques: list[np.ndarray]) -> None:
        """Joint torques [N m] per robot (12, model order), applied from the next step on."""

    @abstractmethod
    def step(self) -> None:
        """Advance by dt."""

    @property
    @abstractmethod
    def time(self) -> float:
        """Backend time [s]."""
