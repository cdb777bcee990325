"""The MPC layer: QP structure and optimality, fallback, single-agent mode, and the closed loop
planner + MPC + nonlinear SRB plant on the paper's scenarios."""

import numpy as np
import pytest
import qpsolvers
import scipy.sparse as sp

from safecoop.runtime import layered
from safecoop.runtime.gait import FootPlan, Gait
from safecoop.runtime.mpc import SrbMpc
from safecoop.runtime.srb import SrbPlant, log_so3


def _standing_problem(mpc, plant, feet_plans, t, v_des, ref_positions):
    N, n = mpc.N, mpc.n
    horizon = [fp.horizon(t, mpc.dt, N, plant.p[i], plant.v[i], v_des, 0.0, plant.p[i] - ref_positions[i])
               for i, fp in enumerate(feet_plans)]
    x_des = np.zeros((N, 12 * n))
    for i in range(n):
        x_des[:, 12 * i:12 * i + 3] = ref_positions[i] + np.outer(mpc.dt * np.arange(1, N + 1), v_des)
        x_des[:, 12 * i + 3:12 * i + 6] = v_des
        x_des[:, 12 * i + 6:12 * i + 9] = log_so3(plant.R[i].T)
    return (plant.state(), plant.R_op(), np.hstack([h[0] for h in horizon]),
            np.hstack([h[1] for h in horizon]), x_des)


def _pair(srb, params):
    pos = np.array([[0.0, 0.0, 0.26], [0.0, -1.0, 0.26]])
    plant = SrbPlant(srb, params, pos, rod_length=1.0)
    feet = [FootPlan(Gait(), params.nominal_feet, pos[i]) for i in range(2)]
    return plant, feet, pos


def test_pair_qp_has_294_variables_and_a_fixed_pattern(srb, params):
    mpc = SrbMpc(srb, params, 2, solver="piqp")
    assert mpc.nz == 294
    plant, feet, pos = _pair(srb, params)
    indices, indptr = mpc._A.indices.copy(), mpc._A.indptr.copy()
    for tick in range(5):
        sol = mpc.solve(*_standing_problem(mpc, plant, feet, 0.04 * tick, np.array([0.1, 0, 0]), pos))
        assert sol.ok
        np.testing.assert_array_equal(mpc._A.indices, indices)
        np.testing.assert_array_equal(mpc._A.indptr, indptr)


def test_mpc_solution_is_the_qp_optimum(srb, params):
    """The same QP (P, c, A, b, G, bounds) solved by Clarabel via qpsolvers, independently."""
    mpc = SrbMpc(srb, params, 2, solver="piqp")
    plant, feet, pos = _pair(srb, params)
    plant.v[:] = [[0.1, 0.05, 0.0], [0.1, 0.05, 0.0]]
    sol = mpc.solve(*_standing_problem(mpc, plant, feet, 0.07, np.array([0.2, 0.0, 0.0]), pos))
    assert sol.ok
    P, c = mpc._P, mpc._c
    lb, ub = mpc._x_l.copy(), mpc._x_u.copy()
    ref = qpsolvers.solve_qp(sp.csc_matrix(P), c, mpc._G, mpc._h_u, mpc._A, mpc._b, lb, ub, solver="clarabel")
    assert ref is not None

    def objective(z):
        return 0.5 * z @ (P @ z) + c @ z

    assert objective(sol.z) <= objective(ref) + 1e-6 * max(1.0, abs(objective(ref)))
    forces = sol.z[:24]
    np.testing.assert_allclose(forces, ref[:24], atol=1e-2)  # [N]
    assert np.abs(mpc._A @ sol.z - mpc._b).max() <= 1e-6


def test_failed_solve_applies_the_previous_solution_shifted(srb, params):
    mpc = SrbMpc(srb, params, 2, solver="piqp")
    plant, feet, pos = _pair(srb, params)
    problem = _standing_problem(mpc, plant, feet, 0.0, np.zeros(3), pos)
    first = mpc.solve(*problem)
    assert first.ok
    mpc._solver.settings.max_iter = 1  # a real solver limit: PIQP stops unsolved
    second = mpc.solve(*problem)
    assert not second.ok and "MAX_ITER" in second.status and mpc.failures == 1
    expect = first.z[mpc._f(1):mpc._f(1) + 24] * np.repeat(problem[3][0], 3)
    np.testing.assert_allclose(second.f, expect)


