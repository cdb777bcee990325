"""The whole-body QP's dynamics are the simulator's: what it plans is what MuJoCo does."""

import mujoco
import numpy as np

from safecoop.models import robot as robot_models
from safecoop.runtime.backends import mujoco_scene as ms
from safecoop.runtime.backends.base import RobotState
from safecoop.runtime.backends.mujoco_backend import MujocoBackend, standing_state
from safecoop.runtime.library import RobotTerms, load_robot_library
from safecoop.runtime.wbc import WbcTargets, WholeBodyController


def test_planned_accelerations_are_what_mujoco_produces_for_a_robot_in_the_air(rng):
    """All four feet swinging (no contact anywhere): the QP's v̇ and τ, applied in MuJoCo
    (rotor armature and gearbox damping included, dry friction off: it has no model), give
    MuJoCo's joint and trunk accelerations to 1e-6 (`notebooks/a1_full_order.ipynb` shows the
    same check failing by ≈200 rad/s² without the armature in the QP)."""
    backend = MujocoBackend.from_scene(ms.SceneSpec(bases=((0.0, 0.0, 1.0),)))
    m, d = backend.model, backend.data
    m.dof_frictionloss[:] = 0.0
    assert m.dof_armature[6] == robot_models.load("a1").joint_armature and robot_models.load("a1").joint_armature > 0
    terms = RobotTerms(load_robot_library())
    wbc = WholeBodyController(terms)
    joint_dofs = backend._joint_v[0]
    for _ in range(5):
        q = standing_state(height=1.0).q.copy()
        q[7:19] += rng.uniform(-0.2, 0.2, 12)
        v = np.concatenate([rng.normal(0, 0.2, 6), rng.normal(0, 2.0, 12)])
        backend.set_state([RobotState(q, v)])
        terms(q, v)
        feet = terms.p_feet.reshape(4, 3)
        targets = WbcTargets(c=terms.c.copy(), c_dot=terms.J_c @ v, c_ddot=np.array([0.0, 0.0, -9.81]),
                             R=terms.R.copy(), omega=terms.R @ v[3:6], feet=feet + rng.normal(0, 0.01, (4, 3)),
                             feet_dot=np.zeros((4, 3)), feet_ddot=np.zeros((4, 3)), forces=np.zeros(12))
        result = wbc.solve(q, v, np.zeros(4), targets, evaluated=True)
        assert result.status == "solved"
        assert np.abs(result.tau).max() < 33.5  # not clipped
        d.ctrl[backend._ctrl[0]] = result.tau
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(d.qacc[joint_dofs], result.vdot[6:18], atol=1e-6)
        np.testing.assert_allclose(d.qacc[3:6], result.vdot[3:6], atol=1e-6)  # body angular
