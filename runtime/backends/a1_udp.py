"""The A1 over UDP: unitree_legged_sdk v3.3.x (the last A1 release) low-level protocol, and its safety.

Wire. Commands go out as the SDK's 610-byte LowCmd packet and states come back as its 771-byte
LowState packet: `a1_wire` holds the layout, the int16 scaling and the CRC, checked byte for byte
against golden vectors from the official library. Pure torque control sends q = PosStopF,
dq = VelStopF, Kp = Kd = 0 and mode 0x0A (servo). Motor slots use the SDK's leg order FR, FL, RR, RL
(FR_0 = 0 … RL_2 = 11); the model's is FL, FR, RL, RR — mapped here and nowhere else.

Link. One UDP socket per robot, bound to `local_host:local_port` and `connect()`ed to the robot,
so the kernel drops datagrams from any other address or port. Defaults are the SDK's LOWLEVEL:
local port 8080 → 192.168.123.10:8007; two robots in one process are two backends on two local
ports. A local port already in use is a one-line `LinkError` naming it.

Sender: the period's owner, in C (`a1_link.c`, built on first use): one POSIX thread per
sender group (one robot, or every robot of a pair) that never takes the interpreter's lock.
In Python the same thread cost the controller: it held the GIL ≈ 100 µs a robot each
millisecond and the pair's controller ran 2–3× slower beside it. The thread wakes on an
absolute grid (dt = 1 ms, CLOCK_MONOTONIC = `time.perf_counter`), so the period does not drift
with the work done; a tick that ran late goes out late, once, and grid points less than dt/4
after it are skipped (`missed_ticks`): never a burst. Each grid point it drains and validates
every state that arrived on every robot, checks the timeouts (a latch on one robot of a pair
reaches the others before anything is sent), then sends each robot one LowCmd unless the
controller's command already went out since the last grid point:
  - the controller's latest command while it is fresh (written ≤ `command_timeout` = 5 ms ago);
  - otherwise damping: τ = 0, Kp = 0, Kd = `damping_kd` = 3 N·m·s/rad towards q̇ = 0. So damping
    goes out before the first valid state, whenever the controller has stopped or raised (the
    thread does not depend on it), after `reset_safety()` until the controller writes again,
    always while latched, and as the last packet at `close()`.
`write()` sends its command at once, by the same rule (after draining and checking the state's
age; never while latched, before a state, or once the sender stopped): a state's command waits
for no grid point. Held for the next grid point, the delay from a state to its command was
1–3 ms, and the pair, whose whole-body control tolerates 2 ms but not 3, stamped through the
twin until a calf hit its stop; sent at once it walks (README). The packets then follow the
controller's pace, not the grid's.
`step()` does not sleep: it returns at the sender's next grid point after the last `write`, so
read → compute → write → step runs phase-locked to the grid. It busy-waits (`spin`, the
default) without the GIL: a thread that sleeps lets its CPU halt, and on a virtual machine the
next tick's work then runs on cold caches, measured 4–5× slower (a 1.4 µs C read took 8 µs). A
loop iteration that spans more than one grid point is counted in `overruns`. The sender asks for
SCHED_FIFO (`realtime=True`; needs CAP_SYS_NICE, else it runs as it is: `self.realtime` says
which).

State validation, every packet in arrival order. "Fresh" = valid, tick advanced, received
≤ `timeout` = 15 ms ago; `state_age_s` (and `A1Measurement.age_s`) is the time since the newest
fresh state arrived.
    wrong length or CRC        dropped and counted (`bad_length`, `bad_crc`); latches by age
    levelFlag ≠ 0xff           latch at once. A CRC-valid packet from the robot's own address
                               that names another level says the robot is not (only) executing
                               our low-level commands: no benign cause, so latch and say so
                               rather than drop it (dropped, a persistent one would only latch
                               by age, 15 ms later and with a vaguer reason)
    NaN/inf in q, dq, quaternion, gyro, accelerometer      latch at once
    tick backwards (u32 µs, compared mod 2³², so the wrap after 71.6 min is forward; a robot
      that reboots goes backwards)                         latch at once
    tick unchanged             dropped and counted (`repeated_ticks`): a frozen robot replaying
                               its last packet does not keep the link alive; latches by age
    E-stop: every button of `estop_buttons` (default L2 + B) held on the wireless remote, whose
      bytes the robot forwards in each LowState (wirelessRemote)         latch at once; a reset
                               is refused while they are held. () turns it off
    joint outside its range by more than `joint_margin` = 0.05 rad, |q̇| > 21 rad/s
                               latch at once. The margin: a joint pressed into its stop reads a
                               little past it (MuJoCo's soft limits: 2 mrad); a broken encoder
                               or a calibration error reads far past it
    power Σ|τ_est,i · q̇_i| over the 12 joints > `power_budget` = 1000 W on every packet for
      `power_window` = 10 ms   latch. 1000 W is the SDK's PowerProtect at its highest setting
                               (safety.h: factor 1–10 is 10–100 %, and 100 W trips "with 4 hands
                               shaking" the legs, so 100 % reads as 1000 W; the code is closed):
                               a runaway detector, not a gait limiter, since a gait needing more
                               is past what Unitree's own protection allows. The window lets
                               impact spikes through. Lower it (100–300 W) for a first bring-up.
    no fresh state for `timeout` = 15 ms (silence, bad packets, a frozen tick; from the start
      too)                     latch
15 ms, plus the 1 ms check period and scheduling, keeps the latch within `LATCH_BOUND` = 20 ms of
the fault's onset (the newest fresh state). A packet with a wrong length, CRC or level, a
non-finite value or a tick that does not advance never reaches the controller: `read()` returns
the newest one that passed those checks. A state past a limit (a joint, power, the E-stop) is a
true measurement: it is kept as the newest, and latches.

Latch: damping only until `reset_safety()`, which succeeds only on a fresh, valid, in-limit state
that arrived after the latch (else a one-line LinkError), and never re-sends an earlier command:
the command is dropped at the latch, `write()` while latched is ignored (`ignored_writes`), and
after the reset damping goes out until the controller writes a new one. `latched`,
`latch_reason`, `latched_at` and `fault_at` say what happened (backend time [s], the clock of
`time`: perf_counter − `t0`); only the first cause is kept.

Commands. `write()` refuses, with a one-line `CommandError` (a SafecoopError and a ValueError),
a wrong count, a wrong shape and any non-finite value: a NaN or inf has no nearest safe value and
means the controller is broken. Nothing is stored, so the previous command goes out only until it
is 5 ms old, then damping. Finite torques beyond ±33.5 N·m (the A1 URDF's effort limit, `models/robots/a1.toml`) are
clamped, not refused: a controller saturating at the edge of its envelope is normal, the motor
saturates there anyway, and refusing would drop to damping just when the robot carries the most
load. The C link checks and clamps again where it encodes (`sc_link_write`, int16 fields
clamped before conversion, as `LowCmdCodec.encode_clamped` does), so nothing non-finite or
wrapped can reach the wire.

What cannot be checked here: no A1 is attached to this machine, so the wire format is checked
against the SDK's recorded packets and the link against `MockA1` (a loopback peer, named so: the tests' double, tests/mock_a1.py).
"""

