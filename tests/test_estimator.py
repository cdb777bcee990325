"""The base-state Kalman filter (runtime/estimation.py) against MuJoCo's truth.

Every test drives a MuJoCo A1 (standing on `standing_pd`, no gait controller) and feeds the
filter only what `MujocoBackend.read()` measures; `truth()` is used for the checks alone.
"""

import mujoco
import numpy as np
import pytest

from safecoop.models import robot as robot_models
from safecoop.runtime.backends import mujoco_scene
from safecoop.runtime.backends.base import Measurement, RobotState
from safecoop.runtime.backends.mujoco_backend import MujocoBackend, SensorNoise, standing_pd, standing_state
from safecoop.runtime.estimation import KfNoise, LegKalmanFilter
from safecoop.runtime.library import RobotTerms, load_robot_library

A1 = robot_models.load("a1")
from safecoop.runtime.srb import log_so3


@pytest.fixture(scope="module")
def a1_library():
    return load_robot_library()


def _backend(yaw=0.0, noise=SensorNoise()):
    backend = MujocoBackend.from_scene(mujoco_scene.SceneSpec(bases=((0.0, 0.0, A1.start_height),), yaws=(yaw,)),
                                       noise)
    backend.set_state([standing_state(yaw=yaw)])
    return backend


def _filter(library, backend, noise=KfNoise()):
    return LegKalmanFilter(RobotTerms(library), backend.dt, np.array([0.0, 0.0, A1.start_height]), noise)


def _stand(backend, kf, ticks, forces=(), corrupt=None):
    """Hold the A1 up with `standing_pd`; `forces` = ((tick, world force), ...) on the trunk.
    Returns per tick (estimate, truth, trust)."""
    out = []
    forces = dict(forces)
    for k in range(ticks):
        m = backend.read()[0]
        if corrupt is not None:
            m = corrupt(k, m)
        state = kf.update(m, np.ones(4))
        true = backend.truth()[0]
        out.append((state, true, kf.world_velocity, kf.trust.copy()))
        if k in forces:
            backend.apply_wrench(0, forces[k])
        backend.write([standing_pd(true)])
        backend.step()
    return out


def _quat_to_matrix(q_xyzw):
    x, y, z, w = q_xyzw
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.array([w, x, y, z]))
    return out.reshape(3, 3)


def test_standing_estimate_matches_the_truth(a1_library):
    backend = _backend()
    kf = _filter(a1_library, backend)
    log = _stand(backend, kf, 2000)[300:]  # after the filter's first 0.3 s
    dv = np.array([v_world - true.world_velocity for _, true, v_world, _ in log])
    dz = np.array([est.q[2] - true.q[2] for est, true, _, _ in log])
    est, true, _, trust = log[-1]
    assert np.all(np.sqrt(np.mean(dv**2, axis=0)) < 0.005)
    # the stance foot height h_c = 16 mm assumes the sinkage of a trot; standing, the balls sink ≈2 mm
    assert np.abs(dz).max() < 0.004
    assert np.linalg.norm(est.q[0:2] - true.q[0:2]) < 0.005
    assert np.linalg.norm(log_so3(_quat_to_matrix(true.q[3:7]).T @ _quat_to_matrix(est.q[3:7]))) < 0.002
    assert np.allclose(trust, 1.0)
    assert isinstance(est, RobotState) and est.q.shape == (19,) and est.v.shape == (18,)


def test_pushed_yawed_robot_velocity_in_both_frames(a1_library):
    """Yawed by 2 rad, bobbed by a vertical push and swayed forward: the world velocity and the
    base-frame velocity of the returned state both follow the truth (a frame mix-up fails)."""
    backend = _backend(yaw=2.0)
    kf = _filter(a1_library, backend)
    forward = 15.0 * np.array([np.cos(2.0), np.sin(2.0), 0.0])  # along the body's x
    log = _stand(backend, kf, 2000, forces=((500, (0.0, 0.0, 40.0)), (700, tuple(forward)),
                                            (900, (0.0, 0.0, 0.0))))[300:]
    true_v = np.array([true.world_velocity for _, true, _, _ in log])
    dv_world = np.array([v_world for _, _, v_world, _ in log]) - true_v
    dv_body = np.array([est.v[0:3] - true.v[0:3] for est, true, _, _ in log])
    assert np.abs(true_v).max() > 0.03  # it did move
    assert np.all(np.sqrt(np.mean(dv_world**2, axis=0)) < 0.01)
    assert np.all(np.sqrt(np.mean(dv_body**2, axis=0)) < 0.01)
    assert np.abs([est.q[2] - true.q[2] for est, true, _, _ in log]).max() < 0.005


