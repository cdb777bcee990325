"""Two A1s as one backend: one hardened `A1UdpBackend` per robot, latched together.

Addresses. On the command line each robot is `--link N=IP:PORT@LOCALPORT[%IFACE]` (the issue's
`--robot`, renamed: `walk --robot` already names the robot model), e.g.

    --link 1=192.168.123.10:8007@8080 --link 2=192.168.123.11:8007@8081%eth1

N numbers the robots 1..n in the model's order (each once, no gaps); IP:PORT is the robot's
low-level endpoint (the SDK's default is 192.168.123.10:8007); LOCALPORT is this machine's UDP
port for that robot (one per robot). `%IFACE` (the IPv6 zone spelling, as in fe80::1%eth0)
binds that robot's socket to the interface's IPv4 address. A1UdpBackend binds an address, not
an interface (it has no SO_BINDTODEVICE), so outgoing packets still follow the routing table:
two robots on two network cards need two different IPs (checked: two robots may not share
IP:PORT), and the interface only fixes the source address and which replies are accepted.
Bad input is an `InputError` on `--link`, one line naming the value and what is allowed.

Each robot keeps all of A1UdpBackend's link safety (its own connect()ed socket, validation,
1 kHz sender with the damping watchdog, its latch and reset rule); nothing of it is redone here.

Safety rule: the robots carry one rod, so one robot going limp while the other pushes would
drive the rod into it. A latch on any robot, whatever its cause, latches every other robot, so
all of them send damping only (Kd, zero torque). The robots share one sender (`Sender` with
`shared_latch`: one C thread, one lock), so the others latch in the same call, before the
sender's next packet to any of them. `safety`
says which robot latched first, why, when its fault began and when every robot was latched.
`reset_safety()` leaves the latch only if every robot passes A1UdpBackend's reset rule (a fresh,
valid, in-limit state since its latch); otherwise every robot stays latched.
"""

from __future__ import annotations

import fcntl
import ipaddress
import re
import socket
import struct
import time
from dataclasses import dataclass
from typing import Sequence


from safecoop.models.errors import InputError
from safecoop.models.world import BASE_PERIOD

from .a1_udp import A1UdpBackend, CommandError, LinkError, Sender, checked_torques
from .base import Backend

WHERE = "--link"
SPELLING = "N=IP:PORT@LOCALPORT[%IFACE], e.g. 1=192.168.123.10:8007@8080"
_SPEC = re.compile(r"(?P<robot>[^=]*)=(?P<ip>[^:@%]*):(?P<port>[^@%]*)@(?P<local>[^%]*)(?:%(?P<iface>.*))?")
_IFACE = re.compile(r"[A-Za-z0-9_.:-]{1,15}")  # Linux: IFNAMSIZ − 1 characters
_SIOCGIFADDR = 0x8915  # Linux ioctl: an interface's IPv4 address


@dataclass(frozen=True)
class RobotAddress:
    """One robot's link: its number (1-based, model order), endpoint, local port, interface."""

    robot: int
    ip: str
    port: int
    local_port: int
    interface: str | None = None

    def __post_init__(self):
        problem = _problem(self.robot, self.ip, self.port, self.local_port, self.interface)
        if problem:
            raise InputError(WHERE, None, f"robot {self.robot!r}: {problem}")

    @property
    def remote(self) -> tuple[str, int]:
        return self.ip, self.port

    def __str__(self) -> str:  # the CLI spelling
        interface = f"%{self.interface}" if self.interface else ""
        return f"{self.robot}={self.ip}:{self.port}@{self.local_port}{interface}"


def _problem(robot, ip, port, local_port, interface) -> str | None:
    """What is wrong with one robot's fields, or None."""
    if not (isinstance(robot, int) and robot >= 1):
        return f"robot number {robot!r} is not allowed: an integer ≥ 1"
    try:
        address = ipaddress.IPv4Address(ip)
    except ValueError:
        return f"IP {ip!r} is not allowed: an IPv4 address such as 192.168.123.10 (no host names)"
    if address.is_unspecified or address.is_multicast or address == ipaddress.IPv4Address("255.255.255.255"):
        return f"IP {ip} is not allowed: the robot's own unicast address"
    for name, value in (("port", port), ("local port", local_port)):
        if not (isinstance(value, int) and 1 <= value <= 65535):
            return f"{name} {value!r} is not allowed: 1..65535"
    if interface is not None and not _IFACE.fullmatch(interface):
        return f"interface {interface!r} is not allowed: 1–15 letters, digits or _.:-"
    return None


