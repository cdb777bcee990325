"""The A1 low-level UDP protocol (unitree_legged_sdk v3.3.1) against a loopback MockA1."""

import socket
import struct
import threading

import numpy as np
import pytest

from safecoop.models import a1
from safecoop.models.errors import SafecoopError
from safecoop.runtime.backends import a1_udp as u
from safecoop.runtime.backends import a1_wire as wire


def _motor_cmd(packet: bytes, slot: int):
    """(mode, q, dq, tau, Kp, Kd) of a LowCmd packet's motor slot, read at the SDK's wire offsets."""
    mode, q, dq, tau, kp, kd = struct.unpack_from("<Bffhhh", packet, 10 + 27 * slot)
    return mode, q, dq, tau / 256, kp / 32, kd / 16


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
    state = u.MockA1().state()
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


def test_corrupted_state_is_rejected():
    packet = bytearray(u.pack_low_state(u.MockA1().state()))
    packet[100] ^= 0x01
    with pytest.raises(ValueError, match="CRC"):
        u.unpack_low_state(bytes(packet))
    with pytest.raises(ValueError, match="771"):
        u.unpack_low_state(bytes(packet[:-1]))
    with pytest.raises(ValueError, match="771"):  # the in-memory struct's size is not the wire's
        u.unpack_low_state(bytes(891))


def _pair():
    robot = u.MockA1()
    backend = u.A1UdpBackend(robot=robot.address, local_port=0, dt=0.001, timeout=0.5,
                             estimator=lambda s: (np.array([0.0, 0.0, 0.26]), np.zeros(3)))
    return robot, backend


def test_backend_talks_to_the_mock_robot_over_loopback():
    robot, backend = _pair()
    server = threading.Thread(target=robot.serve, args=(20, ("127.0.0.1", backend.local_port)))
    server.start()
    try:
        for k in range(20):
            backend.write([np.full(12, 5.0 if k % 2 else -50.0)])
            backend.step()
        server.join(timeout=5)
        state = backend.read()[0]
        assert state.q.shape == (19,) and state.v.shape == (18,)
        np.testing.assert_allclose(state.q[7:], np.tile([0.0, 0.9, -1.8], 4), atol=1e-6)
        np.testing.assert_allclose(state.q[3:7], [0, 0, 0, 1])  # (x, y, z, w) from the IMU's (w, x, y, z)
        assert len(robot.commands) == 20 and backend.bad_packets == 0 and robot.bad_commands == 0
        assert {len(c) for c in robot.commands} == {610}
        taus = [_motor_cmd(c, 0)[3] for c in robot.commands]
        assert min(taus) == -a1.TORQUE_LIMIT and max(taus) == 5.0  # clipped before it left
        assert backend.safety_tripped is None
    finally:
        backend.close()
        robot.close()


def test_safety_trips_to_damping_on_a_joint_limit_and_on_silence():
    robot, backend = _pair()
    robot.q[2] = -3.0  # FL calf beyond its range
    try:
        server = threading.Thread(target=robot.serve, args=(3, ("127.0.0.1", backend.local_port)))
        server.start()
        for _ in range(3):
            backend.write([np.full(12, 10.0)])
            backend.step()
        server.join(timeout=5)
        backend.step()  # receives the last reply, then checks
        assert backend.safety_tripped and "joint outside" in backend.safety_tripped
        # the damping command: τ = 0, Kd > 0 on every motor
        server = threading.Thread(target=robot.serve, args=(1,))
        server.start()
        backend.step()
        server.join(timeout=5)
        last = robot.commands[-1]
        _, _, dq, tau, kp, kd = _motor_cmd(last, 0)
        assert tau == 0.0 and kp == 0.0 and kd == u.DAMPING_KD and dq == 0.0
    finally:
        backend.close()
        robot.close()
    silent = u.A1UdpBackend(robot=("127.0.0.1", 9), local_port=0, timeout=0.01, dt=0.02)
    try:
        silent.step()  # within the timeout: nothing yet
        assert silent.safety_tripped is None
        silent.step()  # 20 ms later: silence is a fault
        assert silent.safety_tripped and "no valid LowState" in silent.safety_tripped
        with pytest.raises(SafecoopError, match="no LowState"):
            silent.read()
    finally:
        silent.close()


def test_read_needs_an_estimator():
    robot, backend = _pair()
    backend.estimator = None
    try:
        server = threading.Thread(target=robot.serve, args=(1, ("127.0.0.1", backend.local_port)))
        server.start()
        backend.step()
        server.join(timeout=5)
        with pytest.raises(SafecoopError, match="estimator"):
            backend.read()
    finally:
        backend.close()
        robot.close()


def test_write_refuses_a_malformed_command_clearly():
    backend = u.A1UdpBackend(robot=("127.0.0.1", 9), local_port=0)
    try:
        with pytest.raises(ValueError, match="one robot"):
            backend.write([])
        with pytest.raises(ValueError, match="one robot"):
            backend.write([np.zeros(12), np.zeros(12)])
        with pytest.raises(ValueError, match="12 finite"):
            backend.write([np.full(12, np.nan)])
    finally:
        backend.close()


def test_mock_robot_rejects_a_command_that_is_not_the_wire_format():
    robot = u.MockA1()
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
