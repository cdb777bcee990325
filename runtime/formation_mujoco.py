"""N quadrupeds on a rod graph (`models/formation.py`) in MuJoCo under all three layers.

The one loop (`runtime.loop`) at 1 kHz with `stacks.team.TeamStack` (N Kalman filters, every
rod fused as a measurement → the formation planner on the measured mounts projected on the
rods → the N-body SRB MPC at 200 Hz → one whole-body QP per robot) against `MujocoBackend` on
a scene with a ball joint and a `connect` equality per rod (`mujoco_scene`, loops closed by
redundant equalities). The log is sampled at 200 Hz and holds the simulator's truth beside
what the controllers estimated and planned; every safety number of the summary is judged on
the true mounts (`formation.summary` on them: goals, each agent, the CBF's rod points and the
whole rod against every obstacle), and falls on the true bases.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from safecoop.models import robot as robot_models
from safecoop.models.formation import Formation
from safecoop.models.world import BASE_PERIOD, ROBOT_GOAL_TOLERANCE

from . import formation, formation_planner, loop
from .backends import mujoco_scene
from .backends.mujoco_backend import MujocoBackend, SensorNoise, standing_state
from .gait import Gait
from .loop import Rates, Recorder
from .stacks import estimators
from .stacks.team import TeamStack


@dataclass
class TeamLog:
    formation: Formation
    robots: tuple
    columns: dict = field(default_factory=dict)  # name → (T, …), 200 Hz
    control_us: np.ndarray | None = None  # every tick's controller time [µs]
    ticks: int = 0
    wall_s: float = 0.0
    dt: float = BASE_PERIOD  # [s]
    mpc_failures: int = 0
    wbc_failures: tuple = ()
    planner_stats: object = None
    eta: int = 4


def run(f: Formation, duration: float = 60.0, gait: Gait = Gait(), progress=None, robots: tuple | None = None,
        pushes: tuple = (), noise: SensorNoise = SensorNoise(),
        planner: formation_planner.FormationPlanner | None = None) -> TeamLog:
    """`duration` seconds of the formation's robots (`robots`, default its agents' or A1s) in MuJoCo."""
    n = f.n_agents
    robots = tuple(robots or f.robots or ("a1",) * n)
    team = [robot_models.load(name) for name in robots]
    rod_mounts = np.array(robot_models.rod_mounts(team))
    bases = [(*p, r.start_height) for p, r in zip(f.starts, team)]
    scene = mujoco_scene.SceneSpec(
        bases=tuple(bases), obstacles=tuple((*o.center, o.radius) for o in f.obstacles), robots=robots,
        rod_mounts=tuple(map(tuple, rod_mounts)), rods=tuple((*rod.agents, rod.length) for rod in f.rods))
    backend = MujocoBackend.from_scene(scene, noise)
    backend.set_state([standing_state(p, robot=r) for p, r in zip(f.starts, team)])
    rates = Rates.for_scenario(f)
    ests = [estimators.make("kf", backend, i, rates.dt, bases[i], robots[i], simulated=True)
            for i in range(n)]
    planner = planner or formation_planner.FormationPlanner(f)
    stack = TeamStack(planner, ests, rates, gait, robots=robots)
    log = TeamLog(f, robots, dt=rates.dt, planner_stats=planner.stats, eta=planner.library.eta)

    def sample(k, t, y):
        truth = backend.truth()
        return {"t": t, "mounts": np.array([backend.trunk_point(i, rod_mounts[i]) for i in range(n)]),
                "base": np.array([st.q[0:3] for st in truth]), "est_mounts": stack.mounts.copy(),
                "est_base": np.array([e.q[0:3] for e in stack.states]), "planned": stack.phi.copy(),
                "u": stack.u.copy(), "rod_residuals": np.array(backend.rod_residuals()),
                "mpc_ok": stack.mpc_ok, "wbc_solved": np.array([s == "solved" for s in stack.wbc_status]),
                "tau_max": max(float(np.abs(tq).max()) for tq in stack.torques)}

    recorder = Recorder(sample)
    control_us = np.zeros(int(round(duration / rates.dt)))

    def after_tick(k):
        control_us[k] = stack.control_us
        return False

    wall = time.perf_counter()
    log.ticks = loop.run(backend, stack, rates, duration, recorder, pushes=pushes, progress=progress,
                         stop=after_tick)
    log.wall_s = time.perf_counter() - wall
    log.control_us = control_us[:log.ticks]
    log.columns = recorder.arrays()
    log.mpc_failures = stack.mpc.failures
    log.wbc_failures = tuple(w.failures for w in stack.wbc)
    return log


def summary(log: TeamLog) -> dict:
    """The planar judgement of `formation.summary` on the true mounts (its rods' planar lengths
    are reported, not judged: tilting trunks move 3-D mounts by more than the planner's band),
    with the goal tolerance of robots, falls, the rods' connect residuals, estimator and
    layer records."""
    f, a = log.formation, log.columns
    true_run = formation.FormationRun(f, a["t"], a["mounts"][:, :, :2].reshape(len(a["t"]), -1), a["u"],
                                      np.zeros(len(a["t"])), log.planner_stats, log.eta)
    planar = formation.summary(true_run)
    for rod in planar["rods"]:
        rod.pop("in_band"), rod.pop("band_m")
    goal_error = planar["goal_error_m"]
    est_error = np.linalg.norm(a["est_base"] - a["base"], axis=2)
    fall = np.array([robot_models.load(r).fall_height for r in log.robots])
    keep = ("scenario", "agents", "rods", "topology", "goal_error_m", "min_agent_h", "min_coordination_h",
            "min_whole_rod_h", "deadlocks_detected", "deadlocks_resolved", "path_plans_failed", "events",
            "qp_failures", "relaxed_ticks", "zero_velocity_ticks")
    return {
        "layers": "planner,mpc,wbc (MuJoCo)",
        "robots": list(log.robots),
        "judged_on": "truth",
        **{k: planar[k] for k in keep},
        "reached_goal": bool(goal_error <= ROBOT_GOAL_TOLERANCE),
        "goal_tolerance_m": ROBOT_GOAL_TOLERANCE,
        "clear_by_truth": planar["clear"],
        "fell": bool((a["base"][:, :, 2].min(axis=0) < fall).any()),
        "base_height_min_m": [float(v) for v in a["base"][:, :, 2].min(axis=0)],
        "rod_connect_error_max_m": float(a["rod_residuals"].max()),
        "estimator_position_error_max_m": float(est_error.max()),
        "mpc_failures": log.mpc_failures,
        "wbc_failures": [int(v) for v in log.wbc_failures],
        "wbc_success_rate": float(1 - sum(log.wbc_failures) / (len(log.robots) * max(1, log.ticks))),
        "torque_max_N_m": float(a["tau_max"].max()),
        "control_tick_us": {"median": float(np.median(log.control_us)), "p99": float(np.percentile(log.control_us, 99))},
        "real_time_factor": log.ticks * log.dt / log.wall_s,
        "duration_s": log.ticks * log.dt,
    }


def write_csv(path, log: TeamLog) -> None:
    """mujoco.csv at 200 Hz: t, x1, y1, …, xN, yN (true mounts [m]) first, then the estimated
    mounts, the true and estimated base heights, the planned reference, the safe velocity, every
    rod's connect residual and the layers' statuses."""
    a, n = log.columns, len(log.robots)
    T = len(a["t"])
    agents = range(1, n + 1)
    names = ["t", *(f"{c}{i}" for i in agents for c in "xy"), *(f"est_{c}{i}" for i in agents for c in "xy"),
             *(f"base_z{i}" for i in agents), *(f"est_base_z{i}" for i in agents),
             *(f"ref_{c}{i}" for i in agents for c in "xy"), *(f"u_{c}{i}" for i in agents for c in "xy"),
             *(f"rod_residual{r + 1}" for r in range(len(log.formation.rods))),
             "mpc_ok", *(f"wbc{i}_solved" for i in agents)]
    cols = [a["t"][:, None], a["mounts"][:, :, :2].reshape(T, -1), a["est_mounts"][:, :, :2].reshape(T, -1),
            a["base"][:, :, 2], a["est_base"][:, :, 2], a["planned"], a["u"], a["rod_residuals"],
            a["mpc_ok"][:, None], a["wbc_solved"]]
    table = np.column_stack([np.asarray(c, dtype=float) for c in cols])
    np.savetxt(path, table, delimiter=",", fmt="%.9g", header=",".join(names), comments="")


def one_line(s: dict) -> str:
    h = formation.clearance_text(s, 3)
    return (f"{s['scenario']} ({s['agents']} robots, {len(s['rods'])} rods) in MuJoCo: reached_goal={s['reached_goal']} "
            f"goal_error={s['goal_error_m']:.3f} m fell={s['fell']} clear_by_truth={s['clear_by_truth']} "
            f"({h}) MPC failures={s['mpc_failures']} "
            f"WBC {100 * s['wbc_success_rate']:.2f} % solved; real-time factor {s['real_time_factor']:.2f}")
