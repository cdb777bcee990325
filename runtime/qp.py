"""Small dense QPs behind one interface:  minimise ½ xᵀP x + qᵀx  subject to  G x ≤ b.

`DaqpDense` calls DAQP's dual active-set solver directly (P fixed, q, G, b per call);
`PiqpDense` keeps one PIQP solver set up and updates q, G, b in place each tick (P fixed);
`QpsolversBackend` routes through `qpsolvers.solve_problem` to any installed backend by name.
`MinimumViolation` is the always-feasible relaxation callers fall back on when a QP fails.
Every solve returns a `QPSolution` with an explicit status; a solution whose primal residual
exceeds the tolerance is reported as "inaccurate" whatever the solver said, and callers treat
anything but "solved" as a failure.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.optimize import nnls

from safecoop.models.errors import SafecoopError

PRIMAL_TOLERANCE = 1e-7  # accepted max(Gx − b), in the rows' units


class SolverError(SafecoopError):
    """Unknown solver name or a solver that is not installed."""


@dataclass(slots=True)
class QPSolution:
    x: np.ndarray | None
    status: str  # "solved", "infeasible", "max_iter", "numerics", "inaccurate", "failed"
    solver: str

    @property
    def ok(self) -> bool:
        return self.status == "solved"


def _accept(x, G, b, status: str, solver: str, buf: np.ndarray | None = None) -> QPSolution:
    """Keep "solved" only if max(G x − b) ≤ PRIMAL_TOLERANCE (NaN-propagating: a non-finite x
    fails too); `buf` (length m) avoids allocating on the hot path."""
    if status == "solved":
        if x is None:
            status = "inaccurate"
        else:
            r = np.dot(G, x, out=buf) if buf is not None else G @ x
            r -= b
            if not r.max() <= PRIMAL_TOLERANCE:
                status = "inaccurate"
    return QPSolution(x if status == "solved" else None, status, solver)


class DaqpDense:
    """DAQP (dual active set) called directly: no set-up, a few µs on the planner's QPs.

    An active-set method finds a vertex of thin feasible sets exactly (the rod rows make a
    slab ~5 µm wide near the band's edge) where an interior-point method can run into its
    iteration limit; the iteration limit here keeps a failing call cheap.
    """

    name = "daqp"
    ITER_LIMIT = 200

    def __init__(self, P: np.ndarray, m: int):
        import daqp

        self._daqp = daqp
        self._P = np.ascontiguousarray(P, dtype=float)
        self._lower = np.full(m, -1e30)  # DAQP's −∞
        self._sense = np.zeros(m, dtype=np.int32)
        self._G = np.zeros((m, P.shape[0]))
        self._residual = np.empty(m)

    def solve(self, q: np.ndarray, G: np.ndarray, b: np.ndarray) -> QPSolution:
        """Any number of rows up to the `m` it was made for."""
        m = G.shape[0]
        Gc = self._G[:m]
        Gc[:] = G  # one C-ordered copy (G may be Fortran-ordered)
        x, _, flag, _ = self._daqp.solve(self._P, q, Gc, b, self._lower[:m], self._sense[:m],
                                         iter_limit=self.ITER_LIMIT, primal_tol=1e-9)
        status = "solved" if flag > 0 else ("infeasible" if flag == -1 else f"daqp exit {flag}")
        return _accept(np.asarray(x), G, b, status, self.name, self._residual[:m])


class MinimumViolation:
    """The always-feasible fallback for  min ½uᵀPu + qᵀu  s.t. G u ≤ b,  |u_i| ≤ u_max:
    least violation first, then the nominal among the least-violating velocities.

        stage 1:  s* = argmin_{u, s ≥ 0} ½‖s‖² + ε(½uᵀPu + qᵀu)   s.t.  G u − s ≤ b,  |u_i| ≤ u_max
        stage 2:  u  = argmin_u ½uᵀPu + qᵀu                      s.t.  G u ≤ b + s*, |u_i| ≤ u_max

    (ε = 10⁻⁶ keeps stage 1 strictly convex; stage 2 is feasible by construction). On a QP that
    is feasible but failed numerically s* is zero to solver precision and stage 2 is the QP
    itself; on an infeasible one, for a CBF row ∇hᵀu ≥ −αh the slack s* is a bounded input
    disturbance and the sampled step gives h⁺ ≥ (1 − αΔt)h − Δt·s* (input-to-state safety, the
    paper's ISSf frame): the state moves towards the set where every row holds instead of
    freezing where none can. u_max [rows' units, m/s for the planner] bounds the fallback.
    """

    EPSILON = 1e-6
    ITER_LIMIT = 500

    def __init__(self, P: np.ndarray, m: int, u_max: float = 1.0):
        import daqp

        self._daqp = daqp
        n = P.shape[0]
        self.n, self.m = n, m
        self._P = np.asarray(P, dtype=float)
        self._P1 = np.zeros((n + m, n + m))
        self._P1[:n, :n] = self.EPSILON * P
        self._P1[n:, n:] = np.eye(m)
        self._q1 = np.zeros(n + m)
        self._A1 = np.zeros((m, n + m))
        self._A1[:, n:] = -np.eye(m)
        # DAQP: simple bounds first (u, s), then the rows
        self._upper1 = np.concatenate([np.full(n, u_max), np.full(m, 1e30), np.zeros(m)])
        self._lower1 = np.concatenate([np.full(n, -u_max), np.zeros(m), np.full(m, -1e30)])
        self._sense1 = np.zeros(n + 2 * m, dtype=np.int32)
        self._G2 = np.zeros((m, n))
        self._upper2 = np.concatenate([np.full(n, u_max), np.zeros(m)])
        self._lower2 = np.concatenate([np.full(n, -u_max), np.full(m, -1e30)])
        self._sense2 = np.zeros(n + m, dtype=np.int32)

    def solve(self, q: np.ndarray, G: np.ndarray, b: np.ndarray) -> tuple[QPSolution, float]:
        """(solution for u, largest slack s* [rows' units]); the relaxed rows are checked."""
        n, m = self.n, self.m
        self._q1[:n] = self.EPSILON * q
        self._A1[:, :n] = G
        self._upper1[n + m:] = b
        x, _, flag, _ = self._daqp.solve(self._P1, self._q1, self._A1, self._upper1, self._lower1,
                                         self._sense1, primal_tol=1e-9, iter_limit=self.ITER_LIMIT)
        x = np.asarray(x)
        if flag <= 0 or not np.all(np.isfinite(x)):
            return QPSolution(None, f"daqp exit {flag}", "min-violation"), float("inf")
        relaxed_b = b + np.maximum(G @ x[:n] - b, 0.0) + 1e-9  # s* as stage 1's u realizes it
        self._G2[:] = G
        self._upper2[n:] = relaxed_b
        u, _, flag, _ = self._daqp.solve(self._P, q, self._G2, self._upper2, self._lower2, self._sense2,
                                         primal_tol=1e-10, iter_limit=self.ITER_LIMIT)
        u = np.asarray(u)
        if flag <= 0 or not np.all(np.isfinite(u)):
            u = x[:n]  # stage 1's velocity already satisfies the relaxed rows
        relaxed = _accept(u, G, relaxed_b, "solved", "min-violation")
        return relaxed, float(np.max(relaxed_b - b, initial=0.0)) if relaxed.ok else float("inf")


class PiqpDense:
    """PIQP's dense interior-point solver, set up once, updated in place."""

    name = "piqp"

    def __init__(self, P: np.ndarray, m: int):
        import piqp

        self._piqp = piqp
        self._P = np.asfortranarray(P, dtype=float)
        self._n, self._m = P.shape[0], m
        self._solver = piqp.DenseSolver()
        s = self._solver.settings
        s.verbose = False
        s.compute_timings = False
        s.eps_abs, s.eps_rel = 1e-9, 1e-10
        # Also require a small duality gap: without it PIQP stops with near-active rows whose
        # multipliers are still ~1e-4, and stationarity is off by as much.
        s.check_duality_gap = True
        s.eps_duality_gap_abs, s.eps_duality_gap_rel = 1e-10, 1e-10
        s.tau = 0.995  # fraction-to-boundary; saves ~one iteration on these well-posed QPs
        s.preconditioner_iter = 0  # rows are unit-scale CBF gradients; Ruiz scaling costs ~5 µs
        self._set_up = False
        self._residual = np.empty(m)
        self._status = {
            piqp.PIQP_SOLVED: "solved",
            piqp.PIQP_PRIMAL_INFEASIBLE: "infeasible",
            piqp.PIQP_DUAL_INFEASIBLE: "infeasible",
            piqp.PIQP_MAX_ITER_REACHED: "max_iter",
            piqp.PIQP_NUMERICS: "numerics",
        }

    def solve(self, q: np.ndarray, G: np.ndarray, b: np.ndarray) -> QPSolution:
        """G must be Fortran-ordered (m × n); it is read, not copied, on update."""
        if not self._set_up:
            self._solver.setup(self._P, q, None, None, G, None, b)
            self._set_up = True
        else:
            self._solver.update(c=q, G=G, h_u=b)
        status = self._status.get(self._solver.solve(), "failed")
        return _accept(self._solver.result.x, G, b, status, self.name, self._residual)


class QpsolversBackend:
    """Any `qpsolvers` backend by name (no warm start; a fresh problem every call)."""

    def __init__(self, name: str, P: np.ndarray, m: int):
        import qpsolvers

        if name not in qpsolvers.available_solvers:
            raise SolverError(f"solver {name!r} is not available; installed: "
                              f"piqp (direct), {', '.join(sorted(qpsolvers.available_solvers))}")
        self._qpsolvers = qpsolvers
        self.name = name
        self._P = np.ascontiguousarray(P, dtype=float)

    def solve(self, q: np.ndarray, G: np.ndarray, b: np.ndarray) -> QPSolution:
        problem = self._qpsolvers.Problem(self._P, q, np.ascontiguousarray(G), b)
        try:
            with warnings.catch_warnings():  # format conversions and exit notes; status says it all
                warnings.simplefilter("ignore")
                sol = self._qpsolvers.solve_problem(problem, solver=self.name)
        except Exception as exc:  # a backend's own error is a failed solve, never a crash
            return QPSolution(None, f"failed: {type(exc).__name__}", self.name)
        return _accept(sol.x, G, b, "solved" if sol.found else "infeasible", self.name)


def make_solver(name: str, P: np.ndarray, m: int):
    """`"daqp"` / `"piqp"` → the direct solvers; any other name → that qpsolvers backend."""
    if name == "daqp":
        return DaqpDense(P, m)
    return PiqpDense(P, m) if name == "piqp" else QpsolversBackend(name, P, m)


@dataclass
class KKTResiduals:
    stationarity: float  # ‖P x + q + Gᵀμ‖∞
    primal: float  # max(G x − b, 0)
    complementarity: float  # max |μ_i (G x − b)_i|
    multipliers: np.ndarray  # μ ≥ 0 by construction


def kkt_residuals(P, q, G, b, x, active_tol: float = 1e-6) -> KKTResiduals:
    """KKT residuals at x, with multipliers estimated independently of any solver.

    μ is the non-negative least-squares fit of −(P x + q) by the near-active rows
    (b − G x ≤ active_tol); inactive rows get μ = 0, so dual feasibility holds by
    construction and optimality shows as small stationarity and complementarity.
    """
    slack = b - G @ x
    active = slack <= active_tol
    grad = P @ x + q
    mu = np.zeros(len(b))
    if np.any(active):
        mu[active], _ = nnls(G[active].T, -grad)
    return KKTResiduals(
        stationarity=float(np.max(np.abs(grad + G.T @ mu))),
        primal=float(max(0.0, np.max(-slack, initial=0.0))),
        complementarity=float(np.max(np.abs(mu * slack), initial=0.0)),
        multipliers=mu,
    )
