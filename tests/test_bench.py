"""`safecoop bench planner|mpc|wbc|loop --json`: one JSON shape, numbers that add up.

Each benchmark runs once (module fixture) at its smallest tick count through the command line
as a user runs it; the whole file takes ≈ 30 s on a loaded 2-core machine.
"""

import json
import math
import subprocess
import sys

import pytest

from safecoop.runtime.app import bench

RUNS = {  # the smallest allowed sizes
    "planner": ("--ticks", "2000"),
    "mpc": ("--ticks", "500"),
    "wbc": ("--ticks", "2000"),
    "loop": ("--duration", "1"),
}
TICKS = {"planner": 2000, "mpc": 500, "wbc": 2000, "loop": 1000}
UNITS = {"planner": "m/s", "mpc": "N", "wbc": "N·m", "loop": None}
# issue 8, "done when"
TARGETS = {
    "planner": {"median_us": 5.0, "ratio_median": 0.05, "far_obstacles_ratio": 2.0},
    "mpc": {"median_us": 100.0, "ratio_median": 0.15, "max_difference": 0.05},
    "wbc": {"median_us": 20.0, "ratio_median": 0.15, "max_difference": 1e-6},
    "loop": {"real_time_factor": 5.0},
}
SHARED = ["benchmark", "ours", "baseline", "ratio_median", "max_difference", "max_difference_unit",
          "target", "meets_target", "machine"]
TABLES = {"planner": bench.format_table, "mpc": bench.format_mpc_table,
          "wbc": bench.format_wbc_table, "loop": bench.format_loop_table}


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "safecoop.runtime.app.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def results():
    cache = {}

    def get(target):
        if target not in cache:
            r = run_cli("bench", target, "--json", *RUNS[target])
            assert r.returncode == 0, r.stderr
            cache[target] = json.loads(r.stdout)
        return cache[target]
    return get


def recomputed_meets(target, r):
    o = r["ours"]
    if target == "planner":
        return (o["median_us"] <= 5.0 and r["ratio_median"] <= 0.05
                and r["far_obstacles"]["ratio_to_scenario"] <= 2.0)
    if target == "mpc":
        return o["median_us"] <= 100.0 and r["ratio_median"] <= 0.15 and r["max_difference"] <= 0.05
    if target == "wbc":
        return o["median_us"] <= 20.0 and r["ratio_median"] <= 0.15 and r["max_difference"] <= 1e-6
    return o["real_time_factor"] >= 5.0


@pytest.mark.parametrize("target", list(RUNS))
def test_every_benchmark_has_the_shared_shape(results, target):
    r = results(target)
    assert all(key in r for key in SHARED), [key for key in SHARED if key not in r]
    assert r["ticks"] == TICKS[target]
    for path in ("ours", "baseline"):
        p = r[path]
        assert isinstance(p["name"], str) and p["name"], path
        assert all(math.isfinite(p[k]) for k in ("median_us", "p99_us", "mean_us")), p
        assert 0 < p["median_us"] <= p["p99_us"], p
    assert r["ratio_median"] == pytest.approx(r["ours"]["median_us"] / r["baseline"]["median_us"],
                                              rel=1e-9)
    assert r["max_difference_unit"] == UNITS[target]
    assert r["target"] == TARGETS[target]
    assert isinstance(r["meets_target"], bool)
    assert r["meets_target"] == recomputed_meets(target, r)
    assert r["machine"]


@pytest.mark.parametrize("target,bound", [("planner", 1e-3), ("mpc", 0.05), ("wbc", 1e-6)])
def test_the_two_paths_agree(results, target, bound):
    """max_difference is the largest |Δ| of the solutions over the ticks both paths solved:
    planner generated against PIQP ≈ 4e-5 m/s, MPC generated against PIQP ≈ 0.02 N (PIQP at its
    defaults; the generated tick is within 1 mN of Clarabel at 1e-12, tests/test_mpc.py), WBC
    generated against numpy + DAQP ≈ 2e-12 N·m today. The MPC's bound is its issue's, 0.05 N."""
    r = results(target)
    d = r["max_difference"]
    assert d is not None and math.isfinite(d) and 0 <= d <= bound, d
    assert all(isinstance(n, int) and n >= 0 for n in r["failures"].values()), r["failures"]
    assert r["failures"]["ours"] < TICKS[target] and r["failures"]["baseline"] < TICKS[target]


