"""Benchmarks: `safecoop bench planner|mpc|wbc|loop`, one JSON shape for all.

Every benchmark returns

    {"benchmark": …,
     "ours":     {"name", "median_us", "p99_us", …},   the path the controllers run
     "baseline": {"name", "median_us", "p99_us", …},   today's reference path, same run
     "ratio_median": ours / baseline (medians),
     "max_difference": largest |Δ| between the two paths' solutions (None: nothing to compare),
     "max_difference_unit": "m/s" | "N" | "N·m" (None for `loop`),
     "target": {…}, "meets_target": bool, "machine": …,
     … target-specific fields}

`target` holds issue 8's "done when" figures. Each is an upper bound on the field of the same
name (`median_us` on ours, `ratio_median`, `max_difference`) except `real_time_factor`, a lower
bound on ours; `meets_target` is all of them, computed from the measured numbers (`_meets`).

planner: one planner tick, generated path against the naive path. The ticks replay φ_k
recorded from a noise-free closed-loop run of the scenario, so the QPs are the ones the
planner really meets (active sets change along the way). The two paths run in alternating
blocks of BLOCK ticks (each warm, as in a control loop; drifting machine load hits both alike):

  * ours:     `Planner.step` — one call into the generated C library (`safecoop_planner_tick`:
    every row, the nominal, the QP by its dual active set, the KKT acceptance; stall
    detection off: the replayed ticks are not a continuous run);
  * reference: the same rows in C with the QP by DAQP through its Python wrapper (the path
    before the generated tick), timed in the same blocks (`reference_path`);
  * baseline: `casadi.Function` per obstacle and for the rod (the symbolic source of the same
    rows), numpy assembly, `qpsolvers.solve_qp(..., solver="piqp")`.

mpc: one MPC tick of the pair on a recorded closed-loop sequence, in alternating blocks:

  * ours:     `SrbMpc.solve` with the generated tick (`safecoop_srb_pair_mpc`: linearization,
    λ eliminated, swing forces dropped, condensed onto the stance forces, dual active set, KKT
    acceptance, roll-out);
  * baseline: the path before it (`solver="piqp"`: generated horizon linearization, the full
    294-variable QP updated in place, PIQP with its multistage KKT solver).

The baseline's QPs are also solved with OSQP (qpsolvers) and, if installed, qpSWIFT
(`other_solvers`), outside the timed blocks.

wbc: one whole-body QP tick of one A1 on a recorded trot: ours the generated C tick
(`safecoop_a1_wbc`: terms, assembly, null-space elimination and the active-set QP, acceptance),
the baseline the numpy assembly + DAQP path (`WbcGains(solver="daqp")`); the generated dynamics
terms are timed against `casadi.Function` and Pinocchio as extra fields.

loop: both A1s on the rod in MuJoCo under all three layers (`cooperative.run`), every tick
timed (each from Python), against the same MuJoCo scene stepped alone for as many ticks
(constant zero torques, no controller): the real-time factor of each; and the same run with
its quiet ticks in C (`runtime/quiet_ticks`, what `plan` and campaigns run), untimed per tick.

CasADi and Pinocchio are imported for the baselines only.
"""

from __future__ import annotations

import math
import platform
import time

import numpy as np

from safecoop.models import scenario as scenarios
from safecoop.models.world import GROUND_FRICTION

from .. import simulate
from ..planner import Planner

BLOCK = 500  # ticks per alternating block
MPC_BLOCK = 100  # MPC ticks cost ≈ 1 ms: shorter blocks, still alternating
LOOP_DURATION_RANGE = (0.5, 600.0)  # `bench loop --duration` [s]

PLANNER_TARGET = {"median_us": 5.0, "ratio_median": 0.05, "far_obstacles_ratio": 2.0}
FAR_OBSTACLES = 300  # added 15–40 m from the scenario (obstacle culling's case)
MPC_TARGET = {"median_us": 100.0, "ratio_median": 0.15, "max_difference": 0.05}
WBC_TARGET = {"median_us": 20.0, "ratio_median": 0.15, "max_difference": 1e-6}
LOOP_TARGET = {"real_time_factor": 5.0}
# the generated dynamics call (an extra of `bench wbc`; its own target, unchanged)
DYNAMICS_TARGET = {"median_us": 3.0, "speedup_vs_casadi": 10.0}


