"""Benchmarks: `safecoop bench planner` and `safecoop bench mpc`.

planner: one planner tick, generated path against the naive path.

The ticks replay φ_k recorded from a noise-free closed-loop run of the scenario, so the QPs
are the ones the planner really meets (active sets change along the way). The two paths run
in alternating blocks of BLOCK ticks (each warm, as in a control loop; drifting machine load
hits both alike):

  * safecoop: `Planner.step` — one call into the generated C library for all rows, the
    nominal, the QP (the scenario's solver: DAQP by default), the residual check (stall detection off: the replayed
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
from safecoop.models.world import GROUND_FRICTION

from .. import simulate
from ..planner import Planner

TARGET_MEDIAN_US = 30.0
BLOCK = 500  # ticks per alternating block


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
    # Alternating blocks: each path runs as a control loop would (warm caches), and machine
    # noise that drifts over the run hits both alike.
    for start in range(0, ticks, BLOCK):
        block = range(start, min(start + BLOCK, ticks))
        for k in block:
            t0 = clock()
            fast.step(picks[k])
            t_fast[k] = (clock() - t0) / 1e3
        u_fast = [fast.step(picks[k]).copy() for k in block]
        for j, k in enumerate(block):
            t0 = clock()
            x = _naive_tick(functions, obstacles, gains, picks[k], P, cfg.gain, s.goals, cfg.weight)
            t_naive[k] = (clock() - t0) / 1e3
            if x is not None:
                max_diff = max(max_diff, float(np.max(np.abs(u_fast[j] - x))))

    def stats(t):
        return {"median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99)),
                "mean_us": float(t.mean())}

    result = {
        "benchmark": "planner tick",
        "scenario": s.name,
        "obstacles": len(s.obstacles),
        "qp_rows": fast.rows.m,
        "solver": fast.solver.name.upper(),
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
        f"  {'safecoop (generated C + ' + r['solver'] + ')':34s} {f['median_us']:12.1f} {f['p99_us']:10.1f}",
        f"  {'naive (casadi.Function + qpsolvers)':34s} {n['median_us']:12.1f} {n['p99_us']:10.1f}",
        f"  speed-up (median): {r['speedup_median']:.2f}x; max |Δu| between paths "
        f"{r['max_velocity_difference_m_per_s']:.2e} m/s; QP failures {r['qp_failures']}",
        f"  target: median ≤ {r['target']['median_us']:.0f} µs and ≤ half the baseline → "
        f"{'met' if r['meets_target'] else 'NOT met'}",
    ])


MPC_TARGET = {"median_us": 1000.0, "p99_us": 2000.0}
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


def mpc(ticks: int = 1000, scenario_name: str = "paper-4") -> dict:
    """One MPC tick on a recorded closed-loop sequence, against OSQP (qpsolvers) and qpSWIFT."""
    import qpsolvers
    import scipy.sparse as sp

    from .. import layered, loop
    from ..library import load_srb_library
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
    replay = SrbMpc(srb, SrbParams.from_library(srb), 2, dt=1.0 / loop.MPC_RATE_HZ, mu=GROUND_FRICTION)
    clock = time.perf_counter_ns
    t_ours, t_osqp, t_swift = [], [], []
    diff = {"osqp": [], "qpswift": []}
    failures = {"safecoop": 0, "osqp": 0, "qpswift": 0}
    for inputs in recorded:
        t0 = clock()
        sol = replay.solve(*inputs)
        t_ours.append((clock() - t0) / 1e3)
        if not sol.ok:
            failures["safecoop"] += 1
            continue
        Pd, c, A, b, G, h, lb, ub = _qp_snapshot(replay)
        P = sp.diags(Pd, format="csc")
        t0 = clock()
        x = qpsolvers.solve_qp(P, c, G, h, A, b, lb, ub, solver="osqp")  # its defaults
        t_osqp.append((clock() - t0) / 1e3)
        if x is None:
            failures["osqp"] += 1
        else:
            diff["osqp"].append(float(np.abs(x[:24] - sol.z[:24]).max()))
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
                diff["qpswift"].append(float(np.abs(r["sol"][:24] - sol.z[:24]).max()))

    def stats(t):
        t = np.asarray(t)
        return {"median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99))} if len(t) else None

    ours = stats(t_ours)
    result = {
        "benchmark": "MPC tick (294 variables)",
        "scenario": s.name,
        "ticks": len(recorded),
        "variables": replay.nz,
        "machine": f"{platform.processor() or platform.machine()}, Python {platform.python_version()}",
        "safecoop": ours,
        "osqp_qpsolvers": stats(t_osqp),
        "qpswift": stats(t_swift) if qpswift is not None else "not installed (pip install qpswift-sparse-bindings; GPL)",
        # per tick max |f_solver − f_safecoop| over the first step's 24 forces: median and max
        "force_difference_N": {k: {"median": float(np.median(v)), "max": float(np.max(v))}
                               for k, v in diff.items() if v},
        "failures": failures,
        "target": MPC_TARGET,
    }
    result["meets_target"] = bool(ours["median_us"] <= MPC_TARGET["median_us"]
                                  and ours["p99_us"] <= MPC_TARGET["p99_us"]
                                  and (qpswift is None or ours["median_us"] < np.median(t_swift)))
    return result


def format_mpc_table(r: dict) -> str:
    lines = [f"MPC tick, {r['scenario']} ({r['variables']} variables), {r['ticks']} recorded ticks",
             f"  {'path':46s} {'median [µs]':>12s} {'p99 [µs]':>10s}"]
    rows = [("safecoop (generated linearization + PIQP in place)", r["safecoop"]),
            ("OSQP via qpsolvers.solve_qp, defaults (QP only)", r["osqp_qpsolvers"])]
    if isinstance(r["qpswift"], dict):
        rows.append(("qpSWIFT run_sparse, cost ×1e-6 (QP only)", r["qpswift"]))
    for name, st in rows:
        lines.append(f"  {name:46s} {st['median_us']:12.0f} {st['p99_us']:10.0f}")
    if not isinstance(r["qpswift"], dict):
        lines.append(f"  qpSWIFT: {r['qpswift']}")
    for name, d in r["force_difference_N"].items():
        lines.append(f"  {name}: |Δf| vs safecoop per tick, median {d['median']:.3g} N, max {d['max']:.3g} N")
    lines.append(f"  failures {r['failures']}")
    lines.append(f"  target: median ≤ 1 ms, p99 ≤ 2 ms, faster than qpSWIFT → "
                 f"{'met' if r['meets_target'] else 'NOT met'}")
    return "\n".join(lines)


WBC_TARGET = {"median_us": 120.0, "dynamics_us": 3.0, "dynamics_speedup": 10.0}


def wbc(ticks: int = 3000) -> dict:
    """One WBC tick (generated terms + QP assembly + DAQP) on a recorded trot; the generated
    dynamics call against casadi.Function and Pinocchio; the real-time factor of the loop."""
    import pinocchio as pin

    from safecoop.codegen import a1_model
    from safecoop.models import a1 as a1_data

    from .. import walk
    from ..library import A1Terms, load_a1_library
    from ..wbc import WholeBodyController

    if ticks < 2000:
        raise ValueError("ticks must be ≥ 2000")
    # record a trot at 0.3 m/s (after 0.5 s settling) from the live loop (the one loop, truth
    # as the estimator so the recorded ticks are the controller's, not the filter's)
    from .. import loop
    from ..backends import mujoco_scene
    from ..backends.mujoco_backend import MujocoBackend, standing_state
    from ..stacks.estimators import TruthEstimator
    from ..stacks.single import SingleRobotStack

    backend = MujocoBackend.from_scene(mujoco_scene.SceneSpec(bases=((0.0, 0.0, a1_data.START_HEIGHT),)))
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

    library = load_a1_library()
    replay = WholeBodyController(A1Terms(library))
    clock = time.perf_counter_ns
    t_wbc, failures = [], 0
    for q, v, contact, targets in backend_log:
        t0 = clock()
        result = replay.solve(q, v, contact, targets)
        t_wbc.append((clock() - t0) / 1e3)
        failures += result.status != "solved"

    # the dynamics terms D(q), H(q, v) alone, three ways, on the recorded states
    dyn = A1Terms(library)
    symbolic = {f.name(): f for f in a1_model.build_functions()}["a1_dynamics"]
    model = pin.buildModelFromUrdf(str(a1_data.urdf_path()), pin.JointModelFreeFlyer())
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

    def stats(t):
        return {"median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99))}

    result = {
        "benchmark": "WBC tick (one A1)",
        "ticks": len(t_wbc),
        "machine": f"{platform.processor() or platform.machine()}, Python {platform.python_version()}",
        "wbc_tick": stats(t_wbc),
        "wbc_failures": int(failures),
        "dynamics_generated": stats(t_gen),
        "dynamics_casadi_function": stats(t_cas),
        "dynamics_pinocchio_python": stats(t_pin),
        "dynamics_speedup_vs_casadi": float(np.median(t_cas) / np.median(t_gen)),
        "loop_real_time_factor": real_time_factor,
        "target": WBC_TARGET,
    }
    result["meets_target"] = bool(result["wbc_tick"]["median_us"] <= WBC_TARGET["median_us"]
                                  and result["dynamics_generated"]["median_us"] <= WBC_TARGET["dynamics_us"]
                                  and result["dynamics_speedup_vs_casadi"] >= WBC_TARGET["dynamics_speedup"])
    return result


def format_wbc_table(r: dict) -> str:
    rows = [("WBC tick: generated terms + QP assembly + DAQP", r["wbc_tick"]),
            ("D(q), H(q, v): generated C (ctypes)", r["dynamics_generated"]),
            ("D(q), H(q, v): casadi.Function", r["dynamics_casadi_function"]),
            ("D(q), H(q, v): Pinocchio crba + rnea (Python)", r["dynamics_pinocchio_python"])]
    lines = [f"WBC, one A1 trotting at 0.3 m/s, {r['ticks']} recorded ticks",
             f"  {'path':48s} {'median [µs]':>12s} {'p99 [µs]':>10s}"]
    lines += [f"  {name:48s} {st['median_us']:12.1f} {st['p99_us']:10.1f}" for name, st in rows]
    lines.append(f"  generated vs casadi.Function: {r['dynamics_speedup_vs_casadi']:.1f}x; WBC failures "
                 f"{r['wbc_failures']}; whole loop (MuJoCo + MPC + WBC) real-time factor "
                 f"{r['loop_real_time_factor']:.2f}")
    lines.append(f"  target: WBC median ≤ 120 µs, dynamics ≤ 3 µs and ≥ 10x casadi.Function → "
                 f"{'met' if r['meets_target'] else 'NOT met'}")
    return "\n".join(lines)