from __future__ import annotations

import atexit
import ctypes
import errno
import functools
import math
import os
import socket
import time
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from safecoop.codegen import build as c_build
from safecoop.models import robot as robot_models
from safecoop.models.errors import SafecoopError
from safecoop.models.world import BASE_PERIOD

from .a1_wire import (IMU, KD_MAX, KP_MAX, LOW_CMD_WIRE, LOW_STATE_WIRE, MOTOR_CMD_WIRE, MOTOR_STATE_WIRE, STATE_SIZE,
                      TAU_MAX, LowCmdCodec, LowStateCodec, WireCrcError, WireLengthError, crc32)
from .base import Backend, Measurement, RobotState
from ..timing import spread

LOWLEVEL = 0xFF
MOTOR_MODE_SERVO = 0x0A
POS_STOP_F = 2.146e9
VEL_STOP_F = 16000.0
DEFAULT_LOCAL_PORT = 8080
DEFAULT_ROBOT = ("192.168.123.10", 8007)

# SDK motor slot k ↔ model joint index; model order FL, FR, RL, RR (hip, thigh, calf)
_SDK_LEGS = ("FR", "FL", "RR", "RL")
A1_TORQUE_LIMITS = robot_models.load("a1").torque_limit_array  # [N m], model order
SDK_TO_MODEL = np.array([3 * robot_models.LEGS.index(leg) + j for leg in _SDK_LEGS for j in range(3)])
_SDK_FOOT_TO_MODEL = np.array([robot_models.LEGS.index(leg) for leg in _SDK_LEGS])
JOINT_NAMES = tuple(f"{leg}_{joint}" for leg in robot_models.LEGS for joint in ("hip", "thigh", "calf"))  # model order
JOINT_LOWER = np.tile([-0.802, -1.05, -2.7], 4)  # [rad], a1_const.h (≈ the URDF's)
JOINT_UPPER = np.tile([0.802, 4.19, -0.916], 4)
VELOCITY_LIMIT = 21.0  # [rad/s], URDF
JOINT_RANGE_MARGIN = 0.05  # [rad] a reading this far past the range is a sensor fault, not a joint at its stop
DAMPING_KD = 3.0  # [N m s/rad] in the damping command
KP_LIMIT = 150.0  # [N m/rad] the largest joint stiffness `write_joints` sends (stand-up uses 60)
KD_LIMIT = 10.0  # [N m s/rad] the largest joint damping it sends
# The wireless remote's 16 buttons, bit by bit: the xKeySwitchUnion at byte 2 of the 40-byte
# wirelessRemote field (unitree_legged_sdk v3.3.1, unitree_joystick.h; bit fields from the least
# significant bit, as GCC lays them out on x86 and ARM)
REMOTE_BUTTONS = ("R1", "L1", "start", "select", "R2", "L2", "F1", "F2", "A", "B", "X", "Y", "up", "right", "down",
                  "left")
REMOTE_BUTTONS_AT = 2  # [byte] in wirelessRemote
ESTOP_BUTTONS = ("L2", "B")  # all pressed → latch: the remote's damping chord in Unitree's own modes

STATE_TIMEOUT = 0.015  # [s] no fresh state for this long → latch
LATCH_BOUND = 0.020  # [s] from a fault's onset to the latch, what the tests hold the link to
COMMAND_TIMEOUT = 0.005  # [s] a command older than this is replaced by damping
POWER_BUDGET = 1000.0  # [W] Σ|τ_est·q̇|
POWER_WINDOW = 0.010  # [s] over budget on every packet for this long → latch
MIN_SPACING = 0.25  # [periods] the least time between two packets: a later grid point is skipped
STEP_TIMEOUT = 0.1  # [s] step() gives up when the sender has not ticked for this long
_PERIOD_LOG = 16384  # send times kept for `period_stats` (16 s at 1 kHz)


class LinkError(SafecoopError):
    """The link cannot be opened or used, or a reset the robot's state does not allow (one line)."""


class CommandError(SafecoopError, ValueError):
    """A malformed command: refused, nothing stored or sent."""


