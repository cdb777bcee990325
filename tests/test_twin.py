"""The UDP twin (`runtime/backends/twin.py`): MuJoCo in its own process behind the A1's wire
protocol, driven through `A1UdpBackend` exactly as a robot; its faults; walk --backend twin."""

import subprocess
import sys
import time

import numpy as np
import pytest

from safecoop.models.errors import InputError, SafecoopError
from safecoop.runtime.backends import mujoco_scene
from safecoop.runtime.backends.a1_udp import LATCH_BOUND, A1UdpBackend
from safecoop.runtime.backends.mujoco_backend import standing_state
from safecoop.runtime.backends.twin import TwinFaults, TwinProcess, TwinSpec, read_truth

STAND = standing_state().q[7:19]
# Tests about the protocol and the faults give the link 250 ms, not 15 ms, of state timeout: this
# machine is a shared VM whose processes stall for 15+ ms now and then, and the timing tests
# (silence) keep the real one.
PATIENT = {"timeout": 0.25}


def _stand(tmp_path, ticks: int, faults=TwinFaults(), link_options=PATIENT):
    """A standing PD through the twin for `ticks` ticks; returns (link, twin summary, truth, states)."""
    spec = TwinSpec(scene=mujoco_scene.SceneSpec(bases=((0.0, 0.0, 0.27),)), states=(standing_state(),),
                    faults=faults, truth_path=str(tmp_path / "truth.csv"))
    states = []
    with TwinProcess(spec) as twin:
        link = A1UdpBackend(robot=(spec.host, twin.ports[0]), local_port=0, **link_options)
        try:
            link.wait_for_state()
            for _ in range(ticks):
                m = link.read()[0]
                states.append(m)
                link.write([80.0 * (STAND - m.joint_q) - 2.0 * m.joint_v])
                link.step()
        finally:
            link.close()
        summary = twin.close()
    return link, summary, read_truth(spec.truth_path), states


def test_fault_specs_parse_and_bad_ones_are_one_line_errors():
    f = TwinFaults.parse("loss=0.02,latency=0.002,nan_at=5,seed=3")
    assert (f.loss, f.latency, f.nan_at, f.seed, f.reorder) == (0.02, 0.002, 5.0, 3, 0.0)
    assert TwinFaults.parse(None) == TwinFaults()
    for bad, match in (("loss=1.5", "probability"), ("latency=-1", "seconds"), ("nan_at=x", "a number"),
                       ("boom=1", "NAME=VALUE"), ("loss", "NAME=VALUE")):
        with pytest.raises(InputError, match=match):
            TwinFaults.parse(bad)


def test_the_twin_is_an_a1_on_the_wire_and_logs_its_truth(tmp_path):
    link, summary, truth, states = _stand(tmp_path, 400)
    assert not link.latched, link.latch_reason
    assert link.bad_crc == link.bad_length == 0 and summary["bad_commands"] == 0
    assert len(truth["tick"]) == summary["ticks"] >= summary["steps"]
    # once the first command is in, every twin tick steps the physics by 1 ms; the two 1 ms clocks
    # are not phase-locked, so the controller's 400 ticks span 399 or 400 of the twin's
    stepped = np.diff(truth["t"])
    first = int(np.argmax(stepped > 0))
    assert np.allclose(stepped[:first], 0.0) and np.allclose(stepped[first:], 1e-3)
    assert summary["steps"] >= 399
    assert np.all(np.diff(truth["tick"]) == 1000)  # one state per 1 ms step, its time in µs
    ticks = np.array([s.tick for s in states])
    # never backwards; the two 1 ms clocks are not phase-locked, so a tick can see the same state
    # twice or skip one
    assert np.all(np.diff(ticks) >= 0) and np.all(ticks % 1000 == 0) and np.mean(np.diff(ticks) > 0) > 0.6
    # what the robot measured is the twin's truth at that tick: the IMU's attitude (2 mrad noise)
    k = np.searchsorted(truth["tick"], ticks[-1])
    q_true = np.array([truth[f"r1_q{c}"][k] for c in "wxyz"])
    x, y, z, w = states[-1].quaternion_xyzw
    assert abs(abs(np.dot(q_true, [w, x, y, z])) - 1.0) < 1e-4
    assert states[-1].foot_force is None and states[-1].foot_force_raw.min() > 10  # counts, standing
    assert 0.24 < truth["r1_z"][-1] < 0.28  # the PD held it up


