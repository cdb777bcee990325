"""Interconnected single-rigid-body (SRB) dynamics of the two A1s on a rod (paper Sec. III-B).

Per agent i the state is x_i = (p_i, v_i, ξ_i, ω_i) ∈ R¹²: COM position [m] and velocity
[m/s] in the world frame, the variational rotation coordinate ξ_i [rad] with

    R_i = R_i^op (I + [ξ_i]×)                      (first-order expansion of R^op exp([ξ]×))

and the body angular velocity ω_i [rad/s]. Inputs: the four foot forces f_i = (f_i^FL, f_i^FR,
f_i^RL, f_i^RR) [N] (world frame), foot contact flags c_i^ℓ ∈ {0, 1} and foot positions
r_i^ℓ [m] (inputs, not constants: the gait moves them), and the rod's Lagrange multiplier
λ [N/m]. The rod joins the mount points p_i^m = p_i + R_i b (b: body-frame offset [m]); by
virtual work it pushes agent i with (p_i^m − p_j^m) λ and agent j with the opposite force.

    ṗ_i = v_i
    v̇_i = (Σ_ℓ c^ℓ f^ℓ + (p_i^m − p_j^m) λ + F_i) / m + g
    ξ̇_i = ω_i + ½ ξ_i × ω_i                        (J_r(ξ)⁻¹ ω to first order; = ω at ξ = 0)
    ω̇_i = I⁻¹ (R_iᵀ τ_i − ω_i × I ω_i),  τ_i = Σ_ℓ c^ℓ (r^ℓ − p_i) × f^ℓ + (p_i^m − p_i) × (p_i^m − p_j^m) λ

with mass m [kg], body inertia I [kg m²] about the COM, g = (0, 0, −g) and F_i [N] a known
external force at the COM (world frame; a push the robot observes, `runtime/disturbance.py`:
it is constant over the 30 ms horizon, so it is a parameter, 0 unless the runtime sets it).
Each agent has its own parameters (mass, inertia, mount b, F_i): the pair functions take `params` = (agent 1's, agent 2's),
so two different robots can share a rod. The holonomic
constraint is Λ(x) = ‖d‖ = √ψ, d = p_1^m − p_2^m; along solutions Λ̈(x, f, λ) = 0. With
Ṙ = R[ω]× the mounts move as ṗ^m = v + R(ω × b) and p̈^m = v̇ + R(ω̇ × b + ω × (ω × b)), so

    Λ̇ = dᵀḋ / Λ,    Λ̈ = (ḋᵀḋ + dᵀd̈) / Λ − Λ̇² / Λ,

affine in (f, λ) through v̇ and ω̇. (Differentiating the first-order R_op(I + [ξ]×)b twice
instead drops the centripetal R[ω]×²b: ≈0.07 m/s² at 1 rad/s with a 7 cm mount.)

The MPC linearizes at the operating point (x̄, f̄, λ̄) and discretizes with forward Euler at
step Δt (paper eqs. for the LTV model and the linearized constraint):

    x_{k+1} = A x_k + B f_k + C λ_k + e,   A = I + Δt Γ_x, B = Δt Γ_f, C = Δt Γ_λ,
                                           e = Δt (Γ̄ − Γ_x x̄ − Γ_f f̄ − Γ_λ λ̄)     (= ε_op)
    L_x x_k + L_f f_k + L_λ λ_k + β = 0,   L_• = ∂Λ̈/∂•, β = Λ̈̄ − L_x x̄ − L_f f̄ − L_λ λ̄   (= β_op)

A single-agent variant (one robot, no rod, no λ) serves single-robot work. For N agents on any
rod graph (`formation_dynamics`: agent i pushed by Σ_r ±d_r λ_r, one Λ̈_r = 0 per rod) nothing
is generated per topology: `srb_agent_terms` (one agent's rates under a force at its mount) and
`srb_rod_terms` (one rod's Λ̈ given its ends' rates), with their Jacobians, are chained by
the runtime (`runtime/formation_srb.py`), and the tests check the chain against
`formation_dynamics` differentiated here.
"""

from __future__ import annotations

import casadi as ca

