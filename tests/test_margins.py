"""The estimate margin δ (`runtime/margins.py`), the filter-consistency measures
(`runtime/consistency.py`) and standing at rest (`runtime/rest.py`)."""

import numpy as np
import pytest

from safecoop.models import scenario as scenarios
from safecoop.runtime import clearance, consistency, margins
from safecoop.runtime.gait import Gait
from safecoop.runtime.planner import Planner, project_on_rod
from safecoop.runtime.rest import RestPolicy


def _random_covariance(rng, scale):
    A = rng.normal(size=(2, 2)) * scale
    return A @ A.T + 1e-8 * np.eye(2)


def test_projected_covariances_are_the_projections_sampled(rng):
    """Σ₁, Σ₂ of the projected endpoints (the linearisation) = the sample covariance of
    project_on_rod applied to mounts drawn from P₁, P₂ about a true pair a rod apart."""
    for _ in range(5):
        theta, L = rng.uniform(-np.pi, np.pi), 1.0
        m1 = rng.uniform(-2, 2, 2)
        m2 = m1 + L * np.array([np.cos(theta), np.sin(theta)])
        P1, P2 = _random_covariance(rng, 0.01), _random_covariance(rng, 0.01)
        n = 20000
        e1 = rng.multivariate_normal(np.zeros(2), P1, n)
        e2 = rng.multivariate_normal(np.zeros(2), P2, n)
        projected = np.array([project_on_rod(m1 + a, m2 + b, L) for a, b in zip(e1, e2)])
        errors = projected - np.concatenate([m1, m2])
        s1, s2 = margins.projected_covariances(P1, P2, m1, m2, L)
        for s, block in ((s1, errors[:, 0:2]), (s2, errors[:, 2:4])):
            sample = np.cov(block.T)
            expected = np.array([[s[0], s[1]], [s[1], s[2]]])
            # sampling error of a covariance from 20 000 draws ≈ 1 %; the linearisation's ≈ σ/L
            np.testing.assert_allclose(sample, expected, atol=0.04 * np.abs(expected).max())


def test_the_margin_covers_the_true_clearance_whenever_the_error_is_in_its_disc(rng):
    """Draw errors, keep those inside each endpoint's k-σ ellipse: the estimated whole-rod
    clearance minus δ never exceeds the true one (h is 1-Lipschitz in the endpoints)."""
    k, L = 3.0, 1.0
    obstacles = np.array([[0.5, 0.6, 0.3], [1.2, -0.4, 0.2]])
    for _ in range(20):
        m1 = rng.uniform(-0.5, 0.5, 2)
        theta = rng.uniform(-np.pi, np.pi)
        m2 = m1 + L * np.array([np.cos(theta), np.sin(theta)])
        truth = np.concatenate([m1, m2])
        P1, P2 = _random_covariance(rng, 0.02), _random_covariance(rng, 0.02)
        delta = margins.pair_margin(P1, P2, m1, m2, L, k)
        s1, s2 = margins.projected_covariances(P1, P2, m1, m2, L)
        inv = [np.linalg.inv(np.array([[s[0], s[1]], [s[1], s[2]]])) for s in (s1, s2)]
        for a, b in zip(rng.multivariate_normal(np.zeros(2), P1, 300), rng.multivariate_normal(np.zeros(2), P2, 300)):
            est = project_on_rod(m1 + a, m2 + b, L)
            e = est - truth
            if e[0:2] @ inv[0] @ e[0:2] > k**2 or e[2:4] @ inv[1] @ e[2:4] > k**2:
                continue
            h_est = clearance.whole_rod_h(est[None], obstacles)[0]
            h_true = clearance.whole_rod_h(truth[None], obstacles)[0]
            assert np.all(h_true >= h_est - delta - 1e-4)  # 1e-4: the linearisation at σ ≈ 2 cm


def test_margin_refuses_bad_input():
    P = np.eye(2) * 1e-4
    with pytest.raises(ValueError, match="coincide"):
        margins.pair_margin(P, P, (0, 0), (0, 0), 1.0, 3.0)
    with pytest.raises(ValueError, match="confidence"):
        margins.pair_margin(P, P, (0, 0), (1, 0), 1.0, -1.0)
    with pytest.raises(ValueError, match="not finite"):
        margins.pair_margin(np.full((2, 2), np.nan), P, (0, 0), (1, 0), 1.0, 3.0)


def test_a_guarded_planner_keeps_the_estimated_clearance_above_the_margin():
    """The generated rows with a margin δ hold every agent's h ≥ δ on a planner-only run
    (the planar model is exact: the convex CBFs hold in discrete time), and without it the
    pair comes closer than δ."""
    s = scenarios.load("paper-4").with_planner(deadlock_resolution=False)
    delta = 0.08
    closest = {}
    for margin in (0.0, delta):
        planner = Planner(s)
        planner.guard(margin)
        phi, worst = s.starts.copy(), np.inf
        for _ in range(8000):
            phi = phi + planner.config.dt * planner.step(phi)
            worst = min(worst, clearance.whole_rod_h(phi[None], s.obstacle_array()).min())
        closest[margin] = worst
    assert closest[delta] >= delta - 1e-6
    assert closest[0.0] < delta


