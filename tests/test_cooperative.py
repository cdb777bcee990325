"""Both A1s on the rod in MuJoCo: estimators → planner → pair MPC → two WBCs, judged by truth."""

import numpy as np
import pytest

from safecoop.runtime import cooperative
from safecoop.runtime.loop import Push

import reference as ref


@pytest.fixture(scope="module")
def paper4(paper_scenarios):
    s = paper_scenarios["paper-4"]
    return s, cooperative.run(s, 55.0)


def test_the_controller_takes_the_pair_to_the_goal(paper_scenarios):
    """The stack itself, fed the simulator's state (debug mode): the goal by truth."""
    s = paper_scenarios["paper-4"]
    summary = cooperative.summary(cooperative.run(s, 45.0, estimator="truth"), s)
    assert summary["reached_goal"] and summary["goal_error_m"] <= 0.1, summary["goal_error_m"]
    assert not summary["fell"] and summary["clear_by_truth"]


def test_the_pair_walks_around_the_obstacles_to_the_goal_on_estimated_state(paper4):
    s, log = paper4
    summary = cooperative.summary(log, s)
    print({k: summary[k] for k in ("goal_error_m", "velocity_tracking_rms_m_per_s", "estimator_error",
                                   "rod_connect_error_max_m", "real_time_factor", "planner_relaxed_ticks")})
    assert summary["estimator"] == "kf" and summary["planner_feed"] == "measured"
    # judged by the truth: the true mounts arrive (the filter's drift is a few cm after a minute)
    assert summary["reached_goal"] and summary["goal_error_m"] <= 0.1, summary["goal_error_m"]
    assert not summary["fell"]
    assert summary["wbc_success_rate"] >= 0.999
    assert summary["mpc_failures"] == 0
    assert summary["torque_max_N_m"] <= 33.5 + 1e-9
    assert summary["qp_failures"] <= 0.01 * summary["planner_ticks"]
    # the controller's time is every tick's, not the 200 Hz log's (which lands on the MPC's ticks)
    assert len(log.control_us) == log.ticks and log.control_us.min() > 0
    assert summary["control_tick_us"]["median"] == pytest.approx(float(np.median(log.control_us)))
    assert summary["control_tick_us"]["median"] < np.median(log.arrays()["control_us"])


def test_the_real_robots_keep_clear_of_the_obstacles_and_hold_the_rod(paper4):
    s, log = paper4
    a = log.arrays()
    # obstacle CBFs recomputed independently from the simulator's true mounts
    phi = a["mounts"][:, :, :2].reshape(len(a["t"]), 4)
    h = ref.trajectory_obstacle_h(phi, s.obstacle_array(), log.eta)
    assert h.min() > 0.0, h.min()
    assert a["h_rod"].min() > 0.0  # the whole rod, not only the paper's points
    distance = np.linalg.norm(a["mounts"][:, 0] - a["mounts"][:, 1], axis=1)
    assert np.abs(distance - s.rod_length).max() < 5e-3  # the rod in MuJoCo is (nearly) rigid
    assert a["rod_error"].max() < 5e-3


def test_the_estimates_stay_near_the_truth(paper4):
    s, log = paper4
    e = cooperative.summary(log, s)["estimator_error"]
    assert max(e["velocity_rms_m_per_s"]) <= 0.05
    assert e["position_rms_m"][2] <= 0.01  # height
    assert e["mount_error_max_m"] <= 0.1


def test_a_push_toward_an_obstacle_is_survived_clear_by_truth(paper_scenarios):
    """Robot 1 pushed with 60 N for 1 s toward the obstacle at (1.5, −0.5) while the pair passes
    below it (the issue's criterion; 70 N makes the pair fall, see README): upright, and the
    true rod stays clear."""
    s = paper_scenarios["paper-4"]
    log = cooperative.run(s, 20.0, pushes=(Push(0, 17.0, 1.0, (0.0, 60.0, 0.0)),))
    summary = cooperative.summary(log, s)
    a = log.arrays()
    assert not summary["fell"] and summary["clear_by_truth"], summary
    before, during = np.searchsorted(a["t"], [16.0, 17.0]), np.searchsorted(a["t"], [17.0, 18.0])
    # the push really acted: robot 1's true mount was driven toward +y against the plan, by more
    # than 1 cm over the push beyond what the second before it shows
    drift = [(a["mount_velocity"][k0:k1, 0, 1] - a["u"][k0:k1, 1]).mean() for k0, k1 in (before, during)]
    assert drift[1] - drift[0] > 0.01, drift


@pytest.mark.parametrize("robots, duration", [(("go1", "go2"), 60.0), (("a1", "go2"), 15.0)],
                         ids=["go1-go2-to-the-goal", "a1-go2"])
def test_other_and_mixed_pairs_carry_the_rod_on_estimated_state(paper_scenarios, robots, duration):
    """Go1 + Go2 through paper-4 to its goal (60 s), and an A1 + a Go2 (13.7 and 16.1 kg) for
    15 s: each robot with its own SRB parameters and WBC, mounts at one height, judged by truth."""
    s = paper_scenarios["paper-4"]
    log = cooperative.run(s, duration, robots=robots)
    summary = cooperative.summary(log, s)
    print({k: summary[k] for k in ("robots", "goal_error_m", "truth_min_whole_rod_h_m", "mount_distance_m",
                                   "base_height_min_m")})
    assert summary["robots"] == list(robots) and not summary["fell"] and summary["clear_by_truth"]
    if duration >= 60:
        assert summary["reached_goal"] and summary["goal_error_m"] <= 0.1
    assert summary["wbc_success_rate"] >= 0.999 and summary["mpc_failures"] == 0
    lo, hi = summary["mount_distance_m"]
    assert 0.995 < lo and hi < 1.005  # the rod is held (and level: its mounts are 1 m apart in 3-D)
    mounts = log.arrays()["mounts"]
    assert abs(mounts[-1, 0, 2] - mounts[-1, 1, 2]) < 0.03
    assert mounts[-1, :, 0].mean() > 0.7  # on its way past the first obstacles
