"""Two quadrupeds on the rod (A1s by default; any of `models/robots/`, mixed) in MuJoCo under all three layers: the run, its summary, mujoco.csv.

The one loop (`runtime.loop`) at 1 kHz with `stacks.team.TeamStack` (estimators → planner →
pair MPC → two WBCs; its docstring has the references and the planner feed) against
`MujocoBackend` (`backend="mujoco"`), or against the UDP twin (`backend="twin"`: MuJoCo in its
own process behind two A1 endpoints, `backends/twin.py`, driven through `A1PairBackend` in real
time, as two real A1s would be). Rates come from the scenario (`loop.Rates.for_scenario`). The
log is sampled at 200 Hz and holds the simulator's truth — true rod mounts, trunks, velocities —
beside what the controllers estimated and planned (with the twin: joined from its log through
the tick of robot 1's state at each sample); every safety number of the summary is computed
from the truth.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from safecoop.models import robot as robot_models
from safecoop.models.scenario import Scenario
from safecoop.models.world import BASE_PERIOD, ROBOT_GOAL_TOLERANCE

from . import clearance, consistency, loop, realtime
from .backends import mujoco_scene
from .backends.base import rotation_matrices
from .backends.perturbation import Perturbation
from .backends.mujoco_backend import MujocoBackend, SensorNoise, standing_state
from .backends.twin import check_backend
from .gait import Gait
from .loop import Rates, Recorder
from .planner import Planner
from .pose_fix import MocapEmulator, UdpPoseFeed
from .stacks import estimators
from .quiet_ticks import QuietTicks
from .stacks.team import TeamStack
from .timing import deadlines


@dataclass
class CooperativeLog:
    columns: dict = field(default_factory=dict)  # name → (T, …) array, sampled at 200 Hz
    mpc_failures: int = 0
    wbc_failures: tuple = (0, 0)
    planner_stats: object = None
    eta: int = 4
    wall_s: float = 0.0
    ticks: int = 0
    dt: float = BASE_PERIOD  # [s]
    estimator: str = "kf"
    open_loop: bool = False
    robots: tuple = ("a1", "a1")
    fall_heights: tuple = (0.15, 0.15)  # [m], per robot
    model: object = None
    qpos: list = field(default_factory=list)  # MuJoCo qpos every `record_every` ticks (video)
    control_us: np.ndarray | None = None  # the controller's time on every tick [µs]
    backend: str = "mujoco"
    link: dict = field(default_factory=dict)  # twin: the senders' periods, the links' and twin's counters
    controller_error: str | None = None  # what the controller raised in a real-time run (it latched)
    pose_fixes: dict | None = None  # fixes used and rejected by reason, and their source's counts

    def arrays(self) -> dict:
        return self.columns


def run(scenario: Scenario, duration: float = 60.0, gait: Gait = Gait(), progress=None,
        estimator: str = "kf", pushes: tuple = (), open_loop: bool = False,
        noise: SensorNoise = SensorNoise(), record_every: int = 0,
        planner: Planner | None = None, on_tick=None, robots: tuple | None = None,
        backend: str = "mujoco", faults=None, link_options=None, addresses=None,
        async_mpc: bool = False, mocap: dict | None = None, pose_feed: tuple | None = None,
        perturbation: Perturbation = Perturbation(), settle_s: float | None = None,
        quiet_ticks: bool = True) -> CooperativeLog:
    """`robots` (names of `models/robots/`, default the scenario's agents' `robot`) say who
    carries the rod. `on_tick(backend, stack)`, if given, is called before the first tick and
    after every tick (benchmarks time the loop with it). `backend`: "mujoco", "twin"
    (`faults`: the twin's `TwinFaults`, `link_options` each `A1UdpBackend`'s limits; A1s, the
    Kalman filter, no video) or "a1": real A1s at `addresses` (two `a1_pair.RobotAddress`es),
    stood up first and sat down after (`realtime.drive`). `async_mpc` (twin, a1): the MPC on its
    own thread (`async_mpc.AsyncMpc`). `mocap` (MuJoCo): `pose_fix.MocapEmulator`'s keywords, pose
    fixes emulated from the truth; `pose_feed` (host, port): fixes from UDP datagrams
    (`pose_fix.UdpPoseFeed`); both fused into the filters (`pose_fix.PoseFixes`). `perturbation`
    (MuJoCo): what the plant has that the controllers' models do not (`backends.perturbation`).
    `settle_s` (MuJoCo): end the run early once the pair has stood at rest (`rest`) for this
    long [s] with every push over (`_Settled`; campaigns: nothing moves after that).
    `quiet_ticks` (MuJoCo, no `on_tick`): the ticks that run the 1 kHz layer alone in one C call
    each run (`quiet_ticks`; the same bits, 1.2–1.4× faster; their `control_us` is the C
    tick's alone); False: every tick from Python."""
    rates = Rates.for_scenario(scenario)
    robots = tuple(robots or scenario.robots)
    for name in robots:
        check_backend(backend, name, estimator, video=bool(record_every))
    team = [robot_models.load(name) for name in robots]
    rod_mounts = np.array(robot_models.rod_mounts(team))
    s = scenario.starts
    starts = [(s[0], s[1]), (s[2], s[3])]
    bases = [(*p, r.start_height) for p, r in zip(starts, team)]
    scene = mujoco_scene.SceneSpec(
        bases=tuple(bases), rod_length=scenario.rod_length,
        obstacles=tuple((*o.center, o.radius) for o in scenario.obstacles), robots=robots,
        rod_mounts=tuple(map(tuple, rod_mounts)), perturbation=perturbation)
    if backend != "mujoco" and perturbation != Perturbation():
        raise ValueError("a perturbation of the plant needs the in-process backend (mujoco)")
    if backend != "mujoco" and on_tick is not None:
        raise ValueError("on_tick needs the in-process backend")
    if mocap is not None and backend != "mujoco":
        raise ValueError("--mocap emulates motion capture from the simulator's truth: --backend mujoco")
    if pose_feed is not None and backend == "mujoco":
        raise ValueError("--pose-feed needs a run in real time (--backend twin or a1): the in-process "
                         "simulation runs ahead of the wall clock the fixes are stamped in")
    if backend == "twin":
        return _run_twin(scenario, duration, gait, progress, noise, faults, pushes, open_loop, planner, robots,
                         rates, scene, starts, bases, team, link_options or {}, async_mpc=async_mpc,
                         pose_feed=pose_feed)
    if backend == "a1":
        return _run_a1(scenario, duration, gait, progress, open_loop, planner, robots, rates, bases, team,
                       addresses, link_options or {}, async_mpc=async_mpc, pose_feed=pose_feed)
    backend = MujocoBackend.from_scene(scene, noise)
    backend.set_state([standing_state(p, robot=r) for p, r in zip(starts, team)])
    ests = [estimators.make(estimator, backend, i, rates.dt, bases[i], robots[i], simulated=True)
            for i in range(2)]
    planner = planner or Planner(scenario)
    stack = TeamStack(planner, ests, rates, gait, open_loop=open_loop, robots=robots)
    feed = _pose_source(stack, backend, mocap, pose_feed)
    log = CooperativeLog(planner_stats=planner.stats, eta=planner.library.eta, estimator=estimator,
                         open_loop=open_loop, model=backend.model, dt=rates.dt, robots=robots,
                         fall_heights=tuple(r.fall_height for r in team))
    obstacles = scenario.obstacle_array()

    def sample(k, t, y):
        if record_every and k % (record_every) == 0:
            log.qpos.append(backend.data.qpos.copy())
        return {"plant": backend.snapshot(), **_controller_sample(stack, planner, t)}

    recorder = Recorder(sample)
    quiet = None  # (built before the clock starts: its first use compiles it)
    settled = _Settled(pushes, rates.dt, settle_s) if settle_s is not None else None
    if quiet_ticks and on_tick is None and QuietTicks.supported(backend, stack):
        quiet = QuietTicks(backend, stack, horizon=None if settled is None else
                           (lambda k: settled.horizon(k, stack.standing)))
    wall = time.perf_counter()
    # every tick's controller time: the 200 Hz log samples only the MPC's ticks
    control_us = np.zeros(int(round(duration / rates.dt)))

    def after_tick(k):
        control_us[k] = stack.control_us
        if on_tick is not None:
            on_tick(backend, stack)
        return settled is not None and settled(k, stack.standing)

    if on_tick is not None:
        on_tick(backend, stack)
    log.ticks = loop.run(backend, stack, rates, duration, recorder, pushes=pushes, progress=progress,
                         stop=after_tick, quiet=quiet)
    _pose_fix_log(log, stack, feed)
    log.control_us = control_us[:log.ticks]
    log.wall_s = time.perf_counter() - wall
    log.columns = recorder.arrays()
    _controller_columns(log.columns)
    trunks = backend.trunks(log.columns.pop("plant"), rod_mounts)  # the plant's truth, derived after the run
    log.columns.update(rod_error=trunks.pop("rod_residuals")[:, 0], **trunks)
    log.columns.update(_clearances(log.columns["mounts"], obstacles, log.eta))
    log.mpc_failures = stack.mpc.failures
    log.wbc_failures = tuple(w.failures for w in stack.wbc)
    return log


class _Settled:
    """True once the team has stood at rest for `settle_s` [s] without a break and the last push
    ended at least that long ago: standing robots that nothing pushes do not move (the filters
    neither drift nor grow their covariance, `rest`), so a campaign's run can end there. The
    decision reads the controller's own state, never the truth."""

    def __init__(self, pushes, dt: float, settle_s: float):
        self.ticks = int(round(settle_s / dt))
        last = max((p.start + p.duration for p in pushes), default=0.0)
        self.quiet_from = int(round(last / dt)) + self.ticks
        self._standing_since = None

    def __call__(self, k: int, standing: bool) -> bool:
        if not standing:
            self._standing_since = None
            return False
        if self._standing_since is None:
            self._standing_since = k
        return k - self._standing_since >= self.ticks and k >= self.quiet_from

    def horizon(self, k: int, standing: bool) -> int:
        """How many ticks from k on may run, while `standing` stays as it is, before this says
        stop (on the last of them)."""
        if not standing:
            return 2**31 - 1
        since = k if self._standing_since is None else self._standing_since
        return max(since + self.ticks, self.quiet_from) - k + 1


def _pose_source(stack: TeamStack, backend, mocap: dict | None, pose_feed: tuple | None):
    """The stack's pose fixes: motion capture emulated from the in-process truth, a UDP feed
    (real time: its stamps are the wall clock's, `UdpPoseFeed`), or none."""
    if mocap is not None and pose_feed is not None:
        raise ValueError("--mocap and --pose-feed: choose one source of pose fixes")
    if mocap is not None:
        source = MocapEmulator(lambda i: backend.truth()[i].q[0:3], 2, **mocap)
        stack.use_pose_fixes(source, source.sigma)
        return source
    if pose_feed is not None:
        source = UdpPoseFeed(*pose_feed)
        stack.use_pose_fixes(source)
        return source
    return None


def _pose_fix_log(log, stack: TeamStack, source) -> None:
    if source is not None:
        log.pose_fixes = {**stack.pose_fixes.counts.as_dict(), "source": source.stats()}
        if isinstance(source, UdpPoseFeed):
            source.close()


def _clearances(mounts: np.ndarray, obstacles: np.ndarray, eta: int) -> dict:
    """h of the rod's points and of the whole rod at every sample of mounts (T, 2, 3), in one
    pass after the run (per sample in the 200 Hz log it cost ≈ 50 µs a tick)."""
    phi = np.asarray(mounts)[:, :, :2].reshape(-1, 4)
    return {"h_points": clearance.paper_points_h(phi, obstacles, eta),
            "h_rod": clearance.whole_rod_h(phi, obstacles)}


def _controller_sample(stack: TeamStack, planner: Planner, t: float) -> dict:
    """What the controllers estimated, planned and did at t: copies only (a sample is taken in
    the tick); `_controller_columns` derives the rest after the run."""
    return {"t": t, "est_mounts": stack.mounts.copy(), "planned": stack.phi.copy(),
            "measured_phi": stack.measured_phi.copy(), "u": stack.u.copy(),
            "est_pose": np.array([e.q[0:7] for e in stack.states]),
            "est_cov": stack.position_covariances(), "margin": stack.margin,
            "est_v_body": np.array([e.v[0:3] for e in stack.states]),
            "contact": np.concatenate([legs.contact for legs in stack.legs]),
            "planner_status": planner.status, "mpc_ok": stack.mpc_ok, "standing": stack.standing,
            "wbc_status": list(stack.wbc_status), "control_us": stack.control_us,
            "torques": np.concatenate(stack.torques)}


def _controller_columns(columns: dict) -> None:
    """The estimated bases and world velocities, and the largest torque of each sample [N·m],
    from `_controller_sample`'s raw columns (in place)."""
    if not columns:
        return
    pose, v_body = columns.pop("est_pose"), columns.pop("est_v_body")
    columns["est_base"] = pose[..., 0:3]
    columns["est_v_world"] = np.einsum("snij,snj->sni", rotation_matrices(pose[..., 3:7]), v_body)
    columns["tau_max"] = np.abs(columns.pop("torques")).max(axis=1)


def _run_twin(scenario, duration, gait, progress, noise, faults, pushes, open_loop, planner, robots, rates,
              scene, starts, bases, team, link_options, async_mpc: bool = False, pose_feed=None) -> CooperativeLog:
    """The pair against the UDP twin, in real time; the truth joined from the twin's log."""
    import tempfile

    from .backends.a1_pair import A1PairBackend, RobotAddress
    from .backends.twin import TwinFaults, TwinProcess, TwinSpec, cpus_apart, free_udp_ports, read_truth, with_twin_fault

    with cpus_apart() as twin_cpu:  # the twin and the path worker on one CPU, the controller on the rest
        planner = planner or Planner(scenario)
        try:
            planner.plan_paths_in_background(twin_cpu)  # real time: a path search must not stall the tick
            stack, log, recorder, ticks, control_us = _realtime_parts(planner, rates, bases, gait, open_loop,
                                                                      robots, team, "twin", async_mpc)
            feed = _pose_source(stack, None, None, pose_feed)
            with tempfile.TemporaryDirectory() as tmp:
                states = tuple(standing_state(p, robot=r) for p, r in zip(starts, team))
                spec = TwinSpec(scene=scene, states=states, noise=noise, faults=faults or TwinFaults(),
                                pushes=tuple(pushes), truth_path=f"{tmp}/truth.csv", cpu=twin_cpu)
                with TwinProcess(spec) as twin:
                    local = free_udp_ports(2)
                    addresses = [RobotAddress(i + 1, spec.host, twin.ports[i], local[i]) for i in range(2)]
                    with A1PairBackend(addresses, dt=rates.dt, local_host=spec.host, **link_options) as link:
                        report = realtime.drive(link, stack, rates, duration, recorder, progress,
                                                after_tick=lambda k: control_us.append(stack.control_us))
                    log.link = realtime.link_log(link)
                    log.link["twin"] = twin.close()
                    log.link["safety"] = with_twin_fault(link.safety, link.t0, log.link["twin"])
                truth = read_truth(spec.truth_path)
            _pose_fix_log(log, stack, feed)
        finally:
            planner.close()  # its path worker, whatever happened
    _finish(log, report, recorder, control_us, stack)
    log.columns.update(_pair_truth_at(truth, np.array(ticks), np.array(robot_models.rod_mounts(team)),
                                      scenario.obstacle_array(), log.eta))
    return log


def _run_a1(scenario, duration, gait, progress, open_loop, planner, robots, rates, bases, team, addresses,
            link_options, async_mpc: bool = False, pose_feed=None) -> CooperativeLog:
    """The pair on real A1s at `addresses` (two `RobotAddress`es): stand up, plan, sit down
    (`realtime.drive`). There is no truth: the log's true columns are the estimated mounts and
    bases (the base's velocity stands in for the mount's), and the summary says so (`judged_on`)."""
    from .backends.a1_pair import A1PairBackend

    planner = planner or Planner(scenario)
    try:
        planner.plan_paths_in_background(None)  # off the control thread; the CPU is the kernel's choice
        stack, log, recorder, _, control_us = _realtime_parts(planner, rates, bases, gait, open_loop, robots,
                                                              team, "a1", async_mpc)
        feed = _pose_source(stack, None, None, pose_feed)
        with A1PairBackend(addresses, dt=rates.dt, **link_options) as link:
            report = realtime.drive(link, stack, rates, duration, recorder, progress, stand=tuple(team),
                                    after_tick=lambda k: control_us.append(stack.control_us))
        log.link = {**realtime.link_log(link), "safety": link.safety, "posture": report.posture_dict()}
        _pose_fix_log(log, stack, feed)
    finally:
        planner.close()
    _finish(log, report, recorder, control_us, stack)
    c = log.columns
    if c:
        c.update({"mounts": c["est_mounts"], "base": c["est_base"], "v_world": c["est_v_world"],
                  "mount_velocity": c["est_v_world"], "rod_error": np.full(len(c["t"]), np.nan),
                  **_clearances(c["est_mounts"], scenario.obstacle_array(), log.eta)})
    return log


def _realtime_parts(planner, rates, bases, gait, open_loop, robots, team, backend: str, async_mpc: bool):
    """The stack (Kalman filters, no plant), its log, a recorder of what the controllers knew,
    the robots' state ticks (to join the twin's truth) and a list for every tick's controller time."""
    ests = [estimators.make("kf", None, i, rates.dt, bases[i], robots[i], simulated=backend == "twin")
            for i in range(2)]
    stack = TeamStack(planner, ests, rates, gait, open_loop=open_loop, robots=robots, async_mpc=async_mpc)
    log = CooperativeLog(planner_stats=planner.stats, eta=planner.library.eta, estimator="kf",
                         open_loop=open_loop, dt=rates.dt, robots=robots,
                         fall_heights=tuple(r.fall_height for r in team), backend=backend)
    ticks = []

    def sample(k, t, y):
        ticks.append(y[0].tick)
        return _controller_sample(stack, planner, t)

    return stack, log, Recorder(sample), ticks, []


def _finish(log, report, recorder, control_us, stack) -> None:
    stack.close()
    log.link["mpc"] = ({"runs": "in the control tick"} if stack.async_mpc is None
                       else {"runs": "on its own thread", **stack.async_mpc.stats()})
    log.wall_s, log.controller_error = report.wall_s, report.controller_error
    log.ticks = len(control_us)
    log.control_us = np.array(control_us)
    log.columns = recorder.arrays()
    _controller_columns(log.columns)
    log.mpc_failures = stack.mpc.failures
    log.wbc_failures = tuple(w.failures for w in stack.wbc)


def _pair_truth_at(truth: dict, ticks: np.ndarray, rod_mounts: np.ndarray, obstacles, eta: int) -> dict:
    """The twin's truth at the given state ticks [µs], as the in-process sample records it."""
    from .backends.twin import truth_at_ticks

    rows = truth_at_ticks(truth, ticks)
    out = {"mounts": [], "mount_velocity": [], "base": [], "v_world": []}
    for r in (1, 2):
        base, R, v_world, w_body = rows.pose(r)
        b = rod_mounts[r - 1]
        out["mounts"].append(np.column_stack([rows[f"m{r}_{c}"] for c in "xyz"]))
        out["mount_velocity"].append(v_world + np.einsum("tij,tj->ti", R, np.cross(w_body, b)))
        out["base"].append(base)
        out["v_world"].append(v_world)
    out = {k: np.stack(v, axis=1) for k, v in out.items()}
    out.update(_clearances(out["mounts"], obstacles, eta))
    out["rod_error"] = rows["rod_residual"]
    return out


def summary(log: CooperativeLog, scenario: Scenario) -> dict:
    """Goal, falls, truth clearances, tracking, estimator errors and layer statistics. On real
    robots (`judged_on` "estimate") the clearances are the estimate's, named so
    (`estimated_min_…`, `clear_by_estimate`), and there is no estimator error or rod residual."""
    a = log.arrays()
    if len(a.get("t", ())) < 2:
        return {"layers": "planner,mpc,wbc", "robots": list(log.robots), "backend": log.backend, "ran": False,
                "controller_error": log.controller_error, "safety": log.link.get("safety"), "link": log.link}
    truth = log.backend != "a1"
    judged = "truth" if truth else "estimate"
    named = "truth" if truth else "estimated"
    mounts_xy = a["mounts"][:, :, :2]
    goal_error = float(np.linalg.norm(mounts_xy[-1] - scenario.goals.reshape(2, 2), axis=1).max())
    h = clearance.minima(mounts_xy.reshape(len(a["t"]), 4), scenario.obstacle_array(), log.eta)
    velocity_error = a["mount_velocity"][:, :, :2].reshape(len(a["t"]), 4) - a["u"]
    est_error = a["est_base"] - a["base"]
    distance = np.linalg.norm(a["mounts"][:, 0] - a["mounts"][:, 1], axis=1)
    stats = log.planner_stats
    status = a["planner_status"]
    return {
        "layers": "planner,mpc,wbc (MuJoCo)",
        "robots": list(log.robots),
        "estimator": log.estimator,
        "planner_feed": "open-loop" if log.open_loop else "measured",
        "reached_goal": goal_error <= ROBOT_GOAL_TOLERANCE,
        "goal_error_m": goal_error,
        "fell": bool((a["base"][:, :, 2].min(axis=0) < np.array(log.fall_heights)).any()),
        "base_height_min_m": float(a["base"][:, :, 2].min()),
        "ran": True,
        "judged_on": judged,
        f"{named}_min_agent_h_m": h["min_agent_h"],
        f"{named}_min_coordination_h_m": h["min_coordination_h"],
        f"{named}_min_whole_rod_h_m": h["min_whole_rod_h"],
        f"clear_by_{judged}": bool(min(h.values()) > 0),
        "velocity_tracking_rms_m_per_s": float(np.sqrt(np.mean(velocity_error**2))),
        "estimator_error": None if not truth else {
            "position_rms_m": [float(v) for v in np.sqrt(np.mean(est_error**2, axis=(0, 1)))],
            "position_max_m": float(np.linalg.norm(est_error, axis=2).max()),
            "velocity_rms_m_per_s": [float(v) for v in
                                     np.sqrt(np.mean((a["est_v_world"] - a["v_world"]) ** 2, axis=(0, 1)))],
            "mount_error_max_m": float(np.linalg.norm(a["est_mounts"] - a["mounts"], axis=2).max()),
            **_consistency(a, log.estimator, scenario.planner.estimate_confidence)},
        "estimate_margin_m": {"max": float(a["margin"].max()), "last": float(a["margin"][-1])},
        "standing_fraction": float(np.mean(a["standing"])),
        "pose_fixes": log.pose_fixes,
        "rod_connect_error_max_m": float(a["rod_error"].max()) if truth else None,
        "mount_distance_m": [float(distance.min()), float(distance.max())],
        "wbc_failures": [int(f) for f in log.wbc_failures],
        "wbc_success_rate": float(1 - sum(log.wbc_failures) / (2 * log.ticks)),
        "torque_max_N_m": float(a["tau_max"].max()),
        "mpc_failures": log.mpc_failures,
        "planner_ticks": stats.ticks,
        "qp_failures": stats.qp_failures,
        "planner_relaxed_ticks": stats.relaxed,
        "planner_zero_velocity_ticks": stats.zero_velocity,
        "planner_max_violation": stats.max_violation,
        "planner_status_counts": {k: int(np.sum(status == k)) for k in np.unique(status)},
        "deadlocks_resolved": stats.deadlocks_resolved,
        "deadlocks_detected": stats.deadlocks_detected,
        "control_tick_us": {"median": float(np.median(log.control_us)),  # every tick
                            "p99": float(np.percentile(log.control_us, 99))},
        "real_time_factor": float(a["t"][-1] + log.dt * loop.Rates.for_scenario(scenario).every("record"))
        / log.wall_s if log.backend != "mujoco" else log.ticks * log.dt / log.wall_s,
        "backend": log.backend,
        **({"deadlines": {**deadlines(log.link["loop_period_ms"], log.link["period_ms"], log.link["overruns"],
                                      log.control_us), "mpc": log.link.get("mpc")},
            "safety": log.link["safety"], "link": log.link} if log.link else {}),
    }


def _consistency(a: dict, estimator: str, confidence: float) -> dict:
    """The filters' horizontal NEES (mean over robots and samples; `consistency`: one run's
    samples are correlated, the χ² band is for campaigns) and the share of samples whose error
    lies in the k-σ disc the planner's margin assumes (k = the planner's confidence, else 3)."""
    if estimator != "kf":
        return {}
    e = (a["base"] - a["est_base"])[..., :2]
    P = a["est_cov"]
    k = confidence or 3.0
    return {"position_nees_mean": float(consistency.nees(e, P).mean()),
            "within_k_sigma": {"k": k, "fraction": float(consistency.within_bound(e, P, k).mean())}}


def write_csv(path, log: CooperativeLog, scenario: Scenario) -> None:
    """mujoco.csv at 200 Hz: true mounts first (t, x1, y1, x2, y2), then everything else."""
    a = log.arrays()
    n = len(a["t"])
    names = ["t", "x1", "y1", "x2", "y2"]
    cols = [a["t"][:, None], a["mounts"][:, :, :2].reshape(n, 4)]
    names += ["est_x1", "est_y1", "est_x2", "est_y2"]
    cols.append(a["est_mounts"][:, :, :2].reshape(n, 4))
    for key, label in (("base", "base"), ("est_base", "est_base"), ("v_world", "v"), ("est_v_world", "est_v")):
        names += [f"{label}{i + 1}_{c}" for i in range(2) for c in "xyz"]
        cols.append(a[key].reshape(n, 6))
    # the filters' horizontal position covariance [m²] and the planner's margin δ [m]
    names += [f"est_P{i + 1}_{c}" for i in range(2) for c in ("xx", "xy", "yy")] + ["margin"]
    cols += [a["est_cov"].reshape(n, 2, 4)[:, :, [0, 1, 3]].reshape(n, 6), a["margin"][:, None]]
    names += ["ref_x1", "ref_y1", "ref_x2", "ref_y2"]  # the leashed reference the robots track
    cols.append(a["planned"])
    names += ["u_x1", "u_y1", "u_x2", "u_y2", "mount_vx1", "mount_vy1", "mount_vx2", "mount_vy2"]
    cols += [a["u"], a["mount_velocity"][:, :, :2].reshape(n, 4)]
    n_obs = a["h_rod"].shape[1]
    hp = a["h_points"]
    names += [f"h_agent{i + 1}_obs{k + 1}" for k in range(n_obs) for i in range(2)]
    cols.append(hp[:, :, :2].reshape(n, 2 * n_obs))
    names += [f"h_rod_obs{k + 1}" for k in range(n_obs)]
    cols.append(a["h_rod"])
    names += ["rod_residual", "rod_length"]
    cols += [a["rod_error"][:, None],
             np.linalg.norm(a["mounts"][:, 0] - a["mounts"][:, 1], axis=1)[:, None]]
    names += [f"contact{i + 1}_{leg}" for i in range(2) for leg in robot_models.LEGS]
    cols.append(a["contact"])
    # control_us at 200 Hz: the MPC's ticks (summary.json's control_tick_us is over every tick)
    names += ["planner_solved", "planner_relaxed", "mpc_ok", "wbc1_solved", "wbc2_solved", "control_us", "standing"]
    cols += [(a["planner_status"] == "solved")[:, None], (a["planner_status"] == "relaxed")[:, None],
             a["mpc_ok"][:, None], (a["wbc_status"] == "solved"), a["control_us"][:, None], a["standing"][:, None]]
    table = np.column_stack([np.asarray(c, dtype=float) for c in cols])
    np.savetxt(path, table, delimiter=",", fmt="%.9g", header=",".join(names), comments="")
