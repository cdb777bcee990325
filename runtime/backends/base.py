"""The backend protocol: what a controller can read from a robot and what it can send.

A backend (simulation, hardware, the planar or SRB plants) has

    read()  → what the robots measure (`Measurement` for legged robots; a plant's own state for
              the reduced-order plants, which have no sensors to model)
    write(commands), step(), time, dt
    optional: apply_wrench(robot, force) (pushes), set_state(states), close(),
              truth() → the simulator's true state, for logs and debugging only: controllers
              never call it (the `--estimator truth` debug mode is an estimator that does).

`RobotState` uses the model's conventions (Pinocchio's): per robot
  q = (base position [m] in the world, base quaternion (x, y, z, w), 12 joints [rad])
  v = (base linear velocity [m/s] and angular velocity [rad/s], both in the base frame,
       12 joint velocities [rad/s])
with legs in the order FL, FR, RL, RR (hip, thigh, calf). Each backend converts from its own
conventions in exactly one place.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


def rotation_matrices(quat_xyzw: np.ndarray) -> np.ndarray:
    """World ← body rotations (..., 3, 3) of quaternions (..., 4) in (x, y, z, w) order,
    normalized first (for logs: many at once)."""
    x, y, z, w = np.moveaxis(quat_xyzw / np.linalg.norm(quat_xyzw, axis=-1, keepdims=True), -1, 0)
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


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

    @property
    def rotation(self) -> np.ndarray:
        """World ← base rotation matrix."""
        x, y, z, w = self.q[3:7].tolist()  # plain floats: a 3 x 3 from numpy scalars costs ≈ 10 µs
        n = math.sqrt(x * x + y * y + z * z + w * w)
        x, y, z, w = x / n, y / n, z / n, w / n
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])

    @property
    def world_velocity(self) -> np.ndarray:
        """Base linear velocity in the world frame [m/s]."""
        return self.rotation @ self.v[0:3]


@dataclass
class Measurement:
    """What an A1 measures: encoders and the trunk IMU (model leg order, SI units)."""

    joint_q: np.ndarray  # (12,) [rad]
    joint_v: np.ndarray  # (12,) [rad/s]
    quaternion_xyzw: np.ndarray  # (4,) the IMU's orientation estimate, world ← trunk
    gyro: np.ndarray  # (3,) angular velocity, trunk frame [rad/s]
    accelerometer: np.ndarray  # (3,) specific force a − g, trunk frame [m/s²]
    foot_force: np.ndarray | None = None  # (4,) [N] where the robot reports it


class Backend(ABC):
    n_robots: int
    dt: float  # control period = physics step [s]

    @abstractmethod
    def read(self) -> list:
        """What every robot measures now."""

    @abstractmethod
    def write(self, commands: list) -> None:
        """Per robot: joint torques [N m] (12, model order), applied from the next step on."""

    @abstractmethod
    def step(self) -> None:
        """Advance by dt."""

    @property
    @abstractmethod
    def time(self) -> float:
        """Backend time [s]."""

    def truth(self) -> list:
        """The true state (simulators only; for logs, never for control)."""
        raise NotImplementedError(f"{type(self).__name__} has no ground truth")

    def apply_wrench(self, robot: int, force) -> None:
        """Apply a world-frame force [N] on a robot's trunk until changed (simulators only)."""
        raise NotImplementedError(f"{type(self).__name__} cannot push its robots")

    def close(self) -> None:
        """Release sockets, renderers, threads."""
