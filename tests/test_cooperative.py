"""Both A1s on the rod in MuJoCo under all three layers: planner → pair MPC → two WBCs."""

import numpy as np
import pytest

from safecoop.runtime import cooperative

import reference as ref


@pytest.fixture(scope="module")
def paper4(paper_scenarios):
    s = paper_scenarios["paper-4"]
    return s, cooperative.run(s, 45.0)


def test_the_pair_walks_around_the_obstacles_to_the_goal(paper4):
    s, log = paper4
    summary = cooperative.summary(log, s)
    print({k: summary[k] for k in ("goal_error_m", "com_tracking_rms_m", "com_tracking_max_m",
                                   "rod_connect_error_max_m", "real_time_factor")})
    assert summary["reached_goal"] and summary["goal_error_m"] <= 0.1
    assert not summary["fell"]
    assert summary["com_tracking_rms_m"] <= 0.05
    assert summary["wbc_success_rate"] >= 0.999
    assert summary["mpc_failures"] == 0
    assert summary["torque_max_N_m"] <= 33.5 + 1e-9
    assert summary["deadlocks_resolved"] >= 1  # it went around, not through


def test_the_real_robots_keep_clear_of_the_obstacles_and_hold_the_rod(paper4):
    s, log = paper4
    a = log.arrays()
    # obstacle CBFs recomputed from the simulated mounts (agents and rod points)
    phi = a["mounts"][:, :, :2].reshape(len(a["t"]), 4)
    h = ref.trajectory_obstacle_h(phi, s.obstacle_array(), 4)
    assert h.min() > 0.0, h.min()
    distance = np.linalg.norm(a["mounts"][:, 0] - a["mounts"][:, 1], axis=1)
    assert np.abs(distance - s.rod_length).max() < 5e-3  # the rod in MuJoCo is (nearly) rigid
    assert a["rod_error"].max() < 5e-3
