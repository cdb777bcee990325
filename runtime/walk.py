"""One quadruped (default the A1; any of `models/robots/`) in MuJoCo following a velocity command: the run, its summary and walk.csv.

The one loop (`runtime.loop`) at 1 kHz with `stacks.single.SingleRobotStack` (estimator → MPC →
whole-body QP; its docstring has the math) against a backend: `MujocoBackend` in this process
(`backend="mujoco"`, the default), or the UDP twin (`backend="twin"`: MuJoCo in its own process
behind the A1's wire protocol, `backends/twin.py`, driven through `A1UdpBackend` in real time,
as a real A1 would be), or a real A1 (`backend="a1"`, the same link; stand-up and sit-down
around the walk, `runtime/realtime.py`). The robot settles for `settle` s trotting in place, then follows the
command; pushes are world-frame forces on the trunk at simulation times. The log holds the
simulator's truth beside the estimate; with the twin the truth comes from its log, joined
through the tick of the state each control tick used; a real robot has none, and its summary
is judged on the estimate (`judged_on`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from safecoop.models import robot as robot_models

from . import loop, realtime
from .backends import mujoco_scene
from .backends.mujoco_backend import MujocoBackend, SensorNoise, standing_state
from .backends.twin import check_backend
from .gait import Gait
from .loop import Push, Rates, Recorder
from .stacks import estimators
from .stacks.single import Command, SingleRobotStack
from .timing import deadlines

__all__ = ["Command", "Push", "run", "summary", "write_csv"]


@dataclass
class WalkLog:
    columns: dict = field(default_factory=dict)  # name → (T, …) array, sampled at 1 kHz
    mpc_failures: int = 0
    wall_s: float = 0.0
    model: object = None  # the MuJoCo model the run used
    qpos: list = field(default_factory=list)  # MuJoCo qpos every `record_every` ticks (video)
    estimator: str = "kf"
    robot: str = "a1"
    backend: str = "mujoco"
    link: dict = field(default_factory=dict)  # twin, a1: the sender's period, the link's (and twin's) counters
    controller_error: str | None = None  # what the controller raised in a real-time run (it latched)

    def arrays(self) -> dict:
        return self.columns


def run(command: Command = Command(), duration: float = 10.0, pushes: tuple = (),
        gait: Gait = Gait(), settle: float = 0.5, progress=None, record_every: int = 0,
        open_viewer=None, estimator: str = "kf", noise: SensorNoise = SensorNoise(),
        robot: str = "a1", backend: str = "mujoco", faults=None, link_options=None, addresses=None) -> WalkLog:
    """Settle for `settle` s trotting in place, then follow `command` for `duration` s.
    `record_every` > 0 stores MuJoCo's qpos every that many ticks; `open_viewer(model, data)`,
    if given, returns a passive MuJoCo viewer that is synced every 20 ms. `backend`: "mujoco"
    or "twin" (`faults`: the twin's `TwinFaults`; `link_options`: `A1UdpBackend`'s limits,
    e.g. {"timeout": 0.05}), or "a1": a real A1 at `addresses` (one `a1_pair.RobotAddress`),
    stood up first and sat down after (`realtime.drive`)."""
    check_backend(backend, robot, estimator, video=bool(record_every or open_viewer))
    rates = Rates(loop.BASE_RATE_HZ, mpc_hz=loop.MPC_RATE_HZ, record_hz=loop.BASE_RATE_HZ)
    model = robot_models.load(robot)
    base = (0.0, 0.0, model.start_height)
    scene = mujoco_scene.SceneSpec(bases=(base,), robots=(robot,))
    if backend == "twin":
        return _run_twin(command, duration, pushes, gait, settle, progress, noise, faults, rates, scene, base,
                         link_options or {})
    if backend == "a1":
        return _run_a1(command, duration, gait, settle, progress, rates, base, addresses, link_options or {})
    plant = MujocoBackend.from_scene(scene, noise)
    plant.set_state([standing_state(robot=model)])
    est = estimators.make(estimator, plant, 0, rates.dt, base, robot, simulated=True)
    stack = SingleRobotStack(est, rates, gait, command=lambda t: command if t >= settle else Command(),
                             robot=robot)
    viewer = open_viewer(plant.model, plant.data) if open_viewer else None
    log = WalkLog(model=plant.model, estimator=estimator, robot=robot)

    def sample(k, t, y):
        true = plant.truth()[0]
        if record_every and k % record_every == 0:
            log.qpos.append(plant.data.qpos.copy())
        return {"base": true.q[0:3].copy(), "velocity": true.v[0:3].copy(), "yaw_rate": true.v[5],
                "v_world": true.world_velocity, **_controller_sample(stack, t)}

    def stop(k):
        if viewer is None or k % 20:
            return False
        if not viewer.is_running():
            return True
        viewer.sync()
        return False

    wall = time.perf_counter()
    recorder = Recorder(sample)
    loop.run(plant, stack, rates, settle + duration, recorder, pushes=pushes, progress=progress,
             stop=stop if viewer is not None else None)
    if viewer is not None:
        viewer.close()
    log.wall_s = time.perf_counter() - wall
    log.columns = recorder.arrays()
    log.mpc_failures = stack.mpc.failures
    return log


def _controller_sample(stack, t) -> dict:
    """What the controller knew and did at t (the estimate, the command, the torques)."""
    e, cmd = stack.state, stack.command(t)
    return {"t": t, "est_base": e.q[0:3].copy(), "est_velocity": e.v[0:3].copy(), "est_v_world": e.world_velocity,
            "command": (cmd.vx, cmd.vy, cmd.wz), "tau": stack.last.tau, "contact": stack.legs.contact.copy(),
            "wbc_status": stack.last.status, "wbc_us": stack.control_us, "est_yaw_rate": e.v[5]}


def _run_twin(command, duration, pushes, gait, settle, progress, noise, faults, rates, scene, base,
              link_options) -> WalkLog:
    """The walk against the UDP twin, in real time; the truth joined from the twin's log."""
    import tempfile

    from .backends.a1_udp import A1UdpBackend
    from .backends.twin import TwinFaults, TwinProcess, TwinSpec, cpus_apart, read_truth, with_twin_fault

    stack, log, recorder, ticks = _realtime_parts(command, gait, settle, rates, base, "twin")
    with cpus_apart() as twin_cpu:  # the twin on its own CPU, the controller on the rest
        with tempfile.TemporaryDirectory() as tmp:
            truth_path = f"{tmp}/truth.csv"
            spec = TwinSpec(scene=scene, states=(standing_state(robot=robot_models.load("a1")),), noise=noise,
                            faults=faults or TwinFaults(), pushes=tuple(pushes), truth_path=truth_path, cpu=twin_cpu)
            with TwinProcess(spec) as twin:
                with A1UdpBackend(robot=(spec.host, twin.ports[0]), local_port=0, dt=rates.dt, **link_options) as link:
                    report = realtime.drive(link, stack, rates, settle + duration, recorder, progress)
                log.link = realtime.link_log(link)
                log.link["twin"] = twin.close()
                log.link["safety"] = with_twin_fault(link.safety, link.t0, log.link["twin"])
            truth = read_truth(truth_path)
    log.wall_s, log.controller_error = report.wall_s, report.controller_error
    log.columns = recorder.arrays()
    log.columns.update(_truth_at(truth, np.array(ticks), 1))
    log.mpc_failures = stack.mpc.failures
    return log


