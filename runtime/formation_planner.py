"""The planner for N agents on any rod graph (`models/formation.py`).

At φ = (x₁, y₁, …, x_N, y_N) [m] each tick solves

    φ̇_s = argmin_u (u − k_d)ᵀ P_s (u − k_d)      P_s = w·I_{2N}, k_d = gain·(goal − φ) [m/s]
          s.t.  G(φ) u ≤ b(φ)

whose rows are the pair planner's, rod by rod. Every CBF of the pair planner (`Planner`, paper
Sec. III-A) is a function of one rod's two ends only: the agents' and the rod points' obstacle
CBFs, and the two length CBFs (input-to-state safe, with the sampled-data margin). So the rows
of rod r = (i, j) are the generated pair rows evaluated at φ_r = (p_i, p_j), with their four
columns placed at u_i and u_j, with every obstacle inflated so that the CBF's points keep the
whole rod clear, not only themselves (`inflated`). An agent on several rods gets its own
obstacle rows once, from its longest rod: that rod's inflation is the largest, and the shorter
rods' segments from the agent need no more (the rest would repeat weaker rows). A closed loop (a triangle) gives more length rows
than the N agents have independent distances; as inequalities they are redundant, not
contradictory, and the QP stays feasible where the starts are (the file is checked for it).

The QP is solved by DAQP (dual active set) and accepted only at max(G u − b) ≤ 1e-7; else the
minimum-violation relaxation, then zero (counted), as the pair planner does.

Deadlocks (`deadlock_resolution`, on by default as for the pair): the pair's stall detector on
Φ; on a stall the formation, frozen in the shape it has, is planned a path over its centre and
heading (`formation_path`: one rigid body whatever N) and follows it as the new nominal, the
CBF-QP filtering every step. A formation that would have to bend to pass gets no path and
stays stalled, and says so (`reached_goal` false). Not generalized: obstacle culling.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from safecoop.models.formation import Formation
from safecoop.models.world import GOAL_TOLERANCE

from . import formation_path, rod_path
from .deadlock import StallDetector
from .library import PlannerLibrary, RowsCall, load_planner_library
from .qp import MinimumViolation, make_solver


def inflated(obstacles: np.ndarray, length: float, eta: int) -> np.ndarray:
    """Obstacles (qx, qy, r) with r → R = √(r² + (s/2)²), s = L/(η + 1) the spacing of the rod's
    CBF points (agents included): if every point is ≥ R from q, so is no point of the rod closer
    than r. (Between two points s apart, both ≥ R from q, the segment's nearest point to q is
    ≥ √(R² − s²/4) = r from it.) With the true r the rod may cut an obstacle between two points
    by up to r − √(r² − s²/4): 1.7 cm for r = 0.3 m and s = 0.2 m, measured so before this."""
    out = np.array(obstacles, dtype=float).reshape(-1, 3)
    out[:, 2] = np.sqrt(out[:, 2] ** 2 + (0.5 * length / (eta + 1)) ** 2)
    return out


@dataclass
class FormationStats:
    ticks: int = 0
    qp_failures: int = 0
    relaxed: int = 0
    zero_velocity: int = 0
    failure_statuses: dict = field(default_factory=dict)
    deadlocks_detected: int = 0
    deadlocks_resolved: int = 0
    path_plans_failed: int = 0
    events: list = field(default_factory=list)  # (tick, what happened)


class FormationPlanner:
    """The CBF-QP of the module doc; `step(φ)` → u (2N,) [m/s]."""

    def __init__(self, formation: Formation, library: PlannerLibrary | None = None):
        f, cfg = formation, formation.planner
        self.formation, self.config = f, cfg
        self.library = library or load_planner_library()
        obstacles = f.obstacle_array()
        sampled = cfg.rod_rows == "sampled-data"
        self.rows = []
        for rod in f.rods:
            gains = {"alpha_agent": cfg.alpha_agent, "alpha_co": cfg.alpha_co, "alpha_hc": cfg.alpha_hc_value,
                     "psi": rod.psi, "eps": cfg.epsilon, "dt": cfg.dt, "w_max": cfg.tangential_speed_max,
                     "obstacle_margin": 0.0, "rod_gap": 0.0}  # `inflated` below guards the rods
            self.rows.append(RowsCall(self.library, inflated(obstacles, rod.length, self.library.eta),
                                      np.array([gains[k] for k in self.library.gains_layout()]), sampled))
        n_obs, per = len(obstacles), self.library.rows_per_obstacle
        # an agent's own obstacle rows come from its longest rod: the largest inflation, which
        # every rod's segments from that agent need (`inflated`)
        longest = {a: max((k for k, rod in enumerate(f.rods) if a in rod.agents), key=lambda k: f.rods[k].length)
                   for a in range(f.n_agents)}
        self._keep, self._columns = [], []
        for k, (rod, rows) in enumerate(zip(f.rods, self.rows)):
            mask = np.ones(rows.m, dtype=bool)
            for end, agent in enumerate(rod.agents):  # rows end, end + per, …: this end's obstacle rows
                if longest[agent] != k:
                    mask[end:n_obs * per:per] = False
            self._keep.append(np.flatnonzero(mask))
            i, j = rod.agents
            self._columns.append(np.array([2 * i, 2 * i + 1, 2 * j, 2 * j + 1]))
        self.n = 2 * f.n_agents
        self.m = sum(len(k) for k in self._keep)
        self.G = np.zeros((self.m, self.n))
        self.b = np.zeros(self.m)
        P = 2.0 * cfg.weight * np.eye(self.n)
        self._solver = make_solver("daqp" if cfg.solver == "generated" else cfg.solver, P, self.m)
        self._relaxation = MinimumViolation(P, self.m)
        self.goal = f.goals.ravel().copy()
        self.u = np.zeros(self.n)
        self.status = "solved"
        self.stats = FormationStats()
        self._detector = (StallDetector(cfg.dt, cfg.deadlock_window_s, cfg.deadlock_progress)
                          if cfg.deadlock_resolution else None)
        self._path: rod_path.PathFollower | None = None
        self._stall_origin: np.ndarray | None = None

    def rod_h(self) -> list[np.ndarray]:
        """Each rod's CBF values at the last step (the pair planner's layout, per rod)."""
        return [rows.h.copy() for rows in self.rows]

    def step(self, phi: np.ndarray) -> np.ndarray:
        start = 0
        for rod, rows, keep, cols in zip(self.formation.rods, self.rows, self._keep, self._columns):
            rows(self.formation.rod_pair(rod, phi))
            block = slice(start, start + len(keep))
            self.G[block] = 0.0
            self.G[block][:, cols] = rows.G[keep]  # the four columns of this rod's ends
            self.b[block] = rows.b[keep]
            start += len(keep)
        kd = self.config.gain * (self.goal - phi) if self._path is None else self._path.nominal(phi)
        q = -2.0 * self.config.weight * kd
        sol = self._solver.solve(q, self.G, self.b)
        self.stats.ticks += 1
        self.status = "solved"
        if self._detector is not None:
            self._watch_deadlock(phi, kd)
        if sol.ok:
            self.u[:] = sol.x
            return self.u
        self.stats.qp_failures += 1
        self.stats.failure_statuses[sol.status] = self.stats.failure_statuses.get(sol.status, 0) + 1
        relaxed, _ = self._relaxation.solve(q, self.G, self.b)
        if relaxed.ok:
            self.u[:], self.status = relaxed.x, "relaxed"
            self.stats.relaxed += 1
        else:
            self.u[:], self.status = 0.0, "zero"
            self.stats.zero_velocity += 1
        return self.u


    def _watch_deadlock(self, phi: np.ndarray, kd: np.ndarray) -> None:
        centre = phi.reshape(-1, 2).mean(axis=0)
        if self._stall_origin is not None and np.linalg.norm(centre - self._stall_origin) > rod_path.ESCAPE_DISTANCE:
            self.stats.deadlocks_resolved += 1
            self._stall_origin = None
            self.stats.events.append((self.stats.ticks, "deadlock resolved"))
        at_goal = np.linalg.norm((phi - self.goal).reshape(-1, 2), axis=1).max() <= GOAL_TOLERANCE
        if not self._detector.update(phi, kd) or at_goal:
            return
        self._detector.reset()
        if self._stall_origin is None:
            self.stats.deadlocks_detected += 1
            self._stall_origin = centre
        start = time.perf_counter()
        path = formation_path.plan(phi.copy(), self.goal, self.formation.rods, self.formation.obstacle_array(),
                                   self.config.path_clearance)
        took = time.perf_counter() - start
        if path is None:
            self.stats.path_plans_failed += 1
            self.stats.events.append((self.stats.ticks, f"stall: no rigid path found ({took:.2f} s)"))
            return
        self._path = rod_path.PathFollower(path, self.config.path_speed)
        self.stats.events.append((self.stats.ticks, f"stall: following a {len(path)}-waypoint rigid path "
                                                    f"({took:.2f} s to plan)"))


def project_on_rods(phi: np.ndarray, formation: Formation, tolerance: float = 1e-12, iterations: int = 20) -> np.ndarray:
    """Φ on the rods' manifold from measured agent positions: every ‖p_i − p_j‖ = L_r, moved as
    little as first order allows. The N-agent form of `planner.project_on_rod` (the same point
    for a pair: the centre and heading kept), so that measured mounts, which disagree with the
    rods by millimetres, can feed the planner without the length rows reading estimation error as
    a rod leaving its band. Gauss–Newton on c_r(Φ) = ‖p_i − p_j‖² − L_r² = 0 with the
    minimum-norm step Φ ← Φ − J⁺ c (J⁺ the pseudo-inverse, so a closed loop's redundant rows
    are harmless), until max |‖p_i − p_j‖ − L_r| ≤ `tolerance` [m]; ValueError if it does not
    converge (measurements no rigid formation fits, e.g. a triangle's sides that cannot close)."""
    x = np.array(phi, dtype=float)
    n = len(x)
    J = np.zeros((len(formation.rods), n))
    for _ in range(iterations):
        c = np.empty(len(formation.rods))
        J[:] = 0.0
        worst = 0.0
        for k, rod in enumerate(formation.rods):
            i, j = rod.agents
            d = x[2 * i:2 * i + 2] - x[2 * j:2 * j + 2]
            c[k] = d @ d - rod.psi
            worst = max(worst, abs(np.sqrt(d @ d) - rod.length))
            J[k, 2 * i:2 * i + 2], J[k, 2 * j:2 * j + 2] = 2 * d, -2 * d
        if worst <= tolerance:
            return x
        x -= np.linalg.pinv(J) @ c
    raise ValueError(f"project_on_rods: no rigid formation within {tolerance} m after {iterations} steps "
                     f"(worst rod off by {worst:.3g} m)")
