"""One quadruped (the A1, Go1, Go2, …) following a velocity command: estimator → single-agent MPC → whole-body QP.

The planner is bypassed: a body-frame command (v_x, v_y, ω_z) is integrated into the
reference at the base rate, p_ref ← p_ref + Δt R_z(ψ_ref)(v_x, v_y), ψ_ref ← ψ_ref + Δt ω_z, at
the nominal trunk height (paper Sec. V); the MPC (every `rates.every("mpc")` ticks) tracks it,
the whole-body QP (every tick) turns its forces into torques. The state comes from the
estimator (`stacks.estimators`), never from the simulator; contacts from the foot force
sensors (`locomotion.Legs`); footholds lean into a sustained push (`disturbance`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from safecoop.models import robot as robots

from .. import disturbance
from ..gait import Gait
from ..library import RobotTerms, load_robot_library, load_srb_library
from ..locomotion import Legs, com_acceleration, horizon_reference
from ..loop import Every
from ..mpc import ROBOT_ROTATION_WEIGHT, MpcWeights, SrbMpc
from ..srb import SrbParams, rot_z
from ..wbc import WbcTargets, WholeBodyController


@dataclass(frozen=True)
class Command:
    vx: float = 0.0  # [m/s], body frame
    vy: float = 0.0
    wz: float = 0.0  # [rad/s]


class SingleRobotStack:
    def __init__(self, estimator, rates, gait: Gait = Gait(), command=lambda t: Command(),
                 robot: str = "a1"):
        srb, full_order = load_srb_library(), load_robot_library(robot)
        self.robot = robots.load(robot)
        self.params = SrbParams.from_library(full_order)  # one robot: no rod, the mount unused
        self.every_mpc = rates.every("mpc")
        self._mpc_due = Every(self.every_mpc)
        self.mpc = SrbMpc(srb, self.params, 1, dt=rates.period("mpc"),
                          weights=MpcWeights(rotation=ROBOT_ROTATION_WEIGHT))  # delay margin: mpc.py
        self.terms = RobotTerms(full_order)
        self.wbc = WholeBodyController(self.terms, robot=self.robot)
        self.legs = Legs(gait, self.params.nominal_feet, self.robot.foot_radius, library=full_order)
        self.gait, self.dt = gait, rates.dt
        self.estimator = estimator
        self.command = command  # t → Command
        self.com_height = self.robot.nominal_height + full_order.entry["robot"]["com_in_base"][2]
        self.observer = disturbance.ExternalForceObserver(self.params.mass, rates.dt, self.com_height,
                                                          self.params.gravity)
        self.friction_axis = np.array([1.0, 0.0])  # the friction pyramids' axis (`disturbance`)
        self._ref = None
        self._f_des = np.zeros(12)
        self._x_des = np.zeros((self.mpc.N, 12))
        self.state = None  # the estimate of the last tick
        self.last = None  # the last WBC result
        self.mpc_ok = True  # the last MPC solve's
        self.control_us = 0.0

    def health(self) -> tuple:
        """(estimates, WBC statuses, MPC ok) of the last tick, for `fault_policy`."""
        return [self.state], [self.last.status], self.mpc_ok

    def step(self, k: int, t: float, measurements) -> list:
        t0 = time.perf_counter_ns()
        cmd = self.command(t)
        m = measurements[0]
        contact = self.legs.sense(t, m.foot_force)
        self.state = self.estimator.update(m, contact)
        q, v = self.state.q, self.state.v
        T = self.terms(q, v)
        com, com_vel = T.c.copy(), T.J_c @ v
        R = T.R.copy()
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
        if self._ref is None:
            self._ref = {"p": np.array([com[0], com[1], self.com_height]), "yaw": 0.0}
        ref = self._ref
        v_ref = rot_z(ref["yaw"]) @ np.array([cmd.vx, cmd.vy, 0.0])
        feet_now = T.p_feet.reshape(4, 3).copy()
        applied = self._f_des if self.last is None or self.last.forces is None else self.last.forces
        self.observer.update(m.accelerometer, R, applied)
        self.legs.update(t, feet_now, com, com_vel, v_ref, yaw, com - ref["p"], self.observer.lean())
        if self._mpc_due(k):  # the push as a known force, the pyramids turned onto it (`stacks.team`)
            push = disturbance.push(self.observer.force)
            self.friction_axis[:] = disturbance.friction_axis(push)
            self.mpc.set_known_forces(push[None])
            self.mpc.set_friction_axes(self.friction_axis[None])
            self.mpc.set_observed_vertical_forces(self.observer.force[2:])
            feet, contacts = self.legs.horizon(t, self.mpc.dt, self.mpc.N, feet_now)
            horizon_reference(self._x_des, 0, ref["p"], v_ref, R, self.mpc.dt, ref["yaw"], cmd.wz)
            x0 = np.concatenate([com, com_vel, np.zeros(3), v[3:6]])
            sol = self.mpc.solve(x0, R.ravel(order="F"), feet, contacts, self._x_des)
            self._f_des, self.mpc_ok = sol.f, sol.ok
        ref["p"] = ref["p"] + self.dt * v_ref  # the reference moves at the base rate
        ref["yaw"] += self.dt * cmd.wz
        pos, vel, acc = self.legs.swing_targets(t)
        targets = WbcTargets(c=ref["p"].copy(), c_dot=v_ref,
                             c_ddot=com_acceleration(self._f_des, self.params.mass, self.params.gravity),
                             R=rot_z(ref["yaw"]), omega=np.array([0.0, 0.0, cmd.wz]), feet=pos,
                             feet_dot=vel, feet_ddot=acc, forces=self._f_des, friction_axis=self.friction_axis)
        self.last_inputs = (contact, targets)  # for replay benchmarks
        self.last = self.wbc.solve(q, v, contact, targets, evaluated=True)
        self.control_us = (time.perf_counter_ns() - t0) / 1e3
        return [self.last.tau]
