"""The loop's quiet ticks of the team in the in-process MuJoCo, as one C call (`quiet_ticks.c`, built on
first use, with the why): beside `loop.run`, which hands them over, as it binds a stack's C tick to
the backend's C reads and writes (neither a stack nor a backend of its own).

A tick is quiet when neither the planner nor the MPC is due, the rest policy does not switch,
no pose fix is fused and no asynchronous MPC is polled (`TeamStack`), and `loop.run` neither
records it nor starts or ends a push on it. `QuietTicks(backend, stack)(k, limit)` runs the
quiet ticks from k on (at most `limit`) in C, on the arrays `MujocoBackend` and `TeamTick`
already own, and does the Python bookkeeping those ticks would have done (the WBCs' and the
filters' tick counts, the fallback torques, the latency FIFO's position). The white noise is
drawn by the backend's generator in one block; a run with and without this is the same bits
(`tests/test_quiet_ticks.py`).
"""

from __future__ import annotations

import ctypes
import functools
from pathlib import Path

import mujoco
import numpy as np

from safecoop.codegen import build as c_build

_SOURCE = Path(__file__).with_name("quiet_ticks.c")
_p, _i = ctypes.c_void_p, ctypes.c_int
NON_FINITE_TORQUE = -1000  # quiet_ticks.c: -1000 - r, robot r's torques were not finite


class _Quiet(ctypes.Structure):
    """`sc_quiet` of quiet_ticks.c (field order and types as there)."""

    _fields_ = [("n", _i)] + [(name, _p) for name in (
        "team", "tick", "io", "read", "write", "model", "data", "step1", "step2", "measured", "foot_force", "rows",
        "tau", "last_tau")] + [("per_tick", _i), ("delay_rows", _p)] + [(name, _i) for name in (
            "delay_length", "nu", "head", "started")] + [(name, _p) for name in ("staged", "ctrl", "ctrl_ids")]


@functools.cache
def _library() -> ctypes.CDLL:
    lib = ctypes.CDLL(str(c_build.build_source(_SOURCE, "safecoop_quiet_ticks")))
    lib.sc_quiet_ticks.restype = _i
    lib.sc_quiet_ticks.argtypes = [ctypes.POINTER(_Quiet), _i, _i, ctypes.c_double, _p, _p, ctypes.POINTER(_i)]
    return lib


_MUJOCO_LIBRARY = Path(mujoco.__file__).parent / f"libmujoco.so.{mujoco.__version__}"


@functools.cache
def _mujoco_library() -> ctypes.CDLL:
    """The MuJoCo library the Python bindings load (the same copy: its model and data)."""
    return ctypes.CDLL(str(_MUJOCO_LIBRARY))


def _address(fn) -> int:
    return ctypes.cast(fn, _p).value


