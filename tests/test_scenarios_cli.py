"""Scenario files, bad-input errors, and the `safecoop` command line as a user runs it."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from safecoop.models import scenario as scenarios
from safecoop.models.errors import InputError

GOOD = """name = "t"
[rod]
length = 1.0
[[agents]]
start = [0.0, 0.0]
goal = [4.0, 0.5]
[[agents]]
start = [0.0, -1.0]
goal = [4.0, -0.5]
[[obstacles]]
center = [1.5, 0.7]
radius = 0.3
"""


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "safecoop.runtime.app.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=600)


def test_paper_scenarios_match_the_paper():
    s = scenarios.load("paper-4")
    assert s.starts.tolist() == [0.0, 0.0, 0.0, -1.0]
    assert s.goals.tolist() == [4.0, 0.5, 4.0, -0.5]
    assert [(o.center, o.radius) for o in s.obstacles] == [
        ((1.5, 0.7), 0.3), ((1.5, -0.5), 0.3), ((2.5, 0.1), 0.5), ((3.5, 1.3), 0.4)]
    assert len(scenarios.load("paper-2").obstacles) == 2 and len(scenarios.load("paper-3").obstacles) == 3
    cfg = s.planner
    assert (cfg.gain, cfg.weight, cfg.alpha_agent, cfg.alpha_co, cfg.epsilon, cfg.rate_hz) == \
        (0.1, 0.5, 0.1, 0.1, 5e-5, 200.0)
    assert s.with_planner(rod_rows="paper").planner.alpha_hc_value == 0.001


BAD = [
    ("unknown top-level key", "colour = 1\n" + GOOD, "colour", "unknown key"),
    ("unknown obstacle key", GOOD.replace("radius = 0.3", "radius = 0.3\nheight = 2"), "obstacles[0].height", "unknown key"),
    ("wrong type", GOOD.replace("length = 1.0", 'length = "long"'), "rod.length", "expected a finite number"),
    ("negative radius", GOOD.replace("radius = 0.3", "radius = -0.3"), "obstacles[0].radius", "must be > 0"),
    ("start inside obstacle", GOOD.replace("center = [1.5, 0.7]", "center = [0.1, 0.1]"), "obstacles[0]", "agent 1 at the start is inside"),
    ("goal inside obstacle", GOOD.replace("center = [1.5, 0.7]", "center = [4.0, 0.0]"), "obstacles[0]", "the rod at the goal is inside"),
    ("start vs rod length", GOOD.replace("start = [0.0, -1.0]", "start = [0.0, -1.2]"), "agents[*].start", "rod.length = 1.0"),
    ("one agent", GOOD.split("[[agents]]\nstart = [0.0, -1.0]")[0], "agents", "exactly two"),
    ("bad point", GOOD.replace("goal = [4.0, 0.5]", "goal = [4.0]"), "agents[0].goal", "expected [x, y]"),
    ("unknown planner key", GOOD + "[planner]\nalpha = 0.1\n", "planner.alpha", "unknown key"),
    ("bad rod rows", GOOD + '[planner]\nrod_rows = "exact"\n', "planner.rod_rows", "sampled-data, paper"),
    ("bad bool", GOOD + "[planner]\ndeadlock_resolution = 1\n", "planner.deadlock_resolution", "true or false"),
    ("infeasible sampled rows", GOOD + "[planner]\nalpha_hc = 1.0\n", "planner.alpha_hc", "alpha_hc ≥"),
    ("not toml", "name = \n", None, "not valid TOML"),
    ("zero friction", GOOD + "[ground]\nfriction = 0\n", "ground.friction", "in (0, 2]"),
    ("friction text", GOOD + '[ground]\nfriction = "rubber"\n', "ground.friction", "in (0, 2]"),
    ("friction too large", GOOD + "[ground]\nfriction = 1e9\n", "ground.friction", "in (0, 2]"),
    ("lowest friction above", GOOD + "[ground]\nfriction = 0.6\nfriction_min = 0.7\n", "ground.friction_min",
     "at most the friction the controllers assume (0.6)"),
    ("lowest friction zero", GOOD + "[ground]\nfriction_min = 0\n", "ground.friction_min", "in (0, 2]"),
    ("unknown ground key", GOOD + "[ground]\nmu = 0.5\n", "ground.mu", "unknown key"),
    ("ground not a table", "ground = 0.5\n" + GOOD, "ground", "must be a table"),
]


@pytest.mark.parametrize("label,text,field,message", BAD, ids=[b[0] for b in BAD])
def test_bad_scenarios_name_file_field_and_rule(tmp_path, label, text, field, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        scenarios.load(str(path))
    text = str(info.value)
    assert str(path) in text and message in text, text
    if field:
        assert info.value.field == field


def test_the_floors_friction_is_read_and_written_back(tmp_path):
    """[ground] friction: what the MPC and the whole-body QP assume (default 0.7); a scenario
    file written by to_toml reads back to the same."""
    assert scenarios.load("paper-4").ground_friction == 0.7
    path = tmp_path / "slippery.toml"
    path.write_text(GOOD + "[ground]\nfriction = 0.45\n")
    s = scenarios.load(str(path))
    assert s.ground_friction == 0.45
    path.write_text(scenarios.to_toml(s))
    assert scenarios.load(str(path)).ground_friction == 0.45 and s.ground_friction_min is None
    path.write_text(GOOD + "[ground]\nfriction = 0.7\nfriction_min = 0.5\n")  # the floor may be more slippery
    s = scenarios.load(str(path))
    assert (s.ground_friction, s.ground_friction_min) == (0.7, 0.5)
    path.write_text(scenarios.to_toml(s))
    assert scenarios.load(str(path)).ground_friction_min == 0.5


def test_an_output_directory_named_like_a_scenario_does_not_hide_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper-4").mkdir()  # e.g. `--out paper-4` of an earlier run
    assert scenarios.load("paper-4").name == "paper-4"


def test_cli_bad_input_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD.replace("radius = 0.3", "radius = -0.3"))
    for args in [("plan", bad, "--out", tmp_path / "o"), ("plan", tmp_path / "missing.toml", "--out", tmp_path / "o"),
                 ("plan", "no-such-scenario", "--out", tmp_path / "o")]:
        r = run_cli(*args)
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    r = run_cli("plan", "paper-2", "--out", tmp_path / "o", "--duration", "-1")
    assert r.returncode == 2 and "--duration must be > 0" in r.stderr


def test_cli_refuses_to_write_into_a_foreign_directory(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    r = run_cli("plan", "paper-2", "--out", tmp_path, "--duration", "1")
    assert r.returncode == 2 and "did not create" in r.stderr
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_cli_plan_writes_the_contract(tmp_path):
    out = tmp_path / "run"
    r = run_cli("plan", "paper-3", "--out", out, "--duration", "60", "--seed", "3")
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    for key in ["reached_goal", "goal_error_m", "min_agent_h", "min_coordination_h", "distance_min_m",
                "distance_max_m", "qp_failures", "deadlocks_resolved", "solve_time_us"]:
        assert key in summary, key
    assert set(summary["solve_time_us"]) >= {"median", "p99"}
    assert summary["rod_length_comparison"]["noise_db"] == -43.0
    with open(out / "trajectory.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["t", "x1", "y1", "x2", "y2"]
    assert len(rows) - 1 == summary["ticks"] == 60 * 200 + 1
    assert float(rows[2][0]) == pytest.approx(0.005)
    for png in ("trajectory.png", "rod_length.png"):
        assert (out / png).stat().st_size > 10_000
    # rerunning into its own output directory is fine
    assert run_cli("plan", "paper-3", "--out", out, "--duration", "1").returncode == 0


def test_cli_plan_with_the_mpc_writes_the_planners_trajectory_too(tmp_path):
    out = tmp_path / "run"
    r = run_cli("plan", "paper-2", "--layers", "planner,mpc", "--out", out, "--duration", "1")
    assert r.returncode == 0, r.stderr
    said = r.stdout.strip().splitlines()[-1].removeprefix(f"wrote {out}/").split(", ")
    assert "trajectory.csv" in said and all((out / name).exists() for name in said)
    with open(out / "trajectory.csv") as f:
        rows = list(csv.reader(f))
    with open(out / "mpc.csv") as f:
        mpc_t = [row["t"] for row in csv.DictReader(f)]
    assert rows[0] == ["t", "x1", "y1", "x2", "y2"]
    assert [row[0] for row in rows[1:]] == mpc_t  # one planner sample per MPC tick (200 Hz)
    start = [float(v) for v in rows[1][1:]]
    assert start == pytest.approx(list(scenarios.load("paper-2").starts), abs=0.01)
    assert float(rows[-1][1]) > start[0]  # the agents moved toward the goal


def test_cli_generate_check_passes_on_the_committed_tree():
    r = run_cli("generate", "--check")
    assert r.returncode == 0, r.stderr


def test_running_the_planner_never_imports_casadi_or_pinocchio():
    code = ("import sys; from safecoop.models import scenario; from safecoop.runtime import simulate;"
            "simulate.run(scenario.load('paper-2'), 1.0);"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('casadi', 'pinocchio')];"
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_runtime_sources_do_not_import_casadi_at_module_level():
    runtime = Path(__file__).resolve().parent.parent / "runtime"
    for path in runtime.rglob("*.py"):
        for line in path.read_text().splitlines():
            if line.startswith(("import ", "from ")):
                assert "casadi" not in line and "pinocchio" not in line and "codegen import" not in line \
                    or "codegen import build" in line, f"{path.name}: {line}"


def test_cli_plan_with_all_layers_is_one_mujoco_run_with_truth_logs(tmp_path):
    out = tmp_path / "pair"
    r = run_cli("plan", "paper-2", "--layers", "planner,mpc,wbc", "--duration", "1", "--push", "1,0.5,0.2,20,0",
                "--out", out)
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    m = summary["mujoco"]
    for key in ("reached_goal", "goal_error_m", "fell", "truth_min_agent_h_m", "truth_min_whole_rod_h_m",
                "estimator_error", "clear_by_truth"):
        assert key in m, key
    assert m["pushes"] == [{"agent": 1, "t_s": 0.5, "duration_s": 0.2, "force_N": [20.0, 0.0]}]
    with open(out / "mujoco.csv") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    assert header[:5] == ["t", "x1", "y1", "x2", "y2"]
    for col in ("est_x1", "base1_x", "est_base2_z", "v1_x", "est_v2_y", "u_x1", "mount_vy2", "h_agent1_obs1",
                "h_rod_obs2", "rod_residual", "contact1_FL", "planner_solved", "wbc2_solved"):
        assert col in header, col
    assert len(rows) - 1 == 200  # 1 s at 200 Hz
    assert not (out / "trajectory.csv").exists()  # no separate planner-only simulation
    for png in ("fig10_trajectories.png", "fig11_velocities.png", "fig12_cbf.png"):
        assert (out / png).stat().st_size > 10_000


def test_cli_robot_choices_are_checked(tmp_path):
    for args, message in [
        (("plan", "paper-2", "--robots", "a1", "--layers", "planner,mpc,wbc"), "--robots: 'a1' is not allowed: two of a1, go1, go2"),
        (("plan", "paper-2", "--robots", "a1,spot", "--layers", "planner,mpc,wbc"), "two of a1, go1, go2"),
        (("plan", "paper-2", "--robots", "a1,go2"), "--robots: needs the robots: use --layers planner,mpc,wbc"),
        (("generate", "--check", "--robot", "spot"), "--robot: 'spot' is not allowed: one of a1, go1, go2"),
    ]:
        r = run_cli(*args, "--out", tmp_path / "o") if args[0] == "plan" else run_cli(*args)
        assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_cli_plan_carries_the_rod_with_the_robots_named(tmp_path):
    r = run_cli("plan", "paper-2", "--layers", "planner,mpc,wbc", "--robots", "go1,a1", "--duration", "0.5",
                "--out", tmp_path / "p")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "p" / "summary.json").read_text())["mujoco"]["robots"] == ["go1", "a1"]
