"""One A1 in MuJoCo under the single-agent MPC (200 Hz) and the whole-body QP (1 kHz).

The planner is bypassed: a body-frame velocity command (v_x, v_y, ω_z) is integrated into the
reference, p_ref ← p_ref + Δt R_z(ψ_ref)(v_x, v_y), ψ_ref ← ψ_ref + Δt ω_z, at a COM height
of 0.26 m trunk height (paper Sec. V). Swing feet follow Bézier curves from their lift-off
point to the Raibert foothold (runtime/gait.py): smoothstep in x, y (cubic Bézier 0, 0, 1, 1)
and a quartic bump of SWING_HEIGHT in z, both with zero velocity at the ends.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from safecoop.models import a1

from .backends import mujoco_scene
from .backends.mujoco_backend import MujocoBackend, standing_state
from .gait import Gait, foot_horizon
from .library import A1Terms, load_a1_library, load_srb_library
from .mpc import SrbMpc
from .srb import SrbParams, log_so3, rot_z
from .wbc import WbcTargets, WholeBodyController

SWING_HEIGHT = 0.08  # [m]
MPC_EVERY = 5  # control ticks per MPC tick (1 kHz / 200 Hz)


@dataclass(frozen=True)
class Command:
    vx: float = 0.0  # [m/s], body frame
    vy: float = 0.0
    wz: float = 0.0  # [rad/s]


@dataclass
class Push:
    start: float  # [s]
    duration: float  # [s]
    force: tuple  # world frame [N], applied at the trunk


@dataclass
class WalkLog:
    t: list = field(default_factory=list)
    base: list = field(default_factory=list)  # base position [m]
    velocity: list = field(default_factory=list)  # base linear velocity, body frame [m/s]
    yaw_rate: list = field(default_factory=list)  # [rad/s]
    command: list = field(default_factory=list)
    tau: list = field(default_factory=list)
    contact: list = field(default_factory=list)
    wbc_status: list = field(default_factory=list)
    wbc_us: list = field(default_factory=list)
    qpos: list = field(default_factory=list)  # MuJoCo qpos every `record_every` ticks (video)
    mpc_failures: int = 0
    wall_s: float = 0.0
    model: object = None  # the MuJoCo model the run used

    def arrays(self) -> dict:
        return {k: np.asarray(v) for k, v in self.__dict__.items() if isinstance(v, list)}


def bezier_swing(p0, p1, s, T):
    """Position, velocity, acceleration along the swing at phase s ∈ [0, 1] of duration T."""
    s = float(np.clip(s, 0.0, 1.0))
    b, db, ddb = 3 * s**2 - 2 * s**3, (6 * s - 6 * s**2) / T, (6 - 12 * s) / T**2
    z, dz, ddz = (16 * SWING_HEIGHT * s**2 * (1 - s) ** 2,
                  32 * SWING_HEIGHT * s * (1 - s) * (1 - 2 * s) / T,
                  32 * SWING_HEIGHT * (1 - 6 * s + 6 * s**2) / T**2)
    d = p1 - p0
    pos = p0 + d * b + np.array([0, 0, z])
    vel = d * db + np.array([0, 0, dz])
    acc = d * ddb + np.array([0, 0, ddz])
    return pos, vel, acc


class Legs:
    """One robot's feet: lift-off points, Raibert footholds, swing targets, the MPC's foot horizon."""

    def __init__(self, gait: Gait, nominal: np.ndarray):
        self.gait, self.nominal = gait, nominal
        self._lift = np.zeros((4, 3))
        self.contact = np.ones(4)
        self.footholds = np.zeros((4, 3))

    def update(self, t, feet_now, com, com_vel, v_ref, yaw, com_error) -> np.ndarray:
        """Contacts at t; records lift-off points and this tick's footholds."""
        contact = self.gait.contact(t)
        lifted = (contact == 0) & (self.contact > 0)
        self._lift[lifted] = feet_now[lifted]
        self.contact = contact
        self.footholds = self.gait.footholds(t, com, com_vel, v_ref, yaw, self.nominal, com_error)
        return contact

    def horizon(self, t: float, dt: float, n: int, feet_now: np.ndarray):
        """(n, 12) feet and (n, 4) contacts: stance feet stay, landing feet use their footholds."""
        return foot_horizon(self.gait, t, dt, n, feet_now, self.contact == 0, self.footholds)

    def swing_targets(self, t: float):
        """(4, 3) position, velocity, acceleration targets of the swing feet (zeros for stance)."""
        pos, vel, acc = np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((4, 3))
        duty = self.gait.duty
        swing_time = (1 - duty) * self.gait.period
        phase = self.gait.phase(t)
        for leg in np.flatnonzero(self.contact == 0):
            s = (phase[leg] - duty) / (1 - duty)
            pos[leg], vel[leg], acc[leg] = bezier_swing(self._lift[leg], self.footholds[leg], s, swing_time)
        return pos, vel, acc


