"""The A1 over UDP: unitree_legged_sdk v3.3.x (the last A1 release) low-level protocol.

Wire format (`comm.h` at tag v3.3.1, `#pragma pack(1)`, little endian), checked by size:

    LowCmd   (730 B): levelFlag u8, commVersion u16, robotID u16, SN u32, bandWidth u8,
                      20 × MotorCmd {mode u8; q, dq, tau, Kp, Kd f32; reserve u32[3]},
                      4 × LED {r, g, b u8}, wirelessRemote u8[40], reserve u32, crc u32
    LowState (891 B): the same header, IMU {quaternion f32[4] (w x y z), gyroscope f32[3],
                      accelerometer f32[3], rpy f32[3], temperature i8},
                      20 × MotorState {mode u8; q, dq, ddq, tauEst, q_raw, dq_raw, ddq_raw f32;
                      temperature i8; reserve u32[2]}, footForce i16[4], footForceEst i16[4],
                      tick u32, wirelessRemote u8[40], reserve u32, crc u32

The CRC is the SDK's crc32_core: CRC-32/MPEG-2 (polynomial 0x04C11DB7, init 0xFFFFFFFF, no
reflection, no final xor) over the first ⌊size/4⌋ − 1 little-endian 32-bit words. Pure torque
control sends q = PosStopF, dq = VelStopF, Kp = Kd = 0 and mode 0x0A (servo). Motor slots use
the SDK's leg order FR, FL, RR, RL (FR_0 = 0 … RL_2 = 11); the model's is FL, FR, RL, RR —
mapped here and nowhere else. Default endpoints: local port 8080 → 192.168.123.10:8007.

Safety is safecoop's own (the SDK's PowerProtect/PositionProtect are closed source): torques are
clipped to ±33.5 N·m, and a joint outside the URDF's range, a joint rate above 21 rad/s, a bad
or missing state for longer than `timeout` latch a damping mode (τ = −K_d q̇, sent as Kd) until
`reset_safety()`.

What cannot be checked here: no A1 is attached to this machine, so the struct layout is
checked against the SDK header and sizes, and the protocol against `MockA1` (a loopback peer,
named so) only.
"""

from __future__ import annotations

import socket
import struct
import time
from dataclasses import dataclass

import numpy as np

from safecoop.models import a1
from safecoop.models.errors import SafecoopError

from .base import Backend, RobotState

LOWLEVEL = 0xFF
MOTOR_MODE_SERVO = 0x0A
POS_STOP_F = 2.146e9
VEL_STOP_F = 16000.0
DEFAULT_LOCAL_PORT = 8080
DEFAULT_ROBOT = ("192.168.123.10", 8007)

_HEADER = "BHHIB"
_MOTOR_CMD = "B5f3I"
_MOTOR_STATE = "B7fb2I"
LOW_CMD = struct.Struct("<" + _HEADER + _MOTOR_CMD * 20 + "3B" * 4 + "40B" + "I" + "I")
LOW_STATE = struct.Struct("<" + _HEADER + "4f3f3f3fb" + _MOTOR_STATE * 20 + "4h4h" + "I" + "40B" + "I" + "I")
assert LOW_CMD.size == 730 and LOW_STATE.size == 891

# SDK motor slot k ↔ model joint index; model order FL, FR, RL, RR (hip, thigh, calf)
_SDK_LEGS = ("FR", "FL", "RR", "RL")
SDK_TO_MODEL = np.array([3 * a1.LEGS.index(leg) + j for leg in _SDK_LEGS for j in range(3)])
JOINT_LOWER = np.tile([-0.802, -1.05, -2.7], 4)  # [rad], a1_const.h (≈ the URDF's)
JOINT_UPPER = np.tile([0.802, 4.19, -0.916], 4)
VELOCITY_LIMIT = 21.0  # [rad/s], URDF
DAMPING_KD = 3.0  # [N m s/rad] in the safety damping mode


def crc32_core(words) -> int:
    """The SDK's crc32_core, bit by bit (the specification; `packet_crc` is the fast one)."""
    crc = 0xFFFFFFFF
    for word in words:
        for bit in range(31, -1, -1):
            top = crc & 0x80000000
            crc = (crc << 1) & 0xFFFFFFFF
            if top:
                crc ^= 0x04C11DB7
            if (int(word) >> bit) & 1:
                crc ^= 0x04C11DB7
    return crc


def _table() -> list[int]:
    table = []
    for byte in range(256):
        c = byte << 24
        for _ in range(8):
            c = ((c << 1) ^ 0x04C11DB7) if c & 0x80000000 else (c << 1)
        table.append(c & 0xFFFFFFFF)
    return table


