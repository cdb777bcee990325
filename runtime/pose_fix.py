"""External pose fixes (motion capture, a localization stack) fused into a robot's leg filter.

Leg odometry cannot bound the position error: the Kalman filter (`estimation`) integrates
the legs, and its horizontal position is unobservable from them. A lab closes that loop with
motion capture. Each fix is z = p(t_s) + ν, the base position [m] at its stamp t_s [s], with
ν ~ N(0, σ² I₃) (σ from the fix or `PoseFixes.sigma`).

Delayed fixes. A fix arrives at t ≥ t_s (the capture system's latency plus the network's).
The filter's state is at t; the base moved by Δ = p(t) − p(t_s) in between, which the filter's
own estimate knows far better than the fix's noise over the ≤ 0.5 s kept (the legs drift
≈ 1 mm/s). So the fix is moved forward by the estimated motion, z' = z + p̂(t) − p̂(t_s) (p̂
of a ring of the filter's positions, one per tick), and applied as a measurement of the present
position: y = z' − p̂(t), H = [I₃ 0 …], S = H P Hᵀ + σ² I, K = P Hᵀ S⁻¹,

    x⁺ = x + K y,     P⁺ = (I − K H) P (I − K H)ᵀ + K σ² Kᵀ      (Joseph form: P stays PSD).

The error of p̂(t) − p̂(t_s) is neglected (it is the odometry's drift over the delay, ≈ 10 µm
at 10 ms), and so is its correlation with P: the standard "latency compensation by state
difference" (Bar-Shalom, *Update with out-of-sequence measurements*, the 1-step-lag limit).

What is refused, counted by reason and never fused (nothing here raises on a bad fix):
`malformed` (a datagram of the wrong length or magic, `decode`), `non_finite`, `invalid` (σ ≤ 0,
a quaternion not of unit norm within 1e-3), `unknown_robot`, `future` (stamp more than FUTURE_TOLERANCE_S ahead of now), `stale` (older
than MAX_AGE_S, beyond the ring), `out_of_order` (not newer than the last fix fused for that
robot), `gated` (an innovation with yᵀS⁻¹y > GATE, χ²(3) at 99.9 %: an outlier, or a fix of
another body). A feed that stops only lets the covariance, and the planner's margin, grow.

The quaternion of a fix is checked (finite, unit within 1e-3) but not fused: the filter takes
its attitude from the IMU (no attitude state), whose yaw does not drift in simulation.

Datagram (UDP, little-endian, 72 or 88 bytes):

    offset  type      field
    0       4 bytes   magic b"SCPF"
    4       u8        version (1)
    5       u8        robot (1-based)
    6       u8        flags: bit 0 = a covariance follows
    7       u8        reserved (0)
    8       f64       stamp [s]: the sender's clock, seconds since the UNIX epoch (time.time())
    16      3 × f64   position x, y, z [m], world frame
    40      4 × f64   quaternion w, x, y, z (world ← trunk)
    72      2 × f64   (if flag 0) σ_position [m], σ_yaw [rad]

`UdpPoseFeed` converts stamps to run time with the wall clock at the run's start (the sender
and this machine share a clock, e.g. by NTP/PTP on a lab network).
"""

from __future__ import annotations

import math
import socket
import struct
import time
from dataclasses import dataclass, field

import numpy as np

from safecoop.models.errors import InputError

MAGIC, VERSION = b"SCPF", 1
_HEAD = struct.Struct("<4sBBBBd3d4d")  # 72 bytes
_COVARIANCE = struct.Struct("<2d")  # 16 bytes
MAX_AGE_S = 0.5  # [s] fixes older than this are stale (and beyond the ring of past positions)
FUTURE_TOLERANCE_S = 0.005  # [s] clock jitter allowed before a stamp counts as the future
GATE = 16.27  # χ²(3) at 99.9 %
REASONS = ("malformed", "non_finite", "invalid", "unknown_robot", "future", "stale", "out_of_order", "gated")


