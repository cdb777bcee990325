"""Swing feet, sensed contact and late feet (`runtime.locomotion`), and the foothold lean."""

import numpy as np
import pytest

from safecoop.models import robot as robot_models
from safecoop.runtime import disturbance
from safecoop.runtime.gait import Gait
from safecoop.runtime.locomotion import TOUCH_FORCE, TOUCHDOWN_VELOCITY, Legs, bezier_swing

NOMINAL = np.array([[0.18, 0.13, -0.26], [0.18, -0.13, -0.26], [-0.18, 0.13, -0.26], [-0.18, -0.13, -0.26]])


def test_swing_starts_at_rest_and_arrives_moving_down_at_the_touchdown_velocity():
    p0, p1, T = np.array([0.0, 0.0, 0.02]), np.array([0.1, 0.05, 0.02]), 0.15
    pos, vel, acc = bezier_swing(p0, p1, 0.0, T)
    np.testing.assert_allclose(pos, p0)
    np.testing.assert_allclose(vel, 0.0, atol=1e-12)
    pos, vel, _ = bezier_swing(p0, p1, 1.0, T)
    np.testing.assert_allclose(pos, p1)
    np.testing.assert_allclose(vel, [0.0, 0.0, -TOUCHDOWN_VELOCITY], atol=1e-12)
    # velocity and acceleration are the derivatives of the position (central differences)
    h = 1e-6
    for s in (0.1, 0.37, 0.8):
        pp, vp, _ = bezier_swing(p0, p1, s + h, T)
        pm, vm, _ = bezier_swing(p0, p1, s - h, T)
        _, v, a = bezier_swing(p0, p1, s, T)
        np.testing.assert_allclose((pp - pm) / (2 * h * T), v, atol=1e-6)
        np.testing.assert_allclose((vp - vm) / (2 * h * T), a, atol=1e-4)


def _step(legs, t, force):
    contact = legs.sense(t, force)
    feet = np.array([[0.18, 0.13, 0.05], [0.18, -0.13, 0.05], [-0.18, 0.13, 0.05], [-0.18, -0.13, 0.05]])
    legs.update(t, feet, np.zeros(3), np.zeros(3), np.zeros(3), 0.0, np.zeros(3))
    return contact


def test_a_scheduled_foot_carries_load_only_from_its_first_touch_until_lift_off():
    gait = Gait()
    legs = Legs(gait, NOMINAL)
    dt = 0.001
    t_land = gait.period  # FL's (offset 0) next touchdown after its swing in the first period
    for k in range(int(round(t_land / dt))):
        _step(legs, k * dt, np.zeros(4))
    air = np.zeros(4)
    contact = _step(legs, t_land, air)
    assert gait.contact(t_land)[0] == 1 and contact[0] == 0 and legs.late[0]
    # a late foot carries nothing in the MPC's first step, and keeps descending at v_td
    _, contacts = legs.horizon(t_land, 0.005, 6, np.zeros((4, 3)))
    assert contacts[0, 0] == 0 and contacts[1, 0] == 1
    later = t_land + 0.01
    _step(legs, later, air)
    pos, vel, _ = legs.swing_targets(later)
    assert vel[0, 2] == -TOUCHDOWN_VELOCITY
    assert pos[0, 2] == pytest.approx(robot_models.load("a1").foot_radius - TOUCHDOWN_VELOCITY * 0.01, abs=1e-9)
    touched = np.array([TOUCH_FORCE + 1, 0.0, 0.0, 0.0])
    assert _step(legs, later + dt, touched)[0] == 1 and not legs.late[0]
    assert _step(legs, later + 2 * dt, air)[0] == 1  # latched while scheduled
    lift = t_land + gait.stance_time
    assert _step(legs, lift, touched)[0] == 0  # lift-off ends it, whatever the sensor says


def test_without_force_sensors_the_schedule_is_the_contact():
    gait = Gait()
    legs = Legs(gait, NOMINAL)
    for t in np.arange(0.0, 0.6, 0.001):
        np.testing.assert_array_equal(_step(legs, t, None), gait.contact(t))
    assert not legs.late.any()


