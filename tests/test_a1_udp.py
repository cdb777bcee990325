"""The A1 low-level UDP protocol (unitree_legged_sdk v3.3.1) against a loopback MockA1."""

import struct
import threading

import numpy as np
import pytest

from safecoop.models import a1
from safecoop.models.errors import SafecoopError
from safecoop.runtime.backends import a1_udp as u


def test_struct_sizes_and_field_offsets_follow_comm_h():
    assert u.LOW_CMD.size == 730 and u.LOW_STATE.size == 891
    # header: levelFlag at 0, bandWidth at 9; first motor command starts at 10 and is 33 bytes
    packet = u.pack_low_cmd(np.zeros(12))
    assert packet[0] == 0xFF
    assert packet[10] == u.MOTOR_MODE_SERVO
    q, dq = struct.unpack_from("<ff", packet, 11)
    assert q == pytest.approx(u.POS_STOP_F, rel=1e-6) and dq == pytest.approx(u.VEL_STOP_F)
    assert packet[10 + 12 * 33] == 0  # slots 12–19 are unused


def test_crc_is_the_sdk_crc32_core():
    table_bytes = b"123456789"
    crc = 0xFFFFFFFF
    for byte in table_bytes:  # the table implementation on bytes is CRC-32/MPEG-2 …
        crc = ((crc << 8) & 0xFFFFFFFF) ^ u._CRC_TABLE[(crc >> 24) ^ byte]
    assert crc == 0x0376E6E7  # … whose published check value this is
    rng = np.random.default_rng(5)
    for _ in range(5):  # and on packets it equals the SDK's bit-by-bit word algorithm
        packet = u.pack_low_cmd(rng.uniform(-30, 30, 12))
        words = np.frombuffer(packet[:4 * (len(packet) // 4 - 1)], dtype="<u4")
        assert u.packet_crc(packet) == u.crc32_core(words)
        assert struct.unpack_from("<I", packet, 726)[0] == u.packet_crc(packet)


def test_leg_order_is_mapped_between_model_and_sdk():
    tau = np.arange(12, dtype=float)  # model order FL, FR, RL, RR
    packet = u.pack_low_cmd(tau)
    slot_tau = [struct.unpack_from("<f", packet, 10 + 33 * k + 1 + 8)[0] for k in range(12)]
    # SDK slot 0 is FR_0 = model joint 3; slot 3 is FL_0 = model joint 0
    assert slot_tau[0] == 3.0 and slot_tau[3] == 0.0 and slot_tau[6] == 9.0 and slot_tau[9] == 6.0
    state = u.MockA1().state()
    state.q = np.arange(12) * 0.01
    back = u.unpack_low_state(u.pack_low_state(state))
    np.testing.assert_allclose(back.q, state.q, atol=1e-7)


def test_corrupted_state_is_rejected():
    packet = bytearray(u.pack_low_state(u.MockA1().state()))
    packet[100] ^= 0x01
    with pytest.raises(ValueError, match="CRC"):
        u.unpack_low_state(bytes(packet))
    with pytest.raises(ValueError, match="891"):
        u.unpack_low_state(bytes(packet[:-1]))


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
        assert len(robot.commands) == 20 and backend.bad_packets == 0
        taus = [struct.unpack_from("<f", c, 10 + 9)[0] for c in robot.commands]
        assert min(taus) == -a1.TORQUE_LIMIT  # clipped before it left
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
        tau, kp, kd = struct.unpack_from("<fff", last, 10 + 9)
        assert tau == 0.0 and kd == pytest.approx(u.DAMPING_KD)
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
