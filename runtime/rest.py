"""Standing at rest: robots that are asked not to move stand on four feet instead of trotting.

A trotting robot re-plants a foot every half period, and each touchdown hands the odometry a
new foot whose position carries the base's error, plus the creep of a stance: the Kalman
filters drifted ≈ 1 mm/s while trotting in place at the goal, with nothing to bound it. A
robot standing still has four fixed feet: the filter takes them as a zero-velocity update
(`LegKalmanFilter.set_standing`) and neither the estimate nor its covariance drifts.

The policy (`RestPolicy`), per team: stand once every agent's commanded speed ‖u_i‖ [m/s] has
stayed below STOP_SPEED for HOLD_S seconds; trot again as soon as one exceeds GO_SPEED (the
gap between the two is the hysteresis that keeps the robots from chattering at the
threshold). The switch waits for the trot's next half-period boundary, where one diagonal
pair touches down and the other would lift off: standing then keeps the lifting pair down,
and trotting resumes by lifting it, so no foot is ever caught mid-swing. While standing the
robots are commanded zero velocity and their reference holds where it is.

A standing robot that is pushed trots again at once: its observed external force
(`disturbance.ExternalForceObserver`, horizontal) above PUSHED_FORCE means the feet may slip,
which the zero-velocity update cannot see (a 44 N push on a standing pair, measured, left the
filters 15 cm off with a covariance that said 2 cm), and only stepping recovers from a push.

At the planner's gain 0.1 1/s, STOP_SPEED = 1.5 mm/s is a goal 1.5 cm away: a pair that has
arrived stands; GO_SPEED = 1 cm/s is one pushed 10 cm from it, or a planner that must give way
(a growing estimate margin, `margins`).
"""

from __future__ import annotations

import math

STOP_SPEED = 0.0015  # [m/s]
GO_SPEED = 0.01  # [m/s]
HOLD_S = 1.0  # [s]
PUSHED_FORCE = 20.0  # [N] horizontal: twice the observer's dead band (walking and the rod read less)


class RestPolicy:
    """`update(t, u)` at every planner tick says whether the team should stand; `due(t)` says
    whether a switch may happen at the base tick t (a trot boundary of `gait`)."""

    def __init__(self, gait, dt: float, stop_speed: float = STOP_SPEED, go_speed: float = GO_SPEED,
                 hold_s: float = HOLD_S):
        if not 0.0 <= stop_speed < go_speed:
            raise ValueError(f"rest: need 0 ≤ stop speed < go speed, got {stop_speed}, {go_speed}")
        self.gait, self.dt = gait, float(dt)
        self.stop_speed, self.go_speed, self.hold_s = stop_speed, go_speed, hold_s
        self.wanted = False  # stand
        self._slow_since: float | None = None

    def update(self, t: float, u, force: float = 0.0) -> bool:
        """The commanded velocities u = (u_x1, u_y1, …) [m/s] at time t [s] and the largest
        horizontal external force a robot observes [N] → stand?"""
        speed = max(math.hypot(u[2 * i], u[2 * i + 1]) for i in range(len(u) // 2))
        if speed > self.go_speed or force > PUSHED_FORCE:
            self.wanted, self._slow_since = False, None
        elif speed < self.stop_speed:
            if self._slow_since is None:
                self._slow_since = t
            if t - self._slow_since >= self.hold_s - 1e-9:
                self.wanted = True
        else:
            self._slow_since = None if not self.wanted else self._slow_since
        return self.wanted

    def due(self, t: float) -> bool:
        """A trot boundary between t − dt and t: some leg's schedule changes at t."""
        return bool((self.gait.contact(t) != self.gait.contact(t - self.dt)).any())
