"""The A1 low-level UDP link (unitree_legged_sdk v3.3.1 wire format) against a loopback MockA1.

Every fault is fed to the backend over UDP. Latency bounds are asserted on recorded timestamps
(the backend's `fault_at` / `latched_at`, and the mock's send time of the first faulty packet),
never on how long the test slept; what the robot received is decoded from the wire with a1_wire.
"""

import contextlib
import inspect
import socket
import struct
import threading
import time

import numpy as np
import pytest

from safecoop.models.errors import SafecoopError
from safecoop.runtime.backends import a1_udp as u
from safecoop.runtime.backends import a1_wire as wire
from safecoop.runtime.backends.base import Measurement, RobotState

from mock_a1 import MockA1

A1_TORQUE_LIMIT = 33.5  # [N m], the A1 URDF's effort limit

BOUND = u.LATCH_BOUND  # 20 ms from a fault's onset to the latch


def _motor_cmd(packet: bytes, slot: int):
    """(mode, q, dq, tau, Kp, Kd) of a LowCmd packet's motor slot, read at the SDK's wire offsets."""
    mode, q, dq, tau, kp, kd = struct.unpack_from("<Bffhhh", packet, 10 + 27 * slot)
    return mode, q, dq, tau / 256, kp / 32, kd / 16


def _decoded(packet: bytes):
    """(tau, Kp, Kd, q, dq) of the 12 motors, decoded with a1_wire (CRC checked)."""
    motors = wire.decode_cmd(packet)["motorCmd"][:12]
    return tuple(motors[name].astype(float) for name in ("tau", "Kp", "Kd", "q", "dq"))


def _is_damping(packet: bytes) -> bool:
    tau, kp, kd, _, dq = _decoded(packet)
    return bool((tau == 0).all() and (kp == 0).all() and (kd == u.DAMPING_KD).all() and (dq == 0).all())


def _wait(predicate, timeout: float = 2.0) -> bool:
    give_up = time.perf_counter() + timeout
    while time.perf_counter() < give_up:
        if predicate():
            return True
        time.sleep(0.001)
    return bool(predicate())


def _resets(backend) -> bool:
    try:
        backend.reset_safety()
        return True
    except u.LinkError:
        return False


@contextlib.contextmanager
def _link(tick: int = 0, **kwargs):
    """A started MockA1 and a backend talking to it, with a first state received."""
    robot = MockA1()
    robot.tick = tick
    robot.start()
    backend = u.A1UdpBackend(robot=robot.address, local_port=0, local_host="127.0.0.1", **kwargs)
    try:
        assert _wait(lambda: backend.last is not None), "no state from the mock"
        if backend.latched and backend.latch_reason.startswith("no valid LowState from"):
            assert _wait(lambda: _resets(backend))  # a slow start on a loaded machine, not under test here
        assert not backend.latched, backend.latch_reason
        yield robot, backend
    finally:
        backend.close()
        robot.close()


class _Controller(threading.Thread):
    """read → write(tau) → step at the backend's rate until stopped or `raise_after` ticks (then it
    raises, as a broken controller would, and the exception ends the thread)."""

    def __init__(self, backend, tau: float = 20.0, raise_after: int | None = None):
        super().__init__(daemon=True)
        self.backend, self.tau, self.raise_after = backend, tau, raise_after
        self.halt, self.error, self.ticks = threading.Event(), None, 0

    def run(self):
        try:
            while not self.halt.is_set():
                with contextlib.suppress(SafecoopError):
                    self.backend.read()
                if self.raise_after is not None and self.ticks >= self.raise_after:
                    raise RuntimeError("controller bug")
                self.backend.write([np.full(12, self.tau)])
                self.backend.step()
                self.ticks += 1
        except Exception as exc:  # noqa: BLE001 — kept for the test to look at
            self.error = exc

    def stop(self):
        self.halt.set()
        self.join(timeout=2)


def _received(robot, backend) -> list[bytes]:
    """Every packet the backend sent, as the mock received them (loopback keeps order)."""
    sent = backend.sent
    assert _wait(lambda: len(robot.commands) >= sent), (len(robot.commands), sent)
    return list(robot.commands)


# --- packets ---------------------------------------------------------------------------------

def test_command_packet_is_the_sdk_wire_format():
    packet = u.pack_low_cmd(np.zeros(12))
    assert len(packet) == 610
    # header: levelFlag at 0; the first motor command starts at 10 and is 27 bytes on the wire
    assert packet[0] == 0xFF
    mode, q, dq, tau, kp, kd = _motor_cmd(packet, 0)
    assert mode == u.MOTOR_MODE_SERVO and (tau, kp, kd) == (0, 0, 0)
    assert q == pytest.approx(u.POS_STOP_F, rel=1e-6) and dq == pytest.approx(u.VEL_STOP_F)
    assert packet[10 + 12 * 27] == 0  # slots 12–19 are unused
    assert struct.unpack_from("<I", packet, 606)[0] == wire.crc32(packet)  # the CRC, in its place


