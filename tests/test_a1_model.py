"""The A1's full-order terms: generated = symbolic, symbolic = Pinocchio, and = MuJoCo."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from safecoop.codegen import a1_model
from safecoop.models import a1
from safecoop.runtime.backends import mujoco_scene as ms
from safecoop.runtime.backends.base import RobotState
from safecoop.runtime.backends.mujoco_backend import JOINT_ORDER, MujocoBackend
from safecoop.runtime.library import A1Terms, load_a1_library


@pytest.fixture(scope="module")
def terms():
    return A1Terms(load_a1_library())


@pytest.fixture(scope="module")
def pinocchio_model():
    model = pin.buildModelFromUrdf(str(a1.urdf_path()), pin.JointModelFreeFlyer())
    return model, model.createData()


def _states(rng, n):
    for _ in range(n):
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        q = np.concatenate([rng.normal(0, 0.5, 3), quat, rng.uniform(-1, 1, 12) + [0, 0.9, -1.8] * 4])
        yield q, rng.normal(0, 1.5, 18)


def test_generated_terms_equal_casadi(terms, rng):
    fs = {f.name(): f for f in a1_model.build_functions()}
    for q, v in _states(rng, 20):
        terms(q, v)
        D, H = (np.asarray(x) for x in fs["a1_dynamics"](q, v))
        p, J, Jd = (np.asarray(x) for x in fs["a1_feet"](q, v))
        c, Jc, cd, R = (np.asarray(x) for x in fs["a1_com"](q, v))
        for got, want in [(terms.D, D), (terms.H, H.ravel()), (terms.p_feet, p.ravel()),
                          (terms.J_feet, J), (terms.Jdot_v_feet, Jd.ravel()), (terms.c, c.ravel()),
                          (terms.J_c, Jc), (terms.Jdot_v_c, cd.ravel()), (terms.R.ravel(order="F"), R.ravel())]:
            assert np.all(np.abs(got - want) <= 1e-12 * np.maximum(1, np.abs(want)))


def test_terms_equal_pinocchio(terms, pinocchio_model, rng):
    model, data = pinocchio_model
    for q, v in _states(rng, 30):
        terms(q, v)
        D = pin.crba(model, data, q)
        D = np.triu(D) + np.triu(D, 1).T
        np.testing.assert_allclose(terms.D, D, atol=1e-9)
        np.testing.assert_allclose(terms.H, pin.rnea(model, data, q, v, np.zeros(18)), atol=1e-9)
        pin.forwardKinematics(model, data, q, v, np.zeros(18))
        pin.updateFramePlacements(model, data)
        pin.computeJointJacobians(model, data, q)
        for k, leg in enumerate(a1.LEGS):
            fid = model.getFrameId(f"{leg}_foot")
            rows = slice(3 * k, 3 * k + 3)
            np.testing.assert_allclose(terms.p_feet[rows], data.oMf[fid].translation, atol=1e-9)
            np.testing.assert_allclose(terms.J_feet[rows],
                                       pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)[:3], atol=1e-9)
            np.testing.assert_allclose(terms.Jdot_v_feet[rows],
                                       pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear,
                                       atol=1e-9)
        np.testing.assert_allclose(terms.c, pin.centerOfMass(model, data, q, v, np.zeros(18)), atol=1e-9)
        np.testing.assert_allclose(terms.Jdot_v_c, data.acom[0], atol=1e-9)
        np.testing.assert_allclose(terms.J_c, pin.jacobianCenterOfMass(model, data, q), atol=1e-9)
        np.testing.assert_allclose(terms.R, pin.Quaternion(q[3:7]).toRotationMatrix(), atol=1e-12)


def test_terms_equal_mujoco(terms, rng):
    """MuJoCo's free-joint velocity is (world linear, body angular): v_pin = T v_mj with
    T = diag(Rᵀ, I, P) (P: MuJoCo's joint order → the model's). Then M_mj = Tᵀ D T + armature,
    bias_mj = Tᵀ (H + D Ṫ v_mj) with Ṫ v_mj = (−ω × v_body, 0), and J_mj = J T."""
    backend = MujocoBackend.from_scene(ms.SceneSpec(bases=((0.0, 0.0, 0.3),)))
    m, d = backend.model, backend.data
    joint_dofs = backend._joint_v[0]  # MuJoCo dof of each model joint
    for q, v in _states(rng, 20):
        backend.set_state([RobotState(q, v)])
        mujoco.mj_forward(m, d)
        terms(q, v)
        R = terms.R
        T = np.zeros((18, 18))
        T[0:3, 0:3] = R.T
        T[3:6, 3:6] = np.eye(3)
        for k, dof in enumerate(joint_dofs):
            T[6 + k, dof] = 1.0
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        expect_M = T.T @ terms.D @ T + np.diag(m.dof_armature)
        np.testing.assert_allclose(M, expect_M, atol=1e-6)
        drift = np.zeros(18)
        drift[0:3] = -np.cross(v[3:6], v[0:3])
        np.testing.assert_allclose(d.qfrc_bias, T.T @ (terms.H + terms.D @ drift), atol=1e-6)
        for k, leg in enumerate(a1.LEGS):
            body = m.body(f"r0_{leg}_foot").id
            jacp = np.zeros((3, m.nv))
            mujoco.mj_jacBody(m, d, jacp, None, body)
            np.testing.assert_allclose(jacp, terms.J_feet[3 * k:3 * k + 3] @ T, atol=1e-6)
    assert [n.split("_")[0] for n in JOINT_ORDER[::3]] == list(a1.LEGS)


def test_mass_matrix_is_symmetric_positive_definite(terms, rng):
    for q, v in _states(rng, 10):
        terms(q, v)
        np.testing.assert_allclose(terms.D, terms.D.T, atol=1e-12)
        assert np.linalg.eigvalsh(terms.D).min() > 0
