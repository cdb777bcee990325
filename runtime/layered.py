"""Planner + MPC on the nonlinear interconnected SRB plant (no MuJoCo), one shared clock.

Rates: planner and MPC at 200 Hz, plant at 1 kHz (five steps per MPC tick, forces held,
zeroed on a foot the moment it lifts off). The planner runs on its own reduced-order state
φ_plan (it is the trajectory generator; its CBFs were checked on that trajectory), and the MPC
tracks it. Reference for the horizon, per agent i and step k = 1 … N:

    p_k^des = (φ_plan,i + k Δt φ̇_s,i, z_nom),  v^des = (φ̇_s,i, 0),
    R^des = I (constant heading, the start's),  ξ_k^des = log(R_iᵀ R^des),  ω^des = 0,

with z_nom = 0.26 m (paper Sec. V). Feet: stance feet stay where they landed; a swing foot
lands at its Raibert foothold for the commanded velocity (runtime/gait.py).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from safecoop.models import a1
from safecoop.models.scenario import Scenario

from .gait import FootPlan, Gait
from .library import load_srb_library
from .mpc import MpcWeights, SrbMpc
from .planner import Planner
from .srb import SrbParams, SrbPlant, log_so3

PLANT_RATE_HZ = 1000.0
FRICTION = 0.6  # μ [-]
FRICTION_TOLERANCE = 1e-6  # [N]


@dataclass
class LayeredRun:
    scenario: Scenario
    t: np.ndarray  # (T,) MPC ticks [s]
    planned: np.ndarray  # (T, 4) φ_plan [m]
    com: np.ndarray  # (T, 2, 3) [m]
    com_ref: np.ndarray  # (T, 2, 3) [m]
    rotation_error: np.ndarray  # (T, 2) ‖log(Rᵀ R_des)‖ [rad]
    f: np.ndarray  # (T, 24) applied forces [N]
    lam: np.ndarray  # (T,) plant rod multiplier [N/m]
    contact: np.ndarray  # (T, 8)
    rod_length: np.ndarray  # (T,) mount distance [m]
    mpc_us: np.ndarray  # (T,) MPC tick wall time [µs]
    mpc_failures: int
    mpc_statuses: dict
    planner_stats: object
    mu: float
    mass: float


def run(scenario: Scenario, duration: float = 60.0, mass: float | None = None,
        weights: MpcWeights = MpcWeights(), gait: Gait = Gait(), progress=None,
        record: list | None = None) -> LayeredRun:
    """Simulate; `record`, if given, receives each tick's MPC inputs (for benchmarks)."""
    dt = scenario.planner.dt
    substeps = int(round(PLANT_RATE_HZ * dt))
    if abs(substeps / PLANT_RATE_HZ - dt) > 1e-12:
        raise ValueError("the planner period must be a multiple of the 1 ms plant step")
    h = 1.0 / PLANT_RATE_HZ
    srb = load_srb_library()
    params = SrbParams.from_library(srb, mass=mass)
    planner = Planner(scenario)
    mpc = SrbMpc(srb, params, 2, dt=dt, mu=FRICTION, weights=weights)
    N = mpc.N
    phi = scenario.starts.astype(float).copy()
    z0 = a1.NOMINAL_HEIGHT
    starts = np.array([[phi[0], phi[1], z0], [phi[2], phi[3], z0]])
    plant = SrbPlant(srb, params, starts, rod_length=scenario.rod_length)
    feet = [FootPlan(gait, params.nominal_feet, starts[i]) for i in range(2)]

    n = int(round(duration / dt)) + 1
    log = {k: [] for k in ("planned", "com", "com_ref", "rot", "f", "lam", "contact", "rod", "us")}
    x_des = np.zeros((N, 24))
    statuses: dict = {}
    for tick in range(n):
        t = tick * dt
        u = planner.step(phi).copy()
        v_des = [np.array([u[0], u[1], 0.0]), np.array([u[2], u[3], 0.0])]
        for i in range(2):
            ref = x_des[:, 12 * i:12 * i + 12]
            ref[:, 0:2] = phi[2 * i:2 * i + 2] + np.outer(dt * np.arange(1, N + 1), u[2 * i:2 * i + 2])
            ref[:, 2] = z0
            ref[:, 3:6] = v_des[i]
            ref[:, 6:9] = log_so3(plant.R[i].T)
            ref[:, 9:12] = 0.0
        com_ref = np.array([[phi[0], phi[1], z0], [phi[2], phi[3], z0]])
        com_error = plant.p - com_ref
        horizon = [fp.horizon(t, dt, N, plant.p[i], plant.v[i], v_des[i], 0.0, com_error[i])
                   for i, fp in enumerate(feet)]
        inputs = (plant.state(), plant.R_op(), np.hstack([h_[0] for h_ in horizon]),
                  np.hstack([h_[1] for h_ in horizon]), x_des)
        if record is not None:
            record.append(tuple(np.copy(a) for a in inputs))
        t0 = time.perf_counter_ns()
        sol = mpc.solve(*inputs)
        log["us"].append((time.perf_counter_ns() - t0) / 1e3)
        if not sol.ok:
            statuses[sol.status] = statuses.get(sol.status, 0) + 1
        log["planned"].append(phi.copy())
        log["com"].append(plant.p.copy())
        log["com_ref"].append(com_ref)
        log["rot"].append([np.linalg.norm(log_so3(R)) for R in plant.R])
        m = plant.mount_points()
        log["rod"].append(np.linalg.norm(m[0] - m[1]))
        applied = None
        for s in range(substeps):
            ts = t + s * h
            contact = np.concatenate([fp.update(ts, plant.p[i], plant.v[i], v_des[i], 0.0, com_error[i])
                                      for i, fp in enumerate(feet)])
            f = sol.f * np.repeat(contact, 3)
            if applied is None:
                applied = (f.copy(), contact.copy())
            plant.step(h, f, np.concatenate([fp.positions.ravel() for fp in feet]), contact)
        log["f"].append(applied[0])
        log["contact"].append(applied[1])
        log["lam"].append(plant.lam)
        phi = phi + dt * u
        if progress is not None and tick % 1000 == 0:
            progress(tick, n)
    return LayeredRun(scenario, np.arange(n) * dt, np.array(log["planned"]), np.array(log["com"]),
                      np.array(log["com_ref"]), np.array(log["rot"]), np.array(log["f"]),
                      np.array(log["lam"]), np.array(log["contact"]), np.array(log["rod"]),
                      np.array(log["us"]), mpc.failures, statuses, planner.stats, FRICTION,
                      params.mass)


