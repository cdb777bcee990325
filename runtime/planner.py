"""The safety-critical planner (paper Sec. III-A): a CBF-QP on the planar pair, 200 Hz.

At configuration φ = (x1, y1, x2, y2) [m] each tick solves

    φ̇_s = argmin_u (u − k_d)ᵀ P_s (u − k_d)      P_s = w·I₄, k_d = gain·(goal − φ) [m/s]
          s.t.  G(φ) u ≤ b(φ)

i.e. ½ uᵀ(2P_s)u − (2P_s k_d)ᵀu, where the rows G u ≤ b are ∇h(φ)ᵀu ≥ −α h(φ) for every
agent and coordination CBF of every obstacle and for the holonomic pair (see
`safecoop.codegen.planner_model` for the CBFs and the sampled-data rod rows). By default
(`solver = "generated"`) the whole tick is one call into the generated C library
(`safecoop_planner_tick`): the rows, the nominal, the QP — with P_s a multiple of the
identity, the projection of k_d onto the polyhedron, by a dual active set on the ≤ 4 active
rows — and its acceptance at a KKT point. The reference paths stay selectable: the rows in C
and the QP by DAQP (dual active set, called directly), PIQP (set up once, updated in place),
or any qpsolvers backend by name.
With the generated tick or DAQP and at least `culling.MIN_OBSTACLES` obstacles, only obstacles that can matter this
tick become rows (`runtime/culling.py`: the bound, and the check that the dropped rows hold at
the solution, else every obstacle again): the same velocity, at a cost set by the nearby ones.

Fallback: a solve that is not "solved" (infeasible, inaccurate, iteration limit, numerics)
is never used. The planner then solves the minimum-violation relaxation (`qp.MinimumViolation`:
slack on every row, ρ‖s‖² ≫ the nominal's cost, |u| bounded): the velocity of least squared
violation. Zero velocity would keep every h where it is (φ⁺ = φ) but, when the rows cannot all
hold at φ (measured state after a push, a thin rod slab where the solver fails), it keeps the
failure forever; the relaxation moves φ toward the set where they hold, and each tick's
violation s enters the CBF step as a bounded disturbance, h⁺ ≥ (1 − αΔt)h − Δt·s. Only if the
relaxation fails too is zero velocity commanded. All three outcomes are counted.

Deadlocks: when enabled, a stall detector (`deadlock.StallDetector`) watches progress
against the nominal; on a stall the nominal switches to following an SE(2) waypoint path
of the rod (`rod_path.plan`) to the goal, and the CBFs keep guarding every step. The search
takes 30–350 ms: in simulation it runs inside the tick (time waits for it); against real time
(`plan_paths_in_background`) it runs in a worker process, so the control loop never waits
for it (a thread would hold the interpreter's lock from the 1 kHz loop), and the planner keeps
its current nominal, still CBF-filtered, until the path arrives.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import time
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from safecoop.models.errors import InputError
from safecoop.models.scenario import Scenario
from safecoop.models.world import GOAL_TOLERANCE

from . import culling, rod_path
from .deadlock import StallDetector
from .library import PlannerLibrary, PlannerTick, RowsCall, load_planner_library
from .qp import PRIMAL_TOLERANCE, MinimumViolation, SolverError, make_solver



@dataclass
class PlannerStats:
    ticks: int = 0
    qp_failures: int = 0  # ticks whose QP failed (the relaxation answered them)
    failure_statuses: dict = field(default_factory=dict)
    relaxed: int = 0  # ticks answered by the minimum-violation relaxation
    max_violation: float = 0.0  # its largest slack [m/s in the rows' units]
    zero_velocity: int = 0  # ticks where the relaxation failed too
    culling_retries: int = 0  # culled ticks solved again with every obstacle (runtime/culling.py)
    deadlocks_detected: int = 0
    deadlocks_resolved: int = 0  # episodes after which the rod centre moved ESCAPE_DISTANCE
    path_replans: int = 0  # stalls again while escaping
    path_plans_failed: int = 0
    events: list = field(default_factory=list)  # (tick, text)


def project_on_rod(mount_1, mount_2, length: float) -> np.ndarray:
    """φ on the rod manifold from two measured mounts: centre and heading kept, length = model's.

    The rod is rigid: its true length is L whatever the estimates say, while estimated mounts
    disagree with L at the millimetre level (two independent estimators), forty times the
    planner's band √((1±ε)ψ) (±25 µm). Fed raw, h_hc would read the estimation error as a rod
    leaving its safe set and the rod rows would spend the QP on correcting a length no velocity
    can change. Projected, φ = (c − ½L e, c + ½L e), c = ½(m₁ + m₂), e = (m₂ − m₁)/‖m₂ − m₁‖,
    sits at the band's centre (h_hc¹ = h_hc² = εψ), and what the estimates do say — where the
    rod is and which way it points — enters every obstacle CBF. The tracking error of the
    robots is then the planner's input disturbance (the paper's ISSf setting).
    """
    # plain floats: numpy's calls cost µs each
    x1, y1, x2, y2 = float(mount_1[0]), float(mount_1[1]), float(mount_2[0]), float(mount_2[1])
    cx, cy, dx, dy = 0.5 * (x1 + x2), 0.5 * (y1 + y2), x2 - x1, y2 - y1
    half = 0.5 * length / max(math.hypot(dx, dy), 1e-9)
    return np.array([cx - half * dx, cy - half * dy, cx + half * dx, cy + half * dy])


LEASH = 0.1  # δ: the reference the robots track stays this close to the measured rod [m]


class LeashedReference:
    """The configuration the robots are asked to track: the plan, leashed to the measurement.

    Between planner ticks the reference advances with the safe velocity, φ_ref ← φ_ref + T u
    (T the planner period [s]); at each tick it is pulled back to the measured configuration
    φ_m (on the rods' manifold), moved by a rigid motion of at most δ [m] in its centroid and
    δ/2 at the farthest agent in its turn (so no agent more than 1.5δ),

        φ_ref,i ← c_m + sat_δ(c_ref − c_m) + Rot(sat_{δ/(2ρ)}(θ)) (φ_m,i − c_m),

    with c the agents' centroid, θ the rotation that best carries φ_m onto φ_ref about it
    (2-D Procrustes: θ = atan2(Σ (m_i − c_m) × (r_i − c_ref), Σ (m_i − c_m)·(r_i − c_ref))) and
    ρ the largest distance of an agent from c_m, so no agent is moved more than δ/2 by the turn.
    For the pair this is the rod's centre and heading, saturated at δ and δ/L, on a rod of the
    measured (projected) length L. The planner itself is fed the measurement: its CBFs judge
    where the robots are. The leash gives the MPC the position error it needs to resist a push
    (its position weights are 30–3000× its velocity weight, and a reference re-anchored on the
    measurement every tick would leave it none), while a reference at most 1.5δ from a state the
    planner's rows hold at cannot lead the robots far into what the planner would forbid.
    """

    def __init__(self, phi0: np.ndarray, delta: float):
        self.phi = np.asarray(phi0, dtype=float).copy()
        self.delta = delta

    def leash(self, measured: np.ndarray) -> np.ndarray:
        # plain floats over the agents: a dozen numpy calls on (n, 2) arrays cost ≈ 65 µs
        ref, m = self.phi.tolist(), np.asarray(measured, dtype=float).tolist()
        if len(m) != len(ref):
            raise ValueError(f"measured has {len(m)} coordinates, the reference {len(ref)}")
        if not all(map(math.isfinite, m)):
            raise ValueError(f"leash: the measured positions {m} are not finite")
        n = len(m) // 2
        crx, cry, cmx, cmy = sum(ref[0::2]) / n, sum(ref[1::2]) / n, sum(m[0::2]) / n, sum(m[1::2]) / n
        a = [(m[2 * i] - cmx, m[2 * i + 1] - cmy) for i in range(n)]
        cross = dot = reach = 0.0
        for (ax, ay), bx, by in zip(a, ref[0::2], ref[1::2]):
            bx, by = bx - crx, by - cry
            cross, dot, reach = cross + (ax * by - ay * bx), dot + (ax * bx + ay * by), max(reach, ax * ax + ay * ay)
        if not reach > 0.0:
            raise ValueError(f"leash: the measured positions {m} coincide")
        lim = self.delta / (2.0 * math.sqrt(reach))
        th = min(max(math.atan2(cross, dot), -lim), lim)
        dx, dy = crx - cmx, cry - cmy
        norm = math.hypot(dx, dy)
        if norm > self.delta:
            dx, dy = dx * (self.delta / norm), dy * (self.delta / norm)
        c, s = math.cos(th), math.sin(th)
        self.phi = np.array([v for ax, ay in a for v in (cmx + dx + ax * c - ay * s, cmy + dy + ax * s + ay * c)])
        return self.phi

    def advance(self, u: np.ndarray, period: float) -> None:
        self.phi = self.phi + period * u


def _pin(cpu: int) -> None:
    os.sched_setaffinity(0, {cpu})


def _timed_plan(*args) -> tuple:
    t0 = time.perf_counter()
    return rod_path.plan(*args), time.perf_counter() - t0


class Planner:
    """Stateful CBF-QP planner for one scenario; `step(phi)` returns the safe velocity."""

    def __init__(self, scenario: Scenario, library: PlannerLibrary | None = None, cull: bool = True):
        cfg = scenario.planner
        self.scenario, self.config = scenario, cfg
        self.library = library or load_planner_library()
        self.sampled_data = cfg.rod_rows == "sampled-data"
        gains = {"alpha_agent": cfg.alpha_agent, "alpha_co": cfg.alpha_co,
                 "alpha_hc": cfg.alpha_hc_value, "psi": scenario.psi, "eps": cfg.epsilon,
                 "dt": cfg.dt, "w_max": cfg.tangential_speed_max, "obstacle_margin": 0.0, "rod_gap": 0.0}
        self.rows = RowsCall(self.library, scenario.obstacle_array(),
                             np.array([gains[k] for k in self.library.gains_layout()]),
                             self.sampled_data)
        # rod_gap: half the spacing of the rod's CBF points (agents included), so the rows guard
        # the whole segment (`RowsCall.guard`); the estimate margin starts at 0 (`guard`)
        self.rod_gap = 0.5 * scenario.rod_length / (self.library.eta + 1) if cfg.guard_whole_rod else 0.0
        self.margin = 0.0
        self.rows.guard(0.0, self.rod_gap)
        self._two_ps = 2.0 * cfg.weight
        self.goal = scenario.goals.copy()
        self.tick = self.solver = None
        if cfg.solver != "generated":
            try:
                self.solver = make_solver(cfg.solver, self._two_ps * np.eye(4), self.rows.m)
            except SolverError as exc:
                raise InputError(scenario.source, "planner.solver", str(exc)) from None
        self._relaxation = MinimumViolation(self._two_ps * np.eye(4), self.rows.m)
        self._obstacles = scenario.obstacle_array().reshape(-1, 3)
        self._culling = (culling.ObstacleCulling(self._obstacles, min(cfg.alpha_agent, cfg.alpha_co))
                         if cull and cfg.solver in ("generated", "daqp")
                         and len(self._obstacles) >= culling.MIN_OBSTACLES
                         else None)
        self.u = np.zeros(4)
        if cfg.solver == "generated":
            self.tick = PlannerTick(self.rows, self.goal, cfg.gain, cfg.weight, PRIMAL_TOLERANCE,
                                    self._culling, self.u)
        self._phi = np.zeros(4)  # the last step's φ (for `h`)
        self._rows_hold_all = True  # rows.obstacles is every obstacle in order, rows.h complete
        self.stats = PlannerStats()
        self.status = "solved"  # how the last tick's velocity came about: solved, relaxed or zero
        self._q = np.zeros(4)
        self._kd = np.zeros(4)
        self._path: rod_path.PathFollower | None = None
        self._stall_origin: np.ndarray | None = None
        self._detector = (StallDetector(cfg.dt, cfg.deadlock_window_s, cfg.deadlock_progress)
                          if cfg.deadlock_resolution else None)
        self._workers: ProcessPoolExecutor | None = None  # plan_paths_in_background
        self._pending: Future | None = None  # a path being searched for

    def plan_paths_in_background(self, cpu: int | None = None) -> None:
        """Search rod paths in a worker process from now on, started here, once; on `cpu` if
        given (`twin.cpus_apart`). It is forked (nothing to import again, and a script without a
        `__main__` guard works), so call this before the run starts other threads (link, twin
        reader). `close()` ends it."""
        if self._detector is None or self._workers is not None:
            return
        # not niced: beside a busy-waiting loop and twin, a 0.25 s search took > 36 s at nice 19
        # and 1.4 s at nice 5 (the stall went on meanwhile), 0.48 s at nice 0
        self._workers = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("fork"),
                                            initializer=None if cpu is None else _pin, initargs=(cpu,))
        self._workers.submit(int).result()  # the worker is up

    def close(self) -> None:
        if self._workers is not None:
            self._workers.shutdown(wait=False, cancel_futures=True)
            self._workers = None

    def guard(self, margin: float) -> None:
        """From the next step on, every obstacle row keeps the estimated clearance ≥ `margin` δ
        [m] (`margins.py`: the estimate's uncertainty), on top of the whole-rod guard."""
        if margin != self.margin:
            self.rows.guard(margin, self.rod_gap)
            self.margin = margin

    # -- nominal ---------------------------------------------------------------------------
    def nominal(self, phi: np.ndarray) -> np.ndarray:
        """k_d(φ): the paper's gain·(goal − φ), or the waypoint follower after a deadlock."""
        if self._path is not None:
            return self._path.nominal(phi)
        np.subtract(self.goal, phi, out=self._kd)
        self._kd *= self.config.gain
        return self._kd

    def goal_error(self, phi: np.ndarray) -> float:
        """max_i ‖φ_i − goal_i‖ [m]."""
        e = phi - self.goal
        return float(max(np.hypot(e[0], e[1]), np.hypot(e[2], e[3])))

    # -- one tick --------------------------------------------------------------------------
    def step(self, phi: np.ndarray) -> np.ndarray:
        """Safe velocity φ̇_s [m/s] at φ; the minimum-violation velocity (counted) if the QP fails."""
        if self.tick is not None:
            return self._step_generated(phi)
        kd = self.nominal(phi)
        np.multiply(kd, -self._two_ps, out=self._q)
        self._phi[:] = phi
        sol = None
        if self._culling is not None:
            changed, speed = self._culling.update(phi, self.u, self.rows.guard_excess)
            kept = self._culling.kept
            if changed or self._rows_hold_all:
                self.rows.obstacles[:len(kept)] = self._obstacles[kept]
            self._rows_hold_all = False
            self.rows(phi, len(kept))
            sol = self.solver.solve(self._q, *self.rows.rows(len(kept)))
            if not (sol.ok and np.sqrt(sol.x @ sol.x) < speed):  # a dropped row might bind
                self.stats.culling_retries += 1
                sol = None
        if sol is None:
            self._evaluate_every_obstacle(phi)
            sol = self.solver.solve(self._q, self.rows.G, self.rows.b)
        self._finish(phi, kd, sol.x if sol.ok else None, sol.status)
        return self.u

    def _step_generated(self, phi: np.ndarray) -> np.ndarray:
        """`step` as one C call: the nominal (unless a waypoint path leads), the culling test,
        rows, QP, acceptance."""
        tick = self.tick
        nominal = None if self._path is None else self._path.nominal(phi)
        self._phi[:] = phi
        status = tick(phi, nominal)
        self._rows_hold_all = not tick.io.culled
        self.stats.culling_retries = tick.io.retries
        if status != "solved":
            np.multiply(tick.kd, -self._two_ps, out=self._q)  # the relaxation's linear term
        self._finish(phi, tick.kd, tick.u if status == "solved" else None, status)
        return self.u

    def _finish(self, phi: np.ndarray, kd: np.ndarray, u: np.ndarray | None, status: str) -> None:
        """Use an accepted velocity, or answer a failed QP with the relaxation (then zero)."""
        self.stats.ticks += 1
        self.status = "solved"
        if u is not None:
            self.u[:] = u
        else:
            self.stats.qp_failures += 1
            self.stats.failure_statuses[status] = self.stats.failure_statuses.get(status, 0) + 1
            relaxed, violation = self._relaxation.solve(self._q, self.rows.G, self.rows.b)
            if relaxed.ok:
                self.u[:] = relaxed.x
                self.status = "relaxed"
                self.stats.relaxed += 1
                self.stats.max_violation = max(self.stats.max_violation, violation)
            else:
                self.u[:] = 0.0
                self.status = "zero"
                self.stats.zero_velocity += 1
        if self._detector is not None:
            self._collect_path()
            self._watch_deadlock(phi, kd)

    @property
    def h(self) -> np.ndarray:
        """CBF values at the last `step`'s φ (layout: manifest's obstacle rows, then h_hc); after
        a culled tick every obstacle is evaluated again here (for logs, not the control path)."""
        if not self._rows_hold_all:
            self._evaluate_every_obstacle(self._phi)
        return self.rows.h

    def _evaluate_every_obstacle(self, phi: np.ndarray) -> None:
        if not self._rows_hold_all:
            self.rows.obstacles[:] = self._obstacles
            self._rows_hold_all = True
        self.rows(phi)

    # -- deadlocks -------------------------------------------------------------------------
    def _watch_deadlock(self, phi: np.ndarray, kd: np.ndarray) -> None:
        if self._stall_origin is not None:
            center = 0.5 * (phi[0:2] + phi[2:4])
            if np.linalg.norm(center - self._stall_origin) > rod_path.ESCAPE_DISTANCE:
                self.stats.deadlocks_resolved += 1
                self._stall_origin = None
                self.stats.events.append((self.stats.ticks, "deadlock resolved"))
        if not self._detector.update(phi, kd) or self.goal_error(phi) <= GOAL_TOLERANCE:
            return
        if self._pending is not None:
            self._detector.reset()
            return  # a search is under way
        if self._stall_origin is None:  # a new episode; a stall while escaping is a replan
            self.stats.deadlocks_detected += 1
            self._stall_origin = 0.5 * (phi[0:2] + phi[2:4])
        else:
            self.stats.path_replans += 1
        args = (phi.copy(), self.goal, self.scenario.obstacle_array(), self.scenario.rod_length,
                self.config.path_clearance)
        self._detector.reset()
        if self._workers is not None:
            self._pending = self._workers.submit(_timed_plan, *args)
            self.stats.events.append((self.stats.ticks, "stall: searching an SE(2) path in the background"))
            return
        self._use_path(*_timed_plan(*args))

    def _collect_path(self) -> None:
        """Take a background search's path once it is done (called every tick)."""
        if self._pending is not None and self._pending.done():
            future, self._pending = self._pending, None
            if self._stall_origin is None:  # the stall resolved itself meanwhile: a stale path
                self.stats.events.append((self.stats.ticks, "stall resolved before its path arrived: path dropped"))
                return
            try:
                self._use_path(*future.result())
            except Exception as exc:  # noqa: BLE001 — the worker died: no path, the CBFs still guard
                self.stats.path_plans_failed += 1
                self.stats.events.append((self.stats.ticks, f"stall: the path search failed ({exc})"))

    def _use_path(self, path, took: float) -> None:
        if path is None:
            self.stats.path_plans_failed += 1
            self.stats.events.append((self.stats.ticks, f"stall: no SE(2) path found ({took:.2f} s)"))
            return
        self._path = rod_path.PathFollower(path, self.config.path_speed)
        self.stats.events.append(
            (self.stats.ticks, f"stall: following a {len(path)}-waypoint SE(2) path "
                               f"({took:.2f} s to plan)"))
