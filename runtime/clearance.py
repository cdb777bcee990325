"""Obstacle clearance of a sampled rod trajectory: the CBF values the claims are judged by.

For φ = (p₁, p₂) and a circular obstacle (q, r):
  at the paper's points  h_γ = ‖γp₁ + (1 − γ)p₂ − q‖ − r,  γ ∈ {1, 0} (agents) and
                         γ = j/(η + 1), j = 1 … η (the rod points with a coordination CBF);
  along the whole rod    h_rod = min_{γ ∈ [0, 1]} ‖γp₁ + (1 − γ)p₂ − q‖ − r
                         (distance from q to the segment, closed form).
η must be the generated library's (`PlannerLibrary.eta`), never a default.
"""

from __future__ import annotations

import numpy as np


def point_weights(eta: int) -> np.ndarray:
    """γ of agent 1, agent 2, then the η rod points (the manifest's row order)."""
    return np.concatenate([[1.0, 0.0], np.arange(1, eta + 1) / (eta + 1)])


def paper_points_h(phi: np.ndarray, obstacles: np.ndarray, eta: int) -> np.ndarray:
    """(T, n_obstacles, 2 + η) h at the agents and the rod points [m]; phi (T, 4)."""
    phi = np.atleast_2d(phi)
    g = point_weights(eta)
    pts = g[None, :, None] * phi[:, None, 0:2] + (1 - g)[None, :, None] * phi[:, None, 2:4]
    if len(obstacles) == 0:
        return np.zeros((len(phi), 0, 2 + eta))
    return np.stack([np.linalg.norm(pts - ob[:2], axis=2) - ob[2] for ob in obstacles], axis=1)


def whole_rod_h(phi: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """(T, n_obstacles) distance of the whole segment p₁p₂ from each obstacle, minus r [m]."""
    phi = np.atleast_2d(phi)
    a, b = phi[:, 0:2], phi[:, 2:4]
    d = b - a
    out = np.empty((len(phi), len(obstacles)))
    for k, (qx, qy, r) in enumerate(obstacles):
        s = np.clip(np.einsum("ij,ij->i", np.array([qx, qy]) - a, d) / np.einsum("ij,ij->i", d, d), 0.0, 1.0)
        out[:, k] = np.linalg.norm(a + s[:, None] * d - np.array([qx, qy]), axis=1) - r
    return out


def minima(phi: np.ndarray, obstacles: np.ndarray, eta: int) -> dict:
    """Smallest h of the agents, of the paper's rod points and of the whole rod [m]."""
    if len(obstacles) == 0:
        inf = float("inf")
        return {"min_agent_h": inf, "min_coordination_h": inf, "min_whole_rod_h": inf}
    h = paper_points_h(phi, obstacles, eta)
    return {"min_agent_h": float(h[:, :, :2].min()),
            "min_coordination_h": float(h[:, :, 2:].min()) if eta else float("inf"),
            "min_whole_rod_h": float(whole_rod_h(phi, obstacles).min())}
