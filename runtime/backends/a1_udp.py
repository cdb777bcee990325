"""The A1 over UDP: unitree_legged_sdk v3.3.x (the last A1 release) low-level protocol.

Commands go out as the SDK's 610-byte LowCmd packet and states come back as its 771-byte LowState
packet: `a1_wire` holds the layout, the int16 scaling and the CRC, checked byte for byte against
golden vectors from the official library. Commands are encoded through its clamping path
(`LowCmdCodec.encode_clamped`), so no value can wrap on the wire. Pure torque control sends
q = PosStopF, dq = VelStopF, Kp = Kd = 0 and mode 0x0A (servo). Motor slots use the SDK's leg
order FR, FL, RR, RL (FR_0 = 0 … RL_2 = 11); the model's is FL, FR, RL, RR — mapped here and
nowhere else. Default endpoints: local port 8080 → 192.168.123.10:8007.

Safety is safecoop's own (the SDK's PowerProtect/PositionProtect are closed source): torques are
clipped to ±33.5 N·m, and a joint outside the URDF's range, a joint rate above 21 rad/s, a bad
or missing state for longer than `timeout` latch a damping mode (τ = −K_d q̇, sent as Kd) until
`reset_safety()`.

What cannot be checked here: no A1 is attached to this machine, so the wire format is checked
against the SDK's recorded packets, and the protocol against `MockA1` (a loopback peer, named
so) only.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass

import numpy as np

from safecoop.models import a1
from safecoop.models.errors import SafecoopError

from .a1_wire import LowCmdCodec, LowStateCodec
from .base import Backend, RobotState

LOWLEVEL = 0xFF
MOTOR_MODE_SERVO = 0x0A
POS_STOP_F = 2.146e9
VEL_STOP_F = 16000.0
DEFAULT_LOCAL_PORT = 8080
DEFAULT_ROBOT = ("192.168.123.10", 8007)

# SDK motor slot k ↔ model joint index; model order FL, FR, RL, RR (hip, thigh, calf)
_SDK_LEGS = ("FR", "FL", "RR", "RL")
SDK_TO_MODEL = np.array([3 * a1.LEGS.index(leg) + j for leg in _SDK_LEGS for j in range(3)])
_SDK_FOOT_TO_MODEL = np.array([a1.LEGS.index(leg) for leg in _SDK_LEGS])
JOINT_LOWER = np.tile([-0.802, -1.05, -2.7], 4)  # [rad], a1_const.h (≈ the URDF's)
JOINT_UPPER = np.tile([0.802, 4.19, -0.916], 4)
VELOCITY_LIMIT = 21.0  # [rad/s], URDF
DAMPING_KD = 3.0  # [N m s/rad] in the safety damping mode


class _TorqueCommand:
    """A LowCmd in pure torque mode (optional damping Kd), preallocated: only τ, Kd and dq change."""

    def __init__(self):
        self.codec = LowCmdCodec()
        cmd = self.codec.record
        motors = cmd["motorCmd"]
        cmd["levelFlag"] = LOWLEVEL
        motors["mode"][:12] = MOTOR_MODE_SERVO  # slots 12–19 are unused: mode 0
        motors["q"] = POS_STOP_F
        motors["dq"] = VEL_STOP_F
        self._tau, self._kd, self._dq = motors["tau"], motors["Kd"], motors["dq"]

    def packet(self, tau_model: np.ndarray, kd_model: np.ndarray | None = None) -> np.ndarray:
        """The 610-byte packet (the codec's buffer, valid until the next call)."""
        self._tau[:12] = np.asarray(tau_model, dtype=float)[SDK_TO_MODEL]
        if kd_model is None:
            self._kd[:12], self._dq[:12] = 0.0, VEL_STOP_F
        else:
            kd = np.asarray(kd_model, dtype=float)[SDK_TO_MODEL]
            self._kd[:12], self._dq[:12] = kd, np.where(kd == 0, VEL_STOP_F, 0.0)  # damp towards dq = 0
        return self.codec.encode_clamped()


def pack_low_cmd(tau_model: np.ndarray, kd_model: np.ndarray | None = None) -> bytes:
    """A LowCmd packet with torques [N m] (model order) in pure torque mode (optional damping Kd)."""
    return _TorqueCommand().packet(tau_model, kd_model).tobytes()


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


def unpack_low_state(packet: bytes, codec: LowStateCodec | None = None) -> LowState:
    """A 771-byte LowState packet → LowState (model order); ValueError (a1_wire.WireError) on a
    wrong length or CRC."""
    state = (codec or LowStateCodec()).decode(packet)
    imu, motors = state["imu"], state["motorState"][:12]
    q, dq, tau = np.empty(12), np.empty(12), np.empty(12)
    q[SDK_TO_MODEL], dq[SDK_TO_MODEL], tau[SDK_TO_MODEL] = motors["q"], motors["dq"], motors["tauEst"]
    foot = np.empty(4)
    foot[_SDK_FOOT_TO_MODEL] = state["footForce"]
    return LowState(imu["quaternion"].astype(float), imu["gyroscope"].astype(float),
                    imu["accelerometer"].astype(float), q, dq, tau, foot, int(state["tick"]))


def pack_low_state(state: LowState, codec: LowStateCodec | None = None) -> bytes:
    """For `MockA1` and tests: the robot's side of the protocol (tauEst is int16 /256 on the wire)."""
    codec = codec or LowStateCodec()
    record = codec.record
    record[...] = np.zeros((), record.dtype)
    record["levelFlag"] = LOWLEVEL
    imu = record["imu"]
    imu["quaternion"], imu["gyroscope"], imu["accelerometer"] = \
        state.quaternion_wxyz, state.gyroscope, state.accelerometer
    motors = record["motorState"]
    motors["mode"][:12], motors["temperature"][:12] = MOTOR_MODE_SERVO, 30
    q, dq = np.asarray(state.q)[SDK_TO_MODEL], np.asarray(state.dq)[SDK_TO_MODEL]
    motors["q"][:12], motors["dq"][:12], motors["q_raw"][:12], motors["dq_raw"][:12] = q, dq, q, dq
    motors["tauEst"][:12] = np.asarray(state.tau_est)[SDK_TO_MODEL]
    record["footForce"] = np.clip(np.rint(np.asarray(state.foot_force)[_SDK_FOOT_TO_MODEL]), -32768, 32767)
    record["tick"] = state.tick
    return codec.encode().tobytes()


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
        self._command = _TorqueCommand()
        self._state_codec = LowStateCodec()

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
                self.last = unpack_low_state(packet, self._state_codec)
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
        if len(torques) != self.n_robots:
            raise ValueError(f"torques must be a list of one (12,) array (one robot), got {len(torques)} entries")
        tau = np.asarray(torques[0], dtype=float)
        if tau.shape != (12,) or not np.all(np.isfinite(tau)):
            raise ValueError(f"torques must be 12 finite numbers, got {tau!r}")
        self._tau = np.clip(tau, -a1.TORQUE_LIMIT, a1.TORQUE_LIMIT)

    def step(self) -> None:
        """Send the command (or the damping command once safety tripped), then wait out dt."""
        self._receive()
        self._check_safety()
        if self.safety_tripped:
            packet = self._command.packet(np.zeros(12), np.full(12, DAMPING_KD))
        else:
            packet = self._command.packet(self._tau)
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
    valid 610-byte LowCmd with a 771-byte LowState of the joints it is set to, and counts the
    commands it had to reject (wrong length or CRC) in `bad_commands`."""

    def __init__(self, host: str = "127.0.0.1"):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.settimeout(0.2)
        self.q = np.tile([0.0, 0.9, -1.8], 4)
        self.dq = np.zeros(12)
        self.commands: list[bytes] = []
        self.bad_commands = 0
        self.tick = 0
        self._cmd_codec, self._state_codec = LowCmdCodec(), LowStateCodec()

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
            try:
                self._cmd_codec.decode(packet)
            except ValueError:
                self.bad_commands += 1
                continue
            self.tick += 1000
            self.sock.sendto(pack_low_state(self.state(), self._state_codec), reply_to or sender)

    def close(self) -> None:
        self.sock.close()
