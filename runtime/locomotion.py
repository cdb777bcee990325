"""Feet and references of a walking robot, shared by every stack (beside `gait.py`).

Swing feet follow Bézier curves from their lift-off point to the Raibert foothold at stance
height h_f (the ball's centre, the robot's `foot_radius`): smoothstep in x, y (cubic Bézier
0, 0, 1, 1, zero velocity at both ends) and in z

    z(s) = z₀ + (h_f − z₀) b(s) + 16 H s²(1 − s)² + v_td T s²(1 − s),   s ∈ [0, 1]

(b the smoothstep, H = SWING_HEIGHT, T the swing time): the last term makes the foot arrive
moving down at v_td = TOUCHDOWN_VELOCITY [m/s] instead of at rest, so it does touch, and
gently (the bump alone, aimed at z = 0, the ball's centre 2 cm into the ground, hit it at
≈1.5 m/s).

Contact is sensed, not assumed: a scheduled stance foot carries load (`contact`, what the
MPC's first step and the whole-body QP use) from the first tick its force sensor reads more
than TOUCH_FORCE until its lift-off. Until then it is *late*: it keeps descending at v_td
below its foothold with no force on it, and the other feet carry the robot. (Loading a foot
that is still in the air makes the leg stamp: a pushed A1 landed late by 20–50 ms, the
controller asked 250 N of the airborne foot, and the landing impacts of 400–600 N threw the
trunk 15 cm up until it tipped.) Without force sensors (`foot_force=None`) the schedule is
the contact.

`Legs(…, library=…)` runs every method as one call into the robot's generated library
(`codegen/templates/_legs.c.j2`: the same rules, on this object's arrays, in place); without a
library the numpy methods here are the reference the tests compare it against.

`horizon_reference` is the MPC's reference, the one place it is built:

    p_k = anchor + k Δt v,  v_k = v,  ξ_k = log(R_nowᵀ R_z(ψ + k Δt ω_z)),  ω_k = R_nowᵀ (0, 0, ω_z)

for k = 1 … N (positions [m], velocities [m/s], ξ the SRB's rotation-error coordinates).
"""

from __future__ import annotations

import ctypes
from dataclasses import replace

import numpy as np

from safecoop.models import robot as robot_models

from .gait import Gait, foot_horizon
from .srb import log_so3, rot_z

SWING_HEIGHT = 0.08  # [m]
TOUCHDOWN_VELOCITY = 0.3  # [m/s], downward, at the end of a swing and while a foot is late
TOUCH_FORCE = 15.0  # [N] sensed normal force of a foot on the ground (sensor noise σ ≈ 2 N)


def bezier_swing(p0, p1, s, T, v_touchdown: float = TOUCHDOWN_VELOCITY):
    """Position, velocity, acceleration along the swing at phase s ∈ [0, 1] of duration T."""
    s = min(max(s, 0.0), 1.0)
    b, db, ddb = 3 * s**2 - 2 * s**3, (6 * s - 6 * s**2) / T, (6 - 12 * s) / T**2
    c = v_touchdown * T  # touchdown term c s²(1 − s): zero at both ends, slope −c at s = 1
    z, dz, ddz = (16 * SWING_HEIGHT * s**2 * (1 - s) ** 2 + c * (s**2 - s**3),
                  (32 * SWING_HEIGHT * s * (1 - s) * (1 - 2 * s) + c * (2 * s - 3 * s**2)) / T,
                  (32 * SWING_HEIGHT * (1 - 6 * s + 6 * s**2) + c * (2 - 6 * s)) / T**2)
    d = p1 - p0
    pos = p0 + d * b
    pos[2] += z
    vel = d * db
    vel[2] += dz
    acc = d * ddb
    acc[2] += ddz
    return pos, vel, acc


