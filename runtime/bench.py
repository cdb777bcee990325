"""`safecoop bench planner`: one planner tick, generated path against the naive path.

The ticks replay φ_k recorded from a noise-free closed-loop run of the scenario, so the QPs
are the ones the planner really meets (active sets change along the way). Per recorded φ_k,
in alternation so machine noise hits both alike:

  * safecoop: `Planner.step` — one call into the generated C library for all rows, the
    nominal, PIQP updated in place, the residual check (stall detection off: the replayed
    ticks are not a continuous run);
  * naive:    `casadi.Function` per obstacle and for the rod (the symbolic source of the same
    rows), numpy assembly, `qpsolvers.solve_qp(..., solver="piqp")`.

CasADi is imported for the baseline only.
"""

from __future__ import annotations

import platform
import time

import numpy as np

from safecoop.models import scenario as scenarios

from . import simulate
from .planner import Planner

TARGET_MEDIAN_US = 30.0


def _naive_tick(functions, obstacles, gains, phi, P, kd_gain, goal, weight):
    import qpsolvers

    f_obs, _f_rod, f_sampled = functions
    alpha_agent, alpha_co, alpha_hc, psi, eps, dt, w_max = gains
    G_rows, b_rows = [], []
    for ob in obstacles:
        h, J = (np.asarray(v) for v in f_obs(phi, ob))
        alphas = np.full(h.shape[0], alpha_co)
        alphas[:2] = alpha_agent
        G_rows.append(-J)
        b_rows.append(alphas * h.ravel())
    G_rod, b_rod = (np.asarray(v) for v in f_sampled(phi, [psi, eps, alpha_hc, dt, w_max]))
    G = np.vstack(G_rows + [G_rod])
    b = np.concatenate(b_rows + [b_rod.ravel()])
    q = -2.0 * weight * kd_gain * (goal - phi)
    return qpsolvers.solve_qp(P, q, G, b, solver="piqp")


def planner(ticks: int = 4000, scenario_name: str = "paper-4") -> dict:
    from safecoop.codegen import planner_model  # the symbolic source, for the baseline

    if ticks < 2000:
        raise ValueError("ticks must be ≥ 2000")
    s = scenarios.load(scenario_name).with_planner(rod_rows="sampled-data")
    cfg = s.planner
    duration = max(ticks * cfg.dt, 60.0)
    recorded = simulate.run(s, duration).phi
    # Spread the timed ticks over the whole run (approach, obstacle passage, arrival).
    picks = recorded[np.linspace(0, len(recorded) - 1, ticks).astype(int)]

    fast = Planner(s.with_planner(deadlock_resolution=False))
    functions = planner_model.build_functions(fast.library.eta)
    obstacles = s.obstacle_array()
    gains = [cfg.alpha_agent, cfg.alpha_co, cfg.alpha_hc_value, s.psi, cfg.epsilon, cfg.dt,
             cfg.tangential_speed_max]
    P = 2.0 * cfg.weight * np.eye(4)
    clock = time.perf_counter_ns
    t_fast, t_naive = np.empty(ticks), np.empty(ticks)
    max_diff = 0.0
    for k in range(20):  # warm up both paths
        fast.step(picks[k])
        _naive_tick(functions, obstacles, gains, picks[k], P, cfg.gain, s.goals, cfg.weight)
    for k, phi in enumerate(picks):
        t0 = clock()
        u = fast.step(phi)
        t1 = clock()
        x = _naive_tick(functions, obstacles, gains, phi, P, cfg.gain, s.goals, cfg.weight)
        t2 = clock()
        t_fast[k], t_naive[k] = (t1 - t0) / 1e3, (t2 - t1) / 1e3
        if x is not None:
            max_diff = max(max_diff, float(np.max(np.abs(u - x))))

    def stats(t):
        return {"median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99)),
                "mean_us": float(t.mean())}

    result = {
        "benchmark": "planner tick",
        "scenario": s.name,
        "obstacles": len(s.obstacles),
        "qp_rows": fast.rows.m,
        "ticks": ticks,
        "machine": f"{platform.processor() or platform.machine()}, Python {platform.python_version()}",
        "safecoop": stats(t_fast),
        "naive_casadi_qpsolvers": stats(t_naive),
        "speedup_median": float(np.median(t_naive) / np.median(t_fast)),
        "max_velocity_difference_m_per_s": max_diff,
        "qp_failures": fast.stats.qp_failures,
        "target": {"median_us": TARGET_MEDIAN_US, "at_most_fraction_of_baseline": 0.5},
    }
    result["meets_target"] = bool(result["safecoop"]["median_us"] <= TARGET_MEDIAN_US
                                  and result["speedup_median"] >= 2.0)
    return result


def format_table(r: dict) -> str:
    f, n = r["safecoop"], r["naive_casadi_qpsolvers"]
    return "\n".join([
        f"planner tick, {r['scenario']} ({r['obstacles']} obstacles, {r['qp_rows']} QP rows), "
        f"{r['ticks']} recorded ticks",
        f"  {'path':34s} {'median [µs]':>12s} {'p99 [µs]':>10s}",
        f"  {'safecoop (generated C + PIQP)':34s} {f['median_us']:12.1f} {f['p99_us']:10.1f}",
        f"  {'naive (casadi.Function + qpsolvers)':34s} {n['median_us']:12.1f} {n['p99_us']:10.1f}",
        f"  speed-up (median): {r['speedup_median']:.2f}x; max |Δu| between paths "
        f"{r['max_velocity_difference_m_per_s']:.2e} m/s; QP failures {r['qp_failures']}",
        f"  target: median ≤ {r['target']['median_us']:.0f} µs and ≤ half the baseline → "
        f"{'met' if r['meets_target'] else 'NOT met'}",
    ])