def _machine() -> str:
    return f"{platform.processor() or platform.machine()}, Python {platform.python_version()}"


def _stats(times) -> dict:
    t = np.asarray(times, dtype=float)
    return {"median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99)),
            "mean_us": float(t.mean())}


def _meets(result: dict) -> bool:
    """All of `target`: upper bounds, except real_time_factor (a lower bound on ours)."""
    target, ours = result["target"], result["ours"]
    checks = []
    if "median_us" in target:
        checks.append(ours["median_us"] <= target["median_us"])
    if "ratio_median" in target:
        checks.append(result["ratio_median"] <= target["ratio_median"])
    if "max_difference" in target:
        d = result["max_difference"]
        checks.append(d is not None and math.isfinite(d) and d <= target["max_difference"])
    if "real_time_factor" in target:
        checks.append(ours["real_time_factor"] >= target["real_time_factor"])
    if "far_obstacles_ratio" in target:
        checks.append(result["far_obstacles"]["ratio_to_scenario"] <= target["far_obstacles_ratio"])
    return bool(checks) and all(checks)


def _result(benchmark: str, ours: dict, baseline: dict, max_difference, unit, target: dict,
            **extra) -> dict:
    result = {
        "benchmark": benchmark,
        "ours": ours,
        "baseline": baseline,
        "ratio_median": float(ours["median_us"] / baseline["median_us"]),
        "max_difference": None if max_difference is None else float(max_difference),
        "max_difference_unit": unit,
        "target": dict(target),
        "meets_target": False,
        "machine": _machine(),
        **extra,
    }
    result["meets_target"] = _meets(result)
    return result


def _verdict(r: dict) -> str:
    return "met" if r["meets_target"] else "NOT met"


def _difference(r: dict) -> str:
    d = r["max_difference"]
    return "n/a (no tick both paths solved)" if d is None else f"{d:.2e} {r['max_difference_unit']}"


def _target_text(r: dict, what: str) -> str:
    t = r["target"]
    parts = [f"median ≤ {t['median_us']:g} µs", f"≤ {t['ratio_median']:g}× the baseline"]
    if "max_difference" in t:
        parts.append(f"{what} within {t['max_difference']:g} {r['max_difference_unit']}")
    if "far_obstacles_ratio" in t:
        parts.append(f"{FAR_OBSTACLES} far obstacles ≤ {t['far_obstacles_ratio']:g}× the tick")
    return f"  target: {', '.join(parts)} → {_verdict(r)}"


# -- planner -------------------------------------------------------------------------------------
def _naive_tick(functions, obstacles, gains, phi, P, kd_gain, goal, weight):
    import qpsolvers

    f_obs, _f_rod, f_sampled = functions
    alpha_agent, alpha_co, alpha_hc, psi, eps, dt, w_max, _, _ = gains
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

    fast = Planner(s.with_planner(deadlock_resolution=False, guard_whole_rod=False))  # as the naive tick
    daqp_path = Planner(s.with_planner(deadlock_resolution=False, guard_whole_rod=False, solver="daqp"))
    functions = planner_model.build_functions(fast.library.eta)
    obstacles = s.obstacle_array()
    gains = [cfg.alpha_agent, cfg.alpha_co, cfg.alpha_hc_value, s.psi, cfg.epsilon, cfg.dt,
             cfg.tangential_speed_max, 0.0, 0.0]  # no guard: the naive tick has the paper's points
    P = 2.0 * cfg.weight * np.eye(4)
    clock = time.perf_counter_ns
    t_fast, t_naive, t_daqp = np.empty(ticks), np.empty(ticks), np.empty(ticks)
    max_diff, naive_failures, reference_diff = None, 0, 0.0
    for k in range(20):  # warm up both paths
        fast.step(picks[k])
        _naive_tick(functions, obstacles, gains, picks[k], P, cfg.gain, s.goals, cfg.weight)
    # Alternating blocks: each path runs as a control loop would (warm caches), and machine
    # noise that drifts over the run hits both alike.
    for start in range(0, ticks, BLOCK):
        block = range(start, min(start + BLOCK, ticks))
        for k in block:
            t0 = clock()
            fast.step(picks[k])
            t_fast[k] = (clock() - t0) / 1e3
        u_fast = [fast.step(picks[k]).copy() for k in block]
        for k in block:
            t0 = clock()
            daqp_path.step(picks[k])
            t_daqp[k] = (clock() - t0) / 1e3
        reference_diff = max(reference_diff, max(float(np.max(np.abs(daqp_path.step(picks[k]) - u)))
                                                 for k, u in zip(block, u_fast)))
        for j, k in enumerate(block):
            t0 = clock()
            x = _naive_tick(functions, obstacles, gains, picks[k], P, cfg.gain, s.goals, cfg.weight)
            t_naive[k] = (clock() - t0) / 1e3
            if x is None:
                naive_failures += 1
            else:
                d = float(np.max(np.abs(u_fast[j] - x)))
                max_diff = d if max_diff is None else max(max_diff, d)

    return _result(
        "planner tick",
        {"name": "safecoop: generated C tick: rows, nominal, active-set QP, KKT check (Planner.step)",
         **_stats(t_fast)},
        {"name": "naive: casadi.Function per obstacle + qpsolvers.solve_qp(solver='piqp')",
         **_stats(t_naive)},
        max_diff, "m/s", PLANNER_TARGET,
        scenario=s.name, obstacles=len(s.obstacles), qp_rows=fast.rows.m, solver="generated",
        ticks=ticks, failures={"ours": fast.stats.qp_failures, "baseline": naive_failures},
        reference_path={"name": "generated C rows + DAQP via its Python wrapper (solver = daqp)",
                        **_stats(t_daqp), "max_difference": reference_diff,
                        "failures": daqp_path.stats.qp_failures},
        far_obstacles=_far_obstacles(s, picks))