_CRC_TABLE = _table()


def packet_crc(packet: bytes) -> int:
    """crc32_core over the first ⌊len/4⌋ − 1 little-endian words of `packet`: the same as
    CRC-32/MPEG-2 over those words' bytes in big-endian order, table-driven."""
    n = len(packet) // 4 - 1
    data = np.frombuffer(packet[:4 * n], dtype="<u4").astype(">u4").tobytes()
    crc, table = 0xFFFFFFFF, _CRC_TABLE
    for byte in data:
        crc = ((crc << 8) & 0xFFFFFFFF) ^ table[(crc >> 24) ^ byte]
    return crc


def pack_low_cmd(tau_model: np.ndarray, kd_model: np.ndarray | None = None) -> bytes:
    """A LowCmd with torques [N m] (model order) in pure torque mode (optional damping Kd)."""
    tau = np.asarray(tau_model, dtype=float)[SDK_TO_MODEL]
    kd = np.zeros(12) if kd_model is None else np.asarray(kd_model, dtype=float)[SDK_TO_MODEL]
    fields = [LOWLEVEL, 0, 0, 0, 0]
    for k in range(20):
        if k < 12:
            fields += [MOTOR_MODE_SERVO, POS_STOP_F, VEL_STOP_F if kd[k] == 0 else 0.0, tau[k], 0.0, kd[k], 0, 0, 0]
        else:
            fields += [0, POS_STOP_F, VEL_STOP_F, 0.0, 0.0, 0.0, 0, 0, 0]
    fields += [0] * 12 + [0] * 40 + [0, 0]
    packet = bytearray(LOW_CMD.pack(*fields))
    struct.pack_into("<I", packet, LOW_CMD.size - 4, packet_crc(bytes(packet)))
    return bytes(packet)


@dataclass
class LowState:
    quaternion_wxyz: np.ndarray
    gyroscope: np.ndarray  # [rad/s], body frame
    accelerometer: np.ndarray  # [m/s²]
    q: np.ndarray  # (12,) model order [rad]
    dq: np.ndarray  # (12,) [rad/s]
    tau_est: np.ndarray  # (12,) [N m]
    foot_force: np.ndarray  # (4,) model order, raw sensor units
    tick: int  # [µs]


def unpack_low_state(packet: bytes) -> LowState:
    if len(packet) != LOW_STATE.size:
        raise ValueError(f"LowState must be {LOW_STATE.size} bytes, got {len(packet)}")
    crc = struct.unpack_from("<I", packet, LOW_STATE.size - 4)[0]
    if crc != packet_crc(packet):
        raise ValueError("LowState CRC mismatch")
    v = LOW_STATE.unpack(packet)
    imu = np.array(v[5:18], dtype=float)
    motors = np.array(v[19:19 + 20 * 11], dtype=float).reshape(20, 11)[:12]
    rest = v[19 + 20 * 11:]
    q, dq, tau = np.zeros(12), np.zeros(12), np.zeros(12)
    q[SDK_TO_MODEL], dq[SDK_TO_MODEL], tau[SDK_TO_MODEL] = motors[:, 1], motors[:, 2], motors[:, 4]
    foot = np.zeros(4)
    foot[[a1.LEGS.index(leg) for leg in _SDK_LEGS]] = rest[0:4]
    return LowState(imu[0:4], imu[4:7], imu[7:10], q, dq, tau, foot, int(rest[8]))


def pack_low_state(state: LowState) -> bytes:
    """For `MockA1` and tests: the robot's side of the protocol."""
    fields = [LOWLEVEL, 0, 0, 0, 0, *state.quaternion_wxyz, *state.gyroscope, *state.accelerometer, 0, 0, 0, 0]
    for k in range(20):
        if k < 12:
            j = SDK_TO_MODEL[k]
            fields += [MOTOR_MODE_SERVO, state.q[j], state.dq[j], 0.0, state.tau_est[j], state.q[j], state.dq[j], 0.0, 30, 0, 0]
        else:
            fields += [0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0, 0]
    foot_sdk = [int(state.foot_force[a1.LEGS.index(leg)]) for leg in _SDK_LEGS]
    fields += foot_sdk + [0] * 4 + [state.tick] + [0] * 40 + [0, 0]
    packet = bytearray(LOW_STATE.pack(*fields))
    struct.pack_into("<I", packet, LOW_STATE.size - 4, packet_crc(bytes(packet)))
    return bytes(packet)


