"""The paper's three scenarios in closed loop (Sec. V-A), checked on the sampled trajectory.

Safety is re-computed from the trajectory with the reference formulas, not read from the
planner's own bookkeeping.
"""

import numpy as np
import pytest

from safecoop.runtime import simulate

import reference as ref

PAPER = ["paper-2", "paper-3", "paper-4"]


@pytest.fixture(scope="module")
def runs(paper_scenarios):
    out = {}
    for name in PAPER:
        s = paper_scenarios[name]
        out[name, "clean"] = simulate.run(s, 120.0)
        out[name, "noisy"] = simulate.run(s, 120.0, noise_db=-43.0, seed=7)
        out[name, "plain"] = simulate.run(s.with_planner(rod_rows="paper", deadlock_resolution=False), 120.0)
    return out


def _rod_length(run):
    return np.linalg.norm(run.phi[:, 0:2] - run.phi[:, 2:4], axis=1)


@pytest.mark.parametrize("name", PAPER)
def test_noise_free_run_is_safe_and_reaches_the_goal(runs, name):
    run = runs[name, "clean"]
    s = run.scenario
    assert run.t[-1] <= 120.0 + 1e-9
    final = run.phi[-1] - s.goals
    assert max(np.hypot(*final[:2]), np.hypot(*final[2:])) <= 0.05
    h = ref.trajectory_obstacle_h(run.phi, s.obstacle_array(), run.rows_per_obstacle - 2)
    assert h.min() >= 0.0, f"obstacle CBF violated: min h = {h.min():.3e} m"
    lo, hi = simulate.rod_safe_band(s)
    d = _rod_length(run)
    # the band in terms of h_hc ≥ 0 (exact), and in metres
    dd = d**2
    eps, psi = s.planner.epsilon, s.psi
    assert np.all(dd - (1 - eps) * psi >= -1e-12) and np.all((1 + eps) * psi - dd >= -1e-12)
    assert lo - 1e-12 <= d.min() and d.max() <= hi + 1e-12
    assert run.stats.qp_failures == 0


@pytest.mark.parametrize("name", PAPER)
def test_noisy_run_keeps_obstacles_within_a_millimetre(runs, name):
    run = runs[name, "noisy"]
    s = run.scenario
    h = ref.trajectory_obstacle_h(run.phi, s.obstacle_array(), run.rows_per_obstacle - 2)
    assert h.min() >= -1e-3
    d = _rod_length(run)
    lo, hi = simulate.rod_safe_band(s)
    print(f"{name} at -43 dB: rod length [{d.min():.6f}, {d.max():.6f}] m, paper band [{lo:.6f}, {hi:.6f}] m")
    # Not the paper's band (one step of -43 dB noise already moves the rod by ~5e-5 m), but far
    # tighter than the paper's rows manage without any noise drift correction:
    plain_drift = np.abs(_rod_length(runs[name, "plain"]) - s.rod_length).max()
    assert np.abs(d - s.rod_length).max() < plain_drift


@pytest.mark.parametrize("name", PAPER)
def test_paper_rows_leave_the_band_under_the_zero_order_hold(runs, name):
    """The known gap the sampled-data rows close: the paper's rows drift to ≈1.00045 m."""
    run = runs[name, "plain"]
    lo, hi = simulate.rod_safe_band(run.scenario)
    assert _rod_length(run).max() > hi + 1e-4


def test_summary_reports_what_the_trajectory_shows(runs):
    run = runs["paper-4", "clean"]
    summary = simulate.summary(run)
    h = ref.trajectory_obstacle_h(run.phi, run.scenario.obstacle_array(), run.rows_per_obstacle - 2)
    assert summary["min_agent_h"] == pytest.approx(h[:, :, :2].min(), abs=1e-12)
    assert summary["min_coordination_h"] == pytest.approx(h[:, :, 2:].min(), abs=1e-12)
    assert summary["distance_max_m"] == pytest.approx(_rod_length(run).max(), abs=1e-15)
    assert summary["reached_goal"] and summary["rod_in_safe_set"]
    assert summary["deadlocks_detected"] >= summary["deadlocks_resolved"]
