"""The planner's CBFs, gradients and QP, checked independently of the generated code and solver."""

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safecoop.models import scenario as scenarios
from safecoop.models.errors import InputError
from safecoop.runtime.planner import Planner
from safecoop.runtime.qp import kkt_residuals
from safecoop.runtime.library import RowsCall

import reference as ref


def _gains(cfg, psi):
    return np.array([cfg.alpha_agent, cfg.alpha_co, cfg.alpha_hc_value, psi, cfg.epsilon, cfg.dt,
                     cfg.tangential_speed_max, 0.0, 0.0])


def _phi_on_rod(center, theta, length=1.0):
    h = 0.5 * length * np.array([np.cos(theta), np.sin(theta)])
    return np.concatenate([center + h, center - h])


def test_cbf_values_match_reference_formulas(library, rng):
    cfg = scenarios.PlannerConfig()
    for _ in range(100):
        obstacles = np.column_stack([rng.uniform(-2, 2, (3, 2)), rng.uniform(0.1, 0.5, 3)])
        call = RowsCall(library, obstacles, _gains(cfg, 1.0), sampled_data=False)
        phi = _phi_on_rod(rng.uniform(-2, 2, 2), rng.uniform(-np.pi, np.pi))
        call(phi)
        np.testing.assert_allclose(call.h, ref.all_h(phi, obstacles, library.eta, 1.0, cfg.epsilon),
                                   rtol=1e-12, atol=1e-14)


