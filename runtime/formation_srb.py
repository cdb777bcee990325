"""The interconnected SRB model of N agents on any rod graph, for the MPC (paper Sec. III-B, N bodies).

Agent i has the pair's state x_i = (p_i, v_i, ξ_i, ω_i) ∈ R¹² and foot forces f_i ∈ R¹² [N];
rod r = (i, j) has one multiplier λ_r [N/m] and pushes its ends with ±d_r λ_r at their mounts,
d_r = m_i − m_j, m_i = p_i + R_i^op(I + [ξ_i]×) b_i. With the incidence σ_ir (+1 at a rod's
first end, −1 at its second, 0 elsewhere) the force on agent i is F_i = Σ_r σ_ir d_r λ_r, and

    ẋ_i = Γ_i(x_i, f_i, F_i)                      (the generated `srb_agent_terms`)
    Λ̈_r = g_r(x_i, x_j, ẋ_i, ẋ_j) = 0             (the generated `srb_rod_terms`; one per rod)

Nothing is generated per topology: the runtime chains the two generated terms exactly,

    ∂F_i/∂x_k = W_ik ∂m_k/∂x_k,   W = σ diag(λ̄) σᵀ            (a λ-weighted graph Laplacian)
    Γ_x[i, k] = δ_ik ∂Γ_i/∂x_i + ∂Γ_i/∂F_i W_ik ∂m_k/∂x_k,     Γ_f = blockdiag(∂Γ_i/∂f_i),
    Γ_λ[i, r] = ∂Γ_i/∂F_i σ_ir d_r,
    L_•[r] = ∂g_r/∂x_• (for x) + ∂g_r/∂ẋ_i Γ_•[i] + ∂g_r/∂ẋ_j Γ_•[j]      (• ∈ {x, f, λ}),

and discretizes as the pair's model does (codegen/srb_model.py): A = I + Δt Γ_x, B = Δt Γ_f,
C = Δt Γ_λ, e = Δt(Γ̄ − Γ_x x̄ − Γ_f f̄ − Γ_λ λ̄), β = Λ̈̄ − L_x x̄ − L_f f̄ − L_λ λ̄. For one rod it is
the pair's `srb_pair_discrete` (tests check it to 1e-9, and the chain against CasADi's
`formation_dynamics` of any graph). A closed loop's length rows are independent wherever its
polygon is not degenerate (a triangle's three distances fix it); where they are not, the MPC's
R_λ regularizes λ and PIQP's proximal method accepts the redundant, consistent equalities.

`horizon` fills the MPC's value and right-hand-side buffers step by step in the layout the
generated pair's horizon uses (each output's structural nonzeros, column-major), so `SrbMpc`
builds its QP from either the same way. Structural patterns come from the assembly evaluated
on the terms' structural patterns with random positive values (no cancellation can then make
a structural nonzero vanish, except on a measure-zero set).
"""

from __future__ import annotations

import numpy as np

from .library import FunctionCall, GeneratedLibrary

OUTPUTS = ("A", "B", "C", "Lx", "Lf", "Llam")  # one step's matrices, in `vals` order
RHS = ("e", "beta")


def rod_forces(mounts: np.ndarray, rods, lam) -> np.ndarray:
    """F_i = Σ_r σ_ir (m_i − m_j) λ_r [N] on every agent (n, 3), at its mount: the rods' pull."""
    force = np.zeros((len(mounts), 3))
    for (i, j), lam_r in zip(rods, lam):
        d = mounts[i] - mounts[j]
        force[i] += d * lam_r
        force[j] -= d * lam_r
    return force