def test_leg_order_is_mapped_between_model_and_sdk():
    tau = np.arange(12, dtype=float)  # model order FL, FR, RL, RR
    packet = u.pack_low_cmd(tau)
    slot_tau = [_motor_cmd(packet, k)[3] for k in range(12)]
    # SDK slot 0 is FR_0 = model joint 3; slot 3 is FL_0 = model joint 0
    assert slot_tau[0] == 3.0 and slot_tau[3] == 0.0 and slot_tau[6] == 9.0 and slot_tau[9] == 6.0
    state = MockA1().state()
    state.q = np.arange(12) * 0.01
    state.tau_est = np.arange(12) * 0.5  # int16 /256 on the wire: exact for halves
    state.foot_force = np.array([1.0, 2.0, 3.0, 4.0])
    packet = u.pack_low_state(state)
    assert len(packet) == 771 and struct.unpack_from("<f", packet, 63 + 1)[0] == np.float32(0.03)  # slot 0 = FR_0
    back = u.unpack_low_state(packet)
    np.testing.assert_allclose(back.q, state.q, atol=1e-7)
    np.testing.assert_array_equal(back.tau_est, state.tau_est)
    np.testing.assert_array_equal(back.foot_force, state.foot_force)
    assert struct.unpack_from("<4h", packet, 703) == (2, 1, 4, 3)  # SDK feet FR, FL, RR, RL
    assert back.level_flag == u.LOWLEVEL


def test_corrupted_state_is_rejected():
    packet = bytearray(u.pack_low_state(MockA1().state()))
    packet[100] ^= 0x01
    with pytest.raises(ValueError, match="CRC"):
        u.unpack_low_state(bytes(packet))
    with pytest.raises(ValueError, match="771"):
        u.unpack_low_state(bytes(packet[:-1]))
    with pytest.raises(ValueError, match="771"):  # the in-memory struct's size is not the wire's
        u.unpack_low_state(bytes(891))


def test_mock_robot_rejects_a_command_that_is_not_the_wire_format():
    robot = MockA1()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.settimeout(0.5)
    try:
        good = bytearray(u.pack_low_cmd(np.zeros(12)))
        bad = bytearray(good)
        bad[20] ^= 0x10
        for packet in (bytes(730), bytes(bad), bytes(good)):
            sender.sendto(packet, robot.address)
        robot.serve(3)
        assert robot.bad_commands == 2 and len(robot.commands) == 3
        assert len(sender.recv(2048)) == 771  # only the good one was answered
    finally:
        sender.close()
        robot.close()


# --- the link ----------------------------------------------------------------------------------

def test_defaults_are_the_sdk_lowlevel_endpoints():
    defaults = {name: p.default for name, p in inspect.signature(u.A1UdpBackend).parameters.items()}
    assert defaults["robot"] == ("192.168.123.10", 8007) and defaults["local_port"] == 8080
    assert defaults["timeout"] + 0.005 <= u.LATCH_BOUND == 0.020  # 5 ms left for detection
    assert defaults["command_timeout"] == 0.005 and defaults["dt"] == 0.001


def test_backend_talks_to_the_mock_robot_over_loopback():
    with _link() as (robot, backend):
        for k in range(20):
            backend.write([np.full(12, 5.0 if k % 2 else -50.0)])
            backend.step()
        y = backend.read()[0]
        assert isinstance(y, u.A1Measurement) and isinstance(y, Measurement)
        np.testing.assert_allclose(y.joint_q, np.tile([0.0, 0.9, -1.8], 4), atol=1e-6)
        np.testing.assert_allclose(y.quaternion_xyzw, [0, 0, 0, 1])  # (x, y, z, w) from the IMU's (w, x, y, z)
        np.testing.assert_array_equal(y.foot_force_raw, np.full(4, 100.0))
        assert y.foot_force is None  # counts, not newtons: no contact threshold applies to them
        assert 0 <= y.age_s < 0.1 and y.tick > 0 and 0 <= backend.state_age_s < 0.1
        packets = _received(robot, backend)
        assert backend.bad_length == backend.bad_crc == 0 and robot.bad_commands == 0 and {len(c) for c in packets} == {610}
        taus = {_decoded(c)[0][0] for c in packets}
        assert {-A1_TORQUE_LIMIT, 5.0} <= taus  # clipped before it left
        assert not backend.latched and backend.latch_reason is None


