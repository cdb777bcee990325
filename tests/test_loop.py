"""The one loop: rates owned in one place and honoured, pushes, the planner's relaxation."""

import subprocess
import sys

import numpy as np
import pytest

from safecoop.models import scenario as scenarios
from safecoop.models.errors import InputError
from safecoop.runtime import clearance, layered, loop, simulate
from safecoop.runtime.planner import Planner, project_on_rod

import reference as ref


def test_rates_must_divide_the_base_rate(paper_scenarios):
    s = paper_scenarios["paper-2"].with_planner(rate_hz=300.0)
    with pytest.raises(InputError, match=r"planner.rate_hz.*300 Hz is not allowed.*1000 Hz"):
        loop.Rates.for_scenario(s)
    rates = loop.Rates.for_scenario(paper_scenarios["paper-2"].with_planner(rate_hz=100.0))
    assert (rates.every("planner"), rates.every("mpc"), rates.every("record")) == (10, 5, 5)


def test_a_planner_rate_of_100_hz_is_honoured_by_the_srb_pair_loop(paper_scenarios):
    s = paper_scenarios["paper-2"].with_planner(rate_hz=100.0)
    run = layered.run(s, duration=2.0)
    assert run.planner_stats.ticks == 2.0 * 100 + 1  # one planner tick per 10 ms, not per 5 ms
    # the planner's φ is held for 10 ms: the logged φ (200 Hz) changes every second sample only
    changed = np.any(np.diff(run.planned, axis=0) != 0, axis=1)
    assert not np.any(changed[0::2]) and np.mean(changed[1::2]) > 0.9


def test_a_planner_rate_of_100_hz_is_honoured_by_the_planar_loop(paper_scenarios):
    s = paper_scenarios["paper-2"].with_planner(rate_hz=100.0)
    run = simulate.run(s, 3.0)
    assert np.diff(run.t)[0] == pytest.approx(0.01)
    np.testing.assert_allclose(np.diff(run.phi, axis=0), 0.01 * run.u[:-1], atol=1e-15)


def test_clearances_use_the_generated_eta(paper_scenarios, library):
    """The summaries check the rod points the library has (η), not a default."""
    s = paper_scenarios["paper-4"]
    run = layered.run(s, duration=1.0)
    summary = layered.summary(run)
    phi = run.mounts[:, :, :2].reshape(len(run.t), 4)
    h = ref.trajectory_obstacle_h(phi, s.obstacle_array(), library.eta)
    assert summary["min_coordination_h_actual"] == pytest.approx(h[:, :, 2:].min(), abs=1e-12)
    for eta in (2, 6):  # the clearance module follows any η (summaries with η = 2: test_codegen)
        h = ref.trajectory_obstacle_h(phi, s.obstacle_array(), eta)
        np.testing.assert_allclose(clearance.paper_points_h(phi, s.obstacle_array(), eta), h, atol=1e-12)


def test_whole_rod_clearance_is_the_distance_to_the_segment():
    phi = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    obstacles = np.array([[0.5, 0.3, 0.1], [2.0, 0.0, 0.5], [-0.3, 0.4, 0.2]])
    h = clearance.whole_rod_h(phi[:1], obstacles)[0]
    np.testing.assert_allclose(h, [0.2, 0.5, 0.3], atol=1e-12)


def test_projection_keeps_centre_and_heading_and_restores_the_length():
    rng = np.random.default_rng(3)
    for _ in range(20):
        c, theta = rng.normal(size=2), rng.uniform(-np.pi, np.pi)
        e = np.array([np.cos(theta), np.sin(theta)])
        m1, m2 = c - 0.5 * 1.004 * e, c + 0.5 * 1.004 * e  # a 4 mm length error
        phi = project_on_rod(m1, m2, 1.0)
        assert np.linalg.norm(phi[2:] - phi[:2]) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(0.5 * (phi[:2] + phi[2:]), c, atol=1e-12)
        np.testing.assert_allclose((phi[2:] - phi[:2]), e, atol=1e-12)


def test_push_parsing_errors_are_one_line_exit_2(tmp_path):
    for text, expect in (("3,1,1,10,0", "AGENT 3"), ("1,1,10", "AGENT,T,DURATION,FX,FY"),
                         ("1,x,1,10,0", "numbers"), ("1,1,-1,10,0", "DURATION > 0")):
        r = subprocess.run([sys.executable, "-m", "safecoop.runtime.app.cli", "plan", "paper-2", "--layers",
                            "planner,mpc,wbc", "--push", text, "--out", str(tmp_path / "o")],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and expect in r.stderr and "Traceback" not in r.stderr, r.stderr
    p = loop.Push.parse("2,22,1,0,-60", 2)
    assert (p.robot, p.start, p.duration, p.force) == (1, 22.0, 1.0, (0.0, -60.0, 0.0))


def test_a_failing_qp_is_answered_by_the_minimum_violation_relaxation():
    """The stuck field's φ where PIQP stopped at its iteration limit (the rod rows' 5 µm slab):
    the relaxation moves, within a violation that is reported, instead of freezing."""
    s = scenarios.load("stuck-field").with_planner(solver="piqp", deadlock_resolution=False)
    planner = Planner(s)
    phi = np.array([2.27716741, 0.20377149, 1.71526361, -0.62340095])
    planner.solver._solver.settings.max_iter = 1  # a real solver failure, forced at this φ
    u = planner.step(phi)
    assert planner.stats.qp_failures == 1 and planner.stats.relaxed == 1
    assert np.linalg.norm(u) > 1e-3
    G, b = planner.rows.G, planner.rows.b
    assert (G @ u - b).max() <= planner.stats.max_violation + 1e-7
    # the QP was feasible (u = 0 satisfies it): the least-violation stage finds (almost) none
    assert planner.stats.max_violation < 1e-6 and (G @ np.zeros(4) - b).max() <= 0


def test_the_stuck_field_reaches_its_goal_with_the_planner_alone():
    s = scenarios.load("stuck-field")
    run = simulate.run(s, 70.0)
    summary = simulate.summary(run)
    assert summary["reached_goal"] and summary["rod_in_safe_set"]
    assert summary["qp_failures"] <= 0.01 * summary["ticks"]
    assert summary["min_agent_h"] > 0 and summary["min_coordination_h"] > 0


def test_a_planner_rate_of_100_hz_is_honoured_by_the_mujoco_pair(paper_scenarios):
    from safecoop.runtime import cooperative

    s = paper_scenarios["paper-2"].with_planner(rate_hz=100.0)
    log = cooperative.run(s, 0.5, estimator="truth")
    assert log.planner_stats.ticks == 50  # every 10 ms of the 1 kHz loop, not every 5 ms
    assert len(log.arrays()["t"]) == 100  # the log stays at 200 Hz
