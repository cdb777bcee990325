"""Symbolic CBFs of the safety-critical planner (paper Sec. II and III-A).

Reduced-order model: two planar agents with positions φ = (x1, y1, x2, y2) [m] whose
velocities φ̇ = u [m/s] are the planner's decision variable. The rod mounts are the agents'
positions, p_1 = (x1, y1), p_2 = (x2, y2), and the rod vector is d = p_1 − p_2.

For every obstacle z with centre q_z [m] and radius r_z [m]:

    h_i^z(φ)        = ‖p_i − q_z‖ − r_z                       i ∈ {1, 2}        [m]
    h_co^{c,z}(φ)   = ‖ρ_c − q_z‖ − r_z,  ρ_c = γ_c p_1 + (1 − γ_c) p_2           [m]

with the η interior rod points γ_c = c / (η + 1), c = 1 … η (the agents themselves, γ = 0
and 1, are covered by h_i^z). For the rod of squared length ψ [m²] and relaxation ε [-]
(ISSf form, paper eq. for the relaxed holonomic CBFs):

    h_hc^1(φ) = ‖d‖² − ψ + ψ ε          h_hc^2(φ) = ψ − ‖d‖² + ψ ε                [m²]

so {h_hc^1 ≥ 0, h_hc^2 ≥ 0} is the band (1 − ε) ψ ≤ ‖d‖² ≤ (1 + ε) ψ.

The planner's constraint rows are ∇h(φ)ᵀ u ≥ −α h(φ), written G u ≤ b with G = −∇hᵀ and
b = α h. Under sampled-data execution (u held for one period Δt, φ⁺ = φ + Δt u) every
obstacle CBF and h_hc^1 are convex in φ, so h(φ⁺) ≥ h + Δt ∇hᵀu ≥ (1 − αΔt) h: the
continuous-time row is already a discrete-time CBF. h_hc^2 is concave:

    h_hc^2(φ⁺) = h_hc^2 − 2Δt dᵀw − Δt² ‖w‖²,     w = u_1 − u_2  [m/s]

and the dropped term Δt²‖w‖² is what lets plain forward Euler leave the band. The
sampled-data rows (`rod_rows_sampled`) close that gap with a margin: they bound the
tangential relative speed |tᵀw| ≤ W (t ⟂ d, unit), note that the two band rows bound the
radial one by |nᵀw| ≤ α ψ ε / ‖d‖_min, and require

    2 dᵀw ≤ α h_hc^2 − Δt (W² + (α ψ ε)² / ((1 − ε) ψ)),

which implies h_hc^2(φ⁺) ≥ (1 − αΔt) h_hc^2 for every u that satisfies all four rows.
The rows are feasible whenever α · 2ψε ≥ Δt W² (the band is wide enough for one step).
"""

from __future__ import annotations

import casadi as ca

# Vector layouts shared by C, Python and tests (also written into manifest.json).
PHI_LAYOUT = ["x1", "y1", "x2", "y2"]  # [m]
OBSTACLE_LAYOUT = ["qx", "qy", "r"]  # [m]
ROD_LAYOUT = ["psi", "eps"]  # [m^2], [-]
SAMPLED_LAYOUT = ["psi", "eps", "alpha_hc", "dt", "w_max"]  # [m^2], [-], [1/s], [s], [m/s]

DEFAULT_ETA = 4


def coordination_weights(eta: int) -> list[float]:
    """γ_c = c/(η+1), c = 1…η: evenly spaced interior points of the rod."""
    return [c / (eta + 1) for c in range(1, eta + 1)]


def obstacle_cbfs(phi: ca.SX, obstacle: ca.SX, eta: int) -> ca.SX:
    """Stack (h_1^z, h_2^z, h_co^{1,z}, …, h_co^{η,z}) for one obstacle; shape (2+η, 1) [m]."""
    p1, p2 = phi[0:2], phi[2:4]
    q, r = obstacle[0:2], obstacle[2]
    points = [p1, p2] + [g * p1 + (1 - g) * p2 for g in coordination_weights(eta)]
    return ca.vertcat(*[ca.norm_2(p - q) - r for p in points])


def rod_cbfs(phi: ca.SX, rod: ca.SX) -> ca.SX:
    """(h_hc^1, h_hc^2) of the relaxed holonomic constraint; shape (2, 1) [m²]."""
    d = phi[0:2] - phi[2:4]
    psi, eps = rod[0], rod[1]
    dd = ca.dot(d, d)
    return ca.vertcat(dd - psi + psi * eps, psi - dd + psi * eps)


def rod_rows_sampled(phi: ca.SX, sampled: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Sampled-data rod rows G u ≤ b (4 × 4, 4): h_hc^1, h_hc^2 with margin, ±tangential bound."""
    psi, eps, alpha, dt, w_max = (sampled[k] for k in range(5))
    h = rod_cbfs(phi, ca.vertcat(psi, eps))
    grad = ca.jacobian(h, phi)
    d = phi[0:2] - phi[2:4]
    t = ca.vertcat(-d[1], d[0]) / ca.norm_2(d)
    w_radial_max_sq = (alpha * psi * eps) ** 2 / ((1 - eps) * psi)
    margin = dt * (w_max**2 + w_radial_max_sq)  # [m²/s]
    tangential = ca.horzcat(t.T, -t.T)  # tᵀ(u_1 − u_2)
    G = ca.vertcat(-grad, tangential, -tangential)
    b = ca.vertcat(alpha * h[0], alpha * h[1] - margin, w_max, w_max)
    return G, b


def build_functions(eta: int = DEFAULT_ETA) -> list[ca.Function]:
    """The CasADi functions the planner needs, in emission order."""
    phi = ca.SX.sym("phi", 4)
    obstacle = ca.SX.sym("obstacle", 3)
    rod = ca.SX.sym("rod", 2)
    sampled = ca.SX.sym("sampled", 5)

    # Outputs are densified: the C glue and the runtime read full column-major blocks.
    h_obs = obstacle_cbfs(phi, obstacle, eta)
    h_rod = rod_cbfs(phi, rod)
    G_sd, b_sd = (ca.densify(e) for e in rod_rows_sampled(phi, sampled))
    return [
        ca.Function("cbf_obstacle", [phi, obstacle], [h_obs, ca.densify(ca.jacobian(h_obs, phi))],
                    ["phi", "obstacle"], ["h", "dh_dphi"]),
        ca.Function("cbf_rod", [phi, rod], [h_rod, ca.densify(ca.jacobian(h_rod, phi))],
                    ["phi", "rod"], ["h", "dh_dphi"]),
        ca.Function("rod_rows_sampled", [phi, sampled], [G_sd, b_sd],
                    ["phi", "sampled"], ["G", "b"]),
    ]