@dataclass(frozen=True)
class PoseFix:
    robot: int  # 1-based
    stamp: float  # [s] run time of the measurement
    position: tuple  # (x, y, z) [m]
    quaternion_wxyz: tuple = (1.0, 0.0, 0.0, 0.0)
    sigma: float | None = None  # [m] position noise; None: the fusion's default


def encode(robot: int, stamp: float, position, quaternion_wxyz=(1.0, 0.0, 0.0, 0.0),
           sigma: float | None = None, sigma_yaw: float = 0.0) -> bytes:
    """The datagram of one fix (module docstring); `stamp` in the sender's clock [s]."""
    head = _HEAD.pack(MAGIC, VERSION, robot, 1 if sigma is not None else 0, 0, stamp, *position, *quaternion_wxyz)
    return head + (_COVARIANCE.pack(sigma, sigma_yaw) if sigma is not None else b"")


def decode(data: bytes, clock_offset: float = 0.0) -> PoseFix | None:
    """The fix in a datagram, its stamp minus `clock_offset` [s]; None if malformed."""
    if len(data) not in (_HEAD.size, _HEAD.size + _COVARIANCE.size):
        return None
    magic, version, robot, flags, _, stamp, *rest = _HEAD.unpack_from(data)
    if magic != MAGIC or version != VERSION or bool(flags & 1) != (len(data) > _HEAD.size):
        return None
    sigma = _COVARIANCE.unpack_from(data, _HEAD.size)[0] if flags & 1 else None
    return PoseFix(robot, stamp - clock_offset, tuple(rest[0:3]), tuple(rest[3:7]), sigma)


@dataclass
class FixCounts:
    used: int = 0
    rejected: dict = field(default_factory=lambda: dict.fromkeys(REASONS, 0))

    def as_dict(self) -> dict:
        return {"used": self.used, "rejected": dict(self.rejected), "rejected_total": sum(self.rejected.values())}


