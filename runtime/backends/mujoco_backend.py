"""MuJoCo backend: the scene of `mujoco_scene`, stepped at 1 kHz, in the model's conventions.

MuJoCo's free joint stores (position, quaternion w x y z) and velocity (world linear, body
angular); the model uses (position, quaternion x y z w) and (body linear, body angular).
`_to_model` / `_from_model` are the only place the two meet. Joint order is mapped by name.
"""

from __future__ import annotations

import mujoco
import numpy as np

from safecoop.models import a1

from . import mujoco_scene
from .base import Backend, RobotState

JOINT_ORDER = [f"{leg}_{part}_joint" for leg in a1.LEGS for part in ("hip", "thigh", "calf")]


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, q)
    return m.reshape(3, 3)


class MujocoBackend(Backend):
    def __init__(self, model: mujoco.MjModel):
        self.model, self.data = model, mujoco.MjData(model)
        self.dt = model.opt.timestep
        self.n_robots = sum(1 for i in range(model.njnt) if model.joint(i).name.endswith("root"))
        self._root_q, self._root_v, self._joint_q, self._joint_v, self._ctrl = [], [], [], [], []
        for r in range(self.n_robots):
            root = model.joint(f"r{r}_root")
            self._root_q.append(root.qposadr[0])
            self._root_v.append(root.dofadr[0])
            joints = [model.joint(f"r{r}_{name}") for name in JOINT_ORDER]
            self._joint_q.append(np.array([j.qposadr[0] for j in joints]))
            self._joint_v.append(np.array([j.dofadr[0] for j in joints]))
            self._ctrl.append(np.array([model.actuator(f"r{r}_{name[:-6]}").id for name in JOINT_ORDER]))

    @classmethod
    def from_scene(cls, scene: mujoco_scene.SceneSpec) -> "MujocoBackend":
        return cls(mujoco_scene.build(scene))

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

    # -- Backend ---------------------------------------------------------------------------------
    def read(self) -> list[RobotState]:
        return [self._to_model(r) for r in range(self.n_robots)]

    def set_state(self, states: list[RobotState]) -> None:
        """Teleport (for initialization and tests), then recompute derived quantities."""
        for r, state in enumerate(states):
            self._from_model(r, state)
        mujoco.mj_forward(self.model, self.data)

    def write(self, torques: list[np.ndarray]) -> None:
        for r, tau in enumerate(torques):
            tau = np.asarray(tau, dtype=float)
            if tau.shape != (12,) or not np.all(np.isfinite(tau)):
                raise ValueError(f"robot {r}: torques must be 12 finite numbers, got {tau!r}")
            self.data.ctrl[self._ctrl[r]] = np.clip(tau, -a1.TORQUE_LIMIT, a1.TORQUE_LIMIT)

    def step(self) -> None:
        mujoco.mj_step(self.model, self.data)

    @property
    def time(self) -> float:
        return float(self.data.time)


def standing_state(base_xy=(0.0, 0.0), yaw: float = 0.0, height: float = 0.27) -> RobotState:
    """The standing pose of `models.a1` with the base at `height` [m] (feet just touching)."""
    joints = np.tile([a1.STANDING_JOINTS["hip"], a1.STANDING_JOINTS["thigh"], a1.STANDING_JOINTS["calf"]], 4)
    quat_xyzw = [0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)]
    return RobotState(np.concatenate([[*base_xy, height], quat_xyzw, joints]), np.zeros(18))


def standing_pd(state: RobotState, kp: float = 80.0, kd: float = 2.0) -> np.ndarray:
    """Joint PD to the standing pose [N m] (holds the robot up; not a balance controller)."""
    target = standing_state().q[7:19]
    return kp * (target - state.q[7:19]) - kd * state.v[6:18]