def _far_obstacles(s, picks) -> dict:
    """The same ticks with FAR_OBSTACLES more obstacles 15–40 m away: culled (the default)
    against the scenario alone and against every row, in alternating blocks."""
    import dataclasses

    rng = np.random.default_rng(1)
    angle, radius = rng.uniform(0, 2 * np.pi, FAR_OBSTACLES), rng.uniform(15.0, 40.0, FAR_OBSTACLES)
    far = tuple(scenarios.Obstacle((float(2 + r * np.cos(a)), float(r * np.sin(a))), 0.3)
                for a, r in zip(angle, radius))
    crowded = dataclasses.replace(s, obstacles=s.obstacles + far).with_planner(deadlock_resolution=False)
    paths = {"scenario": Planner(s.with_planner(deadlock_resolution=False)), "culled": Planner(crowded),
             "every_row": Planner(crowded, cull=False)}
    times = {name: np.empty(len(picks)) for name in paths}
    worst = 0.0
    clock = time.perf_counter_ns
    for start in range(0, len(picks), BLOCK):
        block = range(start, min(start + BLOCK, len(picks)))
        for name, planner in paths.items():
            for k in block:
                t0 = clock()
                planner.step(picks[k])
                times[name][k] = (clock() - t0) / 1e3
        worst = max(worst, max(float(np.max(np.abs(paths["culled"].step(picks[k])
                                                   - paths["every_row"].step(picks[k])))) for k in block))
    stats = {name: _stats(t) for name, t in times.items()}
    culled = paths["culled"].stats
    return {"obstacles": len(crowded.obstacles), **{f"{name}_us": v for name, v in stats.items()},
            "ratio_to_scenario": stats["culled"]["median_us"] / stats["scenario"]["median_us"],
            "culled_vs_every_row_max_difference": worst, "culling_retries": culled.culling_retries,
            "qp_failures": culled.qp_failures}