def test_the_observer_reads_a_constant_push_from_the_accelerometer():
    """A trunk held still (rolled 10° and yawed 30°) by its feet against a 40 N push: the feet
    push back (−40 N) and carry the weight, the accelerometer reads g in the trunk frame. The
    observer converges to the push with its time constant (5 τ: within 1 %), world frame."""
    mass, dt, g = 12.45, 0.001, 9.81
    obs = disturbance.ExternalForceObserver(mass, dt, 0.3, g)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    cr, sr = np.cos(np.radians(10)), np.sin(np.radians(10))
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    push = np.array([0.0, 40.0, 0.0])
    feet = np.zeros(12)
    feet[2::3] = mass * g / 4
    feet[1::3] = -push[1] / 4
    for _ in range(int(5 * disturbance.TAU / dt)):
        force = obs.update(R.T @ np.array([0.0, 0.0, g]), R, feet)
    np.testing.assert_allclose(force, push, atol=0.01 * 40)
    np.testing.assert_allclose(obs.lean(), disturbance.lean(force, 0.3, mass, g))


def test_footholds_shift_by_the_lean():
    gait, legs = Gait(), Legs(Gait(), NOMINAL)
    legs.sense(0.1, None)
    args = (0.1, NOMINAL + [0, 0, 0.3], np.zeros(3), np.zeros(3), np.zeros(3), 0.0, np.zeros(3))
    legs.update(*args)
    plain = legs.footholds.copy()
    legs.update(*args, lean=np.array([0.03, -0.02, 0.0]))
    np.testing.assert_allclose(legs.footholds - plain, np.tile([0.03, -0.02, 0.0], (4, 1)), atol=1e-12)
    np.testing.assert_allclose(legs.footholds[:, 2], robot_models.load("a1").foot_radius)  # on the ground at stance height
    assert gait.footholds(0.1, np.zeros(3), np.zeros(3), np.zeros(3), 0.0, NOMINAL)[:, 2].max() == 0.0


def test_the_lean_puts_the_ground_force_through_the_com_beyond_the_dead_band():
    mass, g, h = 12.45, 9.81, 0.3
    assert not disturbance.lean(np.array([disturbance.DEADBAND * 0.9, 0.0, 50.0]), h, mass, g).any()
    F = np.array([30.0, 40.0, 0.0])  # |F| = 50 N
    lean = disturbance.lean(F, h, mass, g)
    assert np.linalg.norm(lean) == pytest.approx((50.0 - disturbance.DEADBAND) * h / (mass * g))
    np.testing.assert_allclose(lean[:2] / np.linalg.norm(lean), F[:2] / 50.0)  # downwind of the push
    assert np.linalg.norm(disturbance.lean(np.array([0.0, 1000.0, 0.0]), h, mass, g)) == pytest.approx(disturbance.LEAN_MAX)


@pytest.mark.parametrize("sensed", [True, False])
def test_generated_legs_equal_the_numpy_reference(sensed):
    """Every method of the generated Legs against the numpy one along 3 s of random inputs:
    noisy foot forces (late feet, early touches), a moving, turning, pushed COM."""
    from safecoop.runtime.library import load_robot_library

    gait, rng = Gait(), np.random.default_rng(7)
    ref = Legs(gait, NOMINAL)
    gen = Legs(gait, NOMINAL, library=load_robot_library("a1"))
    worst, late_seen = 0.0, 0
    for k in range(3000):
        t = 0.001 * k
        force = (rng.choice([0.0, TOUCH_FORCE - 1, TOUCH_FORCE + 1, 80.0], size=4, p=[0.45, 0.45, 0.05, 0.05])
                 if sensed else None)
        feet = rng.normal(0, 0.2, (4, 3))
        com, vel, v_ref = rng.normal(0, 0.5, 3), rng.normal(0, 0.3, 3), rng.normal(0, 0.3, 3)
        yaw, err, lean = rng.uniform(-3, 3), rng.normal(0, 0.05, 3), rng.normal(0, 0.02, 3)
        c_ref, c_gen = ref.sense(t, force), gen.sense(t, force)
        np.testing.assert_array_equal(c_gen, c_ref)
        np.testing.assert_array_equal(np.asarray(gen.late, bool), ref.late)
        late_seen += int(ref.late.any())
        ref.update(t, feet, com, vel, v_ref, yaw, err, lean)
        gen.update(t, feet, com, vel, v_ref, yaw, err, lean)
        worst = max(worst, np.abs(gen.footholds - ref.footholds).max())
        for a, b in zip(gen.swing_targets(t), ref.swing_targets(t)):
            worst = max(worst, np.abs(a - b).max())
        if k % 5 == 0:
            (f_gen, c_gen_h), (f_ref, c_ref_h) = gen.horizon(t, 0.005, 6, feet), ref.horizon(t, 0.005, 6, feet)
            np.testing.assert_array_equal(c_gen_h, c_ref_h)
            worst = max(worst, np.abs(f_gen - f_ref).max())
    assert worst <= 1e-12, worst
    assert late_seen > 100 if sensed else late_seen == 0
