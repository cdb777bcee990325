"""A controller stack driving A1s over the UDP link in real time: the twin's robots or real ones.

One sequence for `walk` and `plan` on `--backend twin` and `--backend a1`:

    1. wait for every robot's first valid state (a slow start's latch is left by the link's
       reset rule, `A1UdpBackend.wait_for_state`);
    2. real robots only: stand up from lying (`posture.stand_up`, the motors' own PD);
    3. the control loop (`loop.run`) paced by the link, the fault policy checked every tick
       (`fault_policy.watched`); an exception latches every robot and is reported, not raised;
    4. real robots only, and only if nothing latched: sit down (`posture.sit_down`). A latched
       run leaves the robots damped where they are: a latch means the controller is not trusted,
       so nothing but damping is sent.

The twin starts its robots standing on a stand (the physics waits for the first torque), so it
skips 2 and 4; `safecoop twin --lying` starts them lying for a rehearsal of the real sequence
(`--backend a1` against the twin's ports).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from . import loop, posture
from .posture import links_of
from .fault_policy import run_guarded, watched


@dataclass
class RunReport:
    """What `drive` measured: the loop's wall time [s] (from the first control tick), the
    controller's exception (or None), the posture's final joint errors [rad] (None: not run)."""

    wall_s: float = 0.0
    controller_error: str | None = None
    stand_error_rad: float | None = None
    sit_error_rad: float | None = None
    posture_error: str | None = None  # why a posture move stopped (a latch), or None

    def posture_dict(self) -> dict:
        return {"stand_error_rad": self.stand_error_rad, "sit_error_rad": self.sit_error_rad,
                "stopped": self.posture_error}


def drive(link, stack, rates, duration: float, recorder, progress=None, after_tick=None,
          stand: tuple | None = None, wait_timeout: float = 2.0) -> RunReport:
    """Steps 1–4 of the module doc on an open `link`. `stand`: the robots' `models.robot.Robot`s
    to stand up and sit down (real robots), None to skip both (the twin). `after_tick(k)`, if
    given, runs after every tick before the fault policy."""
    with loop.collector_paused():  # once, before the robots stand: a collection takes ≈ 10–60 ms
        return _drive(link, stack, rates, duration, recorder, progress, after_tick, stand, wait_timeout)


def _drive(link, stack, rates, duration, recorder, progress, after_tick, stand, wait_timeout) -> RunReport:
    report = RunReport()
    for robot in links_of(link):
        robot.wait_for_state(timeout=wait_timeout)
    if stand is not None:
        try:
            report.stand_error_rad = posture.stand_up(link, stand)
            if report.stand_error_rad > posture.STAND_TOLERANCE:
                report.posture_error = (f"stand-up ended {report.stand_error_rad:.3f} rad from the pose "
                                        f"(tolerance {posture.STAND_TOLERANCE} rad): no controller, sat down again")
                report.sit_error_rad = posture.sit_down(link, stand)
                return report
        except posture.PostureError as exc:
            report.posture_error = str(exc)
            return report
    policy = watched(link, stack)

    def stop(k: int) -> bool:
        if after_tick is not None:
            after_tick(k)
        return policy(k)

    wall = time.perf_counter()
    report.controller_error = run_guarded(link, lambda: loop.run(link, stack, rates, duration, recorder,
                                                                 progress=progress, stop=stop))
    report.wall_s = time.perf_counter() - wall
    if stand is not None and not link.latched:
        try:
            report.sit_error_rad = posture.sit_down(link, stand)
        except posture.PostureError as exc:
            report.posture_error = str(exc)
    return report


def link_log(link) -> dict:
    """The link's timing and counters after a run: every robot's packet periods, the loop's
    period (the last robot's `step` paces it), overruns, the latch, and the limits it ran under."""
    robots = links_of(link)
    return {"state_timeout_ms": robots[0].timeout * 1e3, "power_budget_w": robots[0].power_budget,
            "period_ms": [r.period_stats() for r in robots], "loop_period_ms": robots[-1].loop_period_stats(),
            "overruns": max(r.overruns for r in robots), "latched": link.latched,
            "latch_reason": next((r.latch_reason for r in robots if r.latched), None),
            "bad_crc": sum(r.bad_crc for r in robots), "bad_length": sum(r.bad_length for r in robots),
            "repeated_ticks": sum(r.repeated_ticks for r in robots)}
