"""`MockA1`: a loopback stand-in for an A1 on its UDP wire, the test double of the link's tests
(`tests/test_a1_udp.py`, `tests/test_a1_pair.py`); the real A1 cannot be attached here."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from safecoop.runtime.backends.a1_udp import ESTOP_BUTTONS, LowState, StatePacker, button_mask
from safecoop.runtime.backends.a1_wire import LowCmdCodec


class MockA1:
    """A loopback stand-in for the robot (the real A1 cannot be attached here): answers every
    valid 610-byte LowCmd with a 771-byte LowState of the joints it is set to, as the A1 does, and
    counts the commands it had to reject (wrong length or CRC) in `bad_commands`.

    `start()` serves in a thread until `close()`; `serve(count)` answers synchronously.
    `inject(fault, count=None)` makes the next `count` replies (None: all, until `inject(None)`)
    faulty; `fault_sent_at` is the perf_counter time the first faulty one went out (or would have,
    for "silent"). Faults: "silent" (no reply), "freeze" (the last good packet again, same tick),
    "backwards" (the tick steps back 1 s and goes on from there, as after a reboot), "bad_crc",
    "short" (one byte short), "level" (levelFlag 0x00), "nan:<field>" (q, dq, quaternion,
    gyroscope or accelerometer; valid CRC), "power" (τ_est 20 N·m and q̇ 10 rad/s on every joint:
    2400 W), "other_port" (valid replies, sent from another local port), "estop" (the remote's
    E-stop buttons held)."""

    FAULTS = ("silent", "freeze", "backwards", "bad_crc", "short", "level", "power", "other_port", "estop")
    NAN_FIELDS = ("q", "dq", "quaternion", "gyroscope", "accelerometer")

    def __init__(self, host: str = "127.0.0.1"):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.settimeout(0.2)
        self.q = np.tile([0.0, 0.9, -1.8], 4)
        self.dq = np.zeros(12)
        self.tau_est = np.zeros(12)
        self.commands: list[bytes] = []
        self.received_at: list[float] = []  # perf_counter per command
        self.bad_commands = 0
        self.tick = 0
        self.fault: str | None = None
        self.fault_left: int | None = None
        self.fault_sent_at: float | None = None
        self._last_good = b""
        self._other: socket.socket | None = None
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cmd_codec, self._packer = LowCmdCodec(), StatePacker()

    @property
    def address(self):
        return self.sock.getsockname()

    def state(self) -> LowState:
        return LowState(np.array([1.0, 0, 0, 0]), np.zeros(3), np.array([0, 0, 9.81]), self.q.copy(),
                        self.dq.copy(), self.tau_est.copy(), np.full(4, 100.0), self.tick)

    def inject(self, fault: str | None, count: int | None = None) -> None:
        if fault is not None and fault not in self.FAULTS and fault.removeprefix("nan:") not in self.NAN_FIELDS:
            raise ValueError(f"unknown fault {fault!r}: one of {self.FAULTS} or nan:<{'|'.join(self.NAN_FIELDS)}>")
        with self._lock:
            self.fault, self.fault_left, self.fault_sent_at = fault, count, None

    def start(self) -> MockA1:
        self.sock.settimeout(0.05)
        self._thread = threading.Thread(target=self._serve_forever, daemon=True, name="mock-a1")
        self._thread.start()
        return self

    def _serve_forever(self) -> None:
        while not self._stop.is_set():
            try:
                packet, sender = self.sock.recvfrom(2048)
            except socket.timeout:
                continue
            except OSError:
                return
            self._handle(packet, sender)

    def serve(self, count: int, reply_to=None) -> None:
        """Answer `count` commands (bounded: returns on a 0.2 s silence)."""
        for _ in range(count):
            try:
                packet, sender = self.sock.recvfrom(2048)
            except socket.timeout:
                return
            self._handle(packet, reply_to or sender)

    def _handle(self, packet: bytes, sender) -> None:
        self.received_at.append(time.perf_counter())
        self.commands.append(packet)
        try:
            self._cmd_codec.decode(packet)
        except ValueError:
            self.bad_commands += 1
            return
        with self._lock:
            fault = self.fault
            if fault is not None and self.fault_left is not None:
                self.fault_left -= 1
                if self.fault_left <= 0:
                    self.fault, self.fault_left = None, None
            if fault is not None and self.fault_sent_at is None:
                self.fault_sent_at = time.perf_counter()
        if fault == "silent":
            return
        if fault == "freeze" and self._last_good:
            self.sock.sendto(self._last_good, sender)
            return
        self.tick = (self.tick + (-1_000_000 if fault == "backwards" else 1000)) % 2**32
        state = self.state()
        if fault == "level":
            state.level_flag = 0x00
        elif fault == "power":
            state.tau_est, state.dq = np.full(12, 20.0), np.full(12, 10.0)
        elif fault == "estop":
            state.remote_buttons = button_mask(ESTOP_BUTTONS)
        elif fault is not None and fault.startswith("nan:"):
            field = {"quaternion": "quaternion_wxyz"}.get(fault[4:], fault[4:])
            values = np.array(getattr(state, field), dtype=float)
            values[0] = np.nan
            setattr(state, field, values)
        reply = self._packer.pack(state)
        if fault == "bad_crc":
            reply = reply[:-1] + bytes([reply[-1] ^ 0x01])
        elif fault == "short":
            reply = reply[:-1]
        elif fault is None:
            self._last_good = reply
        if fault == "other_port":
            if self._other is None:
                self._other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._other.bind((self.address[0], 0))
            self._other.sendto(reply, sender)
            return
        self.sock.sendto(reply, sender)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        self.sock.close()
        if self._other is not None:
            self._other.close()
