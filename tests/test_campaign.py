"""Campaigns (`models/campaign.py`, `runtime/app/campaign.py`): the spec and its one-line errors,
the random fields, the exact interval, and `safecoop campaign` end to end on Dask: rows, resume,
a reproducible failure, an existing scheduler."""

import csv
import os
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binomtest

from safecoop.models import campaign as campaigns
from safecoop.models import scenario as scenarios
from safecoop.models.errors import InputError
from safecoop.runtime.app import campaign

CLI = [sys.executable, "-m", "safecoop.runtime.app.cli"]
SPEC = """
[campaign]
runs = 4
seed = 3
layers = "planner"
duration = 60.0
compare = ["safecoop", "paper-plain"]
[field]
base = "paper-4"
obstacles = [4, 7]
radius = [0.2, 0.45]
region = [[1.2, 3.8], [-1.4, 0.9]]
clearance = 0.3
"""


def _spec(text: str = SPEC, path=None):
    return campaigns.parse(__import__("tomllib").loads(text), str(path) if path else "<memory>")


@pytest.mark.parametrize("old,new,where,message", [
    ("runs = 4", "runs = 0", "campaign.runs", "an integer ≥ 1"),
    ('layers = "planner"', 'layers = "wbc"', "campaign.layers", "one of planner, planner,mpc, planner,mpc,wbc"),
    ('compare = ["safecoop", "paper-plain"]', 'compare = ["safecoop", "safecoop"]', "campaign.compare", "distinct"),
    ("obstacles = [4, 7]", "obstacles = [7, 4]", "field.obstacles", "low ≤ high"),
    ("radius = [0.2, 0.45]", "radius = [0.0, 0.45]", "field.radius", "> 0"),
    ('base = "paper-4"', 'base = "nowhere"', "field.base", "no such scenario file"),
    ("clearance = 0.3", "clearance = -1", "field.clearance", "≥ 0"),
    ("clearance = 0.3", "clearance = 0.3\nextra = 1", "field.extra", "unknown key"),
    ("[field]", '[disturbance]\npushes = [0, 2]\n[field]', "disturbance.pushes", "planner,mpc,wbc"),
    ("clearance = 0.3", "clearance = 0.3\nground_friction = 0.5", "field.ground_friction", "layers planner,mpc"),
    ("clearance = 0.3", "clearance = 0.3\nground_friction_min = 0.5", "field.ground_friction_min",
     "filters of a pair assume (layers planner,mpc,wbc"),
])
def test_bad_specs_are_one_line_errors_naming_the_field(old, new, where, message):
    assert old in SPEC
    with pytest.raises(InputError) as error:
        _spec(SPEC.replace(old, new))
    text = str(error.value)
    assert where in text and message in text and "\n" not in text, text


def test_each_run_draws_its_own_field_the_same_every_time_and_clear_of_starts_and_goals():
    spec = _spec(SPEC.replace("runs = 4", "runs = 50"))
    fields = [campaigns.draw(spec, i) for i in range(50)]
    assert campaigns.draw(spec, 7).obstacles == fields[7].obstacles  # reproducible
    assert len({f.obstacles for f in fields}) == 50  # each run its own
    counts = [len(f.obstacles) for f in fields]
    assert min(counts) >= 4 and max(counts) <= 7 and len(set(counts)) == 4  # the whole range is used
    for f in fields:
        for ob in f.obstacles:
            assert 0.2 <= ob.radius <= 0.45 and 1.2 <= ob.center[0] <= 3.8 and -1.4 <= ob.center[1] <= 0.9
            for phi in (f.starts, f.goals):
                gamma = np.linspace(0, 1, 201)[:, None]
                rod = gamma * phi[0:2] + (1 - gamma) * phi[2:4]
                assert np.linalg.norm(rod - ob.center, axis=1).min() >= ob.radius + 0.3 - 1e-6
    seeds = [spec.run_seed(i) for i in range(50)]
    assert seeds == [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(3).spawn(50)]


def test_an_impossible_field_is_a_clear_error():
    spec = _spec(SPEC.replace("clearance = 0.3", "clearance = 5.0"))
    with pytest.raises(InputError, match="found no place 5.0 m clear"):
        campaigns.draw(spec, 0)


