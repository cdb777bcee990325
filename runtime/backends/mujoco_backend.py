"""MuJoCo backend: the scene of `mujoco_scene`, stepped at 1 kHz, in the model's conventions.

`read()` returns what an A1-class robot measures (`base.Measurement`): encoders and the trunk IMU, with the
noise of `SensorNoise` (white noise on every channel, a constant bias per gyro and accelerometer
axis drawn once per run, a small orientation error of the IMU's own filter); the base position
and linear velocity are not measured. `truth()` is the simulator's state, for logs only.

MuJoCo's free joint stores (position, quaternion w x y z) and velocity (world linear, body
angular); the model uses (position, quaternion x y z w) and (body linear, body angular).
`_to_model` / `_from_model` are the only place the two meet. Joint order is mapped by name.

`read` and `write` gather and scatter in C (`mujoco_io.c`, built on first use, on mjData's own
arrays); `read_reference` and `write_reference` are the same in numpy, and equal to the bit.

A plant perturbation's torque side (`perturbation.Perturbation`): the motor strength is in the
model (the actuators' gain, `mujoco_scene.build`); the latency is here, a FIFO of whole-tick
commands (`perturbation.CommandDelay`) between `write` and `data.ctrl`, which then always holds
the command acting now.
"""

from __future__ import annotations

import ctypes
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from safecoop.codegen import build as c_build
from safecoop.models import robot as robots

from . import mujoco_scene
from .base import Backend, Measurement, RobotState, rotation_matrices
from .perturbation import CommandDelay, latency_ticks


_IO_SOURCE = Path(__file__).with_name("mujoco_io.c")
MEASUREMENT_ROW = 38  # mujoco_io.c: joint q, joint v, gyro, accelerometer, quaternion x y z w, feet


class _MujocoIO(ctypes.Structure):
    """`sc_mujoco_io` of mujoco_io.c (field order and types as there)."""

    _fields_ = [("n", ctypes.c_int)] + [(name, ctypes.c_void_p) for name in (
        "qpos", "qvel", "sensordata", "ctrl", "joint_q", "joint_v", "sensor_rows", "imu_quat", "ctrl_ids",
        "offsets", "tau_max")] + [("orientation_noise", ctypes.c_int), ("per_robot", ctypes.c_int)]


