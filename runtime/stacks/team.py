"""Quadrupeds on rods — the paper's pair on one rod, or N on any rod graph (A1s, or any robots
of `models/robots/`): estimators → planner → interconnected-SRB MPC → one whole-body QP each.

The pair runs the paper's planner (`planner.Planner`) and the generated pair MPC tick; N robots
run the formation planner (`formation_planner.FormationPlanner`: the pair's rows rod by rod) and the
N-body MPC (`formation_srb.FormationModel`, PIQP), with every rod's force (m_i − m_j)λ_r at
its robots' mounts. What follows is said of the pair and holds rod by rod.

Rates (`loop.Rates`): estimators and WBCs every base tick (1 kHz), the planner at the scenario's
rate, the interconnected-SRB MPC at 200 Hz. Each planner tick takes the estimated rod mounts
m_i = p_i + R_i b_i (p_i the base, b_i the robot's `rod_mount`), projects them on the
rod (`planner.project_on_rod`: why, in its docstring; `formation_planner.project_on_rods` for
N) and plans from there, so a push or a
tracking error is seen by the CBFs — the paper's ISSf setting, in which the robots' tracking
error is the planner's input disturbance. The robots track the plan leashed to the
measurement (`planner.LeashedReference`, δ = LEASH). The two Kalman filters share the rod as
a measurement every tick (`estimation.fuse_rod_length`), so their mounts stay a rod apart.
Contacts come from the foot force sensors (`locomotion.Legs`); each robot's footholds lean
into the sustained external force it measures (`disturbance`: a push, and the rod's pull), and
what it measures beyond the rods' planned force is its push: the MPC takes it as a known force
and both QPs turn their friction pyramids onto it (`_observe_pushes`).
`open_loop=True` instead plans from the planner's own integrated φ (what the earlier releases
did); an explicit option, not a fallback.

References: COM_i = (φ_ref,i − b'_xy, z_nom) (b' the mount from the COM, the manifest's), R_des = I (constant heading), v_des = (φ̇_s,i, 0);
the WBCs take the MPC's forces for their robot and the rod force the MPC planned,
F_i = (m_i − m_j)λ at the mount, both as a known external force in the dynamics and in the
COM acceleration target c̈_i = (Σf_i + F_i)/m − g, so the two agree whatever λ is.

One deviation from the paper's MPC weights, measured: with R_λ = 10⁴ the MPC satisfies
Λ̈ = 0 with the feet instead of the rod (λ is expensive, GRFs are not), so every measured
wobble of the mounts (6.8 cm above the COMs of trotting trunks) turns into antisymmetric
GRFs; in MuJoCo that excites the rod-yaw mode until the pair falls (a pure 45° rotation of
the rod: 1.15 m RMS error and a fall within 6 s). With R_λ = 10⁻² the same run tracks to
2.5 cm, as does a pair of single-agent MPCs; on the SRB plant both values work.

A second one, measured under pushes: the paper weighs the lateral COM position with
Q_y = 3·10⁷, ten times the height (Q_z = 3·10⁶). Under a 60 N sideways push the MPC then buys
lateral friction with normal force — 340 N on a diagonal pair (2.8 m g) for 200 N sideways —
and throws the trunk 10 cm up into a flight phase; pushed at t = 16 s the pair fell. With
Q_y = Q_z = 3·10⁶ the same push at t = 15, 16, 17 or 18 s is survived, clear by truth.

A third, measured under delay (every measurement n ticks old, in process): with the paper's
Q_ξ = 10⁸ (10¹⁰ times the force weight) the MPC corrects any trunk tilt within its 30 ms
horizon, a near-deadbeat loop that the 5 ms hold of its forces already strains. 2 ticks of delay
walk, 3 fall (both robots, within 3 s). With Q_ξ = 10⁶, 6 ticks walk and 8 fall; undelayed, paper-4
ends as before (goal 0.050 m, min h 0.255 m), and the push at 16 s is survived. A real link adds
1–2 ms to the loop, the twin's `latency=0.002` 2 ms more.
"""