class _TorqueCommand:
    """A LowCmd in pure torque mode (optional damping Kd), preallocated: the packet's constant
    bytes once (the codec's, from its clamped encoder), per command only the motors' τ, K_d and
    q̇ fields (strided views into the packet) and the CRC. It builds the link's damping packet,
    which is also the template the C link (a1_link.c) encodes every command onto, and it is the
    reference that encoder is checked against byte for byte (tests/test_a1_wire.py)."""

    def __init__(self):
        codec = LowCmdCodec()
        cmd = codec.record
        motors = cmd["motorCmd"]
        cmd["levelFlag"] = LOWLEVEL
        motors["mode"][:12] = MOTOR_MODE_SERVO  # slots 12–19 are unused: mode 0
        motors["q"] = POS_STOP_F
        motors["dq"] = VEL_STOP_F
        self._buf = bytearray(codec.encode_clamped().tobytes())
        base, stride = LOW_CMD_WIRE.fields["motorCmd"][1], MOTOR_CMD_WIRE.itemsize

        def view(field, dtype):
            return np.ndarray((20,), dtype, buffer=self._buf, offset=base + MOTOR_CMD_WIRE.fields[field][1],
                              strides=(stride,))

        self._tau, self._kd, self._dq = view("tau", "<i2"), view("Kd", "<i2"), view("dq", "<f4")
        self._crc_at = LOW_CMD_WIRE.fields["crc"][1]

    @staticmethod
    def _int16(x, scale: float, limit: float) -> np.ndarray:
        """The SDK's conversion of an in-range value: through float32, ×scale, truncated."""
        x = np.clip(np.asarray(x, dtype=float), -limit, limit).astype(np.float32)
        return (x.astype(np.float64) * scale).astype(np.int16)

    def packet(self, tau_model: np.ndarray, kd_model: np.ndarray | None = None) -> bytes:
        """The 610-byte packet for finite torques [N m] (clamped to what int16 holds, as
        `encode_clamped` does) and gains (model order)."""
        tau = np.asarray(tau_model, dtype=float)[SDK_TO_MODEL]
        kd = None if kd_model is None else np.asarray(kd_model, dtype=float)[SDK_TO_MODEL]
        if not (np.isfinite(tau).all() and (kd is None or (np.isfinite(kd).all() and kd.min() >= 0))):
            raise ValueError(f"LowCmd refused: torques {tau_model!r} and gains {kd_model!r} must be finite, "
                             "the gains ≥ 0")
        self._tau[:12] = self._int16(tau, 256.0, TAU_MAX)
        if kd is None:
            self._kd[:12], self._dq[:12] = 0, VEL_STOP_F
        else:
            self._kd[:12], self._dq[:12] = self._int16(kd, 16.0, KD_MAX), np.where(kd == 0, VEL_STOP_F, 0.0)
        self._buf[self._crc_at:self._crc_at + 4] = crc32(self._buf).to_bytes(4, "little")
        return bytes(self._buf)


_MODEL_SLOT = np.argsort(SDK_TO_MODEL)  # model joint j is SDK motor slot _MODEL_SLOT[j]


def pack_low_cmd(tau_model: np.ndarray, kd_model: np.ndarray | None = None) -> bytes:
    """A LowCmd packet with torques [N m] (model order) in pure torque mode (optional damping Kd)."""
    return _TorqueCommand().packet(tau_model, kd_model)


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
    level_flag: int = LOWLEVEL
    remote_buttons: int = 0  # the wireless remote's button word (`REMOTE_BUTTONS`)


@dataclass
class A1Measurement(Measurement):
    """A `Measurement` with the link's view of it. `foot_force` [N] stays None: the A1 reports
    raw sensor counts (`foot_force_raw`), whose offset and scale differ per foot and robot, and
    the controllers' contact threshold is in newtons (`locomotion.TOUCH_FORCE`); until a
    calibration exists the controllers use the gait's schedule as contact."""

    age_s: float = 0.0  # time since this state arrived [s]
    tick: int = 0  # the robot's clock [µs]
    foot_force_raw: np.ndarray | None = None  # (4,) model order, the sensors' counts


def _low_state(state: np.ndarray) -> LowState:
    imu, motors = state["imu"], state["motorState"][:12]
    q, dq, tau = np.empty(12), np.empty(12), np.empty(12)
    q[SDK_TO_MODEL], dq[SDK_TO_MODEL], tau[SDK_TO_MODEL] = motors["q"], motors["dq"], motors["tauEst"]
    foot = np.empty(4)
    foot[_SDK_FOOT_TO_MODEL] = state["footForce"]
    return LowState(imu["quaternion"].astype(float), imu["gyroscope"].astype(float),
                    imu["accelerometer"].astype(float), q, dq, tau, foot, int(state["tick"]),
                    int(state["levelFlag"]))


def unpack_low_state(packet: bytes, codec: LowStateCodec | None = None) -> LowState:
    """A 771-byte LowState packet → LowState (model order); ValueError (a1_wire.WireError) on a
    wrong length or CRC."""
    return _low_state((codec or LowStateCodec()).decode(packet))


class StatePacker:
    """The robot's side of the protocol (`MockA1`, the twin, tests): LowState packets packed in C
    (a1_link.c) onto a template holding the constant fields (mode servo, 30 °C), the bytes
    `LowStateCodec` encodes from the same state (tests: tauEst is int16 ×256 and wraps as the
    SDK's does, foot forces are rounded and clamped to int16)."""

    def __init__(self):
        self._lib, self._layout = link_library(), _layout()
        codec = LowStateCodec()
        motors = codec.record["motorState"]
        motors["mode"][:12], motors["temperature"][:12] = MOTOR_MODE_SERVO, 30
        self._template = (ctypes.c_uint8 * STATE_SIZE).from_buffer_copy(codec.encode().tobytes())
        self._out = (ctypes.c_uint8 * STATE_SIZE)()
        self._state = _State()
        self._values = np.frombuffer(self._state, dtype=float, count=_STATE_VALUES)  # a view

    def pack(self, state: LowState) -> bytes:
        v = self._values
        v[0:4], v[4:7], v[7:10] = state.quaternion_wxyz, state.gyroscope, state.accelerometer
        v[10:22], v[22:34], v[34:46], v[46:50] = state.q, state.dq, state.tau_est, state.foot_force
        self._state.tick, self._state.level = state.tick % 2**32, state.level_flag
        self._state.buttons = state.remote_buttons
        self._lib.sc_pack_state(ctypes.byref(self._layout), self._template, ctypes.byref(self._state), self._out)
        return bytes(self._out)