def test_leg_kinematics_match_mujoco(a1_library):
    """r_i, u_i and the calf rates of the measurement model against MuJoCo's bodies, noise-free."""
    backend = _backend(noise=SensorNoise.none())
    kf = _filter(a1_library, backend)
    model, data = backend.model, backend.data
    base = model.body("r0_base").id
    feet = [model.body(f"r0_{leg}_foot").id for leg in robot_models.LEGS]
    calves = [model.body(f"r0_{leg}_calf").id for leg in robot_models.LEGS]
    rng = np.random.default_rng(7)
    vel = np.zeros(6)
    worst = {"r": 0.0, "u": 0.0, "calf": 0.0}
    for _ in range(20):
        q = standing_state().q.copy()
        q[0:3] = rng.normal(0.0, 1.0, 3)
        quat = rng.normal(size=4)
        q[3:7] = quat / np.linalg.norm(quat)
        q[7:19] += rng.uniform(-0.4, 0.4, 12)
        v = rng.normal(0.0, 1.0, 18)
        backend.set_state([RobotState(q, v)])
        m = backend.read()[0]
        r, u = kf.leg_kinematics(m)
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, base, vel, 0)
        v_base = vel[3:6].copy()
        R = data.xmat[base].reshape(3, 3)
        omega_calf = kf.calf_angular_velocity(m)
        for i, (foot, calf) in enumerate(zip(feet, calves)):
            worst["r"] = max(worst["r"], np.abs(r[i] - (data.xpos[foot] - data.xpos[base])).max())
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, foot, vel, 0)
            worst["u"] = max(worst["u"], np.abs(u[i] - (vel[3:6] - v_base)).max())
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, calf, vel, 0)
            worst["calf"] = max(worst["calf"], np.abs(R @ omega_calf[i] - vel[0:3]).max())
    assert worst["r"] < 1e-6 and worst["u"] < 1e-6 and worst["calf"] < 1e-9, worst


