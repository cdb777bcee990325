"""One A1 in MuJoCo under the single-agent MPC and the whole-body QP (paper Sec. IV).

The controller tests feed it the simulator's state (`estimator="truth"`, debug mode) so they
judge the controller alone; `test_walks_on_estimated_state` runs the same loop on the Kalman
filter, as every CLI run does by default."""

import json
import subprocess
import sys

import numpy as np
import pytest

from safecoop.models import robot as robot_models
from safecoop.runtime import walk
from safecoop.runtime.gait import Gait


def _check_common(log):
    s = walk.summary(log)
    assert not s["fell"]
    assert s["wbc_success_rate"] >= 0.999, s["wbc_failures"]
    assert s["torque_max_N_m"] <= 33.5 + 1e-9
    assert np.all(np.isfinite(log.arrays()["tau"]))
    assert s["mpc_failures"] == 0
    return s


def test_stands_ten_seconds_at_the_nominal_height():
    log = walk.run(walk.Command(), 10.0, gait=Gait(duty=1.0), estimator="truth")
    s = _check_common(log)
    assert abs(s["base_height_m"]["min"] - robot_models.load("a1").nominal_height) <= 0.01
    assert abs(s["base_height_m"]["max"] - robot_models.load("a1").nominal_height) <= 0.01


def test_trots_in_place_for_twenty_seconds():
    log = walk.run(walk.Command(), 20.0, estimator="truth")
    s = _check_common(log)
    drift = np.linalg.norm(log.arrays()["base"][-1, :2] - log.arrays()["base"][0, :2])
    assert drift < 0.1
    assert s["velocity_rms_error_m_per_s"]["vx"] <= 0.05 and s["velocity_rms_error_m_per_s"]["vy"] <= 0.05


@pytest.mark.parametrize("command, check", [
    (walk.Command(vx=0.3), "vx"),
    (walk.Command(vy=0.2), "vy"),
    (walk.Command(wz=0.5), "wz"),
], ids=["forward-0.3", "sideways-0.2", "turn-0.5"])
def test_walks_on_command(command, check):
    log = walk.run(command, 10.0, estimator="truth")
    s = _check_common(log)
    errors = s["velocity_rms_error_m_per_s"]
    print(command, errors, s["yaw_rate_rms_error_rad_per_s"])
    assert errors["vx"] <= 0.05 and errors["vy"] <= 0.05
    assert s["yaw_rate_rms_error_rad_per_s"] <= 0.1
    a = log.arrays()
    if check == "wz":  # it really turned: ≈ 0.5 rad/s × 10 s of heading
        assert np.mean(a["yaw_rate"][a["t"] > 1.5]) == pytest.approx(0.5, abs=0.05)
    else:
        axis = 0 if check == "vx" else 1
        assert a["base"][-1, axis] - a["base"][0, axis] == pytest.approx(3.0 if axis == 0 else 2.0, rel=0.15)


def test_survives_a_lateral_push_while_trotting():
    log = walk.run(walk.Command(), 5.0, pushes=(walk.Push(0, start=2.5, duration=0.1, force=(0.0, 20.0, 0.0)),),
                   estimator="truth")
    _check_common(log)
    a = log.arrays()
    after = a["t"] > 2.5 + 0.5
    assert a["velocity"][after, 1].max() > 0.01  # the push did move it
    assert np.abs(a["velocity"][-500:, :2]).max() < 0.1  # and it settled again


def test_walks_on_estimated_state():
    """0.3 m/s for 10 s with the controller on the Kalman filter's estimate: tracking and the
    estimate judged against the simulator's truth."""
    log = walk.run(walk.Command(vx=0.3), 10.0)
    s = _check_common(log)
    e = s["estimator_error"]
    print(s["velocity_rms_error_m_per_s"], e)
    assert s["estimator"] == "kf"
    assert s["velocity_rms_error_m_per_s"]["vx"] <= 0.06 and s["velocity_rms_error_m_per_s"]["vy"] <= 0.06
    assert max(e["velocity_rms_m_per_s"]) <= 0.05
    assert e["horizontal_drift_m"] <= 0.15 and e["height_max_m"] <= 0.01
    assert log.arrays()["base"][-1, 0] - log.arrays()["base"][0, 0] == pytest.approx(3.0, rel=0.15)


def test_walk_command_writes_its_outputs(tmp_path):
    out = tmp_path / "walk"
    r = subprocess.run([sys.executable, "-m", "safecoop.runtime.app.cli", "walk", "--vx", "0.2", "--duration", "1",
                        "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["command"]["vx"] == 0.2 and summary["wbc_ticks"] == 1500
    header = (out / "walk.csv").read_text().splitlines()[0].split(",")
    for col in ("base_x", "v_x", "est_base_x", "est_base_y", "est_base_z", "est_v_x", "est_v_y", "est_v_z"):
        assert col in header, col
    for name in ("walk.csv", "velocity.png", "torques.png", "contacts.png"):
        assert (out / name).stat().st_size > 1000
    bad = subprocess.run([sys.executable, "-m", "safecoop.runtime.app.cli", "walk", "--vx", "3", "--out",
                          str(tmp_path / "x")], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--vx" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.parametrize("robot, command, check", [
    ("go1", walk.Command(vx=0.3), "vx"), ("go2", walk.Command(vx=0.3), "vx"),
    ("go2", walk.Command(vy=0.2), "vy"), ("go1", walk.Command(wz=0.5), "wz"),
], ids=["go1-forward", "go2-forward", "go2-sideways", "go1-turn"])
def test_other_robots_walk_on_estimated_state(robot, command, check):
    """Go1 and Go2 from their URDFs, on the Kalman filter, with the A1's gains, 5 s: the
    velocity tracked (≤ 0.05 m/s RMS), the trunk at the robot's own nominal height, the
    commanded motion done."""
    log = walk.run(command, 5.0, robot=robot)
    s = walk.summary(log)
    print(robot, command, s["velocity_rms_error_m_per_s"], s["yaw_rate_rms_error_rad_per_s"], s["base_height_m"])
    assert s["robot"] == robot and not s["fell"] and s["wbc_success_rate"] >= 0.999 and s["mpc_failures"] == 0
    assert s["velocity_rms_error_m_per_s"]["vx"] <= 0.05 and s["velocity_rms_error_m_per_s"]["vy"] <= 0.05
    assert s["yaw_rate_rms_error_rad_per_s"] <= 0.1
    assert abs(s["base_height_m"]["mean"] - robot_models.load(robot).nominal_height) < 0.02
    a = log.arrays()
    if check == "wz":
        assert np.mean(a["yaw_rate"][a["t"] > 1.5]) == pytest.approx(0.5, abs=0.05)
    else:
        axis, speed = (0, 0.3) if check == "vx" else (1, 0.2)
        assert a["base"][-1, axis] - a["base"][0, axis] == pytest.approx(5.0 * speed, rel=0.15)


def test_walk_rejects_an_unknown_robot(tmp_path):
    r = subprocess.run([sys.executable, "-m", "safecoop.runtime.app.cli", "walk", "--robot", "spot", "--out",
                        str(tmp_path / "w")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip() == (
        "safecoop: error: --robot: 'spot' is not allowed: one of a1, go1, go2")
