"""The team's 1 kHz tick as C calls (`team_tick.c`, built on first use, with the why).

`TeamTick(stack)` points one C struct per robot at the arrays the `TeamStack`'s own parts
already own (each filter's x, P, R and inputs, each `Legs`' state, each `RobotTerms`' outputs,
the observer's force, the stack's mounts, plan and MPC solution), so the Python reference
(`TeamStack.step` with `generated_tick=False`) and the C tick read and write the same state.
Each whole-body QP gets a second `WbcIO`, pointed at the tick's arrays (the state, the
references, the swing targets, the MPC's forces, the rods' force), so the WBC's own buffer
and its Python call stay as they are.

Per tick Python copies each measurement into its filter's inputs and calls `tick(t)` (or
`estimate`, `feet`, `control` around the planner and the MPC when they are due); `finish`
books the WBCs' statuses and returns the torques.
"""

from __future__ import annotations

import ctypes
import functools
from pathlib import Path

import numpy as np

from safecoop.codegen import build as c_build

from .. import disturbance
from ..backends.base import RobotState
from ..estimation import ROD_LENGTH_SIGMA
from ..library import LibraryError
from ..wbc import GeneratedWbcTick, WbcIO

_SOURCE = Path(__file__).with_name("team_tick.c")
_p, _d, _i = ctypes.c_void_p, ctypes.c_double, ctypes.c_int


class _Robot(ctypes.Structure):
    """`sc_robot` of team_tick.c (field order and types as there)."""

    _fields_ = [(name, _p) for name in (
        "kf_update", "kf_io", "terms", "legs_sense", "legs_update", "legs_swing", "legs_horizon", "legs", "wbc",
        "wbc_io", "kf_in", "x", "P", "R_kf", "quat", "foot_force")] + [("skip_update", _i)] + [(name, _p) for name in (
        "q", "v", "D", "H", "p_feet", "J_feet", "Jdot_v_feet", "c", "J_c", "Jdot_v_c", "R", "com_vel", "contact",
        "legs_in", "targets", "horizon", "c_ddot", "tau", "forces_out", "applied", "observed", "rod_mount", "mount_com")] + [
        (name, _d) for name in ("mass", "gravity", "com_height", "observer_gain", "friction_min")] + [("status", _i)]


class _Team(ctypes.Structure):
    """`sc_team` of team_tick.c."""

    _fields_ = [("n", _i), ("robot", ctypes.POINTER(_Robot)), ("n_rods", _i), ("rod_ends", _p),
                ("rod_length", _p), ("rod_sigma", _d), ("fuse", _p)] + [(name, _p) for name in (
                    "mounts", "phi", "u", "ref", "v_des", "f_des", "lam", "rod_force")] + [
                ("lean_max", _d), ("deadband", _d)]


@functools.cache
def _library() -> ctypes.CDLL:
    lib = ctypes.CDLL(str(c_build.build_source(_SOURCE, "safecoop_team_tick")))
    for name in ("sc_team_estimate", "sc_team_control", "sc_team_tick"):
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = _i, [ctypes.POINTER(_Team), _d]
    lib.sc_team_feet.restype, lib.sc_team_feet.argtypes = None, [ctypes.POINTER(_Team), _d]
    lib.sc_team_mpc_inputs.restype = None
    lib.sc_team_mpc_inputs.argtypes = [ctypes.POINTER(_Team), _d, _d, _i] + [_p] * 5
    return lib


def _address(library, suffix: str) -> int:
    return ctypes.cast(getattr(library.lib, f"{library.name}_{suffix}"), _p).value


def supported(stack) -> bool:
    """Can `stack`'s parts run in the C tick: generated filters, feet and whole-body QPs?"""
    return (all(getattr(e, "_generated", None) is not None for e in stack.estimators)
            and all(legs._generated is not None for legs in stack.legs)
            and all(w._tick is not None for w in stack.wbc))