def _run_a1(command, duration, gait, settle, progress, rates, base, addresses, link_options) -> WalkLog:
    """The walk on a real A1 (`addresses`: one `RobotAddress`): stand up, walk, sit down
    (`realtime.drive`). There is no truth: the log's true columns are the estimate's, and the
    summary says so (`judged_on`)."""
    from .backends.a1_pair import A1PairBackend

    stack, log, recorder, _ = _realtime_parts(command, gait, settle, rates, base, "a1")
    with A1PairBackend(addresses, dt=rates.dt, **link_options) as link:
        report = realtime.drive(link, stack, rates, settle + duration, recorder, progress,
                                stand=(robot_models.load("a1"),))
    log.link = {**realtime.link_log(link), "safety": link.safety, "posture": report.posture_dict()}
    log.wall_s, log.controller_error = report.wall_s, report.controller_error
    log.columns = recorder.arrays()
    if log.columns:
        log.columns.update({"base": log.columns["est_base"], "velocity": log.columns["est_velocity"],
                            "yaw_rate": log.columns["est_yaw_rate"], "v_world": log.columns["est_v_world"]})
    log.mpc_failures = stack.mpc.failures
    return log


def _realtime_parts(command, gait, settle, rates, base, backend: str):
    """The stack (Kalman filter, no plant), its log and a recorder of what the controller knew,
    with the robot's state ticks (to join the twin's truth)."""
    est = estimators.make("kf", None, 0, rates.dt, base, "a1", simulated=backend == "twin")
    stack = SingleRobotStack(est, rates, gait, command=lambda t: command if t >= settle else Command(),
                             robot="a1")
    ticks = []

    def sample(k, t, y):
        ticks.append(y[0].tick)
        return _controller_sample(stack, t)

    return stack, WalkLog(estimator="kf", robot="a1", backend=backend), Recorder(sample), ticks


def _truth_at(truth: dict, ticks: np.ndarray, robot: int) -> dict:
    """The twin's truth of `robot` (1-based) at the given state ticks [µs], as the in-process
    sample records it: base position, base-frame velocity, yaw rate, world velocity."""
    from .backends.twin import truth_at_ticks

    base, R, v_world, w_body = truth_at_ticks(truth, ticks).pose(robot)
    return {"base": base, "velocity": np.einsum("tji,tj->ti", R, v_world), "yaw_rate": w_body[:, 2],
            "v_world": v_world}