@functools.cache
def _io_library() -> ctypes.CDLL:
    lib = ctypes.CDLL(str(c_build.build_source(_IO_SOURCE, "safecoop_mujoco_io")))
    lib.sc_mujoco_read.restype, lib.sc_mujoco_read.argtypes = None, [ctypes.c_void_p] * 3
    lib.sc_mujoco_write.restype, lib.sc_mujoco_write.argtypes = ctypes.c_int, [ctypes.c_void_p] * 2
    return lib


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations per sample at 1 kHz (an A1-class MEMS IMU and joint encoders)."""

    gyro: float = 0.005  # white [rad/s] (≈0.014 °/s/√Hz over 500 Hz)
    gyro_bias: float = 0.003  # constant per axis [rad/s]
    accelerometer: float = 0.04  # white [m/s²] (≈180 µg/√Hz over 500 Hz)
    accelerometer_bias: float = 0.05  # constant per axis [m/s²]
    orientation: float = 0.002  # white rotation error of the IMU's quaternion [rad]
    joint_q: float = 1e-4  # [rad]
    joint_v: float = 0.02  # [rad/s]
    foot_force: float = 2.0  # white [N] on the feet's normal force
    seed: int = 0

    @classmethod
    def none(cls) -> "SensorNoise":
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

JOINT_ORDER = list(robots.JOINTS)


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, q)
    return m.reshape(3, 3)


class MujocoBackend(Backend):
    def __init__(self, model: mujoco.MjModel, noise: SensorNoise = SensorNoise(), latency_s: float = 0.0):
        """`latency_s` [s]: the commanded torques act round(latency_s / dt) ticks after `write`
        (`perturbation.CommandDelay`; 0: in the step that follows the write, as without it)."""
        self.model, self.data = model, mujoco.MjData(model)
        self.dt = model.opt.timestep
        self.latency_ticks = latency_ticks(latency_s, self.dt)
        self.n_robots = sum(1 for i in range(model.njnt) if model.joint(i).name.endswith("root"))
        self.noise = noise
        self._rng = np.random.default_rng(noise.seed)
        self._bias = [(self._rng.normal(0.0, noise.gyro_bias, 3), self._rng.normal(0.0, noise.accelerometer_bias, 3))
                      for _ in range(self.n_robots)]
        self._root_q, self._root_v, self._joint_q, self._joint_v, self._ctrl = [], [], [], [], []
        self._imu, self._touch, self._trunk = [], [], []
        # per rod (connect equality k, in build order): its free end's site, the robot it is tied
        # to and that robot's mount (trunk frame: the equality's second anchor)
        self._rods = []
        for k in range(model.neq):
            rod = model.body(model.eq_obj1id[k]).name
            if model.eq_type[k] != mujoco.mjtEq.mjEQ_CONNECT or not rod.startswith("rod"):
                continue
            end = model.site(f"{rod}_end").id
            body = model.body(model.eq_obj2id[k]).name  # "r{j}_trunk"
            self._rods.append((end, int(body[1:body.index("_")]), np.array(model.eq_data[k][3:6])))
        for r in range(self.n_robots):
            self._imu.append(tuple(model.sensor(f"r{r}_imu_{k}").adr[0] for k in ("quat", "gyro", "acc")))
            self._touch.append(np.array([model.sensor(f"r{r}_{leg}_touch").adr[0] for leg in robots.LEGS]))
            self._trunk.append(model.body(f"r{r}_trunk").id)
            root = model.joint(f"r{r}_root")
            self._root_q.append(root.qposadr[0])
            self._root_v.append(root.dofadr[0])
            joints = [model.joint(f"r{r}_{name}") for name in JOINT_ORDER]
            self._joint_q.append(np.array([j.qposadr[0] for j in joints]))
            self._joint_v.append(np.array([j.dofadr[0] for j in joints]))
            self._ctrl.append(np.array([model.actuator(f"r{r}_{name[:-6]}").id for name in JOINT_ORDER]))
        self._tau_max = [model.actuator_ctrlrange[ids, 1].copy() for ids in self._ctrl]  # the URDFs' limits
        # every robot's white noise of a tick in one draw, in the order of `read`'s use:
        # orientation (if any), joint q, joint v, gyro, accelerometer, foot forces
        scales = ([noise.orientation] * 3 if noise.orientation > 0 else []) + [noise.joint_q] * 12 \
            + [noise.joint_v] * 12 + [noise.gyro] * 3 + [noise.accelerometer] * 3 + [noise.foot_force] * 4
        self._noise_scale = np.tile(scales, self.n_robots)
        self._noise_per_robot = len(scales)
        # per robot, where its gyro, accelerometer and foot forces sit in sensordata, and their
        # constant biases in the same layout (joints: none)
        self._sensor_rows = [np.concatenate([np.arange(imu[1], imu[1] + 3), np.arange(imu[2], imu[2] + 3), touch])
                             for imu, touch in zip(self._imu, self._touch)]
        self._offsets_all = np.array([np.concatenate([np.zeros(24), gb, ab, np.zeros(4)]) for gb, ab in self._bias])
        # one index table per kind, a row per robot: (n, 12), (n, 12), (n, 10)
        self._joint_q, self._joint_v = np.array(self._joint_q), np.array(self._joint_v)
        self._sensor_rows = np.array(self._sensor_rows)
        self._rod_ends = np.array([end for end, _, _ in self._rods], dtype=int)
        self._root_q_all = np.array(self._root_q)[:, None] + np.arange(3)  # (n, 3) base position
        self._root_v_all = np.array(self._root_v)[:, None] + np.arange(3)  # (n, 3) base linear velocity
        self._ctrl_all = np.concatenate(self._ctrl)
        self._tau_max_all = np.concatenate(self._tau_max)
        self._ctrl_buffer = np.zeros(len(self._ctrl_all))
        # delayed: `write` clamps into `_staged` (ctrl's layout), the FIFO moves it to data.ctrl
        self._delay = CommandDelay(self.latency_ticks, model.nu) if self.latency_ticks else None
        self._staged = np.zeros(model.nu)
        self._io_setup()

    def _io_setup(self) -> None:
        """The C gather and scatter (`mujoco_io.c`) on mjData's arrays (allocated once per MjData)."""
        index = lambda a: np.ascontiguousarray(a, dtype=np.int32)  # noqa: E731
        self._io_arrays = (index(self._joint_q), index(self._joint_v), index(self._sensor_rows),
                           index([imu[0] for imu in self._imu]), index(self._ctrl_all),
                           np.ascontiguousarray(self._offsets_all), np.ascontiguousarray(self._tau_max_all))
        d = self.data
        ctrl = d.ctrl if self._delay is None else self._staged
        self._io = _MujocoIO(self.n_robots, *(a.ctypes.data for a in (d.qpos, d.qvel, d.sensordata, ctrl)),
                             *(a.ctypes.data for a in self._io_arrays), int(self.noise.orientation > 0),
                             self._noise_per_robot)
        self._io_ref, self._io_lib = ctypes.byref(self._io), _io_library()

    @classmethod
    def from_scene(cls, scene: mujoco_scene.SceneSpec, noise: SensorNoise = SensorNoise()) -> "MujocoBackend":
        """The scene's plant, its perturbation included (the model side in `build`, the
        latency here)."""
        return cls(mujoco_scene.build(scene), noise, latency_s=scene.perturbation.latency_s)

    # -- conventions ---------------------------------------------------------------------------
    def _to_model(self, r: int) -> RobotState:
        qpos, qvel = self.data.qpos, self.data.qvel
        a, b = self._root_q[r], self._root_v[r]
        w, x, y, z = qpos[a + 3:a + 7]
        R = quat_wxyz_to_matrix(qpos[a + 3:a + 7])
        q = np.concatenate([qpos[a:a + 3], [x, y, z, w], qpos[self._joint_q[r]]])
        v = np.concatenate([R.T @ qvel[b:b + 3], qvel[b + 3:b + 6], qvel[self._joint_v[r]]])
        return RobotState(q, v)

    def _from_model(self, r: int, state: RobotState) -> None:
        q, v = state.q, state.v
        a, b = self._root_q[r], self._root_v[r]
        x, y, z, w = q[3:7]
        quat = np.array([w, x, y, z]) / np.linalg.norm(q[3:7])
        self.data.qpos[a:a + 3] = q[0:3]
        self.data.qpos[a + 3:a + 7] = quat
        self.data.qpos[self._joint_q[r]] = q[7:19]
        R = quat_wxyz_to_matrix(quat)
        self.data.qvel[b:b + 3] = R @ v[0:3]
        self.data.qvel[b + 3:b + 6] = v[3:6]
        self.data.qvel[self._joint_v[r]] = v[6:18]

    def _quaternion(self, r: int, white: np.ndarray) -> np.ndarray:
        """Robot r's IMU quaternion (x, y, z, w), with this tick's orientation noise `white` (3,)."""
        iq = self._imu[r][0]
        w, x, y, z = self.data.sensordata[iq:iq + 4].tolist()
        if self.noise.orientation > 0:  # q ⊗ exp(δ/2), δ ~ N(0, σ²I) in the trunk frame
            dx, dy, dz = (white / 2).tolist()
            x, y, z, w = (w * dx + x + y * dz - z * dy, w * dy - x * dz + y + z * dx,
                          w * dz + x * dy - y * dx + z, w - x * dx - y * dy - z * dz)
            norm = math.sqrt(x * x + y * y + z * z + w * w)
            x, y, z, w = x / norm, y / norm, z / norm, w / norm
        return np.array([x, y, z, w])

    def _draw_white(self) -> np.ndarray:
        """This tick's white noise of every robot, in one draw (the layout of `__init__`)."""
        white = self._rng.standard_normal(len(self._noise_scale))
        white *= self._noise_scale
        return white

    # -- Backend ---------------------------------------------------------------------------------
    def read(self) -> list[Measurement]:
        """What the robots measure (no base position or linear velocity): every robot's joint q,
        joint v, gyro, accelerometer, IMU quaternion and foot forces, biases and noise added,
        gathered in one C call (`mujoco_io.c`; `read_reference` is the same in numpy)."""
        rows = np.empty((self.n_robots, MEASUREMENT_ROW))
        white = self._draw_white()  # held: C reads it during the call
        self._io_lib.sc_mujoco_read(self._io_ref, white.ctypes.data, rows.ctypes.data)
        return [Measurement(joint_q=m[0:12], joint_v=m[12:24], gyro=m[24:27], accelerometer=m[27:30],
                            quaternion_xyzw=m[30:34], foot_force=m[34:38]) for m in rows]

    def read_reference(self) -> list[Measurement]:
        """`read` in numpy (the reference the tests hold the C gather to)."""
        white = self._draw_white().reshape(self.n_robots, self._noise_per_robot)
        raw = np.empty((self.n_robots, 34))
        raw[:, 0:12] = self.data.qpos[self._joint_q]
        raw[:, 12:24] = self.data.qvel[self._joint_v]
        raw[:, 24:34] = self.data.sensordata[self._sensor_rows]
        raw += self._offsets_all
        raw += white[:, -34:]  # after the orientation's 3, if any
        return [Measurement(joint_q=m[0:12], joint_v=m[12:24], quaternion_xyzw=self._quaternion(r, white[r, :-34]),
                            gyro=m[24:27], accelerometer=m[27:30], foot_force=m[30:34])
                for r, m in enumerate(raw)]

    def truth(self) -> list[RobotState]:
        """The simulator's state in the model's conventions (logs and debugging only)."""
        return [self._to_model(r) for r in range(self.n_robots)]

    def apply_wrench(self, robot: int, force) -> None:
        self.data.xfrc_applied[self._trunk[robot], :3] = force

    def trunk_point(self, robot: int, point) -> np.ndarray:
        """A point given in robot's trunk frame, in the world [m] (for logs)."""
        b = self._trunk[robot]
        return self.data.xpos[b] + self.data.xmat[b].reshape(3, 3) @ np.asarray(point)

    def snapshot(self) -> np.ndarray:
        """What a log sample keeps of the plant: qpos, qvel and every rod's free end in the
        world [m], one flat copy (≈ 1 µs); `trunks` derives the rest after the run."""
        data = self.data
        return np.concatenate((data.qpos, data.qvel, data.site_xpos[self._rod_ends].ravel()))

    def trunks(self, snapshots: np.ndarray, points: np.ndarray) -> dict:
        """From `snapshot`s (S, ·): every robot's base position and world velocity (S, n, 3)
        [m, m/s], the trunk-frame `points` (n, 3) [m] in the world with their world velocities
        (S, n, 3), and every rod's residual (S, n_rods) [m]: |rod end - its robot's mount|.
        The base is the free joint's body, so its pose is qpos's (quaternion normalized as
        MuJoCo's kinematics does) and its angular velocity qvel's, in the trunk frame:
        p_w = p + R b, v_w = v + R (ω × b)."""
        snapshots = np.atleast_2d(snapshots)
        nq, nv = self.model.nq, self.model.nv
        qpos, qvel, ends = snapshots[:, :nq], snapshots[:, nq:nq + nv], snapshots[:, nq + nv:]
        base = qpos[:, self._root_q_all]
        quat = qpos[:, self._root_q_all[:, :1] + np.arange(3, 7)]
        v_world, w = qvel[:, self._root_v_all], qvel[:, self._root_v_all + 3]
        R = rotation_matrices(quat[..., [1, 2, 3, 0]])  # MuJoCo's (w, x, y, z)
        world = lambda p: np.einsum("snij,snj->sni", R, p)  # noqa: E731
        mounts = base + world(np.broadcast_to(points, base.shape))
        mount_velocity = v_world + world(np.cross(w, points))
        residuals = np.zeros((len(snapshots), len(self._rods)))
        for k, (_, j, mount) in enumerate(self._rods):
            tied = base[:, j] + np.einsum("sij,j->si", R[:, j], mount)
            residuals[:, k] = np.linalg.norm(ends[:, 3 * k:3 * k + 3] - tied, axis=1)
        return {"base": base, "v_world": v_world, "mounts": mounts, "mount_velocity": mount_velocity,
                "rod_residuals": residuals}

    def rod_residual(self) -> float:
        """Distance between the (first) rod's free end and its robot's mount [m] (0 for a rigid rod)."""
        if not self._rods:
            raise ValueError("this scene has no rod")
        return self.rod_residuals()[0]

    def rod_residuals(self) -> list[float]:
        """Every rod's distance between its free end and the mount it is tied to [m]."""
        return [float(np.linalg.norm(self.data.site_xpos[end] - self.trunk_point(j, mount)))
                for end, j, mount in self._rods]

    def set_state(self, states: list[RobotState]) -> None:
        """Teleport (for initialization and tests), then recompute derived quantities."""
        for r, state in enumerate(states):
            self._from_model(r, state)
        mujoco.mj_forward(self.model, self.data)

    def write(self, torques: list[np.ndarray]) -> None:
        """Every robot's torques, clipped to its model's limits, into the actuators (one C call,
        `mujoco_io.c`; `write_reference` is the same in numpy), or into the latency's FIFO."""
        tau = self._torques(torques)
        robot = self._io_lib.sc_mujoco_write(self._io_ref, tau.ctypes.data)
        if robot >= 0:
            raise ValueError(f"robot {robot}: torques must be 12 finite numbers, got {torques[robot]!r}")
        if self._delay is not None:
            self._apply(self._delay.push(self._staged))

    def write_reference(self, torques: list[np.ndarray]) -> None:
        """`write` in numpy."""
        tau = self._torques(torques)
        if not np.isfinite(tau).all():
            r = int(np.flatnonzero(~np.isfinite(tau))[0]) // 12
            raise ValueError(f"robot {r}: torques must be 12 finite numbers, got {torques[r]!r}")
        np.clip(tau, -self._tau_max_all, self._tau_max_all, out=tau)
        if self._delay is None:
            self.data.ctrl[self._ctrl_all] = tau
        else:
            self._staged[self._ctrl_all] = tau
            self._apply(self._delay.push(self._staged))

    def _apply(self, command: np.ndarray | None) -> None:
        """The delayed command (ctrl's layout) acting now into data.ctrl (None: none yet)."""
        if command is not None:
            self.data.ctrl[self._ctrl_all] = command[self._ctrl_all]

    def _torques(self, torques: list[np.ndarray]) -> np.ndarray:
        if len(torques) != self.n_robots or any(np.shape(tau) != (12,) for tau in torques):
            raise ValueError(f"expected one (12,) torque vector per robot ({self.n_robots}), got {torques!r}")
        return np.concatenate(torques, out=self._ctrl_buffer)

    def step(self) -> None:
        # mj_step2 finishes this step (accelerations, integration), mj_step1 evaluates the new
        # state's positions, velocities and their sensors: what `read()` returns next is then
        # the IMU orientation and gyro of the same instant as the encoders (mj_step alone would
        # leave them 1 ms old); the accelerometer is the last step's, as on a real robot.
        mujoco.mj_step2(self.model, self.data)
        mujoco.mj_step1(self.model, self.data)
        if self._delay is not None:  # the next tick's command, written or not
            self._apply(self._delay.tick())

    @property
    def time(self) -> float:
        return float(self.data.time)


def standing_state(base_xy=(0.0, 0.0), yaw: float = 0.0, height: float | None = None,
                   robot: robots.Robot | None = None) -> RobotState:
    """The robot's (default the A1's) standing pose with the base at `height` [m] (default its
    start height: feet just touching)."""
    robot = robot or robots.load("a1")
    height = robot.start_height if height is None else height
    joints = robot.standing_joint_array
    quat_xyzw = [0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)]
    return RobotState(np.concatenate([[*base_xy, height], quat_xyzw, joints]), np.zeros(18))


def standing_pd(state: RobotState, kp: float = 80.0, kd: float = 2.0) -> np.ndarray:
    """Joint PD to the standing pose [N m] (holds the robot up; not a balance controller)."""
    target = standing_state().q[7:19]
    return kp * (target - state.q[7:19]) - kd * state.v[6:18]
