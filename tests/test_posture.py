"""Stand-up and sit-down (`runtime/posture.py`) on the motors' own PD, and `--backend a1`: the
real-robot sequence (stand up, control, sit down) against the twin started lying on the ground,
exactly as it would meet A1s on their addresses; judged on the twin's truth."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from safecoop.models import robot as robot_models
from safecoop.runtime import posture
from safecoop.runtime.backends import mujoco_scene
from safecoop.runtime.backends.a1_udp import A1UdpBackend
from safecoop.runtime.backends.mujoco_backend import standing_state
from safecoop.runtime.backends.twin import TwinFaults, TwinProcess, TwinSpec, free_udp_ports, read_truth

A1 = robot_models.load("a1")
CLI = [sys.executable, "-m", "safecoop.runtime.app.cli"]
# The in-process sequences are judged on posture, not timing: their link gets 250 ms of state
# timeout, as test_twin's protocol tests do (this shared VM stalls a process for 15+ ms now and
# then; a stand-up on a just-booted machine latched after 17.8 ms without a state). The
# CLI runs below keep the real 15 ms, their twin on a core of its own.
PATIENT = {"timeout": 0.25}


def test_the_minimum_jerk_path_starts_and_ends_at_rest_and_its_rate_is_its_derivative():
    q0, q1, dt = np.zeros(12), np.linspace(-1, 1, 12), 0.001
    q, dq = posture.min_jerk(q0, q1, 0.5, dt)
    assert q.shape == dq.shape == (500, 12)
    np.testing.assert_allclose(q[-1], q1, atol=1e-15)
    assert np.abs(dq[0]).max() < 30 * (dt / 0.5) ** 2 / 0.5 and np.abs(dq[-1]).max() < 1e-12  # σ'(s) ≈ 30 s²
    np.testing.assert_allclose(np.diff(q, axis=0) / dt, 0.5 * (dq[1:] + dq[:-1]), atol=1e-4 * np.abs(q1).max())
    peak = np.abs(dq).max(axis=0)
    np.testing.assert_allclose(peak, 1.875 * np.abs(q1) / 0.5, rtol=1e-4)  # σ'(½) = 15/8


def _lying_twin(tmp_path, faults=TwinFaults()):
    spec = TwinSpec(scene=mujoco_scene.SceneSpec(bases=((0.0, 0.0, 0.27),)), states=(standing_state(),), lying=True,
                    faults=faults, truth_path=str(tmp_path / "truth.csv"))
    return spec, TwinProcess(spec)


def test_stand_up_and_sit_down_in_the_twin(tmp_path):
    """From lying at rest to the standing pose and back, by the twin's truth: the trunk rises to
    its stance height and comes down again, the joints end within 0.1 rad of each pose."""
    spec, process = _lying_twin(tmp_path)
    with process as twin:
        with A1UdpBackend(robot=(spec.host, twin.ports[0]), local_port=0, **PATIENT) as link:
            link.wait_for_state()
            lying = link.read()[0].joint_q
            stand_error = posture.stand_up(link, [A1])
            stood_at = link.last.tick
            sit_error = posture.sit_down(link, [A1])
            assert not link.latched, link.latch_reason
        twin.close()
    np.testing.assert_allclose(lying, posture.LYING_JOINTS, atol=0.1)  # the twin starts lying
    assert stand_error < 0.1 and sit_error < 0.1
    truth = read_truth(spec.truth_path)
    z = truth["r1_z"]
    assert z[0] < 0.12  # lying
    standing = z[np.searchsorted(truth["tick"], stood_at)]
    assert 0.23 < standing < 0.28, standing
    assert z[-1] < 0.12  # down again


def test_a_latch_stops_the_stand_up_and_only_damping_follows(tmp_path):
    spec, process = _lying_twin(tmp_path, TwinFaults(nan_at=0.5))
    with process as twin:
        with A1UdpBackend(robot=(spec.host, twin.ports[0]), local_port=0, **PATIENT) as link:
            link.wait_for_state()
            with pytest.raises(posture.PostureError, match="the robot.s link latched: non-finite"):
                posture.stand_up(link, [A1])
            assert link.latched and link.sent_commands > 0
        twin.close()


def _run_against_a_lying_twin(tmp_path, robots: int, command: list[str]) -> tuple:
    """`safecoop twin --lying` on free ports, then `command` with one --link per robot at them."""
    ports = free_udp_ports(robots)
    if robots == 2 and ports[1] != ports[0] + 1:  # the twin serves robot i at PORT + i − 1
        ports = [ports[0], ports[0] + 1]
    local = free_udp_ports(robots)
    truth = tmp_path / "truth.csv"
    cpus = sorted(os.sched_getaffinity(0))  # apart, as the README's rehearsal says (taskset)
    twin_cpus, own_cpus = ({cpus[-1]}, set(cpus[:-1])) if len(cpus) > 1 else (set(cpus), set(cpus))
    twin = subprocess.Popen([*CLI, "twin", "--robots", str(robots), "--port", str(ports[0]), "--lying",
                             "--truth", str(truth)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: os.sched_setaffinity(0, twin_cpus))
    try:
        for _ in range(robots + 1):
            twin.stdout.readline()  # "robot i at …", then "serving"
        links = [arg for i in range(robots) for arg in ("--link", f"{i + 1}=127.0.0.1:{ports[i]}@{local[i]}")]
        # 50 ms, not the robot's 15: on this shared 2-core machine the twin's process was once silent
        # for 15.3 ms mid-walk (CI); the latch itself is tested against TwinFaults in test_a1_udp.
        run = subprocess.run([*CLI, *command, "--backend", "a1", *links, "--state-timeout", "50"], capture_output=True, text=True,
                             timeout=300, preexec_fn=lambda: os.sched_setaffinity(0, own_cpus))
    finally:
        twin.send_signal(2)  # Ctrl-C: it writes its truth and stops
        twin.communicate(timeout=30)
    return run, read_truth(truth)


def test_walk_backend_a1_stands_walks_and_sits_down(tmp_path):
    out = tmp_path / "walk"
    run, truth = _run_against_a_lying_twin(tmp_path, 1, ["walk", "--vx", "0.3", "--duration", "1.5", "--power-budget", "400",
                                                         "--out", str(out)])
    assert run.returncode == 0, run.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["backend"] == "a1" and s["ran"] and s["judged_on"] == "estimate" and s["estimator_error"] is None
    assert not s["safety"]["latched"] and not s["fell"]
    assert s["link"]["posture"]["stand_error_rad"] < 0.1 and s["link"]["posture"]["sit_error_rad"] < 0.1
    assert s["link"]["state_timeout_ms"] == pytest.approx(50) and s["link"]["power_budget_w"] == 400
    z, x = truth["r1_z"], truth["r1_x"]
    assert z[0] < 0.12 and z[-1] < 0.12 and z.max() > 0.23  # lying, standing, lying again
    assert x[-1] > 0.2  # it walked forward (0.3 m/s for 1.5 s, after 0.5 s in place)


def test_plan_backend_a1_stands_the_pair_up_plans_and_sits_it_down(tmp_path):
    out = tmp_path / "plan"
    run, truth = _run_against_a_lying_twin(tmp_path, 2, ["plan", "paper-4", "--layers", "planner,mpc,wbc",
                                                         "--duration", "3", "--out", str(out)])
    assert run.returncode == 0, run.stderr
    m = json.loads((out / "summary.json").read_text())["mujoco"]
    assert m["backend"] == "a1" and m["judged_on"] == "estimate" and m["clear_by_estimate"] and not m["fell"]
    assert "clear_by_truth" not in m and m["rod_connect_error_max_m"] is None
    assert not m["safety"]["latched"] and m["link"]["posture"]["sit_error_rad"] < 0.1
    for r in (1, 2):
        z = truth[f"r{r}_z"]
        assert z[0] < 0.12 and z[-1] < 0.12 and z.max() > 0.23
    assert truth["rod_residual"].max() < 1e-3
    assert (out / "mujoco.csv").exists()


@pytest.mark.parametrize("args,message", [
    (["--backend", "a1"], "--link: --backend a1 needs one --link per robot (1)"),
    (["--link", "1=127.0.0.1:8007@8080"], "--link: '1=127.0.0.1:8007@8080' needs --backend a1"),
    (["--backend", "a1", "--link", "1=10.0.0.1:8007"], "--link: '1=10.0.0.1:8007' is not allowed: expected"),
    (["--backend", "a1", "--link", "1=10.0.0.1:8007@8080", "--link", "2=10.0.0.2:8007@8081"],
     "--link: robots 1, 2 given: number them 1..1"),
    (["--backend", "a1", "--link", "1=10.0.0.1:8007@8080", "--push", "1,1,0.1,10,0"],
     "--push: is not allowed with --backend a1"),
    (["--backend", "a1", "--link", "1=10.0.0.1:8007@8080", "--faults", "loss=0.1"], "needs --backend twin"),
    (["--power-budget", "300"], "--power-budget: needs --backend twin or a1"),
    (["--state-timeout", "50"], "--state-timeout: needs --backend twin or a1"),
    (["--backend", "a1", "--link", "1=10.0.0.1:8007@8080", "--state-timeout", "500"],
     "--state-timeout: 500 ms is not allowed: at most 100 ms"),
    (["--backend", "a1", "--link", "1=10.0.0.1:8007@8080", "--robot", "go1"],
     "--robot: 'go1' is not allowed with --backend a1"),
])
def test_walk_backend_a1_errors_are_one_line(tmp_path, args, message):
    out = tmp_path / "out"
    r = subprocess.run([*CLI, "walk", *args, "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not out.exists()


@pytest.mark.parametrize("args,message", [
    (["--backend", "a1", "--link", "1=10.0.0.1:8007@8080"], "--link: robots 1 given: number them 1..2"),
    (["--layers", "planner", "--link", "1=10.0.0.1:8007@8080"], "--link: needs the robots"),
    (["--backend", "a1", "--link", "1=10.0.0.1:8007@8080", "--link", "2=10.0.0.1:8007@8081"],
     "both use address 10.0.0.1:8007"),
    (["--async-mpc"], "--async-mpc: needs --backend twin or a1"),
    (["--layers", "planner", "--async-mpc"], "--async-mpc: needs the robots"),
])
def test_plan_backend_a1_errors_are_one_line(tmp_path, args, message):
    out = tmp_path / "out"
    r = subprocess.run([*CLI, "plan", "paper-4", "--layers", "planner,mpc,wbc", *args, "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not out.exists()


def test_a_stand_up_that_misses_the_pose_hands_over_to_no_controller(tmp_path, monkeypatch):
    """Beyond STAND_TOLERANCE the sequence sits the robot down again instead of starting the
    controller (here the tolerance is set below what the PD reaches, ≈ 0.08 rad)."""
    from safecoop.runtime import realtime

    monkeypatch.setattr(posture, "STAND_TOLERANCE", 0.01)

    class NeverCalled:
        def step(self, *args):
            raise AssertionError("the controller ran")

    spec, process = _lying_twin(tmp_path)
    with process as twin:
        with A1UdpBackend(robot=(spec.host, twin.ports[0]), local_port=0, **PATIENT) as link:
            report = realtime.drive(link, NeverCalled(), None, 1.0, None, stand=(A1,))
            assert not link.latched, link.latch_reason
        twin.close()
    assert "no controller, sat down again" in report.posture_error and report.sit_error_rad < 0.1
    assert read_truth(spec.truth_path)["r1_z"][-1] < 0.12