def com_acceleration(forces: np.ndarray, params: SrbParams) -> np.ndarray:
    """c̈ the MPC's forces imply for one robot [m/s²]."""
    return forces.reshape(4, 3).sum(axis=0) / params.mass - np.array([0, 0, params.gravity])


class SingleRobotController:
    """MPC + WBC for one A1 following a velocity command."""

    def __init__(self, gait: Gait = Gait(), dt: float = 0.001):
        srb = load_srb_library()
        self.params = SrbParams.from_library(srb)
        self.mpc = SrbMpc(srb, self.params, 1, dt=MPC_EVERY * dt)
        self.terms = A1Terms(load_a1_library())
        self.wbc = WholeBodyController(self.terms)
        self.legs = Legs(gait, self.params.nominal_feet)
        self.gait, self.dt = gait, dt
        self.com_height = a1.NOMINAL_HEIGHT + srb.entry["robot"]["com_in_base"][2]
        self._ref = None
        self._f_des = np.zeros(12)
        self.tick = 0

    def _reference(self, command: Command, com):
        if self._ref is None:
            self._ref = {"p": np.array([com[0], com[1], self.com_height]), "yaw": 0.0}
        r = self._ref
        v_world = rot_z(r["yaw"]) @ np.array([command.vx, command.vy, 0.0])
        return r, v_world

    def step(self, t: float, q: np.ndarray, v: np.ndarray, command: Command) -> np.ndarray:
        T = self.terms(q, v)
        com, com_vel = T.c.copy(), T.J_c @ v
        R = T.R.copy()
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
        ref, v_ref = self._reference(command, com)
        feet_now = T.p_feet.reshape(4, 3).copy()
        contact = self.legs.update(t, feet_now, com, com_vel, v_ref, yaw, com - ref["p"])
        if self.tick % MPC_EVERY == 0:
            N, dt = self.mpc.N, self.mpc.dt
            feet, contacts = self.legs.horizon(t, dt, N, feet_now)
            x_des = np.zeros((N, 12))
            for k in range(N):
                tk = (k + 1) * dt
                x_des[k, 0:3] = ref["p"] + v_ref * tk
                x_des[k, 3:6] = v_ref
                x_des[k, 6:9] = log_so3(R.T @ rot_z(ref["yaw"] + command.wz * tk))
                x_des[k, 9:12] = R.T @ np.array([0.0, 0.0, command.wz])
            x0 = np.concatenate([com, com_vel, np.zeros(3), v[3:6]])
            self._f_des = self.mpc.solve(x0, R.ravel(order="F"), feet, contacts, x_des).f
        # integrate the reference at the control rate
        ref["p"] = ref["p"] + self.dt * v_ref
        ref["yaw"] += self.dt * command.wz
        pos, vel, acc = self.legs.swing_targets(t)
        targets = WbcTargets(c=ref["p"].copy(), c_dot=v_ref, c_ddot=com_acceleration(self._f_des, self.params),
                             R=rot_z(ref["yaw"]), omega=np.array([0.0, 0.0, command.wz]), feet=pos,
                             feet_dot=vel, feet_ddot=acc, forces=self._f_des)
        self.tick += 1
        self.last_inputs = (contact, targets)
        self.last = self.wbc.solve(q, v, contact, targets, evaluated=True)
        return self.last.tau


