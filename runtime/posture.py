"""Stand-up and sit-down for A1s on the UDP link: joint-space moves on the motors' own PD.

A real A1 is switched on lying down (legs folded, trunk on the ground) and must end the same way;
the whole-body controller starts from, and leaves the robot in, a stance. In between, a move
takes every joint from where it is measured, q₀ [rad], to a pose q₁ along the minimum-jerk path

    q(t) = q₀ + (q₁ − q₀) σ(t/T),   q̇(t) = (q₁ − q₀) σ'(t/T) / T,   σ(s) = 10s³ − 15s⁴ + 6s⁵,

(zero velocity and acceleration at both ends), sent every 1 ms as joint targets
(`A1UdpBackend.write_joints`): each motor applies τ = K_p (q − q_m) + K_d (q̇ − q̇_m) at its own
rate, so the stiffness does not wait on the link or on Python. K_p = 80 N·m/rad and K_d = 3
N·m·s/rad hold a standing A1 within 0.08 rad of the pose (0.077 rad measured in the twin). The link clamps
every target to the joint's range and so that the motor's torque at the measured state stays
within its limit.

    stand_up   lying → the controller's standing pose in 2 s, held 0.5 s; a joint still more
               than STAND_TOLERANCE = 0.15 rad off then (a leg caught, a motor weak): no
               controller, the robots sit down again (`realtime.drive`)
    sit_down   wherever the joints are → the standing pose in 1 s (feet in swing come down),
               then → lying in 2 s, held 0.5 s; damping afterwards (the link's default)

A move stops at once, and raises `PostureError`, if any robot's link latches (its reason in the
message): a latched link sends damping whatever is written. Robots move together: one path each,
one write each per tick.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safecoop.models.errors import SafecoopError

STAND_TOLERANCE = 0.15  # [rad] a stand-up that ends farther than this from the pose hands over to no controller
LYING_JOINTS = np.tile([0.0, 1.1, -2.6], 4)  # [rad] model order (hip, thigh, calf per leg): A1 folded, 0.1 rad off the calf's stop


class PostureError(SafecoopError):
    """A stand-up or sit-down that could not finish (a link latched)."""


@dataclass(frozen=True)
class PostureGains:
    kp: float = 80.0  # [N m/rad]
    kd: float = 3.0  # [N m s/rad]


@dataclass(frozen=True)
class Posture:
    """The durations of the sequences [s]."""

    stand_seconds: float = 2.0
    to_stance_seconds: float = 1.0  # sit-down's first leg: back to the stance from a gait
    sit_seconds: float = 2.0
    hold_seconds: float = 0.5
    gains: PostureGains = PostureGains()


def min_jerk(q0: np.ndarray, q1: np.ndarray, seconds: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The path's joint angles and rates at t = dt, 2 dt, …, T: arrays (n, 12) [rad], [rad/s]."""
    n = max(1, int(round(seconds / dt)))
    s = np.arange(1, n + 1)[:, None] / n
    sigma = s**3 * (10 - 15 * s + 6 * s**2)
    rate = 30 * s**2 * (1 - s) ** 2 / (n * dt)  # σ'(s) / T
    return q0 + (q1 - q0) * sigma, (q1 - q0) * rate


def links_of(link) -> list:
    """The per-robot `A1UdpBackend`s of a link (one robot, or `A1PairBackend.robots`)."""
    return list(getattr(link, "robots", [link]))


def _check(links) -> None:
    for number, robot in enumerate(links, start=1):
        if robot.latched:
            who = f"robot {number}" if len(links) > 1 else "the robot"
            raise PostureError(f"posture stopped: {who}'s link latched: {robot.latch_reason}")


def move(link, targets, seconds: float, gains: PostureGains = PostureGains(), hold: float = 0.0) -> float:
    """Every robot from its measured joints to its `targets` (one (12,) pose per robot) in
    `seconds`, then held `hold` s; returns the largest joint error at the end [rad]."""
    links = links_of(link)
    if len(targets) != len(links):
        raise ValueError(f"targets: one pose per robot ({len(links)}), got {len(targets)}")
    dt = links[0].dt
    paths = [min_jerk(robot.read()[0].joint_q, np.asarray(q1, dtype=float), seconds, dt)
             for robot, q1 in zip(links, targets)]
    n_move, n_hold = paths[0][0].shape[0], int(round(hold / dt))
    for k in range(n_move + n_hold):
        _check(links)
        for robot, (q, dq) in zip(links, paths):
            i = min(k, n_move - 1)
            robot.write_joints(q[i], gains.kp, gains.kd, dq=dq[i] if k < n_move else 0.0)
        for robot in links:
            robot.step()
    _check(links)
    return max(float(np.abs(robot.read()[0].joint_q - np.asarray(q1)).max()) for robot, q1 in zip(links, targets))


def stand_up(link, robots, posture: Posture = Posture()) -> float:
    """Lying (or wherever the joints are) → each robot's standing pose (`robots`: their
    `models.robot.Robot`s); returns the largest joint error after the hold [rad]."""
    return move(link, [r.standing_joint_array for r in robots], posture.stand_seconds, posture.gains,
                hold=posture.hold_seconds)


def sit_down(link, robots, posture: Posture = Posture()) -> float:
    """From a gait back to the stance, then down to lying; returns the largest joint error [rad]."""
    move(link, [r.standing_joint_array for r in robots], posture.to_stance_seconds, posture.gains)
    return move(link, [LYING_JOINTS] * len(robots), posture.sit_seconds, posture.gains, hold=posture.hold_seconds)