def test_read_with_an_estimator_returns_the_robot_state():
    with _link(estimator=lambda s: (np.array([0.0, 0.0, 0.26]), np.zeros(3))) as (_, backend):
        state = backend.read()[0]
        assert isinstance(state, RobotState) and state.q.shape == (19,) and state.v.shape == (18,)
        np.testing.assert_allclose(state.q[3:7], [0, 0, 0, 1])


def test_two_backends_coexist_on_different_local_ports():
    ports = []
    for _ in range(2):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("0.0.0.0", 0))
            ports.append(probe.getsockname()[1])
    robots = [MockA1().start() for _ in ports]
    backends = [u.A1UdpBackend(robot=r.address, local_port=p) for r, p in zip(robots, ports)]
    try:
        assert _wait(lambda: all(b.last is not None for b in backends))
        for b, tau in zip(backends, (3.0, 4.0)):
            b.write([np.full(12, tau)])
        for b in backends:
            b.step()
        for r, b, tau in zip(robots, backends, (3.0, 4.0)):
            assert b.local_port in ports
            assert _wait(lambda r=r, tau=tau: any(_decoded(c)[0][0] == tau for c in r.commands))
            assert all(_decoded(c)[0][0] != 7.0 - tau for c in r.commands)  # nothing of the other robot's
    finally:
        for b in backends:
            b.close()
        for r in robots:
            r.close()


def test_a_local_port_in_use_is_a_clear_one_line_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("0.0.0.0", 0))
        port = taken.getsockname()[1]
        with pytest.raises(u.LinkError, match=f"local UDP port {port} is already in use") as error:
            u.A1UdpBackend(robot=("127.0.0.1", 9), local_port=port)
    assert isinstance(error.value, SafecoopError) and "\n" not in str(error.value)
    assert error.value.__cause__ is None and error.value.__suppress_context__  # no chained traceback


def test_without_a_robot_it_latches_and_only_ever_sends_damping():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
        silent.bind(("127.0.0.1", 0))
        silent.settimeout(0.2)
        backend = u.A1UdpBackend(robot=silent.getsockname(), local_port=0, local_host="127.0.0.1")
        try:
            backend.write([np.full(12, 20.0)])  # a blind controller: nothing measured yet
            with pytest.raises(SafecoopError, match="no LowState received"):
                backend.read()
            assert _wait(lambda: backend.latched)
            assert "no valid LowState from" in backend.latch_reason and "of the start" in backend.latch_reason
            assert backend.fault_at == 0.0 and backend.latched_at <= BOUND
            assert backend.state_age_s == float("inf")
            packets = [silent.recv(2048) for _ in range(10)]
            assert all(_is_damping(p) for p in packets) and backend.sent_commands == 0
        finally:
            backend.close()


# --- faults: every one latches within 20 ms, and then only damping reaches the robot -------------

FAULTS = [  # (injected, replies affected (None: until cleared), in the latch reason)
    ("nan:q", 1, "non-finite q["), ("nan:dq", 1, "non-finite dq["), ("nan:quaternion", 1, "non-finite quaternion["),
    ("nan:gyroscope", 1, "non-finite gyroscope["), ("nan:accelerometer", 1, "non-finite accelerometer["),
    ("backwards", 1, "tick went backwards"), ("level", 1, "levelFlag 0x00"),
    ("freeze", None, "tick frozen"), ("bad_crc", None, "with a wrong length or CRC"),
    ("short", None, "with a wrong length or CRC"), ("silent", None, "received since the last valid one: nothing"),
    ("other_port", None, "received since the last valid one: nothing"), ("power", None, "power"),
]