from __future__ import annotations

import time

import numpy as np

from safecoop.models import robot as robot_models
from safecoop.models.world import GROUND_FRICTION

from .. import disturbance, margins
from ..async_mpc import AsyncMpc
from ..estimation import LegKalmanFilter, fuse_rod_length, within_friction
from ..formation_planner import project_on_rods
from ..formation_srb import rod_forces
from ..gait import Gait
from ..library import RobotTerms, load_robot_library, load_srb_library
from ..locomotion import Legs, com_acceleration, horizon_reference
from ..loop import Every
from ..mpc import ROBOT_ROTATION_WEIGHT, MpcWeights, SrbMpc
from ..planner import LEASH, LeashedReference, project_on_rod
from ..pose_fix import PoseFixes
from ..rest import RestPolicy
from ..srb import SrbParams
from ..wbc import WbcGains, WbcTargets, WholeBodyController
from . import team_tick
from .team_tick import TeamTick

ROD_MULTIPLIER_WEIGHT = 1e-2  # R_λ for the MuJoCo pair (paper: 1e4; see the module docstring)
POSITION_WEIGHTS = (3e5, 3e6, 3e6)  # Q_φCOM for the MuJoCo pair (paper: 10⁵·diag(3, 300, 30); docstring)
MPC_STALE_TICKS = 25  # forces older than this [base ticks] count as a failed MPC (`async_mpc`)
FIRST_MPC_WAIT_S = 0.02  # how long the first tick waits for the worker's first forces [s]


