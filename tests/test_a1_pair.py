"""The pair of A1s (runtime/backends/a1_pair.py) against two loopback MockA1s.

What the robots received is decoded from the wire; latencies are measured on the mocks' receive
times and the backends' recorded latch times, never on how long the test slept.
"""

import contextlib
import socket
import threading

import numpy as np
import pytest

from safecoop.models.errors import InputError
from safecoop.runtime.backends import a1_pair as p
from safecoop.runtime.backends import a1_udp as u

from test_a1_udp import _decoded, _is_damping, _received, _resets, _wait

from mock_a1 import MockA1

BOUND = u.LATCH_BOUND  # 20 ms from a fault's onset to the latch


def _free_ports(n: int) -> list[int]:
    probes = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for probe in probes:
            probe.bind(("127.0.0.1", 0))
        return [probe.getsockname()[1] for probe in probes]
    finally:
        for probe in probes:
            probe.close()


def _addresses(mocks, ports, interfaces=(None, None)):
    return [p.RobotAddress(k + 1, *m.address, port, iface)
            for k, (m, port, iface) in enumerate(zip(mocks, ports, interfaces))]


@contextlib.contextmanager
def _pair(ports=None):
    """Two started MockA1s and the pair backend talking to them, a first state from each."""
    mocks = [MockA1().start() for _ in range(2)]
    pair = p.A1PairBackend(_addresses(mocks, ports or _free_ports(2)), local_host="127.0.0.1")
    try:
        assert _wait(lambda: all(r.last is not None for r in pair.robots)), "no state from a mock"
        if pair.latched and "of the start" in pair.safety["reason"]:
            assert _wait(lambda: _resets(pair))  # a slow start on a loaded machine, not under test here
        assert not pair.latched, pair.safety
        yield mocks, pair
    finally:
        pair.close()
        for mock in mocks:
            mock.close()


class _Controller(threading.Thread):
    """read → write(per-robot torques) → step until stopped."""

    def __init__(self, backend, taus):
        super().__init__(daemon=True)
        self.backend, self.taus, self.halt, self.error = backend, taus, threading.Event(), None

    def run(self):
        try:
            while not self.halt.is_set():
                self.backend.read()
                self.backend.write([np.full(12, tau) for tau in self.taus])
                self.backend.step()
        except Exception as exc:  # noqa: BLE001 — kept for the test to look at
            self.error = exc

    def stop(self):
        self.halt.set()
        self.join(timeout=2)


def _taus(mock) -> set:
    return {_decoded(c)[0][0] for c in list(mock.commands)}


# --- addresses -----------------------------------------------------------------------------------

def test_robot_specs_parse_into_addresses_in_model_order():
    robots = p.parse_robot_specs(["2=192.168.123.11:8007@8081%eth1", "1=192.168.123.10:8007@8080"], n_robots=2)
    assert robots == [p.RobotAddress(1, "192.168.123.10", 8007, 8080),
                      p.RobotAddress(2, "192.168.123.11", 8007, 8081, "eth1")]
    assert [str(r) for r in robots] == ["1=192.168.123.10:8007@8080", "2=192.168.123.11:8007@8081%eth1"]
    assert robots[1].remote == ("192.168.123.11", 8007)