@pytest.mark.parametrize("fault, count, reason", FAULTS, ids=[f[0] for f in FAULTS])
def test_every_fault_latches_within_20_ms_and_then_only_damping_is_sent(fault, count, reason):
    with _link() as (robot, backend):
        controller = _Controller(backend, tau=20.0)
        controller.start()
        try:
            assert _wait(lambda: backend.sent_commands >= 20)  # the controller's torques are flowing
            tick = backend.last.tick
            robot.inject(fault, count)
            assert _wait(lambda: backend.latched), f"{fault} did not latch"
            latched_packet = backend.latched_at_packet
            assert _wait(lambda: backend.sent >= latched_packet + 20)  # the controller keeps writing meanwhile
        finally:
            controller.stop()
        assert reason in backend.latch_reason, backend.latch_reason
        onset = robot.fault_sent_at - backend.t0  # the mock's clock: when the fault went on the wire
        assert 0 <= backend.latched_at - backend.fault_at <= BOUND
        assert 0 <= backend.latched_at - onset <= BOUND, (backend.latched_at, onset)
        packets = _received(robot, backend)
        assert robot.bad_commands == 0
        assert any(_decoded(p)[0][0] == 20.0 for p in packets[:latched_packet])
        assert all(_is_damping(p) for p in packets[latched_packet:])  # Kp = 0, τ = 0, Kd only
        assert backend.ignored_writes > 0 and controller.error is None
        y = backend.read()[0]  # the newest valid state, never the faulty one
        assert all(np.isfinite(v).all() for v in (y.joint_q, y.joint_v, y.quaternion_xyzw, y.gyro, y.accelerometer))
        if fault in ("other_port", "silent"):
            assert backend.last.tick <= tick + 2000  # nothing from the other port got in
        if fault == "bad_crc":
            assert backend.bad_crc > 10 and backend.bad_length == 0
        if fault == "short":
            assert backend.bad_length > 10 and backend.bad_crc == 0


@pytest.mark.parametrize("limit, reason", [("q", "joint FL_calf at -3.000 rad, outside"),
                                           ("dq", "joint FL_hip rate 25.0 rad/s above 21.0")])
def test_a_joint_out_of_range_or_too_fast_latches(limit, reason):
    with _link() as (robot, backend):
        if limit == "q":
            robot.q[2] = -3.0
        else:
            robot.dq[0] = 25.0
        assert _wait(lambda: backend.latched)
        assert reason in backend.latch_reason and backend.latched_at - backend.fault_at == 0.0


def test_a_joint_at_its_stop_is_not_a_fault():
    """A calf pressed 2 mrad past its −0.916 rad stop (MuJoCo's soft limits, an encoder at the
    stop) keeps running; 0.05 rad past it is a broken reading and latches."""
    with _link() as (robot, backend):
        robot.q[2] = u.JOINT_UPPER[2] + 0.002
        n = backend.received
        assert _wait(lambda: backend.received >= n + 30) and not backend.latched
        robot.q[2] = u.JOINT_UPPER[2] + u.JOINT_RANGE_MARGIN + 0.01
        assert _wait(lambda: backend.latched)
        assert "joint FL_calf at -0.856 rad, outside its range [-2.7, -0.916] rad by more than 0.05 rad" \
            == backend.latch_reason


@pytest.mark.parametrize("fault, count, counter", [("bad_crc", 3, "bad_crc"), ("short", 3, "bad_length"),
                                                   ("freeze", 3, "repeated_ticks"), ("power", 2, None)])
def test_a_short_burst_is_counted_not_latched(fault, count, counter):
    with _link() as (robot, backend):
        robot.inject(fault, count)
        assert _wait(lambda: robot.fault is None)
        n = backend.received
        assert _wait(lambda: backend.received >= n + 30)
        assert not backend.latched, backend.latch_reason
        if counter:
            assert getattr(backend, counter) == count


def test_the_tick_may_wrap_around_2_to_the_32():
    with _link(tick=2**32 - 3000) as (_, backend):
        assert _wait(lambda: backend.last.tick < 100_000)
        assert not backend.latched, backend.latch_reason


# --- reset ---------------------------------------------------------------------------------------

def test_reset_needs_a_fresh_valid_in_limit_state_and_never_resends_the_old_command():
    with _link() as (robot, backend):
        controller = _Controller(backend, tau=20.0)
        controller.start()
        assert _wait(lambda: backend.sent_commands >= 20)
        robot.inject("silent")
        assert _wait(lambda: backend.latched)
        controller.stop()
        latched_packet = backend.latched_at_packet
        with pytest.raises(u.LinkError, match="no valid, advancing LowState since the latch") as error:
            backend.reset_safety()  # the link is still dead
        assert "\n" not in str(error.value) and backend.latched
        robot.q[2] = -3.0  # the robot answers again, outside its range
        robot.inject(None)
        assert _wait(lambda: backend.fresh_at > backend.latched_at)
        with pytest.raises(u.LinkError, match="FL_calf at -3.000 rad, outside"):
            backend.reset_safety()
        assert "received since the last valid one: nothing" in backend.latch_reason  # the first cause is kept
        robot.q[2] = -1.8
        assert _wait(lambda: _resets(backend))
        assert not backend.latched and backend.latch_reason is None and backend.resets >= 1
        reset_packet = backend.sent
        assert _wait(lambda: backend.sent >= reset_packet + 20)  # no write since the reset
        packets = _received(robot, backend)
        assert all(_is_damping(p) for p in packets[latched_packet:])  # nothing of the 20 N·m command again
        backend.write([np.full(12, 7.0)])
        backend.step()
        packets = _received(robot, backend)
        assert _decoded([p for p in packets if not _is_damping(p)][-1])[0][0] == 7.0
        assert all(_decoded(p)[0][0] in (0.0, 7.0) for p in packets[latched_packet:])


