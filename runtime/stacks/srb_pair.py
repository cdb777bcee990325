"""Planner → pair MPC on the interconnected SRB plant (paper Sec. III-B), no whole-body layer.

Per agent i the MPC's reference is built by `locomotion.horizon_reference` from the COM
reference c_i = (φ_i − b_xy, z_nom) — φ_i the planner's point for agent i, b the rod mount
relative to the COM — and the planner's safe velocity (φ̇_s,i, 0), with constant heading
(R_des = I); φ is the plan leashed to the plant's mounts (`planner.LeashedReference`), and
the planner is fed the mounts projected on the rod (`planner.project_on_rod`) unless
`open_loop` (then it plans from its own integrated φ: what the earlier releases did). Feet: stance feet stay where they landed, a swing foot lands at its
Raibert foothold (`gait.FootPlan`); the MPC's forces are held between its ticks and zeroed on a
foot the moment it lifts off.
"""

from __future__ import annotations

import time

import numpy as np

from safecoop.models import robot as robot_models

from ..gait import FootPlan, Gait
from ..locomotion import horizon_reference
from ..mpc import SrbMpc
from ..planner import LEASH, LeashedReference, Planner, project_on_rod


class SrbPairStack:
    def __init__(self, planner: Planner, mpc: SrbMpc, rates, starts: np.ndarray, gait: Gait = Gait(),
                 open_loop: bool = False, record: list | None = None):
        self.planner, self.mpc = planner, mpc
        self.every_planner, self.every_mpc = rates.every("planner"), rates.every("mpc")
        self.planner_period = rates.period("planner")
        self.open_loop = open_loop
        self.record = record  # receives each MPC tick's inputs (benchmarks)
        self.rod_length = planner.scenario.rod_length
        self.mount_xy = np.asarray(mpc.params.mount)[:2]
        self.z0 = robot_models.load("a1").nominal_height  # the SRB pair is two A1s
        self.reference = LeashedReference(planner.scenario.starts, LEASH)
        self.phi = self.reference.phi
        self.u = np.zeros(4)
        self.feet = [FootPlan(gait, mpc.params.nominal_feet, starts[i]) for i in range(2)]
        self.x_des = np.zeros((mpc.N, 24))
        self.com_ref = np.zeros((2, 3))
        self.com_error = np.zeros((2, 3))
        self.f = np.zeros(24)
        self.contact = np.ones(8)
        self.mpc_us = 0.0
        self.mpc_statuses: dict = {}

    def step(self, k: int, t: float, plant) -> list:
        if k % self.every_planner == 0:
            if k:
                self.reference.advance(self.u, self.planner_period)
            m = plant.mount_points()
            measured = project_on_rod(m[0], m[1], self.rod_length)
            if not self.open_loop:
                self.reference.leash(measured)
            self.phi = self.reference.phi
            self.u[:] = self.planner.step(self.phi if self.open_loop else measured)
        v_des = [np.array([self.u[0], self.u[1], 0.0]), np.array([self.u[2], self.u[3], 0.0])]
        if k % self.every_mpc == 0:
            for i in range(2):
                self.com_ref[i, :2] = self.phi[2 * i:2 * i + 2] - self.mount_xy
                self.com_ref[i, 2] = self.z0
                horizon_reference(self.x_des, i, self.com_ref[i], v_des[i], plant.R[i], self.mpc.dt)
            self.com_error = plant.p - self.com_ref
            horizon = [fp.horizon(t, self.mpc.dt, self.mpc.N, plant.p[i], plant.v[i], v_des[i], 0.0,
                                  self.com_error[i]) for i, fp in enumerate(self.feet)]
            inputs = (plant.state(), plant.R_op(), np.hstack([h[0] for h in horizon]),
                      np.hstack([h[1] for h in horizon]), self.x_des)
            if self.record is not None:
                self.record.append(tuple(np.copy(a) for a in inputs))
            t0 = time.perf_counter_ns()
            sol = self.mpc.solve(*inputs)
            self.mpc_us = (time.perf_counter_ns() - t0) / 1e3
            if not sol.ok:
                self.mpc_statuses[sol.status] = self.mpc_statuses.get(sol.status, 0) + 1
            self.f = sol.f
        self.contact = np.concatenate([fp.update(t, plant.p[i], plant.v[i], v_des[i], 0.0, self.com_error[i])
                                       for i, fp in enumerate(self.feet)])
        f = self.f * np.repeat(self.contact, 3)
        feet = np.concatenate([fp.positions.ravel() for fp in self.feet])
        return [f, feet, self.contact]
