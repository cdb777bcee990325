"""N agents on any rod graph (`models/formation.py`, `runtime/formation.py`): the file and its
errors, the rows composed rod by rod (against the pair planner), the inflation that keeps the
whole rod clear, and `safecoop plan chain-3|chain-4|triangle-3` judged from trajectory.csv and
the scenario file alone."""

import csv
import json
import subprocess
import sys
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from safecoop.models import formation as formations
from safecoop.models import scenario as scenarios
from safecoop.models.errors import InputError
from safecoop.runtime import formation, formation_planner
from safecoop.runtime.planner import Planner

CLI = [sys.executable, "-m", "safecoop.runtime.app.cli"]
SCENARIOS = Path(scenarios.SCENARIO_DIR)


def _chain3(**changes) -> str:
    text = (SCENARIOS / "chain-3.toml").read_text()
    for old, new in changes.items():
        assert old in text, old
        text = text.replace(old, new)
    return text


@pytest.mark.parametrize("old,new,where,message", [
    ("agents = [2, 3]", "agents = [2, 4]", "rods[1].agents", "two different agents of 1..3"),
    ("agents = [2, 3]", "agents = [2, 2]", "rods[1].agents", "two different agents"),
    ("agents = [2, 3]", "agents = [2, 1]", "rods[1].agents", "already share a rod"),
    ("agents = [2, 3]\nlength = 1.0", "agents = [2, 3]\nlength = 1.5", "rods[1]", "1.000000 m apart at the start"),
    ("start = [0.0, -2.0]", "start = [0.0, -2.5]", "rods[1]", "apart at the start"),
    ("center = [2, 0.7]  # [m]", "center = [0.0, -1.5]  # [m]", "obstacles[0]", "inside this obstacle"),
])
def test_bad_formations_are_one_line_errors_naming_the_field(old, new, where, message):
    with pytest.raises(InputError) as error:
        formations.parse(tomllib.loads(_chain3(**{old: new})), "chain.toml")
    text = str(error.value)
    assert text.startswith("chain.toml") and where in text and message in text and "\n" not in text, text


def test_an_agent_on_no_rod_is_refused():
    text = _chain3(**{"[[rods]]\nagents = [2, 3]\nlength = 1.0  # [m]\n": ""})
    with pytest.raises(InputError, match="agent 3 is on no rod"):
        formations.parse(tomllib.loads(text), "x")


def test_topologies_are_named():
    assert formations.load("chain-3").topology == "chain" and formations.load("chain-4").topology == "chain"
    assert formations.load("triangle-3").topology == "closed loops"
    pair = formations.load("paper-4")  # a pair scenario loads as one rod
    assert pair.n_agents == 2 and pair.rods == (formations.Rod((0, 1), 1.0),)


def test_the_inflated_points_keep_the_whole_rod_clear():
    """R = √(r² + (s/2)²): every segment of length s whose ends are ≥ R from q is ≥ r from q,
    and R is the least such radius (q on the bisector at √(R² − s²/4) = r)."""
    rng = np.random.default_rng(1)
    s, r = 0.2, 0.3
    R = formation_planner.inflated(np.array([[0.0, 0.0, r]]), 5 * s, 4)[0, 2]
    assert R == pytest.approx(np.hypot(r, s / 2))
    worst = np.inf
    for _ in range(20000):
        a = rng.uniform(-1, 1, 2)
        a *= max(1.0, R / np.linalg.norm(a)) * rng.uniform(1.0, 1.3)
        angle = rng.uniform(0, 2 * np.pi)
        b = a + s * np.array([np.cos(angle), np.sin(angle)])
        if np.linalg.norm(b) < R:
            continue
        t = np.clip(-a @ (b - a) / s**2, 0, 1)
        worst = min(worst, np.linalg.norm(a + t * (b - a)))
    assert worst >= r - 1e-12
    mid = np.array([np.sqrt(R**2 - s**2 / 4), 0.0])  # the tight case: the segment's middle touches
    assert np.linalg.norm(mid) == pytest.approx(r)


