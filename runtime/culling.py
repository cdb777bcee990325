"""Which obstacles can matter to the planner's QP, and the check that the rest did not.

Every obstacle row is ∇hᵀu ≥ −α h with h the distance [m] from a point of the rod segment (an
agent, γ = 0 or 1, or an interior point ρ_c = γ p₁ + (1 − γ) p₂) to the obstacle's disc, so
‖∇_φ h‖ = √(γ² + (1 − γ)²) ≤ 1, and every h of obstacle z is at least the segment's
clearance g_z(φ) = dist(segment p₂p₁, q_z) − r_z. A row of z therefore holds for every
velocity with ‖u‖ ≤ α g_z:  ∇hᵀu ≥ −‖∇h‖‖u‖ ≥ −‖u‖ ≥ −α g_z ≥ −α h.

Choosing (every time the pair has moved MARGIN since the last choice, at φ_c): keep the
obstacles with α (g_z(φ_c) − MARGIN) ≤ U, U = max(SPEED, 2‖u_prev‖) [m/s]. Every point of the
segment is a convex combination of p₁ and p₂, so while each mount is within δ ≤ MARGIN of where
it was at φ_c, g_z(φ) ≥ g_z(φ_c) − δ for every z.

Each tick the planner solves the QP on the kept rows (and the rod's) and accepts u* if

    ‖u*‖ < α (min_{dropped} g_z(φ_c) − δ − μ)   ≤ α (min_{dropped} g_z(φ) − μ):

(μ ≥ 0 [m] the most any row's guarded radius exceeds its obstacle's, `RowsCall.guard`: the
estimate's margin and the rod's gap between points; a row is then ∇hᵀu ≥ −α (h − μ_z), μ_z ≤ μ)
then every dropped row holds at u*, so u* is feasible for the QP with every row and, being
optimal for a relaxation of it, is its solution: the same velocity, the same CBF guarantee
(and the sampled-data one: the obstacle CBFs are convex in φ). Otherwise the tick is solved
again with every obstacle (counted). α = min(α_agent, α_co) [1/s].
"""

from __future__ import annotations

import math

import numpy as np

MIN_OBSTACLES = 8  # with fewer, evaluating every obstacle is cheaper than choosing
SPEED = 1.0  # [m/s], the smallest speed bound U
MARGIN = 0.1  # [m] the mounts may move before the obstacles are chosen again


class ObstacleCulling:
    """The choice (here) and the per-tick test (`update`; the generated planner tick does the
    same test in C, `safecoop_planner_tick`, and asks for `choose` when it fails)."""

    def __init__(self, obstacles: np.ndarray, alpha: float):
        obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        self.cx, self.cy, self.radii = (obstacles[:, k].copy() for k in range(3))
        self.alpha = float(alpha)
        self.speed, self.margin = SPEED, MARGIN  # read at construction (tests patch them)
        self.kept = np.zeros(0, dtype=int)
        self.choices = 0  # how often the obstacles were chosen
        self._at = None  # φ_c
        self._bound = 0.0  # U of the last choice [m/s]
        self._dropped_gap = math.inf  # min over the dropped obstacles of g_z(φ_c) [m]

    def update(self, phi: np.ndarray, u_prev: np.ndarray, guard: float = 0.0) -> tuple[bool, float]:
        """(whether `kept` changed, the speed [m/s] below which every dropped row holds at φ),
        for rows that guard radii at most `guard` [m] beyond the obstacles' (`RowsCall.guard`)."""
        bound = max(self.speed, 2.0 * math.sqrt(float(u_prev @ u_prev)))
        moved = math.inf if self._at is None else max(
            math.hypot(phi[0] - self._at[0], phi[1] - self._at[1]),
            math.hypot(phi[2] - self._at[2], phi[3] - self._at[3]))
        changed = moved > self.margin or bound > self._bound
        if changed:
            self.choose(phi, bound, guard)
            moved = 0.0
        return changed, self.alpha * (self.dropped_gap - moved - guard)

    @property
    def dropped_gap(self) -> float:
        """min over the dropped obstacles of g_z(φ_c) [m] (∞ if none is dropped)."""
        return self._dropped_gap

    def choose(self, phi: np.ndarray, speed: float, guard: float = 0.0) -> float:
        """Keep the obstacles that can matter at φ below U = max(SPEED, speed), for rows that
        guard radii at most `guard` [m] beyond the obstacles'; returns U."""
        bound = max(self.speed, speed)
        dx, dy = phi[0] - phi[2], phi[1] - phi[3]
        ex, ey = self.cx - phi[2], self.cy - phi[3]
        t = np.clip((ex * dx + ey * dy) / (dx * dx + dy * dy), 0.0, 1.0)
        gap = np.hypot(ex - t * dx, ey - t * dy) - self.radii  # g_z(φ_c)
        keep = self.alpha * (gap - self.margin - guard) <= bound
        self.kept = np.flatnonzero(keep)
        self._dropped_gap = float(gap[~keep].min(initial=math.inf))
        self._at, self._bound = phi.copy(), bound
        self.choices += 1
        return bound