class FormationModel:
    """N agents (`params`, one SrbParams each) on `rods` ((i, j) pairs, 0-based)."""

    def __init__(self, library: GeneratedLibrary, params, rods):
        self.n, self.rods = len(params), tuple((int(i), int(j)) for i, j in rods)
        if self.n < 1 or any(not (0 <= i < self.n and 0 <= j < self.n and i != j) for i, j in self.rods):
            raise ValueError(f"rods {self.rods} do not join agents of 0..{self.n - 1}")
        self.m = len(self.rods)
        self.nx = self.nf = 12 * self.n
        self._agent = FunctionCall(library, "srb_agent_terms")
        self._rod = FunctionCall(library, "srb_rod_terms")
        self.params = np.array([p.vector() for p in params])
        self._mounts = np.array([p.mount for p in params], dtype=float)
        self.sigma = np.zeros((self.n, self.m))
        for r, (i, j) in enumerate(self.rods):
            self.sigma[i, r], self.sigma[j, r] = 1.0, -1.0
        self.patterns, self._flat = self._structure(library)
        self.segments, self.rhs_segments = {}, {}
        offset = 0
        for name in OUTPUTS:
            nnz = len(self._flat[name])
            self.segments[name] = {"name": name, "offset": offset, "nnz": nnz}
            offset += nnz
        self.step_values = offset
        self.rhs_segments = {"e": {"name": "e", "offset": 0, "nnz": self.nx},
                             "beta": {"name": "beta", "offset": self.nx, "nnz": self.m}}
        self.step_rhs = self.nx + self.m

    # -- the generated terms at one operating point ------------------------------------------
    def mounts(self, x: np.ndarray, R_op: np.ndarray) -> np.ndarray:
        """m_i = p_i + R_i^op (I + [ξ_i]×) b_i [m], (n, 3): needed before the agents' terms, whose
        inputs are the forces the rods apply at them."""
        out = np.empty((self.n, 3))
        for i in range(self.n):
            xi, R = x[12 * i:12 * i + 12], R_op[9 * i:9 * i + 9].reshape(3, 3, order="F")
            b = self._mounts[i]
            out[i] = xi[0:3] + R @ (b + np.cross(xi[6:9], b))
        return out

    def terms(self, x, f, lam, feet, contact, R_op) -> dict:
        """Every generated term at (x, f, λ) with these feet and contacts."""
        n, m = self.n, self.m
        mounts = self.mounts(x, R_op)
        d = np.array([mounts[i] - mounts[j] for i, j in self.rods]).reshape(m, 3)
        force = rod_forces(mounts, self.rods, np.asarray(lam, dtype=float).reshape(m))
        out = {"xdot": np.empty((n, 12)), "Gx": np.empty((n, 12, 12)), "Gf": np.empty((n, 12, 12)),
               "GF": np.empty((n, 12, 3)), "dm": np.empty((n, 3, 12)), "d": d,
               "Lddot": np.empty(m), "gx": np.empty((m, 2, 12)), "gr": np.empty((m, 2, 12))}
        call = self._agent
        for i in range(n):
            xi, fi, ft, ct, Ri, pi, Fi = call.inputs
            xi[:], fi[:], ft[:] = x[12 * i:12 * i + 12], f[12 * i:12 * i + 12], feet[12 * i:12 * i + 12]
            ct[:], Ri[:], pi[:], Fi[:] = contact[4 * i:4 * i + 4], R_op[9 * i:9 * i + 9], self.params[i], force[i]
            xdot, Gx, Gf, GF, dm = call()
            out["xdot"][i], out["Gx"][i], out["Gf"][i], out["GF"][i], out["dm"][i] = xdot.ravel(), Gx, Gf, GF, dm
        call = self._rod
        for r, (i, j) in enumerate(self.rods):
            xi, xj, ri, rj, Ri, Rj, pi, pj = call.inputs
            xi[:], xj[:], ri[:], rj[:] = x[12 * i:12 * i + 12], x[12 * j:12 * j + 12], out["xdot"][i], out["xdot"][j]
            Ri[:], Rj[:], pi[:], pj[:] = R_op[9 * i:9 * i + 9], R_op[9 * j:9 * j + 9], self.params[i], self.params[j]
            Ldd, gxi, gxj, gri, grj = call()
            out["Lddot"][r] = Ldd[0, 0]
            out["gx"][r] = gxi.ravel(), gxj.ravel()
            out["gr"][r] = gri.ravel(), grj.ravel()
        return out

    def _assemble(self, t: dict, lam) -> dict:
        """Γ_x, Γ_f, Γ_λ and L_x, L_f, L_λ (dense) from the terms `t` (module docstring)."""
        n, m, nx = self.n, self.m, self.nx
        W = self.sigma @ np.diag(np.asarray(lam, dtype=float).reshape(m)) @ self.sigma.T
        Gx, Gf, Gl = np.zeros((nx, nx)), np.zeros((nx, nx)), np.zeros((nx, m))
        for i in range(n):
            rows = slice(12 * i, 12 * i + 12)
            Gf[rows, rows] = t["Gf"][i]
            Gx[rows, rows] = t["Gx"][i]
            for k in range(n):
                if W[i, k]:
                    Gx[rows, 12 * k:12 * k + 12] += W[i, k] * (t["GF"][i] @ t["dm"][k])
            for r in range(m):
                if self.sigma[i, r]:
                    Gl[rows, r] = self.sigma[i, r] * (t["GF"][i] @ t["d"][r])
        Lx, Lf, Ll = np.zeros((m, nx)), np.zeros((m, nx)), np.zeros((m, m))
        for r, (i, j) in enumerate(self.rods):
            gi, gj = t["gr"][r]
            ri, rj = slice(12 * i, 12 * i + 12), slice(12 * j, 12 * j + 12)
            Lx[r] = gi @ Gx[ri] + gj @ Gx[rj]
            Lx[r, ri] += t["gx"][r, 0]
            Lx[r, rj] += t["gx"][r, 1]
            Lf[r] = gi @ Gf[ri] + gj @ Gf[rj]
            Ll[r] = gi @ Gl[ri] + gj @ Gl[rj]
        return {"Gx": Gx, "Gf": Gf, "Gl": Gl, "Lx": Lx, "Lf": Lf, "Ll": Ll}

    def continuous(self, x, f, lam, feet, contact, R_op) -> dict:
        """ẋ = Γ (12n,), Λ̈ (m,) and their Jacobians at (x, f, λ) (dense)."""
        t = self.terms(x, f, lam, feet, contact, R_op)
        return {"xdot": t["xdot"].ravel(), "Lddot": t["Lddot"].copy(), **self._assemble(t, lam)}

    def discrete(self, x, f, lam, feet, contact, R_op, dt: float) -> dict:
        """The LTV step (A, B, C, e, Lx, Lf, Llam, beta) at the operating point (x, f, λ)."""
        c = self.continuous(x, f, lam, feet, contact, R_op)
        lam = np.asarray(lam, dtype=float).reshape(self.m)
        Gx, Gf, Gl = c["Gx"], c["Gf"], c["Gl"]
        return {"A": np.eye(self.nx) + dt * Gx, "B": dt * Gf, "C": dt * Gl,
                "e": dt * (c["xdot"] - Gx @ x - Gf @ f - Gl @ lam),
                "Lx": c["Lx"], "Lf": c["Lf"], "Llam": c["Ll"],
                "beta": c["Lddot"] - c["Lx"] @ x - c["Lf"] @ f - c["Ll"] @ lam}

    def horizon(self, x, f, lam, feet, contact, R_op, dt: float, N: int, vals: np.ndarray, rhs: np.ndarray) -> None:
        """N steps at one operating point, step k with feet[k], contact[k], into `vals`, `rhs`.
        A step whose feet and contacts are the previous step's is that step (most of a 30 ms
        horizon: feet move only at touchdown), so it is copied, not evaluated again."""
        for k in range(N):
            v0, r0 = k * self.step_values, k * self.step_rhs
            if k and np.array_equal(feet[k], feet[k - 1]) and np.array_equal(contact[k], contact[k - 1]):
                vals[v0:v0 + self.step_values] = vals[v0 - self.step_values:v0]
                rhs[r0:r0 + self.step_rhs] = rhs[r0 - self.step_rhs:r0]
                continue
            step = self.discrete(x, f, lam, feet[k], contact[k], R_op, dt)
            for name in OUTPUTS:
                seg = self.segments[name]
                vals[v0 + seg["offset"]:v0 + seg["offset"] + seg["nnz"]] = step[name].ravel(order="F")[self._flat[name]]
            rhs[r0:r0 + self.nx] = step["e"]
            rhs[r0 + self.nx:r0 + self.step_rhs] = step["beta"]

    # -- structure ---------------------------------------------------------------------------
    def _structure(self, library: GeneratedLibrary):
        """Structural patterns of one step's outputs (module docstring), CSC like the manifest's."""
        rng = np.random.default_rng(0)
        sparsity = library.entry["sparsity"]

        def filled(function, output, count):
            sp = sparsity[f"{function}.{output}"]
            dense = np.zeros(sp["shape"])
            cols = np.repeat(np.arange(sp["shape"][1]), np.diff(sp["colind"]))
            dense[np.array(sp["row"], dtype=int), cols] = 1.0
            return dense * rng.uniform(1.0, 2.0, (count, *dense.shape))

        n, m = self.n, self.m
        t = {"Gx": filled("srb_agent_terms", "dxdot_dx", n), "Gf": filled("srb_agent_terms", "dxdot_df", n),
             "GF": filled("srb_agent_terms", "dxdot_dforce", n), "dm": filled("srb_agent_terms", "dmount_dx", n),
             "d": rng.uniform(1.0, 2.0, (m, 3)),
             "gx": np.stack([filled("srb_rod_terms", "dLddot_dx_i", m)[:, 0],
                             filled("srb_rod_terms", "dLddot_dx_j", m)[:, 0]], axis=1),
             "gr": np.stack([filled("srb_rod_terms", "dLddot_dxdot_i", m)[:, 0],
                             filled("srb_rod_terms", "dLddot_dxdot_j", m)[:, 0]], axis=1)}
        a = self._assemble(t, rng.uniform(1.0, 2.0, m))
        dense = {"A": a["Gx"] + np.eye(self.nx), "B": a["Gf"], "C": a["Gl"], "Lx": a["Lx"], "Lf": a["Lf"],
                 "Llam": a["Ll"]}
        patterns, flat = {}, {}
        for name, M in dense.items():
            rows, cols = np.nonzero(M.T)[::-1]  # column-major order: sort by column, then row
            patterns[name] = {"shape": list(M.shape), "row": rows.tolist(),
                              "colind": np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=M.shape[1]))]).tolist()}
            flat[name] = np.ravel_multi_index((rows, cols), M.shape, order="F")
        return patterns, flat