class TeamStack:
    """`planner` is a pair `Planner` (two robots, one rod) or a `FormationPlanner` (its
    formation's agents and rods); `robots` names one robot model per agent. `generated_tick`
    (default): the 1 kHz part of every tick in C (`team_tick`), when the estimators, feet and
    whole-body QPs are the generated ones; False: `step` in Python, the reference. `rest`
    (default): stand on four feet while the planner asks for no motion (`rest.RestPolicy`)."""

    def __init__(self, planner, estimators: list, rates, gait: Gait = Gait(),
                 open_loop: bool = False, robots: tuple = ("a1", "a1"), async_mpc: bool = False,
                 generated_tick: bool = True, rest: bool = True):
        srb = load_srb_library()
        self.formation = getattr(planner, "formation", None)  # None: the paper's pair
        if self.formation is None:
            self.rods, starts = ((0, 1, planner.scenario.rod_length),), planner.scenario.starts
        else:
            self.rods = tuple((*rod.agents, rod.length) for rod in self.formation.rods)
            starts = self.formation.starts.ravel()
        self._rod_ends = tuple((i, j) for i, j, _ in self.rods)
        self.n = n = len(starts) // 2
        if len(robots) != n or len(estimators) != n:
            raise ValueError(f"{n} agents need {n} robots and estimators, got {len(robots)} and {len(estimators)}")
        self.robots = [robot_models.load(name) for name in robots]
        full_order = [load_robot_library(name) for name in robots]
        com_in_base = np.array([lib.entry["robot"]["com_in_base"] for lib in full_order])
        self._rod_mount = np.array(robot_models.rod_mounts(self.robots))  # per robot, trunk frame [m]
        self.mount = self._rod_mount - com_in_base  # from each COM, trunk frame (the SRB model's)
        self.params = [SrbParams.from_library(lib, mount=tuple(b)) for lib, b in zip(full_order, self.mount)]
        self.planner, self.estimators = planner, estimators
        self.every_planner, self.every_mpc = rates.every("planner"), rates.every("mpc")
        self._planner_due, self._mpc_due = Every(self.every_planner), Every(self.every_mpc)
        self.planner_period = rates.period("planner")
        # the floor's friction the MPC and the whole-body QPs assume (a pair's scenario says it)
        mu = GROUND_FRICTION if self.formation is not None else planner.scenario.ground_friction
        # the floor's lowest friction, below μ: a foot pressed sideways beyond it may slip, and the
        # filters do not take it as standing still (`estimation.within_friction`); None: off
        self.friction_min = None if self.formation is not None else planner.scenario.ground_friction_min
        self.mpc = SrbMpc(srb, self.params, n, dt=rates.period("mpc"), mu=mu,
                          weights=MpcWeights(position=POSITION_WEIGHTS, rotation=ROBOT_ROTATION_WEIGHT,
                                            multiplier=ROD_MULTIPLIER_WEIGHT),
                          rods=self._rod_ends,
                          solver="generated" if self.formation is None else "piqp")
        # real time: the MPC on its own thread (`async_mpc`), the loop never waits for it
        self.async_mpc = AsyncMpc(self.mpc) if async_mpc else None
        self._submitted_tick = self._adopted_tick = 0
        self._adopted = False  # has any MPC solution been applied yet
        self.terms = [RobotTerms(lib) for lib in full_order]
        self.wbc = [WholeBodyController(t, WbcGains(mu=mu), robot=r) for t, r in zip(self.terms, self.robots)]
        self.legs = [Legs(gait, p.nominal_feet, r.foot_radius, library=lib)
                     for p, r, lib in zip(self.params, self.robots, full_order)]
        self._applied = [np.zeros(12) for _ in range(n)]  # last tick's ground forces per robot [N]
        self.gait = gait
        self.open_loop = open_loop
        self._fuse_rod = all(isinstance(e, LegKalmanFilter) for e in estimators)
        self.reference = LeashedReference(starts, LEASH)
        self.phi = self.reference.phi  # what the robots track
        self.measured_phi = np.array(starts, dtype=float)  # the planner's input
        self.u = np.zeros(2 * n)  # its safe velocity [m/s]
        self.margin = 0.0  # δ the planner's obstacle rows keep on the estimate [m] (`margins`)
        if self.formation is None:  # what the rows are given: δ kept ahead of while it grows
            cfg = planner.config
            self._rows_margin = margins.RowsMargin(self.planner_period, min(cfg.alpha_agent, cfg.alpha_co))
        # stand on four feet when asked not to move (`rest`); the leg filters then stop drifting
        self.rest = RestPolicy(gait, rates.dt) if rest else None
        self.standing, self.rest_switches, self.dt = False, 0, rates.dt
        self.pose_source = self.pose_fixes = None  # `use_pose_fixes`
        self.com_height = np.array([r.nominal_height for r in self.robots]) + com_in_base[:, 2]
        self.observers = [disturbance.ExternalForceObserver(p.mass, rates.dt, h, p.gravity)
                          for p, h in zip(self.params, self.com_height)]
        self._rod_seen = np.zeros((n, 3))  # the rods' planned force through the observer's low-pass [N]
        self.pushes = np.zeros((n, 3))  # each robot's observed push [N] (`_observe_pushes`)
        self._unmodelled = np.zeros((n, 3))  # what each observer reads beyond the rods' force [N]
        self.friction_axes = np.tile([1.0, 0.0], (n, 1))  # each robot's friction pyramid axis
        self._rod_gain = min(1.0, rates.period("mpc") / disturbance.TAU)
        self._x_des = np.zeros((self.mpc.N, 12 * n))
        self._f_des = np.zeros(12 * n)
        self._lam = np.zeros(len(self.rods))
        self.states = [None] * n  # the estimates of the last tick
        self.mounts = np.zeros((n, 3))  # estimated mounts [m]
        self.wbc_status = ["solved"] * n
        self.mpc_ok = True
        self.torques = [np.zeros(12) for _ in range(n)]
        self._identity, self._zero = np.eye(3), np.zeros(3)
        self.control_us = 0.0
        self._tick = TeamTick(self) if generated_tick and team_tick.supported(self) else None
        if self._tick is not None:
            self.states = self._tick.states

    def _adopt(self, sol, tick: int) -> None:
        """Apply an MPC solution from inputs taken at base tick `tick`."""
        self.mpc_ok = sol.ok
        self._f_des[:] = sol.f  # in place: the C tick reads these arrays
        self._lam[:] = sol.lam
        self._adopted_tick = tick
        self._adopted = True

    def _poll_mpc(self) -> None:
        """Adopt the worker's new solution, if there is one (`async_mpc`)."""
        sol = self.async_mpc.poll()
        if sol is not None:
            self._adopt(sol, self._submitted_tick)

    def close(self) -> None:
        """Stop the MPC's worker thread, if it has one."""
        if self.async_mpc is not None:
            self.async_mpc.close()

    def health(self) -> tuple:
        """(estimates, WBC statuses, MPC ok) of the last tick, for `fault_policy`."""
        return self.states, self.wbc_status, self.mpc_ok

    def com_reference(self, phi: np.ndarray) -> np.ndarray:
        ref = np.column_stack([phi.reshape(self.n, 2), np.zeros(self.n)]) - self.mount
        ref[:, 2] = self.com_height
        return ref

    def rod_forces(self) -> np.ndarray:
        """Each robot's force from the rods at its mount [N] (`formation_srb.rod_forces`), with
        the estimated mounts and the MPC's planned multipliers."""
        return rod_forces(self.mounts, self._rod_ends, self._lam)

    def _project(self) -> np.ndarray:
        if self.formation is None:
            return project_on_rod(self.mounts[0], self.mounts[1], self.rods[0][2])
        return project_on_rods(self.mounts[:, :2].ravel(), self.formation)

    def position_covariances(self) -> np.ndarray:
        """(n, 2, 2) each filter's horizontal base-position covariance [m²] (zeros on truth)."""
        return np.array([e.P[0:2, 0:2] if isinstance(e, LegKalmanFilter) else np.zeros((2, 2))
                         for e in self.estimators])

    def _estimate_margin(self) -> float:
        """δ [m] the obstacle rows keep on the estimated pair (`margins`); 0 on truth, open loop,
        or for N robots (not derived yet: their projection is `formation_planner.project_on_rods`)."""
        k = self.planner.config.estimate_confidence
        if self.formation is not None or self.open_loop or not self._fuse_rod or k == 0.0:
            return 0.0
        a, b = self.estimators
        return margins.pair_margin(a.P[0:2, 0:2], b.P[0:2, 0:2], self.mounts[0], self.mounts[1],
                                   self.rods[0][2], k)

    def _plan(self, k: int) -> None:
        if k:
            self.reference.advance(self.u, self.planner_period)
        self.measured_phi = self._project()
        if not self.open_loop:
            self.reference.leash(self.measured_phi)
        self.phi = self.reference.phi
        self.margin = self._estimate_margin()
        if self.formation is None:
            self.planner.guard(self._rows_margin(self.margin))
        self.u[:] = self.planner.step(self.phi if self.open_loop else self.measured_phi)
        if self.rest is not None:
            pushed = max(float(np.hypot(o.force[0], o.force[1])) for o in self.observers)
            self.rest.update(k * self.dt, self.u, pushed)
            if self.standing:
                self.u[:] = 0.0  # standing: no velocity, and the reference holds
        if self._tick is not None:
            self._tick.plan(self.phi)

    def _switch_rest(self, t: float) -> None:
        """Stand or trot as the rest policy wants, at a trot boundary (`rest`)."""
        if self.rest.wanted != self.standing and self.rest.due(t):
            self.standing = self.rest.wanted
            self.rest_switches += 1
            for legs in self.legs:
                legs.set_standing(self.standing)
            for est in self.estimators:
                if isinstance(est, LegKalmanFilter):
                    est.set_standing(self.standing)
            if self.standing:  # hold where the robots are: a reference that led them would pull
                self.reference.phi = self.measured_phi.copy()  # them on at 2 mm/s (measured)
                self.phi = self.reference.phi
                if self._tick is not None:
                    self._tick.plan(self.phi)

    def use_pose_fixes(self, source, sigma: float = 0.002) -> PoseFixes:
        """Fuse external pose fixes from `source` (`pose_fix.MocapEmulator`, `UdpPoseFeed`:
        `poll(t)` → the fixes that arrived by t) into the leg filters from now on."""
        if not self._fuse_rod:
            raise ValueError("pose fixes need the Kalman filters (--estimator kf)")
        self.pose_source, self.pose_fixes = source, PoseFixes(self.estimators, self.dt, sigma)
        return self.pose_fixes

    def step(self, k: int, t: float, measurements) -> list:
        t0 = time.perf_counter_ns()
        if self.rest is not None:
            self._switch_rest(t)
        if self.pose_fixes is not None:  # into the filters' state of the last tick, before this one
            self.pose_fixes.fuse(t, self.pose_source.poll(t))
        torques = self._step_reference(k, t, measurements) if self._tick is None else \
            self._step_generated(k, t, measurements)
        if self.pose_fixes is not None:
            self.pose_fixes.record(t)
        self.torques = torques
        self.control_us = (time.perf_counter_ns() - t0) / 1e3
        return torques

    def quiet_ticks(self, k: int) -> int:
        """How many ticks from k on are the C tick alone (`_step_generated`'s `tick.tick`): no
        layer due, no rest switch, no pose fix, no asynchronous MPC (`quiet_ticks.QuietTicks`)."""
        if (self._tick is None or self.async_mpc is not None or self.pose_fixes is not None
                or (self.rest is not None and self.rest.wanted != self.standing)):
            return 0
        return min(self._planner_due.quiet(k), self._mpc_due.quiet(k))

    def _step_generated(self, k: int, t: float, measurements) -> list:
        """The tick of `_step_reference` with its 1 kHz part in C (`team_tick`)."""
        tick = self._tick
        tick.read(measurements)
        planner_due, mpc_due = self._planner_due(k), self._mpc_due(k)
        if planner_due or mpc_due or self.async_mpc is not None:
            tick.estimate(t)
            if planner_due:
                self._plan(k)
            tick.feet(t)
            self._run_mpc(k, mpc_due, lambda: tick.mpc_inputs(t))
            tick.control(t)
        else:
            tick.tick(t)
        torques = [None] * self.n
        tick.finish(self.wbc_status, torques)
        return torques

    def _run_mpc(self, k: int, due: bool, inputs) -> None:
        """Poll the async MPC, and when it is `due` solve (or hand over) the MPC on `inputs()`:
        (x0, R_op, feet, contacts, x_des)."""
        if self.async_mpc is not None:
            self._poll_mpc()  # before any new hand-over: a solution now is from the inputs last submitted
        if due:
            self._observe_pushes()
            if self.async_mpc is None:
                self._adopt(self.mpc.solve(*inputs()), k)
            elif self.async_mpc.submit(*inputs()):
                self._submitted_tick = k
                wait_until = time.perf_counter() + FIRST_MPC_WAIT_S
                while not self._adopted and time.perf_counter() < wait_until:  # the first forces: wait
                    self._poll_mpc()                                             # rather than stand on none
                    time.sleep(0)
        if self.async_mpc is not None and k - self._adopted_tick > MPC_STALE_TICKS:
            self.mpc_ok = False  # the worker is late: count it as failed

    def _observe_pushes(self) -> None:
        """Each robot's push: what its observer reads beyond the rods' planned force (which the
        MPC models through λ), seen through the observer's own low-pass, horizontal and
        dead-banded (`disturbance.push`). The MPC is told it as a known force, and the MPC's and
        the whole-body QP's friction pyramids turn their axis onto it (`disturbance.friction_axis`);
        the vertical part sets the MPC's load bound (`SrbMpc.set_observed_vertical_forces`)."""
        self._rod_seen += self._rod_gain * (self.rod_forces() - self._rod_seen)
        for i, (o, rod) in enumerate(zip(self.observers, self._rod_seen)):
            self._unmodelled[i] = o.force - rod
            self.pushes[i] = disturbance.push(self._unmodelled[i])
            self.friction_axes[i] = disturbance.friction_axis(self.pushes[i])
        if self.async_mpc is None or not self.async_mpc.busy:  # never under a running solve
            self.mpc.set_known_forces(self.pushes)
            self.mpc.set_friction_axes(self.friction_axes)
            self.mpc.set_observed_vertical_forces(self._unmodelled[:, 2])

    def _mpc_inputs(self, t: float, com, com_vel, R, feet_now, ref, v_des) -> tuple:
        """The MPC's (x0, R_op, feet, contacts, x_des) from this tick's estimates and references."""
        N, dt = self.mpc.N, self.mpc.dt
        horizon = [legs.horizon(t, dt, N, f) for legs, f in zip(self.legs, feet_now)]
        for i in range(self.n):
            horizon_reference(self._x_des, i, ref[i], v_des[i], R[i], dt)
        x0 = np.concatenate([np.concatenate([com[i], com_vel[i], np.zeros(3), self.states[i].v[3:6]])
                             for i in range(self.n)])
        R_op = np.concatenate([Ri.ravel(order="F") for Ri in R])
        return x0, R_op, np.hstack([h[0] for h in horizon]), np.hstack([h[1] for h in horizon]), self._x_des

    def _step_reference(self, k: int, t: float, measurements) -> list:
        """One tick in Python: estimators, the planner if due, the feet, the MPC if due, WBCs."""
        contacts_now = [legs.sense(t, m.foot_force) for legs, m in zip(self.legs, measurements)]
        self.states = [est.update(m, within_friction(c, f, self.friction_min))
                       for est, m, c, f in zip(self.estimators, measurements, contacts_now, self._applied)]
        if self._fuse_rod:
            for i, j, length in self.rods:
                fuse_rod_length(self.estimators[i], self.estimators[j], self._rod_mount[[i, j]], length)
            self.states = [est.state(m) for est, m in zip(self.estimators, measurements)]
        T = [terms(s.q, s.v) for terms, s in zip(self.terms, self.states)]
        com = [Ti.c.copy() for Ti in T]
        com_vel = [Ti.J_c @ s.v for Ti, s in zip(T, self.states)]
        for i in range(self.n):  # from the base (exact), not the COM (it moves with the legs)
            self.mounts[i] = self.states[i].q[0:3] + T[i].R @ self._rod_mount[i]
        if self._planner_due(k):
            self._plan(k)
        v_des = [np.array([ux, uy, 0.0]) for ux, uy in self.u.reshape(self.n, 2)]
        ref = self.com_reference(self.phi)
        feet_now = [Ti.p_feet.reshape(4, 3).copy() for Ti in T]
        for i in range(self.n):
            yaw = float(np.arctan2(T[i].R[1, 0], T[i].R[0, 0]))
            self.observers[i].update(measurements[i].accelerometer, T[i].R, self._applied[i])
            self.legs[i].update(t, feet_now[i], com[i], com_vel[i], v_des[i], yaw, com[i] - ref[i],
                                self.observers[i].lean())
        self._run_mpc(k, self._mpc_due(k),
                      lambda: self._mpc_inputs(t, com, com_vel, [Ti.R for Ti in T], feet_now, ref, v_des))
        rod = self.rod_forces()  # the rods' forces the MPC planned, at each robot's mount
        torques = []
        for i in range(self.n):
            f_i = self._f_des[12 * i:12 * i + 12]
            pos, vel, acc = self.legs[i].swing_targets(t)
            targets = WbcTargets(c=ref[i], c_dot=v_des[i],
                                 c_ddot=com_acceleration(f_i, self.params[i].mass, self.params[i].gravity, rod[i]),
                                 R=self._identity, omega=self._zero, feet=pos, feet_dot=vel, feet_ddot=acc,
                                 forces=f_i, external_force=rod[i], external_point=self._rod_mount[i],
                                 friction_axis=self.friction_axes[i])
            result = self.wbc[i].solve(self.states[i].q, self.states[i].v, contacts_now[i], targets,
                                       evaluated=True)
            self.wbc_status[i] = result.status
            self._applied[i][:] = f_i if result.forces is None else result.forces  # failed: the MPC's plan
            torques.append(result.tau)
        return torques