def test_trust_ramps_after_touchdown_and_drops_in_swing(a1_library):
    """With a landing delay (for flags that rise before the foot lands, e.g. the schedule):
    nothing during it, then the ramp."""
    backend = _backend()
    noise = KfNoise(touchdown_delay=0.02)
    kf = _filter(a1_library, backend, noise)
    delay = int(round(noise.touchdown_delay / backend.dt))
    ramp = int(round(noise.touchdown_ramp / backend.dt))
    _stand(backend, kf, 500)
    m = backend.read()[0]  # settled: the same sample again and again is a robot at rest
    for _ in range(delay + ramp + 5):
        kf.update(m, np.ones(4))
    assert np.allclose(kf.trust, 1.0, atol=1e-3)
    kf.update(m, np.array([1.0, 0.0, 0.0, 1.0]))
    assert kf.trust[1] == 0.0 and kf.trust[2] == 0.0 and kf.trust[0] > 0.99
    for _ in range(delay):
        kf.update(m, np.ones(4))
    assert kf.trust[1] == 0.0  # still landing
    for _ in range(ramp // 2):
        kf.update(m, np.ones(4))
    assert kf.trust[1] == pytest.approx(0.5, abs=0.05)
    # the default (sensed contact: no delay) ramps from the first stance tick
    kf = _filter(a1_library, backend)
    for _ in range(ramp + 5):
        kf.update(m, np.ones(4))
    kf.update(m, np.array([1.0, 0.0, 0.0, 1.0]))
    for _ in range(ramp // 2):
        kf.update(m, np.ones(4))
    assert KfNoise().touchdown_delay == 0.0 and kf.trust[1] == pytest.approx(0.5, abs=0.05)


def test_gate_ignores_a_stance_foot_that_moves(a1_library):
    """A leg flagged stance whose encoders say its foot moves at ≈1 m/s (e.g. not landed yet)
    loses its trust; the velocity estimate stays with the three good legs."""
    backend = _backend()
    kf = _filter(a1_library, backend)

    def corrupt(k, m):
        if k < 500:
            return m
        joint_v = m.joint_v.copy()
        joint_v[1] += 4.0  # FL thigh: the foot swings at ≈4 rad/s × 0.25 m
        return Measurement(m.joint_q, joint_v, m.quaternion_xyzw, m.gyro, m.accelerometer)

    log = _stand(backend, kf, 1000, corrupt=corrupt)[600:]
    dv = np.array([v_world - true.world_velocity for _, true, v_world, _ in log])
    trust = np.array([t for _, _, _, t in log])
    assert trust[:, 0].max() < 0.05 and trust[:, 1:].min() > 0.9
    assert np.abs(dv).max() < 0.02


def test_reset_restarts_at_a_position(a1_library):
    backend = _backend()
    kf = _filter(a1_library, backend)
    _stand(backend, kf, 200)
    kf.reset(np.array([1.0, 2.0, A1.start_height]))
    m = backend.read()[0]
    state = kf.update(m, np.ones(4))
    assert np.allclose(state.q[0:2], [1.0, 2.0], atol=1e-3)
    assert np.all(np.isfinite(state.q)) and np.all(np.isfinite(state.v))
    r, _ = kf.leg_kinematics(m)
    assert np.allclose(kf.feet - kf.position, r, atol=2e-3)  # the feet moved with the base


@pytest.mark.parametrize("generated", [True, False], ids=["generated", "numpy"])
def test_rod_fusion_is_the_joint_kalman_update_of_the_means(a1_library, generated):
    """fuse_rod_length (in C for generated filters, numpy otherwise) against the textbook update
    of the stacked (x_a, x_b) with a numerically differentiated rod-length measurement: the
    means as the joint update moves them, the covariances untouched (its docstring says why);
    then repeated fusion holds two drifting filters a rod apart."""
    from safecoop.runtime.estimation import fuse_rod_length

    rng = np.random.default_rng(3)
    filters = []
    for start in ((0.0, 0.0), (0.1, -0.99)):
        backend = MujocoBackend.from_scene(mujoco_scene.SceneSpec(bases=((*start, A1.start_height),)), SensorNoise())
        backend.set_state([standing_state(base_xy=start)])
        kf = LegKalmanFilter(RobotTerms(a1_library), backend.dt, np.array([*start, A1.start_height]),
                             generated=generated)
        for _ in range(50):
            kf.update(backend.read()[0], np.ones(4))
        A = rng.normal(size=(21, 21)) * 1e-3
        kf.P += A @ A.T  # a dense, distinct covariance per filter
        filters.append(kf)
    a, b = filters
    mount, L, sigma = np.array(A1.rod_mount), 1.0, 0.002

    def h(xa, xb):
        return np.linalg.norm((xa[0:3] + a.R @ mount) - (xb[0:3] + b.R @ mount))

    x = np.concatenate([a.x, b.x])
    P = np.zeros((42, 42))
    P[:21, :21], P[21:, 21:] = a.P, b.P
    eps = 1e-7
    H = np.array([(h(*np.split(x + eps * e, 2)) - h(*np.split(x - eps * e, 2))) / (2 * eps) for e in np.eye(42)])
    S = H @ P @ H + sigma**2
    K = P @ H / S
    x_ref = x + K * (L - h(a.x, b.x))
    Pa, Pb = a.P.copy(), b.P.copy()
    r = fuse_rod_length(a, b, mount, L, sigma)
    assert r == pytest.approx(L - h(*np.split(x, 2)), abs=1e-12)
    np.testing.assert_allclose(np.concatenate([a.x, b.x]), x_ref, atol=1e-9)
    assert np.array_equal(a.P, Pa) and np.array_equal(b.P, Pb)
    # a 5 cm disagreement along the rod is taken out within a few updates, split by the variances
    b.x[0:3] += 0.05 * (b.x[0:3] - a.x[0:3]) / np.linalg.norm(b.x[0:3] - a.x[0:3])
    for _ in range(5):
        fuse_rod_length(a, b, mount, L, sigma)
    assert abs(h(a.x, b.x) - L) < 1e-3


def test_the_generated_update_is_the_numpy_filter(a1_library):
    """The filter's update in C (`safecoop_a1_kf_update`, the default) against the numpy
    reference on the same measurements — a trot that turns, with sensor noise, contact from
    the schedule, and the odometry's noise over the distance walked: the state to 1e-12 m, the covariance
    to 1e-14, the trust to 1e-12."""
    from safecoop.runtime import loop, walk
    from safecoop.runtime.stacks.estimators import TruthEstimator
    from safecoop.runtime.stacks.single import SingleRobotStack

    backend = MujocoBackend.from_scene(mujoco_scene.SceneSpec(bases=((0.0, 0.0, A1.start_height),)), SensorNoise())
    backend.set_state([standing_state()])
    rates = loop.Rates(loop.BASE_RATE_HZ, mpc_hz=loop.MPC_RATE_HZ, record_hz=loop.BASE_RATE_HZ)
    stack = SingleRobotStack(TruthEstimator(backend, 0), rates,
                             command=lambda t: walk.Command(vx=0.3, wz=0.3) if t >= 0.5 else walk.Command())
    noise = KfNoise(odometry=0.01, odometry_length=0.2)
    generated = LegKalmanFilter(RobotTerms(a1_library), backend.dt, np.array([0.0, 0.0, A1.start_height]), noise)
    reference = LegKalmanFilter(RobotTerms(a1_library), backend.dt, np.array([0.0, 0.0, A1.start_height]), noise,
                                generated=False)
    assert generated._generated is not None and reference._generated is None
    worst = {"x": 0.0, "P": 0.0, "q": 0.0, "v": 0.0}

    class Both:
        def update(self, m, contact):
            a, b = generated.update(m, contact), reference.update(m, contact)
            worst["x"] = max(worst["x"], np.abs(generated.x - reference.x).max())
            worst["P"] = max(worst["P"], np.abs(generated.P - reference.P).max())
            worst["q"] = max(worst["q"], np.abs(a.q - b.q).max())
            worst["v"] = max(worst["v"], np.abs(a.v - b.v).max())
            np.testing.assert_allclose(generated.trust, reference.trust, atol=1e-12)
            return backend.truth()[0]

    stack.estimator = Both()
    loop.run(backend, stack, rates, 2.5, loop.Recorder(lambda k, t, y: {}))
    print(worst)
    assert worst["x"] < 1e-12 and worst["P"] < 1e-14 and worst["q"] < 1e-12 and worst["v"] < 1e-12
    assert generated.ticks == reference.ticks == 2500


def test_a_simulated_robot_gets_the_simulated_calibration_and_a_real_one_the_wider_defaults():
    """MuJoCo and the twin put a robot exactly at its start and were fitted (`stacks.estimators`);
    a hand-placed real robot starts uncertain by 1 cm, with the wider creep and ρ_roll = h_c."""
    from safecoop.runtime.estimation import stance_foot_height
    from safecoop.runtime.stacks import estimators

    start = (0.3, -0.2, A1.start_height)
    simulated, real = (estimators.make("kf", None, 0, 0.001, start, "a1", simulated=s) for s in (True, False))
    h_c = stance_foot_height(A1)
    assert simulated.P[0, 0] == pytest.approx(estimators.SIMULATED_START_SIGMA ** 2)
    assert real.P[0, 0] == pytest.approx(KfNoise().initial_position ** 2) and KfNoise().initial_position == 0.01
    assert simulated.rolling_radius == pytest.approx(h_c - estimators.SIMULATED_ROLLING_TRIM) and real.rolling_radius == h_c
    assert simulated.noise.stance_foot == estimators.SIMULATED_STANCE_CREEP < real.noise.stance_foot
    assert simulated._generated.io.rolling_radius == simulated.rolling_radius  # what C rolls on
    with pytest.raises(TypeError):  # every caller says which it is
        estimators.make("kf", None, 0, 0.001, start, "a1")


@pytest.mark.parametrize("field, value", [("odometry_length", 0.0), ("odometry_length", float("inf")),
                                          ("odometry", -0.001), ("odometry", float("nan"))])
def test_an_odometry_noise_that_would_make_P_nan_is_refused(a1_library, field, value):
    """λ = ∞ (a pure scale error) would put 0 · ∞ = NaN into P every tick: refused, as are a
    negative or NaN σ_o."""
    with pytest.raises(ValueError, match=field):
        LegKalmanFilter(RobotTerms(a1_library), 0.001, np.zeros(3), KfNoise(**{field: value}))