def test_the_command_of_before_a_latch_is_never_sent_again():
    with _link(command_timeout=10.0) as (robot, backend):  # the old command would stay "fresh" for 10 s
        backend.write([np.full(12, 20.0)])
        backend.step()
        robot.inject("nan:q", 1)
        assert _wait(lambda: backend.latched)
        latched_packet = backend.latched_at_packet
        assert _wait(lambda: _resets(backend))
        reset_packet = backend.sent
        assert _wait(lambda: backend.sent >= reset_packet + 20)
        packets = _received(robot, backend)
        assert _decoded(packets[latched_packet - 1])[0][0] == 20.0
        assert all(_is_damping(p) for p in packets[latched_packet:])


def test_reset_is_refused_on_a_frozen_robot_and_on_a_state_older_than_fresh():
    with _link() as (robot, backend):
        robot.inject("freeze")
        assert _wait(lambda: backend.latched)
        assert "tick frozen" in backend.latch_reason
        with pytest.raises(u.LinkError, match="no valid, advancing LowState since the latch"):
            backend.reset_safety()
    with _link() as (robot, backend):
        robot.inject("nan:gyroscope", 1)
        assert _wait(lambda: backend.latched)
        assert _wait(lambda: backend.fresh_at > backend.latched_at)  # good states after the latch …
        robot.inject("silent")
        assert _wait(lambda: backend.state_age_s > 2 * backend.timeout)  # … then silence
        with pytest.raises(u.LinkError, match=r"ms old, fresh means ≤ 15 ms"):
            backend.reset_safety()
        robot.inject(None)
        assert _wait(lambda: _resets(backend))


def test_reset_follows_the_robots_clock_after_it_went_backwards():
    with _link(tick=5_000_000) as (robot, backend):
        robot.inject("backwards", 1)  # the robot's clock restarts 1 s earlier, then advances
        assert _wait(lambda: backend.latched)
        assert _wait(lambda: _resets(backend))
        assert backend.last.tick < 5_000_000 and not backend.latched


def test_reset_is_refused_while_the_power_is_over_budget():
    with _link() as (robot, backend):
        robot.inject("power")
        assert _wait(lambda: backend.latched)
        assert _wait(lambda: backend.fresh_at > backend.latched_at)
        with pytest.raises(u.LinkError, match="reset refused: power 2400 W above the 1000 W budget"):
            backend.reset_safety()
        robot.inject(None)
        assert _wait(lambda: _resets(backend))


def test_reset_without_a_latch_does_nothing():
    with _link() as (_, backend):
        backend.reset_safety()
        assert not backend.latched and backend.resets == 0


# --- commands ------------------------------------------------------------------------------------

@pytest.mark.parametrize("torques, message", [
    ([], r"one robot\), got 0 entries"), ([np.zeros(12), np.zeros(12)], "got 2 entries"),
    (np.zeros(12), "wrap the array in a list"), (None, "got NoneType"),
    ([np.zeros(3)], r"shape \(12,\), got shape \(3,\)"),
    ([np.zeros((1, 12))], r"got shape \(1, 12\)"), ([["a"] * 12], "must be 12 numbers"),
    ([np.full(12, np.nan)], "finite.*FL_hip=nan"), ([np.r_[np.zeros(11), np.inf]], "RR_calf=inf"),
])
def test_write_refuses_a_malformed_command_clearly(torques, message):
    backend = u.A1UdpBackend(robot=("127.0.0.1", 9), local_port=0, local_host="127.0.0.1")
    try:
        with pytest.raises(u.CommandError, match=message) as error:
            backend.write(torques)
        assert isinstance(error.value, ValueError) and isinstance(error.value, SafecoopError)
        assert "\n" not in str(error.value) and backend.last_write_at is None
    finally:
        backend.close()