AGENT_STATE = ["px", "py", "pz", "vx", "vy", "vz", "xi_x", "xi_y", "xi_z", "wx", "wy", "wz"]
LEGS = ["FL", "FR", "RL", "RR"]
PARAMS = ["mass", "Ixx", "Iyy", "Izz", "Ixy", "Ixz", "Iyz", "gravity", "mount_x", "mount_y", "mount_z",
          "known_fx", "known_fy", "known_fz"]
N_PARAMS = len(PARAMS)


def skew(w):
    return ca.vertcat(ca.horzcat(0, -w[2], w[1]), ca.horzcat(w[2], 0, -w[0]), ca.horzcat(-w[1], w[0], 0))


def _inertia(params):
    Ixx, Iyy, Izz, Ixy, Ixz, Iyz = (params[k] for k in range(1, 7))
    return ca.vertcat(ca.horzcat(Ixx, Ixy, Ixz), ca.horzcat(Ixy, Iyy, Iyz), ca.horzcat(Ixz, Iyz, Izz))


def _rotation(R_op_flat, xi):
    R_op = ca.reshape(R_op_flat, 3, 3)  # column-major, like numpy's order="F"
    return R_op @ (ca.SX.eye(3) + skew(xi))


def mount_point(x_i, R_op_flat, params):
    """p^m = p + R b [m]."""
    R = _rotation(R_op_flat, x_i[6:9])
    return x_i[0:3] + R @ params[8:11]


def agent_rates(x_i, f_i, feet_i, contact_i, R_op_flat, params, extra_force, extra_point):
    """ẋ_i for one SRB under foot forces and an extra force applied at `extra_point` [m]."""
    p, v, xi, w = x_i[0:3], x_i[3:6], x_i[6:9], x_i[9:12]
    m, g = params[0], params[7]
    I = _inertia(params)
    R = _rotation(R_op_flat, xi)
    force = extra_force + params[11:14]  # the known force acts at the COM: no torque
    torque = ca.cross(extra_point - p, extra_force)
    for leg in range(4):
        f = contact_i[leg] * f_i[3 * leg:3 * leg + 3]
        force = force + f
        torque = torque + ca.cross(feet_i[3 * leg:3 * leg + 3] - p, f)
    v_dot = force / m + ca.vertcat(0, 0, -g)
    xi_dot = w + 0.5 * ca.cross(xi, w)
    w_dot = ca.solve(I, R.T @ torque - ca.cross(w, I @ w))
    return ca.vertcat(v, v_dot, xi_dot, w_dot)


def rod_acceleration(d, x_i, x_j, rates_i, rates_j, R_op_i, R_op_j, params_i, params_j):
    """(Λ, Λ̇, Λ̈) of the rod d = p_i^m − p_j^m between agents i and j, given their rates ẋ."""
    # Mount velocities and accelerations from the rigid-body kinematics, Ṙ = R[ω]×, not from
    # differentiating the first-order R_op(I + [ξ]×) (that loses the centripetal R[ω]×²b).
    d_dot, d_ddot = ca.SX.zeros(3), ca.SX.zeros(3)
    for x, R_flat, rates, params, sign in ((x_i, R_op_i, rates_i, params_i, 1.0),
                                           (x_j, R_op_j, rates_j, params_j, -1.0)):
        R, b = _rotation(R_flat, x[6:9]), params[8:11]
        w, v_dot, w_dot = x[9:12], rates[3:6], rates[9:12]
        d_dot = d_dot + sign * (x[3:6] + R @ ca.cross(w, b))
        d_ddot = d_ddot + sign * (v_dot + R @ (ca.cross(w_dot, b) + ca.cross(w, ca.cross(w, b))))
    Lam = ca.norm_2(d)
    Lam_dot = ca.dot(d, d_dot) / Lam
    Lam_ddot = (ca.dot(d_dot, d_dot) + ca.dot(d, d_ddot)) / Lam - Lam_dot**2 / Lam
    return Lam, Lam_dot, Lam_ddot