def test_nees_and_the_bound_on_known_gaussians(rng):
    P = np.array([[4e-4, 1e-4], [1e-4, 1e-4]])
    e = rng.multivariate_normal(np.zeros(2), P, 200000)
    covs = np.broadcast_to(P, (len(e), 2, 2))
    assert consistency.nees(e, covs).mean() == pytest.approx(2.0, rel=0.01)
    inside = consistency.within_bound(e, covs, 3.0).mean()
    assert 1 - np.exp(-4.5) <= inside < 1.0  # the disc holds the ellipse: at least 98.9 %
    low, high = consistency.nees_band(100)
    assert low < 2.0 < high and high - low == pytest.approx(2 * 1.96 * 0.2, abs=0.01)  # χ²(200)/100: sd 0.2
    assert consistency.nees(2 * e, covs).mean() == pytest.approx(8.0, rel=0.01)  # over-confident: 4×


def test_rest_policy_stands_after_the_hold_and_trots_above_the_go_speed():
    gait, dt = Gait(), 0.001
    rest = RestPolicy(gait, dt)
    slow, fast, middle = np.full(4, 0.001), np.array([0.02, 0.0, 0.0, 0.0]), np.full(4, 0.005)
    assert not rest.update(0.0, slow)
    assert not rest.update(0.99, slow)
    assert rest.update(1.0, slow)
    assert rest.update(2.0, middle)  # hysteresis: still standing
    assert not rest.update(2.1, fast)
    assert not rest.update(2.2, slow) and not rest.update(3.1, middle) and not rest.update(3.5, slow)
    assert rest.update(5.0, slow) and not rest.update(5.1, slow, force=25.0)  # pushed: trot again
    # switches only where the trot's schedule changes: every half period (0.15 s)
    due = [k for k in range(1, 1000) if rest.due(k * dt)]
    assert np.allclose(np.diff(due), 150) and due[0] == 150
    with pytest.raises(ValueError):
        RestPolicy(gait, dt, stop_speed=0.02, go_speed=0.01)


def test_a_growing_margin_is_kept_ahead_of_its_growth():
    """RowsMargin: a steady growth δ̇ is kept δ̇/α ahead of (a margin growing 1e-4 m per 5 ms
    tick, at α = 0.1 1/s, is kept 0.2 m further out), exactly as over one tick; a shrinking one
    adds nothing once it has left the window; a pose feed's sawtooth adds only its peak."""
    period, alpha = 0.005, 0.1
    growing = margins.RowsMargin(period, alpha)
    for k in range(200):
        value = growing(0.05 + 1e-4 * k)
    assert value == pytest.approx(0.05 + 1e-4 * 199 + 0.02 / alpha, rel=1e-9)
    shrinking = margins.RowsMargin(period, alpha)
    values = [shrinking(0.05 - 1e-4 * k) for k in range(200)]
    assert values[0] == 0.05 and values[-1] == pytest.approx(0.05 - 1e-4 * 99)  # the window's peak
    assert all(b <= a for a, b in zip(values, values[1:]))
    # bay-5cm's feed at the goal, sampled by the 200 Hz planner: δ 0.04 mm up in the tick after
    # a 100 Hz fix, down at the next (one fix in 20 lost: one step higher). Over one tick that
    # read as 8 mm/s, an 8 cm guard every other tick
    sawtooth = margins.RowsMargin(period, alpha)
    deltas = [0.00189 + 0.00004 * ((k % 2) + (k % 40 == 39)) for k in range(400)]
    values = [sawtooth(d) for d in deltas]
    assert max(values[100:]) <= 0.00197 + 0.00004 / (50 * period * alpha) + 1e-12  # a lost fix: 1.6 mm
    assert min(values[100:]) >= 0.00197  # the lost fixes' peak, held
    assert all(v >= d for v, d in zip(values, deltas))  # never below δ
    # a feed that stops: δ grows like √t from its last fix; the rows lead it by δ̇/α once W/2
    # has passed, and never trail δ
    outage = margins.RowsMargin(period, alpha)
    before = [outage(0.002) for _ in range(100)]
    grown = [0.002 + 0.001 * np.sqrt(k * period) for k in range(1, 200)]
    after = [outage(d) for d in grown]
    rate = [0.001 / (2 * np.sqrt(k * period)) for k in range(1, 200)]
    assert before[-1] == 0.002 and all(a >= d for a, d in zip(after, grown))
    assert all(a >= d + 0.5 * r / alpha for a, d, r in zip(after[60:], grown[60:], rate[60:]))
    # a 2 Hz planner (W shorter than two ticks) still leads a growth: 2 mm/s, 2 cm ahead
    slow = margins.RowsMargin(0.5, alpha)
    assert [slow(d) for d in (0.010, 0.011, 0.012)][-1] == pytest.approx(0.012 + 0.002 / alpha)
