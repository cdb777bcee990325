"""The one control loop: a backend (plant), a controller, its rates, a recorder, pushes.

Every run — the planner alone, planner + MPC on the SRB plant, one A1 or the pair in MuJoCo,
the benchmarks, a hardware backend — is this loop at the backend's base rate 1/dt:

    tick k, t = k·dt:   y = backend.read()                    what the robots measure
                        u = controller.step(k, t, y)          layers due at tick k run inside
                        backend.write(u);  pushes(t)
                        recorder(k, t, y)                     every `rates.every("record")` ticks
                        backend.step()

`Rates` owns every rate: the layers' rates must be integer dividers of the base rate, since a
layer that ticks every n base ticks holds its output for exactly n·dt — the period the
planner's sampled-data rows and its stall window are derived for.

An in-process run may hand its quiet ticks to `quiet(k, limit)` (`quiet_ticks`: the
ticks where the controller runs no layer but its 1 kHz one, all in C): the loop gives it the
ticks before the next one it records or a push starts or ends on, books each tick it ran
(`quiet.report(j)`, progress, `stop(j)`) as if it had run them itself, then finishes the tick
whose controller ran but failed in C (`quiet.finish_pending()`), if any.

A real-time backend (one with `clock_ticks`: the grid points of its sender's 1 kHz clock, sent
or missed, e.g. `A1UdpBackend`) sets the pace: after each iteration k becomes the tick the robot is at, so t, the gait and the layers
follow the robot's time, and the ticks an iteration overran are skipped (the backend counts
them) instead of stretching the controller's clock. A layer is due once per block of its n
ticks (`Every`), so a skipped tick never loses an MPC or planner tick.
"""

from __future__ import annotations

import contextlib
import gc

import math
from dataclasses import dataclass

import numpy as np

from safecoop.models.errors import InputError
from safecoop.models.world import BASE_RATE_HZ

MPC_RATE_HZ = 200.0  # [Hz], the paper's
RECORD_RATE_HZ = 200.0  # logs (mujoco.csv, mpc.csv) [Hz]


@dataclass(frozen=True)
class Rates:
    """Base rate and the layers' rates [Hz]; None for a layer the run does not have."""

    base_hz: float
    planner_hz: float | None = None
    mpc_hz: float | None = None
    record_hz: float | None = None
    source: str = "<rates>"  # where the rates came from, for errors

    def __post_init__(self):
        for name in ("planner_hz", "mpc_hz", "record_hz"):
            hz = getattr(self, name)
            if hz is None:
                continue
            n = self.base_hz / hz
            if not (hz > 0 and abs(n - round(n)) < 1e-9 and round(n) >= 1):
                dividers = [d for d in (1, 2, 4, 5, 8, 10, 20) if self.base_hz % d == 0]
                field = "planner.rate_hz" if name == "planner_hz" else name
                raise InputError(self.source, field,
                                 f"{hz:g} Hz is not allowed: must divide the {self.base_hz:g} Hz base "
                                 f"rate (e.g. {', '.join(f'{self.base_hz / d:g}' for d in dividers)})")

    @classmethod
    def for_scenario(cls, scenario, base_hz: float = BASE_RATE_HZ, mpc: bool = True) -> "Rates":
        """The planner's rate from the scenario; the MPC and logs at 200 Hz (at most base)."""
        return cls(base_hz, planner_hz=scenario.planner.rate_hz,
                   mpc_hz=min(MPC_RATE_HZ, base_hz) if mpc else None,
                   record_hz=min(RECORD_RATE_HZ, base_hz), source=scenario.source)

    @property
    def dt(self) -> float:
        return 1.0 / self.base_hz

    def every(self, layer: str) -> int:
        """Base ticks per tick of `layer` ("planner", "mpc", "record")."""
        hz = getattr(self, f"{layer}_hz")
        if hz is None:
            raise ValueError(f"this run has no {layer} rate")
        return int(round(self.base_hz / hz))

    def period(self, layer: str) -> float:
        return self.every(layer) * self.dt


@dataclass(frozen=True)
class Push:
    """A world-frame force [N] on robot `robot`'s trunk (0-based) during [start, start + duration) [s]."""

    robot: int
    start: float
    duration: float
    force: tuple  # (fx, fy, fz)

    def active(self, t: float) -> bool:
        return self.start <= t < self.start + self.duration

    @classmethod
    def parse(cls, text: str, n_robots: int) -> "Push":
        """`AGENT,T,DURATION,FX,FY` with AGENT 1-based as in the scenario (the CLI's --push)."""
        parts = text.split(",")
        where = "--push"
        if len(parts) != 5:
            raise InputError(where, None, f"{text!r} is not allowed: expected AGENT,T,DURATION,FX,FY")
        try:
            agent = int(parts[0])
            t, duration, fx, fy = (float(p) for p in parts[1:])
        except ValueError:
            raise InputError(where, None, f"{text!r} is not allowed: AGENT an integer, T,DURATION,FX,FY "
                                          "numbers") from None
        if not 1 <= agent <= n_robots:
            raise InputError(where, None, f"{text!r}: AGENT {agent} is not allowed: 1..{n_robots}")
        if not all(math.isfinite(v) for v in (t, duration, fx, fy)) or t < 0 or duration <= 0:
            raise InputError(where, None, f"{text!r} is not allowed: T ≥ 0 [s], DURATION > 0 [s], "
                                          "finite forces [N]")
        return cls(agent - 1, t, duration, (fx, fy, 0.0))