def test_cbf_gradients_equal_finite_differences(library, rng):
    """G = −∇hᵀ from the generated code against central differences of the generated h."""
    cfg = scenarios.PlannerConfig()
    step = 1e-6
    for _ in range(50):
        obstacles = np.column_stack([rng.uniform(-2, 2, (2, 2)), rng.uniform(0.1, 0.5, 2)])
        call = RowsCall(library, obstacles, _gains(cfg, 1.0), sampled_data=False)
        phi = _phi_on_rod(rng.uniform(-2, 2, 2), rng.uniform(-np.pi, np.pi))
        call(phi)
        grad = -call.G.copy()
        fd = np.zeros_like(grad)
        for j in range(4):
            e = np.zeros(4)
            e[j] = step
            call(phi + e)
            hp = call.h.copy()
            call(phi - e)
            fd[:, j] = (hp - call.h) / (2 * step)
        np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-7)
        # and against the analytic reference
        expect = np.vstack([ref.obstacle_grad(phi, ob, library.eta) for ob in obstacles] + [ref.rod_grad(phi)])
        np.testing.assert_allclose(grad, expect, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("rod_rows", ["paper", "sampled-data"])
def test_qp_solution_satisfies_kkt(paper_scenarios, rng, rod_rows):
    """Stationarity, primal feasibility and complementarity with solver-independent multipliers."""
    s = paper_scenarios["paper-4"].with_planner(rod_rows=rod_rows, deadlock_resolution=False)
    planner = Planner(s)
    P = 2 * s.planner.weight * np.eye(4)
    active_seen = 0
    for _ in range(300):
        phi = _phi_on_rod(rng.uniform([0.0, -1.5], [4.0, 1.5]), rng.uniform(-np.pi, np.pi))
        if ref.all_h(phi, s.obstacle_array(), planner.library.eta, s.psi, s.planner.epsilon)[:-2].min() < 0.02:
            continue
        u = planner.step(phi).copy()
        kd = s.planner.gain * (s.goals - phi)
        G, b = planner.rows.G, planner.rows.b
        r = kkt_residuals(P, -P @ kd, G, b, u)
        assert r.primal <= 1e-7
        assert r.stationarity <= 1e-6 * max(1.0, np.abs(P @ kd).max())
        assert r.complementarity <= 1e-8
        active_seen += int(np.any(r.multipliers > 1e-9))
    assert planner.stats.qp_failures == 0
    assert active_seen > 20, "the sampled states should exercise active constraints"


def test_kkt_check_detects_a_wrong_solution():
    P, q = np.eye(2), np.array([-1.0, -1.0])
    G, b = np.array([[1.0, 0.0]]), np.array([0.5])
    good = kkt_residuals(P, q, G, b, np.array([0.5, 1.0]))
    assert good.stationarity < 1e-12 and good.primal == 0
    bad = kkt_residuals(P, q, G, b, np.array([0.4, 1.0]))  # feasible, not optimal
    assert bad.stationarity > 0.05
    infeasible = kkt_residuals(P, q, G, b, np.array([0.7, 1.0]))
    assert infeasible.primal == pytest.approx(0.2)


obstacle_st = st.tuples(st.floats(-2.5, 2.5), st.floats(-2.5, 2.5), st.floats(0.05, 0.8))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(obstacles=st.lists(obstacle_st, min_size=0, max_size=6),
       center=st.tuples(st.floats(-2, 2), st.floats(-2, 2)), theta=st.floats(-np.pi, np.pi),
       goal_shift=st.tuples(st.floats(-3, 3), st.floats(-3, 3)),
       rod_rows=st.sampled_from(["paper", "sampled-data"]),
       solver=st.sampled_from(["piqp", "daqp", "generated"]))
def test_every_cbf_condition_holds_whenever_the_qp_succeeds(library, obstacles, center, theta,
                                                            goal_shift, rod_rows, solver):
    phi = _phi_on_rod(np.array(center), theta)
    obstacles = np.array(obstacles, dtype=float).reshape(-1, 3)
    goals = phi + np.tile(goal_shift, 2)
    data = {"name": "random", "rod": {"length": 1.0},
            "agents": [{"start": list(phi[:2]), "goal": list(goals[:2])},
                       {"start": list(phi[2:]), "goal": list(goals[2:])}],
            "obstacles": [{"center": list(o[:2]), "radius": float(o[2])} for o in obstacles],
            "planner": {"rod_rows": rod_rows, "solver": solver, "deadlock_resolution": False}}
    try:
        s = scenarios.parse(data)
    except InputError:
        return  # a start inside an obstacle is rejected up front
    planner = Planner(s, library)
    u = planner.step(phi)
    if planner.stats.qp_failures:
        assert np.all(u == 0)  # the documented fallback
        return
    cfg, eta = s.planner, library.eta
    tol = 1e-7
    for ob in obstacles:  # continuous-time rows, reference gradients
        h, J = ref.obstacle_h(phi, ob, eta), ref.obstacle_grad(phi, ob, eta)
        alpha = np.r_[cfg.alpha_agent, cfg.alpha_agent, np.full(eta, cfg.alpha_co)]
        assert np.all(J @ u >= -alpha * h - tol)
    h_rod = ref.rod_h(phi, s.psi, cfg.epsilon)
    dt = cfg.dt
    # Discrete-time guarantee under the zero-order hold: h(φ + Δt u) ≥ (1 − αΔt) h(φ).
    phi_next = phi + dt * u
    for ob in obstacles:
        h, h_next = ref.obstacle_h(phi, ob, eta), ref.obstacle_h(phi_next, ob, eta)
        alpha = np.r_[cfg.alpha_agent, cfg.alpha_agent, np.full(eta, cfg.alpha_co)]
        assert np.all(h_next >= (1 - alpha * dt) * h - tol * dt)
    if rod_rows == "paper":
        assert np.all(ref.rod_grad(phi) @ u >= -cfg.alpha_hc_value * h_rod - tol)
    else:
        h_next = ref.rod_h(phi_next, s.psi, cfg.epsilon)
        assert np.all(h_next >= (1 - cfg.alpha_hc_value * dt) * h_rod - tol * dt)


def test_infeasible_qp_falls_back_to_the_minimum_violation_velocity_and_is_counted(library):
    """Agent 1 inside three overlapping obstacles whose CBFs push it three ways at once: no
    velocity satisfies every row; the relaxation's violates them least, and says by how much."""
    s = scenarios.parse({
        "name": "trap", "rod": {"length": 1.0},
        "agents": [{"start": [0.0, 0.0], "goal": [3.0, 0.0]}, {"start": [0.0, -1.0], "goal": [3.0, -1.0]}],
        "obstacles": [{"center": [5.0, 5.0], "radius": 0.1}],
        "planner": {"deadlock_resolution": False}})
    ring = [[0.1 * np.cos(a), 0.1 * np.sin(a) + 0.0, 0.25] for a in (np.pi / 2, np.pi * 7 / 6, np.pi * 11 / 6)]
    # replace() skips the loader's validation on purpose: the start is inside the obstacles.
    trapped = dataclasses.replace(s, obstacles=tuple(scenarios.Obstacle((o[0], o[1]), o[2]) for o in ring))
    planner = Planner(trapped, library)
    u = planner.step(trapped.starts).copy()
    assert planner.stats.qp_failures == 1 and planner.stats.relaxed == 1
    assert sum(planner.stats.failure_statuses.values()) == 1
    assert "solved" not in planner.stats.failure_statuses
    G, b = planner.rows.G, planner.rows.b
    violation = np.maximum(G @ u - b, 0.0)
    assert violation.max() == pytest.approx(planner.stats.max_violation, abs=1e-7) and violation.max() > 0
    # least squared violation: no worse than standing still, nor than any nearby velocity
    assert np.sum(violation**2) <= np.sum(np.maximum(-b, 0.0) ** 2)
    rng = np.random.default_rng(0)
    for _ in range(200):
        w = u + rng.normal(0.0, 0.05, 4)
        assert np.sum(np.maximum(G @ w - b, 0.0) ** 2) >= np.sum(violation**2) - 1e-9


def test_qpsolvers_backends_agree_with_piqp(paper_scenarios, rng):
    s = paper_scenarios["paper-3"].with_planner(deadlock_resolution=False)
    planners = {name: Planner(s.with_planner(solver=name)) for name in ("piqp", "daqp", "osqp", "generated")}
    for _ in range(50):
        phi = _phi_on_rod(rng.uniform([0.0, -1.5], [4.0, 1.5]), rng.uniform(-np.pi, np.pi))
        us = {name: p.step(phi).copy() for name, p in planners.items()}
        if any(p.stats.qp_failures for p in planners.values()):
            continue
        np.testing.assert_allclose(us["daqp"], us["piqp"], atol=1e-7)
        np.testing.assert_allclose(us["generated"], us["daqp"], atol=1e-9)
        np.testing.assert_allclose(us["osqp"], us["piqp"], atol=1e-3)  # first-order solver


def test_unknown_solver_is_a_clear_input_error(paper_scenarios):
    s = paper_scenarios["paper-2"].with_planner(solver="nosuchsolver")
    with pytest.raises(InputError, match="planner.solver.*nosuchsolver.*installed"):
        Planner(s)


def _crowded(paper_scenarios, rng, n_far=300):
    """paper-4 plus 8 obstacles scattered near its path and n_far 13–38 m from it."""
    s = paper_scenarios["paper-4"]
    near = [scenarios.Obstacle((float(x), float(y)), 0.15) for x, y in
            zip(rng.uniform(0.8, 3.5, 8), rng.choice([-1.9, 1.6], 8) + rng.normal(0, 0.05, 8))]
    angle = rng.uniform(0, 2 * np.pi, n_far)
    far = [scenarios.Obstacle((float(2 + r * np.cos(a)), float(r * np.sin(a))), 0.3)
           for a, r in zip(angle, rng.uniform(15.0, 40.0, n_far))]
    crowded = dataclasses.replace(s, obstacles=s.obstacles + tuple(near) + tuple(far))
    return crowded.with_planner(deadlock_resolution=False)  # the SE(2) search is not under test


def test_culled_obstacles_give_the_same_velocities(paper_scenarios, rng):
    """With 312 obstacles, the planner that keeps only those that can matter (runtime/culling.py)
    commands the velocities of the planner with every row, tick for tick along a closed loop."""
    s = _crowded(paper_scenarios, rng)
    culled, full = Planner(s), Planner(s, cull=False)
    assert culled._culling is not None and full._culling is None
    phi = s.starts.astype(float).copy()
    kept, worst = [], 0.0
    for _ in range(1000):  # 5 s at 200 Hz
        u = culled.step(phi).copy()
        worst = max(worst, np.abs(u - full.step(phi)).max())
        kept.append(len(culled._culling.kept))
        phi = phi + s.planner.dt * u
    assert worst < 1e-9, worst
    np.testing.assert_allclose(culled.h, full.h, atol=1e-12)  # logs still see every obstacle
    assert max(kept) < 20  # the far ring never becomes rows
    assert culled.stats.culling_retries <= 0.01 * culled.stats.ticks
    assert culled.stats.qp_failures == full.stats.qp_failures == 0


def test_culling_falls_back_when_a_dropped_row_could_bind(paper_scenarios, monkeypatch):
    """With a speed bound U far below the QP's answer, the rows dropped at the start could bind:
    the tick is solved again with every obstacle, and the velocity is the full QP's."""
    from safecoop.runtime import culling

    monkeypatch.setattr(culling, "SPEED", 0.01)  # [m/s]: drops everything more than 0.1 m away
    s = _crowded(paper_scenarios, np.random.default_rng(0), n_far=20)
    planner = Planner(s)
    u = planner.step(s.starts.astype(float)).copy()
    assert np.linalg.norm(u) > 0.1 * 0.3  # the answer is faster than α·(the nearest clearance)
    assert planner.stats.culling_retries == 1
    np.testing.assert_allclose(u, Planner(s, cull=False).step(s.starts.astype(float)), atol=1e-12)


@pytest.mark.parametrize("name", ["paper-2", "paper-3", "paper-4", "stuck-field"])
def test_the_generated_tick_is_the_kkt_point_daqp_finds(paper_scenarios, name):
    """Along a closed loop of each scenario: the C tick's velocity = DAQP's on the same rows
    (1e-9 m/s), the KKT conditions hold with the tick's own multipliers (≥ 0, stationarity of
    w‖u − k_d‖², complementarity), and also with multipliers fitted independently of any solver."""
    s = (paper_scenarios[name] if name in paper_scenarios else scenarios.load(name)).with_planner(
        deadlock_resolution=False)
    generated, daqp = Planner(s), Planner(s.with_planner(solver="daqp"))
    assert generated.tick is not None and daqp.tick is None
    cfg = s.planner
    P = 2 * cfg.weight * np.eye(4)
    phi, worst, iterations = s.starts.astype(float).copy(), 0.0, []
    for k in range(2000):  # 10 s at 200 Hz
        u = generated.step(phi).copy()
        worst = max(worst, np.abs(u - daqp.step(phi)).max())
        if k % 50 == 0:
            G, b, lam, kd = generated.rows.G, generated.rows.b, generated.tick.multipliers, generated.tick.kd
            assert np.all(lam >= 0) and np.max(G @ u - b) <= 1e-7
            np.testing.assert_allclose(P @ u - P @ kd + G.T @ lam, 0.0, atol=1e-9)
            assert np.max(np.abs(lam * (G @ u - b))) <= 1e-9
            fitted = kkt_residuals(P, -P @ kd, G, b, u)
            assert fitted.stationarity <= 1e-8 and fitted.complementarity <= 1e-8
        iterations.append(generated.tick.iterations)
        phi = phi + cfg.dt * u
    assert worst < 1e-9, worst
    assert generated.stats.qp_failures == daqp.stats.qp_failures == 0
    assert max(iterations) <= 16
