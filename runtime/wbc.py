"""Whole-body QP with virtual constraints for one quadruped (paper Sec. IV), 1 kHz.

Decision variables (v̇ ∈ R¹⁸, τ ∈ R¹², f ∈ R¹² (four feet), δ_b ∈ R⁶, δ_ℓ ∈ R¹²):

    min  ζ₁/2 ‖τ‖² + ζ₂/2 ‖f − f_des‖² + ζ₃/2 (‖δ_b‖² + ‖δ_ℓ‖²)
    s.t. (D(q) + D_a) v̇ + H(q, v) + H_a = B τ + Σ_ℓ J_ℓᵀ f_ℓ            (full-order dynamics)
         J_c v̇ + J̇_c v = c̈_des − K_P^c (c − c_des) − K_D^c (ċ − ċ_des) + δ_b[0:3]   (COM)
         v̇_ω = −K_P^R log(R_desᵀ R) − K_D^R (ω − ω_des) + δ_b[3:6]     (trunk orientation)
         J_ℓ v̇ + J̇_ℓ v = p̈_ℓ,des − K_P^ℓ (p_ℓ − p_ℓ,des) − K_D^ℓ (ṗ_ℓ − ṗ_ℓ,des) + δ_ℓ  (swing feet)
         J_ℓ v̇ + J̇_ℓ v = 0 (δ_ℓ = 0)                                      (stance feet: no slip)
         |τ_j| ≤ τ_max,j (the URDF's, A1 33.5 N m),  |f_a| + |f_b| ≤ μ f_z (stance),  f_ℓ = 0 (swing)

D_a = diag(0₆, I_a), H_a = (0₆, d_a q̇) are the actuators beyond the URDF's links (rotor
inertia reflected through the gearbox I_a [kg m²], gearbox damping d_a [N m s/rad],
`models/robots/`): without them a swing leg, whose rotors' inertia is 3–5× its calf's, follows its
planned acceleration ≈25 ms late and lands late. (MuJoCo's 0.1 N m dry gearbox friction is
not modelled.) τ and δ_b are defined by equalities, so the QP is solved in z = (v̇, f, δ_ℓ) ∈ R⁴² with them
substituted (same optimum, (42/60)³ of the factorization cost). The outputs
y = (c, log(R_desᵀR), swing feet) make the virtual constraints ÿ = −K_P y −
K_D ẏ + δ; the orientation error is the rotation vector (no Euler-angle singularity; body
angular velocity v[3:6] makes its Jacobian [0 I 0]). The structure is fixed: contacts change
bounds only. By default the whole tick is the robot's generated C (`GeneratedWbcTick`: the
equalities eliminated by a QR, a dual active set in the remaining 12 dimensions, ≈19 µs with
the terms); the numpy assembly above with DAQP (≈35 µs for the solve) or PIQP (≈90 µs) stays
selectable as the reference. A failed or inaccurate solve is never
used: the controller sends the last good torques (then damping after 10 failures in a row),
always finite and clipped to the limits, and counts it.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import numpy as np

from safecoop.models import robot as robots
from safecoop.models.world import GROUND_FRICTION, friction_pyramid

from .library import RobotTerms
from .srb import cross3, log_so3

WORLD_X = (1.0, 0.0)  # the friction axis without a push: the pyramid of the world's x and y

NV, NJ, NF = 18, 12, 12
# z = (v̇, f, δ_ℓ): τ = S((D + D_a) v̇ + H + H_a − Jᵀ f) and the COM/orientation slack δ_b = J_b v̇ − r_b are
# eliminated (they are defined by equalities), which leaves the same optimum in 42 variables.
IDX_VDOT, IDX_F, IDX_DL = slice(0, 18), slice(18, 30), slice(30, 42)
IDX_VF = slice(0, 30)
NZ = 42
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
    mu: float = GROUND_FRICTION
    # "generated": the whole tick in the robot's generated C (`GeneratedWbcTick`); the reference
    # paths assemble in numpy and solve with "daqp" (dual active set) or "piqp" (interior point)
    solver: str = "generated"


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
    # a known external force on the trunk (e.g. the rod's (p_i − p_j)λ from the MPC) [N], world
    # frame, applied at `external_point` in the base frame [m]
    external_force: np.ndarray | None = None
    external_point: np.ndarray | None = None
    # the friction pyramid's axis (cos θ, sin θ), world frame (`models.world.friction_pyramid`);
    # None: the world's x
    friction_axis: np.ndarray | None = None


@dataclass
class WbcResult:
    status: str
    tau: np.ndarray  # always finite and within limits
    forces: np.ndarray | None
    vdot: np.ndarray | None


class WbcIO(ctypes.Structure):
    """`safecoop_<robot>_wbc_io` of the generated robot header (field order and types as there)."""

    _p, _d, _i = ctypes.c_void_p, ctypes.c_double, ctypes.c_int
    _fields_ = [("q", _p), ("v", _p), ("contact", _p), ("c", _p), ("c_dot", _p), ("c_ddot", _p),
                ("R", _p), ("omega", _p), ("feet", _p), ("feet_dot", _p), ("feet_ddot", _p),
                ("forces", _p), ("has_external", _i), ("external_force", _p), ("external_point", _p),
                ("kp_com", _p), ("kd_com", _p), ("kp_rot", _d), ("kd_rot", _d), ("kp_swing", _d),
                ("kd_swing", _d), ("zeta_tau", _d), ("zeta_force", _d), ("zeta_slack", _d),
                ("zeta_slack_swing", _d), ("mu", _d), ("friction_axis", _p), ("tau_max", _p), ("armature", _d),
                ("damping", _d), ("tau", _p), ("forces_out", _p), ("vdot", _p), ("iterations", _i),
                ("terms_given", _i), ("D", _p), ("H", _p), ("p_feet", _p), ("J_feet", _p),
                ("Jdot_v_feet", _p), ("com", _p), ("J_com", _p), ("Jdot_v_com", _p), ("R_base", _p)]


class GeneratedWbcTick:
    """One preallocated call of the generated `safecoop_<robot>_wbc` (terms, assembly, solve
    and acceptance in C): the targets are copied into fixed buffers, one call, one status."""

    STATUS = ("solved", "infeasible", "max_iter", "numerics", "inaccurate", "terms failed")
    # the buffer's layout: name → length; the inputs first, in the order `__call__` writes them
    LAYOUT = (("q", 19), ("v", 18), ("contact", 4), ("c", 3), ("c_dot", 3), ("c_ddot", 3), ("R", 9),
              ("omega", 3), ("feet", 12), ("feet_dot", 12), ("feet_ddot", 12), ("forces", 12),
              ("external_force", 3), ("external_point", 3), ("kp_com", 3), ("kd_com", 3),
              ("friction_axis", 2), ("tau_max", 12), ("tau", 12), ("forces_out", 12), ("vdot", 18))

    def __init__(self, library, robot, gains: WbcGains, terms=None):
        """`terms` (a `RobotTerms`): where `__call__(…, evaluated=True)` finds the terms at (q, v)."""
        self.buffer = np.zeros(sum(n for _, n in self.LAYOUT))
        self.views, start = {}, 0
        for name, n in self.LAYOUT:
            self.views[name] = self.buffer[start:start + n]
            start += n
        b = self.views
        b["kp_com"][:], b["kd_com"][:], b["tau_max"][:] = gains.kp_com, gains.kd_com, robot.torque_limits
        b["friction_axis"][:] = WORLD_X
        self._axis = b["friction_axis"]
        ptr = {name: view.ctypes.data for name, view in b.items()}
        self.io = WbcIO(**ptr, has_external=0, kp_rot=gains.kp_rot, kd_rot=gains.kd_rot,
                        kp_swing=gains.kp_swing, kd_swing=gains.kd_swing, zeta_tau=gains.zeta_tau,
                        zeta_force=gains.zeta_force, zeta_slack=gains.zeta_slack,
                        zeta_slack_swing=gains.zeta_slack_swing, mu=gains.mu,
                        armature=robot.joint_armature, damping=robot.joint_damping, iterations=0)
        if terms is not None:
            for field, array in (("D", terms.D), ("H", terms.H), ("p_feet", terms.p_feet),
                                 ("J_feet", terms.J_feet), ("Jdot_v_feet", terms.Jdot_v_feet),
                                 ("com", terms.c), ("J_com", terms.J_c), ("Jdot_v_com", terms.Jdot_v_c),
                                 ("R_base", terms.R)):
                setattr(self.io, field, array.ctypes.data)
        self._has_terms = terms is not None
        self._io = ctypes.byref(self.io)
        fn = getattr(library.lib, f"{library.name}_wbc")
        fn.restype, fn.argtypes = ctypes.c_int, [ctypes.POINTER(WbcIO)]
        self._fn = fn
        inputs = sum(n for _, n in self.LAYOUT[:self.LAYOUT.index(("forces", 12)) + 1])
        self._inputs = self.buffer[:inputs]  # what `__call__` concatenates, in LAYOUT order
        self._external = self.buffer[inputs:inputs + 6]  # external_force, external_point
        start = sum(n for name, n in self.LAYOUT[:[name for name, _ in self.LAYOUT].index("tau")])
        self.outputs = self.buffer[start:start + 42]  # tau, forces_out, vdot (contiguous in LAYOUT)

    def __call__(self, q, v, contact, t: WbcTargets, evaluated: bool = False) -> str:
        """Copy the state and targets in (one concatenation), call, return the status;
        `evaluated`: the `terms` given at construction already hold the terms at (q, v)."""
        self.io.terms_given = evaluated and self._has_terms
        # the .ravel() method: 0.08 µs a call against np.ravel's 0.4
        np.concatenate((q, v, contact, t.c, t.c_dot, t.c_ddot, t.R.ravel(), t.omega, t.feet.ravel(),
                        t.feet_dot.ravel(), t.feet_ddot.ravel(), t.forces), out=self._inputs)
        if t.external_force is None:
            self.io.has_external = 0
        else:
            self.io.has_external = 1
            np.concatenate((t.external_force, t.external_point), out=self._external)
        self._axis[:] = WORLD_X if t.friction_axis is None else t.friction_axis
        return self.STATUS[self._fn(self._io)]


class WholeBodyController:
    def __init__(self, terms: RobotTerms, gains: WbcGains = WbcGains(), robot: robots.Robot | None = None):
        self.terms, self.gains = terms, gains
        self.robot = robot or robots.load(terms.library.name.removeprefix("safecoop_"))
        self._tau_max = self.robot.torque_limit_array
        g = gains
        base = np.zeros(NZ)
        base[IDX_VDOT] = 1e-8  # regularization: v̇ is determined by the constraints anyway
        base[IDX_F] = g.zeta_force
        base[IDX_DL] = g.zeta_slack_swing
        self._P0 = np.diag(base)
        self._P = np.asfortranarray(self._P0.copy())
        self._c = np.zeros(NZ)
        # equalities: base rows of the dynamics (6), feet (12)
        self._A = np.zeros((18, NZ), order="F")
        self._A[6:18, IDX_DL] = -np.eye(12)
        self._b = np.zeros(18)
        # inequalities: torque limits (12, two-sided) and the friction pyramid (16)
        self._G = np.zeros((28, NZ), order="F")
        self._pyramid_axis = None
        self._set_pyramids(WORLD_X)
        self._h_l = np.full(28, -np.inf)
        self._h_u = np.zeros(28)
        self._lb = np.full(NZ, -np.inf)
        self._ub = np.full(NZ, np.inf)
        self._Jb = np.zeros((6, NV))
        self._Jb[3:6, 3:6] = np.eye(3)
        self._M_tau = np.zeros((NJ, 30))
        self._h_tau = np.zeros(NJ)
        self._armature_diagonal = (np.arange(NJ), 6 + np.arange(NJ))  # (row, column) in M_τ
        if gains.solver not in ("generated", "daqp", "piqp"):
            raise ValueError(f"WBC solver must be generated, daqp or piqp, got {gains.solver!r}")
        self._tick = (GeneratedWbcTick(terms.library, self.robot, gains, terms)
                      if gains.solver == "generated" else None)
        # DAQP takes bounds first, then the rows (equalities flagged by `sense`)
        self._stack = np.zeros((18 + 28, NZ))
        self._bu = np.zeros(NZ + 46)
        self._bl = np.zeros(NZ + 46)
        self._sense = np.zeros(NZ + 46, dtype=np.int32)
        self._sense[NZ:NZ + 18] = 5  # DAQP: equality
        self._solver = None
        self.last_tau = np.zeros(NJ)
        self.failures = 0
        self.ticks = 0
        self._failed_in_row = 0

    def _set_pyramids(self, axis) -> None:
        """The reference QP's friction rows about `axis` (cos θ, sin θ), when it changed."""
        axis = tuple(axis)
        if axis != self._pyramid_axis:
            pyramid = friction_pyramid(self.gains.mu, axis)
            for leg in range(4):
                self._G[12 + 4 * leg:16 + 4 * leg, 18 + 3 * leg:21 + 3 * leg] = pyramid
            self._pyramid_axis = axis

    def solve(self, q: np.ndarray, v: np.ndarray, contact: np.ndarray, t: WbcTargets,
              evaluated: bool = False) -> WbcResult:
        """One tick; `evaluated` says self.terms already holds the terms at (q, v) (the
        generated tick evaluates them itself, in C)."""
        if self._tick is not None:
            status = self._tick(q, v, contact, t, evaluated)
            fallback = self.record(status, self._tick.outputs[0:12])
            if fallback is not None:
                return WbcResult(status, fallback, None, None)
            result = self._tick.outputs.copy()  # τ, forces, v̇: one copy, then views
            return WbcResult("solved", result[0:12], result[12:24], result[24:42])
        g = self.gains
        self._set_pyramids(WORLD_X if t.friction_axis is None else t.friction_axis)
        T = self.terms if evaluated else self.terms(q, v)
        A, b, G = self._A, self._b, self._G
        # τ = M_τ (v̇, f) + h_τ
        M_tau = self._M_tau
        M_tau[:, IDX_VDOT] = T.D[6:18]
        M_tau[self._armature_diagonal] += self.robot.joint_armature
        M_tau[:, IDX_F] = -T.J_feet[:, 6:18].T
        h_tau = self._h_tau
        np.multiply(v[6:18], self.robot.joint_damping, out=h_tau)
        h_tau += T.H[6:18]
        # base dynamics: D_b v̇ − J_bᵀ f = −H_b
        A[0:6, IDX_VDOT] = T.D[0:6]
        A[0:6, IDX_F] = -T.J_feet[:, 0:6].T
        b[0:6] = -T.H[0:6]
        if t.external_force is not None:
            # base rows of J_mᵀ F, J_m = R [I, −[r]×, 0] (base-frame linear/angular velocity)
            F_body = T.R.T @ t.external_force
            b[0:3] += F_body
            b[3:6] += cross3(t.external_point, F_body)
        # feet: J_ℓ v̇ − δ_ℓ = a_ℓ − J̇_ℓ v
        A[6:18, IDX_VDOT] = T.J_feet
        feet = T.p_feet.reshape(4, 3)
        feet_dot = (T.J_feet @ v).reshape(4, 3)
        stance = contact > 0
        acc = np.where(stance[:, None], 0.0,
                       t.feet_ddot - g.kp_swing * (feet - t.feet) - g.kd_swing * (feet_dot - t.feet_dot))
        b[6:18] = acc.ravel() - T.Jdot_v_feet
        # COM and orientation outputs: J_b v̇ = r_b (+ slack, penalized)
        self._Jb[0:3] = T.J_c
        kp, kd = np.asarray(g.kp_com), np.asarray(g.kd_com)
        e_R = log_so3(t.R.T @ T.R)
        omega_des_body = T.R.T @ t.omega  # targets give ω in the world frame
        r_b = np.concatenate([
            t.c_ddot - kp * (T.c - t.c) - kd * (T.J_c @ v - t.c_dot) - T.Jdot_v_c,
            -g.kp_rot * e_R - g.kd_rot * (v[3:6] - omega_des_body)])
        # cost: ζ₁/2‖τ‖² + ζ₂/2‖f − f_des‖² + ζ₃/2‖J_b v̇ − r_b‖² + ζ₃'/2‖δ_ℓ‖²
        P = self._P
        P[:] = self._P0
        P[IDX_VF, IDX_VF] += g.zeta_tau * (M_tau.T @ M_tau)
        P[IDX_VDOT, IDX_VDOT] += g.zeta_slack * (self._Jb.T @ self._Jb)
        c = self._c
        c[:] = 0.0
        c[IDX_VF] = g.zeta_tau * (M_tau.T @ h_tau)
        c[IDX_VDOT] -= g.zeta_slack * (self._Jb.T @ r_b)
        c[IDX_F] -= g.zeta_force * t.forces
        # torque limits −τ_max ≤ M_τ z + h_τ ≤ τ_max
        G[0:12, IDX_VF] = M_tau
        np.subtract(-self._tau_max, h_tau, out=self._h_l[0:12])
        np.subtract(self._tau_max, h_tau, out=self._h_u[0:12])
        # bounds: swing feet carry no force, stance feet have no slack
        self._lb[IDX_F] = np.where(stance[:, None], [[-np.inf, -np.inf, 0.0]], 0.0).ravel()
        self._ub[IDX_F] = np.where(stance[:, None], np.full((4, 3), np.inf), 0.0).ravel()
        dl = np.where(np.repeat(stance, 3), 0.0, np.inf)
        self._lb[IDX_DL], self._ub[IDX_DL] = -dl, dl
        return self._solve_qp(M_tau, h_tau)

    def _solve_daqp(self):
        import daqp

        np.concatenate((self._A, self._G), out=self._stack)
        bu, bl = self._bu, self._bl
        bu[:NZ], bl[:NZ] = self._ub, self._lb
        bu[NZ:NZ + 18] = bl[NZ:NZ + 18] = self._b
        bu[NZ + 18:], bl[NZ + 18:] = self._h_u, self._h_l
        np.clip(bu, -1e30, 1e30, out=bu)  # DAQP's infinity
        np.clip(bl, -1e30, 1e30, out=bl)
        self._sense[:NZ] = np.where(self._lb == self._ub, 5, 0)  # fixed variables: equalities
        x, _, flag, _ = daqp.solve(self._P, self._c, self._stack, bu, bl, self._sense)
        return np.asarray(x), ("solved" if flag > 0 else f"daqp exit {flag}")

    def _solve_piqp(self):
        import piqp

        if self._solver is None:
            self._solver = piqp.DenseSolver()
            s = self._solver.settings
            s.verbose = False
            s.compute_timings = False
            s.preconditioner_reuse_on_update = True  # D and J change little between ticks
            self._solver.setup(self._P, self._c, self._A, self._b, self._G, self._h_l, self._h_u,
                               self._lb, self._ub)
            self._solved = piqp.PIQP_SOLVED
        else:
            self._solver.update(P=self._P, c=self._c, A=self._A, b=self._b, G=self._G,
                                h_l=self._h_l, h_u=self._h_u, x_l=self._lb, x_u=self._ub)
        status = self._solver.solve()
        return self._solver.result.x, ("solved" if status == self._solved else str(status).split(".")[-1])

    def _solve_qp(self, M_tau, h_tau) -> WbcResult:
        self.ticks += 1
        z, status = self._solve_daqp() if self.gains.solver == "daqp" else self._solve_piqp()
        ok = status == "solved" and np.all(np.isfinite(z))
        if ok:
            Gz = self._G @ z
            ok = (np.abs(self._A @ z - self._b).max() <= EQ_TOLERANCE
                  and (Gz - self._h_u).max() <= 1e-6 and (self._h_l - Gz).max() <= 1e-6
                  and (self._lb - z).max() <= 1e-6 and (z - self._ub).max() <= 1e-6)
        if ok:
            tau = np.clip(M_tau @ z[IDX_VF] + h_tau, -self._tau_max, self._tau_max)
            self.last_tau = tau
            self._failed_in_row = 0
            return WbcResult("solved", tau.copy(), z[IDX_F].copy(), z[IDX_VDOT].copy())
        return self._failed("inaccurate" if status == "solved" else status)

    def record(self, status: str, tau: np.ndarray) -> np.ndarray | None:
        """Count one generated tick that returned `status` and `tau` (the team's C tick solves
        its robots' QPs itself, `stacks/team_tick.c`); None if solved, else the torques to send
        instead (`_failed`)."""
        self.ticks += 1
        if status != "solved":
            return self._failed(status).tau
        self.last_tau = tau.copy()
        self._failed_in_row = 0
        return None

    def record_solved(self, count: int, tau: np.ndarray) -> None:
        """`record` of `count` solved generated ticks, the last of which returned `tau`
        (`quiet_ticks`)."""
        self.ticks += count
        self.last_tau = tau.copy()
        self._failed_in_row = 0

    def _failed(self, status: str) -> WbcResult:
        """A failed or inaccurate solve is never used: resend the last good torques, then decay
        them towards zero."""
        self.failures += 1
        self._failed_in_row += 1
        if self._failed_in_row > 10:
            self.last_tau = 0.9 * self.last_tau
        return WbcResult(status, self.last_tau.copy(), None, None)
