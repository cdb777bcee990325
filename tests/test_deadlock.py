"""Stall detection and the SE(2) waypoint paths that resolve CBF-QP deadlocks."""

import numpy as np

from safecoop.runtime import rod_path, simulate
from safecoop.runtime.deadlock import StallDetector


def test_detector_fires_on_a_stall_and_not_on_progress():
    dt, kd = 0.005, np.array([0.1, 0.0, 0.1, 0.0])
    stalled, moving = StallDetector(dt, 2.0, 0.2), StallDetector(dt, 2.0, 0.2)
    phi = np.zeros(4)
    fired_stalled = fired_moving = None
    for k in range(int(3.0 / dt)):
        if stalled.update(phi + 1e-4 * np.sin(k), kd) and fired_stalled is None:
            fired_stalled = k * dt
        if moving.update(phi + k * dt * kd, kd):
            fired_moving = k * dt
    assert fired_stalled is not None and 1.9 <= fired_stalled <= 2.3
    assert fired_moving is None


def test_paths_are_rigid_collision_free_and_end_at_the_goal(paper_scenarios):
    s = paper_scenarios["paper-4"]
    start = np.array([0.8, 0.2, 0.6, -0.78])  # a pose in front of the first obstacle pair
    start[2:] = start[:2] - np.array([np.cos(1.37), np.sin(1.37)])  # exact 1 m rod
    path = rod_path.plan(start, s.goals, s.obstacle_array(), s.rod_length, 0.12)
    assert path is not None
    np.testing.assert_allclose(path[0], start)
    np.testing.assert_allclose(path[-1], s.goals)
    lengths = np.linalg.norm(path[:, :2] - path[:, 2:], axis=1)
    np.testing.assert_allclose(lengths, s.rod_length, atol=1e-9)
    # densely interpolated between waypoints, every point along the rod is clear
    fine = np.concatenate([np.linspace(a, b, 10, endpoint=False) for a, b in zip(path[:-1], path[1:])])
    cx, cy, th = (np.array(v) for v in zip(*[rod_path.config_of(p) for p in fine]))
    assert rod_path.clearance(cx, cy, th, s.obstacle_array(), s.rod_length).min() > 0


def test_no_path_into_a_closed_ring():
    angles = np.arange(0, 2 * np.pi, 0.15)
    ring = np.column_stack([5 + 2 * np.cos(angles), 2 * np.sin(angles), np.full(angles.size, 0.3)])
    start = np.array([0.0, 0.5, 0.0, -0.5])
    goal = np.array([5.0, 0.5, 5.0, -0.5])  # inside the ring
    assert rod_path.plan(start, goal, ring, 1.0, 0.1) is None


def test_resolution_gets_the_pair_past_the_big_obstacle_sooner(paper_scenarios):
    s = paper_scenarios["paper-3"]
    plain = simulate.summary(simulate.run(s.with_planner(deadlock_resolution=False), 120.0))
    resolved = simulate.summary(simulate.run(s, 120.0))
    assert resolved["deadlocks_detected"] >= 1
    assert resolved["deadlocks_resolved"] == resolved["deadlocks_detected"]
    assert resolved["path_plans_failed"] == 0
    assert resolved["reached_goal"]
    assert resolved["time_to_goal_s"] < 0.5 * plain["time_to_goal_s"]


def test_a_background_search_finds_the_inline_path_without_stalling_the_tick(paper_scenarios):
    """Against real time the SE(2) search runs in a worker process (`plan_paths_in_background`):
    a pair held in front of paper-4's obstacles stalls, every planner tick stays short while
    the worker searches, and the path it then follows is the one the inline search finds."""
    import time

    from safecoop.runtime.planner import Planner

    s = paper_scenarios["paper-4"]
    phi = np.array([0.8, 0.2, 0.6, -0.78])  # in front of the first obstacle pair
    phi[2:] = phi[:2] - np.array([np.cos(1.37), np.sin(1.37)])  # exact 1 m rod
    expected = rod_path.plan(phi, s.goals, s.obstacle_array(), s.rod_length, s.planner.path_clearance)
    planner = Planner(s)
    planner.plan_paths_in_background()
    ticks, give_up = [], time.perf_counter() + 30.0
    try:
        while planner._path is None:  # held still: the stall detector fires after its window
            assert time.perf_counter() < give_up, planner.stats.events
            t0 = time.perf_counter()
            planner.step(phi)
            ticks.append(time.perf_counter() - t0)
            time.sleep(0.001)
    finally:
        planner.close()
    events = [what for _, what in planner.stats.events]
    assert events[0] == "stall: searching an SE(2) path in the background", events
    assert events[1].startswith(f"stall: following a {len(expected)}-waypoint SE(2) path"), events
    np.testing.assert_array_equal(planner._path.path, expected)
    assert max(ticks) < 0.02  # no tick held the 30–350 ms search
