"""The MPC layer (paper Sec. III-B): LTV MPC over the interconnected SRB dynamics, 200 Hz.

Decision variables, per step k = 0 … N−1 (N = 6): the foot forces f_k [N] (12 per agent), the
rod multipliers λ_k [N/m] (one per rod) and the next state x_{k+1} (12 per agent); for the pair
49 · 6 = 294, for three robots on two rods 74 · 6 = 444. With the operating point (x̄, f̄, λ̄) = (x_t, f*_{t−1}, λ*_{t−1}) (ξ̄ = 0 because
R_op = R_t) and the generated discrete model (codegen/srb_model.py):

    min  Σ_{k=1}^{N−1} ‖x_k − x_k^des‖²_Q + ‖x_N − x_N^des‖²_P + Σ_{k=0}^{N−1} ‖f_k‖²_{R_f} + R_λ λ_k²
    s.t. x_{k+1} = A_k x_k + B_k f_k + C_k λ_k + e_k                 (x_0 = x_t)
         L_{x,k} x_k + L_{f,k} f_k + L_{λ,k} λ_k + β_k = 0           (linearized Λ̈ = 0, per rod)
         |f_a| + |f_b| ≤ μ f_z,  f_z ≤ f_max on stance feet,  f = 0 on swing feet
         Σ_feet f_z ≤ load_max · clip(m g − F̂_z, m g, carried_max · m g) per agent  (the load bound)

(the friction pyramid of `models.world.friction_pyramid`: f_a, f_b the force along and across
each agent's friction axis, `set_friction_axes`) with Q = diag(Q_p, Q_v, Q_ξ, Q_ω) per agent,
P = 0.1 Q (paper Sec. V-B). Each step's model uses that step's foot positions and contact flags
(the gait's schedule and footholds). The load bound (not in the paper; m g each agent's weight
[N], F̂_z the vertical force its observer reads, `set_observed_vertical_forces`: an unmodelled
payload is carried too) keeps the MPC from buying horizontal force with normal force:
friction-limited against a push, without it the MPC asked for 2–3 m g over its 30 ms horizon
and threw the trunk 13 cm up (a fall in the certificate). On m g alone it let a robot carrying
most of a 2.9 kg payload fall. The weight it follows is capped at carried_max · m g (1.5: a 6 kg
payload on one A1, beyond its rated 5 kg): F̂_z subtracts the forces the whole-body QP commanded,
so in a slip or a lift-off it tends to −Σ f_cmd, and an uncapped bound would rise with it
toward ≈ 3 m g. Capped, the bound tops out at load_max · carried_max = 2.25 m g: below that
feedback, not below the 2–3 m g that lifted the trunk (freezing F̂_z while a robot has fewer
than two feet down would close that; not done).

Two solvers, one QP (`solver`):

* "generated" (the default): one call of the generated `safecoop_srb_{pair,single}_mpc`
  (codegen/templates/_mpc.c.j2). It linearizes the horizon, eliminates λ_k exactly through
  its scalar equality (∂Λ̈/∂λ > 0), drops the swing forces (fixed at 0), condenses the states
  away, solves the QP over the stance forces alone (72 variables in a trot of the pair) by a
  dual active set, accepts it at a KKT point and rolls it out through the original equations
  into z. The friction rows then touch three variables each.
* "piqp" (the reference, and the solver of N robots on any other rod graph, whose steps
  `formation_srb.FormationModel` chains from generated per-agent and per-rod terms): the full QP above. It keeps one sparsity pattern: the equality
  matrix is assembled once and its values are rewritten in place each tick (one generated call
  linearizes the whole horizon, one `take` scatters the nonzeros); the friction pyramid keeps
  its pattern (its values change with the axes); contacts only change bounds. PIQP (sparse) is set up once and updated.

A failed or inaccurate solve is never used: the MPC then applies the previous solution
shifted by one step (forces zeroed on feet now in swing), and counts the failure.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from safecoop.models.world import GROUND_FRICTION, friction_pyramid

from .library import GeneratedLibrary, LibraryError
from .formation_srb import FormationModel
from .srb import SrbParams, per_agent, stacked_vector

EQ_TOLERANCE = 1e-6  # accepted ‖A z − b‖∞ [state units]
INEQ_TOLERANCE = 1e-6  # accepted friction-cone / bound violation [N]


# Q_ξ of the robot stacks (`stacks/team.py`, `stacks/single.py`; the SRB-plant loop keeps the
# paper's 1e8, MpcWeights' default): at 1e8 the MPC's tilt loop is near-deadbeat and the robots
# fall with 3 ms of delay, at 1e6 they walk with 6 (the measurements: `stacks/team.py`).
ROBOT_ROTATION_WEIGHT = 1e6


@dataclass(frozen=True)
class MpcWeights:
    """Paper Sec. V-B."""

    position: tuple = (3e5, 3e7, 3e6)  # Q_φCOM = 10⁵·diag(3, 300, 30)
    velocity: float = 1e4  # Q_φ̇COM
    rotation: float = 1e8  # Q_ξ
    angular_velocity: float = 5e3  # Q_ω
    terminal: float = 0.1  # P = terminal · Q
    force: float = 1e-2  # R_f
    multiplier: float = 1e4  # R_λ

    def agent_state(self) -> np.ndarray:
        return np.concatenate([self.position, [self.velocity] * 3, [self.rotation] * 3,
                               [self.angular_velocity] * 3])


class MpcIO(ctypes.Structure):
    """`safecoop_srb_mpc_io` of generated/safecoop_srb.h (field order and types as there)."""

    _p, _d, _i = ctypes.c_void_p, ctypes.c_double, ctypes.c_int
    _fields_ = [("horizon", _i), ("dt", _d), ("mu", _d), ("f_max", _d), ("x0", _p), ("R_op", _p),
                ("feet", _p), ("contact", _p), ("x_des", _p), ("params", _p), ("friction_axis", _p),
                ("fz_sum_max", _p), ("weights", _p),
                ("f_op", _p), ("lam_op", _p), ("z", _p), ("work", _p), ("iterations", _i),
                ("active", _i), ("kkt_residual", _d)]


class GeneratedMpcTick:
    """One preallocated call of the generated MPC tick: the inputs are copied into fixed
    buffers, one call, one status; the solution alternates between two z buffers, so the
    previous one stays valid for the fallback."""

    STATUS = ("solved", "infeasible", "max_iter", "numerics", "inaccurate", "linearization failed",
              "bad input")

    def __init__(self, mpc: "SrbMpc"):
        kind = "pair" if mpc.n == 2 else "single"
        lib = mpc.library.lib
        size = getattr(lib, f"safecoop_srb_{kind}_mpc_workspace")
        size.restype, size.argtypes = ctypes.c_size_t, [ctypes.c_int]
        self._work = np.zeros(size(mpc.N) // 8 + 1)
        self._x_des = np.zeros((mpc.N, mpc.nx))
        self._z = (np.zeros(mpc.nz), np.zeros(mpc.nz))
        self._which = 0
        self.io = MpcIO(horizon=mpc.N, dt=mpc.dt, mu=mpc.mu, f_max=mpc.f_max,
                        x0=mpc._x_op.ctypes.data, R_op=mpc._R_op.ctypes.data,
                        feet=mpc._feet.ctypes.data, contact=mpc._contact.ctypes.data,
                        x_des=self._x_des.ctypes.data, params=mpc._params.ctypes.data,
                        friction_axis=mpc._axes.ctypes.data, fz_sum_max=mpc._fz_sum_max.ctypes.data,
                        weights=mpc._w.ctypes.data, f_op=mpc._f_op.ctypes.data,
                        lam_op=mpc._lam_op.ctypes.data, work=self._work.ctypes.data)
        fn = getattr(lib, f"safecoop_srb_{kind}_mpc")
        fn.restype, fn.argtypes = ctypes.c_int, [ctypes.POINTER(MpcIO)]
        self._fn, self._io = fn, ctypes.byref(self.io)

    def __call__(self, x_des: np.ndarray):
        """Solve with the state, rotations, feet and contacts already in the MPC's buffers;
        returns (status, z): z is valid until the next solved call."""
        self._x_des[:] = x_des
        z = self._z[self._which ^ 1]  # never the buffer of the last solution (the fallback's)
        self.io.z = z.ctypes.data
        status = self.STATUS[self._fn(self._io)]
        if status == "solved":
            self._which ^= 1
        return status, z


@dataclass
class MpcSolution:
    status: str  # "solved" or why not (then the values are the shifted fallback)
    f: np.ndarray  # forces to apply now [N], (12·n,)
    lam: np.ndarray  # rod multipliers now [N/m], one per rod (none for one agent)
    x_next: np.ndarray  # predicted x_{t+1}
    z: np.ndarray | None  # the whole solution vector when solved

    @property
    def ok(self) -> bool:
        return self.status == "solved"


class SrbMpc:
    """`rods` ((i, j), 0-based) joins the agents; by default one agent has none and two share one
    rod. Any other graph (N agents, `formation_srb.FormationModel`) is solved by "piqp".
    `load_max` (dimensionless, ≥ 1): the load bound's multiple of the weight the legs carry, per
    agent and horizon step, and `carried_max` (≥ 1) the most weight, in m g, that the bound follows
    (module docstring); `f_max` [N] per stance foot; `mu` the told friction."""

    def __init__(self, library: GeneratedLibrary, params: SrbParams | tuple, n_agents: int,
                 horizon: int = 6, dt: float = 0.005, mu: float = GROUND_FRICTION, f_max: float = 250.0,
                 load_max: float = 1.5, carried_max: float = 1.5, weights: MpcWeights = MpcWeights(), solver: str = "generated", rods: tuple | None = None):
        rods = tuple(map(tuple, rods)) if rods is not None else (((0, 1),) if n_agents == 2 else ())
        kind = {(1, ()): "single", (2, ((0, 1),)): "pair"}.get((n_agents, rods), "formation")
        if solver not in ("generated", "piqp"):
            raise ValueError(f"MPC solver must be 'generated' or 'piqp', not {solver!r}")
        if kind == "formation" and solver != "piqp":
            raise ValueError(f"the generated MPC tick is for one robot (no rods) or the pair on rods ((0, 1),); "
                             f"{n_agents} agents on rods {rods} need solver='piqp'")
        if not 1 <= horizon <= library.entry["horizon_max"]:
            raise ValueError(f"horizon must be in 1..{library.entry['horizon_max']}")
        for name, value in (("load_max", load_max), ("carried_max", carried_max)):
            if not (np.isfinite(value) and value >= 1.0):  # below 1 the legs cannot carry the weight
                raise ValueError(f"{name} must be a finite multiple of the weight ≥ 1, not {value!r}")
        self.library, self.n = library, n_agents
        self.agent_params = per_agent(params, n_agents)  # per agent: the robots may differ
        self.params = self.agent_params[0]
        self.N, self.dt, self.mu, self.f_max, self.load_max = horizon, dt, mu, f_max, load_max
        self._mg = np.array([p.mass * p.gravity for p in self.agent_params])  # each agent's weight [N]
        self._mg_carried_max = carried_max * self._mg  # the most weight the bound follows [N]
        self._fz_sum_max = load_max * self._mg  # the load bound's right-hand side [N]
        self.nx = self.nf = 12 * n_agents
        self.nl = len(rods)  # one multiplier per rod
        self.nb = self.nf + self.nl + self.nx  # variables per step
        self.nr = self.nx + self.nl  # equality rows per step
        self.nz = self.N * self.nb
        if kind == "formation":
            self.model = FormationModel(library, self.agent_params, rods)
            self._segments, self._rhs_segments = self.model.segments, self.model.rhs_segments
            self._patterns = self.model.patterns
        else:
            self.model = None
            layouts = library.layouts
            self._segments = {s["name"]: s for s in layouts[f"{kind}_step_values"]}
            self._rhs_segments = {s["name"]: s for s in layouts[f"{kind}_step_rhs"]}
            self._patterns = {name: library.entry["sparsity"][f"srb_{kind}_discrete.{name}"]
                              for name in self._segments}
            self._horizon_fn = getattr(library.lib, f"safecoop_srb_{kind}_horizon")
        self._step_values = sum(s["nnz"] for s in self._segments.values())
        self._step_rhs = sum(s["nnz"] for s in self._rhs_segments.values())

        # Buffers the generated call writes into; one trailing 1.0 for the identity blocks.
        self._vals = np.zeros(self.N * self._step_values + 1)
        self._vals[-1] = 1.0
        self._rhs = np.zeros(self.N * self._step_rhs)
        self._x_op = np.zeros(self.nx)
        self._f_op = np.zeros(self.nf)
        self._lam_op = np.zeros(max(1, self.nl))
        self._feet = np.zeros((self.N, self.nf))
        self._contact = np.zeros((self.N, 4 * n_agents))
        self._R_op = np.zeros(9 * n_agents)
        self._params = stacked_vector(self.agent_params)
        self._axes = np.tile([1.0, 0.0], n_agents)  # each agent's friction axis (cos, sin)
        layout = library.layouts["params"]  # each agent's known force F_i, a view into the params
        self._known_columns = slice(layout.index("known_fx"), layout.index("known_fx") + 3)
        self._known = self._params.reshape(n_agents, len(layout))[:, self._known_columns]

        self._build_structure(weights)
        self.solver = solver
        self._tick = GeneratedMpcTick(self) if solver == "generated" else None
        self._solver = None
        self._previous: np.ndarray | None = None
        self.failures = 0

    # -- fixed structure ---------------------------------------------------------------------
    def _f(self, k):
        return k * self.nb

    def _lam(self, k):
        return k * self.nb + self.nf

    def _x(self, k):
        """Column of x_k (k ≥ 1); x_0 is not a variable."""
        return (k - 1) * self.nb + self.nf + self.nl

    def _block(self, name, k, row0, col0, sign, rows, cols, src, signs):
        pat = self._patterns[name]
        colind, row = np.array(pat["colind"]), np.array(pat["row"], dtype=int)
        col = np.repeat(np.arange(pat["shape"][1]), np.diff(colind))
        base = k * self._step_values + self._segments[name]["offset"]
        rows.append(row0 + row)
        cols.append(col0 + col)
        src.append(base + np.arange(len(row)))
        signs.append(np.full(len(row), sign))

    def _build_structure(self, weights: MpcWeights):
        rows, cols, src, signs = [], [], [], []
        one = len(self._vals) - 1
        for k in range(self.N):
            r0 = k * self.nr
            rows.append(r0 + np.arange(self.nx))
            cols.append(self._x(k + 1) + np.arange(self.nx))
            src.append(np.full(self.nx, one))
            signs.append(np.ones(self.nx))
            self._block("B", k, r0, self._f(k), -1.0, rows, cols, src, signs)
            if self.nl:
                self._block("C", k, r0, self._lam(k), -1.0, rows, cols, src, signs)
                self._block("Lf", k, r0 + self.nx, self._f(k), 1.0, rows, cols, src, signs)
                self._block("Llam", k, r0 + self.nx, self._lam(k), 1.0, rows, cols, src, signs)
            if k >= 1:
                self._block("A", k, r0, self._x(k), -1.0, rows, cols, src, signs)
                if self.nl:
                    self._block("Lx", k, r0 + self.nx, self._x(k), 1.0, rows, cols, src, signs)
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        src, signs = np.concatenate(src), np.concatenate(signs)
        ids = np.arange(1, len(rows) + 1, dtype=float)
        A = sp.coo_matrix((ids, (rows, cols)), shape=(self.N * self.nr, self.nz)).tocsc()
        order = A.data.astype(int) - 1
        self._A = A
        self._A_src, self._A_sign = src[order], signs[order]
        self._b = np.zeros(self.N * self.nr)

        # x_0 enters only the right-hand side of step 0: sparse views over the value buffer.
        def view(name):
            pat = self._patterns[name]
            seg = self._segments[name]
            m = sp.csc_matrix((np.zeros(seg["nnz"]), np.array(pat["row"]), np.array(pat["colind"])),
                              shape=tuple(pat["shape"]))
            m.data = self._vals[seg["offset"]:seg["offset"] + seg["nnz"]]  # a view, not a copy
            assert np.shares_memory(m.data, self._vals)
            return m

        self._A0 = view("A")
        self._Lx0 = view("Lx") if self.nl else None

        # Cost: ½ zᵀ P z + cᵀ z with P = 2 diag(w), c = −2 w ⊙ z_des.
        w_state = np.tile(weights.agent_state(), self.n)
        w = np.zeros(self.nz)
        for k in range(self.N):
            w[self._f(k):self._f(k) + self.nf] = weights.force
            w[self._lam(k):self._lam(k) + self.nl] = weights.multiplier
            scale = weights.terminal if k == self.N - 1 else 1.0
            w[self._x(k + 1):self._x(k + 1) + self.nx] = scale * w_state
        self._w = w
        self._P = sp.diags(2.0 * w, format="csc")
        self._c = np.zeros(self.nz)
        self._z_des = np.zeros(self.nz)

        # Friction pyramid on every foot of every step: all 3 entries of each row kept (a zero at
        # some axes), so that new axes change values only; contacts change bounds only.
        n_feet = 4 * self.n
        one = 12 * self.n  # the entry of `_g_values` that holds 1.0 (the load rows' coefficients)
        g_rows, g_cols, g_entry = [], [], []
        for k in range(self.N):
            for foot in range(n_feet):
                r0, c0 = (k * n_feet + foot) * 4, self._f(k) + 3 * foot
                for i in range(4):
                    for j in range(3):
                        g_rows.append(r0 + i), g_cols.append(c0 + j), g_entry.append(((foot // 4) * 4 + i) * 3 + j)
        n_pyramid_rows = self.N * n_feet * 4
        for k in range(self.N):  # Σ f_z over each agent's feet ≤ its bound (`_fz_sum_max`)
            for i in range(self.n):
                for foot in range(4):
                    g_rows.append(n_pyramid_rows + k * self.n + i)
                    g_cols.append(self._f(k) + 12 * i + 3 * foot + 2), g_entry.append(one)
        order = sp.csc_matrix((np.arange(1.0, len(g_rows) + 1), (g_rows, g_cols)),
                              shape=(n_pyramid_rows + self.N * self.n, self.nz))
        self._G = order.copy()
        self._g_source = np.asarray(g_entry)[order.data.astype(int) - 1]  # G.data ← `_g_values`
        self._g_values = np.zeros(one + 1)
        self._g_values[one] = 1.0
        self._write_pyramids()  # the reference's rows: rewritten from the axes at its solves only
        self._G_changed = False
        self._h_u = np.zeros(self._G.shape[0])
        self._load_rows = slice(n_pyramid_rows, None)  # G's rows of Σ f_z, after the pyramids'
        self._h_u_load = self._h_u[self._load_rows].reshape(self.N, self.n)  # a view: (step, agent)
        assert np.shares_memory(self._h_u_load, self._h_u)
        self._h_u_load[:] = self._fz_sum_max
        self._x_l = np.full(self.nz, -np.inf)
        self._x_u = np.full(self.nz, np.inf)
        self._fz = np.array([self._f(k) + 3 * foot + 2 for k in range(self.N) for foot in range(n_feet)])
        self._fxy = np.array([self._f(k) + 3 * foot + a for k in range(self.N)
                              for foot in range(n_feet) for a in (0, 1)])

    # -- one tick ------------------------------------------------------------------------------
    def set_friction_axes(self, axes: np.ndarray) -> None:
        """(n, 2) each agent's friction axis (cos θ, sin θ), world frame: its pyramid holds the full
        μ f_z along ±axis and across it (`models.world.friction_pyramid`), for the solves from now on."""
        if not np.array_equal(self._axes, np.ravel(axes)):
            self._axes[:] = np.ravel(axes)
            self._G_changed = True  # the reference's rows follow at its next solve (`_solve_qp`); the
            # generated tick builds its own from the axes, so a push costs the C path nothing here

    def _write_pyramids(self) -> None:
        """The full QP's friction rows (G) from the axes, for the reference's solve."""
        self._g_values[:-1] = np.ravel([friction_pyramid(self.mu, a) for a in self._axes.reshape(self.n, 2)])
        np.take(self._g_values, self._g_source, out=self._G.data)

    def set_known_forces(self, forces: np.ndarray) -> None:
        """(n, 3) known external forces at the agents' COMs, world frame [N] (the model's F_i,
        `codegen/srb_model.py`), for the solves from now on."""
        self._known[:] = forces
        if self.model is not None:  # N agents: the formation model keeps its own copy
            self.model.params[:, self._known_columns] = self._known

    def set_observed_vertical_forces(self, forces_z: np.ndarray) -> None:
        """(n,) the vertical external force each agent's observer reads beyond the modelled [N]
        (negative where an unmodelled payload presses down): the load bound becomes load_max times
        the weight the legs carry, m g − F_z, never less than m g nor more than carried_max · m g,
        for the solves from now on."""
        bound = self._fz_sum_max  # in place: the generated tick reads this buffer
        np.subtract(self._mg, forces_z, out=bound)
        np.clip(bound, self._mg, self._mg_carried_max, out=bound)
        bound *= self.load_max
        self._h_u_load[:] = bound  # the reference's rows

    def gravity_forces(self, contact: np.ndarray) -> np.ndarray:
        """Equal vertical forces on the stance feet carrying the weight (initial operating point)."""
        f = np.zeros(self.nf)
        for i in range(self.n):
            c = contact[4 * i:4 * i + 4]
            if c.sum():
                f[12 * i + 2:12 * i + 12:3] = c * self._mg[i] / c.sum()
        return f

    def solve(self, x0: np.ndarray, R_op: np.ndarray, feet: np.ndarray, contact: np.ndarray,
              x_des: np.ndarray) -> MpcSolution:
        """x0 (nx,), R_op (9n,), feet (N, 12n), contact (N, 4n), x_des (N, nx) for x_1 … x_N."""
        N, nx = self.N, self.nx
        self._x_op[:] = x0
        self._R_op[:] = R_op
        self._feet[:] = feet
        self._contact[:] = contact
        if self._previous is None:
            self._f_op[:] = self.gravity_forces(contact[0])
        if self._tick is not None:
            status, z = self._tick(x_des)
            return self._accept(z) if status == "solved" else self._fallback(status, contact[0])
        self._linearize()

        # equality values and right-hand side
        np.take(self._vals, self._A_src, out=self._A.data)
        self._A.data *= self._A_sign
        rhs = self._rhs.reshape(N, self._step_rhs)
        e_off = self._rhs_segments["e"]["offset"]
        b = self._b.reshape(N, self.nr)
        b[:, :nx] = rhs[:, e_off:e_off + nx]
        b[0, :nx] += self._A0 @ x0
        if self.nl:
            beta_off = self._rhs_segments["beta"]["offset"]
            b[:, nx:] = -rhs[:, beta_off:beta_off + self.nl]
            b[0, nx:] -= self._Lx0 @ x0

        # cost and contact bounds
        z_des = self._z_des
        for k in range(N):
            z_des[self._x(k + 1):self._x(k + 1) + nx] = x_des[k]
        np.multiply(self._w, z_des, out=self._c)
        self._c *= -2.0
        stance = contact.ravel() > 0
        self._x_u[self._fz] = np.where(stance, self.f_max, 0.0)
        self._x_l[self._fz] = 0.0
        xy_open = np.repeat(stance, 2)
        self._x_l[self._fxy] = np.where(xy_open, -np.inf, 0.0)
        self._x_u[self._fxy] = np.where(xy_open, np.inf, 0.0)

        z, status = self._solve_qp()
        return self._accept(z) if status == "solved" else self._fallback(status, contact[0])

    def _accept(self, z: np.ndarray) -> MpcSolution:
        """z solves the QP: apply its first step, and linearize around it next tick."""
        self._previous = z
        f0 = z[self._f(0):self._f(0) + self.nf]
        lam0 = z[self._lam(0):self._lam(0) + self.nl].copy()
        self._f_op[:] = f0
        self._lam_op[:self.nl] = lam0
        return MpcSolution("solved", f0.copy(), lam0, z[self._x(1):self._x(1) + self.nx].copy(), z)

    def _linearize(self) -> None:
        """The horizon's LTV steps at the operating point into `_vals`, `_rhs`."""
        if self.model is not None:
            self.model.horizon(self._x_op, self._f_op, self._lam_op[:self.nl], self._feet, self._contact,
                               self._R_op, self.dt, self.N, self._vals, self._rhs)
            return
        status = self._horizon_fn(self._x_op.ctypes.data, self._f_op.ctypes.data,
                                  *([self._lam_op.ctypes.data] if self.nl else []),
                                  self._feet.ctypes.data, self._contact.ctypes.data,
                                  self._R_op.ctypes.data, self._params.ctypes.data, self.dt, self.N,
                                  self._vals.ctypes.data, self._rhs.ctypes.data)
        if status != 0:
            raise LibraryError(f"safecoop_srb horizon linearization failed with status {status}")

    def _solve_qp(self):
        import piqp

        if self._G_changed:
            self._write_pyramids()
        if self._solver is None:
            self._solver = piqp.SparseSolver()
            s = self._solver.settings
            s.verbose = False
            s.compute_timings = False
            # The variables are ordered stage by stage: PIQP's multistage KKT solver exploits
            # that (0.72 ms against 0.94 ms with sparse LDLᵀ on this machine).
            s.kkt_solver = piqp.sparse_multistage
            s.preconditioner_reuse_on_update = True
            self._solver.setup(self._P, self._c, self._A, self._b, self._G, None, self._h_u,
                               self._x_l, self._x_u)
            self._piqp_solved = piqp.PIQP_SOLVED
        else:
            self._solver.update(c=self._c, A=self._A, b=self._b, h_u=self._h_u, x_l=self._x_l, x_u=self._x_u,
                                **({"G": self._G} if self._G_changed else {}))
        self._G_changed = False
        if self._solver.solve() != self._piqp_solved:
            return None, "not solved: " + str(self._solver.result.info.status).split(".")[-1]
        z = self._solver.result.x
        if not (np.abs(self._A @ z - self._b).max() <= EQ_TOLERANCE
                and (self._G @ z - self._h_u).max() <= INEQ_TOLERANCE
                and (self._x_l - z).max() <= INEQ_TOLERANCE
                and (z - self._x_u).max() <= INEQ_TOLERANCE):
            return None, "inaccurate"
        return z, "solved"

    def _fallback(self, status: str, contact_now: np.ndarray) -> MpcSolution:
        """Previous solution shifted by one step; forces on feet now in swing are zeroed."""
        self.failures += 1
        if self._previous is None or self.N < 2:
            f = self.gravity_forces(contact_now)
            lam = self._lam_op[:self.nl].copy()
            x_next = self._x_op.copy()
        else:
            z = self._previous
            f = z[self._f(1):self._f(1) + self.nf].copy()
            lam = z[self._lam(1):self._lam(1) + self.nl].copy()
            x_next = z[self._x(2):self._x(2) + self.nx].copy()
        f *= np.repeat(contact_now, 3)
        return MpcSolution(status, f, lam, x_next, None)