def test_nothing_non_finite_or_over_the_torque_limit_reaches_the_wire():
    rng = np.random.default_rng(9)
    with _link() as (robot, backend):
        for k in range(60):
            tau = rng.choice([1e10, -1e10, 40.0, -200.0, 33.5, 0.5, np.nan, np.inf, -np.inf], 12)
            with contextlib.suppress(u.CommandError):
                backend.write([tau])
            backend.step()
        backend.write([np.r_[1e10, -1e10, 128.0, np.zeros(9)]])  # would wrap to 0, 0, −128 unclamped
        backend.step()
        packets = _received(robot, backend)
        assert robot.bad_commands == 0
        for packet in packets:
            tau, kp, kd, q, dq = _decoded(packet)
            assert np.isfinite(q).all() and np.isfinite(dq).all() and (kp == 0).all()
            assert np.abs(tau).max() <= A1_TORQUE_LIMIT
        last = [p for p in packets if not _is_damping(p)][-1]  # (the watchdog may have damped since)
        last = _decoded(last)[0][u.SDK_TO_MODEL.argsort()]  # back to model order
        np.testing.assert_array_equal(last[:3], [A1_TORQUE_LIMIT, -A1_TORQUE_LIMIT, A1_TORQUE_LIMIT])


def _model_order(values: np.ndarray) -> np.ndarray:
    return values[u.SDK_TO_MODEL.argsort()]


def test_joint_targets_reach_the_wire_for_the_motors_pd():
    with _link() as (robot, backend):
        q = robot.q + 0.05
        backend.write_joints(q, kp=60.0, kd=np.linspace(1, 3, 12), dq=0.1, tau=np.full(12, 0.5))
        backend.step()
        sent = [_decoded(p) for p in _received(robot, backend) if not _is_damping(p)]
        tau, kp, kd, q_sent, dq = (_model_order(x) for x in sent[0])
        np.testing.assert_array_equal(q_sent, q.astype(np.float32))
        np.testing.assert_array_equal(kp, 60.0)
        np.testing.assert_allclose(kd, np.linspace(1, 3, 12), atol=1 / 16)  # int16 ×16, truncated
        np.testing.assert_allclose(dq, 0.1, rtol=1e-6)
        np.testing.assert_array_equal(tau, 0.5)


def test_joint_targets_are_clamped_so_the_motor_torque_stays_within_its_limit():
    """A target outside the joint's range goes out at the range's edge; one far from the measured
    angle goes out where |τ| + K_p |q − q_m| + K_d |q̇ − q̇_m| meets the torque limit."""
    with _link() as (robot, backend):
        q = robot.q.copy()
        q[1], q[2], q[0] = 9.0, -9.0, 0.5  # FL thigh, calf beyond their ranges; FL hip 0.5 rad away
        backend.write_joints(q, kp=100.0, kd=2.0, tau=5.0)
        backend.step()
        sent = [_decoded(p) for p in _received(robot, backend) if not _is_damping(p)]
        tau, kp, kd, q_sent, dq = (_model_order(x) for x in sent[0])
        motor = np.abs(tau + kp * (q_sent - robot.q) + kd * (dq - robot.dq))
        assert (motor <= u.A1_TORQUE_LIMITS + 1e-3).all(), motor
        assert u.JOINT_LOWER[2] <= q_sent[2] and q_sent[1] <= u.JOINT_UPPER[1]
        bound = np.abs(tau) + kp * np.abs(q_sent - robot.q) + kd * np.abs(dq - robot.dq)  # what is clamped
        np.testing.assert_allclose(bound[:3], u.A1_TORQUE_LIMITS[:3], rtol=1e-5)
        np.testing.assert_array_equal(q_sent[3:], robot.q[3:].astype(np.float32))  # in range: untouched


@pytest.mark.parametrize("kwargs, message", [
    ({"kp": 200.0, "kd": 1.0}, r"kp = 200…200 is not allowed: 0 … 150 N m/rad"),
    ({"kp": 10.0, "kd": -1.0}, r"kd = -1…-1 is not allowed"),
    ({"kp": 10.0, "kd": 1.0, "dq": np.nan}, r"dq must be finite"),
    ({"kp": np.ones(11), "kd": 1.0}, r"kp must be a number or 12 numbers"),
])
def test_joint_targets_refuse_what_they_may_not_send(kwargs, message):
    with _link() as (robot, backend):
        sent = backend.sent_commands
        with pytest.raises(u.CommandError, match=message) as error:
            backend.write_joints(robot.q, **kwargs)
        assert "\n" not in str(error.value) and backend.sent_commands == sent


def test_joint_targets_need_a_state_and_are_ignored_while_latched():
    backend = u.A1UdpBackend(robot=("127.0.0.1", 9), local_port=0, local_host="127.0.0.1")
    try:
        with pytest.raises(u.LinkError, match="no state .* yet"):
            backend.write_joints(np.zeros(12), kp=10.0, kd=1.0)
    finally:
        backend.close()
    with _link() as (robot, backend):
        backend.latch("test")
        ignored = backend.ignored_writes
        backend.write_joints(robot.q, kp=10.0, kd=1.0)
        assert backend.ignored_writes == ignored + 1
        backend.step()
        assert all(_is_damping(p) for p in _received(robot, backend)[-2:])


