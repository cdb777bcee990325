"""The MuJoCo world: scene contents, the one place conventions are converted, standing still."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from safecoop.models import robot as robot_models
from safecoop.runtime.backends import mujoco_scene as ms
from safecoop.runtime.backends.base import RobotState
from safecoop.runtime.backends.mujoco_backend import MujocoBackend, standing_pd, standing_state

A1 = robot_models.load("a1")


@pytest.fixture(scope="module")
def pair_scene():
    return ms.SceneSpec(bases=((0.0, 0.0, 0.27), (0.0, -1.0, 0.27)), rod_length=1.0,
                        obstacles=((1.5, 0.7, 0.3), (1.5, -0.5, 0.3)))


def test_two_robot_scene_has_robots_rod_and_obstacles(pair_scene):
    m = ms.build(pair_scene)
    assert (m.nq, m.nv, m.nu, m.neq) == (42, 39, 24, 1)
    assert m.opt.timestep == pytest.approx(0.001)
    assert sum(m.body_mass) == pytest.approx(2 * 13.741 + ms.ROD_MASS, abs=1e-6)
    assert np.all(m.actuator_ctrlrange == [[-33.5, 33.5]] * 24)
    assert sum(1 for i in range(m.ngeom) if m.geom(i).name.startswith("obstacle")) == 2
    assert m.dof_armature[6] == pytest.approx(A1.joint_armature)


def test_rod_must_fit_the_start(pair_scene):
    with pytest.raises(ValueError, match="apart"):
        ms.build(ms.SceneSpec(bases=((0, 0, 0.27), (0, -1.2, 0.27)), rod_length=1.0))


def _random_state(rng):
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    q = np.concatenate([rng.normal(0, 0.3, 3) + [0, 0, 0.4], quat, rng.uniform(-0.5, 0.5, 12) + [0, 0.9, -1.8] * 4])
    return RobotState(q, rng.normal(0, 1, 18))


def test_state_conversion_round_trips_and_agrees_with_pinocchio(rng):
    backend = MujocoBackend.from_scene(ms.SceneSpec(bases=((0.0, 0.0, 0.3),)))
    model = pin.buildModelFromUrdf(str(A1.urdf), pin.JointModelFreeFlyer())
    data = model.createData()
    m, d = backend.model, backend.data
    for _ in range(20):
        state = _random_state(rng)
        backend.set_state([state])
        back = backend.truth()[0]
        np.testing.assert_allclose(back.q, state.q, atol=1e-12)
        np.testing.assert_allclose(back.v, state.v, atol=1e-12)
        # the same (q, v) means the same feet and foot velocities in both libraries
        pin.forwardKinematics(model, data, state.q, state.v)
        pin.updateFramePlacements(model, data)
        for leg in robot_models.LEGS:
            fid = model.getFrameId(f"{leg}_foot")
            body = m.body(f"r0_{leg}_foot").id
            np.testing.assert_allclose(d.xpos[body], data.oMf[fid].translation, atol=1e-9)
            vel = np.zeros(6)
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, body, vel, 0)  # world frame
            expect = pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear
            np.testing.assert_allclose(vel[3:], expect, atol=1e-9)


def test_torques_are_clipped_and_checked(pair_scene):
    backend = MujocoBackend.from_scene(ms.SceneSpec(bases=((0.0, 0.0, 0.3),)))
    backend.write([np.full(12, 100.0)])
    assert np.all(backend.data.ctrl == 33.5)
    with pytest.raises(ValueError, match="finite"):
        backend.write([np.full(12, np.nan)])
    pair = MujocoBackend.from_scene(pair_scene)
    tau = np.linspace(-40.0, 40.0, 24)
    pair.write([tau[:12], tau[12:]])
    for r, part in enumerate((tau[:12], tau[12:])):
        np.testing.assert_array_equal(pair.data.ctrl[pair._ctrl[r]], np.clip(part, -33.5, 33.5))
    bad = tau.copy()
    bad[15] = np.inf
    with pytest.raises(ValueError, match="robot 1: torques must be 12 finite"):
        pair.write([bad[:12], bad[12:]])
    for wrong in ([tau[:12]], [tau[:12], tau[:11]], [tau[:12], tau[12:], tau[:12]]):
        with pytest.raises(ValueError, match=r"one \(12,\) torque vector per robot \(2\)"):
            pair.write(wrong)


def test_two_robots_and_the_rod_hold_still_under_gravity(pair_scene):
    backend = MujocoBackend.from_scene(pair_scene)
    backend.set_state([standing_state((0.0, 0.0)), standing_state((0.0, -1.0))])
    for _ in range(500):  # settle onto the feet
        backend.write([standing_pd(s) for s in backend.truth()])
        backend.step()
    settled = backend.truth()
    rod_errors = []
    for _ in range(2000):
        backend.write([standing_pd(s) for s in backend.truth()])
        backend.step()
        m1 = backend.data.site_xpos[backend.model.site("rod_end").id]
        trunk1 = backend.model.body("r1_trunk").id
        target = backend.data.xpos[trunk1] + backend.data.xmat[trunk1].reshape(3, 3) @ np.array(A1.rod_mount)
        rod_errors.append(np.linalg.norm(m1 - target))
    final = backend.truth()
    assert backend.time == pytest.approx(2.5)
    for before, after in zip(settled, final):
        assert 0.22 < after.q[2] < 0.28  # standing, not collapsed
        np.testing.assert_allclose(after.q[:3], before.q[:3], atol=0.01)  # held still
        assert np.abs(after.v).max() < 0.02
        assert abs(after.q[3]) < 0.02 and abs(after.q[4]) < 0.02  # level
    assert max(rod_errors) < 1e-3  # the connect equality holds the far end


def test_the_backend_measures_what_an_a1_measures(rng):
    """Encoders and the trunk IMU, noise-free equal to the simulator's truth; with noise, the
    gyro carries a constant bias and white noise of the stated size."""
    from safecoop.runtime.backends.mujoco_backend import SensorNoise

    backend = MujocoBackend.from_scene(ms.SceneSpec(bases=((0.0, 0.0, 0.3),)), SensorNoise.none())
    for _ in range(5):
        state = _random_state(rng)
        backend.set_state([state])
        m, true = backend.read()[0], backend.truth()[0]
        np.testing.assert_allclose(m.joint_q, true.q[7:19], atol=1e-12)
        np.testing.assert_allclose(m.joint_v, true.v[6:18], atol=1e-12)
        assert abs(abs(np.dot(m.quaternion_xyzw, true.q[3:7])) - 1) < 1e-12
        np.testing.assert_allclose(m.gyro, true.v[3:6], atol=1e-9)  # body-frame angular velocity
    # at rest on the ground the accelerometer reads +g along the trunk's z axis
    backend.set_state([standing_state()])
    for _ in range(1500):
        backend.write([standing_pd(backend.truth()[0])])
        backend.step()
    m, true = backend.read()[0], backend.truth()[0]
    np.testing.assert_allclose(m.accelerometer, true.rotation.T @ [0, 0, 9.81], atol=0.05)
    noise = SensorNoise(seed=4)
    noisy = MujocoBackend(backend.model, noise)
    noisy.data.qpos[:], noisy.data.qvel[:] = backend.data.qpos, backend.data.qvel
    mujoco.mj_forward(noisy.model, noisy.data)
    gyro = np.array([noisy.read()[0].gyro for _ in range(4000)])
    truth_w = noisy.truth()[0].v[3:6]
    bias = gyro.mean(axis=0) - truth_w
    assert np.all(np.abs(bias) < 4 * noise.gyro_bias) and np.any(np.abs(bias) > 0.2 * noise.gyro_bias)
    np.testing.assert_allclose(gyro.std(axis=0), noise.gyro, rtol=0.1)


@pytest.mark.parametrize("name", ["chain-3", "triangle-3"])
def test_any_rod_graph_builds_and_holds_its_robots_together(name):
    """N A1s on a formation's rods (a chain; a closed loop, whose third connect is redundant),
    held up by a joint PD for 1 s: every rod's connect residual stays sub-millimetre and nobody falls."""
    from safecoop.models import formation as formations

    f = formations.load(name)
    a1 = robot_models.load("a1")
    bases = tuple((x, y, a1.start_height) for x, y in f.starts - np.array(a1.rod_mount[:2]))
    scene = ms.SceneSpec(bases=bases, rods=tuple((*rod.agents, rod.length) for rod in f.rods))
    plant = MujocoBackend.from_scene(scene)
    plant.set_state([standing_state(b[:2]) for b in bases])
    assert plant.n_robots == f.n_agents and len(plant.rod_residuals()) == len(f.rods)
    assert max(plant.rod_residuals()) < 1e-9  # built where the rods fit
    worst = 0.0
    for _ in range(1000):
        plant.write([standing_pd(s) for s in plant.truth()])
        plant.step()
        worst = max(worst, *plant.rod_residuals())
    assert worst < 1e-3, worst
    assert min(s.q[2] for s in plant.truth()) > 0.2