def test_nan_from_the_twin_latches_the_link_at_the_first_bad_state(tmp_path):
    link, summary, _, _ = _stand(tmp_path, 300, TwinFaults(nan_at=0.15))
    assert link.latched and "non-finite q[FL_hip]" in link.latch_reason
    assert link.last.tick == summary["fault_tick"] - 1000  # the newest state it kept: the last good one
    assert link.t0 + link.latched_at - summary["fault_at"] < LATCH_BOUND
    assert link.sent_damping > 0


def test_silence_from_the_twin_latches_the_link_by_age(tmp_path):
    link, summary, _, _ = _stand(tmp_path, 300, TwinFaults(silence_at=0.15), link_options={})
    assert link.latched and "no valid LowState" in link.latch_reason
    assert link.t0 + link.latched_at - summary["fault_at"] < LATCH_BOUND


def test_loss_and_latency_are_carried_duplicates_dropped_and_reordering_latches(tmp_path):
    """2 % loss and 2 ms latency: the link stays up (fresh within 15 ms); a duplicate is a
    repeated tick, dropped and counted; a reordered state is a tick going backwards, which the
    link treats as a reboot: it latches (a1_udp's rule)."""
    link, summary, _, states = _stand(tmp_path, 600, TwinFaults(loss=0.02, latency=0.002, seed=1))
    assert not link.latched, link.latch_reason
    assert summary["dropped"] > 0 and link.received < summary["sent"] + 5
    link, _, _, _ = _stand(tmp_path, 300, TwinFaults(duplicate=0.2, seed=1))
    assert not link.latched and link.repeated_ticks > 10
    link, _, _, _ = _stand(tmp_path, 300, TwinFaults(reorder=0.2, seed=1))
    assert link.latched and "went backwards" in link.latch_reason


def test_the_twin_refuses_commands_no_motor_takes(tmp_path):
    """A foreign controller's non-finite or negative-gain LowCmd is counted, not applied."""
    from safecoop.runtime.backends import a1_wire as w
    from safecoop.runtime.backends.a1_udp import SDK_TO_MODEL

    spec = TwinSpec(scene=mujoco_scene.SceneSpec(bases=((0.0, 0.0, 0.27),)), states=(standing_state(),))
    with TwinProcess(spec) as twin:
        import socket

        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        codec = w.LowCmdCodec()
        codec.record["motorCmd"]["q"][SDK_TO_MODEL[0]] = -np.inf
        codec.record["motorCmd"]["Kp"][SDK_TO_MODEL[0]] = 10.0
        sock.sendto(codec.encode().tobytes(), (spec.host, twin.ports[0]))  # the raw SDK path: no check
        codec.record["motorCmd"]["q"][:] = 0.0
        codec.record["motorCmd"]["Kd"][:] = -1.0
        sock.sendto(codec.encode().tobytes(), (spec.host, twin.ports[0]))
        sock.close()
        import time

        time.sleep(0.05)
        summary = twin.close()
    assert summary["bad_commands"] == 2 and summary["steps"] == 0  # still on the stand


def test_walk_against_the_twin_joins_its_truth_and_reports_deadlines():
    from safecoop.runtime import walk

    # trotting in place: the real-time run's timing on this shared machine varies by 2× between
    # runs, and a 10 s walk through the twin has latched on a stamping calf (README); this test
    # is about the path (the wire, the join, the report), not the gait's margins
    log = walk.run(walk.Command(0.0, 0.0, 0.0), 1.0, backend="twin", link_options=PATIENT)
    s = walk.summary(log)
    a = log.arrays()
    assert s["backend"] == "twin" and not s["fell"] and not s["link"]["latched"]
    assert len(a["base"]) == len(a["t"]) and np.all(np.isfinite(a["velocity"]))
    # the estimate follows the truth it is joined to (the filter integrates the robot's clock)
    assert np.abs(a["base"][:, :2] - a["est_base"][:, :2]).max() < 0.02
    d = s["deadlines"]
    # the loop's timing is the machine's (on a busy one its median period was 3.4 ms, as the
    # report then says): here, that it never runs ahead of the 1 ms grid and accounts for every
    # grid point of the run as an iteration or an overrun
    points = a["t"][-1] / 1e-3 + 1
    assert d["control_period_ms"]["median_ms"] > 0.9
    assert 0.95 * points <= len(a["t"]) + s["link"]["overruns"] <= 1.05 * points
    assert 0.9 < d["packet_interval_ms"]["median_ms"] < 1.1  # the wire: the sender keeps the grid
    assert d["missed_deadlines"] == s["link"]["period_ms"][0]["missed_ticks"] + s["link"]["overruns"]
    assert s["link"]["twin"]["bad_commands"] == 0