def parse_robot_spec(text: str) -> RobotAddress:
    """One `N=IP:PORT@LOCALPORT[%IFACE]` (the CLI's --link) → RobotAddress; InputError if bad."""
    match = _SPEC.fullmatch(text.strip())
    if not match:
        raise InputError(WHERE, None, f"{text!r} is not allowed: expected {SPELLING}")
    fields = match.groupdict()
    numbers = {}
    for name, label in (("robot", "robot number"), ("port", "port"), ("local", "local port")):
        if not fields[name].isascii() or not fields[name].isdigit():
            raise InputError(WHERE, None, f"{text!r}: {label} {fields[name]!r} is not allowed: an integer")
        numbers[name] = int(fields[name])
    problem = _problem(numbers["robot"], fields["ip"], numbers["port"], numbers["local"], fields["iface"])
    if problem:
        raise InputError(WHERE, None, f"{text!r}: {problem}")
    return RobotAddress(numbers["robot"], fields["ip"], numbers["port"], numbers["local"], fields["iface"])


def check_robots(robots: Sequence[RobotAddress], n_robots: int | None = None) -> list[RobotAddress]:
    """The robots in model order, checked as a set: numbered 1..n (n = `n_robots` if given),
    each once; every local port and every IP:PORT used once. InputError otherwise."""
    robots = sorted(robots, key=lambda r: r.robot)
    if not robots:
        raise InputError(WHERE, None, f"no robot given: one {WHERE} {SPELLING} per robot")
    for name, key in (("robot number", lambda r: r.robot), ("local port", lambda r: r.local_port),
                      ("address", lambda r: r.remote)):
        seen = {}
        for r in robots:
            if key(r) in seen:
                shown = f"{r.ip}:{r.port}" if name == "address" else key(r)
                raise InputError(WHERE, None, f"'{seen[key(r)]}' and '{r}' both use {name} {shown}: "
                                              "each robot needs its own")
            seen[key(r)] = r
    numbers = [r.robot for r in robots]
    expected = list(range(1, (n_robots or len(robots)) + 1))
    if numbers != expected:
        raise InputError(WHERE, None, f"robots {', '.join(map(str, numbers))} given: number them "
                                      f"1..{len(expected)} in the model's order, each once")
    return robots


def parse_robot_specs(texts: Sequence[str], n_robots: int | None = None) -> list[RobotAddress]:
    """Every --link value → RobotAddress, in model order, checked as a set (`check_robots`)."""
    return check_robots([parse_robot_spec(text) for text in texts], n_robots)