def test_planner_reports_its_reference_path_and_far_obstacles(results):
    """The generated tick against the DAQP path it replaced (same rows: the same velocities),
    and culled against every row with 300 far obstacles (the same velocities)."""
    r = results("planner")
    ref, far = r["reference_path"], r["far_obstacles"]
    assert 0 < ref["median_us"] <= ref["p99_us"] and ref["max_difference"] < 1e-9 and ref["failures"] == 0
    assert far["obstacles"] == r["obstacles"] + 300
    assert far["ratio_to_scenario"] == pytest.approx(far["culled_us"]["median_us"] / far["scenario_us"]["median_us"])
    assert far["culled_vs_every_row_max_difference"] < 1e-9 and far["qp_failures"] == 0
    assert far["every_row_us"]["median_us"] > far["culled_us"]["median_us"]


def test_mpc_keeps_the_other_solvers(results):
    r = results("mpc")
    osqp = r["other_solvers"]["osqp_qpsolvers"]
    assert 0 < osqp["median_us"] <= osqp["p99_us"]
    assert r["force_difference_N"]["baseline"]["max"] == pytest.approx(r["max_difference"])
    assert r["variables"] == 294 and str(r["variables"]) in r["benchmark"]
    assert r["condensed_variables"] == 72  # a trot: two stance feet per robot, six steps
    assert 0 <= r["active_rows"]["median"] <= r["active_rows"]["max"]


def test_wbc_keeps_the_dynamics_timings(results):
    r = results("wbc")
    for key in ("dynamics_generated", "dynamics_casadi_function", "dynamics_pinocchio_python"):
        assert 0 < r[key]["median_us"] <= r[key]["p99_us"], key
    assert r["dynamics_speedup_vs_casadi"] == pytest.approx(
        r["dynamics_casadi_function"]["median_us"] / r["dynamics_generated"]["median_us"])
    assert r["loop_real_time_factor"] > 0


def test_loop_reports_both_real_time_factors(results):
    r = results("loop")
    ours, physics = r["ours"], r["baseline"]
    assert physics["name"] == "mj_step only"
    assert ours["real_time_factor"] > 0 and physics["real_time_factor"] > 0
    assert physics["real_time_factor"] > ours["real_time_factor"]
    assert ours["median_us"] > physics["median_us"]
    # every tick timed: the controller is part of each tick, and the ticks add up to the wall
    # time the real-time factor comes from
    assert r["per_tick_timing"] == "every tick"
    assert 0 < ours["control_median_us"] <= ours["median_us"]
    assert ours["control_p99_us"] <= ours["p99_us"]
    tick_s = r["dt_s"]
    for p in (ours, physics):
        assert p["real_time_factor"] == pytest.approx(tick_s / (p["mean_us"] * 1e-6), rel=0.1), p
    assert r["duration_s"] == 1.0 and r["ticks"] * r["dt_s"] == pytest.approx(1.0)
    assert not r["fell"]


@pytest.mark.parametrize("target", list(RUNS))
def test_tables_read_the_shared_shape(results, target):
    r = results(target)
    text = TABLES[target](r)
    digits = ".1f" if target in ("planner", "wbc") else ".0f"
    for path in ("ours", "baseline"):
        assert f"{r[path]['median_us']:{digits}}" in text, (path, text)
    assert ("→ met" if r["meets_target"] else "→ NOT met") in text


@pytest.mark.parametrize("args,message", [
    (("loop", "--duration", "0.1"), "--duration: 0.1 is not allowed"),
    (("loop", "--duration", "601"), "--duration: 601 is not allowed"),
    (("loop", "--duration", "nan"), "--duration: nan is not allowed"),
    (("loop", "--duration", "-2"), "--duration: -2 is not allowed"),
    (("loop", "--ticks", "3000"), "--ticks: is not used by bench loop"),
    (("planner", "--duration", "5"), "--duration: is only for bench loop"),
    (("mpc", "--ticks", "10"), "--ticks: 10 is not allowed"),
])
def test_bad_bench_input_is_one_line_exit_2(args, message):
    r = run_cli("bench", *args)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert message in lines[0], lines[0]
    assert r.stdout == ""
