"""The planner alone on its reduced-order plant (paper Sec. V-A), and its summary.

The plant (`backends.planar.PlanarPoints`) is the planner's own kinematic model under a
zero-order hold at the planner rate, φ_{k+1} = φ_k + Δt (φ̇_s,k + n_k), with optional white
input noise of power `noise_db` (−43 dB is σ ≈ 7.1 mm/s, the order of the paper's ε = 5·10⁻⁵).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safecoop.models.scenario import Scenario

from safecoop.models.world import GOAL_TOLERANCE

from . import loop
from .backends.planar import PlanarPoints
from .loop import Rates, Recorder
from .planner import Planner, PlannerStats
from .stacks.planar import PlannerStack


@dataclass
class Run:
    scenario: Scenario
    t: np.ndarray  # (T,) [s]
    phi: np.ndarray  # (T, 4) [m], φ_k at t_k
    u: np.ndarray  # (T, 4) [m/s], commanded safe velocity at t_k
    h: np.ndarray  # (T, n_h) CBF values at φ_k (obstacle blocks, then h_hc^1, h_hc^2)
    tick_ns: np.ndarray  # (T,) wall time of each planner tick [ns]
    stats: PlannerStats
    noise_db: float | None
    rows_per_obstacle: int


def run(scenario: Scenario, duration: float = 120.0, noise_db: float | None = None,
        seed: int = 0, planner: Planner | None = None, progress=None) -> Run:
    """Simulate `duration` seconds on the one loop (base rate = the planner's rate)."""
    planner = planner or Planner(scenario)
    rates = Rates(scenario.planner.rate_hz, planner_hz=scenario.planner.rate_hz,
                  record_hz=scenario.planner.rate_hz, source=scenario.source)
    plant = PlanarPoints(scenario.starts, rates.dt, noise_db, seed)
    stack = PlannerStack(planner)
    recorder = Recorder(lambda k, t, phi: {"phi": phi, "u": stack.u.copy(), "h": planner.h.copy(),
                                           "tick_ns": stack.tick_ns})
    loop.run(plant, stack, rates, duration + rates.dt, recorder, progress=progress)
    a = recorder.arrays()
    return Run(scenario, np.arange(len(a["phi"])) * rates.dt, a["phi"], a["u"], a["h"], a["tick_ns"],
               planner.stats, noise_db, planner.library.rows_per_obstacle)


def rod_safe_band(scenario: Scenario) -> tuple[float, float]:
    """The paper's safe set for the rod length: √((1−ε)ψ) ≤ ‖p₁ − p₂‖ ≤ √((1+ε)ψ) [m]."""
    eps, psi = scenario.planner.epsilon, scenario.psi
    return float(np.sqrt((1 - eps) * psi)), float(np.sqrt((1 + eps) * psi))


def summary(r: Run) -> dict:
    """The `summary.json` contract of `safecoop plan`."""
    s, rows = r.scenario, r.rows_per_obstacle
    n_obs = len(s.obstacles)
    blocks = r.h[:, :n_obs * rows].reshape(len(r.t), n_obs, rows)
    distance = np.linalg.norm(r.phi[:, 0:2] - r.phi[:, 2:4], axis=1)
    err = r.phi[-1] - s.goals
    goal_error = float(max(np.hypot(*err[0:2]), np.hypot(*err[2:4])))
    lo, hi = rod_safe_band(s)
    us = r.tick_ns / 1e3
    inf = float("inf")
    return {
        "scenario": s.name,
        "duration_s": float(r.t[-1]),
        "noise_db": r.noise_db,
        "rod_rows": s.planner.rod_rows,
        "deadlock_resolution": s.planner.deadlock_resolution,
        "solver": s.planner.solver,
        "reached_goal": goal_error <= GOAL_TOLERANCE,
        "goal_error_m": goal_error,
        "time_to_goal_s": _time_to_goal(r),
        "min_agent_h": float(blocks[:, :, 0:2].min()) if n_obs else inf,
        "min_coordination_h": float(blocks[:, :, 2:].min()) if n_obs and rows > 2 else inf,
        "min_rod_h": float(r.h[:, -2:].min()),
        "distance_min_m": float(distance.min()),
        "distance_max_m": float(distance.max()),
        "rod_safe_set_m": [lo, hi],
        "rod_in_safe_set": bool(distance.min() >= lo and distance.max() <= hi),
        "qp_failures": r.stats.qp_failures,
        "qp_failure_statuses": r.stats.failure_statuses,
        "deadlocks_detected": r.stats.deadlocks_detected,
        "deadlocks_resolved": r.stats.deadlocks_resolved,
        "path_replans": r.stats.path_replans,
        "path_plans_failed": r.stats.path_plans_failed,
        "events": [{"t_s": k * s.planner.dt, "event": e} for k, e in r.stats.events],
        "ticks": int(len(r.t)),
        "solve_time_us": {"median": float(np.median(us)), "p99": float(np.percentile(us, 99)),
                          "max": float(us.max())},
    }


def _time_to_goal(r: Run) -> float | None:
    err = r.phi - r.scenario.goals
    return time_to_goal(r.t, np.maximum(np.hypot(err[:, 0], err[:, 1]), np.hypot(err[:, 2], err[:, 3])),
                        GOAL_TOLERANCE)


def time_to_goal(t: np.ndarray, error: np.ndarray, tolerance: float) -> float | None:
    """When the run entered its goal for good: the first sample after the last one whose goal
    error [m] exceeded `tolerance`; None if it ended outside, 0 if it never left."""
    inside = error <= tolerance
    if not inside[-1]:
        return None
    last_out = np.flatnonzero(~inside)
    return float(t[last_out[-1] + 1]) if last_out.size else 0.0
