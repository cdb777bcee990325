"""N agents on the planar plant under the formation planner (`formation_planner`): the run, its
summary (judged on the sampled trajectory) and its CSV."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from safecoop.models.formation import Formation
from safecoop.models.world import GOAL_TOLERANCE

from . import clearance, loop
from .backends.planar import PlanarPoints
from .formation_planner import FormationPlanner, FormationStats
from .loop import Rates, Recorder
from .simulate import time_to_goal


class FormationStack:
    """The planner alone on the planar plant: every tick the measured φ in, φ̇_s out."""

    def __init__(self, planner: FormationPlanner):
        self.planner = planner
        self.tick_ns = 0

    def step(self, k: int, t: float, phi: np.ndarray) -> list:
        t0 = time.perf_counter_ns()
        u = self.planner.step(phi)
        self.tick_ns = time.perf_counter_ns() - t0
        return [u]


@dataclass
class FormationRun:
    formation: Formation
    t: np.ndarray  # (T,) [s]
    phi: np.ndarray  # (T, 2N) [m]
    u: np.ndarray  # (T, 2N) [m/s]
    tick_ns: np.ndarray
    stats: FormationStats
    eta: int


def run(formation: Formation, duration: float = 120.0, noise_db: float | None = None, seed: int = 0,
        planner: FormationPlanner | None = None, progress=None) -> FormationRun:
    """`duration` seconds of the planner on the planar plant (the one loop, at the planner's rate)."""
    planner = planner or FormationPlanner(formation)
    hz = formation.planner.rate_hz
    rates = Rates(hz, planner_hz=hz, record_hz=hz, source=formation.source)
    plant = PlanarPoints(formation.starts.ravel(), rates.dt, noise_db, seed)
    stack = FormationStack(planner)
    recorder = Recorder(lambda k, t, phi: {"phi": phi, "u": planner.u.copy(), "tick_ns": stack.tick_ns})
    loop.run(plant, stack, rates, duration + rates.dt, recorder, progress=progress)
    a = recorder.arrays()
    return FormationRun(formation, np.arange(len(a["phi"])) * rates.dt, a["phi"], a["u"], a["tick_ns"],
                        planner.stats, planner.library.eta)


def summary(r: FormationRun) -> dict:
    """What `plan` reports for a formation, every safety number judged on the sampled trajectory:
    goals, each rod's length band and obstacle clearance (agents, the CBF's rod points, the whole
    rod), the QP's record."""
    f = r.formation
    obstacles = f.obstacle_array()
    err = (r.phi - f.goals.ravel()).reshape(len(r.t), f.n_agents, 2)
    e = np.linalg.norm(err, axis=2).max(axis=1)
    rods, minima = [], []
    eps = f.planner.epsilon
    for k, rod in enumerate(f.rods):
        pair = f.rod_pair(rod, r.phi)
        d = np.linalg.norm(pair[:, 0:2] - pair[:, 2:4], axis=1)
        lo, hi = np.sqrt((1 - eps) * rod.psi), np.sqrt((1 + eps) * rod.psi)
        h = clearance.minima(pair, obstacles, r.eta) if len(obstacles) else {  # None: nothing to hit
            "min_agent_h": None, "min_coordination_h": None, "min_whole_rod_h": None}
        minima.append(h)
        rods.append({"rod": k + 1, "agents": [a + 1 for a in rod.agents], "length_m": rod.length,
                     "distance_min_m": float(d.min()), "distance_max_m": float(d.max()), "band_m": [lo, hi],
                     "in_band": bool(d.min() >= lo and d.max() <= hi),
                     "min_whole_rod_h_m": None if h["min_whole_rod_h"] is None else float(h["min_whole_rod_h"])})
    us = r.tick_ns / 1e3
    least = {key: None if not len(obstacles) else float(min(h[key] for h in minima))
             for key in ("min_agent_h", "min_coordination_h", "min_whole_rod_h")}
    return {
        "scenario": f.name,
        "agents": f.n_agents,
        "rods": rods,
        "topology": f.topology,
        "duration_s": float(r.t[-1]),
        "reached_goal": bool(e[-1] <= GOAL_TOLERANCE),
        "goal_error_m": float(e[-1]),
        "time_to_goal_s": time_to_goal(r.t, e, GOAL_TOLERANCE),
        **least,
        "clear": not len(obstacles) or bool(min(least.values()) > 0),
        "rods_in_band": all(x["in_band"] for x in rods),
        "qp_failures": r.stats.qp_failures,
        "deadlocks_detected": r.stats.deadlocks_detected,
        "deadlocks_resolved": r.stats.deadlocks_resolved,
        "path_plans_failed": r.stats.path_plans_failed,
        "events": [{"t_s": k * f.planner.dt, "event": e} for k, e in r.stats.events],
        "relaxed_ticks": r.stats.relaxed,
        "zero_velocity_ticks": r.stats.zero_velocity,
        "ticks": int(len(r.t)),
        "solve_time_us": {"median": float(np.median(us)), "p99": float(np.percentile(us, 99)), "max": float(us.max())},
    }


def write_csv(path, r: FormationRun) -> None:
    """trajectory.csv: t, x1, y1, …, xN, yN [s, m], every digit (%.17g reads back exactly): the
    rods rest on their bands' edges, 2.5e-5 m from L, and 9 digits would move them 1e-8 m."""
    header = ["t"] + [f"{c}{i + 1}" for i in range(r.formation.n_agents) for c in "xy"]
    np.savetxt(path, np.column_stack([r.t, r.phi]), delimiter=",", fmt="%.17g", header=",".join(header), comments="")


def clearance_text(s: dict, digits: int = 4) -> str:
    """A summary's least h of the agents and the whole rods, for one-line reports."""
    if s["min_agent_h"] is None:
        return "no obstacles"
    return f"min h agent/rod {s['min_agent_h']:.{digits}f}/{s['min_whole_rod_h']:.{digits}f} m"


def one_line(s: dict) -> str:
    h = clearance_text(s)
    return (f"{s['scenario']} ({s['agents']} agents, {len(s['rods'])} rods, {s['topology']}): "
            f"reached_goal={s['reached_goal']} goal_error={s['goal_error_m']:.4f} m clear={s['clear']} "
            f"({h}) rods in band={s['rods_in_band']} "
            f"qp_failures={s['qp_failures']} deadlocks={s['deadlocks_resolved']}/{s['deadlocks_detected']} "
            f"tick median/p99={s['solve_time_us']['median']:.1f}/"
            f"{s['solve_time_us']['p99']:.1f} µs")