def pair_dynamics(x, f, lam, feet, contact, R_op, params):
    """Γ(x, f, λ) ∈ R²⁴ and (Λ, Λ̇, Λ̈) of the interconnected pair."""
    x1, x2 = x[0:12], x[12:24]
    params1, params2 = params[0:N_PARAMS], params[N_PARAMS:2 * N_PARAMS]
    m1 = mount_point(x1, R_op[0:9], params1)
    m2 = mount_point(x2, R_op[9:18], params2)
    d = m1 - m2
    gamma = ca.vertcat(
        agent_rates(x1, f[0:12], feet[0:12], contact[0:4], R_op[0:9], params1, d * lam, m1),
        agent_rates(x2, f[12:24], feet[12:24], contact[4:8], R_op[9:18], params2, -d * lam, m2))
    Lam, Lam_dot, Lam_ddot = rod_acceleration(d, x1, x2, gamma[0:12], gamma[12:24], R_op[0:9], R_op[9:18],
                                              params1, params2)
    return gamma, Lam, Lam_dot, Lam_ddot


def formation_dynamics(x, f, lam, feet, contact, R_op, params, rods):
    """Γ(x, f, λ) ∈ R¹²ᴺ and Λ̈ ∈ Rᴹ of N agents on the rods `rods` ((i, j), 0-based): agent i
    is pushed by Σ_r σ_ir d_r λ_r at its mount (σ_ir = +1 at the rod's first end, −1 at its
    second), the pair's force rod by rod. For verification (tests, the notebook): the runtime
    assembles the same model from the per-agent and per-rod terms below (`runtime.formation_srb`)."""
    n = x.shape[0] // 12
    xs = [x[12 * i:12 * i + 12] for i in range(n)]
    Rs = [R_op[9 * i:9 * i + 9] for i in range(n)]
    ps = [params[N_PARAMS * i:N_PARAMS * (i + 1)] for i in range(n)]
    mounts = [mount_point(xs[i], Rs[i], ps[i]) for i in range(n)]
    force = [ca.SX.zeros(3) for _ in range(n)]
    for r, (i, j) in enumerate(rods):
        d = mounts[i] - mounts[j]
        force[i] = force[i] + d * lam[r]
        force[j] = force[j] - d * lam[r]
    rates = [agent_rates(xs[i], f[12 * i:12 * i + 12], feet[12 * i:12 * i + 12], contact[4 * i:4 * i + 4], Rs[i],
                         ps[i], force[i], mounts[i]) for i in range(n)]
    Lam_ddot = [rod_acceleration(mounts[i] - mounts[j], xs[i], xs[j], rates[i], rates[j], Rs[i], Rs[j], ps[i],
                                 ps[j])[2] for i, j in rods]
    return ca.vertcat(*rates), ca.vertcat(*Lam_ddot)


def single_dynamics(x, f, feet, contact, R_op, params):
    zero = ca.SX.zeros(3)
    return agent_rates(x, f, feet, contact, R_op, params, zero, x[0:3])


def build_functions() -> list[ca.Function]:
    return [*_pair_functions(), *_single_functions(), *_formation_terms()]


def _formation_terms() -> list[ca.Function]:
    """One agent's rates under a force at its mount, and one rod's Λ̈ given the two agents'
    rates, with their Jacobians: the runtime chains them into the model of any rod graph
    (`formation_dynamics` is what they must equal)."""
    x, f, feet, contact = ca.SX.sym("x", 12), ca.SX.sym("f", 12), ca.SX.sym("feet", 12), ca.SX.sym("contact", 4)
    R_op, params, force = ca.SX.sym("R_op", 9), ca.SX.sym("params", N_PARAMS), ca.SX.sym("force", 3)
    mount = mount_point(x, R_op, params)
    rates = agent_rates(x, f, feet, contact, R_op, params, force, mount)
    agent = ca.Function(
        "srb_agent_terms", [x, f, feet, contact, R_op, params, force],
        [rates, ca.jacobian(rates, x), ca.jacobian(rates, f), ca.jacobian(rates, force), ca.jacobian(mount, x)],
        ["x", "f", "feet", "contact", "R_op", "params", "force"],
        ["xdot", "dxdot_dx", "dxdot_df", "dxdot_dforce", "dmount_dx"])
    ends = [(ca.SX.sym(f"x_{e}", 12), ca.SX.sym(f"xdot_{e}", 12), ca.SX.sym(f"R_op_{e}", 9),
             ca.SX.sym(f"params_{e}", N_PARAMS)) for e in "ij"]
    (xi, ri, Ri, pi), (xj, rj, Rj, pj) = ends
    d = mount_point(xi, Ri, pi) - mount_point(xj, Rj, pj)
    Lam_ddot = rod_acceleration(d, xi, xj, ri, rj, Ri, Rj, pi, pj)[2]
    rod = ca.Function(
        "srb_rod_terms", [xi, xj, ri, rj, Ri, Rj, pi, pj],
        [Lam_ddot, *(ca.jacobian(Lam_ddot, v) for v in (xi, xj, ri, rj))],
        ["x_i", "x_j", "xdot_i", "xdot_j", "R_op_i", "R_op_j", "params_i", "params_j"],
        ["Lambda_ddot", "dLddot_dx_i", "dLddot_dx_j", "dLddot_dxdot_i", "dLddot_dxdot_j"])
    return [agent, rod]