class PoseFixes:
    """Pose fixes for a team's leg filters (`estimation.LegKalmanFilter`, one per robot):
    `record(t)` every tick after the filters' update (the ring of past positions), `fuse(t,
    fixes)` with whatever arrived; `sigma` [m] for fixes that carry none."""

    def __init__(self, filters: list, dt: float, sigma: float = 0.002):
        if not (math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"pose fixes: sigma must be a positive number of metres, got {sigma}")
        self.filters, self.dt, self.sigma = filters, float(dt), float(sigma)
        self._ring_len = int(math.ceil(MAX_AGE_S / dt)) + 2
        self._ring = np.zeros((len(filters), self._ring_len, 3))
        self._ring_t = np.full(self._ring_len, -math.inf)
        self._head = -1  # the ring's newest slot
        self._last_stamp = [-math.inf] * len(filters)
        self.counts = FixCounts()
        self.innovations: list = []  # (t, robot, ‖y‖) of every fix used [s, -, m]

    def record(self, t: float) -> None:
        """Keep each filter's position at t (after its update)."""
        self._head = (self._head + 1) % self._ring_len
        self._ring_t[self._head] = t
        for i, f in enumerate(self.filters):
            self._ring[i, self._head] = f.x[0:3]

    def _past_position(self, robot: int, stamp: float) -> np.ndarray | None:
        """p̂(t_s): the ring's slot nearest to the stamp, None if the ring does not reach it."""
        k = int(np.argmin(np.abs(self._ring_t - stamp)))
        if abs(self._ring_t[k] - stamp) > self.dt:
            return None
        return self._ring[robot, k]

    def _reject(self, reason: str) -> None:
        self.counts.rejected[reason] += 1

    def fuse(self, t: float, fixes) -> None:
        """Fuse the `fixes` (`PoseFix`, or None for a malformed datagram) that arrived by t."""
        for fix in fixes:
            if fix is None:
                self._reject("malformed")
                continue
            values = (fix.stamp, *fix.position, *fix.quaternion_wxyz) + ((fix.sigma,) if fix.sigma is not None else ())
            if not all(math.isfinite(v) for v in values):
                self._reject("non_finite")
                continue
            if (fix.sigma is not None and not fix.sigma > 0) \
                    or abs(math.sqrt(sum(q * q for q in fix.quaternion_wxyz)) - 1.0) > 1e-3:
                self._reject("invalid")
                continue
            if not (isinstance(fix.robot, int) and 1 <= fix.robot <= len(self.filters)):
                self._reject("unknown_robot")
                continue
            i = fix.robot - 1
            if fix.stamp > t + FUTURE_TOLERANCE_S:
                self._reject("future")
                continue
            if fix.stamp < t - MAX_AGE_S:
                self._reject("stale")
                continue
            if fix.stamp <= self._last_stamp[i]:
                self._reject("out_of_order")
                continue
            past = self._past_position(i, fix.stamp)
            if past is None:
                self._reject("stale")
                continue
            if self._update(self.filters[i], np.asarray(fix.position, dtype=float) - past,
                            fix.sigma or self.sigma, t, fix.robot):
                self._last_stamp[i] = fix.stamp
                self.counts.used += 1
            else:
                self._reject("gated")

    def _update(self, kf, moved_forward_residual: np.ndarray, sigma: float, t: float, robot: int) -> bool:
        """The Kalman update (module docstring) with y = z − p̂(t_s); False if gated."""
        x, P = kf.x, kf.P
        y = moved_forward_residual  # z + p̂(t) − p̂(t_s) − p̂(t) = z − p̂(t_s)
        S = P[0:3, 0:3] + sigma**2 * np.eye(3)
        S_inv = np.linalg.inv(S)
        if float(y @ S_inv @ y) > GATE:
            return False
        K = P[:, 0:3] @ S_inv
        correction = K @ y
        x += correction
        # the ring's past positions move with the estimate: a later fix with an earlier stamp
        # (latency longer than the fixes' period) must not see, and apply, this correction again
        self._ring[robot - 1] += correction[0:3]
        IKH = np.eye(len(x))
        IKH[:, 0:3] -= K
        P[:] = IKH @ P @ IKH.T + sigma**2 * (K @ K.T)  # in place: C reads this array
        kf.travelled[:] = 0.0  # the odometry's error grows again from here (`estimation`)
        self.innovations.append((t, robot, float(np.sqrt(y @ y))))
        return True


class MocapEmulator:
    """A motion-capture system emulated from the simulator's truth (`--mocap`): fixes at `rate`
    [Hz] of each trunk's position with white noise `noise` [m] (σ per axis), delivered `latency`
    [s] after their stamp, each lost with probability `dropout`. `truth(i)` → robot i's base
    position [m] (0-based)."""

    def __init__(self, truth, robots: int, rate: float = 100.0, noise: float = 0.002, latency: float = 0.01,
                 dropout: float = 0.05, seed: int = 0):
        check_mocap(rate=rate, noise=noise, latency=latency, dropout=dropout)
        self.truth, self.robots = truth, robots
        self.period, self.noise, self.latency, self.dropout = 1.0 / rate, noise, latency, dropout
        self.sigma = max(noise, 1e-4)  # what the fixes say of themselves [m]
        self._rng = np.random.default_rng(seed)
        self._next = 0.0
        self._in_flight: list = []  # (arrival time, PoseFix)
        self.sent = self.dropped = 0

    def poll(self, t: float) -> list:
        """Capture at t if due; the fixes that arrive by t."""
        if t >= self._next - 1e-9:
            self._next += self.period
            for i in range(self.robots):
                self.sent += 1
                if self._rng.random() < self.dropout:
                    self.dropped += 1
                    continue
                p = np.asarray(self.truth(i), dtype=float) + self._rng.normal(0.0, self.noise, 3)
                self._in_flight.append((t + self.latency, PoseFix(i + 1, t, tuple(p), sigma=self.sigma)))
        arrived = [f for at, f in self._in_flight if at <= t + 1e-9]
        self._in_flight = [(at, f) for at, f in self._in_flight if at > t + 1e-9]
        return arrived

    def stats(self) -> dict:
        return {"rate_hz": 1.0 / self.period, "noise_m": self.noise, "latency_s": self.latency,
                "dropout": self.dropout, "sent": self.sent, "dropped": self.dropped}