def friction_violation(f: np.ndarray, contact: np.ndarray, mu: float) -> float:
    """Largest violation [N] of f_z ≥ 0, |f_x|, |f_y| ≤ μ f_z (stance) and f = 0 (swing)."""
    F = f.reshape(len(f), -1, 3)
    stance = contact > 0
    fz = F[..., 2]
    cone = np.maximum.reduce([-fz, np.abs(F[..., 0]) - mu * fz, np.abs(F[..., 1]) - mu * fz])
    swing = np.abs(F).max(axis=-1)
    return float(max(np.where(stance, cone, swing).max(), 0.0))


def agent_clearance(com_xy: np.ndarray, obstacles: np.ndarray, eta: int = 4) -> tuple[float, float]:
    """Min obstacle CBF of the agents and of the rod points, from the actual COM positions [m]."""
    if len(obstacles) == 0:
        return np.inf, np.inf
    g = np.concatenate([[1.0, 0.0], np.arange(1, eta + 1) / (eta + 1)])
    pts = g[None, :, None] * com_xy[:, None, 0] + (1 - g)[None, :, None] * com_xy[:, None, 1]
    h = np.stack([np.linalg.norm(pts - ob[:2], axis=2) - ob[2] for ob in obstacles], axis=1)
    return float(h[:, :, :2].min()), float(h[:, :, 2:].min())


def summary(r: LayeredRun) -> dict:
    s = r.scenario
    err = np.linalg.norm(r.com - r.com_ref, axis=2)
    final = r.com[-1, :, :2] - s.goals.reshape(2, 2)
    goal_error = float(np.linalg.norm(final, axis=1).max())
    agent_h, co_h = agent_clearance(r.com[:, :, :2], s.obstacle_array())
    return {
        "layers": "planner,mpc",
        "mass_kg": r.mass,
        "reached_goal": goal_error <= 0.05,
        "goal_error_m": goal_error,
        "com_tracking_rms_m": float(np.sqrt(np.mean(err**2))),
        "com_tracking_max_m": float(err.max()),
        "orientation_error_max_rad": float(r.rotation_error.max()),
        "rod_length_error_max_m": float(np.abs(r.rod_length - s.rod_length).max()),
        "friction_cone_violation_max_N": friction_violation(r.f, r.contact, r.mu),
        "min_agent_h_actual": agent_h,
        "min_coordination_h_actual": co_h,
        "mpc_failures": r.mpc_failures,
        "mpc_failure_statuses": r.mpc_statuses,
        "mpc_time_us": {"median": float(np.median(r.mpc_us)), "p99": float(np.percentile(r.mpc_us, 99))},
        "lambda_range_N_per_m": [float(r.lam.min()), float(r.lam.max())],
    }