def format_table(r: dict) -> str:
    f, n, d = r["ours"], r["baseline"], r["reference_path"]
    return "\n".join([
        f"planner tick, {r['scenario']} ({r['obstacles']} obstacles, {r['qp_rows']} QP rows), "
        f"{r['ticks']} recorded ticks",
        f"  {'path':46s} {'median [µs]':>12s} {'p99 [µs]':>10s}",
        f"  {'ours: generated C tick (rows + QP + check)':46s} {f['median_us']:12.1f} {f['p99_us']:10.1f}",
        f"  {'reference: C rows + DAQP (Python wrapper)':46s} {d['median_us']:12.1f} {d['p99_us']:10.1f}",
        f"  {'baseline: casadi.Function + qpsolvers (piqp)':46s} {n['median_us']:12.1f} {n['p99_us']:10.1f}",
        f"  ours/baseline (median) {r['ratio_median']:.3f} ({1 / r['ratio_median']:.1f}x faster); "
        f"max |Δu| between paths {_difference(r)}; QP failures {r['failures']}",
        _target_text(r, "velocities"),
        f"  + {r['far_obstacles']['obstacles'] - r['obstacles']} obstacles 15–40 m away: culled "
        f"{r['far_obstacles']['culled_us']['median_us']:.1f} µs median "
        f"({r['far_obstacles']['ratio_to_scenario']:.2f}× the scenario's "
        f"{r['far_obstacles']['scenario_us']['median_us']:.1f} µs in the same run), every row "
        f"{r['far_obstacles']['every_row_us']['median_us']:.1f} µs; culled = every row to "
        f"{r['far_obstacles']['culled_vs_every_row_max_difference']:.1e} m/s",
    ])


# -- MPC -----------------------------------------------------------------------------------------
QPSWIFT_COST_SCALE = 1e-6


def _qp_snapshot(mpc):
    """The QP the MPC just solved, as plain arrays (P is diagonal)."""
    return (mpc._P.diagonal().copy(), mpc._c.copy(), mpc._A.copy(), mpc._b.copy(), mpc._G.copy(),
            mpc._h_u.copy(), mpc._x_l.copy(), mpc._x_u.copy())


def _bounds_as_rows(G, h, A, b, lb, ub):
    """For solvers without bounds: fixed variables (lb = ub, swing-foot forces) become equality
    rows — as two inequalities they would leave an interior-point method no interior — and
    the other finite bounds become rows of G."""
    import scipy.sparse as sp

    eye = sp.eye(len(lb), format="csr")
    fixed = np.flatnonzero(np.isfinite(lb) & (lb == ub))
    up = np.flatnonzero(np.isfinite(ub) & (lb != ub))
    lo = np.flatnonzero(np.isfinite(lb) & (lb != ub))
    G_all = sp.vstack([G, eye[up], -eye[lo]], format="csc")
    A_all = sp.vstack([A, eye[fixed]], format="csc")
    return G_all, np.concatenate([h, ub[up], -lb[lo]]), A_all, np.concatenate([b, lb[fixed]])


def _difference_stats(values) -> dict | None:
    return {"median": float(np.median(values)), "max": float(np.max(values))} if values else None