class CommandReader:
    """The robot's side: a LowCmd packet → its motors' (τ [N m], K_p, q [rad], K_d, q̇ [rad/s]) as a
    (5, 12) array in model order, decoded in C (a1_link.c; equal to `LowCmdCodec.decode`, tests).
    WireLengthError / WireCrcError as the codec raises them."""

    def __init__(self):
        self._lib, self._layout = link_library(), _layout()
        self._buffer = (ctypes.c_uint8 * 2048)()
        self._out = np.zeros((5, 12))

    def read(self, packet: bytes) -> np.ndarray:
        n = len(packet)
        if n <= len(self._buffer):
            ctypes.memmove(self._buffer, packet, n)
        code = self._lib.sc_unpack_command(ctypes.byref(self._layout), self._buffer, n,
                                           self._out.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
        if code == 1:
            raise WireLengthError(f"LowCmd packet must be {LOW_CMD_WIRE.itemsize} bytes, got {n}")
        if code == 2:
            raise WireCrcError("LowCmd CRC mismatch")
        return self._out.copy()


def pack_low_state(state: LowState) -> bytes:
    """One LowState packet (a one-off `StatePacker`)."""
    return StatePacker().pack(state)


def _open_socket(local_host: str, local_port: int, robot: tuple[str, int]) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((local_host, local_port))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise LinkError(f"local UDP port {local_port} is already in use (another A1 backend or SDK "
                            "program?): give each robot its own local port") from None
        raise LinkError(f"cannot bind local UDP port {local_port} on {local_host}: {exc.strerror or exc}") from None
    try:
        sock.connect(robot)  # from now on the kernel delivers only the robot's datagrams
    except OSError as exc:
        sock.close()
        raise LinkError(f"cannot reach the robot at {robot[0]}:{robot[1]} from local port {local_port}: "
                        f"{exc.strerror or exc}") from None
    sock.setblocking(False)
    return sock


# -- the compiled link (a1_link.c) ------------------------------------------------------------------

_LINK_SOURCE = Path(__file__).with_name("a1_link.c")
_STATE_VALUES = 50  # doubles of sc_state before its tick: quaternion 4, gyro 3, acc 3, q, dq, τ 12 each, feet 4


class _Layout(ctypes.Structure):
    _fields_ = ([(name, ctypes.c_int32) for name in (
        "cmd_size", "state_size", "cmd_motor_at", "cmd_motor_stride", "cmd_q", "cmd_dq", "cmd_tau", "cmd_kp", "cmd_kd",
        "st_level", "st_imu", "st_gyro", "st_acc", "st_motor_at", "st_motor_stride", "st_q", "st_dq", "st_tau",
        "st_q_raw", "st_dq_raw", "st_foot", "st_tick", "st_buttons")]
        + [("joint_slot", ctypes.c_int32 * 12), ("foot_slot", ctypes.c_int32 * 4),
           ("tau_max", ctypes.c_double), ("kd_max", ctypes.c_double), ("vel_stop", ctypes.c_double),
           ("kp_max", ctypes.c_double), ("pos_stop", ctypes.c_double)])


class _Config(ctypes.Structure):
    _fields_ = [("layout", _Layout), ("t0", ctypes.c_double), ("timeout", ctypes.c_double),
                ("command_timeout", ctypes.c_double), ("power_budget", ctypes.c_double),
                ("power_window", ctypes.c_double), ("joint_lower", ctypes.c_double * 12),
                ("joint_upper", ctypes.c_double * 12), ("range_lower", ctypes.c_double * 12),
                ("range_upper", ctypes.c_double * 12), ("velocity_limit", ctypes.c_double),
                ("torque_limit", ctypes.c_double * 12), ("estop_mask", ctypes.c_int32),
                ("number", ctypes.c_int32), ("robot", ctypes.c_char * 64), ("joint_names", (ctypes.c_char * 16) * 12),
                ("kp_limit", ctypes.c_double), ("kd_limit", ctypes.c_double)]


class _State(ctypes.Structure):
    _fields_ = [("values", ctypes.c_double * _STATE_VALUES), ("tick", ctypes.c_uint32), ("level", ctypes.c_int32),
                ("buttons", ctypes.c_int32)]


_COUNTERS = ("received", "bad_length", "bad_crc", "repeated_ticks", "refused", "sent", "sent_commands",
             "sent_damping", "send_errors", "missed_ticks", "ignored_writes", "ticks", "resets", "overruns",
             "latched_at_packet", "step_tick")
_TIMES = ("latched_at", "fault_at", "fresh_at", "last_write_at", "last_command_sent_at", "grid_start", "power_w")


class _Status(ctypes.Structure):
    _fields_ = ([(name, ctypes.c_int64) for name in _COUNTERS]
                + [(name, ctypes.c_int32) for name in ("latched", "has_state", "closed", "sender_alive")]
                + [(name, ctypes.c_double) for name in _TIMES] + [("reason", ctypes.c_char * 320)])


def _layout() -> _Layout:
    """The wire layout `a1_wire` describes, as the C link reads it."""
    cmd, state = LOW_CMD_WIRE.fields, LOW_STATE_WIRE.fields
    motor_cmd, motor_state = MOTOR_CMD_WIRE.fields, MOTOR_STATE_WIRE.fields
    return _Layout(
        LOW_CMD_WIRE.itemsize, LOW_STATE_WIRE.itemsize, cmd["motorCmd"][1], MOTOR_CMD_WIRE.itemsize,
        *(motor_cmd[name][1] for name in ("q", "dq", "tau", "Kp", "Kd")), state["levelFlag"][1], state["imu"][1],
        IMU.fields["gyroscope"][1], IMU.fields["accelerometer"][1], state["motorState"][1], MOTOR_STATE_WIRE.itemsize,
        *(motor_state[name][1] for name in ("q", "dq", "tauEst", "q_raw", "dq_raw")), state["footForce"][1],
        state["tick"][1], state["wirelessRemote"][1] + REMOTE_BUTTONS_AT,
        (ctypes.c_int32 * 12)(*_MODEL_SLOT), (ctypes.c_int32 * 4)(*np.argsort(_SDK_FOOT_TO_MODEL)),
        TAU_MAX, KD_MAX, VEL_STOP_F, KP_MAX, POS_STOP_F)


@functools.cache
def link_library() -> ctypes.CDLL:
    """The compiled link, built from a1_link.c on first use (LinkError if it cannot be)."""
    try:
        path = c_build.build_source(_LINK_SOURCE, "safecoop_a1_link")
    except c_build.BuildError as exc:
        raise LinkError(str(exc)) from None
    lib = ctypes.CDLL(str(path))
    p, d, i32, u8 = ctypes.c_void_p, ctypes.c_double, ctypes.c_int32, ctypes.POINTER(ctypes.c_uint8)
    dp = ctypes.POINTER(ctypes.c_double)
    for name, res, args in (
            ("sc_crc32", ctypes.c_uint32, [u8, i32]),
            ("sc_encode_command", None, [ctypes.POINTER(_Layout), u8, dp, dp, u8]),
            ("sc_encode_joint_command", None, [ctypes.POINTER(_Layout), u8, dp, dp, dp, dp, dp, u8]),
            ("sc_decode_state", i32, [ctypes.POINTER(_Layout), u8, i32, ctypes.POINTER(_State)]),
            ("sc_pack_state", None, [ctypes.POINTER(_Layout), u8, ctypes.POINTER(_State), u8]),
            ("sc_unpack_command", i32, [ctypes.POINTER(_Layout), u8, i32, dp]),
            ("sc_group_new", p, [d, d, i32, i32]), ("sc_group_start", i32, [p]), ("sc_group_stop", None, [p]),
            ("sc_group_free", None, [p]), ("sc_group_realtime", i32, [p]), ("sc_group_first", i32, [p]),
            ("sc_group_hold", None, [p, d]), ("sc_group_reset", i32, [p, ctypes.c_char_p, i32]),
            ("sc_link_new", p, [p, i32, ctypes.POINTER(_Config), u8]),
            ("sc_link_read", i32, [p, ctypes.POINTER(_State), dp]), ("sc_link_write", i32, [p, dp]),
            ("sc_link_write_joint", i32, [p, dp, dp, dp, dp, dp]),
            ("sc_link_step", i32, [p, d, i32]), ("sc_link_latch", None, [p, ctypes.c_char_p, d]),
            ("sc_link_status", None, [p, ctypes.POINTER(_Status)]),
            ("sc_link_sent_log", i32, [p, dp, dp, i32]), ("sc_link_step_log", i32, [p, dp, i32]),
            ("sc_link_close", None, [p])):
        f = getattr(lib, name)
        f.restype, f.argtypes = res, args
    return lib


def _low_state_of(state: _State) -> LowState:
    v = np.array(state.values)
    return LowState(v[0:4], v[4:7], v[7:10], v[10:22], v[22:34], v[34:46], v[46:50], int(state.tick),
                    int(state.level), int(state.buttons))


def button_mask(buttons) -> int:
    """The remote's button word with `buttons` (names of REMOTE_BUTTONS) pressed; () → 0 (off)."""
    unknown = [b for b in buttons if b not in REMOTE_BUTTONS]
    if unknown or isinstance(buttons, str):
        raise ValueError(f"E-stop buttons must be a tuple of {', '.join(REMOTE_BUTTONS)}; got {buttons!r}")
    return sum(1 << REMOTE_BUTTONS.index(b) for b in set(buttons))


def checked_torques(tau) -> tuple[np.ndarray | None, str | None]:
    """One robot's joint torques as a float (12,) array, or None and why they are malformed."""
    try:
        values = np.array(tau, dtype=float)
    except (TypeError, ValueError):
        return None, f"must be 12 numbers, got {tau!r:.80}"
    if values.shape != (12,):
        return None, f"must have shape (12,), got shape {values.shape}"
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        return None, "must be 12 finite numbers: refused " + ", ".join(f"{JOINT_NAMES[j]}={values[j]}" for j in bad)
    return values, None


class Sender:
    """The period's owner: one C thread (a1_link.c) on an absolute 1 kHz grid that ticks one or
    more links (module doc, "Sender"). A link makes its own unless given one; `A1PairBackend`
    gives its robots one with `shared_latch`, so a latch on any robot latches every robot in the
    same tick. Add every link, then `start()`; `stop()` ends the grid and sends each open link's
    damping last. The C group lives as long as this object (links keep a reference to it; it
    keeps none to them)."""

    def __init__(self, dt: float, realtime: bool = True, shared_latch: bool = False):
        self.dt, self._lib, self.n_links = dt, link_library(), 0
        group = self._lib.sc_group_new(dt, MIN_SPACING, int(realtime), int(shared_latch))
        if not group:
            raise MemoryError("the A1 link's sender group could not be allocated")
        self._group = group
        # at exit, stop (damping goes out last) but never free: threads may still call in
        stop_at_exit = functools.partial(self._lib.sc_group_stop, group)
        atexit.register(stop_at_exit)

        def release(lib=self._lib):
            atexit.unregister(stop_at_exit)
            lib.sc_group_free(group)

        self._free = weakref.finalize(self, release)
        self._free.atexit = False
        self.started = False

    def add(self, config: _Config, fd: int, damping: bytes) -> int:
        """Register a link before `start()`; returns its C handle (its index is `n_links` before)."""
        if self.started:
            raise RuntimeError("add every link before the sender starts")
        packet = (ctypes.c_uint8 * len(damping)).from_buffer_copy(damping)
        handle = self._lib.sc_link_new(self._group, fd, ctypes.byref(config), packet)
        if not handle:
            raise LinkError("the A1 link could not be set up (at most 8 robots per sender, little-endian host)")
        self.n_links += 1
        return handle

    def start(self) -> None:
        err = self._lib.sc_group_start(self._group)
        if err:
            raise LinkError(f"the A1 sender thread could not start: {os.strerror(err)}")
        self.started = True

    def stop(self) -> None:
        self._lib.sc_group_stop(self._group)

    @property
    def realtime(self) -> bool:
        """Whether the sender thread runs under SCHED_FIFO."""
        return bool(self._lib.sc_group_realtime(self._group))

    def first_latched(self) -> int | None:
        """The index (0-based, in the order added) of the first link to latch since the start or the last
        reset, or None."""
        first = self._lib.sc_group_first(self._group)
        return None if first < 0 else first

    def reset(self) -> tuple[int | None, str]:
        """Leave every link's latch if each latched one may (module doc, "Latch"): (None, "") or
        (the index of a link that refused, why) with nothing changed."""
        message = ctypes.create_string_buffer(512)
        refused = self._lib.sc_group_reset(self._group, message, len(message))
        return (None, "") if refused == 0 else (refused - 1, message.value.decode(errors="replace"))

    def hold(self, seconds: float) -> None:
        """Stall the sender for `seconds` (tests: what a preemption does)."""
        self._lib.sc_group_hold(self._group, seconds)


def _status_property(name: str, kind: str):
    def get(self):
        value = getattr(self._status(), name)
        if kind == "time":
            return None if math.isnan(value) else value
        if kind == "index":
            return None if value < 0 else value
        return value

    return property(get)


class A1UdpBackend(Backend):
    """One A1 over the low-level UDP protocol, behind the backend interface (policy: module doc).

    `read()` returns what the A1 measures, an `A1Measurement` (a `Measurement` with `age_s` and
    `tick`), as the MuJoCo backend does. With `estimator`, a callable (LowState) → (base position [m],
    base linear velocity in the base frame [m/s]), it returns a `RobotState` instead. Either way it
    is the newest valid state, never one that failed validation. Times are backend time [s]
    (`time`: perf_counter since construction; `t0` is its origin). Use `close()` or `with`.
    The 1 kHz work runs in C (a1_link.c); counters and the latch are read from it.
    """

    n_robots = 1

    def __init__(self, robot=DEFAULT_ROBOT, local_port: int = DEFAULT_LOCAL_PORT, dt: float = BASE_PERIOD,
                 estimator=None, timeout: float = STATE_TIMEOUT, *, local_host: str = "0.0.0.0",
                 command_timeout: float = COMMAND_TIMEOUT, power_budget: float = POWER_BUDGET,
                 power_window: float = POWER_WINDOW, damping_kd: float = DAMPING_KD, realtime: bool = True,
                 joint_margin: float = JOINT_RANGE_MARGIN, spin: bool = True,
                 estop_buttons: tuple = ESTOP_BUTTONS, number: int = 1, sender: Sender | None = None,
                 kp_limit: float = KP_LIMIT, kd_limit: float = KD_LIMIT):
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt!r}")
        if not joint_margin >= 0:
            raise ValueError(f"joint_margin must be ≥ 0 rad, got {joint_margin!r}")
        for name, value in (("kp_limit", kp_limit), ("kd_limit", kd_limit)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite gain ≥ 0, got {value!r}")
        self.robot = (str(robot[0]), int(robot[1]))
        self.dt, self.estimator, self.timeout, self.command_timeout = dt, estimator, timeout, command_timeout
        self.power_budget, self.power_window, self.number, self.spin = power_budget, power_window, number, spin
        damping = _TorqueCommand().packet(np.zeros(12), np.full(12, damping_kd))  # also every command's template
        self._lib = link_library()
        self.sock = _open_socket(local_host, local_port, self.robot)
        self.t0 = time.perf_counter()
        config = _Config(layout=_layout(), t0=self.t0, timeout=timeout, command_timeout=command_timeout,
                         power_budget=power_budget, power_window=power_window, velocity_limit=VELOCITY_LIMIT,
                         number=number, robot=f"{self.robot[0]}:{self.robot[1]}".encode()[:63])
        config.joint_lower[:], config.joint_upper[:] = JOINT_LOWER - joint_margin, JOINT_UPPER + joint_margin
        config.range_lower[:], config.range_upper[:] = JOINT_LOWER, JOINT_UPPER
        config.torque_limit[:] = A1_TORQUE_LIMITS
        for j, name in enumerate(JOINT_NAMES):
            config.joint_names[j].value = name.encode()
        config.estop_mask = button_mask(estop_buttons)
        config.kp_limit, config.kd_limit = min(kp_limit, KP_MAX), min(kd_limit, KD_MAX)
        self.kp_limit, self.kd_limit = config.kp_limit, config.kd_limit
        self._targets = np.zeros((5, 12))  # write_joints' tau, q, dq, kp, kd
        self._own_sender = sender is None
        self._sender = sender or Sender(dt, realtime)
        try:
            self._link = self._sender.add(config, self.sock.fileno(), damping)
        except BaseException:
            self.sock.close()
            raise
        self._state, self._age, self._stat = _State(), ctypes.c_double(), _Status()
        self._log = (np.empty(_PERIOD_LOG), np.empty(_PERIOD_LOG))
        self._closed = False
        if self._own_sender:
            try:
                self._sender.start()
            except BaseException:
                self.sock.close()
                raise

    @property
    def realtime(self) -> bool:
        """Whether the sender thread runs under SCHED_FIFO."""
        return self._sender.realtime

    def _status(self) -> _Status:
        self._lib.sc_link_status(self._link, ctypes.byref(self._stat))
        return self._stat

    # counters (module doc) and times [s] of backend time, None before they happen
    received, bad_length, bad_crc, repeated_ticks, refused, sent, sent_commands, sent_damping, send_errors, \
        missed_ticks, ignored_writes, resets, overruns = (
            _status_property(name, "count") for name in _COUNTERS[:11] + _COUNTERS[12:14])
    ticks = _status_property("ticks", "count")  # sender ticks done (one packet each)
    latched_at_packet = _status_property("latched_at_packet", "index")  # `sent` at the latch: later packets damp
    step_tick = _status_property("step_tick", "index")  # the sender tick the last step() returned on
    latched_at, fault_at, last_write_at, last_command_sent_at, grid_start = (
        _status_property(name, "time") for name in ("latched_at", "fault_at", "last_write_at",
                                                    "last_command_sent_at", "grid_start"))
    fresh_at = _status_property("fresh_at", "time")  # when the newest fresh state arrived
    power_w = _status_property("power_w", "count")  # [W] Σ|τ_est·q̇| of the newest fresh state

    @property
    def latched(self) -> bool:
        return bool(self._status().latched)

    @property
    def latch_reason(self) -> str | None:
        status = self._status()
        return status.reason.decode(errors="replace") if status.latched else None

    def latch(self, reason: str, fault_at: float | None = None) -> None:
        """Latch from outside (a controller's fault): damping from the next tick, and on every
        robot of a shared sender. `fault_at`: the fault's onset, perf_counter [s] (default now)."""
        text = reason.encode()[:300].decode(errors="ignore").encode()  # ≤ 300 bytes, whole characters
        self._lib.sc_link_latch(self._link, text, math.nan if fault_at is None else fault_at)

    @property
    def safety(self) -> dict:
        """`latched`, `reason`, `fault_at`, `latched_at` (backend time [s]) and `latched_after_ms`
        = latched_at − fault_at, as `A1PairBackend.safety` reports them."""
        s = self._status()
        if not s.latched:
            return {"latched": False, "reason": None, "fault_at": None, "latched_at": None, "latched_after_ms": None}
        return {"latched": True, "reason": s.reason.decode(errors="replace"), "fault_at": s.fault_at, "latched_at": s.latched_at,
                "latched_after_ms": (s.latched_at - s.fault_at) * 1e3}

    # -- Backend ---------------------------------------------------------------------------------
    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    @property
    def state_age_s(self) -> float:
        """Time since the newest fresh (valid, advancing) state arrived [s]; inf before the first."""
        fresh = self.fresh_at
        return float("inf") if fresh is None else self.time - fresh

    @property
    def clock_ticks(self) -> int:
        """Grid points passed (sent or missed): the robot's time in ticks, the pace of a real-time
        loop (`loop.run`)."""
        s = self._status()
        return s.ticks + s.missed_ticks

    @property
    def last(self) -> LowState | None:
        """The newest fresh state (the socket drained first), or None before the first."""
        none = self._lib.sc_link_read(self._link, ctypes.byref(self._state), ctypes.byref(self._age))
        return None if none else _low_state_of(self._state)

    def _check_open(self) -> None:
        if self._closed:
            raise LinkError(f"the A1 link to {self.robot[0]}:{self.robot[1]} is closed")

    def read(self) -> list:
        self._check_open()
        if self._lib.sc_link_read(self._link, ctypes.byref(self._state), ctypes.byref(self._age)):
            raise SafecoopError(f"no LowState received from {self.robot[0]}:{self.robot[1]} yet")
        s, age = _low_state_of(self._state), self._age.value
        w, x, y, z = s.quaternion_wxyz
        if self.estimator is None:
            return [A1Measurement(joint_q=s.q, joint_v=s.dq, quaternion_xyzw=np.array([x, y, z, w]),
                                  gyro=s.gyroscope, accelerometer=s.accelerometer, foot_force_raw=s.foot_force,
                                  age_s=age, tick=s.tick)]
        position, velocity = self.estimator(s)
        q = np.concatenate([position, [x, y, z, w], s.q])
        v = np.concatenate([velocity, s.gyroscope, s.dq])
        return [RobotState(q, v)]

    def write(self, torques: list[np.ndarray]) -> None:
        """Joint torques [N m], model order, as [array of 12]: clamped to ±TORQUE_LIMIT and sent at
        once (module doc, "Sender"). Malformed → CommandError; ignored (counted) while latched;
        LinkError once closed."""
        if isinstance(torques, np.ndarray) and torques.shape == (12,):
            raise CommandError("torques must be a list of one (12,) array (one robot): wrap the array in a list")
        try:
            count = len(torques)
        except TypeError:
            raise CommandError("torques must be a list of one (12,) array (one robot), "
                               f"got {type(torques).__name__}") from None
        if count != self.n_robots:
            raise CommandError(f"torques must be a list of one (12,) array (one robot), got {count} entries")
        tau, problem = checked_torques(torques[0])
        if problem:
            raise CommandError(f"torques[0] {problem} (nothing sent)")
        self._write(tau)

    def _write(self, tau: np.ndarray) -> None:
        """`write` of torques `checked_torques` accepted: a float (12,) array. The C link refuses
        non-finite values itself and clamps to the joints' limits (a1_link.c, sc_link_write)."""
        self._check_open()
        tau = np.ascontiguousarray(tau, dtype=float)
        if tau.shape != (12,):
            raise CommandError(f"torques must have shape (12,), got {tau.shape} (nothing sent)")
        if self._lib.sc_link_write(self._link, tau.ctypes.data_as(ctypes.POINTER(ctypes.c_double))) == 2:
            raise CommandError(f"torques must be 12 finite numbers, got {tau!r} (nothing sent)")

    def write_joints(self, q, kp, kd, dq=None, tau=None) -> None:
        """Joint targets for the motors' own PD, model order: each motor applies
        τ = tau + kp (q − q_m) + kd (dq − dq_m) at its own rate, so the stiffness does not wait for
        the link (stand-up and sit-down, `posture`). q [rad], kp [N m/rad], kd [N m s/rad] (scalars
        or 12 values), dq [rad/s] and tau [N m] default to 0. Sent at once by `write`'s rule. Before
        it goes out the C link clamps q to the joint's range, and towards the newest measured
        angle so that the torque at that state stays within the joint's limit (a1_link.c,
        sc_link_write_joint). Gains above `kp_limit`, `kd_limit`, a negative gain or a non-finite
        value: CommandError, nothing sent; ignored (counted) while latched."""
        t = self._targets
        for row, (name, value, default) in enumerate((("tau", tau, 0.0), ("q", q, None), ("dq", dq, 0.0),
                                                      ("kp", kp, None), ("kd", kd, None))):
            value = default if value is None else value
            try:
                t[row] = value
            except (TypeError, ValueError):
                raise CommandError(f"write_joints {name} must be a number or 12 numbers, got {value!r} "
                                   "(nothing sent)") from None
            if not np.isfinite(t[row]).all():
                raise CommandError(f"write_joints {name} must be finite, got {value!r} (nothing sent)")
        for row, name, limit, unit in ((3, "kp", self.kp_limit, "N m/rad"), (4, "kd", self.kd_limit, "N m s/rad")):
            if t[row].min() < 0 or t[row].max() > limit:
                raise CommandError(f"write_joints {name} = {t[row].min():g}…{t[row].max():g} is not allowed: "
                                   f"0 … {limit:g} {unit} (nothing sent)")
        self._check_open()
        doubles = ctypes.POINTER(ctypes.c_double)
        result = self._lib.sc_link_write_joint(self._link, *(row.ctypes.data_as(doubles) for row in t))
        if result == 3:
            raise LinkError(f"no state from {self.robot[0]}:{self.robot[1]} yet: joint targets need one "
                            "(wait_for_state first)")

    def step(self) -> None:
        """Return at the sender's next grid point after the last write (no sleep: the sender's
        grid is the period; the command went out at its write)."""
        result = self._lib.sc_link_step(self._link, STEP_TIMEOUT, int(self.spin))
        if result == 1:
            raise LinkError(f"the A1 link to {self.robot[0]}:{self.robot[1]} is closed")
        if result == 2:
            raise LinkError(f"the A1 sender thread has not ticked for {STEP_TIMEOUT * 1e3:.0f} ms")

    def reset_safety(self) -> None:
        """Leave the latch, only on a fresh, valid, in-limit state that arrived after it; otherwise
        LinkError. Damping goes out until the controller writes a new command. On a shared sender
        every robot is reset, or none."""
        refused, why = self._sender.reset()
        if refused is not None:
            raise LinkError(why)

    def wait_for_state(self, timeout: float = 2.0) -> None:
        """Return once the link holds a valid state: the robot (or the twin) answered. A latch for
        a slow start (no state within the link's timeout of its start, e.g. the twin's process still
        busy; before a state only damping goes out) is left by the link's own reset rule, once a
        fresh, valid, in-limit state allows it. Any other latch stays."""
        give_up = time.perf_counter() + timeout
        while self.last is None:
            if time.perf_counter() > give_up:
                raise SafecoopError(f"no LowState from {self.robot[0]}:{self.robot[1]} within {timeout:.0f} s")
            time.sleep(0.001)
        while self.latched and self.latch_reason.startswith("no valid LowState from") \
                and "of the start" in self.latch_reason:
            try:
                self.reset_safety()
            except LinkError:
                if time.perf_counter() > give_up:
                    raise
                time.sleep(0.002)

    @property
    def time(self) -> float:
        return time.perf_counter() - self.t0

    def _sent_log(self) -> tuple[np.ndarray, np.ndarray]:
        """(perf_counter time [s], lateness after its grid point [s]) of the last ≤ 16384 packets, in order."""
        times, late = self._log
        n = self._lib.sc_link_sent_log(self._link, times.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
                                       late.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), _PERIOD_LOG)
        order = np.argsort(times[:n])
        return times[:n][order], late[:n][order]

    def loop_period_stats(self) -> dict:
        """The control loop's period [ms] over its last ≤ 16384 iterations: the intervals between
        step() returns (median, p99, max). Each iteration starts there, so this is the period the
        controller runs at; `period_stats` is the packets'."""
        times = self._log[0]
        n = self._lib.sc_link_step_log(self._link, times.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), _PERIOD_LOG)
        return {"iterations": int(n), **spread(np.diff(np.sort(times[:n])) * 1e3, "_ms")}

    def sent_times(self) -> np.ndarray:
        """perf_counter times [s] of the last ≤ 16384 packets, in order."""
        return self._sent_log()[0]

    def period_stats(self) -> dict:
        """The sender over its last ≤ 16384 packets [ms]: the period (median, p99, max), how late
        after its grid point a packet went out (median, p99), and the grid points it missed."""
        times, late = self._sent_log()
        periods = np.diff(times) * 1e3
        lateness = {} if periods.size == 0 else {"late_median_ms": float(np.median(late * 1e3)),
                                                 "late_p99_ms": float(np.percentile(late * 1e3, 99))}
        return {"packets": int(times.size), **spread(periods, "_ms"), **lateness, "missed_ticks": self.missed_ticks}

    def close(self) -> None:
        """Stop sending (the last packet is damping) and release the socket."""
        if self._closed:
            return
        self._closed = True
        if self._own_sender:
            self._sender.stop()  # its last packet: damping
        self._lib.sc_link_close(self._link)  # damping now if a shared sender still runs
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