class A1UdpBackend(Backend):
    """One A1 over the low-level UDP protocol, behind the backend interface.

    The A1 measures joints and its IMU, not its base position or linear velocity: `estimator`,
    a callable (LowState) → (base position [m], base linear velocity in the base frame [m/s]),
    supplies them; without one, `read()` refuses rather than invent them.
    """

    n_robots = 1

    def __init__(self, robot=DEFAULT_ROBOT, local_port: int = DEFAULT_LOCAL_PORT, dt: float = 0.001,
                 estimator=None, timeout: float = 0.02):
        self.dt, self.robot, self.estimator, self.timeout = dt, robot, estimator, timeout
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("0.0.0.0" if local_port else "127.0.0.1", local_port))
        self.sock.setblocking(False)
        self.last: LowState | None = None
        self._last_time = time.monotonic()
        self._start = time.monotonic()
        self.safety_tripped: str | None = None
        self.bad_packets = 0
        self._tau = np.zeros(12)

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def _receive(self) -> None:
        while True:
            try:
                packet, _ = self.sock.recvfrom(2048)
            except BlockingIOError:
                break
            try:
                self.last = unpack_low_state(packet)
                self._last_time = time.monotonic()
            except ValueError:
                self.bad_packets += 1

    def _check_safety(self) -> None:
        if self.safety_tripped:
            return
        if self.last is None or time.monotonic() - self._last_time > self.timeout:
            if time.monotonic() - self._start > self.timeout:
                self.safety_tripped = "no valid LowState within the timeout"
            return
        s = self.last
        if np.any(s.q < JOINT_LOWER) or np.any(s.q > JOINT_UPPER):
            self.safety_tripped = f"joint outside its range: {np.round(s.q, 3).tolist()}"
        elif np.any(np.abs(s.dq) > VELOCITY_LIMIT):
            self.safety_tripped = f"joint rate above {VELOCITY_LIMIT} rad/s"

    def read(self) -> list[RobotState]:
        self._receive()
        if self.last is None:
            raise SafecoopError(f"no LowState received from {self.robot[0]}:{self.robot[1]} yet")
        if self.estimator is None:
            raise SafecoopError("the A1 backend needs a base state estimator (position and linear "
                                "velocity are not measured): pass estimator=…")
        s = self.last
        position, velocity = self.estimator(s)
        w, x, y, z = s.quaternion_wxyz
        q = np.concatenate([position, [x, y, z, w], s.q])
        v = np.concatenate([velocity, s.gyroscope, s.dq])
        return [RobotState(q, v)]

    def write(self, torques: list[np.ndarray]) -> None:
        tau = np.asarray(torques[0], dtype=float)
        if tau.shape != (12,) or not np.all(np.isfinite(tau)):
            raise ValueError(f"torques must be 12 finite numbers, got {tau!r}")
        self._tau = np.clip(tau, -a1.TORQUE_LIMIT, a1.TORQUE_LIMIT)

    def step(self) -> None:
        """Send the command (or the damping command once safety tripped), then wait out dt."""
        self._receive()
        self._check_safety()
        if self.safety_tripped:
            packet = pack_low_cmd(np.zeros(12), np.full(12, DAMPING_KD))
        else:
            packet = pack_low_cmd(self._tau)
        self.sock.sendto(packet, self.robot)
        time.sleep(self.dt)

    def reset_safety(self) -> None:
        self.safety_tripped = None
        self._start = time.monotonic()

    @property
    def time(self) -> float:
        return time.monotonic() - self._start

    def close(self) -> None:
        self.sock.close()


class MockA1:
    """A loopback stand-in for the robot (the real A1 cannot be attached here): answers every
    LowCmd with a LowState, integrating joint rates from the commanded torques crudely."""

    def __init__(self, host: str = "127.0.0.1"):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.settimeout(0.2)
        self.q = np.tile([0.0, 0.9, -1.8], 4)
        self.dq = np.zeros(12)
        self.commands: list[bytes] = []
        self.tick = 0

    @property
    def address(self):
        return self.sock.getsockname()

    def state(self) -> LowState:
        return LowState(np.array([1.0, 0, 0, 0]), np.zeros(3), np.array([0, 0, 9.81]), self.q.copy(),
                        self.dq.copy(), np.zeros(12), np.full(4, 100.0), self.tick)

    def serve(self, count: int, reply_to=None) -> None:
        """Answer `count` commands (bounded: returns on a 0.2 s silence)."""
        for _ in range(count):
            try:
                packet, sender = self.sock.recvfrom(2048)
            except socket.timeout:
                return
            self.commands.append(packet)
            self.tick += 1000
            self.sock.sendto(pack_low_state(self.state()), reply_to or sender)

    def close(self) -> None:
        self.sock.close()
