"""The margin δ the obstacle CBFs keep on estimated state, from the filters' covariance.

The planner sees φ̂ = Π(m̂₁, m̂₂), the estimated rod mounts projected on the rod
(`planner.project_on_rod`), while safety is a property of the true φ = Π(m₁, m₂) (the true
mounts are a rigid rod apart, so Π leaves them where they are). Every obstacle CBF is the
distance of a rod point ρ_γ = γ φ₁ + (1 − γ) φ₂ (γ ∈ [0, 1]) to a disc, and the whole-rod
clearance is the segment's distance, both 1-Lipschitz in the endpoints' sup-norm:

    |h(φ̂) − h(φ)| ≤ ‖ρ̂_γ − ρ_γ‖ ≤ γ ‖ê₁‖ + (1 − γ) ‖ê₂‖ ≤ max(‖ê₁‖, ‖ê₂‖),   ê_i = φ̂_i − φ_i.

So a planner that keeps h(φ̂) ≥ δ keeps the truth clear, h(φ) ≥ 0, whenever max ‖ê_i‖ ≤ δ.

The endpoint errors to first order. With D = m₂ − m₁, n ⟂ D unit and κ = L / (2‖D‖),
Π(m₁, m₂) = (c − ½L D/‖D‖, c + ½L D/‖D‖), c = ½(m₁ + m₂), and ∂(D/‖D‖)/∂D = n nᵀ/‖D‖:

    ê₁ = A e₁ + B e₂,   ê₂ = B e₁ + A e₂,   A = ½ I + κ n nᵀ,  B = ½ I − κ n nᵀ

(e_i = m̂_i − m_i the mounts' horizontal errors). The filters keep their marginals only (the
rod fusion drops the cross-covariance, `estimation.fuse_rod_length`), so with P_i the 2 × 2
horizontal position covariance of filter i, Σ₁ = A P₁ Aᵀ + B P₂ Bᵀ and Σ₂ = B P₁ Bᵀ + A P₂ Aᵀ.
A mount is the base plus R b: its attitude error (≈ 0.6 mrad, `estimation`) moves it by
< 0.1 mm and is left out. At confidence k (`[planner] estimate_confidence`, default 3):

    δ = k · max_i √λ_max(Σ_i),

since êᵀ Σ⁻¹ ê ≤ k² implies ‖ê‖ ≤ k √λ_max(Σ). For a consistent filter (P the error's true
covariance; measured by NEES, `consistency`) a Gaussian error lies in one endpoint's disc with
probability ≥ 1 − e^{−k²/2} (98.9 % at k = 3, in 2-D), in both with ≥ 1 − 2e^{−k²/2} (97.8 %).

A margin that grows. The rows keep h − δ ≥ 0 as a CBF, which for a δ that changes needs
∇hᵀu ≥ −α(h − δ) + δ̇: the planner is given δ_W + max(δ̇_W, 0)/α (`RowsMargin`), with α the
smaller of α_agent and α_co, δ_W the largest δ of the last W = 0.5 s and δ̇_W its growth over
those W (the later half's peak against the earlier half's, W/2 apart). Read over one planner
period instead, a pose feed's sawtooth chattered: sampled at 200 Hz, δ rises ≈ 0.04 mm in the
tick after a 100 Hz fix and drops at the next, δ̇ ≈ 8 mm/s, an 8 cm guard every other tick;
the planner's velocity flipped sign at 100 Hz and the pair never closed the last 3 cm to its
goal (bay-5cm with --mocap). The trade-offs of W:
- a steady growth (no fix) reads the same over W as over one period;
- a lost fix (the peak one step, 0.04 mm, higher) reads as 0.16 mm/s for W/2: 1.6 mm more;
- a feed that stops is read late: δ̇_W ramps to the true δ̇ over W/2, so h − δ can fall by
  ≈ δ̇ W/4 before the rows push back (0.5 mm at 4 mm/s), a small part of δ itself;
- a margin that shrinks only loosens the rows after W: a returning feed's fix is used by the
  rows 0.5 s late (conservative).

Sampled-data: the obstacle CBFs are convex in φ, so a velocity satisfying ∇hᵀu ≥ −α(h − δ)
at φ̂ keeps h − δ ≥ (1 − αΔt)(h − δ) ≥ 0 all along the planned step φ̂ + s u, s ∈ [0, Δt],
with no margin of its own (`codegen/planner_model.py`). What the robots do beyond the plan
— their tracking error — is the planner's input disturbance (ISSf), as before; δ covers the
estimate only. When the filters' uncertainty grows (no pose fix, long odometry), δ grows, and
the rows push the pair away from obstacles: the robots give way instead of trusting a drift.
"""