BAD_SPECS = [  # (--link values, what the one-line message must say)
    (["1192.168.123.10:8007@8080"], r"'1192.168.123.10:8007@8080' is not allowed: expected N=IP:PORT@LOCALPORT"),
    (["1=192.168.123.10:8007"], r"is not allowed: expected N=IP:PORT@LOCALPORT\[%IFACE\]"),
    (["1=192.168.123.256:8007@8080"], r"IP '192.168.123.256' is not allowed: an IPv4 address"),
    (["1=robot.local:8007@8080"], r"IP 'robot.local' is not allowed: an IPv4 address .*no host names"),
    (["1=0.0.0.0:8007@8080"], r"IP 0.0.0.0 is not allowed: the robot's own unicast address"),
    (["1=192.168.123.10:0@8080"], r"'1=192.168.123.10:0@8080': port 0 is not allowed: 1..65535"),
    (["1=192.168.123.10:70000@8080"], r"port 70000 is not allowed: 1..65535"),
    (["1=192.168.123.10:8007@0"], r"local port 0 is not allowed: 1..65535"),
    (["1=192.168.123.10:8007@x80"], r"local port 'x80' is not allowed: an integer"),
    (["0=192.168.123.10:8007@8080"], r"robot number 0 is not allowed: an integer ≥ 1"),
    (["1=192.168.123.10:8007@8080%bad iface"], r"interface 'bad iface' is not allowed"),
    (["1=192.168.123.10:8007@8080", "1=192.168.123.11:8007@8081"],
     r"'1=192.168.123.10:8007@8080' and '1=192.168.123.11:8007@8081' both use robot number 1"),
    (["1=192.168.123.10:8007@8080", "2=192.168.123.11:8007@8080"], r"both use local port 8080: each robot"),
    (["1=192.168.123.10:8007@8080", "2=192.168.123.10:8007@8081"], r"both use address 192.168.123.10:8007"),
    (["1=192.168.123.10:8007@8080", "3=192.168.123.11:8007@8081"], r"robots 1, 3 given: number them 1..2"),
    (["2=192.168.123.11:8007@8081"], r"robots 2 given: number them 1..1"),
    ([], r"no robot given"),
]


@pytest.mark.parametrize("texts, message", BAD_SPECS, ids=[f"bad{k}" for k in range(len(BAD_SPECS))])
def test_a_bad_robot_spec_is_a_one_line_input_error(texts, message):
    with pytest.raises(InputError, match=message) as error:
        p.parse_robot_specs(texts)
    assert str(error.value).startswith("--link: ") and "\n" not in str(error.value)
    assert error.value.__cause__ is None


def test_the_pair_size_is_checked_when_asked_for():
    with pytest.raises(InputError, match=r"robots 1 given: number them 1..2"):
        p.parse_robot_specs(["1=192.168.123.10:8007@8080"], n_robots=2)
    with pytest.raises(InputError, match=r"robot 1: port 70000 is not allowed"):  # built directly, too
        p.RobotAddress(1, "192.168.123.10", 70000, 8080)


# --- the link ------------------------------------------------------------------------------------

def test_both_robots_exchange_packets_and_read_returns_one_measurement_each():
    with _pair() as (mocks, pair):
        mocks[1].q[0] = 0.2  # robot 2's FL hip, to tell the robots apart
        for _ in range(20):
            pair.write([np.full(12, 3.0), np.full(12, 4.0)])
            pair.step()
        assert _wait(lambda: pair.robots[1].last.q[0] == pytest.approx(0.2))
        y = pair.read()
        assert len(y) == 2 and all(isinstance(m, u.A1Measurement) for m in y)
        assert y[0].joint_q[0] == pytest.approx(0.0) and y[1].joint_q[0] == pytest.approx(0.2)
        for mock, robot, mine, other in zip(mocks, pair.robots, (3.0, 4.0), (4.0, 3.0)):
            _received(mock, robot)
            assert mine in _taus(mock) and other not in _taus(mock)  # each robot only its own command
            assert mock.bad_commands == 0 and robot.bad_crc == robot.bad_length == 0
        assert pair.n_robots == 2 and pair.dt == 0.001 and pair.time > 0
        assert pair.safety["latched"] is False and not any(r["latched"] for r in pair.safety["robots"])


FAULTS = [(2, "nan:q", 1, "non-finite q["), (2, "silent", None, "no valid LowState for"), (1, "nan:gyroscope", 1,
                                                                                          "non-finite gyroscope[")]