def interface_address(name: str) -> str:
    """The IPv4 address of network interface `name` (Linux); LinkError if it has none."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            reply = fcntl.ioctl(probe.fileno(), _SIOCGIFADDR, struct.pack("256s", name.encode()))
        except OSError as exc:
            raise LinkError(f"network interface {name!r} has no IPv4 address ({exc.strerror}): "
                            "see `ip -4 addr`") from None
    return socket.inet_ntoa(reply[20:24])  # struct ifreq: name[16], sockaddr_in (family, port, addr)


class A1PairBackend(Backend):
    """n A1s (the pair: n = 2) over UDP behind one backend; a latch on one latches all (module doc).

    `read()` → one A1Measurement per robot (or RobotState, with `estimators`), model order;
    `write(torques)` → one (12,) array per robot. `robots` are the A1UdpBackends, for their
    counters; reset through `reset_safety()` here, not theirs. Times are this backend's `time` [s].
    `link_options` go to every A1UdpBackend (timeout, command_timeout, power_budget, realtime, …);
    `local_host` is the bind address of robots without an interface. Use `close()` or `with`.
    """

    def __init__(self, robots: Sequence[RobotAddress], dt: float = BASE_PERIOD, estimators: Sequence | None = None,
                 *, local_host: str = "0.0.0.0", **link_options):
        addresses = check_robots(robots)
        if estimators is not None and len(estimators) != len(addresses):
            raise ValueError(f"estimators: one per robot ({len(addresses)}), got {len(estimators)}")
        self.addresses, self.n_robots, self.dt = addresses, len(addresses), dt
        self.t0 = time.perf_counter()
        self.robots: list[A1UdpBackend] = []
        self.numbers = [a.robot for a in addresses]
        # one sender thread for every robot, latching them together in the tick one latches
        self._sender = Sender(dt, link_options.pop("realtime", True), shared_latch=True)
        try:
            for k, a in enumerate(addresses):
                try:
                    host = interface_address(a.interface) if a.interface else local_host
                    self.robots.append(A1UdpBackend(a.remote, a.local_port, dt, estimators[k] if estimators else None,
                                                    local_host=host, number=a.robot, sender=self._sender,
                                                    **link_options))
                except LinkError as exc:
                    raise LinkError(f"robot {a.robot} ({a}): {exc}") from None
            self._sender.start()
        except BaseException:
            for robot in self.robots:  # nothing half open
                robot.close()
            raise

    @property
    def latched(self) -> bool:
        return any(r.latched for r in self.robots)

    def latch(self, reason: str) -> None:
        """Latch every robot from outside (the controller's fault policy): damping from the next tick."""
        self.robots[0].latch(reason)  # the shared sender latches the others in the same call

    @property
    def safety(self) -> dict:
        """`latched`; the first robot to latch (`robot`, 1-based), its `reason` and `fault_at`;
        `latched_at` when every robot was latched (None until then) and `latched_after_ms` =
        latched_at − fault_at; `robots`: each one's latch. Times: this backend's [s]."""
        first = self._sender.first_latched()
        per_robot = []
        for number, r in zip(self.numbers, self.robots):
            s = r.safety
            per_robot.append({"robot": number, "latched": s["latched"], "reason": s["reason"],
                              "latched_at": None if s["latched_at"] is None else r.t0 + s["latched_at"] - self.t0,
                              "fault_at": None if s["fault_at"] is None else r.t0 + s["fault_at"] - self.t0})
        if first is None or not any(r["latched"] for r in per_robot):
            return {"latched": False, "robot": None, "reason": None, "fault_at": None, "latched_at": None,
                    "latched_after_ms": None, "robots": [{k: v for k, v in r.items() if k != "fault_at"}
                                                         for r in per_robot]}
        origin = per_robot[first]
        every = all(r["latched"] for r in per_robot)
        latched_at = max(r["latched_at"] for r in per_robot) if every else None
        return {"latched": True, "robot": origin["robot"], "reason": origin["reason"], "fault_at": origin["fault_at"],
                "latched_at": latched_at,
                "latched_after_ms": None if latched_at is None else (latched_at - origin["fault_at"]) * 1e3,
                "robots": [{k: v for k, v in r.items() if k != "fault_at"} for r in per_robot]}

    def reset_safety(self) -> None:
        """Leave the latch only if every robot passes its reset rule; else LinkError naming the
        robot, and every robot stays latched (the check and the reset are one step in the sender's lock)."""
        refused, why = self._sender.reset()
        if refused is not None:
            raise LinkError(f"robot {self.numbers[refused]}: {why}")

    # -- Backend -----------------------------------------------------------------------------------
    def read(self) -> list:
        return [robot.read()[0] for robot in self.robots]

    def write(self, torques: Sequence) -> None:
        """One (12,) array of joint torques [N m] per robot, model order. A malformed list is a
        CommandError (a ValueError) and nothing is written to any robot."""
        n = self.n_robots
        try:
            count = len(torques)
        except TypeError:
            raise CommandError(f"torques must be a list of {n} (12,) arrays, one per robot, "
                               f"got {type(torques).__name__}") from None
        if count != n:
            raise CommandError(f"torques must be a list of {n} (12,) arrays, one per robot, got {count} entries")
        # checked for every robot before writing to any, so they never run commands of two ticks
        checked = []
        for k, tau in enumerate(torques):
            values, problem = checked_torques(tau)
            if problem:
                raise CommandError(f"torques[{k}] (robot {k + 1}) {problem} (nothing sent to any robot)")
            checked.append(values)
        for robot, tau in zip(self.robots, checked):
            robot._write(tau)

    def step(self) -> None:
        """Return once every robot's sender has put this step's command on the wire."""
        for robot in self.robots:
            robot.step()

    @property
    def clock_ticks(self) -> int:
        """Grid points every robot's link has passed: the pace of a real-time loop (`loop.run`)."""
        return min(robot.clock_ticks for robot in self.robots)

    @property
    def time(self) -> float:
        return time.perf_counter() - self.t0

    def close(self) -> None:
        """Stop the sender (each robot's last packet is damping) and release every socket."""
        self._sender.stop()
        for robot in self.robots:
            robot.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
