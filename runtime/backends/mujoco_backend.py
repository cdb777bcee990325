"""MuJoCo backend: the scene of `mujoco_scene`, stepped at 1 kHz, in the model's conventions.

`read()` returns what an A1-class robot measures (`base.Measurement`): encoders and the trunk IMU, with the
noise of `SensorNoise` (white noise on every channel, a constant bias per gyro and accelerometer
axis drawn once per run, a small orientation error of the IMU's own filter); the base position
and linear velocity are not measured. `truth()` is the simulator's state, for logs only.

MuJoCo's free joint stores (position, quaternion w x y z) and velocity (world linear, body
angular); the model uses (position, quaternion x y z w) and (body linear, body angular).
`_to_model` / `_from_model` are the only place the two meet. Joint order is mapped by name.
"""

from __future__ import annotations

import math

from dataclasses import dataclass

import mujoco
import numpy as np

from safecoop.models import robot as robots

from . import mujoco_scene
from .base import Backend, Measurement, RobotState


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
    def __init__(self, model: mujoco.MjModel, noise: SensorNoise = SensorNoise()):
        self.model, self.data = model, mujoco.MjData(model)
        self.dt = model.opt.timestep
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
        # every robot's white noise of a tick in one draw, in the order of `_measure`'s use:
        # orientation (if any), joint q, joint v, gyro, accelerometer, foot forces
        scales = ([noise.orientation] * 3 if noise.orientation > 0 else []) + [noise.joint_q] * 12 \
            + [noise.joint_v] * 12 + [noise.gyro] * 3 + [noise.accelerometer] * 3 + [noise.foot_force] * 4
        self._noise_scale = np.tile(scales, self.n_robots)
        self._noise_per_robot = len(scales)
        # per robot, where its gyro, accelerometer and foot forces sit in sensordata, and their
        # constant biases in the same layout (joints: none)
        self._sensor_rows = [np.concatenate([np.arange(imu[1], imu[1] + 3), np.arange(imu[2], imu[2] + 3), touch])
                             for imu, touch in zip(self._imu, self._touch)]
        self._offsets = [np.concatenate([np.zeros(24), gb, ab, np.zeros(4)]) for gb, ab in self._bias]
        self._ctrl_all = np.concatenate(self._ctrl)
        self._tau_max_all = np.concatenate(self._tau_max)
        self._ctrl_buffer = np.zeros(len(self._ctrl_all))

    @classmethod
    def from_scene(cls, scene: mujoco_scene.SceneSpec, noise: SensorNoise = SensorNoise()) -> "MujocoBackend":
        return cls(mujoco_scene.build(scene), noise)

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

    def _measure(self, r: int, white: np.ndarray) -> Measurement:
        """Robot r's sensors with this tick's white noise `white` (its slice of one draw)."""
        s = self.data.sensordata
        iq = self._imu[r][0]
        w, x, y, z = s[iq:iq + 4].tolist()
        if self.noise.orientation > 0:  # q ⊗ exp(δ/2), δ ~ N(0, σ²I) in the trunk frame
            dx, dy, dz = (white[0:3] / 2).tolist()
            white = white[3:]
            x, y, z, w = (w * dx + x + y * dz - z * dy, w * dy - x * dz + y + z * dx,
                          w * dz + x * dy - y * dx + z, w - x * dx - y * dy - z * dz)
            norm = math.sqrt(x * x + y * y + z * z + w * w)
            x, y, z, w = x / norm, y / norm, z / norm, w / norm
        # joint q, joint v, gyro, accelerometer, foot forces: one array, the noise and biases added
        raw = np.concatenate((self.data.qpos[self._joint_q[r]], self.data.qvel[self._joint_v[r]],
                              s[self._sensor_rows[r]]))
        raw += self._offsets[r]
        raw += white
        return Measurement(joint_q=raw[0:12], joint_v=raw[12:24], quaternion_xyzw=np.array([x, y, z, w]),
                           gyro=raw[24:27], accelerometer=raw[27:30], foot_force=raw[30:34])

    # -- Backend ---------------------------------------------------------------------------------
    def read(self) -> list[Measurement]:
        """What the robots measure (no base position or linear velocity)."""
        white = self._rng.standard_normal(len(self._noise_scale))
        white *= self._noise_scale
        k = self._noise_per_robot
        return [self._measure(r, white[r * k:(r + 1) * k]) for r in range(self.n_robots)]

    def truth(self) -> list[RobotState]:
        """The simulator's state in the model's conventions (logs and debugging only)."""
        return [self._to_model(r) for r in range(self.n_robots)]

    def apply_wrench(self, robot: int, force) -> None:
        self.data.xfrc_applied[self._trunk[robot], :3] = force

    def trunk_point(self, robot: int, point) -> np.ndarray:
        """A point given in robot's trunk frame, in the world [m] (for logs)."""
        b = self._trunk[robot]
        return self.data.xpos[b] + self.data.xmat[b].reshape(3, 3) @ np.asarray(point)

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
        """Every robot's torques, clipped to its model's limits, in one assignment."""
        if len(torques) != self.n_robots or any(np.shape(tau) != (12,) for tau in torques):
            raise ValueError(f"expected one (12,) torque vector per robot ({self.n_robots}), got {torques!r}")
        tau = np.concatenate(torques, out=self._ctrl_buffer)
        if not np.isfinite(tau).all():
            r = int(np.flatnonzero(~np.isfinite(tau))[0]) // 12
            raise ValueError(f"robot {r}: torques must be 12 finite numbers, got {torques[r]!r}")
        np.clip(tau, -self._tau_max_all, self._tau_max_all, out=tau)
        self.data.ctrl[self._ctrl_all] = tau

    def step(self) -> None:
        # mj_step2 finishes this step (accelerations, integration), mj_step1 evaluates the new
        # state's positions, velocities and their sensors: what `read()` returns next is then
        # the IMU orientation and gyro of the same instant as the encoders (mj_step alone would
        # leave them 1 ms old); the accelerometer is the last step's, as on a real robot.
        mujoco.mj_step2(self.model, self.data)
        mujoco.mj_step1(self.model, self.data)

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
