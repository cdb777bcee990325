"""Waypoint paths for a formation moved as a rigid body, used to leave CBF-QP deadlocks.

The formation keeps the shape it has when it stalls: agent offsets b_i from the centroid c
[m], so p_i = c + R(θ) b_i. `plan` runs A* (`rod_path.lattice_astar`) on a lattice over
(c_x, c_y, θ) with the pair's step (`rod_path.RESOLUTION`, `rod_path.N_THETA`); a move costs
√(Δc² + (ρ Δθ)²) [m], the farthest agent's travel (ρ = max ‖b_i‖), times the pair's penalty as
the clearance of the whole formation (every rod's sample points, agents included) falls below
the preferred clearance; configurations whose clearance is ≤ 0 are blocked. The goal is the
lattice node nearest the shape fitted to the goals (centroid, and the heading that best aligns
the shape with them); the path ends at the goals themselves. The heuristic is the same metric
without obstacles, so it is admissible.

It scales with the lattice, not with N: the formation is one rigid body. A chain that would
have to bend to pass is not found a path (None); the CBF-QP still filters every step.
"""

from __future__ import annotations

import math

import numpy as np

from . import rod_path
from .rod_path import N_THETA, PENALTY, RESOLUTION, ROD_SAMPLES


def shape_of(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroid (2,), offsets (N, 2)) of agent positions φ (2N,) [m]."""
    p = phi.reshape(-1, 2)
    c = p.mean(axis=0)
    return c, p - c


def fitted_heading(offsets: np.ndarray, target: np.ndarray) -> float:
    """The rotation θ that best maps the offsets onto target offsets (least squares, 2-D Procrustes)."""
    cross = float(np.sum(offsets[:, 0] * target[:, 1] - offsets[:, 1] * target[:, 0]))
    dot = float(np.sum(offsets * target))
    return math.atan2(cross, dot)


def positions(cx, cy, theta, offsets: np.ndarray) -> np.ndarray:
    """Agent positions (…, 2N) of formation configurations."""
    c, s = np.cos(theta), np.sin(theta)
    x = np.asarray(cx)[..., None] + c[..., None] * offsets[:, 0] - s[..., None] * offsets[:, 1]
    y = np.asarray(cy)[..., None] + s[..., None] * offsets[:, 0] + c[..., None] * offsets[:, 1]
    return np.stack([x, y], axis=-1).reshape(*np.shape(x)[:-1], -1)


def clearance(cx, cy, theta, offsets: np.ndarray, rods, obstacles: np.ndarray) -> np.ndarray:
    """Minimum over every rod's ROD_SAMPLES points and the obstacles of ‖point − q‖ − r [m]."""
    gamma = np.linspace(0.0, 1.0, ROD_SAMPLES)
    body = np.concatenate([(1 - gamma)[:, None] * offsets[rod.agents[0]] + gamma[:, None] * offsets[rod.agents[1]]
                           for rod in rods])  # (points, 2), body frame
    c, s = np.cos(theta)[..., None], np.sin(theta)[..., None]
    px = np.asarray(cx)[..., None] + c * body[:, 0] - s * body[:, 1]
    py = np.asarray(cy)[..., None] + s * body[:, 0] + c * body[:, 1]
    best = np.full(np.broadcast(px, py).shape[:-1], np.inf)
    for qx, qy, r in obstacles:
        best = np.minimum(best, (np.hypot(px - qx, py - qy) - r).min(axis=-1))
    return best


def plan(phi: np.ndarray, goal: np.ndarray, rods, obstacles: np.ndarray,
         preferred_clearance: float) -> np.ndarray | None:
    """Waypoints (K × 2N, agent positions) from φ to the goals, or None if none exists; over
    the lattice of the obstacles near the formation (`rod_path.search_region`, reach ρ)."""
    c0, offsets = shape_of(phi)
    cg, goal_offsets = shape_of(goal)
    theta0 = 0.0
    theta_goal = fitted_heading(offsets, goal_offsets)
    rho = float(np.linalg.norm(offsets, axis=1).max())
    lo, hi, obstacles = rod_path.search_region(np.vstack([phi.reshape(-1, 2), goal.reshape(-1, 2)]), obstacles,
                                               rho, preferred_clearance)
    xs = np.arange(lo[0], hi[0] + RESOLUTION, RESOLUTION)
    ys = np.arange(lo[1], hi[1] + RESOLUTION, RESOLUTION)
    ths = np.arange(N_THETA) * (2 * math.pi / N_THETA)
    clr = clearance(xs[:, None, None], ys[None, :, None], ths[None, None, :], offsets, rods, obstacles)
    step_factor = np.where(clr <= 0, np.inf,
                           1.0 + PENALTY * np.clip(1.0 - clr / preferred_clearance, 0.0, 1.0)).ravel()
    chain = rod_path.lattice_astar(step_factor, (len(xs), len(ys), N_THETA), lo,
                                   (c0[0], c0[1], theta0), (cg[0], cg[1], theta_goal), rho)
    if chain is None:
        return None
    nt, ny = N_THETA, len(ys)
    idx = np.array(chain)
    path = positions(xs[idx // (ny * nt)], ys[(idx // nt) % ny], np.unwrap(ths[idx % nt]), offsets)
    path[0], path[-1] = phi, goal
    return path