class UdpPoseFeed:
    """Fixes from datagrams on a UDP port (`--pose-feed udp:HOST:PORT`, module docstring),
    read without blocking; stamps are taken to run time by `start_wall` [s], the wall clock
    (time.time()) at the run's t = 0, or (None) by the wall clock at the first poll minus its t:
    a run in real time (the twin, real robots), whose clock is the wall's."""

    MAX_PER_POLL = 64  # a flood is read over several ticks, never all in one

    def __init__(self, host: str, port: int, start_wall: float | None = None):
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.socket.bind((host, port))
        except OSError as exc:
            self.socket.close()
            raise InputError("--pose-feed", None, f"udp:{host}:{port}: cannot listen there ({exc.strerror or exc})") from None
        self.socket.setblocking(False)
        self.start_wall = start_wall
        self.received = 0

    @property
    def address(self) -> tuple:
        return self.socket.getsockname()

    def poll(self, t: float) -> list:
        if self.start_wall is None:
            self.start_wall = time.time() - t
        fixes = []
        for _ in range(self.MAX_PER_POLL):
            try:
                data = self.socket.recv(256)
            except BlockingIOError:
                break
            self.received += 1
            fixes.append(decode(data, self.start_wall))
        return fixes

    def stats(self) -> dict:
        return {"address": list(self.address), "received": self.received}

    def close(self) -> None:
        self.socket.close()


def check_mocap(rate: float = 100.0, noise: float = 0.0, latency: float = 0.0, dropout: float = 0.0,
                seed: int = 0) -> None:
    """A ValueError naming the first of `MocapEmulator`'s settings that is not allowed."""
    for name, value, ok in (("rate", rate, rate > 0), ("noise", noise, noise >= 0),
                            ("latency", latency, 0 <= latency < MAX_AGE_S), ("dropout", dropout, 0 <= dropout < 1)):
        if not (math.isfinite(value) and ok):
            raise ValueError(f"--mocap {name}={value} is not allowed (rate > 0 Hz, noise ≥ 0 m, "
                             f"0 ≤ latency < {MAX_AGE_S} s, 0 ≤ dropout < 1)")


def parse_mocap(text: str) -> dict:
    """`rate=100,noise=0.002,latency=0.01,dropout=0.05` → MocapEmulator's keywords (any subset;
    the rest default). A ValueError names what is wrong."""
    allowed = ("rate", "noise", "latency", "dropout", "seed")
    out = {}
    for item in filter(None, text.split(",")):
        key, sep, value = item.partition("=")
        if not sep or key not in allowed:
            raise ValueError(f"--mocap {item!r}: expected NAME=VALUE with NAME one of {', '.join(allowed)}")
        try:
            out[key] = int(value) if key == "seed" else float(value)
        except ValueError:
            raise ValueError(f"--mocap {key}={value!r} is not a number") from None
    check_mocap(**out)
    return out


def parse_feed(text: str) -> tuple[str, int]:
    """`udp:HOST:PORT` → (host, port)."""
    kind, _, rest = text.partition(":")
    host, _, port = rest.rpartition(":")
    if kind != "udp" or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--pose-feed {text!r}: expected udp:HOST:PORT, e.g. udp:0.0.0.0:9870")
    return host, int(port)
