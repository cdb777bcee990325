"""Planner + MPC on the nonlinear interconnected SRB plant (no MuJoCo), and its summary.

The one loop (`runtime.loop`) at 1 kHz with `stacks.srb_pair.SrbPairStack` (its docstring has
the reference and the feet) against `backends.srb_backend.SrbPairBackend`; rates from the
scenario (planner) and 200 Hz for the MPC and the log. The planner is fed the plant's rod
mounts unless `open_loop`. COM tracking is measured against the reference the MPC was given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safecoop.models import robot as robot_models
from safecoop.models.scenario import Scenario

from safecoop.models.world import GOAL_TOLERANCE, friction_pyramid

from . import clearance, loop
from .backends.srb_backend import SrbPairBackend
from .gait import Gait
from .library import load_robot_library, load_srb_library
from .loop import Rates, Recorder
from .mpc import MpcWeights, SrbMpc
from .planner import Planner
from .srb import SrbParams, SrbPlant, log_so3
from .stacks.srb_pair import SrbPairStack

FRICTION_TOLERANCE = 1e-6  # [N]


@dataclass
class LayeredRun:
    scenario: Scenario
    t: np.ndarray  # (T,) MPC ticks [s]
    planned: np.ndarray  # (T, 4) φ_plan [m]
    com: np.ndarray  # (T, 2, 3) [m]
    com_ref: np.ndarray  # (T, 2, 3) [m]
    rotation_error: np.ndarray  # (T, 2) ‖log(Rᵀ R_des)‖ [rad]
    f: np.ndarray  # (T, 24) applied forces [N]
    lam: np.ndarray  # (T,) plant rod multiplier [N/m]
    contact: np.ndarray  # (T, 8)
    rod_length: np.ndarray  # (T,) mount distance [m]
    mpc_us: np.ndarray  # (T,) MPC tick wall time [µs]
    mpc_failures: int
    mpc_statuses: dict
    planner_stats: object
    mu: float
    mass: float
    mounts: np.ndarray  # (T, 2, 3) rod mounts [m]
    eta: int  # rod points with a coordination CBF (the planner library's)


def run(scenario: Scenario, duration: float = 60.0, mass: float | None = None,
        weights: MpcWeights = MpcWeights(), gait: Gait = Gait(), progress=None,
        record: list | None = None, open_loop: bool = False, planner: Planner | None = None) -> LayeredRun:
    """Simulate on the one loop; `record`, if given, receives each MPC tick's inputs (benchmarks)."""
    rates = Rates.for_scenario(scenario)
    srb = load_srb_library()
    params = SrbParams.from_library(load_robot_library("a1"), mass=mass)  # rod 5 cm above each COM (srb.MOUNT)
    planner = planner or Planner(scenario)
    mpc = SrbMpc(srb, params, 2, dt=rates.period("mpc"), mu=scenario.ground_friction, weights=weights)
    mount_xy = np.asarray(params.mount)[:2]
    s = scenario.starts
    z0 = robot_models.load("a1").nominal_height
    starts = np.array([[*(s[0:2] - mount_xy), z0], [*(s[2:4] - mount_xy), z0]])
    plant = SrbPlant(srb, params, starts, rod_length=scenario.rod_length)
    stack = SrbPairStack(planner, mpc, rates, starts, gait, open_loop=open_loop, record=record)

    def sample(k, t, plant):
        m = plant.mount_points()
        return {"planned": stack.phi.copy(), "com": plant.p.copy(), "com_ref": stack.com_ref.copy(),
                "rot": [np.linalg.norm(log_so3(R)) for R in plant.R], "f": stack.f * np.repeat(stack.contact, 3),
                "contact": stack.contact.copy(), "lam": plant.lam, "rod": np.linalg.norm(m[0] - m[1]),
                "us": stack.mpc_us, "mounts": m.copy()}

    recorder = Recorder(sample)
    loop.run(SrbPairBackend(plant, rates.dt), stack, rates, duration + rates.period("record"), recorder,
             progress=progress)
    a = recorder.arrays()
    return LayeredRun(scenario, np.arange(len(a["com"])) * rates.period("record"), a["planned"], a["com"],
                      a["com_ref"], a["rot"], a["f"], a["lam"], a["contact"], a["rod"], a["us"],
                      mpc.failures, stack.mpc_statuses, planner.stats, scenario.ground_friction, params.mass,
                      a["mounts"], planner.library.eta)


def friction_violation(f: np.ndarray, contact: np.ndarray, mu: float) -> float:
    """Largest violation [N] of f_z ≥ 0, |f_x| + |f_y| ≤ μ f_z (stance) and f = 0 (swing)."""
    F = f.reshape(len(f), -1, 3)
    stance = contact > 0
    cone = np.maximum(-F[..., 2], (F @ friction_pyramid(mu).T).max(axis=-1))
    swing = np.abs(F).max(axis=-1)
    return float(max(np.where(stance, cone, swing).max(), 0.0))


def summary(r: LayeredRun) -> dict:
    s = r.scenario
    err = np.linalg.norm(r.com - r.com_ref, axis=2)
    final = r.com[-1, :, :2] - s.goals.reshape(2, 2)
    goal_error = float(np.linalg.norm(final, axis=1).max())
    h = clearance.minima(r.mounts[:, :, :2].reshape(len(r.t), 4), s.obstacle_array(), r.eta)
    return {
        "layers": "planner,mpc",
        "mass_kg": r.mass,
        "reached_goal": goal_error <= GOAL_TOLERANCE,
        "goal_error_m": goal_error,
        "com_tracking_rms_m": float(np.sqrt(np.mean(err**2))),
        "com_tracking_max_m": float(err.max()),
        "orientation_error_max_rad": float(r.rotation_error.max()),
        "rod_length_error_max_m": float(np.abs(r.rod_length - s.rod_length).max()),
        "friction_cone_violation_max_N": friction_violation(r.f, r.contact, r.mu),
        "min_agent_h_actual": h["min_agent_h"],
        "min_coordination_h_actual": h["min_coordination_h"],
        "min_whole_rod_h_actual": h["min_whole_rod_h"],
        "mpc_failures": r.mpc_failures,
        "mpc_failure_statuses": r.mpc_statuses,
        "mpc_time_us": {"median": float(np.median(r.mpc_us)), "p99": float(np.percentile(r.mpc_us, 99))},
        "lambda_range_N_per_m": [float(r.lam.min()), float(r.lam.max())],
    }