def mpc(ticks: int = 1000, scenario_name: str = "paper-4") -> dict:
    """One MPC tick on a recorded closed-loop sequence: the generated tick against the full
    294-variable PIQP path, and the baseline's QPs solved by OSQP (qpsolvers) and qpSWIFT (if
    installed)."""
    import qpsolvers
    import scipy.sparse as sp

    from .. import layered, loop
    from ..library import load_robot_library, load_srb_library
    from ..mpc import SrbMpc
    from ..srb import SrbParams

    if ticks < 500:
        raise ValueError("ticks must be ≥ 500")
    s = scenarios.load(scenario_name)
    recorded: list = []
    layered.run(s, duration=(ticks - 1) / loop.MPC_RATE_HZ, record=recorded)
    try:
        import qpSWIFT_sparse_bindings as qpswift  # GPL, optional: benchmark only
    except ImportError:
        qpswift = None
    srb = load_srb_library()

    def replay(solver):
        return SrbMpc(srb, SrbParams.from_library(load_robot_library()), 2, dt=1.0 / loop.MPC_RATE_HZ,
                      mu=GROUND_FRICTION, solver=solver)

    # each replays the whole sequence in order (warm: linearized at its own previous solution)
    ours, baseline = replay("generated"), replay("piqp")
    clock = time.perf_counter_ns
    t_ours, t_base, t_osqp, t_swift, active = [], [], [], [], []
    diff = {"baseline": [], "osqp": [], "qpswift": []}  # per tick max |Δf| over the first step's forces
    failures = {"ours": 0, "baseline": 0, "osqp": 0, "qpswift": 0}
    for start in range(0, len(recorded), MPC_BLOCK):
        block = recorded[start:start + MPC_BLOCK]
        f_ours = []
        for inputs in block:
            t0 = clock()
            sol = ours.solve(*inputs)
            t_ours.append((clock() - t0) / 1e3)
            failures["ours"] += not sol.ok
            active.append(ours._tick.io.active)
            f_ours.append(sol.f.copy() if sol.ok else None)
        snapshots = []
        for inputs, f in zip(block, f_ours):
            t0 = clock()
            sol = baseline.solve(*inputs)
            t_base.append((clock() - t0) / 1e3)
            if not sol.ok:
                failures["baseline"] += 1
                continue
            if f is not None:
                diff["baseline"].append(float(np.abs(f - sol.f).max()))
            snapshots.append((_qp_snapshot(baseline), sol.f.copy()))
        # the other solvers on the baseline's QPs, outside the two timed blocks
        nf = baseline.nf
        for (Pd, c, A, b, G, h, lb, ub), f in snapshots:
            P = sp.diags(Pd, format="csc")
            t0 = clock()
            x = qpsolvers.solve_qp(P, c, G, h, A, b, lb, ub, solver="osqp")  # its defaults
            t_osqp.append((clock() - t0) / 1e3)
            if x is None:
                failures["osqp"] += 1
            else:
                diff["osqp"].append(float(np.abs(x[:nf] - f).max()))
            if qpswift is not None:
                G_all, h_all, A_all, b_all = _bounds_as_rows(G, h, A, b, lb, ub)
                # qpSWIFT hits its iteration limit on the raw cost (weights span 1e-2 … 1e8);
                # the cost scaled by 1e-6 has the same minimizer and converges.
                t0 = clock()
                r = qpswift.run_sparse(Pd * QPSWIFT_COST_SCALE, c * QPSWIFT_COST_SCALE, h_all, G_all,
                                       b_all, A_all, {})
                t_swift.append((clock() - t0) / 1e3)
                if r["basicInfo"]["ExitFlag"] != 0:
                    failures["qpswift"] += 1
                else:
                    diff["qpswift"].append(float(np.abs(r["sol"][:nf] - f).max()))

    def other(t):
        return _stats(t) if t else None

    return _result(
        f"MPC tick ({baseline.nz} variables)",
        {"name": "safecoop: the generated MPC tick (condensed onto the stance forces, dual active "
                 "set, one C call)", **_stats(t_ours)},
        {"name": f"today's path: generated linearization + full {baseline.nz}-variable QP, PIQP "
                 "(multistage KKT) in place", **_stats(t_base)},
        max(diff["baseline"]) if diff["baseline"] else None, "N", MPC_TARGET,
        scenario=s.name, ticks=len(recorded), variables=baseline.nz,
        condensed_variables=int(3 * np.count_nonzero(recorded[0][3] > 0)),
        active_rows={"median": float(np.median(active)), "max": int(np.max(active))},
        other_solvers={
            "osqp_qpsolvers": other(t_osqp),
            "qpswift": other(t_swift) if qpswift is not None
            else "not installed (pip install qpswift-sparse-bindings; GPL)"},
        # per tick max |f − f_baseline| over the first step's 24 forces: median and max over ticks
        force_difference_N={k: _difference_stats(v) for k, v in diff.items() if v},
        failures=failures)


def format_mpc_table(r: dict) -> str:
    lines = [f"MPC tick, {r['scenario']} ({r['variables']} variables), {r['ticks']} recorded ticks",
             f"  {'path':52s} {'median [µs]':>12s} {'p99 [µs]':>10s}"]
    rows = [(f"ours: generated tick, condensed ({r['condensed_variables']} variables)", r["ours"]),
            (f"baseline: full {r['variables']}-variable QP, PIQP in place", r["baseline"])]
    others = r["other_solvers"]
    if others["osqp_qpsolvers"]:
        rows.append(("OSQP via qpsolvers.solve_qp, defaults (QP only)", others["osqp_qpsolvers"]))
    if isinstance(others["qpswift"], dict):
        rows.append(("qpSWIFT run_sparse, cost ×1e-6 (QP only)", others["qpswift"]))
    for name, st in rows:
        lines.append(f"  {name:52s} {st['median_us']:12.0f} {st['p99_us']:10.0f}")
    lines.append(f"  active rows at the solution: median {r['active_rows']['median']:.0f}, "
                 f"max {r['active_rows']['max']}")
    if not isinstance(others["qpswift"], dict):
        lines.append(f"  qpSWIFT: {others['qpswift']}")
    lines.append(f"  ours/baseline (median) {r['ratio_median']:.3f}; max |Δf| ours vs baseline "
                 f"{_difference(r)}")
    for name, d in r["force_difference_N"].items():
        if name != "baseline":
            lines.append(f"  {name}: |Δf| vs the baseline per tick, median {d['median']:.3g} N, "
                         f"max {d['max']:.3g} N")
    lines.append(f"  failures {r['failures']}")
    lines.append(_target_text(r, "forces"))
    return "\n".join(lines)