from __future__ import annotations

import math
from collections import deque
from itertools import islice


def _max_eigenvalue(a: float, b: float, c: float) -> float:
    """λ_max of the symmetric 2 × 2 [[a, b], [b, c]]."""
    return 0.5 * (a + c) + math.hypot(0.5 * (a - c), b)


def projected_covariances(P1, P2, mount_1, mount_2, length: float) -> tuple[tuple, tuple]:
    """(Σ₁, Σ₂) of the projected endpoints (module docstring) as (xx, xy, yy) triples [m²], from
    the mounts' 2 × 2 covariances `P1`, `P2` [m²] and their estimated positions [m]."""
    dx, dy = float(mount_2[0]) - float(mount_1[0]), float(mount_2[1]) - float(mount_1[1])
    norm = math.hypot(dx, dy)
    if not norm > 0.0:
        raise ValueError(f"margins: the estimated mounts {list(mount_1)}, {list(mount_2)} coincide")
    nx, ny = -dy / norm, dx / norm
    kappa = 0.5 * length / norm
    # A = ½I + κ n nᵀ, B = ½I − κ n nᵀ as (xx, xy, yy)
    A = (0.5 + kappa * nx * nx, kappa * nx * ny, 0.5 + kappa * ny * ny)
    B = (0.5 - kappa * nx * nx, -kappa * nx * ny, 0.5 - kappa * ny * ny)
    p1 = (float(P1[0][0]), float(P1[0][1]), float(P1[1][1]))
    p2 = (float(P2[0][0]), float(P2[0][1]), float(P2[1][1]))
    return _add(_sandwich(A, p1), _sandwich(B, p2)), _add(_sandwich(B, p1), _sandwich(A, p2))


def _sandwich(M: tuple, P: tuple) -> tuple:
    """M P Mᵀ for symmetric 2 × 2 M, P given as (xx, xy, yy)."""
    m0, m1, m2 = M
    p0, p1, p2 = P
    # M P = [[m0 p0 + m1 p1, m0 p1 + m1 p2], [m1 p0 + m2 p1, m1 p1 + m2 p2]]
    a, b = m0 * p0 + m1 * p1, m0 * p1 + m1 * p2
    c, d = m1 * p0 + m2 * p1, m1 * p1 + m2 * p2
    return (a * m0 + b * m1, a * m1 + b * m2, c * m1 + d * m2)


def _add(a: tuple, b: tuple) -> tuple:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def pair_margin(P1, P2, mount_1, mount_2, length: float, confidence: float) -> float:
    """δ = k · max_i √λ_max(Σ_i) [m] (module docstring); `P1`, `P2` the filters' horizontal
    position covariances [m²], `confidence` k ≥ 0."""
    if not (math.isfinite(confidence) and confidence >= 0.0):
        raise ValueError(f"margins: the confidence must be finite and ≥ 0, got {confidence}")
    s1, s2 = projected_covariances(P1, P2, mount_1, mount_2, length)
    largest = max(_max_eigenvalue(*s1), _max_eigenvalue(*s2))
    if not math.isfinite(largest):
        raise ValueError(f"margins: the filters' position covariance is not finite ({largest})")
    return confidence * math.sqrt(max(largest, 0.0))


RATE_WINDOW = 0.5  # [s] W: δ's growth is measured, and its peak held, over this window


class RowsMargin:
    """What the obstacle rows keep [m], one planner tick at a time: δ_W + max(δ̇_W, 0)/α (module
    docstring), over the last `window` [s] of planner ticks of `period` [s]."""

    def __init__(self, period: float, alpha: float, window: float = RATE_WINDOW):
        self.period, self.alpha = period, alpha
        self._deltas = deque(maxlen=max(2, round(window / period)) + 1)  # ≥ 2 halves of a tick

    def __call__(self, delta: float) -> float:
        d = self._deltas
        d.append(delta)
        # growth: the peak of the window's later half against its earlier half's (a sawtooth's
        # peaks are level, a steady growth's are its last values), over the halves' distance
        half = (len(d) - 1) // 2
        if half == 0:
            return max(d)
        recent = max(islice(d, len(d) - half - 1, None))
        earlier = max(islice(d, 0, half + 1))
        return max(recent, earlier) + max(recent - earlier, 0.0) / (half * self.period * self.alpha)
