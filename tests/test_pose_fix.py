"""Pose fixes (`runtime/pose_fix.py`): the datagram, the delayed Kalman update, what is refused,
and a team whose pose feed is fed garbage running exactly as one without a feed."""

import math
import socket
import struct

import numpy as np
import pytest

from safecoop.runtime import pose_fix
from safecoop.runtime.pose_fix import PoseFix, PoseFixes
from safecoop.runtime.stacks import estimators
from safecoop.runtime.stacks.team import TeamStack
from safecoop.runtime.planner import Planner

from test_team_tick import _paper4


class _FilterState:
    """The arrays of a leg filter the fusion reads and writes (x [21], P [21 × 21], the distance
    walked since the last fix)."""

    def __init__(self, rng, position):
        self.travelled = np.array([3.0])
        self.x = np.zeros(21)
        self.x[0:3] = position
        A = rng.normal(size=(21, 21)) * 3e-3
        self.P = A @ A.T + 1e-6 * np.eye(21)


def test_the_datagram_round_trips_and_anything_else_is_malformed():
    data = pose_fix.encode(2, 1000.25, (1.0, -2.0, 0.3), (0.7071068, 0.0, 0.0, 0.7071068), sigma=0.003)
    assert len(data) == 88 and data[:4] == b"SCPF"
    fix = pose_fix.decode(data, clock_offset=1000.0)
    assert fix == PoseFix(2, 0.25, (1.0, -2.0, 0.3), (0.7071068, 0.0, 0.0, 0.7071068), 0.003)
    assert len(pose_fix.encode(1, 0.0, (0, 0, 0))) == 72 and pose_fix.decode(pose_fix.encode(1, 0.0, (0, 0, 0))).sigma is None
    for bad in (b"", data[:-1], data + b"\0", b"XXXX" + data[4:], data[:4] + b"\x02" + data[5:],
                data[:6] + b"\0" + data[7:]):  # short, long, magic, version, flag without covariance
        assert pose_fix.decode(bad) is None


def test_a_fix_is_the_kalman_update_of_the_position_and_shrinks_the_covariance(rng):
    kf = _FilterState(rng, (1.0, 2.0, 0.3))
    fixes = PoseFixes([kf], dt=0.001, sigma=0.002)
    fixes.record(0.0)
    x0, P0 = kf.x.copy(), kf.P.copy()
    z = np.array([1.003, 1.998, 0.301])
    fixes.fuse(0.0005, [PoseFix(1, 0.0, tuple(z))])
    H = np.zeros((3, 21))
    H[:, 0:3] = np.eye(3)
    S = H @ P0 @ H.T + 0.002**2 * np.eye(3)
    K = P0 @ H.T @ np.linalg.inv(S)
    np.testing.assert_allclose(kf.x, x0 + K @ (z - x0[0:3]), atol=1e-12)
    np.testing.assert_allclose(kf.P, P0 - K @ H @ P0, atol=1e-12)  # = the Joseph form for the optimal K
    assert np.trace(kf.P[0:3, 0:3]) < np.trace(P0[0:3, 0:3])
    assert fixes.counts.used == 1
    assert kf.travelled[0] == 0.0  # the odometry's error grows again from the fix


def test_a_delayed_fix_is_moved_forward_by_the_estimated_motion(rng):
    """A fix stamped 20 ms ago of where the robot was then gives the update of a fix of where
    it is now: the filter's own motion since the stamp is added to it."""
    dt, v = 0.001, np.array([0.4, -0.2, 0.0])  # [s], [m/s]
    delayed, prompt = _FilterState(rng, (0.0, 0.0, 0.3)), None
    prompt = _FilterState(rng, (0.0, 0.0, 0.3))
    prompt.P[:] = delayed.P
    a, b = PoseFixes([delayed], dt), PoseFixes([prompt], dt)
    truth = lambda t: np.array([0.01, -0.005, 0.3]) + v * t  # noqa: E731: the estimate is 1.1 cm off
    for k in range(100):
        for f in (delayed, prompt):
            f.x[0:3] = np.array([0.0, 0.0, 0.3]) + v * (k * dt)
        a.record(k * dt), b.record(k * dt)
    t = 99 * dt
    a.fuse(t, [PoseFix(1, t - 0.02, tuple(truth(t - 0.02)))])
    b.fuse(t, [PoseFix(1, t, tuple(truth(t)))])
    np.testing.assert_allclose(delayed.x, prompt.x, atol=1e-12)
    np.testing.assert_allclose(delayed.P, prompt.P, atol=1e-15)


def test_garbage_and_untimely_fixes_are_counted_and_never_fused(rng):
    kf = _FilterState(rng, (0.0, 0.0, 0.3))
    fixes = PoseFixes([kf, _FilterState(rng, (0.0, -1.0, 0.3))], dt=0.001)
    for k in range(1000):
        fixes.record(k * 0.001)
    t = 0.999
    x0, P0 = kf.x.copy(), kf.P.copy()
    good = (0.001, 0.0, 0.3)
    fixes.fuse(t, [None, PoseFix(1, t, (math.nan, 0.0, 0.3)), PoseFix(1, t, good, sigma=-1.0),
                   PoseFix(1, t, good, (2.0, 0.0, 0.0, 0.0)), PoseFix(3, t, good), PoseFix(0, t, good),
                   PoseFix(1, t + 1.0, good), PoseFix(1, t - 0.6, good), PoseFix(1, t, (5.0, 0.0, 0.3))])
    assert np.array_equal(kf.x, x0) and np.array_equal(kf.P, P0)
    assert fixes.counts.rejected == {"malformed": 1, "non_finite": 1, "invalid": 2, "unknown_robot": 2,
                                     "future": 1, "stale": 1, "out_of_order": 0, "gated": 1}
    fixes.fuse(t, [PoseFix(1, t - 0.01, good)])
    fixes.fuse(t, [PoseFix(1, t - 0.02, good), PoseFix(1, t - 0.01, good)])  # not newer than the last
    assert fixes.counts.used == 1 and fixes.counts.rejected["out_of_order"] == 2


