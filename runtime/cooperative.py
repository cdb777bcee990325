"""Both A1s on the rod in MuJoCo under all three layers: planner → pair MPC → two WBCs.

Rates: planner and the interconnected-SRB MPC at 200 Hz, each robot's whole-body QP and the
physics at 1 kHz. The planner's φ are the rod mounts (0.05 m above each trunk origin, the
MuJoCo rod's ball joint and `connect` points); the SRB model's mount offset is that point
relative to the COM, from the manifest. References: COM_i = mount_i − R_des b, at the nominal
height, R_des = I (constant heading); the WBCs take the MPC's forces for their robot and the
rod force the MPC planned, (p_i − p_j)λ at the mount, as a known external force.

One deviation from the paper's MPC weights, measured: with R_λ = 10⁴ the MPC satisfies
Λ̈ = 0 with the feet instead of the rod (λ is expensive, GRFs are not), so every measured
wobble of the mounts (6.8 cm above the COMs of trotting trunks) turns into antisymmetric
GRFs; in MuJoCo that excites the rod-yaw mode until the pair falls (a pure 45° rotation of
the rod: 1.15 m RMS error and a fall within 6 s). With R_λ = 10⁻² the same run tracks to
2.5 cm, as does a pair of single-agent MPCs; on the SRB plant both values work.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from safecoop.models import a1
from safecoop.models.scenario import Scenario

from .backends import mujoco_scene
from .backends.mujoco_backend import MujocoBackend, standing_state
from .gait import Gait
from .layered import agent_clearance
from .library import A1Terms, load_a1_library, load_srb_library
from .mpc import MpcWeights, SrbMpc
from .planner import Planner
from .srb import SrbParams, log_so3
from .walk import MPC_EVERY, Legs, com_acceleration
from .wbc import WbcTargets, WholeBodyController


ROD_MULTIPLIER_WEIGHT = 1e-2  # R_λ for the MuJoCo pair (paper: 1e4; see the module docstring)


@dataclass
class CooperativeLog:
    t: list = field(default_factory=list)
    planned: list = field(default_factory=list)  # φ_plan (4,)
    mounts: list = field(default_factory=list)  # (2, 3) actual rod mounts [m]
    com: list = field(default_factory=list)  # (2, 3)
    com_ref: list = field(default_factory=list)
    base_z: list = field(default_factory=list)  # (2,)
    rod_error: list = field(default_factory=list)  # MuJoCo connect residual [m]
    wbc_failures: list = field(default_factory=list)  # (2,) running counts
    tau_max: list = field(default_factory=list)
    mpc_failures: int = 0
    planner_stats: object = None
    wall_s: float = 0.0

    def arrays(self) -> dict:
        return {k: np.asarray(v) for k, v in self.__dict__.items() if isinstance(v, list)}


class PairController:
    def __init__(self, scenario: Scenario, gait: Gait = Gait(), dt: float = 0.001):
        srb = load_srb_library()
        com_in_base = np.array(srb.entry["robot"]["com_in_base"])
        self.mount = np.array(mujoco_scene.ROD_MOUNT) - com_in_base  # from the COM, trunk frame
        self.params = SrbParams.from_library(srb, mount=tuple(self.mount))
        self.planner = Planner(scenario)
        self.mpc = SrbMpc(srb, self.params, 2, dt=MPC_EVERY * dt, weights=MpcWeights(multiplier=ROD_MULTIPLIER_WEIGHT))
        a1_library = load_a1_library()
        self.terms = [A1Terms(a1_library) for _ in range(2)]
        self.wbc = [WholeBodyController(t) for t in self.terms]
        self.legs = [Legs(gait, self.params.nominal_feet) for _ in range(2)]
        self.phi = scenario.starts.astype(float).copy()
        self.u = np.zeros(4)
        self.dt = dt
        self.com_height = a1.NOMINAL_HEIGHT + com_in_base[2]
        self._f_des = np.zeros(24)
        self._lam = 0.0
        self.tick = 0

    def com_reference(self, phi: np.ndarray) -> np.ndarray:
        ref = np.array([[phi[0], phi[1], 0.0], [phi[2], phi[3], 0.0]]) - self.mount
        ref[:, 2] = self.com_height
        return ref

    def step(self, t: float, states) -> list[np.ndarray]:
        if self.tick % MPC_EVERY == 0:
            self.u = self.planner.step(self.phi).copy()
        u = self.u
        v_des = [np.array([u[0], u[1], 0.0]), np.array([u[2], u[3], 0.0])]
        ref = self.com_reference(self.phi)
        T = [terms(s.q, s.v) for terms, s in zip(self.terms, states)]
        com = [Ti.c.copy() for Ti in T]
        com_vel = [Ti.J_c @ s.v for Ti, s in zip(T, states)]
        feet_now = [Ti.p_feet.reshape(4, 3).copy() for Ti in T]
        contacts_now = []
        for i in range(2):
            yaw = float(np.arctan2(T[i].R[1, 0], T[i].R[0, 0]))
            contacts_now.append(self.legs[i].update(t, feet_now[i], com[i], com_vel[i], v_des[i], yaw,
                                                    com[i] - ref[i]))
        if self.tick % MPC_EVERY == 0:
            N, dt = self.mpc.N, self.mpc.dt
            horizon = [legs.horizon(t, dt, N, f) for legs, f in zip(self.legs, feet_now)]
            x_des = np.zeros((N, 24))
            for i in range(2):
                block = x_des[:, 12 * i:12 * i + 12]
                block[:, 0:3] = ref[i] + np.outer(dt * np.arange(1, N + 1), v_des[i])
                block[:, 3:6] = v_des[i]
                block[:, 6:9] = log_so3(T[i].R.T)
            x0 = np.concatenate([np.concatenate([com[i], com_vel[i], np.zeros(3), states[i].v[3:6]])
                                 for i in range(2)])
            R_op = np.concatenate([Ti.R.ravel(order="F") for Ti in T])
            sol = self.mpc.solve(x0, R_op, np.hstack([h[0] for h in horizon]),
                                 np.hstack([h[1] for h in horizon]), x_des)
            self._f_des = sol.f
            self._lam = sol.lam
        # the rod force the MPC planned, at each robot's mount (the WBCs add it as known)
        mounts = [Ti.c + Ti.R @ self.mount for Ti in T]
        rod = [(mounts[0] - mounts[1]) * self._lam, (mounts[1] - mounts[0]) * self._lam]
        torques = []
        for i in range(2):
            f_i = self._f_des[12 * i:12 * i + 12]
            pos, vel, acc = self.legs[i].swing_targets(t)
            targets = WbcTargets(c=ref[i], c_dot=v_des[i], c_ddot=com_acceleration(f_i, self.params),
                                 R=np.eye(3), omega=np.zeros(3), feet=pos, feet_dot=vel, feet_ddot=acc,
                                 forces=f_i, external_force=rod[i],
                                 external_point=np.array(mujoco_scene.ROD_MOUNT))
            result = self.wbc[i].solve(states[i].q, states[i].v, contacts_now[i], targets, evaluated=True)
            torques.append(result.tau)
        self.tick += 1
        if self.tick % MPC_EVERY == 0:
            self.phi = self.phi + MPC_EVERY * self.dt * u
        return torques


def run(scenario: Scenario, duration: float = 60.0, gait: Gait = Gait(), progress=None) -> CooperativeLog:
    starts = scenario.starts
    bases = ((starts[0], starts[1], 0.27), (starts[2], starts[3], 0.27))
    backend = MujocoBackend.from_scene(mujoco_scene.SceneSpec(
        bases=bases, rod_length=scenario.rod_length,
        obstacles=tuple((*o.center, o.radius) for o in scenario.obstacles)))
    backend.set_state([standing_state((starts[0], starts[1]), height=0.27),
                       standing_state((starts[2], starts[3]), height=0.27)])
    controller = PairController(scenario, gait, backend.dt)
    m, d = backend.model, backend.data
    trunks = [m.body(f"r{i}_trunk").id for i in range(2)]
    rod_end = m.site("rod_end").id
    mount = np.array(mujoco_scene.ROD_MOUNT)
    log = CooperativeLog()
    n = int(round(duration / backend.dt))
    wall = time.perf_counter()
    for k in range(n):
        t = k * backend.dt
        states = backend.read()
        torques = controller.step(t, states)
        backend.write(torques)
        backend.step()
        if k % MPC_EVERY == 0:
            mounts = np.array([d.xpos[b] + d.xmat[b].reshape(3, 3) @ mount for b in trunks])
            log.t.append(t)
            log.planned.append(controller.phi.copy())
            log.mounts.append(mounts)
            log.com.append(np.array([terms.c for terms in controller.terms]))
            log.com_ref.append(controller.com_reference(controller.phi))
            log.base_z.append([s.q[2] for s in states])
            log.rod_error.append(float(np.linalg.norm(d.site_xpos[rod_end] - mounts[1])))
            log.wbc_failures.append([w.failures for w in controller.wbc])
            log.tau_max.append(max(float(np.abs(tq).max()) for tq in torques))
        if progress is not None and k % 1000 == 0:
            progress(k, n)
    log.mpc_failures = controller.mpc.failures
    log.planner_stats = controller.planner.stats
    log.wall_s = time.perf_counter() - wall
    return log


def summary(log: CooperativeLog, scenario: Scenario) -> dict:
    a = log.arrays()
    mounts_xy = a["mounts"][:, :, :2]
    final = mounts_xy[-1] - scenario.goals.reshape(2, 2)
    goal_error = float(np.linalg.norm(final, axis=1).max())
    err = np.linalg.norm(a["com"] - a["com_ref"], axis=2)
    agent_h, co_h = agent_clearance(mounts_xy, scenario.obstacle_array())
    ticks = len(log.t) * MPC_EVERY
    failures = a["wbc_failures"][-1] if len(a["wbc_failures"]) else [0, 0]
    return {
        "layers": "planner,mpc,wbc (MuJoCo)",
        "reached_goal": goal_error <= 0.1,
        "goal_error_m": goal_error,
        "com_tracking_rms_m": float(np.sqrt(np.mean(err**2))),
        "com_tracking_max_m": float(err.max()),
        "base_height_min_m": float(a["base_z"].min()),
        "fell": bool(a["base_z"].min() < 0.15),
        "rod_connect_error_max_m": float(a["rod_error"].max()),
        "mount_distance_m": [float(np.linalg.norm(a["mounts"][:, 0] - a["mounts"][:, 1], axis=1).min()),
                             float(np.linalg.norm(a["mounts"][:, 0] - a["mounts"][:, 1], axis=1).max())],
        "min_agent_h_actual": agent_h,
        "min_coordination_h_actual": co_h,
        "wbc_failures": [int(f) for f in failures],
        "wbc_success_rate": float(1 - np.sum(failures) / (2 * ticks)),
        "torque_max_N_m": float(a["tau_max"].max()),
        "mpc_failures": log.mpc_failures,
        "deadlocks_resolved": log.planner_stats.deadlocks_resolved,
        "real_time_factor": ticks * 1e-3 / log.wall_s,
    }