# -- WBC -----------------------------------------------------------------------------------------
def wbc(ticks: int = 3000) -> dict:
    """One WBC tick on a recorded trot: ours the generated C tick (terms, assembly, solve and
    acceptance in one call), the baseline the numpy assembly + DAQP path it replaced; the
    generated dynamics call against casadi.Function and Pinocchio; the real-time factor of the
    recording loop."""
    import pinocchio as pin

    from safecoop.codegen import robot_model
    from safecoop.models import robot as robot_models

    from .. import walk
    from ..library import RobotTerms, load_robot_library
    from ..wbc import WbcGains, WholeBodyController

    if ticks < 2000:
        raise ValueError("ticks must be ≥ 2000")
    # record a trot at 0.3 m/s (after 0.5 s settling) from the live loop (the one loop, truth
    # as the estimator so the recorded ticks are the controller's, not the filter's)
    from .. import loop
    from ..backends import mujoco_scene
    from ..backends.mujoco_backend import MujocoBackend, standing_state
    from ..stacks.estimators import TruthEstimator
    from ..stacks.single import SingleRobotStack

    a1 = robot_models.load("a1")
    backend = MujocoBackend.from_scene(mujoco_scene.SceneSpec(bases=((0.0, 0.0, a1.start_height),)))
    backend.set_state([standing_state()])
    rates = loop.Rates(loop.BASE_RATE_HZ, mpc_hz=loop.MPC_RATE_HZ, record_hz=loop.BASE_RATE_HZ)
    settle = 500
    controller = SingleRobotStack(TruthEstimator(backend, 0), rates,
                                  command=lambda t: walk.Command(vx=0.3) if t >= settle * rates.dt else walk.Command())
    backend_log: list = []

    def sample(k, t, y):
        if k >= settle:
            backend_log.append((controller.state.q.copy(), controller.state.v.copy(), *controller.last_inputs))
        return {}

    wall = time.perf_counter()
    loop.run(backend, controller, rates, (settle + ticks) * rates.dt, loop.Recorder(sample))
    loop_wall = time.perf_counter() - wall
    real_time_factor = (settle + ticks) * backend.dt / loop_wall

    library = load_robot_library("a1")
    ours = WholeBodyController(RobotTerms(library))
    baseline = WholeBodyController(RobotTerms(library), WbcGains(solver="daqp"))
    clock = time.perf_counter_ns
    t_ours, t_base, diffs = [], [], []
    failures = {"ours": 0, "baseline": 0}
    for start in range(0, len(backend_log), BLOCK):
        block = backend_log[start:start + BLOCK]
        tau_ours = []
        for q, v, contact, targets in block:
            t0 = clock()
            result = ours.solve(q, v, contact, targets)
            t_ours.append((clock() - t0) / 1e3)
            failures["ours"] += result.status != "solved"
            tau_ours.append(result.tau.copy() if result.status == "solved" else None)
        for (q, v, contact, targets), tau in zip(block, tau_ours):
            t0 = clock()
            result = baseline.solve(q, v, contact, targets)
            t_base.append((clock() - t0) / 1e3)
            failures["baseline"] += result.status != "solved"
            if tau is not None and result.status == "solved":
                diffs.append(float(np.abs(tau - result.tau).max()))

    # the dynamics terms D(q), H(q, v) alone, three ways, on the recorded states
    dyn = RobotTerms(library)
    symbolic = {f.name(): f for f in robot_model.build_functions(a1)}["a1_dynamics"]
    model = pin.buildModelFromUrdf(str(a1.urdf), pin.JointModelFreeFlyer())
    data = model.createData()
    zero = np.zeros(18)
    states = [(q, v) for q, v, _, _ in backend_log[:2000]]
    t_gen, t_cas, t_pin = [], [], []

    def generated(q, v):
        dyn.dynamics(q, v)

    def casadi_function(q, v):
        symbolic(q, v)

    def pinocchio_python(q, v):
        pin.crba(model, data, q)
        pin.rnea(model, data, q, v, zero)

    # alternating warm blocks, as in the planner benchmark
    for start in range(0, len(states), BLOCK):
        block = states[start:start + BLOCK]
        for fn, times in ((generated, t_gen), (casadi_function, t_cas), (pinocchio_python, t_pin)):
            for q, v in block:
                t0 = clock()
                fn(q, v)
                times.append((clock() - t0) / 1e3)

    speedup = float(np.median(t_cas) / np.median(t_gen))
    dynamics_generated = _stats(t_gen)
    return _result(
        "WBC tick (one A1)",
        {"name": "safecoop: generated C tick: terms, assembly, null-space + active-set QP, "
                 "acceptance (WholeBodyController.solve)", **_stats(t_ours)},
        {"name": "reference: generated terms + numpy QP assembly + DAQP (solver = daqp)", **_stats(t_base)},
        max(diffs) if diffs else None, "N·m", WBC_TARGET,
        ticks=len(t_ours),
        failures={k: int(v) for k, v in failures.items()},
        dynamics_generated=dynamics_generated,
        dynamics_casadi_function=_stats(t_cas),
        dynamics_pinocchio_python=_stats(t_pin),
        dynamics_speedup_vs_casadi=speedup,
        dynamics_target=DYNAMICS_TARGET,
        dynamics_meets_target=bool(dynamics_generated["median_us"] <= DYNAMICS_TARGET["median_us"]
                                   and speedup >= DYNAMICS_TARGET["speedup_vs_casadi"]),
        loop_real_time_factor=real_time_factor)