def test_mocap_emulator_rate_latency_and_dropout():
    mocap = pose_fix.MocapEmulator(lambda i: (float(i), 0.0, 0.3), 2, rate=100, noise=0.0, latency=0.01,
                                   dropout=0.0)
    arrivals = [(k * 0.001, mocap.poll(k * 0.001)) for k in range(1000)]
    got = [(t, f) for t, fs in arrivals for f in fs]
    assert len(got) == 2 * 99  # 100 Hz for 1 s, the last 10 ms still in flight
    assert all(abs(t - f.stamp - 0.01) < 1e-9 for t, f in got)
    assert {f.position for _, f in got} == {(0.0, 0.0, 0.3), (1.0, 0.0, 0.3)}
    lossy = pose_fix.MocapEmulator(lambda i: (0.0, 0.0, 0.3), 1, dropout=0.5, seed=3)
    for k in range(10000):
        lossy.poll(k * 0.001)
    assert 0.4 < lossy.dropped / lossy.sent < 0.6
    with pytest.raises(ValueError, match="dropout"):
        pose_fix.parse_mocap("dropout=1")
    with pytest.raises(ValueError, match="NAME=VALUE"):
        pose_fix.parse_mocap("speed=3")
    assert pose_fix.parse_mocap("rate=50,latency=0.02") == {"rate": 50.0, "latency": 0.02}
    assert pose_fix.parse_feed("udp:127.0.0.1:9870") == ("127.0.0.1", 9870)
    with pytest.raises(ValueError):
        pose_fix.parse_feed("tcp:127.0.0.1:9870")


def test_a_team_fed_garbage_runs_exactly_as_one_without_a_feed():
    """The pair on paper-4 for 0.6 s, twice on the same measurements: one stack with a UDP pose
    feed that receives only garbage (wrong length, NaN, the future, the past, an unknown
    robot), one without. Every torque is the same; every datagram is counted and refused."""
    s, rates, backend, bases = _paper4()

    def make():
        ests = [estimators.make("kf", backend, i, rates.dt, bases[i], "a1", simulated=True) for i in range(2)]
        return TeamStack(Planner(s), ests, rates)

    plain, fed = make(), make()
    feed = pose_fix.UdpPoseFeed("127.0.0.1", 0, start_wall=1000.0)
    fixes = fed.use_pose_fixes(feed)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    garbage = [b"\x00" * 10, pose_fix.encode(1, 1000.0, (math.nan, 0.0, 0.3)),
               pose_fix.encode(1, 1000.0 + 50.0, (0.0, 0.0, 0.3)), pose_fix.encode(1, 1000.0 - 50.0, (0.0, 0.0, 0.3)),
               pose_fix.encode(7, 1000.0, (0.0, 0.0, 0.3)), struct.pack("<4sBBBB", b"SCPF", 1, 1, 0, 0)]
    try:
        for k in range(600):
            if k % 20 == 10:
                sender.sendto(garbage[(k // 20) % len(garbage)], feed.address)
            t = k * backend.dt
            y = backend.read()
            tau, tau_fed = plain.step(k, t, y), fed.step(k, t, y)
            assert all(np.array_equal(a, b) for a, b in zip(tau, tau_fed)), f"tick {k}"
            backend.write(tau)
            backend.step()
    finally:
        sender.close()
        feed.close()
    assert fixes.counts.used == 0 and feed.received == 30
    assert sum(fixes.counts.rejected.values()) == 30
    assert fixes.counts.rejected["malformed"] == 10 and fixes.counts.rejected["unknown_robot"] == 5


def test_fixes_older_than_the_last_correction_do_not_apply_it_twice(rng):
    """Latency (20 ms) longer than the fixes' period (5 ms): each tick fuses a fix stamped
    before the corrections of the fixes fused since. The estimate of a robot at rest, 3 cm
    off, must close on the truth without overshooting it (a correction applied twice would)."""
    dt = 0.001
    kf = _FilterState(rng, (0.03, 0.0, 0.3))
    kf.P[:] = np.diag(np.r_[np.full(3, 1e-4), np.full(18, 1e-6)])  # position σ 1 cm
    fixes = PoseFixes([kf], dt, sigma=0.002)
    truth = np.array([0.0, 0.0, 0.3])
    pending, errors = [], []
    for k in range(400):
        t = k * dt
        if k % 5 == 0:
            pending.append((t + 0.02, PoseFix(1, t, tuple(truth))))
        fixes.fuse(t, [f for at, f in pending if at <= t])
        pending = [(at, f) for at, f in pending if at > t]
        fixes.record(t)
        errors.append(kf.x[0] - truth[0])
    assert fixes.counts.used > 70 and min(errors) > -1e-4 and abs(errors[-1]) < 1e-3


def test_a_port_that_cannot_be_listened_on_is_a_one_line_error():
    from safecoop.models.errors import InputError

    taken = pose_fix.UdpPoseFeed("127.0.0.1", 0)
    try:
        with pytest.raises(InputError, match="cannot listen there"):
            pose_fix.UdpPoseFeed("127.0.0.1", taken.address[1])
    finally:
        taken.close()