@pytest.fixture(scope="module")
def recorded_pair_qps(paper_scenarios):
    """The MPC's inputs along 1.5 s of planner + MPC + SRB plant on paper-4 (300 ticks)."""
    recorded = []
    layered.run(paper_scenarios["paper-4"], duration=1.5, record=recorded)
    return recorded


def _full_qp_objective(mpc, z):
    return float(0.5 * z @ (mpc._P @ z) + mpc._c @ z)


def _clarabel(mpc):
    """The full QP's optimum by Clarabel at 1e-12. The Σ f_z rows are first left out: at 1e-12
    Clarabel's forces lie up to 2 mN off the optimum with them in while they are slack (the
    cost is nearly flat in the forces), and a relaxation's optimum that satisfies the rows left
    out is the full QP's optimum (convexity); only when it does not are they put back."""
    pyramids = slice(0, mpc._load_rows.start)
    for rows in (pyramids, slice(None)):
        z = qpsolvers.solve_qp(mpc._P, mpc._c, mpc._G[rows], mpc._h_u[rows], mpc._A, mpc._b, mpc._x_l,
                               mpc._x_u, solver="clarabel", tol_gap_abs=1e-12, tol_gap_rel=1e-12,
                               tol_feas=1e-12)
        assert z is not None
        if (mpc._G @ z - mpc._h_u).max() <= 1e-9:
            return z
    raise AssertionError("Clarabel's solution leaves the QP's rows")


def test_generated_tick_solves_the_full_qp_like_piqp(srb, params, recorded_pair_qps):
    """Along a recorded sequence (each instance warm, linearized at its own previous solution),
    the generated tick's z satisfies the full 294-variable QP's equalities, bounds and friction
    rows, its forces equal PIQP's, and its objective is no worse. Every third tick is solved once
    more by Clarabel at 1e-12: PIQP at its defaults lies up to 18 mN from that optimum (the
    generated tick ≈ 4e-5 N), so the tight comparison is with Clarabel."""
    gen, ref = SrbMpc(srb, params, 2), SrbMpc(srb, params, 2, solver="piqp")
    assert gen.solver == "generated"
    worst_force, worst_tight, active = 0.0, 0.0, 0
    for tick, inputs in enumerate(recorded_pair_qps):
        a, b = gen.solve(*inputs), ref.solve(*inputs)
        assert a.ok and b.ok, (a.status, b.status)
        # ref's matrices hold this tick's QP (same operating point: both took the same steps)
        assert np.abs(ref._A @ a.z - ref._b).max() <= 1e-6
        assert (ref._G @ a.z - ref._h_u).max() <= 1e-6
        assert (ref._x_l - a.z).max() <= 1e-9 and (a.z - ref._x_u).max() <= 1e-9
        assert _full_qp_objective(ref, a.z) <= _full_qp_objective(ref, b.z) + 1e-7 * (
            1.0 + abs(_full_qp_objective(ref, b.z)))
        worst_force = max(worst_force, np.abs(a.f - b.f).max())
        np.testing.assert_allclose(a.x_next, b.x_next, atol=1e-5)
        active = max(active, gen._tick.io.active)
        assert gen._tick.io.kkt_residual <= 1e-7
        if tick % 3 == 0:
            z = _clarabel(ref)
            worst_tight = max(worst_tight, np.abs(a.z[:len(a.f)] - z[:len(a.f)]).max())
    assert worst_force <= 0.05  # [N], the bound against the reference
    assert worst_tight <= 2e-4  # [N]
    assert active >= 1  # the active-set path was exercised, not only the unconstrained solve