def format_wbc_table(r: dict) -> str:
    rows = [("ours: generated C tick (terms + QP + check)", r["ours"]),
            ("baseline: generated terms + numpy + DAQP", r["baseline"]),
            ("D(q), H(q, v): generated C (ctypes)", r["dynamics_generated"]),
            ("D(q), H(q, v): casadi.Function", r["dynamics_casadi_function"]),
            ("D(q), H(q, v): Pinocchio crba + rnea (Python)", r["dynamics_pinocchio_python"])]
    lines = [f"WBC, one A1 trotting at 0.3 m/s, {r['ticks']} recorded ticks",
             f"  {'path':48s} {'median [µs]':>12s} {'p99 [µs]':>10s}"]
    lines += [f"  {name:48s} {st['median_us']:12.1f} {st['p99_us']:10.1f}" for name, st in rows]
    lines.append(f"  ours/baseline (median) {r['ratio_median']:.3f}; max |Δτ| ours vs baseline "
                 f"{_difference(r)}; failures {r['failures']}")
    dt = r["dynamics_target"]
    lines.append(f"  generated vs casadi.Function: {r['dynamics_speedup_vs_casadi']:.1f}x (target "
                 f"≤ {dt['median_us']:g} µs and ≥ {dt['speedup_vs_casadi']:g}x → "
                 f"{'met' if r['dynamics_meets_target'] else 'NOT met'}); recording loop "
                 f"(MuJoCo + MPC + WBC) real-time factor {r['loop_real_time_factor']:.2f}")
    lines.append(_target_text(r, "torques"))
    return "\n".join(lines)


# -- the MuJoCo pair -----------------------------------------------------------------------------
def _physics_only(scenario, ticks: int) -> dict:
    """The scene `cooperative.run` builds (both robots standing, rod, obstacles) stepped alone:
    constant zero torques, no read, no controller, every `MujocoBackend.step` (mj_step2 +
    mj_step1 = one mj_step) timed."""
    from safecoop.models import robot as robot_models

    from ..backends import mujoco_scene
    from ..backends.mujoco_backend import MujocoBackend, standing_state

    s = scenario.starts
    starts = [(s[0], s[1]), (s[2], s[3])]
    backend = MujocoBackend.from_scene(mujoco_scene.SceneSpec(
        bases=tuple((*p, robot_models.load("a1").start_height) for p in starts), rod_length=scenario.rod_length,
        obstacles=tuple((*o.center, o.radius) for o in scenario.obstacles)))
    backend.set_state([standing_state(p) for p in starts])
    backend.write([np.zeros(12) for _ in starts])
    clock = time.perf_counter_ns
    times, contacts = np.empty(ticks), np.empty(ticks)
    wall = time.perf_counter()
    for k in range(ticks):
        t0 = clock()
        backend.step()
        times[k] = (clock() - t0) / 1e3
        contacts[k] = backend.data.ncon
    wall = time.perf_counter() - wall
    return {"times": times, "wall_s": wall, "real_time_factor": ticks * backend.dt / wall,
            "contacts_mean": float(contacts.mean())}


