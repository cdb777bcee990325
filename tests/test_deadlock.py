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
    """None; beside a far obstacle too, which the search leaves out, its lattice the ring's own
    (`rod_path` docstring: the goal is enclosed inside it, so no larger lattice reaches it)."""
    angles = np.arange(0, 2 * np.pi, 0.15)
    ring = np.column_stack([5 + 2 * np.cos(angles), 2 * np.sin(angles), np.full(angles.size, 0.3)])
    start = np.array([0.0, 0.5, 0.0, -0.5])
    goal = np.array([5.0, 0.5, 5.0, -0.5])  # inside the ring
    assert rod_path.plan(start, goal, ring, 1.0, 0.1) is None
    points = np.vstack([start.reshape(2, 2), goal.reshape(2, 2)])
    lo, hi, near = rod_path.search_region(points, np.vstack([ring, [[5.0, 14.0, 0.3]]]), 0.5, 0.1)
    np.testing.assert_array_equal(near, ring)
    np.testing.assert_array_equal((lo, hi), rod_path.box(points, ring))


def _far_field(n: int, seed: int = 1) -> np.ndarray:
    """n obstacles of radius 0.3 m, 8–40 m from (2, 0)."""
    rng = np.random.default_rng(seed)
    angle, distance = rng.uniform(0, 2 * np.pi, n), rng.uniform(8.0, 40.0, n)
    return np.column_stack([2 + distance * np.cos(angle), distance * np.sin(angle), np.full(n, 0.3)])


def test_the_search_spans_the_obstacles_near_the_pair_and_finds_the_same_path(paper_scenarios):
    """paper-4 with 300 more obstacles 8–40 m away: the region keeps paper-4's four, and the
    path is bit for bit paper-4's own (before, the lattice spanned all of them: an 80 m box
    whose search did not end in 10 minutes)."""
    s = paper_scenarios["paper-4"]
    phi = np.array([0.8, 0.2, 0.6, -0.78])
    phi[2:] = phi[:2] - np.array([np.cos(1.37), np.sin(1.37)])
    crowded = np.vstack([s.obstacle_array(), _far_field(300)])
    points = np.vstack([phi.reshape(2, 2), s.goals.reshape(2, 2)])
    lo, hi, near = rod_path.search_region(points, crowded, 0.5 * s.rod_length, s.planner.path_clearance)
    np.testing.assert_array_equal(near, s.obstacle_array())
    np.testing.assert_array_equal((lo, hi), rod_path.box(points, s.obstacle_array()))
    alone = rod_path.plan(phi, s.goals, s.obstacle_array(), s.rod_length, s.planner.path_clearance)
    np.testing.assert_array_equal(rod_path.plan(phi, s.goals, crowded, s.rod_length, s.planner.path_clearance),
                                  alone)


def test_an_obstacle_near_the_region_comes_in_and_brings_its_neighbours():
    """A chain of obstacles 0.5 m apart leading away from the pair is kept whole: each one comes
    within reach + clearance of the box the previous ones widened; one beyond the chain's end
    by more than that stays out."""
    chain = np.array([[3.0 + 0.5 * k, 0.0, 0.2] for k in range(12)] + [[3.0 + 0.5 * 11 + 4.0, 0.0, 0.2]])
    points = np.array([[0.0, 0.5], [0.0, -0.5], [1.0, 0.5], [1.0, -0.5]])
    lo, hi, near = rod_path.search_region(points, chain, 0.5, 0.12)
    np.testing.assert_array_equal(near, chain[:12])
    assert hi[0] == chain[11, 0] + rod_path.MARGIN + 0.2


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