@pytest.mark.parametrize("args,message", [
    (["--backend", "twin", "--robot", "go1"], "--robot: 'go1' is not allowed with --backend twin"),
    (["--backend", "twin", "--estimator", "truth"], "--estimator: 'truth' is not allowed with --backend twin"),
    (["--faults", "loss=0.1"], "needs --backend twin"),
    (["--backend", "twin", "--faults", "loss=2"], "loss: 2 is not allowed"),
    (["--backend", "twin", "--video"], "not allowed with --video"),
])
def test_walk_backend_errors_are_one_line(tmp_path, args, message):
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "safecoop.runtime.app.cli", "walk", *args, "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not out.exists()


def test_a_fault_in_the_twin_latches_the_walk_at_once_and_says_why():
    """`--faults nan_at=T`: latched within 20 ms of the twin sending the first NaN (measured on
    both processes' monotonic clock); the run ends there and `safety` says why."""
    from safecoop.runtime import walk

    log = walk.run(walk.Command(), 1.0, backend="twin", faults=TwinFaults(nan_at=0.3), link_options=PATIENT)
    safety = walk.summary(log)["safety"]
    assert safety["latched"] and "non-finite q[FL_hip]" in safety["reason"]
    assert 0 <= safety["latched_after_twin_fault_ms"] < LATCH_BOUND * 1e3
    # ended at the latch: the loop's clock counts the twin's ticks, the stand's included
    twin = log.link["twin"]
    assert log.arrays()["t"][-1] < 0.3 + (twin["ticks"] - twin["steps"]) * 1e-3 + 0.05


def test_the_remotes_estop_in_the_twin_latches_the_walk():
    from safecoop.runtime import walk

    log = walk.run(walk.Command(), 1.0, backend="twin", faults=TwinFaults(estop_at=0.3), link_options=PATIENT)
    safety = walk.summary(log)["safety"]
    assert safety["latched"] and safety["reason"].startswith("E-stop: remote buttons 0x0220"), safety
    assert 0 <= safety["latched_after_twin_fault_ms"] < LATCH_BOUND * 1e3


def test_a_latched_walk_exits_3_with_one_line(tmp_path):
    import json

    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "safecoop.runtime.app.cli", "walk", "--backend", "twin",
                        "--duration", "1", "--faults", "silence_at=0.3", "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 3, r.stderr
    assert "safecoop: the link latched: no valid LowState" in r.stderr
    assert json.loads((out / "summary.json").read_text())["safety"]["latched"]


def test_the_truth_is_joined_by_tick_or_not_at_all():
    from safecoop.runtime.backends.twin import truth_at_ticks

    truth = {"tick": np.array([1000.0, 2000.0, 3000.0]), "r1_x": np.array([0.1, 0.2, 0.3])}
    np.testing.assert_array_equal(truth_at_ticks(truth, np.array([3000, 1000]))["r1_x"], [0.3, 0.1])
    with pytest.raises(SafecoopError, match="lacks states"):
        truth_at_ticks(truth, np.array([2500]))
    with pytest.raises(SafecoopError, match="lacks states"):
        truth_at_ticks(truth, np.array([4000]))


def test_the_filter_integrates_the_robot_s_clock():
    """A state read twice is not integrated twice; a tick that skipped 2 ms integrates 2 ms."""
    from safecoop.runtime.backends.a1_udp import A1Measurement
    from safecoop.runtime.estimation import LegKalmanFilter
    from safecoop.runtime.library import RobotTerms, load_robot_library

    kf = LegKalmanFilter(RobotTerms(load_robot_library("a1")), 0.001, np.array([0.0, 0.0, 0.27]))
    m = A1Measurement(joint_q=STAND.copy(), joint_v=np.zeros(12), quaternion_xyzw=np.array([0, 0, 0, 1.0]),
                      gyro=np.zeros(3), accelerometer=np.array([0.5, 0.0, 9.81]), tick=1000)
    kf.update(m, np.ones(4))
    x = kf.x.copy()
    kf.update(m, np.ones(4))  # the same state again
    np.testing.assert_array_equal(kf.x, x)
    assert kf.ticks == 1
    m.tick = 3000
    kf.update(m, np.ones(4))
    assert kf._generated.io.dt == pytest.approx(0.002) and kf.ticks == 2