# --- the sender: fixed period, watchdog ----------------------------------------------------------

def test_watchdog_damps_when_the_controller_stops_writing():
    # 20 ms rather than the default 5 ms, so that a loaded machine's late sender still sends it once
    with _link(command_timeout=0.02) as (robot, backend):
        backend.write([np.full(12, 9.0)])
        backend.step()
        assert _wait(lambda: backend.time - backend.last_write_at > 0.05)
        assert 0 <= backend.last_command_sent_at - backend.last_write_at <= backend.command_timeout
        packets = _received(robot, backend)
        nine = [i for i, p in enumerate(packets) if _decoded(p)[0][0] == 9.0]
        assert 1 <= len(nine) <= round(backend.command_timeout / backend.dt) + 1
        assert all(_is_damping(p) for p in packets[nine[-1] + 1:]) and len(packets) > nine[-1] + 10
        assert not backend.latched  # the watchdog damps, it does not latch


def test_damping_continues_when_the_controller_raises():
    with _link() as (robot, backend):
        controller = _Controller(backend, tau=12.0, raise_after=30)
        controller.start()
        controller.join(timeout=2)
        assert isinstance(controller.error, RuntimeError)
        assert _wait(lambda: backend.time - backend.last_write_at > backend.command_timeout + 0.002)
        commands, damping = backend.sent_commands, backend.sent_damping
        assert _wait(lambda: backend.sent_damping >= damping + 30)
        assert backend.sent_commands == commands
        packets = _received(robot, backend)
        assert all(_is_damping(p) for p in packets[-30:])


def test_sender_keeps_a_fixed_period_without_drift():
    with _link() as (_, backend):
        time.sleep(0.2)
        backend._sender.hold(0.005)  # stall the sender 5 ms, as a preemption would
        time.sleep(0.2)
        sent = backend.sent_times()
        stats = backend.period_stats()
        assert stats["missed_ticks"] >= 3  # the stall's grid points were skipped …
        assert np.diff(sent).min() >= u.MIN_SPACING * backend.dt  # … not sent as a burst
        # an absolute grid: packets go out on their grid points (sleeping dt after the work would
        # make each one later than the last, by hundreds of ms after 400 ticks)
        assert stats["packets"] >= 200 and abs(stats["median_ms"] - 1.0) < 0.05
        assert stats["late_median_ms"] < 1.0


def test_step_waits_for_the_senders_tick_instead_of_sleeping_dt():
    with _link() as (_, backend):
        n = 200
        backend.step()
        start_tick, overruns = backend.step_tick, backend.overruns
        for _ in range(n):  # zero compute
            backend.read()
            backend.write([np.zeros(12)])
            backend.step()
        # one sender tick per iteration, unless the loop missed one (counted) …
        assert backend.step_tick - start_tick == n + backend.overruns - overruns
        # … which an idle machine rarely does; sleeping dt after the send would make every iteration
        # span two (≈ n overruns). With both cores busy beside it (a 2-worker campaign) 112–118 of
        # 200 overran, so the bound sits between that and n
        assert backend.overruns - overruns < 3 * n // 4


def test_the_remotes_estop_latches_and_holds_the_latch_while_pressed():
    """L2 + B on the wireless remote (its button word, bytes 2–3 of wirelessRemote): latched
    within the bound; a reset is refused while the buttons are held and succeeds once released."""
    with _link() as (robot, backend):
        robot.inject("estop")
        assert _wait(lambda: backend.latched)
        assert backend.latch_reason == "E-stop: remote buttons 0x0220 pressed (E-stop mask 0x0220)"
        assert backend.t0 + backend.latched_at - robot.fault_sent_at < BOUND
        assert _wait(lambda: backend.fresh_at > backend.latched_at)
        with pytest.raises(u.LinkError, match="E-stop buttons are still pressed"):
            backend.reset_safety()
        robot.inject(None)
        assert _wait(lambda: _resets(backend)) and not backend.latched


def test_estop_buttons_are_named_and_can_be_turned_off():
    assert u.button_mask(("L2", "B")) == 0x0220 and u.button_mask(()) == 0
    with pytest.raises(ValueError, match="E-stop buttons must be"):
        u.button_mask(("L3",))
    with _link(estop_buttons=()) as (robot, backend):
        robot.inject("estop")
        n = backend.received
        assert _wait(lambda: backend.received >= n + 30) and not backend.latched