class Every:
    """Is a layer that runs every `n` base ticks due at tick k? At the first tick seen of each
    block of n: k % n == 0 when no tick is skipped, and never lost when one is."""

    def __init__(self, n: int):
        self.n, self._block = n, -1

    def __call__(self, k: int) -> bool:
        block = k // self.n
        due, self._block = block != self._block, block
        return due

    def quiet(self, k: int) -> int:
        """How many ticks from k on are not due (0: k is), without taking tick k."""
        return (self._block + 1) * self.n - k if k // self.n == self._block else 0


class Recorder:
    """Samples `sample(k, t, y) → dict` every record tick; `arrays()` stacks each field."""

    def __init__(self, sample):
        self.sample = sample
        self.columns: dict[str, list] = {}

    def __call__(self, k: int, t: float, y) -> None:
        for name, value in self.sample(k, t, y).items():
            self.columns.setdefault(name, []).append(value)

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: np.asarray(values) for name, values in self.columns.items()}


@contextlib.contextmanager
def collector_paused(pause: bool = True):
    """No garbage collection while real robots run: one full pass stalled a process 11.5 ms (a
    tick is 1 ms, a command goes stale after 5). The loop makes no reference cycles. Nested
    inside another pause (`realtime.drive`'s), it does nothing: no collection mid-sequence."""
    if not pause or not gc.isenabled():
        yield
        return
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.enable()
        gc.unfreeze()


def push_edges(pushes: tuple, dt: float, n: int) -> list[int]:
    """The ticks (sorted) on which a push starts or ends: where `run` touches the backend."""
    edges = set()
    for p in pushes:
        for t_edge in (p.start, p.start + p.duration):
            for k in range(max(0, math.floor(t_edge / dt) - 2), min(n, math.ceil(t_edge / dt) + 3)):
                if p.active(k * dt) != (k > 0 and p.active((k - 1) * dt)):
                    edges.add(k)
    return sorted(edges)


def run(backend, controller, rates: Rates, duration: float, recorder: Recorder | None = None,
        pushes: tuple = (), progress=None, stop=None, quiet=None) -> int:
    """Run `duration` seconds; returns the number of iterations run. `progress(k, n)` now and
    then; `stop(k)` → True ends the run early (e.g. a closed viewer). `quiet`: the in-process
    quiet ticks (module docstring)."""
    if abs(backend.dt - rates.dt) > 1e-12:
        raise ValueError(f"backend steps {backend.dt} s but the rates say {rates.dt} s")
    n = int(round(duration / rates.dt))
    realtime = hasattr(backend, "clock_ticks")
    if quiet is not None and realtime:
        raise ValueError("quiet ticks run ahead of the clock: not on a real-time backend")
    edges, edge = push_edges(pushes, rates.dt, n), 0  # the next push edge: edges[edge]
    start = backend.clock_ticks if realtime else 0
    record = Every(rates.every("record")) if rates.record_hz else None
    active = [False] * len(pushes)
    report = max(1, n // 200)
    k, iterations = 0, 0
    with collector_paused(realtime):
        while k < n:
            pending = False
            if quiet is not None:
                limit = n if recorder is None or record is None else k + record.quiet(k)
                while edge < len(edges) and edges[edge] < k:
                    edge += 1
                limit = min(limit, edges[edge] if edge < len(edges) else n) - k
                done, pending = quiet(k, limit)
                for j in range(k, k + done):
                    quiet.report(j)
                    iterations += 1
                    if progress is not None and j % report == 0:
                        progress(j, n)
                    if stop is not None and stop(j):
                        return iterations
                k += done
                if done and not pending:
                    continue
            t = k * rates.dt
            if pending:  # quiet tick k's controller ran; no push starts or ends on it, no record
                backend.write(quiet.finish_pending())
            else:
                y = backend.read()
                backend.write(controller.step(k, t, y))
            now = [p.active(t) for p in pushes]
            if now != active:  # only touch the backend when a push starts or ends
                for robot in {p.robot for p, a, b in zip(pushes, now, active) if a != b}:
                    force = np.sum([p.force for p, a in zip(pushes, now) if a and p.robot == robot]
                                   or [(0.0, 0.0, 0.0)], axis=0)
                    backend.apply_wrench(robot, force)
                active = now
            if recorder is not None and record is not None and record(k):
                recorder(k, t, y)
            backend.step()
            iterations += 1
            if progress is not None and k % report == 0:
                progress(k, n)
            if stop is not None and stop(k):
                return iterations
            k = backend.clock_ticks - start if realtime else k + 1
    if progress is not None:
        progress(n, n)
    return iterations