class Legs:
    """One robot's feet: sensed contacts, lift-off points, Raibert footholds, swing targets, the
    MPC's foot horizon. `library` (a robot's `GeneratedLibrary`): each method is one generated
    call (module docstring)."""

    def __init__(self, gait: Gait, nominal: np.ndarray, foot_height: float | None = None, library=None):
        # stance foot points stand at the ball's radius (default the A1's)
        foot_height = robot_models.load("a1").foot_radius if foot_height is None else foot_height
        self.gait, self.nominal, self.foot_height = gait, nominal, foot_height
        self._trot = gait  # `set_standing` switches between it and standing
        self._lift = np.zeros((4, 3))
        self._landing = np.zeros((4, 3))  # the foothold each stance foot was sent to
        self._scheduled = np.ones(4)
        self._lifted, self._landed = np.zeros(4, dtype=bool), np.zeros(4, dtype=bool)  # this tick's schedule changes
        self.contact = np.ones(4)  # on the ground and carrying load
        self.late = np.zeros(4, dtype=bool)  # scheduled stance, not touched yet
        self.footholds = np.zeros((4, 3))
        self._generated = _GeneratedLegs(self, library) if library is not None else None

    def set_standing(self, standing: bool) -> None:
        """Stand on four feet (every leg scheduled stance: the gait's duty factor 1) or trot
        with the gait it was made with again; switch at a trot boundary (`rest.RestPolicy.due`),
        so no leg is in the middle of a swing."""
        self.gait = replace(self._trot, duty=1.0) if standing else self._trot
        if self._generated is not None:
            self._generated.state.duty = self.gait.duty

    def sense(self, t: float, foot_force=None) -> np.ndarray:
        """Contacts at t (module docstring), from the schedule and the foot force sensors [N];
        before the estimator, which uses them too."""
        if self._generated is not None:
            return self._generated.sense(t, foot_force)
        scheduled = self.gait.contact(t)
        self._lifted = (scheduled == 0) & (self._scheduled > 0)
        self._landed = (scheduled > 0) & (self._scheduled == 0)
        self._scheduled = scheduled
        if foot_force is None:
            self.contact = scheduled
        else:  # loaded from the first touch until lift-off
            self.contact = scheduled * np.maximum(self.contact, np.asarray(foot_force) > TOUCH_FORCE)
        self.late = (scheduled > 0) & (self.contact == 0)
        return self.contact

    def update(self, t, feet_now, com, com_vel, v_ref, yaw, com_error, lean=None) -> None:
        """After `sense`: records lift-off points and this tick's footholds, shifted by `lean`
        [m] (`disturbance.lean`)."""
        if self._generated is not None:
            return self._generated.update(t, feet_now, com, com_vel, v_ref, yaw, com_error, lean)
        self._lift[self._lifted] = feet_now[self._lifted]
        self._landing[self._landed] = self.footholds[self._landed]  # last tick's: the one it flew to
        self.footholds = self.gait.footholds(t, com, com_vel, v_ref, yaw, self.nominal, com_error, lean)
        self.footholds[:, 2] = self.foot_height

    def horizon(self, t: float, dt: float, n: int, feet_now: np.ndarray):
        """(n, 12) feet and (n, 4) contacts: stance feet stay, landing feet use their footholds;
        a late foot carries nothing in the first step (it is expected to land after it)."""
        if self._generated is not None:
            return self._generated.horizon(t, dt, n, feet_now)
        feet, contacts = foot_horizon(self.gait, t, dt, n, feet_now, self._scheduled == 0, self.footholds)
        feet = feet.reshape(n, 4, 3)
        feet[:, self.late] = self._landing[self.late]  # the horizon (30 ms) ends before its lift-off
        contacts[0, self.late] = 0.0
        return feet.reshape(n, 12), contacts

    def swing_targets(self, t: float):
        """(4, 3) position, velocity, acceleration targets of the swing and late feet (zeros
        for feet carrying load)."""
        if self._generated is not None:
            return self._generated.swing_targets(t)
        pos, vel, acc = np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((4, 3))
        duty, period = self.gait.duty, self.gait.period
        swing_time = (1 - duty) * period
        phase = self.gait.phase(t)
        for leg in np.flatnonzero(self._scheduled == 0):
            s = (phase[leg] - duty) / (1 - duty)
            pos[leg], vel[leg], acc[leg] = bezier_swing(self._lift[leg], self.footholds[leg], s, swing_time)
        for leg in np.flatnonzero(self.late):  # on down from the foothold at v_td
            pos[leg] = self._landing[leg]
            pos[leg, 2] -= TOUCHDOWN_VELOCITY * phase[leg] * period
            vel[leg, 2] = -TOUCHDOWN_VELOCITY
        return pos, vel, acc


class LegsState(ctypes.Structure):
    """`safecoop_<robot>_legs` of the generated robot header (field order and types as there)."""

    _p, _d = ctypes.c_void_p, ctypes.c_double
    _fields_ = [("period", _d), ("duty", _d), ("raibert_gain", _d), ("position_gain", _d),
                ("offsets", _p), ("nominal", _p), ("foot_height", _d), ("swing_height", _d),
                ("touchdown_velocity", _d), ("touch_force", _d), ("lift", _p), ("landing", _p),
                ("footholds", _p), ("scheduled", _p), ("contact", _p), ("lifted", _p),
                ("landed", _p), ("late", _p)]