def summary(log: WalkLog, settle: float = 0.5) -> dict:
    """Velocity tracking over the commanded period, height, torques, QP statistics. A run that
    ended (latched) before the command began is judged over what ran (`commanded` False); one
    that never controlled (latched before its second tick, or while standing up) has `ran` False
    and its `safety`. `judged_on`: "truth" (the simulator's), or "estimate" on a real robot."""
    a = log.arrays()
    judged_on = "estimate" if log.backend == "a1" else "truth"
    if len(a.get("t", ())) < 2:
        return {"robot": log.robot, "backend": log.backend, "ran": False, "judged_on": judged_on,
                "controller_error": log.controller_error, "safety": log.link.get("safety"), "link": log.link}
    k = a["t"] >= settle
    commanded = bool(k.any())
    if not commanded:
        k = np.ones_like(k)
    vel, cmd = a["velocity"][k], a["command"][k]
    status = a["wbc_status"]
    duration = float(a["t"][-1] - a["t"][0] + (a["t"][1] - a["t"][0]))
    robot = robot_models.load(log.robot)
    return {
        "robot": log.robot,
        "command": {"vx": float(cmd[0, 0]), "vy": float(cmd[0, 1]), "wz": float(cmd[0, 2])},
        "duration_s": float(a["t"][k][-1] - settle) if commanded else 0.0,
        "commanded": commanded,
        "velocity_rms_error_m_per_s": {"vx": float(np.sqrt(np.mean((vel[:, 0] - cmd[:, 0]) ** 2))),
                                       "vy": float(np.sqrt(np.mean((vel[:, 1] - cmd[:, 1]) ** 2)))},
        "yaw_rate_rms_error_rad_per_s": float(np.sqrt(np.mean((a["yaw_rate"][k] - cmd[:, 2]) ** 2))),
        "base_height_m": {"min": float(a["base"][k, 2].min()), "max": float(a["base"][k, 2].max()),
                          "mean": float(a["base"][k, 2].mean())},
        "fell": bool(a["base"][:, 2].min() < robot.fall_height),
        "torque_max_N_m": float(np.abs(a["tau"]).max()),
        "torque_limit_N_m": max(robot.torque_limits),
        "torque_limit_fraction_max": float((np.abs(a["tau"]) / robot.torque_limit_array).max()),
        "wbc_ticks": int(len(status)),
        "wbc_failures": int(np.sum(status != "solved")),
        "wbc_success_rate": float(np.mean(status == "solved")),
        "mpc_failures": log.mpc_failures,
        "control_tick_us": {"median": float(np.median(a["wbc_us"])), "p99": float(np.percentile(a["wbc_us"], 99))},
        "real_time_factor": duration / log.wall_s,
        "estimator": log.estimator,
        "estimator_error": None if judged_on == "estimate" else
        estimator_errors(a["base"], a["est_base"], a["v_world"], a["est_v_world"]),
        "backend": log.backend,
        "ran": True,
        "judged_on": judged_on,
        **({"deadlines": deadlines(log.link["loop_period_ms"], log.link["period_ms"], log.link["overruns"],
                                   a["wbc_us"]),
            "safety": log.link["safety"], "link": log.link} if log.link else {}),
    }


def estimator_errors(base, est_base, v_world, est_v_world) -> dict:
    """Estimate against the simulator's truth: world-frame velocity RMS, final horizontal drift,
    height error (base positions (T, 3) [m], velocities (T, 3) [m/s])."""
    dv = est_v_world - v_world
    dz = est_base[:, 2] - base[:, 2]
    return {"velocity_rms_m_per_s": [float(v) for v in np.sqrt(np.mean(dv**2, axis=0))],
            "horizontal_drift_m": float(np.linalg.norm(est_base[-1, :2] - base[-1, :2])),
            "horizontal_error_max_m": float(np.linalg.norm(est_base[:, :2] - base[:, :2], axis=1).max()),
            "height_rms_m": float(np.sqrt(np.mean(dz**2))), "height_max_m": float(np.abs(dz).max())}


def write_csv(path, log: WalkLog) -> None:
    a = log.arrays()
    names = [j[:-len("_joint")] for j in robot_models.JOINTS]
    header = (["t", "base_x", "base_y", "base_z", "v_x", "v_y", "v_z", "est_base_x", "est_base_y", "est_base_z",
               "est_v_x", "est_v_y", "est_v_z", "yaw_rate", "cmd_vx", "cmd_vy",
               "cmd_wz"] + [f"tau_{n}" for n in names] + [f"contact_{leg}" for leg in robot_models.LEGS]
              + ["wbc_solved", "control_us"])
    table = np.column_stack([a["t"], a["base"], a["velocity"], a["est_base"], a["est_velocity"], a["yaw_rate"],
                             a["command"], a["tau"], a["contact"], (a["wbc_status"] == "solved").astype(float),
                             a["wbc_us"]])
    np.savetxt(path, table, delimiter=",", fmt="%.7g", header=",".join(header), comments="")