def _pair_functions() -> list[ca.Function]:
    x, f, lam = ca.SX.sym("x", 24), ca.SX.sym("f", 24), ca.SX.sym("lam", 1)
    feet, contact = ca.SX.sym("feet", 24), ca.SX.sym("contact", 8)
    R_op, params, dt = ca.SX.sym("R_op", 18), ca.SX.sym("params", 2 * N_PARAMS), ca.SX.sym("dt", 1)
    gamma, Lam, Lam_dot, Lam_ddot = pair_dynamics(x, f, lam, feet, contact, R_op, params)
    Gx, Gf, Gl = (ca.jacobian(gamma, v) for v in (x, f, lam))
    Lx, Lf, Ll = (ca.jacobian(Lam_ddot, v) for v in (x, f, lam))
    A = ca.SX.eye(24) + dt * Gx
    B, C = dt * Gf, dt * Gl
    e = dt * (gamma - Gx @ x - Gf @ f - Gl @ lam)
    beta = Lam_ddot - Lx @ x - Lf @ f - Ll @ lam
    args, names = [x, f, lam, feet, contact, R_op, params], ["x", "f", "lam", "feet", "contact", "R_op", "params"]
    return [
        ca.Function("srb_pair_dynamics", args, [gamma, Lam, Lam_dot, Lam_ddot, Gl, Ll], names,
                    ["xdot", "Lambda", "Lambda_dot", "Lambda_ddot", "dxdot_dlam", "dLddot_dlam"]),
        ca.Function("srb_pair_jacobians", args, [Gx, Gf, Gl, Lx, Lf, Ll], names,
                    ["dxdot_dx", "dxdot_df", "dxdot_dlam", "dLddot_dx", "dLddot_df", "dLddot_dlam"]),
        # The MPC's discrete LTV step; sparse outputs (structural pattern in manifest.json).
        ca.Function("srb_pair_discrete", args + [dt], [A, B, C, e, Lx, Lf, Ll, beta], names + ["dt"],
                    ["A", "B", "C", "e", "Lx", "Lf", "Llam", "beta"]),
    ]


def _single_functions() -> list[ca.Function]:
    dt = ca.SX.sym("dt", 1)
    xs, fs = ca.SX.sym("x", 12), ca.SX.sym("f", 12)
    feet_s, contact_s, R_op_s = ca.SX.sym("feet", 12), ca.SX.sym("contact", 4), ca.SX.sym("R_op", 9)
    params_s = ca.SX.sym("params", N_PARAMS)
    gamma_s = single_dynamics(xs, fs, feet_s, contact_s, R_op_s, params_s)
    Gx_s, Gf_s = ca.jacobian(gamma_s, xs), ca.jacobian(gamma_s, fs)
    args_s = [xs, fs, feet_s, contact_s, R_op_s, params_s]
    names_s = ["x", "f", "feet", "contact", "R_op", "params"]
    return [
        ca.Function("srb_single_dynamics", args_s, [gamma_s], names_s, ["xdot"]),
        ca.Function("srb_single_discrete", args_s + [dt],
                    [ca.SX.eye(12) + dt * Gx_s, dt * Gf_s, dt * (gamma_s - Gx_s @ xs - Gf_s @ fs)],
                    names_s + ["dt"], ["A", "B", "e"]),
    ]
