"""Whole-body QP with virtual constraints for one A1 (paper Sec. IV), 1 kHz.

Decision variables z = (v̇ ∈ R¹⁸, τ ∈ R¹², f ∈ R¹² (four feet), δ_b ∈ R⁶, δ_ℓ ∈ R¹²):

    min  ζ₁/2 ‖τ‖² + ζ₂/2 ‖f − f_des‖² + ζ₃/2 (‖δ_b‖² + ‖δ_ℓ‖²)
    s.t. D(q) v̇ + H(q, v) = B τ + Σ_ℓ J_ℓᵀ f_ℓ                         (full-order dynamics)
         J_c v̇ + J̇_c v = c̈_des − K_P^c (c − c_des) − K_D^c (ċ − ċ_des) + δ_b[0:3]   (COM)
         v̇_ω = −K_P^R log(R_desᵀ R) − K_D^R (ω − ω_des) + δ_b[3:6]     (trunk orientation)
         J_ℓ v̇ + J̇_ℓ v = p̈_ℓ,des − K_P^ℓ (p_ℓ − p_ℓ,des) − K_D^ℓ (ṗ_ℓ − ṗ_ℓ,des) + δ_ℓ  (swing feet)
         J_ℓ v̇ + J̇_ℓ v = 0 (δ_ℓ = 0)                                      (stance feet: no slip)
         |τ| ≤ 33.5 N m,  |f_x|, |f_y| ≤ μ f_z, f_z ≥ 0 (stance),  f_ℓ = 0 (swing)

The outputs y = (c, log(R_desᵀR), swing feet) make the virtual constraints ÿ = −K_P y −
K_D ẏ + δ; the orientation error is the rotation vector (no Euler-angle singularity; body
angular velocity v[3:6] makes its Jacobian [0 I 0]). The sparsity is fixed: contacts change
bounds only. PIQP dense, set up once, updated each tick. A failed or inaccurate solve is never
used: the controller sends the last good torques (then damping after 10 failures in a row),
always finite and clipped to the limits, and counts it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safecoop.models import a1

from .library import A1Terms
from .srb import log_so3

NV, NJ, NF = 18, 12, 12
IDX_VDOT, IDX_TAU, IDX_F = slice(0, 18), slice(18, 30), slice(30, 42)
IDX_DB, IDX_DL = slice(42, 48), slice(48, 60)
NZ = 60
EQ_TOLERANCE = 1e-6


@dataclass(frozen=True)
class WbcGains:
    kp_com: tuple = (100.0, 100.0, 200.0)  # [1/s²]
    kd_com: tuple = (20.0, 20.0, 28.0)  # [1/s]
    kp_rot: float = 200.0
    kd_rot: float = 28.0
    kp_swing: float = 600.0
    kd_swing: float = 50.0
    zeta_tau: float = 1e-4  # ζ₁ [1/(N m)²]
    zeta_force: float = 1.0  # ζ₂ [1/N²]: follow the MPC's forces closely
    zeta_slack: float = 1e-1  # ζ₃ on the COM and orientation slack [s⁴/m²]
    zeta_slack_swing: float = 1e2  # ζ₃ on the swing-foot slack [s⁴/m²]
    mu: float = 0.6


@dataclass
class WbcTargets:
    c: np.ndarray  # COM [m]
    c_dot: np.ndarray
    c_ddot: np.ndarray
    R: np.ndarray  # trunk orientation
    omega: np.ndarray  # angular velocity, world frame [rad/s]
    feet: np.ndarray  # (4, 3) [m] (swing feet; stance entries unused)
    feet_dot: np.ndarray
    feet_ddot: np.ndarray
    forces: np.ndarray  # (12,) from the MPC [N]


@dataclass
class WbcResult:
    status: str
    tau: np.ndarray  # always finite and within limits
    forces: np.ndarray | None
    vdot: np.ndarray | None


class WholeBodyController:
    def __init__(self, terms: A1Terms, gains: WbcGains = WbcGains()):
        self.terms, self.gains = terms, gains
        g = gains
        w = np.zeros(NZ)
        w[IDX_TAU] = g.zeta_tau
        w[IDX_F] = g.zeta_force
        w[IDX_DB] = g.zeta_slack
        w[IDX_DL] = g.zeta_slack_swing
        w[IDX_VDOT] = 1e-8  # regularization: v̇ is determined by the constraints anyway
        self._w = w
        self._P = np.asfortranarray(np.diag(w))
        self._c = np.zeros(NZ)
        self._A = np.zeros((18 + 6 + 12, NZ), order="F")
        self._b = np.zeros(36)
        # fixed parts of A: −B τ, −δ
        self._A[6:18, IDX_TAU] = -np.eye(NJ)
        self._A[18:24, IDX_DB] = -np.eye(6)
        self._A[24:36, IDX_DL] = -np.eye(12)
        self._A[21:24, 3:6] = np.eye(3)  # orientation rows act on v̇_ω
        pyramid = np.array([[1, 0, -g.mu], [-1, 0, -g.mu], [0, 1, -g.mu], [0, -1, -g.mu]], dtype=float)
        self._G = np.zeros((16, NZ), order="F")
        for leg in range(4):
            self._G[4 * leg:4 * leg + 4, 30 + 3 * leg:33 + 3 * leg] = pyramid
        self._h = np.zeros(16)
        self._lb = np.full(NZ, -np.inf)
        self._ub = np.full(NZ, np.inf)
        self._lb[IDX_TAU], self._ub[IDX_TAU] = -a1.TORQUE_LIMIT, a1.TORQUE_LIMIT
        self._solver = None
        self.last_tau = np.zeros(NJ)
        self.failures = 0
        self.ticks = 0
        self._failed_in_row = 0

    def solve(self, q: np.ndarray, v: np.ndarray, contact: np.ndarray, t: WbcTargets,
              evaluated: bool = False) -> WbcResult:
        """One tick; `evaluated` says self.terms already holds the terms at (q, v)."""
        g = self.gains
        T = self.terms if evaluated else self.terms(q, v)
        A, b = self._A, self._b
        # dynamics: D v̇ − B τ − Jᵀ f = −H
        A[0:18, IDX_VDOT] = T.D
        A[0:18, IDX_F] = -T.J_feet.T
        b[0:18] = -T.H
        # COM
        A[18:21, IDX_VDOT] = T.J_c
        kp, kd = np.asarray(g.kp_com), np.asarray(g.kd_com)
        c_dot = T.J_c @ v
        b[18:21] = t.c_ddot - kp * (T.c - t.c) - kd * (c_dot - t.c_dot) - T.Jdot_v_c
        # orientation (body frame)
        e_R = log_so3(t.R.T @ T.R)
        omega_des_body = T.R.T @ t.omega  # targets give ω in the world frame
        b[21:24] = -g.kp_rot * e_R - g.kd_rot * (v[3:6] - omega_des_body)
        # feet
        A[24:36, IDX_VDOT] = T.J_feet
        feet = T.p_feet.reshape(4, 3)
        feet_dot = (T.J_feet @ v).reshape(4, 3)
        stance = contact > 0
        acc = np.where(stance[:, None], 0.0,
                       t.feet_ddot - g.kp_swing * (feet - t.feet) - g.kd_swing * (feet_dot - t.feet_dot))
        b[24:36] = acc.ravel() - T.Jdot_v_feet
        # bounds: swing feet carry no force, stance feet have no slack
        f_lb = np.where(stance[:, None], [[-np.inf, -np.inf, 0.0]], 0.0).ravel()
        f_ub = np.where(stance[:, None], np.full((4, 3), np.inf), 0.0).ravel()
        self._lb[IDX_F], self._ub[IDX_F] = f_lb, f_ub
        dl = np.where(np.repeat(stance, 3), 0.0, np.inf)
        self._lb[IDX_DL], self._ub[IDX_DL] = -dl, dl
        self._c[:] = 0.0
        self._c[IDX_F] = -self._w[IDX_F] * t.forces
        return self._solve_qp()

    def _solve_qp(self) -> WbcResult:
        import piqp

        self.ticks += 1
        if self._solver is None:
            self._solver = piqp.DenseSolver()
            s = self._solver.settings
            s.verbose = False
            s.compute_timings = False
            s.preconditioner_reuse_on_update = True  # D and J change little between ticks
            self._solver.setup(self._P, self._c, self._A, self._b, self._G, None, self._h,
                               self._lb, self._ub)
            self._solved = piqp.PIQP_SOLVED
        else:
            self._solver.update(c=self._c, A=self._A, b=self._b, x_l=self._lb, x_u=self._ub)
        status = self._solver.solve()
        z = self._solver.result.x
        if status == self._solved and (np.abs(self._A @ z - self._b).max() <= EQ_TOLERANCE
                                       and (self._G @ z - self._h).max() <= 1e-6
                                       and np.all(np.isfinite(z))):
            tau = np.clip(z[IDX_TAU], -a1.TORQUE_LIMIT, a1.TORQUE_LIMIT)
            self.last_tau = tau
            self._failed_in_row = 0
            return WbcResult("solved", tau.copy(), z[IDX_F].copy(), z[IDX_VDOT].copy())
        self.failures += 1
        self._failed_in_row += 1
        # ordered fallback: resend the last good torques, then decay them towards zero
        if self._failed_in_row > 10:
            self.last_tau = 0.9 * self.last_tau
        why = "inaccurate" if status == self._solved else str(status).split(".")[-1]
        return WbcResult(why, self.last_tau.copy(), None, None)