class TeamTick:
    """The C tick over `stack`'s own arrays (module docstring); `supported(stack)` must hold."""

    STATUS = GeneratedWbcTick.STATUS

    def __init__(self, stack):
        n = stack.n
        self.stack, self.lib = stack, _library()
        self.q, self.v = np.zeros((n, 19)), np.zeros((n, 18))
        self.states = [RobotState(self.q[i], self.v[i]) for i in range(n)]
        self.com_vel = np.zeros((n, 3))
        self.ref, self.v_des = np.zeros((n, 3)), np.zeros((n, 3))
        self.rod_force = np.zeros((n, 3))
        self.phi = np.array(stack.phi, dtype=float)
        self._legs_in, self._targets = np.zeros((n, 27)), np.zeros((n, 3, 4, 3))
        self._c_ddot = np.zeros((n, 3))
        self.tau, self._forces_out, self._vdot = np.zeros((n, 12)), np.zeros((n, 12)), np.zeros((n, 18))
        self._foot_force = np.zeros((n, 4))
        N = stack.mpc.N
        self._horizon = np.zeros((n, 16 * N))
        # the MPC's inputs (`mpc_inputs`): x0, R_op, feet, contacts (x_des is the stack's), into
        # the MPC's own buffers (its copy onto itself is then a no-op), or for the async MPC's
        # hand-over into the tick's (the worker may be reading the MPC's)
        mpc = stack.mpc
        self._mpc_in = ((mpc._x_op, mpc._R_op, mpc._feet, mpc._contact) if stack.async_mpc is None else
                        (np.zeros(12 * n), np.zeros(9 * n), np.zeros((N, 12 * n)), np.zeros((N, 4 * n))))
        self._mpc_args = (stack.mpc.dt, N, *(a.ctypes.data for a in self._mpc_in), stack._x_des.ctypes.data)
        self._rod_ends = np.array(stack._rod_ends, dtype=np.int32).reshape(-1)
        self._rod_length = np.array([length for *_, length in stack.rods], dtype=float)
        self._wbc_io = []
        self._robots = (_Robot * n)()
        for i in range(n):
            self._robots[i] = self._robot(stack, i)
        fuse = stack._fuse_rod and _address(stack.terms[0].library, "kf_fuse_rod")
        ptr = lambda a: a.ctypes.data  # noqa: E731
        self.team = _Team(n, self._robots, len(stack.rods), ptr(self._rod_ends), ptr(self._rod_length),
                          ROD_LENGTH_SIGMA, fuse or None, ptr(stack.mounts), ptr(self.phi), ptr(stack.u),
                          ptr(self.ref), ptr(self.v_des), ptr(stack._f_des), ptr(stack._lam),
                          ptr(self.rod_force), disturbance.LEAN_MAX, disturbance.DEADBAND)
        self._ref = ctypes.byref(self.team)
        self._robot_views = [self._robots[i] for i in range(n)]  # views of the C array, kept
        self._tau_rows = list(self.tau)
        self._per_robot = list(zip((e._generated for e in stack.estimators), self._robot_views, self._foot_force))
        self._tick, self._estimate, self._control = (self.lib.sc_team_tick, self.lib.sc_team_estimate,
                                                      self.lib.sc_team_control)
        self._feet, self._inputs = self.lib.sc_team_feet, self.lib.sc_team_mpc_inputs

    def _robot(self, stack, i: int) -> _Robot:
        est, legs, wbc, terms, obs = (stack.estimators[i], stack.legs[i], stack.wbc[i], stack.terms[i],
                                      stack.observers[i])
        kf, lib, ptr = est._generated, terms.library, (lambda a: a.ctypes.data)
        # the WBC's gains and terms (its terms are the stack's terms[i]), the tick's arrays
        if wbc.terms is not terms:
            raise ValueError(f"robot {i}: its whole-body QP reads other terms than the stack evaluates")
        io = WbcIO.from_buffer_copy(wbc._tick.io)
        targets = self._targets[i]
        for field, array in (("q", self.q[i]), ("v", self.v[i]), ("contact", legs.contact),
                             ("c", self.ref[i]), ("c_dot", self.v_des[i]), ("c_ddot", self._c_ddot[i]),
                             ("R", stack._identity), ("omega", stack._zero), ("feet", targets[0]),
                             ("feet_dot", targets[1]), ("feet_ddot", targets[2]),
                             ("forces", stack._f_des[12 * i:12 * i + 12]), ("external_force", self.rod_force[i]),
                             ("external_point", stack._rod_mount[i]),
                             ("friction_axis", stack.friction_axes[i]), ("tau", self.tau[i]),
                             ("forces_out", self._forces_out[i]), ("vdot", self._vdot[i])):
            setattr(io, field, ptr(array))
        io.has_external, io.terms_given = 1, 1
        self._wbc_io.append(io)
        applied = stack._applied[i]
        return _Robot(
            kf_update=_address(lib, "kf_update"), kf_io=ctypes.addressof(kf.io), terms=_address(lib, "terms"),
            legs_sense=_address(lib, "legs_sense"), legs_update=_address(lib, "legs_update"),
            legs_swing=_address(lib, "legs_swing_targets"), legs_horizon=_address(lib, "legs_horizon"),
            legs=ctypes.addressof(legs._generated.state),
            wbc=_address(lib, "wbc"), wbc_io=ctypes.addressof(io),
            kf_in=ptr(kf._inputs), x=ptr(est.x), P=ptr(est.P), R_kf=ptr(est.R), quat=ptr(est._quat),
            foot_force=ptr(self._foot_force[i]), skip_update=0, q=ptr(self.q[i]), v=ptr(self.v[i]),
            D=ptr(terms.D), H=ptr(terms.H), p_feet=ptr(terms.p_feet), J_feet=ptr(terms.J_feet),
            Jdot_v_feet=ptr(terms.Jdot_v_feet), c=ptr(terms.c), J_c=ptr(terms.J_c),
            Jdot_v_c=ptr(terms.Jdot_v_c), R=ptr(terms.R), com_vel=ptr(self.com_vel[i]),
            contact=ptr(legs.contact), legs_in=ptr(self._legs_in[i]), targets=ptr(self._targets[i]),
            horizon=ptr(self._horizon[i]), c_ddot=ptr(self._c_ddot[i]), tau=ptr(self.tau[i]),
            forces_out=ptr(self._forces_out[i]),
            applied=ptr(applied), observed=ptr(obs.force), rod_mount=ptr(stack._rod_mount[i]),
            mount_com=ptr(stack.mount[i]), mass=stack.params[i].mass, gravity=stack.params[i].gravity,
            com_height=float(stack.com_height[i]), observer_gain=obs._gain,
            friction_min=stack.friction_min or 0.0, status=0)

    # -- one tick --------------------------------------------------------------------------
    def read(self, measurements) -> None:
        """Each measurement into its filter's inputs (and its foot forces, if it has them)."""
        for (kf, robot, force), m in zip(self._per_robot, measurements):
            robot.skip_update = getattr(m, "tick", None) is not None and not kf.interval(m)
            kf.load(m)
            if m.foot_force is not None:
                force[:] = m.foot_force
                if not robot.foot_force:
                    robot.foot_force = force.ctypes.data
            elif robot.foot_force:
                robot.foot_force = None

    def tick(self, t: float) -> int:
        return self._check(self._tick(self._ref, t))

    def estimate(self, t: float) -> None:
        self._check(self._estimate(self._ref, t))

    def feet(self, t: float) -> None:
        self._feet(self._ref, t)

    def mpc_inputs(self, t: float) -> tuple:
        """(x0, R_op, feet, contacts, x_des) for `SrbMpc.solve`, after `feet` (arrays reused)."""
        self._inputs(self._ref, t, *self._mpc_args)
        return (*self._mpc_in, self.stack._x_des)

    def control(self, t: float) -> int:
        return self._control(self._ref, t)

    def plan(self, phi: np.ndarray) -> None:
        """The plan the robots track (the stack's `phi`, rebound by the planner)."""
        self.phi[:] = phi

    def _check(self, code: int) -> int:
        """team_tick.c's codes: -(1 + 2i) robot i's filter update failed, -(2 + 2i) its terms."""
        if code < 0:
            robot, terms = divmod(-code - 1, 2)
            if terms:
                raise LibraryError(f"robot {robot}: the generated terms failed")
            raise np.linalg.LinAlgError(f"robot {robot}: the generated Kalman update failed")
        return code

    def finish(self, statuses: list, torques: list) -> None:
        """Book each WBC's tick (`WholeBodyController.record`) into `statuses` and `torques`."""
        for i, (w, robot, tau) in enumerate(zip(self.stack.wbc, self._robot_views, self._tau_rows)):
            status = self.STATUS[robot.status]
            statuses[i] = status
            fallback = w.record(status, tau)
            torques[i] = tau.copy() if fallback is None else fallback  # the caller's: C reuses tau
        for est, robot in zip(self.stack.estimators, self._robot_views):
            est.ticks += not robot.skip_update
