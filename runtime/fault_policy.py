"""When the controller, not the link, must stop real robots: the fault policy.

The link (`backends/a1_udp.py`) latches on what it can see on the wire: silence, bad packets,
non-finite or out-of-range states, power. What only the controller can see is checked here,
once per control tick, on the stack's own view (`stack.health()`):

    tilt        roll or pitch of any robot's estimate beyond `max_tilt` = 0.6 rad (34°): the
                robot is going over; a trot stays within ≈ 0.1 rad
    height      base height estimate outside [0.12, 0.50] m: fallen, or the estimate diverged
                (an A1 stands at 0.27 m)
    speed       estimated base speed above 2 m/s: twice the fastest trot here, so divergence
    WBC         `wbc_failures` = 10 consecutive failed whole-body QPs (10 ms at 1 kHz): the
                torques are no longer the controller's
    MPC         `mpc_failure_ticks` = 50 consecutive ticks on a failed MPC solve (10 solves at
                200 Hz): the planned forces are stale
    exception   anything the controller raises

Each latches every robot (damping only) with the reason; the run then ends, its summary's
`safety` says why and when, and the command exits with code 3. The limits are a robot's
envelope, not a gait's: they should never fire on a run that walks (tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FaultLimits:
    max_tilt: float = 0.6  # [rad] roll or pitch
    min_height: float = 0.12  # [m]
    max_height: float = 0.50  # [m]
    max_speed: float = 2.0  # [m/s]
    wbc_failures: int = 10  # consecutive ticks
    mpc_failure_ticks: int = 50  # consecutive ticks


def roll_pitch(quaternion_xyzw) -> tuple[float, float]:
    """Roll and pitch [rad] (ZYX Euler angles) of a base orientation."""
    x, y, z, w = quaternion_xyzw
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    return roll, pitch


class FaultPolicy:
    """`check(states, wbc_statuses, mpc_ok)` once per tick → the first fault's reason, or None."""

    def __init__(self, limits: FaultLimits = FaultLimits()):
        self.limits = limits
        self._wbc_failed = 0
        self._mpc_failed = 0

    def check(self, states, wbc_statuses, mpc_ok: bool) -> str | None:
        lim = self.limits
        for r, s in enumerate(states, start=1):
            who = f"robot {r}" if len(states) > 1 else "the robot"
            roll, pitch = roll_pitch(s.q[3:7])
            if max(abs(roll), abs(pitch)) > lim.max_tilt:
                return (f"{who} tilted: roll {roll:.2f} rad, pitch {pitch:.2f} rad "
                        f"(limit ±{lim.max_tilt} rad)")
            if not lim.min_height <= s.q[2] <= lim.max_height:
                return f"{who}'s base height estimate {s.q[2]:.3f} m outside [{lim.min_height}, {lim.max_height}] m"
            speed = float(np.linalg.norm(s.v[0:3]))
            if speed > lim.max_speed:
                return f"{who}'s base speed estimate {speed:.2f} m/s above {lim.max_speed} m/s"
        self._wbc_failed = self._wbc_failed + 1 if any(w != "solved" for w in wbc_statuses) else 0
        if self._wbc_failed >= lim.wbc_failures:
            return f"{self._wbc_failed} consecutive whole-body QP failures (statuses {list(wbc_statuses)})"
        self._mpc_failed = 0 if mpc_ok else self._mpc_failed + 1
        if self._mpc_failed >= lim.mpc_failure_ticks:
            return f"the MPC failed for {self._mpc_failed} consecutive ticks"
        return None


def watched(link, stack, policy: FaultPolicy | None = None):
    """A `loop.run` `stop` callback for a real-time run: checks the policy after every tick,
    latches `link` (every robot) on a fault, and ends the run once the link is latched (it then
    sends damping whatever is written)."""
    policy = policy or FaultPolicy()

    def stop(k: int) -> bool:
        if not link.latched:
            reason = policy.check(*stack.health())
            if reason is not None:
                link.latch(f"controller: {reason}")
        return link.latched

    return stop


def run_guarded(link, run) -> str | None:
    """`run()` (a real-time `loop.run`); an exception from the controller latches `link` (every
    robot damps) and is returned as the reason instead of raised: the run then reports like any
    other latch. KeyboardInterrupt latches and is raised."""
    try:
        run()
    except KeyboardInterrupt:
        link.latch("interrupted (Ctrl-C)")
        raise
    except Exception as exc:  # noqa: BLE001 — on hardware every error must end in damping
        reason = f"controller raised {type(exc).__name__}: {exc}"
        link.latch(reason[:300])
        return reason
    return None