def test_trunks_from_snapshots_agree_with_mujocos_kinematics(pair_scene, rng):
    """The log's trunks, derived after the run from `snapshot`s, against mjData on the same
    states: xpos + xmat b for the mounts, mj_jac's point Jacobian times qvel for their
    velocities, `rod_residuals` for the rod."""
    backend = MujocoBackend.from_scene(pair_scene)
    backend.set_state([standing_state((0.0, 0.0)), standing_state((0.0, -1.0))])
    points = np.array([[0.1, 0.05, 0.02], [-0.2, 0.1, 0.03]])
    snapshots, expected = [], []
    for _ in range(3):
        backend.write([rng.uniform(-10, 10, 12) for _ in range(2)])
        for _ in range(40):  # wobble into a tilted, turning state
            backend.step()
        d = backend.data
        snapshots.append(backend.snapshot())
        mounts, velocities, bases = [], [], []
        for r, p in enumerate(points):
            body = backend.model.body(f"r{r}_trunk").id
            world = d.xpos[body] + d.xmat[body].reshape(3, 3) @ p
            jacp = np.zeros((3, backend.model.nv))
            mujoco.mj_jac(backend.model, d, jacp, None, world, body)
            mounts.append(world)
            velocities.append(jacp @ d.qvel)
            bases.append(d.xpos[body].copy())
        expected.append((np.array(mounts), np.array(velocities), backend.rod_residuals(), np.array(bases)))
    trunks = backend.trunks(np.array(snapshots), points)
    assert np.abs(np.array([v for _, v, _, _ in expected])).max() > 0.05  # the trunks do move
    for s, (mounts, velocities, residuals, bases) in enumerate(expected):
        np.testing.assert_allclose(trunks["mounts"][s], mounts, atol=1e-12)
        np.testing.assert_allclose(trunks["mount_velocity"][s], velocities, atol=1e-12)
        np.testing.assert_allclose(trunks["rod_residuals"][s], residuals, atol=1e-12)
        np.testing.assert_allclose(trunks["base"][s], bases, atol=1e-12)
