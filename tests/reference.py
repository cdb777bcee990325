"""Independent numpy formulas of the planner's CBFs (no CasADi, no generated code).

Tests check the generated library and the closed loop against these.
"""

import numpy as np


def coordination_weights(eta):
    return np.arange(1, eta + 1) / (eta + 1)


def rod_points(phi, eta):
    """(2+η, 2): agent 1, agent 2, then ρ_c = γ_c p1 + (1 − γ_c) p2."""
    p1, p2 = phi[0:2], phi[2:4]
    g = coordination_weights(eta)[:, None]
    return np.vstack([p1, p2, g * p1 + (1 - g) * p2])


def obstacle_h(phi, obstacle, eta):
    q, r = np.asarray(obstacle[:2]), obstacle[2]
    return np.linalg.norm(rod_points(phi, eta) - q, axis=1) - r


def obstacle_grad(phi, obstacle, eta):
    """Analytic ∇h (2+η, 4): for point ρ = a p1 + b p2, ∇h = (a n, b n), n = (ρ − q)/‖ρ − q‖."""
    q = np.asarray(obstacle[:2])
    weights = np.vstack([[1.0, 0.0], [0.0, 1.0]] + [[g, 1 - g] for g in coordination_weights(eta)])
    pts = rod_points(phi, eta)
    n = (pts - q) / np.linalg.norm(pts - q, axis=1, keepdims=True)
    return np.hstack([weights[:, :1] * n, weights[:, 1:] * n])


def rod_h(phi, psi, eps):
    dd = np.sum((phi[0:2] - phi[2:4]) ** 2)
    return np.array([dd - psi + psi * eps, psi - dd + psi * eps])


def rod_grad(phi):
    d = phi[0:2] - phi[2:4]
    g = np.concatenate([2 * d, -2 * d])
    return np.vstack([g, -g])


def all_h(phi, obstacles, eta, psi, eps):
    """Every CBF value in the generated layout: obstacle blocks, then h_hc^1, h_hc^2."""
    blocks = [obstacle_h(phi, ob, eta) for ob in obstacles]
    return np.concatenate(blocks + [rod_h(phi, psi, eps)])


def trajectory_obstacle_h(phi_traj, obstacles, eta):
    """(T, D, 2+η) obstacle CBFs along a trajectory (vectorised)."""
    p1, p2 = phi_traj[:, None, 0:2], phi_traj[:, None, 2:4]
    g = np.concatenate([[1.0, 0.0], coordination_weights(eta)])[None, :, None]
    pts = g * p1 + (1 - g) * p2  # γ=1 → agent 1, γ=0 → agent 2
    out = []
    for qx, qy, r in obstacles:
        out.append(np.linalg.norm(pts - np.array([qx, qy]), axis=2) - r)
    return np.stack(out, axis=1)
