"""A UDP twin of A1s: MuJoCo in its own process, one UDP endpoint per robot speaking the SDK's
wire format (610-byte LowCmd in, 771-byte LowState out, `a1_wire`) at 1 kHz of wall clock.

The controller talks to it exactly as to a real A1 (`A1UdpBackend`, one per robot), so what
is tested through it is the hardware path: the wire format, the link's validation and latch,
the sender's period, the estimator on what an A1 measures and nothing more.

Each 1 ms grid point of wall clock the twin
  1. drains every endpoint: each valid LowCmd becomes that robot's command (the newest wins,
     kept until the next, as the A1's motor drivers keep theirs) and its sender the address
     states go to; invalid packets (length, CRC, a non-finite value or a negative gain) are
     counted (`bad_commands`) and change nothing;
  2. applies, per joint, τ = τ_ff + K_p (q_cmd − q) + K_d (q̇_cmd − q̇) — the K_p term only where
     q_cmd is not PosStopF, the K_d term only where q̇_cmd is not VelStopF (the SDK's meaning) —
     clipped to the URDF's effort limits, and any scheduled push;
  3. steps the physics by 1 ms (`MujocoBackend`: the same scene, contacts and sensors as the
     in-process runs), and
  4. sends each robot a LowState of what an A1 measures: joint q, q̇ (encoder noise), the IMU's
     quaternion (with orientation noise), gyro and accelerometer (white noise and a constant
     bias), τ_est (the applied torque), the foot contact forces as int16 counts (1 count = 1 N:
     `footForce` is raw counts on a real A1 too) and `tick` = the twin's time [µs]. No base
     position or velocity: a robot does not measure them.

Until every robot has been sent a torque or position command (damping alone does not count) the
physics does not advance, and the robots stand as on a stand: the link's start-up damping and
the controller's first, slow tick do not count as time on the ground. States go out meanwhile,
so the controller can start. The truth (base
pose and velocity, and the rod's mounts in a scene with a rod) is logged every step with its
`tick`, so a controller's log joins it exactly through the tick of the state it used, and is
written as CSV when the twin stops.

Faults on demand (`TwinFaults`, `--faults loss=0.02,latency=0.002,nan_at=5`), on the states
the twin sends: loss (each dropped with probability p), latency (each sent that much later),
reorder (held back and sent after the next, probability p), duplicate (sent twice, p), nan_at
(from that twin time on every state carries q[0] = NaN with a valid CRC), silence_at (from that
twin time on nothing is sent). Twin time is the physics' time; `tick` runs from the start.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import pickle
import select
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from safecoop.models.errors import InputError, SafecoopError
from safecoop.models.world import BASE_PERIOD

from . import mujoco_scene
from .a1_udp import (ESTOP_BUTTONS, POS_STOP_F, VEL_STOP_F, CommandReader, LowState, StatePacker,
                     button_mask)
from .a1_wire import WireError
from .base import rotation_matrices
from ..loop import collector_paused
from ..timing import spread
from .mujoco_backend import MujocoBackend, SensorNoise

READY_TIMEOUT = 60.0  # [s] for the twin process to import, build its scene and listen
TICK_US = round(BASE_PERIOD * 1e6)  # [µs] the robots' clock (LowState.tick) advances this much a state


BACKENDS = ("mujoco", "twin", "a1")


def check_backend(backend: str, robot: str, estimator: str, video: bool = False) -> None:
    """What the twin and real robots (a1) allow: the A1 (its wire protocol), the Kalman filter
    (the truth is in the twin's process, or nowhere), no video or viewer (no physics here).
    One-line InputError otherwise."""
    if backend not in BACKENDS:
        raise InputError("--backend", None, f"{backend!r} is not allowed: one of {', '.join(BACKENDS)}")
    if backend == "mujoco":
        return
    if robot != "a1":
        raise InputError("--robot", None, f"{robot!r} is not allowed with --backend {backend}: the link "
                                          "speaks the A1's protocol (a1)")
    if estimator != "kf":
        where = "in the twin's process" if backend == "twin" else "not measured on a real robot"
        raise InputError("--estimator", None, f"{estimator!r} is not allowed with --backend {backend}: "
                                              f"the truth is {where} (kf)")
    if video:
        raise InputError("--backend", None, f"{backend} is not allowed with --video or --viewer: the "
                                            "physics does not run in this process")


def with_twin_fault(safety: dict, link_t0: float, twin_summary: dict) -> dict:
    """A link's `safety` (backend times) with `latched_after_twin_fault_ms`: from the moment the
    twin sent its fault (its own clock; both processes share the monotonic one) to the latch."""
    fault_at = twin_summary.get("fault_at")
    latched_at = safety["latched_at"] if safety["latched"] else None
    return {**safety, "latched_after_twin_fault_ms": None if latched_at is None or fault_at is None
            else (link_t0 + latched_at - fault_at) * 1e3}


def free_udp_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """n local UDP ports free now (for the links' local ends)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind((host, 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


@dataclass(frozen=True)
class TwinFaults:
    loss: float = 0.0  # probability a state is dropped
    latency: float = 0.0  # [s] every state goes out this much later
    reorder: float = 0.0  # probability a state is held back and sent after the next one
    duplicate: float = 0.0  # probability a state goes out twice
    nan_at: float | None = None  # [s] twin time from which every state has q[0] = NaN
    silence_at: float | None = None  # [s] twin time from which no state goes out
    estop_at: float | None = None  # [s] twin time from which the remote's E-stop buttons are held
    seed: int = 0

    @classmethod
    def parse(cls, text: str | None, where: str = "--faults") -> "TwinFaults":
        """`loss=P,latency=S,reorder=P,duplicate=P,nan_at=T,silence_at=T,estop_at=T,seed=N` (any subset)."""
        if not text:
            return cls()
        known = {f.name for f in fields(cls)}
        values: dict = {}
        for item in text.split(","):
            name, _, value = item.partition("=")
            name = name.strip()
            if name not in known or not value:
                raise InputError(where, None, f"{item!r} is not allowed: NAME=VALUE with NAME one of "
                                              f"{', '.join(sorted(known))}")
            try:
                number = int(value) if name == "seed" else float(value)
            except ValueError:
                raise InputError(where, name, f"{value!r} is not allowed: a number") from None
            if name in ("loss", "reorder", "duplicate") and not 0.0 <= number <= 1.0:
                raise InputError(where, name, f"{value} is not allowed: a probability in [0, 1]")
            if name in ("latency", "nan_at", "silence_at", "estop_at") and not (math.isfinite(number) and number >= 0):
                raise InputError(where, name, f"{value} is not allowed: seconds ≥ 0")
            values[name] = number
        return cls(**values)


@dataclass(frozen=True)
class TwinSpec:
    scene: mujoco_scene.SceneSpec
    states: tuple  # the robots' initial `RobotState`s
    ports: tuple | None = None  # UDP port per robot; None: free ports, reported when ready
    host: str = "127.0.0.1"
    noise: SensorNoise = field(default_factory=SensorNoise)
    faults: TwinFaults = field(default_factory=TwinFaults)
    pushes: tuple = ()  # loop.Push, at twin time
    truth_path: str | None = None  # CSV written when the twin stops
    cpu: int | None = None  # the CPU the twin runs on (`cpus_apart`); None: wherever the kernel puts it
    lying: bool = False  # start lying on the ground at rest (`posture.LYING_JOINTS`), as an A1 is switched on


def truth_header(n_robots: int, rod: bool) -> list[str]:
    cols = ["t", "tick"]
    for r in range(1, n_robots + 1):
        cols += [f"r{r}_{name}" for name in ("x", "y", "z", "qw", "qx", "qy", "qz", "vx", "vy", "vz",
                                             "wx", "wy", "wz")]
    if rod:
        cols += [f"m{r}_{c}" for r in range(1, n_robots + 1) for c in "xyz"] + ["rod_residual"]
    return cols


class _Twin:
    """The twin's loop (in its own process: `serve`)."""

    def __init__(self, spec: TwinSpec):
        self.spec = spec
        self.backend = MujocoBackend.from_scene(spec.scene, spec.noise)
        self.backend.set_state(list(spec.states))
        self.n = self.backend.n_robots
        if spec.lying:
            self._lie_down()
        self.socks = []
        for r in range(self.n):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind((spec.host, spec.ports[r] if spec.ports else 0))
            sock.setblocking(False)
            self.socks.append(sock)
        self.ports = tuple(s.getsockname()[1] for s in self.socks)
        self._commands = CommandReader()
        self._estop_buttons = button_mask(ESTOP_BUTTONS)
        self._packers = [StatePacker() for _ in range(self.n)]
        b = self.backend
        self._qpos_rows = [np.arange(b._root_q[r], b._root_q[r] + 7) for r in range(self.n)]
        self._qvel_rows = [np.arange(b._root_v[r], b._root_v[r] + 6) for r in range(self.n)]
        self.clients: list = [None] * self.n
        # per robot, model order: τ_ff, K_p, q_cmd, K_d, q̇_cmd, and which gains act
        self._cmd = np.zeros((self.n, 5, 12))
        self._use_kp = np.zeros((self.n, 12), dtype=bool)
        self._use_kd = np.zeros((self.n, 12), dtype=bool)
        self.commanded = [False] * self.n
        self.bad_commands = 0
        self.rng = np.random.default_rng(spec.faults.seed)
        self._pending: list = []  # (due perf time, robot, bytes): delayed states
        self._held: list = [None] * self.n  # a state held back for reordering
        self.rod = spec.scene.rod_length is not None and self.n == 2
        self._mounts = np.array([spec.scene.rod_mount(r) for r in range(2)]) if self.rod else None
        self.truth: list = []
        self.steps = 0  # physics steps
        self.ticks = 0  # 1 ms grid points served (the states' clock)
        self.sent = self.dropped = 0
        self.fault_at: float | None = None  # perf_counter time the first NaN or silent tick went out
        self.fault_tick: int | None = None  # and its tick [µs]
        self._limits = self.backend._tau_max

    def _lie_down(self, seconds: float = 1.5) -> None:
        """Each robot folded (`posture.LYING_JOINTS`) and dropped from 0.15 m, its joints held by PD
        (the stand-up's gains) while the physics settles: at rest on the ground before the first
        state goes out."""
        from ..posture import LYING_JOINTS, PostureGains

        gains, b = PostureGains(), self.backend
        for r in range(self.n):
            b.data.qpos[b._joint_q[r]] = LYING_JOINTS
            b.data.qpos[b._root_q[r] + 2] = 0.15
        b.data.qvel[:] = 0.0
        for _ in range(int(round(seconds / BASE_PERIOD))):
            b.write([gains.kp * (LYING_JOINTS - b.data.qpos[b._joint_q[r]]) - gains.kd * b.data.qvel[b._joint_v[r]]
                     for r in range(self.n)])
            b.step()

    def _drain(self) -> None:
        for r, sock in enumerate(self.socks):
            while True:
                try:
                    packet, sender = sock.recvfrom(2048)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                try:
                    cmd = self._commands.read(packet)  # τ, K_p, q, K_d, q̇; model order
                except WireError:
                    self.bad_commands += 1
                    continue
                if not (np.isfinite(cmd).all() and cmd[[1, 3]].min() >= 0):  # no motor takes it
                    self.bad_commands += 1
                    continue
                self._cmd[r] = cmd
                self._use_kp[r] = self._cmd[r, 2] < 0.5 * POS_STOP_F
                self._use_kd[r] = self._cmd[r, 4] < 0.5 * VEL_STOP_F
                self.clients[r] = sender
                # on the stand until the controller commands torque (damping alone does not count)
                self.commanded[r] |= bool(np.any(self._cmd[r, 0] != 0.0) or np.any(self._cmd[r, 1] != 0.0))

    def _torques(self) -> list:
        """The motors' law on the true joint state (clipped by `MujocoBackend.write`)."""
        out, qpos, qvel = [], self.backend.data.qpos, self.backend.data.qvel
        for r in range(self.n):
            tau_ff, kp, q_cmd, kd, dq_cmd = self._cmd[r]
            q, dq = qpos[self.backend._joint_q[r]], qvel[self.backend._joint_v[r]]
            out.append(tau_ff + np.where(self._use_kp[r], kp * (q_cmd - q), 0.0)
                       + np.where(self._use_kd[r], kd * (dq_cmd - dq), 0.0))
        return out

    def _send(self, r: int, packet: bytes, now: float) -> None:
        f = self.spec.faults
        if f.loss and self.rng.random() < f.loss:
            self.dropped += 1
            return
        copies = 2 if f.duplicate and self.rng.random() < f.duplicate else 1
        if f.reorder and self._held[r] is None and self.rng.random() < f.reorder:
            self._held[r] = packet  # goes out after the next one
            return
        batch = [packet] * copies
        if self._held[r] is not None:
            batch.append(self._held[r])
            self._held[r] = None
        for p in batch:
            if f.latency > 0:
                self._pending.append((now + f.latency, r, p))
            else:
                self._sendto(r, p)

    def _sendto(self, r: int, packet: bytes) -> None:
        if self.clients[r] is None:
            return
        try:
            self.socks[r].sendto(packet, self.clients[r])
            self.sent += 1
        except OSError:
            pass

    def _flush_pending(self, now: float) -> None:
        if not self._pending:
            return
        due = [p for p in self._pending if p[0] <= now]
        if due:
            self._pending = [p for p in self._pending if p[0] > now]
            for _, r, packet in due:
                self._sendto(r, packet)

    def tick(self, now: float) -> None:
        """One 1 ms grid point: commands in, a physics step (once every robot is commanded),
        the truth logged and every robot's state out, both stamped with this tick."""
        self._drain()
        self._flush_pending(now)
        t = self.steps * BASE_PERIOD
        tau = [np.zeros(12) for _ in range(self.n)]
        if all(self.commanded):  # else on the stand: time runs, the physics does not
            self.backend.write(self._torques())
            for r in range(self.n) if self.spec.pushes else ():
                force = np.sum([p.force for p in self.spec.pushes if p.robot == r and p.active(t)]
                               or [(0.0, 0.0, 0.0)], axis=0)
                self.backend.apply_wrench(r, force)
            tau = [self.backend.data.ctrl[ids].copy() for ids in self.backend._ctrl]  # as applied
            self.backend.step()
            self.steps += 1
            t = self.steps * BASE_PERIOD
        self.ticks += 1
        tick = (self.ticks * TICK_US) % 2**32
        qpos, qvel = self.backend.data.qpos, self.backend.data.qvel
        row = [np.array([t, tick])]
        for r in range(self.n):  # base position, quaternion (w, x, y, z), world v, body ω: MuJoCo's own
            row += [qpos[self._qpos_rows[r]], qvel[self._qvel_rows[r]]]
        if self.rod:
            row += [self.backend.trunk_point(r, self._mounts[r]) for r in range(self.n)]
            row.append([self.backend.rod_residual()])
        self.truth.append(np.concatenate(row))
        f = self.spec.faults
        silent = f.silence_at is not None and t >= f.silence_at
        nan = f.nan_at is not None and t >= f.nan_at
        estop = f.estop_at is not None and t >= f.estop_at
        if (silent or nan or estop) and self.fault_at is None:
            self.fault_at, self.fault_tick = now, tick
        if silent:
            return
        for r, m in enumerate(self.backend.read()):
            x, y, z, w = m.quaternion_xyzw
            q = m.joint_q
            if nan:
                q[0] = np.nan  # m is this tick's own
            packet = self._packers[r].pack(LowState(np.array([w, x, y, z]), m.gyro, m.accelerometer, q,
                                                    m.joint_v, tau[r], m.foot_force, tick,
                                                    remote_buttons=self._estop_buttons if estop else 0))
            self._send(r, packet, now)

    def write_truth(self) -> None:
        if self.spec.truth_path is None:
            return
        header = truth_header(self.n, self.rod)
        table = np.array(self.truth) if self.truth else np.zeros((0, len(header)))
        np.savetxt(self.spec.truth_path, table, delimiter=",", fmt="%.9g", header=",".join(header),
                   comments="")

    def close(self) -> None:
        for s in self.socks:
            s.close()


TWIN_NICE = -10  # the twin's CFS niceness, where allowed: it is the robot, the rest of the machine waits


@contextlib.contextmanager
def cpus_apart():
    """The twin is the robot's own computer: give it a CPU of its own. Yields that CPU (the last
    this thread may use) and, meanwhile, keeps the calling thread (and the threads it starts:
    the link's sender) on the others; restores the caller's CPUs after. With one CPU it yields
    None and changes nothing. Measured on this 2-core VM, the pair through the twin with the
    stall's path search (its worker on the twin's CPU too): 3 runs of 3 reached the goal, against
    5 of 7 unpinned, where the two failures came as the search competed with the controller."""
    mine = os.sched_getaffinity(0)
    if len(mine) < 2:
        yield None
        return
    twin = max(mine)
    os.sched_setaffinity(0, mine - {twin})
    try:
        yield twin
    finally:
        os.sched_setaffinity(0, mine)


def _prioritize() -> bool:
    """Raise the twin's CPU share where allowed; True if it was. Not SCHED_FIFO: a FIFO thread
    that busy-waits is throttled by the kernel for 50 ms of every second (sched_rt_runtime_us),
    far past the link's 15 ms, and one that sleeps runs cold (`serve`)."""
    try:
        os.nice(TWIN_NICE - os.nice(0))
        return True
    except OSError:
        return False


def serve(spec: TwinSpec, ready=None, stop=None, duration: float | None = None) -> dict:
    """Run the twin at 1 kHz of wall clock until `stop` (an Event) is set or `duration` [s] of
    twin time have passed; `ready(ports)` is called once it listens. Writes the truth CSV and
    returns counters, and the tick's duration (median, p99, max [ms]).

    Between ticks it busy-waits, at a raised priority (`_prioritize`): a process that sleeps
    lets its CPU halt, and on a virtual machine the next tick then runs on cold caches. Measured
    on this 2-core VM with the pair walking: sleeping (SCHED_FIFO) the tick took 0.62–0.67 ms
    median, 1.6 ms p99, with 35–68 late grid points in 10 s; busy-waiting 0.31–0.40 ms, 0.8–1.4 ms."""
    twin = _Twin(spec)
    prioritized = _prioritize()
    if spec.cpu is not None:
        os.sched_setaffinity(0, {spec.cpu})
    if ready is not None:
        ready(twin.ports)
    start, k, late = time.perf_counter(), 0, 0
    work, n_work = np.zeros(60_000), 0  # each tick's duration [s], the last minute
    # no garbage collector while serving (`loop.collector_paused`): a full pass over what the twin
    # holds took 11.5 ms, a tick is 1 ms, and the link latches after 15
    with collector_paused():
        try:
            while not (stop is not None and stop.is_set()):
                if duration is not None and twin.ticks * BASE_PERIOD >= duration:
                    break
                k += 1
                due = start + k * BASE_PERIOD
                if time.perf_counter() > due + BASE_PERIOD:  # a late grid point: go on from now, never a burst
                    late += 1
                    start, k = time.perf_counter(), 0
                while time.perf_counter() < due:
                    pass
                began = time.perf_counter()
                twin.tick(began)
                work[n_work % len(work)] = time.perf_counter() - began
                n_work += 1
        finally:
            twin.write_truth()
            twin.close()
    return {"prioritized": prioritized, "steps": twin.steps, "ticks": twin.ticks, "sent": twin.sent,
            "dropped": twin.dropped, "bad_commands": twin.bad_commands, "late_restarts": late,
            "tick_ms": spread(work[:min(n_work, len(work))] * 1e3), "fault_at": twin.fault_at,
            "fault_tick": twin.fault_tick}


class TwinProcess:
    """`serve` in its own interpreter (`python -m safecoop.runtime.backends.twin`: MuJoCo and the
    controller do not share a GIL, and nothing depends on the caller's main module). The spec
    goes in pickled on stdin; `start()` returns once the twin listens (its ports in `ports`);
    `close()` closes stdin, which stops it, and returns its counters; the truth CSV is then at
    `spec.truth_path`."""

    def __init__(self, spec: TwinSpec):
        self.spec = spec
        self._proc: subprocess.Popen | None = None
        self.ports: tuple = ()
        self.summary: dict = {}

    def start(self) -> "TwinProcess":
        self._proc = subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self._proc.stdin.write(pickle.dumps(self.spec))
        self._proc.stdin.flush()
        msg = self._message(READY_TIMEOUT)
        self.ports = tuple(msg["ports"])
        return self

    def _message(self, timeout: float) -> dict:
        ready, _, _ = select.select([self._proc.stdout], [], [], timeout)
        line = self._proc.stdout.readline() if ready else b""
        if not line:
            self._proc.kill()
            err = self._proc.stderr.read().decode(errors="replace").strip().splitlines()
            raise SafecoopError(f"the twin stopped without answering: {err[-1] if err else 'no output'}")
        msg = json.loads(line)
        if "error" in msg:
            raise SafecoopError(f"the twin failed: {msg['error']}")
        return msg

    def close(self) -> dict:
        if self._proc is None or self._proc.poll() is not None and not self._proc.stdout.readable():
            return self.summary
        self._proc.stdin.close()
        self.summary = self._message(10.0).get("done", {})
        self._proc.wait(timeout=5.0)
        self._proc.stdout.close()
        self._proc.stderr.close()
        return self.summary

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self.close()


def _main() -> None:
    """The twin's process: spec from stdin; ports, then the counters, as JSON lines on stdout."""
    spec = pickle.load(sys.stdin.buffer)
    stop = threading.Event()

    def watch_stdin():
        sys.stdin.buffer.read()  # returns at EOF: the parent closed it
        stop.set()

    threading.Thread(target=watch_stdin, daemon=True).start()

    def ready(ports):
        print(json.dumps({"ports": list(ports)}), flush=True)

    try:
        summary = serve(spec, ready, stop)
    except Exception as exc:  # noqa: BLE001 — one line to the parent
        print(json.dumps({"error": f"{type(exc).__name__}: {exc}"}), flush=True)
        sys.exit(1)
    print(json.dumps({"done": summary}), flush=True)


class TruthRows(dict):
    """The truth's columns at chosen ticks; `pose(r)` gives robot r's (1-based) base position,
    rotation (world ← trunk), world velocity and body angular velocity."""

    def pose(self, r: int):
        p = f"r{r}_"
        R = rotation_matrices(np.column_stack([self[p + c] for c in ("qx", "qy", "qz", "qw")]))
        cols = lambda *names: np.column_stack([self[p + n] for n in names])  # noqa: E731
        return cols("x", "y", "z"), R, cols("vx", "vy", "vz"), cols("wx", "wy", "wz")


def truth_at_ticks(truth: dict, ticks: np.ndarray) -> TruthRows:
    """The truth's rows at the given state ticks [µs] (each must be in the log)."""
    order = np.searchsorted(truth["tick"], ticks)
    if np.any(order >= len(truth["tick"])) or np.any(truth["tick"][order] != ticks):
        raise SafecoopError("the twin's log lacks states the controller used")
    return TruthRows({name: column[order] for name, column in truth.items()})


def read_truth(path: str | Path) -> dict:
    """The truth CSV → {column: array}."""
    path = Path(path)
    header = path.read_text().split("\n", 1)[0].split(",")
    table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {name: table[:, i] for i, name in enumerate(header)}


if __name__ == "__main__":
    _main()