def test_one_rod_is_the_pair_planner_on_the_inflated_obstacles():
    """The composed QP of a two-agent formation is the pair planner's (rows, DAQP) when that
    planner is given the inflated obstacles, and the pair planner's own whole-rod guard (in its
    generated rows) is the same inflation: the same velocity at every φ of a run."""
    pair = scenarios.load("paper-3").with_planner(solver="daqp", deadlock_resolution=False)
    f = formations.of_pair(pair)
    planner = formation_planner.FormationPlanner(f)
    grown = formation_planner.inflated(pair.obstacle_array(), pair.rod_length, planner.library.eta)
    points_only = replace(pair.with_planner(guard_whole_rod=False),
                          obstacles=tuple(scenarios.Obstacle((x, y), r) for x, y, r in grown))
    reference, guarded = Planner(points_only, cull=False), Planner(pair, cull=False)
    run = formation.run(f, 20.0)
    for phi in run.phi[::50]:
        u = planner.step(phi)
        np.testing.assert_allclose(u, reference.step(phi), atol=1e-9)
        np.testing.assert_allclose(u, guarded.step(phi), atol=1e-9)


def test_rows_of_a_chain_sit_on_their_rods_and_an_agents_obstacle_rows_come_once():
    f = formations.load("chain-3")
    p = formation_planner.FormationPlanner(f)
    p.step(f.starts.ravel())
    per, n_obs = p.library.rows_per_obstacle, len(f.obstacles)
    rod_rows = p.rows[0].m - n_obs * per
    assert p.m == 2 * (n_obs * per + rod_rows) - n_obs  # agent 2's obstacle rows once
    first = p.G[:p.rows[0].m]
    second = p.G[p.rows[0].m:]
    assert not first[:, 4:].any() and not second[:, :2].any()  # rod 1 on u1, u2; rod 2 on u2, u3
    np.testing.assert_allclose(p.b, np.concatenate([p.rows[0].b, np.delete(p.rows[1].b, np.arange(0, n_obs * per, per))]))


def _segment_distance(q, a, b):
    d = b - a
    t = np.clip(np.einsum("ij,ij->i", q - a, d) / np.einsum("ij,ij->i", d, d), 0, 1)
    return np.linalg.norm(a + t[:, None] * d - q, axis=1)