def test_a_drawn_field_survives_its_toml():
    spec = _spec()
    s = campaigns.draw(spec, 2)
    path = __import__("pathlib").Path(os.environ.get("TMPDIR", "/tmp")) / f"safecoop-field-{os.getpid()}.toml"
    path.write_text(scenarios.to_toml(s))
    try:
        back = scenarios.load(str(path))
    finally:
        path.unlink()
    assert back.obstacles == s.obstacles and back.planner == s.planner
    assert back.ground_friction == s.ground_friction
    np.testing.assert_array_equal(back.starts, s.starts)


@pytest.mark.parametrize("value, message", [("0.0", "in (0, 2]"), ("3.0", "in (0, 2]"), ('"dry"', "in (0, 2]")])
def test_the_floors_friction_of_a_campaign(value, message):
    """[field] ground_friction replaces the base's [ground] friction in every drawn field (and
    so in the rows' keys); out of (0, 2] it is a one-line error."""
    spec = _spec(RANDOMIZED.replace("clearance = 0.3", "clearance = 0.3\nground_friction = 0.5"))
    assert spec.base.ground_friction == 0.5 and campaigns.draw(spec, 3).ground_friction == 0.5
    assert spec.as_dict() != _spec(RANDOMIZED).as_dict()
    with pytest.raises(InputError, match=r"field\.ground_friction.*" + message.replace("(", r"\(").replace(")", r"\)")):
        _spec(RANDOMIZED.replace("clearance = 0.3", f"clearance = 0.3\nground_friction = {value}"))


def test_the_floors_lowest_friction_of_a_campaign():
    """[field] ground_friction_min reaches every drawn field (and the rows' keys); above the
    friction the controllers assume it is a one-line error."""
    field = "clearance = 0.3\nground_friction = 0.7\nground_friction_min = 0.5"
    spec = _spec(RANDOMIZED.replace("clearance = 0.3", field))
    assert campaigns.draw(spec, 3).ground_friction_min == 0.5
    assert spec.as_dict() != _spec(RANDOMIZED.replace("clearance = 0.3", "clearance = 0.3\nground_friction = 0.7")).as_dict()
    with pytest.raises(InputError, match=r"field\.ground_friction_min.*at most the friction the controllers assume \(0\.7\)"):
        _spec(RANDOMIZED.replace("clearance = 0.3", field.replace("min = 0.5", "min = 0.8")))
    with pytest.raises(InputError, match=r"field\.ground_friction_min.*layers planner,mpc,wbc"):
        _spec(RANDOMIZED.replace("clearance = 0.3", field).replace('layers = "planner,mpc,wbc"', 'layers = "planner,mpc"'))


def test_a_campaign_cannot_lower_the_friction_below_its_bases_lowest(tmp_path):
    base = tmp_path / "base.toml"
    base.write_text(scenarios.to_toml(replace(scenarios.load("paper-4"), ground_friction_min=0.5)))
    spec = RANDOMIZED.replace('base = "paper-4"', f'base = "{base}"')
    assert _spec(spec).base.ground_friction_min == 0.5
    with pytest.raises(InputError, match=r"field\.ground_friction: 0\.4 is not allowed: below the base scenario's "
                                         r"lowest friction \(0\.5\)"):
        _spec(spec.replace("clearance = 0.3", "clearance = 0.3\nground_friction = 0.4"))