def run(command: Command = Command(), duration: float = 10.0, push: Push | None = None,
        gait: Gait = Gait(), settle: float = 0.5, progress=None, record_every: int = 0,
        open_viewer=None) -> WalkLog:
    """Settle for `settle` s standing-trotting in place, then follow `command` for `duration` s.
    `record_every` > 0 stores MuJoCo's qpos every that many ticks; `open_viewer(model, data)`,
    if given, returns a passive MuJoCo viewer that is synced every 20 ms."""
    backend = MujocoBackend.from_scene(mujoco_scene.SceneSpec(bases=((0.0, 0.0, 0.27),)))
    backend.set_state([standing_state(height=0.27)])
    controller = SingleRobotController(gait, backend.dt)
    viewer = open_viewer(backend.model, backend.data) if open_viewer else None
    log = WalkLog()
    trunk = backend.model.body("r0_trunk").id
    n = int(round((settle + duration) / backend.dt))
    wall = time.perf_counter()
    for k in range(n):
        t = k * backend.dt
        state = backend.read()[0]
        cmd = command if t >= settle else Command()
        t0 = time.perf_counter_ns()
        tau = controller.step(t, state.q, state.v, cmd)
        log.wbc_us.append((time.perf_counter_ns() - t0) / 1e3)
        backend.write([tau])
        backend.data.xfrc_applied[trunk, :3] = (push.force if push and push.start <= t - settle
                                               < push.start + push.duration else 0.0)
        backend.step()
        log.t.append(t)
        log.base.append(state.q[0:3].copy())
        log.velocity.append(state.v[0:3].copy())
        log.yaw_rate.append(state.v[5])
        log.command.append((cmd.vx, cmd.vy, cmd.wz))
        log.tau.append(tau)
        log.contact.append(controller.legs.contact.copy())
        log.wbc_status.append(controller.last.status)
        if record_every and k % record_every == 0:
            log.qpos.append(backend.data.qpos.copy())
        if viewer is not None and k % 20 == 0:
            if not viewer.is_running():
                break
            viewer.sync()
        if progress is not None and k % 1000 == 0:
            progress(k, n)
    if viewer is not None:
        viewer.close()
    log.mpc_failures = controller.mpc.failures
    log.wall_s = time.perf_counter() - wall
    log.model = backend.model
    return log


def summary(log: WalkLog, settle: float = 0.5) -> dict:
    """Velocity tracking over the commanded period, height, torques, QP statistics."""
    a = log.arrays()
    k = a["t"] >= settle
    vel, cmd = a["velocity"][k], a["command"][k]
    status = a["wbc_status"]
    duration = float(a["t"][-1] - a["t"][0] + (a["t"][1] - a["t"][0]))
    return {
        "command": {"vx": float(cmd[0, 0]), "vy": float(cmd[0, 1]), "wz": float(cmd[0, 2])},
        "duration_s": float(a["t"][k][-1] - settle),
        "velocity_rms_error_m_per_s": {"vx": float(np.sqrt(np.mean((vel[:, 0] - cmd[:, 0]) ** 2))),
                                       "vy": float(np.sqrt(np.mean((vel[:, 1] - cmd[:, 1]) ** 2)))},
        "yaw_rate_rms_error_rad_per_s": float(np.sqrt(np.mean((a["yaw_rate"][k] - cmd[:, 2]) ** 2))),
        "base_height_m": {"min": float(a["base"][k, 2].min()), "max": float(a["base"][k, 2].max()),
                          "mean": float(a["base"][k, 2].mean())},
        "fell": bool(a["base"][:, 2].min() < 0.15),
        "torque_max_N_m": float(np.abs(a["tau"]).max()),
        "torque_limit_N_m": a1.TORQUE_LIMIT,
        "wbc_ticks": int(len(status)),
        "wbc_failures": int(np.sum(status != "solved")),
        "wbc_success_rate": float(np.mean(status == "solved")),
        "mpc_failures": log.mpc_failures,
        "control_tick_us": {"median": float(np.median(a["wbc_us"])), "p99": float(np.percentile(a["wbc_us"], 99))},
        "real_time_factor": duration / log.wall_s,
    }


def write_csv(path, log: WalkLog) -> None:
    a = log.arrays()
    names = [f"{leg}_{part}" for leg in ("FL", "FR", "RL", "RR") for part in ("hip", "thigh", "calf")]
    header = (["t", "base_x", "base_y", "base_z", "v_x", "v_y", "v_z", "yaw_rate", "cmd_vx", "cmd_vy",
               "cmd_wz"] + [f"tau_{n}" for n in names] + [f"contact_{leg}" for leg in ("FL", "FR", "RL", "RR")]
              + ["wbc_solved", "control_us"])
    table = np.column_stack([a["t"], a["base"], a["velocity"], a["yaw_rate"], a["command"], a["tau"],
                             a["contact"], (a["wbc_status"] == "solved").astype(float), a["wbc_us"]])
    np.savetxt(path, table, delimiter=",", fmt="%.7g", header=",".join(header), comments="")