class QuietTicks:
    """`(k, limit) → (done, pending)`: ticks k … k + done − 1 ran whole; `pending`: tick k + done's
    controller ran too but did not finish (a whole-body QP, the filter, the terms or the torques
    failed), and the caller, once it has booked the done ticks, takes its torques from
    `finish_pending()`, writes them and steps. `report(j)` sets the stack's control time of quiet
    tick j (the C tick's alone; a Python tick's `control_us` is its whole `TeamStack.step`).
    `horizon(k)`, if given, caps the ticks a call runs from k: a `stop` rule that may end the run
    on one of them (`cooperative._Settled`), so that neither the plant nor the controllers run
    past the tick the run ends on."""

    @staticmethod
    def supported(backend, stack) -> bool:
        """Can `stack` on `backend` take quiet ticks in C: the team's C tick on an in-process MuJoCo?"""
        from .backends.mujoco_backend import MujocoBackend

        return (isinstance(backend, MujocoBackend) and stack._tick is not None
                and stack.n == backend.n_robots and _MUJOCO_LIBRARY.exists())

    def __init__(self, backend, stack, horizon=None):
        if not self.supported(backend, stack):
            raise ValueError("quiet ticks need the team's C tick on the in-process MuJoCo backend")
        self.backend, self.stack, self.horizon = backend, stack, horizon
        tick, n = stack._tick, stack.n
        mj, io = _mujoco_library(), backend._io_lib
        self._measured = (ctypes.c_void_p * n)(*(kf._measured.ctypes.data for kf, _, _ in tick._per_robot))
        self._rows = np.zeros((n, 38))
        self._last_tau = np.zeros((n, 12))
        self._per_tick = len(backend._noise_scale)
        self._ctrl_ids = np.ascontiguousarray(backend._ctrl_all, dtype=np.int32)
        delay = backend._delay
        self._quiet = _Quiet(
            n=n, team=ctypes.addressof(tick.team), tick=_address(tick.lib.sc_team_tick),
            io=ctypes.addressof(backend._io), read=_address(io.sc_mujoco_read), write=_address(io.sc_mujoco_write),
            model=backend.model._address, data=backend.data._address, step1=_address(mj.mj_step1),
            step2=_address(mj.mj_step2), measured=ctypes.cast(self._measured, _p),
            foot_force=tick._foot_force.ctypes.data, rows=self._rows.ctypes.data, tau=tick.tau.ctypes.data,
            last_tau=self._last_tau.ctypes.data, per_tick=self._per_tick,
            delay_rows=delay._rows.ctypes.data if delay is not None else None,
            delay_length=len(delay._rows) if delay is not None else 0, nu=backend.model.nu,
            staged=backend._staged.ctypes.data, ctrl=backend.data.ctrl.ctypes.data,
            ctrl_ids=self._ctrl_ids.ctypes.data)
        self._ref, self._fn = ctypes.byref(self._quiet), _library().sc_quiet_ticks
        self._code = _i(0)
        self._us, self._k0, self._done = np.zeros(0), 0, 0

    def __call__(self, k: int, limit: int) -> tuple[int, bool]:
        count = min(limit, self.stack.quiet_ticks(k))
        if self.horizon is not None:
            count = min(count, self.horizon(k))
        tick = self.stack._tick
        if count <= 0 or any(robot.skip_update for robot in tick._robot_views):
            return 0, False  # (a robot clock's repeated state: Python's tick skips its update)
        backend, stack, delay = self.backend, self.stack, self.backend._delay
        rng = backend._rng
        before = rng.bit_generator.state
        white = rng.standard_normal((count, self._per_tick))
        white *= backend._noise_scale
        us = np.empty(count)
        if delay is not None:
            self._quiet.head, self._quiet.started = delay._head, int(delay._started)
        done = self._fn(self._ref, k, count, stack.dt, white.ctypes.data, us.ctypes.data, ctypes.byref(self._code))
        if delay is not None:
            delay._head, delay._started = self._quiet.head, bool(self._quiet.started)
        if done < count:  # the stream as if only ticks k … k + done had drawn their noise
            rng.bit_generator.state = before
            rng.standard_normal((done + 1) * self._per_tick)
        self._us, self._k0, self._done = us, k, done
        if done:
            for w, tau in zip(stack.wbc, self._last_tau):
                w.record_solved(done, tau)
            for est in stack.estimators:
                est.ticks += done
            stack.wbc_status[:] = ["solved"] * stack.n
            stack.torques = [tau.copy() for tau in self._last_tau]
        return done, done < count

    def finish_pending(self) -> list:
        """The torques of the tick after the last call's quiet ones, whose controller ran in C
        but did not finish: its failed whole-body QPs booked and answered (`TeamTick.finish`),
        or its failed filter or terms raised, as the Python tick does."""
        stack, done = self.stack, self._done
        code = self._code.value
        if NON_FINITE_TORQUE < code < 0:
            stack._tick._check(code)
        torques = [None] * stack.n
        stack._tick.finish(stack.wbc_status, torques)
        stack.torques, stack.control_us = torques, float(self._us[done])
        return torques

    def report(self, j: int) -> None:
        self.stack.control_us = float(self._us[j - self._k0])
