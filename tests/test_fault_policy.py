"""The controller's fault policy (`runtime/fault_policy.py`): what each limit catches, that a
walk never trips it, and that a fault or an exception in a real-time run damps the robots and
says why."""

import math

import numpy as np
import pytest

from safecoop.runtime.backends.base import RobotState
from safecoop.runtime.fault_policy import FaultLimits, FaultPolicy, roll_pitch


def _standing(roll=0.0, z=0.27, speed=0.0):
    q = np.zeros(19)
    q[2], q[3], q[6] = z, math.sin(roll / 2), math.cos(roll / 2)  # (x, y, z, w)
    v = np.zeros(18)
    v[0] = speed
    return RobotState(q, v)


def test_roll_pitch_of_a_quaternion():
    for roll, pitch in ((0.3, 0.0), (0.0, -0.4), (0.2, 0.1)):
        cr, sr, cp, sp = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2)
        q = (sr * cp, cr * sp, -sr * sp, cr * cp)  # R = Ry(pitch) Rx(roll), (x, y, z, w)
        assert roll_pitch(q) == pytest.approx((roll, pitch), abs=1e-12)


@pytest.mark.parametrize("state, words", [(_standing(roll=0.7), "tilted: roll 0.70"),
                                          (_standing(z=0.08), "height estimate 0.080 m"),
                                          (_standing(z=0.9), "height estimate 0.900 m"),
                                          (_standing(speed=3.0), "speed estimate 3.00 m/s")])
def test_each_state_limit_names_what_it_saw(state, words):
    policy = FaultPolicy()
    assert policy.check([_standing()], ["solved"], True) is None
    reason = policy.check([_standing(), state], ["solved", "solved"], True)
    assert reason.startswith("robot 2") and words in reason


def test_qp_and_mpc_failures_count_consecutive_ticks_only():
    policy = FaultPolicy(FaultLimits(wbc_failures=3, mpc_failure_ticks=4))
    ok = [_standing()]
    for status in ("failed", "failed", "solved", "failed", "failed"):  # reset by a success
        assert policy.check(ok, [status], True) is None
    assert "3 consecutive whole-body QP failures" in policy.check(ok, ["failed"], True)
    policy = FaultPolicy(FaultLimits(wbc_failures=3, mpc_failure_ticks=4))
    for _ in range(3):
        assert policy.check(ok, ["solved"], False) is None
    assert policy.check(ok, ["solved"], False) == "the MPC failed for 4 consecutive ticks"


def test_an_exception_in_the_controller_damps_the_robot_and_ends_the_walk():
    """Against the twin: the controller raises at t = 0.4 s; the link latches with the reason,
    damping goes out, the run ends there and its summary says why."""
    from safecoop.runtime import walk
    from safecoop.runtime.stacks.single import SingleRobotStack

    original = SingleRobotStack.step

    def failing(self, k, t, measurements):
        if t >= 0.4:
            raise FloatingPointError("a broken controller")
        return original(self, k, t, measurements)

    SingleRobotStack.step = failing
    try:
        log = walk.run(walk.Command(), 1.0, backend="twin", link_options={"timeout": 0.25})
    finally:
        SingleRobotStack.step = original
    safety = walk.summary(log)["safety"]
    assert log.controller_error == "controller raised FloatingPointError: a broken controller"
    assert safety["latched"] and safety["reason"] == log.controller_error
    assert log.arrays()["t"][-1] < 0.45


def test_the_watch_latches_the_link_once_and_ends_the_run():
    from safecoop.runtime.fault_policy import watched

    class Link:
        latched, reasons = False, []

        def latch(self, reason):
            self.latched = True
            self.reasons.append(reason)

    class Stack:
        states = [_standing()]

        def health(self):
            return self.states, ["solved"], True

    link, stack = Link(), Stack()
    stop = watched(link, stack)
    assert not stop(0) and not link.reasons
    stack.states = [_standing(roll=-0.8)]
    assert stop(1) and stop(2)
    assert link.reasons == ["controller: the robot tilted: roll -0.80 rad, pitch 0.00 rad (limit ±0.6 rad)"]


def test_a_robot_pushed_over_in_the_twin_is_damped():
    """A 200 N sideways shove for 0.6 s (the twin applies it to its truth): the robot scrambles
    and goes over; the link (a joint rate) or the fault policy (speed, tilt) latches within the
    push, whichever sees it first, and the run ends damped."""
    from safecoop.runtime import walk
    from safecoop.runtime.loop import Push

    log = walk.run(walk.Command(), 3.0, backend="twin", pushes=(Push(0, 0.6, 0.6, (0.0, 200.0, 0.0)),),
                   link_options={"timeout": 0.25})
    safety = walk.summary(log)["safety"]
    assert safety["latched"] and log.controller_error is None, safety
    assert log.arrays()["t"][-1] < 1.5  # ended within the push (the loop's clock: +≤ 0.3 s of stand)
