"""Every robot's full-order terms (A1, Go1, Go2): generated = symbolic, symbolic = Pinocchio,
and = MuJoCo; its SRB properties; its MuJoCo scene."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from safecoop.codegen import robot_model, robot_properties
from safecoop.models import robot as robots
from safecoop.runtime.backends import mujoco_scene as ms
from safecoop.runtime.backends.base import RobotState
from safecoop.runtime.backends.mujoco_backend import JOINT_ORDER, MujocoBackend
from safecoop.runtime.library import RobotTerms, load_robot_library

ROBOTS = ["a1", "go1", "go2"]


@pytest.fixture(scope="module", params=ROBOTS)
def robot(request):
    return robots.load(request.param)


@pytest.fixture(scope="module")
def terms(robot):
    return RobotTerms(load_robot_library(robot.name))


@pytest.fixture(scope="module")
def pinocchio_model(robot):
    model = robot_model.pinocchio_model(robot)
    return model, model.createData()


def _states(rng, n):
    for _ in range(n):
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        q = np.concatenate([rng.normal(0, 0.5, 3), quat, rng.uniform(-1, 1, 12) + [0, 0.9, -1.8] * 4])
        yield q, rng.normal(0, 1.5, 18)


def test_generated_terms_equal_casadi(robot, terms, rng):
    fs = {f.name(): f for f in robot_model.build_functions(robot)}
    n = robot.name
    for q, v in _states(rng, 20):
        terms(q, v)
        D, H = (np.asarray(x) for x in fs[f"{n}_dynamics"](q, v))
        p, J, Jd = (np.asarray(x) for x in fs[f"{n}_feet"](q, v))
        c, Jc, cd, R = (np.asarray(x) for x in fs[f"{n}_com"](q, v))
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
        for k, leg in enumerate(robots.LEGS):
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


def test_terms_equal_mujoco(robot, terms, rng):
    """MuJoCo's free-joint velocity is (world linear, body angular): v_pin = T v_mj with
    T = diag(Rᵀ, I, P) (P: MuJoCo's joint order → the model's). Then M_mj = Tᵀ D T + armature,
    bias_mj = Tᵀ (H + D Ṫ v_mj) with Ṫ v_mj = (−ω × v_body, 0), and J_mj = J T."""
    backend = MujocoBackend.from_scene(ms.SceneSpec(bases=((0.0, 0.0, 0.3),), robots=(robot.name,)))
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
        for k, leg in enumerate(robots.LEGS):
            body = m.body(f"r0_{leg}_foot").id
            jacp = np.zeros((3, m.nv))
            mujoco.mj_jacBody(m, d, jacp, None, body)
            np.testing.assert_allclose(jacp, terms.J_feet[3 * k:3 * k + 3] @ T, atol=1e-6)
    assert [n.split("_")[0] for n in JOINT_ORDER[::3]] == list(robots.LEGS)


def test_mass_matrix_is_symmetric_positive_definite(terms, rng):
    for q, v in _states(rng, 10):
        terms(q, v)
        np.testing.assert_allclose(terms.D, terms.D.T, atol=1e-12)
        assert np.linalg.eigvalsh(terms.D).min() > 0


def test_srb_properties_equal_pinocchio_and_mujoco(robot):
    """The manifest's mass, COM and centroidal inertia = Pinocchio's at the standing pose = the
    MuJoCo scene's (a free-floating robot, same pose)."""
    props = load_robot_library(robot.name).entry["robot"]
    assert props == robot_properties.srb_properties(robot)  # generated/ is current
    model = robot_model.pinocchio_model(robot)
    assert props["mass"] == pytest.approx(sum(i.mass for i in model.inertias), abs=1e-9)
    backend = MujocoBackend.from_scene(ms.SceneSpec(bases=((0.0, 0.0, 1.0),), robots=(robot.name,)))
    backend.set_state([RobotState(np.concatenate([[0, 0, 1.0, 0, 0, 0, 1], robot.standing_joint_array]),
                                  np.zeros(18))])
    m, d = backend.model, backend.data
    bodies = [b for b in range(m.nbody) if m.body(b).name.startswith("r0_")]
    mass = sum(m.body_mass[b] for b in bodies)
    assert mass == pytest.approx(props["mass"], abs=1e-6)
    com = sum(m.body_mass[b] * d.xipos[b] for b in bodies) / mass
    np.testing.assert_allclose(com - [0, 0, 1.0], props["com_in_base"], atol=1e-9)
    inertia = np.zeros((3, 3))
    for b in bodies:  # parallel-axis sum of every body's inertia about the whole COM
        R = d.ximat[b].reshape(3, 3)
        r = d.xipos[b] - com
        inertia += R @ np.diag(m.body_inertia[b]) @ R.T + m.body_mass[b] * (r @ r * np.eye(3) - np.outer(r, r))
    np.testing.assert_allclose(inertia, props["inertia"], atol=1e-6)


def test_standing_height_from_urdf_kinematics_equals_pinocchio(robot):
    """models.robot derives the standing height with its own forward kinematics of the URDF:
    the lowest foot centre + the foot radius, rounded up to the cm, is the start height."""
    model = robot_model.pinocchio_model(robot)
    data = model.createData()
    q = robot_properties.standing_configuration(model, robot)
    pin.framesForwardKinematics(model, data, q)
    depth = -min(data.oMf[model.getFrameId(f"{leg}_foot")].translation[2] for leg in robots.LEGS)
    assert robot.start_height - 0.01 < depth + robot.foot_radius <= robot.start_height
    assert robot.nominal_height == pytest.approx(robot.start_height - 0.01)
    assert robot.torque_limits == tuple(model.effortLimit[6:])


def test_go2_foot_radius_override_matches_its_mesh():
    """Go2's URDF has convex-mesh feet; the 22 mm override is the mesh's half-extent (±2 mm)."""
    go2 = robots.load("go2")
    stl = go2.urdf.parents[1] / "collisions" / "foot_convex.stl"
    raw = stl.read_bytes()
    count = int(np.frombuffer(raw[80:84], dtype="<u4")[0])
    triangles = np.frombuffer(raw[84:84 + 50 * count], dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)),
                                                                      ("a", "<u2")]))
    extent = np.ptp(triangles["v"].reshape(-1, 3), axis=0)
    assert abs(extent.max() / 2 - go2.foot_radius) < 0.002