@pytest.mark.parametrize("pushed", [False, True])
def test_generated_tick_with_friction_active_equals_clarabel(srb, params, pushed):
    """A low friction coefficient makes many pyramid rows active: the generated solution is the
    full QP's optimum found independently by Clarabel; `pushed`: with each agent's pyramid
    turned onto a known push (`set_friction_axes`, `set_known_forces`)."""
    mpc = SrbMpc(srb, params, 2, mu=0.05)
    ref = SrbMpc(srb, params, 2, mu=0.05, solver="piqp")
    plant, feet, pos = _pair(srb, params)
    plant.v[:] = [[0.3, -0.2, 0.0], [0.3, -0.2, 0.0]]
    problem = _standing_problem(mpc, plant, feet, 0.07, np.array([0.0, 0.3, 0.0]), pos)
    if pushed:  # after a first solve on the world's axes: PIQP is then updated, not set up
        ref.solve(*problem)
        ref._previous, ref._lam_op[:] = None, 0.0  # the generated tick's operating point (gravity forces)
        axes = np.array([[np.cos(0.6), np.sin(0.6)], [np.cos(-2.3), np.sin(-2.3)]])
        forces = np.array([[20.0 * np.cos(0.6), 20.0 * np.sin(0.6), 0.0], [-9.0, -10.0, 0.0]])
        for m in (mpc, ref):
            m.set_friction_axes(axes)
            m.set_known_forces(forces)
    sol = mpc.solve(*problem)
    assert sol.ok and mpc._tick.io.active >= 8, (sol.status, mpc._tick.io.active)
    b = ref.solve(*problem)  # fills its QP data at the same operating point (gravity forces)
    if pushed:  # both solutions keep each stance force in its agent's turned pyramid
        for z in (sol.z, b.z):
            f = z[:24].reshape(8, 3)
            for leg in np.flatnonzero(problem[3][0]):
                a = axes[leg // 4]
                along, across = f[leg, :2] @ a, f[leg, 1] * a[0] - f[leg, 0] * a[1]
                assert abs(along) + abs(across) <= 0.05 * f[leg, 2] + 1e-6
    z = _clarabel(ref)
    np.testing.assert_allclose(sol.z[:24], z[:24], atol=1e-3)
    assert _full_qp_objective(ref, sol.z) <= _full_qp_objective(ref, z) + 1e-6 * (
        1.0 + abs(_full_qp_objective(ref, z)))


@pytest.mark.parametrize("pressed, carried_max", [(0.0, 1.5), (-30.0, 1.5), (-60.0, 1.1)])
def test_generated_tick_with_the_load_bound_active_equals_clarabel(srb, params, pressed, carried_max):
    """A target 3 cm above the stance asks for more than 1.05 m g of normal force: the rows
    Σ f_z ≤ load_max · clip(m g − F̂_z, m g, carried_max · m g) of each agent bind, and the
    generated solution is Clarabel's optimum; `pressed`: agent 1's observer reads F̂_z [N] (a
    payload pressing down, set after a first solve, so that PIQP is updated, not set up; −60 N
    is beyond carried_max = 1.1, so its bound is capped), agent 2's +20 N (lifting: its bound
    stays 1.05 m g)."""
    mpc = SrbMpc(srb, params, 2, load_max=1.05, carried_max=carried_max)
    ref = SrbMpc(srb, params, 2, load_max=1.05, carried_max=carried_max, solver="piqp")
    plant, feet, pos = _pair(srb, params)
    problem = list(_standing_problem(mpc, plant, feet, 0.0, np.zeros(3), pos))
    problem[4] = problem[4].copy()
    problem[4][:, [2, 14]] += 0.03
    weight = params.mass * params.gravity
    bounds = 1.05 * np.array([min(weight - pressed, carried_max * weight), weight])
    if pressed:
        ref.solve(*problem)
        ref._previous, ref._lam_op[:] = None, 0.0  # the generated tick's operating point (gravity forces)
        for m in (mpc, ref):
            m.set_observed_vertical_forces(np.array([pressed, 20.0]))
    sol = mpc.solve(*problem)
    assert sol.ok, sol.status
    piqp = ref.solve(*problem)  # the reference at the same operating point (gravity forces)
    assert piqp.ok, piqp.status
    z = _clarabel(ref)
    for k in range(mpc.N):
        for i in range(2):  # both solvers keep the bound (PIQP's rows updated, not set up again)
            load = sol.z[mpc._f(k) + 12 * i + 2:mpc._f(k) + 12 * i + 12:3].sum()
            assert load <= bounds[i] + 1e-6
            assert piqp.z[mpc._f(k) + 12 * i + 2:mpc._f(k) + 12 * i + 12:3].sum() <= bounds[i] + 1e-3
    for i in range(2):  # binding at step 0, in both: PIQP saw the raised bound, not the set-up one
        assert np.isclose(sol.z[12 * i + 2:12 * i + 12:3].sum(), bounds[i], atol=1e-6)
        assert np.isclose(piqp.z[12 * i + 2:12 * i + 12:3].sum(), bounds[i], atol=1e-3)
    np.testing.assert_allclose(sol.z[:24], z[:24], atol=1e-3)


def test_generated_tick_failure_applies_the_previous_solution_shifted(srb, params):
    mpc = SrbMpc(srb, params, 2)
    plant, feet, pos = _pair(srb, params)
    problem = _standing_problem(mpc, plant, feet, 0.0, np.zeros(3), pos)
    first = mpc.solve(*problem)
    assert first.ok
    kept = first.z.copy()
    x0 = problem[0].copy()
    x0[3] = np.nan  # a non-finite state: the tick refuses it, nothing NaN comes out
    second = mpc.solve(x0, *problem[1:])
    assert second.status == "numerics" and mpc.failures == 1
    expect = kept[mpc._f(1):mpc._f(1) + 24] * np.repeat(problem[3][0], 3)
    np.testing.assert_allclose(second.f, expect)
    no_stance = (problem[0], problem[1], problem[2], np.zeros_like(problem[3]), problem[4])
    assert mpc.solve(*no_stance).status == "bad input"


def test_single_agent_generated_tick_equals_piqp(srb, params):
    pos = np.array([[0.0, 0.0, 0.26]])
    plant = SrbPlant(srb, params, pos)
    plant.v[0] = [0.2, 0.1, 0.0]
    feet = [FootPlan(Gait(), params.nominal_feet, pos[0])]
    gen, ref = SrbMpc(srb, params, 1), SrbMpc(srb, params, 1, solver="piqp")
    for tick in range(8):
        problem = _standing_problem(gen, plant, feet, 0.03 * tick, np.array([0.3, 0.0, 0.0]), pos)
        a, b = gen.solve(*problem), ref.solve(*problem)
        assert a.ok and b.ok
        assert np.abs(ref._A @ a.z - ref._b).max() <= 1e-6
        np.testing.assert_allclose(a.f, b.f, atol=1e-2)


def test_mpc_solver_name_is_checked(srb, params):
    with pytest.raises(ValueError, match="generated"):
        SrbMpc(srb, params, 2, solver="osqp")


@pytest.mark.parametrize("name", ["load_max", "carried_max"])
@pytest.mark.parametrize("value", [0.9, float("nan"), float("inf")])
def test_load_bound_below_the_weight_or_not_finite_is_refused(srb, params, name, value):
    with pytest.raises(ValueError, match=f"{name} must be a finite multiple of the weight ≥ 1"):
        SrbMpc(srb, params, 2, **{name: value})


def test_single_agent_mode_trots_in_place_and_walks(srb, params):
    for v_des in (np.zeros(3), np.array([0.3, 0.0, 0.0]), np.array([0.0, 0.2, 0.0])):
        pos = np.array([[0.0, 0.0, 0.26]])
        plant = SrbPlant(srb, params, pos)
        feet = [FootPlan(Gait(), params.nominal_feet, pos[0])]
        mpc = SrbMpc(srb, params, 1)
        assert mpc.nz == 6 * 24
        errors = []
        for tick in range(int(4.0 / mpc.dt)):
            t = tick * mpc.dt
            ref = pos + t * v_des
            sol = mpc.solve(*_standing_problem(mpc, plant, feet, t, v_des, ref))
            assert sol.ok
            for s in range(5):
                c = feet[0].update(t + 0.001 * s, plant.p[0], plant.v[0], v_des, 0.0, plant.p[0] - ref[0])
                plant.step(0.001, sol.f * np.repeat(c, 3), feet[0].positions.ravel(), c)
            errors.append(np.linalg.norm(plant.p[0] - (ref[0] + mpc.dt * v_des)))
        assert np.sqrt(np.mean(np.square(errors))) < 0.05, (v_des, np.sqrt(np.mean(np.square(errors))))
        assert np.linalg.norm(log_so3(plant.R[0])) < 0.05


@pytest.fixture(scope="module")
def closed_loop(paper_scenarios):
    return {name: layered.run(paper_scenarios[name], 50.0) for name in ("paper-2", "paper-3", "paper-4")}


@pytest.mark.parametrize("name", ["paper-2", "paper-3", "paper-4"])
def test_planner_mpc_srb_closed_loop(closed_loop, name):
    run = closed_loop[name]
    s = layered.summary(run)
    print(name, {k: s[k] for k in ("com_tracking_rms_m", "orientation_error_max_rad",
                                     "rod_length_error_max_m", "mpc_time_us")})
    assert s["reached_goal"], s["goal_error_m"]
    assert s["com_tracking_rms_m"] <= 0.05
    assert s["orientation_error_max_rad"] <= 0.05
    assert s["rod_length_error_max_m"] <= 0.01
    assert s["friction_cone_violation_max_N"] <= layered.FRICTION_TOLERANCE
    assert s["min_agent_h_actual"] >= 0 and s["min_coordination_h_actual"] >= 0
    assert s["mpc_failures"] == 0
    # forces really were applied by stance feet only, and the pair really walked
    assert np.all(run.f.reshape(len(run.t), 8, 3)[run.contact == 0] == 0)
    assert np.linalg.norm(run.com[-1, 0, :2] - run.com[0, 0, :2]) > 3.5


def _polled(worker, timeout=5.0):
    import time

    deadline = time.perf_counter() + timeout
    while time.perf_counter() < deadline:
        sol = worker.poll()
        if sol is not None:
            return sol
    raise AssertionError("the MPC worker gave nothing")


def test_async_mpc_gives_the_synchronous_solution_and_never_queues(srb, params):
    """`AsyncMpc` on a second MPC object: the same inputs give the same forces as the
    synchronous solve; a submit while it solves is skipped, not queued; a bad input comes back
    as a failed solution; an exception in the worker is raised in the caller's thread."""
    import threading

    from safecoop.runtime.async_mpc import AsyncMpc

    plant, feet, pos = _pair(srb, params)
    inputs = _standing_problem(SrbMpc(srb, params, 2), plant, feet, 0.0, np.array([0.2, 0.0, 0.0]), pos)
    reference = SrbMpc(srb, params, 2).solve(*inputs)
    worker = AsyncMpc(SrbMpc(srb, params, 2))
    gate, solve = threading.Event(), worker.mpc.solve
    worker.mpc.solve = lambda *a: (gate.wait(), solve(*a))[1]  # hold the worker mid-solve
    try:
        assert worker.submit(*inputs)
        assert not worker.submit(*inputs) and worker.skipped == 1 and worker.poll() is None
        gate.set()
        sol = _polled(worker)
        assert sol.ok and worker.poll() is None  # each solution is handed out once
        np.testing.assert_array_equal(sol.f, reference.f)
        assert worker.stats()["solved"] == 1 and worker.stats()["latency_ms"]["max"] > 0
        assert worker.submit(np.full(24, np.nan), *inputs[1:])
        assert not _polled(worker).ok
        worker.mpc.solve = lambda *a: (_ for _ in ()).throw(RuntimeError("boom"))
        assert worker.submit(*inputs)
        with pytest.raises(RuntimeError, match="boom"):
            _polled(worker)
    finally:
        worker.close()
    assert not worker._thread.is_alive()