def test_safecoop_twin_serves_on_its_ports_until_its_duration(tmp_path):
    from safecoop.runtime.backends.twin import free_udp_ports

    port, truth = free_udp_ports(1)[0], tmp_path / "truth.csv"
    proc = subprocess.Popen([sys.executable, "-m", "safecoop.runtime.app.cli", "twin", "--port", str(port),
                             "--truth", str(truth), "--duration", "1.5"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert f"robot 1 (A1) at 127.0.0.1:{port}" in proc.stdout.readline()
        link = A1UdpBackend(robot=("127.0.0.1", port), local_port=0)
        try:
            link.wait_for_state()
            for _ in range(200):
                m = link.read()[0]
                link.write([80.0 * (STAND - m.joint_q) - 2.0 * m.joint_v])
                link.step()
            assert not link.latched, link.latch_reason
            held_until = link.last.tick
        finally:
            link.close()
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "physics steps" in out and "0 bad commands" in out
    rows = read_truth(truth)
    assert len(rows["tick"]) >= 1000
    z = rows["r1_z"][np.searchsorted(rows["tick"], held_until)]
    assert 0.24 < z < 0.28  # the PD held it up while it ran (then the link's damping let it sink)


@pytest.mark.parametrize("args,message", [
    (["--robots", "3"], "--robots: 3 is not allowed: 1, or 2"),
    (["--port", "70000"], "--port: 70000 is not allowed"),
    (["--faults", "loss=9"], "loss: 9 is not allowed"),
])
def test_safecoop_twin_errors_are_one_line(args, message):
    r = subprocess.run([sys.executable, "-m", "safecoop.runtime.app.cli", "twin", *args],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_safecoop_twin_keeps_an_existing_truth_file(tmp_path):
    truth = tmp_path / "truth.csv"
    truth.write_text("mine\n")
    r = subprocess.run([sys.executable, "-m", "safecoop.runtime.app.cli", "twin", "--truth", str(truth)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not overwritten without --force" in r.stderr
    assert truth.read_text() == "mine\n"


def test_a_slow_start_is_left_once_the_twin_answers():
    """The link starts before the twin listens: no state within 15 ms of its start, so it
    latches (only damping went out). `A1UdpBackend.wait_for_state` leaves that latch, by the link's reset
    rule, once the twin answers."""
    from safecoop.runtime.backends.twin import free_udp_ports

    port = free_udp_ports(1)[0]
    link = A1UdpBackend(robot=("127.0.0.1", port), local_port=0, local_host="127.0.0.1")
    try:
        give_up = time.perf_counter() + 2.0
        while not link.latched and time.perf_counter() < give_up:
            time.sleep(0.001)
        assert link.latched and "of the start" in link.latch_reason
        spec = TwinSpec(scene=mujoco_scene.SceneSpec(bases=((0.0, 0.0, 0.27),)), states=(standing_state(),),
                        ports=(port,))
        with TwinProcess(spec):
            link.wait_for_state()
            assert not link.latched and link.resets == 1
    finally:
        link.close()


def test_the_pair_through_the_twin_with_its_mpc_on_a_thread():
    """`async_mpc`: the pair stands and trots 1.5 s through the twin with the MPC on a worker
    thread; every MPC tick is handed over or counted as skipped, the worker's solutions are
    adopted, and the summary's deadlines say how long the hand-over took."""
    from safecoop.models import scenario as scenarios
    from safecoop.runtime import cooperative

    s = scenarios.load("paper-4")
    log = cooperative.run(s, 1.5, backend="twin", link_options=PATIENT, async_mpc=True)
    summary = cooperative.summary(log, s)
    mpc = summary["deadlines"]["mpc"]
    assert mpc["runs"] == "on its own thread" and mpc["solved"] > 0
    assert mpc["solved"] + mpc["skipped"] >= log.ticks // 5 - 1  # every MPC tick accounted for
    # the twin's physics runs in real time whatever this machine's load: a starved controller
    # (a loop period of 3.4 ms beside a 2-worker campaign) lets the pair fall, as it would a robot
    period = summary["deadlines"]["control_period_ms"]["median_ms"]
    if period > 1.1:
        pytest.skip(f"the machine was too busy for real time: median loop period {period:.2f} ms")
    assert not summary["safety"]["latched"] and not summary["fell"] and summary["mpc_failures"] == 0, (
        summary["safety"]["reason"], summary["fell"], summary["mpc_failures"])
