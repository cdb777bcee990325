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
    mpc = SrbMpc(srb, params, 2)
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
    mpc = SrbMpc(srb, params, 2)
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
    mpc = SrbMpc(srb, params, 2)
    plant, feet, pos = _pair(srb, params)
    problem = _standing_problem(mpc, plant, feet, 0.0, np.zeros(3), pos)
    first = mpc.solve(*problem)
    assert first.ok
    mpc._solver.settings.max_iter = 1  # a real solver limit: PIQP stops unsolved
    second = mpc.solve(*problem)
    assert not second.ok and "MAX_ITER" in second.status and mpc.failures == 1
    expect = first.z[mpc._f(1):mpc._f(1) + 24] * np.repeat(problem[3][0], 3)
    np.testing.assert_allclose(second.f, expect)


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