@pytest.mark.parametrize("faulty, fault, count, reason", FAULTS, ids=[f"robot{f[0]}-{f[1]}" for f in FAULTS])
def test_a_fault_on_one_robot_latches_both_within_20_ms(faulty, fault, count, reason):
    with _pair() as (mocks, pair):
        controller = _Controller(pair, (20.0, 15.0))
        controller.start()
        try:
            assert _wait(lambda: all(r.sent_commands >= 20 for r in pair.robots))  # both torques flowing
            mocks[faulty - 1].inject(fault, count)
            assert _wait(lambda: pair.safety["latched_at"] is not None), pair.safety  # every robot latched
            assert _wait(lambda: all(r.sent >= r.latched_at_packet + 20 for r in pair.robots))
        finally:
            controller.stop()
        assert controller.error is None, controller.error
        onset = mocks[faulty - 1].fault_sent_at  # when the fault went on the wire (the mock's clock)
        damped = []
        for mock, robot, tau in zip(mocks, pair.robots, (20.0, 15.0)):
            packets = _received(mock, robot)
            first = robot.latched_at_packet  # the first packet after the latch
            assert any(_decoded(c)[0][0] == tau for c in packets[:first])
            assert all(_is_damping(c) for c in packets[first:])  # Kd only, zero torque, from the latch on
            damped.append(mock.received_at[first] - onset)  # the first damping packet, at the robot
            assert robot.ignored_writes > 0  # the controller kept writing, in vain
        safety = pair.safety
        other = pair.robots[2 - faulty]
        assert safety["robot"] == faulty and reason in safety["reason"], safety
        assert other.latch_reason.startswith(f"robot {faulty} latched: ") and reason in other.latch_reason
        assert safety["latched_at"] == pytest.approx(max(r["latched_at"] for r in safety["robots"]))
        assert 0 <= safety["latched_after_ms"] <= BOUND * 1e3
        assert max(damped) <= BOUND, damped  # both robots damped within 20 ms of the fault
        print(f"\n{fault} on robot {faulty}: every robot latched {safety['latched_after_ms']:.2f} ms after "
              f"the fault; first damping packet at robot 1 {1e3 * damped[0]:.2f} ms, "
              f"robot 2 {1e3 * damped[1]:.2f} ms after the faulty packet")


def test_reset_needs_every_robot_fresh_and_otherwise_leaves_both_latched():
    with _pair() as (mocks, pair):
        mocks[1].inject("silent")
        assert _wait(lambda: all(r.latched for r in pair.robots))
        robot1 = pair.robots[0]
        assert _wait(lambda: robot1.fresh_at > robot1.latched_at)  # robot 1 alone could reset
        with pytest.raises(u.LinkError, match="robot 2: reset refused: no valid, advancing LowState") as error:
            pair.reset_safety()
        assert "\n" not in str(error.value)
        # nothing changed: robot 1 keeps the latch robot 2 gave it (check and reset are one step)
        assert robot1.latched and robot1.latch_reason.startswith("robot 2 latched: no valid LowState")
        assert pair.safety["robot"] == 2 and "no valid LowState" in pair.safety["reason"]  # the first cause kept
        pair.write([np.full(12, 7.0), np.full(12, 7.0)])  # ignored: still latched
        n = robot1.sent
        assert _wait(lambda: robot1.sent >= n + 10)
        assert 7.0 not in _taus(mocks[0])
        mocks[1].inject(None)
        assert _wait(lambda: _resets(pair))
        assert not pair.latched and pair.safety["latched"] is False
        pair.write([np.full(12, 7.0), np.full(12, 8.0)])
        pair.step()
        assert _wait(lambda: 7.0 in _taus(mocks[0]) and 8.0 in _taus(mocks[1]))