@pytest.mark.parametrize("k,n", [(0, 10), (10, 10), (3, 40), (37, 40), (180, 200), (1, 1)])
def test_the_interval_is_the_exact_clopper_pearson_one(k, n):
    low, high = campaign.clopper_pearson(k, n)
    ref = binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
    assert low == pytest.approx(ref.low, abs=1e-12) and high == pytest.approx(ref.high, abs=1e-12)
    if k == 0:
        assert high == pytest.approx(1 - 0.025 ** (1 / n))  # the closed form at zero successes


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_campaign_writes_its_rows_and_report_and_a_rerun_runs_nothing(tmp_path):
    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(SPEC)
    out = tmp_path / "out"
    r = subprocess.run([*CLI, "campaign", str(spec_path), "--out", str(out), "--workers", "2"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rows = _rows(out / "runs.csv")
    assert len(rows) == 8 and {(x["index"], x["formulation"]) for x in rows} == \
        {(str(i), f) for i in range(4) for f in ("safecoop", "paper-plain")}
    assert all(x["error"] == "" for x in rows)
    report = (out / "report.md").read_text()
    assert "Clopper–Pearson" in report and (out / "success_rate.png").exists() and (out / "distributions.png").exists()
    # judged on the sampled trajectory: success is exactly its conditions
    for x in rows:
        ok = (x["reached_goal"] == "True" and float(x["min_agent_h_m"]) > 0 and float(x["min_whole_rod_h_m"]) > 0
              and x["rod_in_band"] == "True")
        assert (x["rod_in_band"] == "True") == (float(x["rod_band_excess_m"]) <= campaign.band_tolerance(1.0))
        assert (x["success"] == "True") == ok

    again = subprocess.run([*CLI, "campaign", str(spec_path), "--out", str(out)], capture_output=True, text=True,
                           timeout=600)
    assert again.returncode == 0, again.stderr
    assert "8 done before, 0 to run" in again.stdout and _rows(out / "runs.csv") == rows

    # interrupted: the rows not yet written run, and only those
    with open(out / "runs.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows[:5])
    resumed = subprocess.run([*CLI, "campaign", str(spec_path), "--out", str(out)], capture_output=True, text=True,
                             timeout=600)
    assert resumed.returncode == 0 and "5 done before, 3 to run" in resumed.stdout, resumed.stdout + resumed.stderr
    after = _rows(out / "runs.csv")
    assert len(after) == 8
    by_key = {x["key"]: x for x in rows}
    for x in after:  # the rerun rows are the same runs, with the same results
        for name in ("success", "goal_error_m", "min_agent_h_m", "min_whole_rod_h_m"):
            assert x[name] == by_key[x["key"]][name], name

    failures = [x for x in rows if x["success"] == "False"]
    assert failures and len(failures) < len(rows)  # seed 3's fields: some runs succeed, some fail
    x = failures[0]
    line = next(l for l in report.splitlines() if l.strip().startswith("`safecoop plan") and
                f"run-{int(x['index']):04d}.toml" in l and (x["formulation"] == "paper-plain") == ("--paper-plain" in l))
    command = line.strip().strip("`").split()[2:]  # after "safecoop plan"
    command[command.index("--out") + 1] = str(tmp_path / "again")
    rerun = subprocess.run([*CLI, "plan", *command], capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    summary = __import__("json").loads((tmp_path / "again" / "summary.json").read_text())
    assert summary["goal_error_m"] == pytest.approx(float(x["goal_error_m"]), abs=1e-9)  # the same run


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_campaign_runs_on_a_separately_started_scheduler(tmp_path):
    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(SPEC.replace("runs = 4", "runs = 2"))
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    bin_dir = os.path.dirname(sys.executable)
    scheduler = subprocess.Popen([os.path.join(bin_dir, "dask"), "scheduler", "--host", "127.0.0.1", "--port",
                                  str(port), "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = subprocess.Popen([os.path.join(bin_dir, "dask"), "worker", address, "--nworkers", "1", "--nthreads", "1",
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(2.0)
        r = subprocess.run([*CLI, "campaign", str(spec_path), "--out", str(tmp_path / "out"), "--scheduler", address],
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        assert len(_rows(tmp_path / "out" / "runs.csv")) == 4
    finally:
        worker.terminate()
        scheduler.terminate()
        worker.wait(timeout=30)
        scheduler.wait(timeout=30)


def test_no_scheduler_there_is_a_one_line_error(tmp_path):
    spec_path = tmp_path / "spec.toml"
    spec_path.write_text(SPEC)
    r = subprocess.run([*CLI, "campaign", str(spec_path), "--out", str(tmp_path / "out"), "--scheduler",
                        f"tcp://127.0.0.1:{_free_port()}"], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "no Dask scheduler answers there" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_a_mujoco_campaign_row_is_judged_on_the_true_mounts_with_its_pushes():
    spec = _spec(SPEC.replace('layers = "planner"', 'layers = "planner,mpc,wbc"').replace("duration = 60.0", "duration = 2.0")
                 .replace('compare = ["safecoop", "paper-plain"]', 'compare = ["safecoop"]')
                 + "[disturbance]\npushes = [1, 1]\n")
    pushes = campaigns.draw_pushes(spec, 0)
    assert len(pushes) == 1 and pushes == campaigns.draw_pushes(spec, 0)
    row = campaign.run_row(spec, 0, "safecoop", "test")
    assert row["error"] is None, row["error"]
    assert row["fell"] is False and row["min_whole_rod_h_m"] > 0 and not row["reached_goal"]  # 2 s: on its way
    assert row["success"] is False and row["rod_in_band"] is None
    command = campaign.reproduce_command(spec, row, "f.toml")
    assert "--layers planner,mpc,wbc" in command and f"--push {pushes[0]}" in command


def test_a_formation_campaign_judges_every_rod_and_the_paper_rows_leave_the_band():
    spec = _spec(SPEC.replace('base = "paper-4"', 'base = "chain-3"').replace("runs = 4", "runs = 1")
                 .replace("region = [[1.2, 3.8], [-1.4, 0.9]]", "region = [[1.2, 3.8], [-2.0, 1.0]]"))
    field = campaigns.draw(spec, 0)
    assert field.n_agents == 3 and 4 <= len(field.obstacles) <= 7
    rows = {f: campaign.run_row(spec, 0, f, "test") for f in ("safecoop", "paper-plain")}
    for row in rows.values():
        assert row["error"] is None, row["error"]
        assert type(row["rod_in_band"]) is bool and type(row["success"]) is bool
        assert row["rod_in_band"] == (row["rod_band_excess_m"] <= campaign.band_tolerance(1.0))
        assert row["success"] == (row["reached_goal"] and row["rod_in_band"] and row["min_agent_h_m"] > 0
                                  and row["min_whole_rod_h_m"] > 0)
    assert rows["safecoop"]["rod_in_band"] and rows["safecoop"]["min_whole_rod_h_m"] > 0
    assert rows["paper-plain"]["rod_band_excess_m"] > 1e-5  # the paper's rows drift out of the band
    with pytest.raises(InputError, match="an N-robot formation has no SRB-plant run"):
        _spec(SPEC.replace('base = "paper-4"', 'base = "chain-3"').replace('layers = "planner"', 'layers = "planner,mpc"'))


def test_a_formation_row_in_mujoco_is_judged_on_the_robots():
    """A triangle-3 field under all three layers (2 s, one push): the row comes from
    the N robots in MuJoCo, pushes drawn among its three agents, judged on the true mounts."""
    spec = _spec(SPEC.replace('base = "paper-4"', 'base = "triangle-3"')
                 .replace('layers = "planner"', 'layers = "planner,mpc,wbc"').replace("duration = 60.0", "duration = 2.0")
                 .replace('compare = ["safecoop", "paper-plain"]', 'compare = ["safecoop"]')
                 + "[disturbance]\npushes = [1, 1]\n")
    assert all(1 <= int(p.split(",")[0]) <= 3 for i in range(40) for p in campaigns.draw_pushes(spec, i))
    assert any(p.startswith("3,") for i in range(40) for p in campaigns.draw_pushes(spec, i))
    row = campaign.run_row(spec, 0, "safecoop", "test")
    assert row["error"] is None, row["error"]
    assert row["fell"] is False and row["rod_in_band"] is None and not row["reached_goal"]  # 2 s: on its way
    assert row["min_whole_rod_h_m"] > 0 and row["success"] is False


def test_more_runs_keep_the_rows_there_are(tmp_path):
    short = SPEC.replace("duration = 60.0", "duration = 5.0").replace('compare = ["safecoop", "paper-plain"]',
                                                                      'compare = ["safecoop"]')
    first = campaign.run(_spec(short.replace("runs = 4", "runs = 2")), tmp_path, workers=1, log=lambda *a: None)
    more = campaign.run(_spec(short.replace("runs = 4", "runs = 3")), tmp_path, workers=1, log=lambda *a: None)
    assert first["ran"] == 2 and more["ran"] == 1 and len(more["rows"]) == 3
    assert {r["key"] for r in first["rows"]} <= {r["key"] for r in more["rows"]}


def test_every_bundled_campaign_parses():
    bundled = sorted((Path(campaigns.__file__).parent / "campaigns").glob("*.toml"))
    assert len(bundled) >= 4
    for path in bundled:
        spec = campaigns.load(str(path))
        assert spec.runs >= 1 and campaigns.draw(spec, 0).obstacles


RANDOMIZED = SPEC.replace('layers = "planner"', 'layers = "planner,mpc,wbc"').replace(
    'compare = ["safecoop", "paper-plain"]', 'settle = 5.0') + """
[randomize]
payload_kg = [0.0, 3.0]
friction = [0.5, 1.0]
mass_scale = [0.9, 1.1]
latency = [0.0, 0.003]
pushes = [1, 2]
push_force = [10.0, 60.0]
push_duration = [0.1, 1.0]
"""


def test_randomize_draws_each_run_its_own_plant_within_the_ranges_the_same_every_time():
    spec = _spec(RANDOMIZED)
    assert spec.settle == 5.0 and spec.pushes == (1, 2)
    draws = [campaigns.draw_randomization(spec, i) for i in range(50)]
    assert draws[7] == campaigns.draw_randomization(_spec(RANDOMIZED), 7)
    assert all(0.0 <= d["payload_kg"] <= 3.0 and 0.5 <= d["friction"] <= 1.0 and 0.0 <= d["latency"] <= 0.003
               and all(0.9 <= m <= 1.1 for m in d["mass_scale"]) for d in draws)
    assert len({d["friction"] for d in draws}) == 50
    assert all(d["motor_strength"] == [1.0, 1.0] and d["com_offset"] == [[0.0, 0.0], [0.0, 0.0]] for d in draws)
    for i in range(20):
        for text in campaigns.draw_pushes(spec, i):
            _, start, length, fx, fy = map(float, text.split(","))
            assert 0.1 <= length <= 1.0 and 10.0 - 0.01 <= np.hypot(fx, fy) <= 60.0 + 0.01 and 2.0 <= start <= 58.0
    plant = campaign.perturbation(draws[0])
    assert plant.payload_kg == draws[0]["payload_kg"] and plant.friction == draws[0]["friction"]


@pytest.mark.parametrize("edit, field", [
    ("payload_kg = [0.0, 3.0]", "randomize.payload_kg = [3.0, 0.0]"),
    ("friction = [0.5, 1.0]", "randomize.friction = [0.0, 1.0]"),
    ("pushes = [1, 2]", "randomize.pushes = [1.5, 2]"),
    ("latency = [0.0, 0.003]", "randomize.wind = [0.0, 1.0]"),
])
def test_randomize_refuses_bad_ranges_with_one_line(edit, field):
    key, value = field.split(" = ")
    text = RANDOMIZED.replace(edit, f"{key.split('.')[1]} = {value}")
    with pytest.raises(InputError, match=key):
        _spec(text)
    with pytest.raises(InputError, match="randomize"):
        _spec(SPEC + "\n[randomize]\nfriction = [0.5, 1.0]\n")  # layers = "planner": nothing to perturb


def test_certificate_bound_and_the_split_of_safety_from_liveness():
    assert campaign.upper_bound(0, 1000) == pytest.approx(1 - 0.05 ** (1 / 1000), rel=1e-9)  # 0.30 %
    assert campaign.upper_bound(0, 1000) < 0.0030
    assert campaign.upper_bound(3, 300) == pytest.approx(binomtest(3, 300).proportion_ci(0.90).high, rel=1e-9)
    row = {"violation": False, "error": None, "reached_goal": True, "within_3sigma": 1.0, "margin_max_m": 0.05,
           "nees_at": '{"15": 2.0, "30": 1.0}'}
    rows = [row, {**row, "reached_goal": False}, {**row, "violation": True, "reached_goal": False},
            {**row, "error": "RuntimeError: x", "nees_at": None}]
    c = campaign.certificate(rows)
    assert (c["runs"], c["violations"], c["at_goal"], c["not_at_goal"]) == (4, 2, 1, 1)
    assert c["nees_at"]["15"]["runs"] == 3 and c["nees_at"]["15"]["mean"] == 2.0 and c["nees_at"]["15"]["inside"]