@pytest.mark.parametrize("name", ["chain-3", "chain-4", "triangle-3"])
def test_plan_brings_every_formation_to_its_goals_safely(tmp_path, name):
    """The issue's check, from trajectory.csv and the scenario file only: goals reached, every rod
    in its band at every sample, every agent and the whole of every rod clear of every obstacle."""
    r = subprocess.run([*CLI, "plan", name, "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    spec = tomllib.loads((SCENARIOS / f"{name}.toml").read_text())
    with open(tmp_path / "trajectory.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    n = len(spec["agents"])
    assert rows[0] == ["t"] + [f"{c}{i + 1}" for i in range(n) for c in "xy"]
    xy = np.array(rows[1:], dtype=float)[:, 1:].reshape(-1, n, 2)
    goals = np.array([a["goal"] for a in spec["agents"]])
    assert np.linalg.norm(xy[-1] - goals, axis=1).max() <= 0.05
    eps = scenarios.PlannerConfig().epsilon
    for rod in spec["rods"]:
        i, j = (a - 1 for a in rod["agents"])
        d = np.linalg.norm(xy[:, i] - xy[:, j], axis=1)
        L = rod["length"]
        assert np.sqrt((1 - eps) * L**2) <= d.min() and d.max() <= np.sqrt((1 + eps) * L**2)
        for ob in spec["obstacles"]:
            q = np.array(ob["center"])
            assert _segment_distance(q, xy[:, i], xy[:, j]).min() > ob["radius"]
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["reached_goal"] and s["clear"] and s["rods_in_band"] and s["agents"] == n


@pytest.mark.parametrize("flags, message", [
    (("--layers", "planner,mpc"), "--layers: 'planner,mpc' is not allowed for chain-3: planner, or planner,mpc,wbc"),
    (("--layers", "planner,mpc,wbc", "--backend", "twin"), "--backend: is for the pair"),
    (("--push", "1,1,0.2,20,0"), "--push: needs robots: use --layers planner,mpc,wbc"),
    (("--layers", "planner,mpc,wbc", "--robots", "a1,a1"), "--robots: 'a1,a1' is not allowed: 3 of"),
])
def test_formation_runs_refuse_what_they_do_not_have_in_one_line(tmp_path, flags, message):
    r = subprocess.run([*CLI, "plan", "chain-3", *flags, "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2 and message in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "o").exists()


def test_three_a1s_on_a_closed_loop_walk_in_mujoco(tmp_path):
    """`plan triangle-3 --layers planner,mpc,wbc` for 2.5 s, judged from mujoco.csv (the true
    mounts) and the scenario file: every robot standing and on its way to its goal, every rod
    tied, every agent and rod clear of every obstacle, every QP solved."""
    out = tmp_path / "tri"
    r = subprocess.run([*CLI, "plan", "triangle-3", "--layers", "planner,mpc,wbc", "--duration", "2.5",
                        "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    spec = tomllib.loads((SCENARIOS / "triangle-3.toml").read_text())
    with open(out / "mujoco.csv") as fh:
        header = next(csv.reader(fh))
    assert header[:7] == ["t", "x1", "y1", "x2", "y2", "x3", "y3"]
    d = np.genfromtxt(out / "mujoco.csv", delimiter=",", names=True)
    xy = np.stack([np.column_stack([d[f"x{i}"], d[f"y{i}"]]) for i in (1, 2, 3)], axis=1)
    for i, agent in enumerate(spec["agents"]):
        start, goal = np.array(agent["start"]), np.array(agent["goal"])
        assert np.linalg.norm(xy[-1, i] - goal) < np.linalg.norm(start - goal) - 0.15  # walked ≥ 15 cm goalward
        assert d[f"base_z{i + 1}"].min() > 0.2  # standing (an A1 stands at 0.25–0.30 m)
    for rod in spec["rods"]:
        i, j = (a - 1 for a in rod["agents"])
        planar = np.linalg.norm(xy[:, i] - xy[:, j], axis=1)
        assert np.abs(planar - rod["length"]).max() < 0.01  # 3-D mounts: a rod apart to 1 cm in the plane
        for ob in spec["obstacles"]:
            assert _segment_distance(np.array(ob["center"]), xy[:, i], xy[:, j]).min() > ob["radius"]
    assert max(d[f"rod_residual{r}"].max() for r in (1, 2, 3)) < 1e-3
    assert d["mpc_ok"].all() and all(d[f"wbc{i}_solved"].all() for i in (1, 2, 3))
    s = json.loads((out / "summary.json").read_text())["mujoco"]
    assert not s["fell"] and s["clear_by_truth"] and s["mpc_failures"] == 0


def test_an_agent_on_rods_of_two_lengths_keeps_the_longer_rods_inflation():
    """Agent 2 between a 1 m and a 2 m rod: its own obstacle rows come from the 2 m rod, whose
    inflation R₂ > R₁ every segment from agent 2 needs; the 1 m rod's block leaves them out."""
    text = _chain3(**{"start = [0.0, -2.0]": "start = [0.0, -3.0]", "goal = [4.0, -1.5]": "goal = [4.0, -2.5]",
                      "agents = [2, 3]\nlength = 1.0": "agents = [2, 3]\nlength = 2.0"})
    f = formations.parse(tomllib.loads(text), "x")
    p = formation_planner.FormationPlanner(f)
    per, n_obs = p.library.rows_per_obstacle, len(f.obstacles)
    agent_rows = lambda end: set(range(end, n_obs * per, per))  # noqa: E731
    assert not agent_rows(1) & set(p._keep[0]) and agent_rows(0) <= set(p._keep[0])  # rod 1: agent 1's, not 2's
    assert agent_rows(0) <= set(p._keep[1]) and agent_rows(1) <= set(p._keep[1])  # rod 2: agents 2 and 3
    r1, r2 = (formation_planner.inflated(f.obstacle_array(), rod.length, p.library.eta)[:, 2] for rod in f.rods)
    assert (r2 > r1).all()
    run = formation.run(f, 60.0, planner=p)
    assert formation.summary(run)["min_whole_rod_h"] > 0


def test_a_stalled_formation_follows_a_rigid_path_out_and_without_resolution_stays_stalled():
    """chain-3 with paper-4's obstacles shifted 0.5 m down stalls in front of them; the stall
    detector's rigid path (`formation_path`) brings it to the goals, still CBF-filtered."""
    text = _chain3()
    for old, new in (("[2, 0.7]", "[1.5, 0.2]"), ("[2, -0.5]", "[1.5, -1.0]"), ("[3, 0.1]", "[2.5, -0.4]"),
                     ("[4, 1.3]", "[3.5, 0.8]")):
        assert f"center = {old}" in text, old
        text = text.replace(f"center = {old}", f"center = {new}")
    f = formations.parse(tomllib.loads(text), "shifted")
    resolved = formation.summary(formation.run(f, 120.0))
    stuck = formation.summary(formation.run(f.with_planner(deadlock_resolution=False), 120.0))
    assert not stuck["reached_goal"] and stuck["deadlocks_detected"] == 0
    assert resolved["reached_goal"] and resolved["deadlocks_resolved"] >= 1 and resolved["clear"]
    assert resolved["rods_in_band"]


def test_the_rigid_shape_is_fitted_and_rebuilt_exactly():
    from safecoop.runtime import formation_path

    f = formations.load("triangle-3")
    c, offsets = formation_path.shape_of(f.starts.ravel())
    for theta in (0.3, -2.0, 3.0):
        R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        assert formation_path.fitted_heading(offsets, offsets @ R.T) == pytest.approx(theta)
        rebuilt = formation_path.positions(np.array(1.0), np.array(-2.0), np.array(theta), offsets)
        np.testing.assert_allclose(rebuilt.reshape(-1, 2), np.array([1.0, -2.0]) + offsets @ R.T, atol=1e-15)
    path = formation_path.plan(f.starts.ravel(), f.goals.ravel(), f.rods, f.obstacle_array(), 0.12)
    far = np.array([[2.0 + d * np.cos(a), d * np.sin(a), 0.3] for a, d in zip(np.linspace(0, 6, 50), np.linspace(8, 40, 50))])
    crowded = np.vstack([f.obstacle_array(), far])  # far obstacles leave the search unchanged (`rod_path.search_region`)
    np.testing.assert_array_equal(formation_path.plan(f.starts.ravel(), f.goals.ravel(), f.rods, crowded, 0.12), path)
    np.testing.assert_array_equal(path[0], f.starts.ravel())
    np.testing.assert_array_equal(path[-1], f.goals.ravel())
    for rod in f.rods:  # every waypoint keeps every rod its length and clear of every obstacle
        pair = f.rod_pair(rod, path)
        np.testing.assert_allclose(np.linalg.norm(pair[:, :2] - pair[:, 2:], axis=1), rod.length, atol=1e-9)
        for qx, qy, r in f.obstacle_array():
            assert _segment_distance(np.array([qx, qy]), pair[:, :2], pair[:, 2:]).min() > r


def test_measured_positions_are_projected_onto_every_rod():
    """`project_on_rods`: the pair's projection for one rod; chains and a closed loop end on every
    rod's length to 1e-12 m, moved by about the measurement error, not more."""
    from safecoop.runtime.planner import project_on_rod

    rng = np.random.default_rng(4)
    pair = formations.load("paper-4")
    for _ in range(20):
        m = pair.starts.ravel() + rng.normal(0, 0.003, 4)
        np.testing.assert_allclose(formation_planner.project_on_rods(m, pair), project_on_rod(m[:2], m[2:], 1.0), atol=1e-9)
    for name in ("chain-3", "chain-4", "triangle-3"):
        f = formations.load(name)
        for _ in range(20):
            noise = rng.normal(0, 0.003, 2 * f.n_agents)
            x = formation_planner.project_on_rods(f.starts.ravel() + noise, f)
            for rod in f.rods:
                pair_xy = f.rod_pair(rod, x)
                assert abs(np.linalg.norm(pair_xy[:2] - pair_xy[2:]) - rod.length) <= 1e-12
            assert np.abs(x - f.starts.ravel() - noise).max() < 4 * np.abs(noise).max()
    with pytest.raises(ValueError, match="no rigid formation"):
        f = formations.load("triangle-3")
        formation_planner.project_on_rods(np.array([0.0, 0.0, 0.0, 0.0, 5.0, 5.0]), f)


def _rigid(points, angle, shift):
    c = points.mean(axis=0)
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return (points - c) @ R.T + c + shift


def test_the_leash_is_a_saturated_rigid_motion_of_the_measurement():
    """`LeashedReference.leash` on a triangle: a reference within δ of the measurement is kept;
    one beyond it comes back as the measured shape moved δ towards it and turned by δ/(2ρ)."""
    from safecoop.runtime.planner import LeashedReference

    measured = np.array([[0.0, 0.0], [0.0, -1.0], [-np.sqrt(3) / 2, -0.5]])
    rho = np.linalg.norm(measured - measured.mean(axis=0), axis=1).max()
    near = _rigid(measured, 0.02, np.array([0.03, -0.04]))
    leash = LeashedReference(near.ravel(), 0.1)
    np.testing.assert_allclose(leash.leash(measured.ravel()), near.ravel(), atol=1e-12)
    far = _rigid(measured, 0.6, np.array([1.0, 0.0]))
    got = LeashedReference(far.ravel(), 0.1).leash(measured.ravel()).reshape(3, 2)
    expected = _rigid(measured, 0.1 / (2 * rho), np.array([0.1, 0.0]))
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_the_leash_of_a_pair_is_the_rods_centre_and_heading_formula():
    """For two agents the rigid-motion leash is the pair's formula: centre within δ, heading
    within δ/L, ends at ±L/2 along it (L the measured, projected length)."""
    from safecoop.runtime.planner import LeashedReference, project_on_rod

    rng = np.random.default_rng(5)
    worst = 0.0
    for _ in range(500):
        measured = project_on_rod(rng.normal(size=3), rng.normal(size=3), 1.0)
        reference = measured + rng.normal(size=4) * rng.choice([0.01, 0.1, 1.0])
        got = LeashedReference(reference, 0.1).leash(measured)
        c_m, c_r = 0.5 * (measured[:2] + measured[2:]), 0.5 * (reference[:2] + reference[2:])
        th_m = np.arctan2(*(measured[2:] - measured[:2])[::-1])
        th_r = np.arctan2(*(reference[2:] - reference[:2])[::-1])
        d = c_r - c_m
        centre = c_m + d * min(1.0, 0.1 / np.linalg.norm(d))
        th = th_m + np.clip((th_r - th_m + np.pi) % (2 * np.pi) - np.pi, -0.1, 0.1)
        e = 0.5 * np.array([np.cos(th), np.sin(th)])
        worst = max(worst, np.abs(got - np.concatenate([centre - e, centre + e])).max())
    assert worst < 1e-12


def test_the_leash_refuses_a_measurement_it_cannot_turn():
    from safecoop.runtime.planner import LeashedReference

    leash = LeashedReference(np.array([0.0, 0.0, 1.0, 0.0]), 0.1)
    for bad in ([np.nan, 0.0, 1.0, 0.0], [np.inf, 0.0, 1.0, 0.0], [0.5, 0.5, 0.5, 0.5], [0.0, 0.0]):
        with pytest.raises(ValueError, match="not finite|coincide|coordinates"):
            leash.leash(np.array(bad))
    np.testing.assert_allclose(leash.phi, [0.0, 0.0, 1.0, 0.0])  # unchanged


def test_one_line_reports_say_when_there_is_nothing_to_hit():
    from safecoop.runtime import formation_mujoco

    s = {"scenario": "free", "agents": 3, "rods": [{}, {}], "reached_goal": True, "goal_error_m": 0.05, "fell": False,
         "clear_by_truth": True, "min_agent_h": None, "min_whole_rod_h": None, "mpc_failures": 0,
         "wbc_success_rate": 1.0, "real_time_factor": 0.6}
    assert "(no obstacles)" in formation_mujoco.one_line(s)
    assert formation.clearance_text({"min_agent_h": 0.12345, "min_whole_rod_h": 0.1}) == "min h agent/rod 0.1235/0.1000 m"