@pytest.mark.parametrize("torques, message", [
    ([np.zeros(12)], r"list of 2 \(12,\) arrays, one per robot, got 1 entries"),
    (np.zeros(12), r"got 12 entries"), (None, r"got NoneType"),
    ([np.full(12, 5.0), np.zeros(3)], r"torques\[1\] \(robot 2\) must have shape \(12,\), got shape \(3,\)"),
    ([np.full(12, 5.0), np.full(12, np.nan)], r"torques\[1\] \(robot 2\) must be 12 finite.*FL_hip=nan"),
    ([np.full(12, 5.0), ["a"] * 12], r"torques\[1\] \(robot 2\) must be 12 numbers"),
])
def test_a_malformed_command_list_is_refused_and_reaches_no_robot(torques, message):
    with _pair() as (mocks, pair):
        with pytest.raises(u.CommandError, match=message) as error:
            pair.write(torques)
        assert isinstance(error.value, ValueError) and "\n" not in str(error.value)
        assert all(r.last_write_at is None for r in pair.robots)  # robot 1's valid command was not written
        n = pair.robots[0].sent
        assert _wait(lambda: pair.robots[0].sent >= n + 5)
        assert 5.0 not in _taus(mocks[0])


def test_close_releases_every_socket():
    ports = _free_ports(2)
    with _pair(ports) as (mocks, pair):
        with pytest.raises(u.LinkError, match=f"robot 1 .*local UDP port {ports[0]} is already in use"):
            p.A1PairBackend(_addresses(mocks, ports), local_host="127.0.0.1")
        pair.close()
        assert all(r.sock.fileno() == -1 for r in pair.robots)
        for mock, robot in zip(mocks, pair.robots):
            assert _is_damping(_received(mock, robot)[-1])  # each link's last word was damping
        again = p.A1PairBackend(_addresses(mocks, ports), local_host="127.0.0.1")  # the same local ports
        try:
            assert sorted(r.local_port for r in again.robots) == sorted(ports)
            assert _wait(lambda: all(r.last is not None for r in again.robots))
        finally:
            again.close()
        pair.close()  # a second close is harmless


def test_a_failed_open_leaves_no_socket_behind():
    mocks = [MockA1() for _ in range(2)]
    ports = _free_ports(2)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
            taken.bind(("127.0.0.1", ports[1]))
            with pytest.raises(u.LinkError, match=f"robot 2 .*local UDP port {ports[1]} is already in use"):
                p.A1PairBackend(_addresses(mocks, ports), local_host="127.0.0.1")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind(("127.0.0.1", ports[0]))  # robot 1's socket, opened first, was closed again
    finally:
        for mock in mocks:
            mock.close()


def _other_interface():
    """A non-loopback interface with an IPv4 address and that address, or None."""
    for _, name in socket.if_nameindex():
        with contextlib.suppress(u.LinkError):
            address = p.interface_address(name)
            if not address.startswith("127."):
                return name, address
    return None


def test_an_interface_binds_the_robots_socket_to_its_address():
    assert p.interface_address("lo") == "127.0.0.1"
    other = _other_interface()
    if other is None:
        pytest.skip("no network interface besides loopback")
    name, address = other
    mocks = [MockA1().start() for _ in range(2)]
    pair = p.A1PairBackend(_addresses(mocks, _free_ports(2), (name, None)))  # robot 2 on the default 0.0.0.0
    try:
        # connect()ed to 127.0.0.1, robot 2's socket takes the loopback address; robot 1's keeps its interface's
        assert [r.sock.getsockname()[0] for r in pair.robots] == [address, "127.0.0.1"]
        assert _wait(lambda: all(r.last is not None for r in pair.robots))  # and both links work
    finally:
        pair.close()
        for mock in mocks:
            mock.close()


def test_an_unknown_interface_is_a_clear_error():
    mocks = [MockA1() for _ in range(2)]
    try:
        with pytest.raises(u.LinkError, match=r"robot 2 \(2=.*%nosuch0\): network interface 'nosuch0' has no IPv4"):
            p.A1PairBackend(_addresses(mocks, _free_ports(2), (None, "nosuch0")))
    finally:
        for mock in mocks:
            mock.close()