class _GeneratedLegs:
    """`Legs`' methods as calls into the robot's generated library, on the Legs' own arrays
    (they are never rebound, so the pointers stay valid)."""

    def __init__(self, legs: Legs, library):
        g = legs.gait
        self._offsets = np.array(g.offsets, dtype=float)
        self._nominal = np.ascontiguousarray(legs.nominal, dtype=float)
        self.legs = legs
        self.state = LegsState(
            period=g.period, duty=g.duty, raibert_gain=g.raibert_gain, position_gain=g.position_gain,
            offsets=self._offsets.ctypes.data, nominal=self._nominal.ctypes.data,
            foot_height=legs.foot_height, swing_height=SWING_HEIGHT,
            touchdown_velocity=TOUCHDOWN_VELOCITY, touch_force=TOUCH_FORCE,
            **{name: getattr(legs, attr).ctypes.data for name, attr in (
                ("lift", "_lift"), ("landing", "_landing"), ("footholds", "footholds"),
                ("scheduled", "_scheduled"), ("contact", "contact"), ("lifted", "_lifted"),
                ("landed", "_landed"), ("late", "late"))})
        self._ref = ctypes.byref(self.state)
        name = library.name
        self._sense = getattr(library.lib, f"{name}_legs_sense")
        self._update = getattr(library.lib, f"{name}_legs_update")
        self._horizon = getattr(library.lib, f"{name}_legs_horizon")
        self._swing = getattr(library.lib, f"{name}_legs_swing_targets")
        for fn, args in ((self._sense, [ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p]),
                         (self._update, [ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p, ctypes.c_double]),
                         (self._horizon, [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int,
                                          ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]),
                         (self._swing, [ctypes.c_void_p, ctypes.c_double] + [ctypes.c_void_p] * 3)):
            fn.restype, fn.argtypes = None, args
        self._force = np.zeros(4)
        self._inputs = np.zeros(27)  # feet_now, com, com_vel, v_ref, com_error, lean
        self._zero = np.zeros(3)
        self._targets = np.zeros((3, 4, 3))
        self._target_ptrs = [self._targets[i].ctypes.data for i in range(3)]

    def sense(self, t, foot_force):
        if foot_force is None:
            self._sense(self._ref, t, None)
        else:
            self._force[:] = foot_force
            self._sense(self._ref, t, self._force.ctypes.data)
        return self.legs.contact.copy()  # as the reference: the caller's own array

    def update(self, t, feet_now, com, com_vel, v_ref, yaw, com_error, lean):
        zero = self._zero
        np.concatenate((np.ravel(feet_now), com, com_vel, v_ref, zero if com_error is None else com_error,
                        zero if lean is None else lean), out=self._inputs)
        self._update(self._ref, t, self._inputs.ctypes.data, yaw)

    def horizon(self, t, dt, n, feet_now):
        feet, contacts = np.empty((n, 12)), np.empty((n, 4))
        now = np.ascontiguousarray(feet_now, dtype=float)
        self._horizon(self._ref, t, dt, n, now.ctypes.data, feet.ctypes.data, contacts.ctypes.data)
        return feet, contacts

    def swing_targets(self, t):
        self._swing(self._ref, t, *self._target_ptrs)
        return self._targets[0].copy(), self._targets[1].copy(), self._targets[2].copy()  # callers keep them


def horizon_reference(x_des: np.ndarray, agent: int, anchor, v, R_now: np.ndarray, dt: float,
                      yaw: float = 0.0, wz: float = 0.0) -> None:
    """Fill agent's 12 columns of the (N, 12·n) reference in place (see the module docstring)."""
    N = x_des.shape[0]
    block = x_des[:, 12 * agent:12 * agent + 12]
    tk = dt * np.arange(1, N + 1)
    block[:, 0:3] = np.asarray(anchor) + np.outer(tk, v)
    block[:, 3:6] = v
    if wz == 0.0:
        block[:, 6:9] = log_so3(R_now.T @ rot_z(yaw))
    else:
        for k in range(N):
            block[k, 6:9] = log_so3(R_now.T @ rot_z(yaw + wz * tk[k]))
    block[:, 9:12] = R_now.T @ np.array([0.0, 0.0, wz])


def com_acceleration(forces: np.ndarray, mass: float, gravity: float, external=None) -> np.ndarray:
    """c̈ [m/s²] that the MPC's foot forces (and a known external force [N]) imply for one robot."""
    a = forces.reshape(4, 3).sum(axis=0)
    if external is not None:
        a = a + external
    a = a / mass
    a[2] -= gravity
    return a