def pair_loop(duration: float = 5.0, scenario_name: str = "paper-4") -> dict:
    """Both A1s on the rod in MuJoCo under all three layers (`cooperative.run`, every tick
    timed) against the same scene's physics alone for as many ticks."""
    from .. import cooperative

    low, high = LOOP_DURATION_RANGE
    if not low <= duration <= high:
        raise ValueError(f"duration must be in {low} … {high} s")
    s = scenarios.load(scenario_name)
    clock = time.perf_counter_ns
    stamps, contacts = [], []

    def on_tick(backend, controller):
        stamps.append(clock())
        contacts.append(backend.data.ncon)

    log = cooperative.run(s, duration, on_tick=on_tick)
    summary = cooperative.summary(log, s)
    tick_us = np.diff(np.asarray(stamps, dtype=float)) / 1e3  # the whole loop, every tick
    control_us = log.control_us  # the controller's part of every tick
    contacts_mean = float(np.mean(contacts[1:]))
    physics = _physics_only(s, log.ticks)
    quiet = cooperative.run(s, duration)  # no on_tick: its quiet ticks in C (`runtime/quiet_ticks`)
    control_stats = _stats(control_us)
    return _result(
        "MuJoCo pair loop",
        {"name": "MuJoCo pair, all three layers (cooperative.run: estimators → planner → pair "
                 "MPC → two WBCs, read/write, mj_step, 200 Hz log)", **_stats(tick_us),
         "control_median_us": control_stats["median_us"], "control_p99_us": control_stats["p99_us"],
         "real_time_factor": float(summary["real_time_factor"]), "wall_s": log.wall_s},
        {"name": "mj_step only", **_stats(physics["times"]),
         "real_time_factor": float(physics["real_time_factor"]), "wall_s": physics["wall_s"]},
        None, None, LOOP_TARGET,
        scenario=s.name, duration_s=float(duration), ticks=int(log.ticks), dt_s=float(log.dt),
        per_tick_timing="every tick",
        physics_torques="constant zero torques (the robots settle onto the ground)",
        contacts_mean={"ours": contacts_mean, "baseline": physics["contacts_mean"]},
        fell=bool(summary["fell"]), mpc_failures=int(summary["mpc_failures"]),
        wbc_failures=summary["wbc_failures"],
        quiet_ticks={"real_time_factor": quiet.ticks * quiet.dt / quiet.wall_s, "wall_s": quiet.wall_s})


def format_loop_table(r: dict) -> str:
    o, b = r["ours"], r["baseline"]
    return "\n".join([
        f"MuJoCo pair, {r['scenario']}, {r['duration_s']:g} s ({r['ticks']} ticks of "
        f"{r['dt_s'] * 1e3:g} ms), per tick timed on {r['per_tick_timing']}",
        f"  {'path':44s} {'median [µs]':>12s} {'p99 [µs]':>10s} {'real time':>10s}",
        f"  {'ours: all three layers + MuJoCo':44s} {o['median_us']:12.0f} {o['p99_us']:10.0f} "
        f"{o['real_time_factor']:9.2f}x",
        f"  {'  of which the controller (control_us)':44s} {o['control_median_us']:12.0f} "
        f"{o['control_p99_us']:10.0f}",
        f"  {'ours, quiet ticks in C (campaigns, plan)':44s} {'':>12s} {'':>10s} "
        f"{r['quiet_ticks']['real_time_factor']:9.2f}x",
        f"  {'baseline: mj_step only, same scene':44s} {b['median_us']:12.0f} {b['p99_us']:10.0f} "
        f"{b['real_time_factor']:9.2f}x",
        f"  ours/baseline (median) {r['ratio_median']:.1f}; fell {r['fell']}, MPC failures "
        f"{r['mpc_failures']}, WBC failures {r['wbc_failures']}",
        f"  target: real-time factor ≥ {r['target']['real_time_factor']:g} → {_verdict(r)}",
    ])