def test_a_command_goes_out_at_its_write_and_the_grid_does_not_repeat_it():
    """Send on write: the packet leaves inside the write call (before it, only damping went out);
    with one write per period the grid adds nothing, so about one packet a period."""
    with _link() as (robot, backend):
        assert backend.sent_commands == 0
        backend.write([np.full(12, 1.5)])
        assert backend.sent_commands == 1 and backend.last_command_sent_at >= backend.last_write_at
        assert _wait(lambda: any(_decoded(p)[0][0] == 1.5 for p in list(robot.commands)))
        sent, start = backend.sent, time.perf_counter()
        for _ in range(300):
            backend.read()
            backend.write([np.full(12, 1.5)])
            backend.step()
        periods = (time.perf_counter() - start) / 1e-3
        assert backend.sent - sent <= periods * 1.1 + 5  # one a period, not two


def test_no_command_goes_out_on_a_stale_state_or_after_the_sender_stopped():
    with _link(timeout=0.05) as (robot, backend):
        robot.inject("silent")
        assert _wait(lambda: backend.latched)  # the state went stale: latched by age ...
        commands = backend.sent_commands
        backend.write([np.full(12, 2.0)])  # ... and a write is ignored, not sent
        assert backend.sent_commands == commands and backend.ignored_writes == 1
    with _link() as (robot, backend):
        backend._sender.stop()  # the sender stopped (its last packet: damping)
        commands = backend.sent_commands
        backend.write([np.full(12, 2.0)])
        assert backend.sent_commands == commands


def test_a_closed_link_says_so():
    with _link() as (robot, backend):
        pass
    for call in (backend.read, lambda: backend.write([np.zeros(12)]), lambda: backend._write(np.zeros(12))):
        with pytest.raises(u.LinkError, match="is closed"):
            call()


def test_the_c_link_refuses_what_python_would_not_send():
    with _link() as (robot, backend):
        with pytest.raises(u.CommandError, match="shape"):
            backend._write(np.zeros(11))
        with pytest.raises(u.CommandError, match="finite"):
            backend._write(np.r_[np.nan, np.zeros(11)])
        backend._write(np.full(12, 500.0))  # clamped in C to the joints' limits
        assert _wait(lambda: any(_decoded(p)[0][0] > 30 for p in list(robot.commands)))
        tau = next(_decoded(p)[0] for p in list(robot.commands) if _decoded(p)[0][0] > 30)
        np.testing.assert_allclose(tau, u.A1_TORQUE_LIMITS[u.SDK_TO_MODEL], atol=1 / 256)


def test_joint_targets_of_before_a_latch_are_never_sent_again():
    with _link(command_timeout=10.0) as (robot, backend):  # the old targets would stay "fresh" for 10 s
        backend.write_joints(robot.q, 40.0, 2.0)
        backend.step()
        robot.inject("estop", 3)  # latched by whichever poll sees it first: the sender's or the write's
        for _ in range(50):
            backend.write_joints(robot.q, 40.0, 2.0)
            backend.step()
            if backend.latched:
                break
        assert backend.latched and "E-stop" in backend.latch_reason
        latched_packet = backend.latched_at_packet
        assert _wait(lambda: _resets(backend))
        reset_packet = backend.sent
        assert _wait(lambda: backend.sent >= reset_packet + 20)
        packets = _received(robot, backend)
        assert _decoded(packets[latched_packet - 1])[1][0] == 40.0  # K_p of the targets before
        assert all(_is_damping(p) for p in packets[latched_packet:])


def test_joint_targets_whose_damping_alone_is_over_the_limit_aim_at_the_measured_rate():
    with _link() as (robot, backend):
        backend.write_joints(robot.q, 10.0, 10.0, dq=21.0)  # K_d·|21 − 0| = 210 N m > 33.5
        backend.step()
        sent = [_decoded(p) for p in _received(robot, backend) if not _is_damping(p)]
        tau, kp, kd, q, dq = (_model_order(x) for x in sent[0])
        np.testing.assert_array_equal(dq, robot.dq)  # no damping torque at the measured state
        assert (np.abs(tau + kp * (q - robot.q) + kd * (dq - robot.dq)) <= u.A1_TORQUE_LIMITS).all()


@pytest.mark.parametrize("name", ["kp_limit", "kd_limit"])
@pytest.mark.parametrize("value", [float("nan"), -1.0, float("inf")])
def test_joint_target_limits_must_be_finite_gains(name, value):
    with pytest.raises(ValueError, match=f"{name} must be a finite gain"):
        u.A1UdpBackend(robot=("127.0.0.1", 9), local_port=0, local_host="127.0.0.1", **{name: value})
