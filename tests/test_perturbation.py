"""Plant perturbations (`runtime/backends/perturbation.py`): each lands where it should in the
compiled model or the backend, and the default changes nothing, to the bit."""

import mujoco
import numpy as np
import pytest

from safecoop.models import robot as robot_models
from safecoop.models.world import BASE_PERIOD
from safecoop.runtime.backends import mujoco_scene as ms
from safecoop.runtime.backends.mujoco_backend import MujocoBackend, SensorNoise, standing_pd, standing_state
from safecoop.runtime.backends.perturbation import (PAYLOAD_BODY, CommandDelay, Perturbation, PerturbationError,
                                                    latency_ticks)

A1 = robot_models.load("a1")
BASES = ((0.0, 0.0, A1.start_height), (0.0, -1.0, A1.start_height))  # [m] the pair, 1 m apart
NOMINAL_TRUNK_MASS = 6.0  # [kg] the A1 URDF's trunk


def pair(perturbation: Perturbation = Perturbation(), **kw) -> ms.SceneSpec:
    return ms.SceneSpec(bases=BASES, rod_length=1.0, obstacles=((1.5, 0.7, 0.3),), perturbation=perturbation, **kw)


def single(perturbation: Perturbation = Perturbation()) -> ms.SceneSpec:
    return ms.SceneSpec(bases=((0.0, 0.0, 0.3),), perturbation=perturbation)


def model_arrays(m: mujoco.MjModel) -> dict:
    """Every numeric array of a compiled model, by name."""
    return {name: np.array(getattr(m, name)) for name in dir(m)
            if not name.startswith("_") and isinstance(getattr(m, name), np.ndarray)}


def standing_run(backend: MujocoBackend, ticks: int = 200) -> tuple:
    """The pair held up by joint PD (one trunk pushed midway): every read and the final state."""
    backend.set_state([standing_state(b[:2]) for b in BASES])
    reads = []
    for k in range(ticks):
        y = backend.read()
        reads.append(np.concatenate([np.concatenate([m.joint_q, m.joint_v, m.gyro, m.accelerometer,
                                                     m.quaternion_xyzw, m.foot_force]) for m in y]))
        backend.write([standing_pd(s) for s in backend.truth()])
        if k == ticks // 2:
            backend.apply_wrench(0, (20.0, 0.0, 0.0))  # [N]
        backend.step()
    return np.array(reads), backend.data.qpos.copy(), backend.data.qvel.copy()


# -- the model side -------------------------------------------------------------------------------
def test_payload_adds_exactly_its_mass_at_its_point_along_the_rod():
    s, kg = 0.25, 3.0  # [-] a quarter of the way from robot 0's mount, [kg]
    nominal, loaded = ms.build(pair()), ms.build(pair(Perturbation(payload_kg=kg, payload_offset=s)))
    assert loaded.body_mass.sum() - nominal.body_mass.sum() == pytest.approx(kg, abs=1e-12)
    body = loaded.body(PAYLOAD_BODY)
    assert loaded.body_mass[body.id] == kg
    assert loaded.body(loaded.body_parentid[body.id]).name == "rod"  # welded to the rod
    assert all(loaded.geom_contype[g] == 0 == loaded.geom_conaffinity[g]
               for g in range(loaded.ngeom) if loaded.geom_bodyid[g] == body.id)  # touches nothing
    data = mujoco.MjData(loaded)
    mujoco.mj_forward(loaded, data)
    mount0, mount1 = (np.array(base) + A1.rod_mount for base in BASES)  # [m] world, yaw 0
    np.testing.assert_allclose(data.xipos[body.id], (1 - s) * mount0 + s * mount1, atol=1e-12)
    assert PAYLOAD_BODY not in [nominal.body(b).name for b in range(nominal.nbody)]


def test_a_payload_needs_the_rod():
    with pytest.raises(PerturbationError, match="payload_kg.*rod"):
        ms.build(single(Perturbation(payload_kg=1.0)))


def test_trunk_mass_and_inertia_scale_per_robot():
    scale = (1.1, 0.8)
    nominal, scaled = ms.build(pair()), ms.build(pair(Perturbation(mass_scale=scale)))
    trunks = [nominal.body(f"r{r}_trunk").id for r in range(2)]
    for r, b in enumerate(trunks):
        assert nominal.body_mass[b] == NOMINAL_TRUNK_MASS
        assert scaled.body_mass[b] == pytest.approx(scale[r] * NOMINAL_TRUNK_MASS, rel=1e-15)
        np.testing.assert_allclose(scaled.body_inertia[b], scale[r] * nominal.body_inertia[b], rtol=1e-12)
    others = [b for b in range(nominal.nbody) if b not in trunks]
    np.testing.assert_array_equal(scaled.body_mass[others], nominal.body_mass[others])
    assert scaled.body_mass.sum() - nominal.body_mass.sum() == pytest.approx(
        sum(k - 1 for k in scale) * NOMINAL_TRUNK_MASS, abs=1e-12)


def test_com_offset_lands_in_the_trunk_body_ipos():
    offset = (0.01, -0.02, 0.005)  # [m] trunk frame
    nominal = ms.build(pair())
    moved = ms.build(pair(Perturbation(com_offset=(offset, (0.0, 0.0, 0.0)))))
    t0, t1 = nominal.body("r0_trunk").id, nominal.body("r1_trunk").id
    np.testing.assert_allclose(moved.body_ipos[t0] - nominal.body_ipos[t0], offset, atol=1e-15)
    np.testing.assert_array_equal(moved.body_ipos[t1], nominal.body_ipos[t1])
    np.testing.assert_array_equal(moved.body_inertia[t0], nominal.body_inertia[t0])  # about the COM: same
    assert moved.body_mass.sum() == nominal.body_mass.sum()


def test_friction_lands_in_every_geom_that_touches_the_ground():
    mu = 0.6  # [-]
    nominal, slippery = ms.build(pair()), ms.build(pair(Perturbation(friction=mu)))
    ground = nominal.geom("ground").id
    feet = [nominal.geom_bodyid[g] in {nominal.body(f"r{r}_{leg}_foot").id for r in range(2) for leg in
                                       robot_models.LEGS} for g in range(nominal.ngeom)]
    assert nominal.geom_friction[ground, 0] == ms.FOOT_FRICTION[0]
    assert all(nominal.geom_friction[g, 0] == ms.FOOT_FRICTION[0] for g in range(nominal.ngeom) if feet[g])
    touching = [g for g in range(nominal.ngeom)
                if nominal.geom_contype[g] & nominal.geom_conaffinity[ground]
                or nominal.geom_conaffinity[g] & nominal.geom_contype[ground]]
    assert ground in touching and sum(feet) == 8 and all(f in touching for f, is_foot in
                                                         zip(range(nominal.ngeom), feet) if is_foot)
    np.testing.assert_array_equal(slippery.geom_friction[touching, 0], mu)
    np.testing.assert_array_equal(slippery.geom_friction[:, 1:], nominal.geom_friction[:, 1:])  # torsion, rolling
    untouched = [g for g in range(nominal.ngeom) if g not in touching]  # rod, obstacles
    assert untouched
    np.testing.assert_array_equal(slippery.geom_friction[untouched], nominal.geom_friction[untouched])
    # and the contacts MuJoCo makes (the larger of the two geoms' friction) slide with μ
    backend = MujocoBackend(slippery, SensorNoise.none())
    backend.set_state([standing_state(b[:2]) for b in BASES])
    for _ in range(50):
        backend.write([standing_pd(s) for s in backend.truth()])
        backend.step()
    contacts = backend.data.contact[:backend.data.ncon]
    assert backend.data.ncon >= 8 and np.all(contacts.friction[:, 0] == mu)


# -- the torque side ------------------------------------------------------------------------------
def test_motor_strength_scales_the_produced_torque_after_the_clamp():
    strength = (0.9, 1.2)  # robot 0 weak, robot 1 strong
    backend = MujocoBackend.from_scene(pair(Perturbation(motor_strength=strength)), SensorNoise.none())
    tau = np.linspace(-40.0, 40.0, 12)  # [N m], the ends beyond the A1's 33.5
    clamped = np.clip(tau, -A1.torque_limits[0], A1.torque_limits[0])
    for write in (backend.write, backend.write_reference):
        backend.data.qfrc_actuator[:] = 0.0
        write([tau, tau])
        mujoco.mj_forward(backend.model, backend.data)
        for r, k in enumerate(strength):
            np.testing.assert_array_equal(backend.data.ctrl[backend._ctrl[r]], clamped)  # the command
            np.testing.assert_allclose(backend.data.qfrc_actuator[backend._joint_v[r]], k * clamped, rtol=1e-15)
    assert backend.data.qfrc_actuator[backend._joint_v[1]].max() > A1.torque_limits[0]  # strong: not capped
    m = backend.model  # the joints' own actuator-force limit (from the URDF's effort) moves with the motor
    for r, k in enumerate(strength):
        limits = m.jnt_actfrcrange[[m.joint(f"r{r}_{name}").id for name in robot_models.JOINTS]]
        np.testing.assert_allclose(limits, k * np.array(A1.torque_limits)[:, None] * [-1, 1], rtol=1e-15)


def test_latency_rounds_to_whole_ticks():
    dt = BASE_PERIOD
    assert [latency_ticks(x, dt) for x in (0.0, 0.0004, 0.0006, 0.003, 0.0024, 0.0026, 0.02)] == [0, 0, 1, 3, 2, 3, 20]
    assert MujocoBackend.from_scene(single(Perturbation(latency_s=0.005))).latency_ticks == 5


@pytest.mark.parametrize("latency_s, ticks", [(0.0, 0), (0.001, 1), (0.007, 7)])
def test_latency_delays_a_torque_step_by_exactly_its_ticks(latency_s, ticks):
    """τ0 from tick 0, τ1 from tick `change`, no writes after `last_write`: the motors produce τ0
    (the first command, also before it has come through) up to tick change + L, τ1 from then on,
    and hold it when nobody writes."""
    tau0, tau1 = np.full(12, 2.0), np.full(12, 7.0)  # [N m]
    change, last_write, n = 5, 9, 30  # [ticks]
    for method in ("write", "write_reference"):
        backend = MujocoBackend.from_scene(single(Perturbation(latency_s=latency_s)), SensorNoise.none())
        backend.set_state([standing_state()])  # (mj_forward: the first mj_step2 needs its mass matrix)
        write = getattr(backend, method)
        applied = []
        for k in range(n):
            if k <= last_write:
                write([tau0 if k < change else tau1])
            backend.step()
            applied.append(backend.data.actuator_force[backend._ctrl[0]].copy())  # what acted in tick k
        first = int(np.argmax([a[0] == tau1[0] for a in applied]))
        assert first == change + ticks, method
        np.testing.assert_array_equal(applied[:first], [tau0] * first)
        np.testing.assert_array_equal(applied[first:], [tau1] * (n - first))


def test_command_delay_replaces_within_a_tick_and_holds_without_writes():
    fifo = CommandDelay(2, 1)
    assert fifo.tick() is None  # nothing pushed yet
    assert fifo.push([1.0])[0] == 1.0  # the first command fills the pipe
    assert fifo.push([2.0])[0] == 1.0  # same tick: replaces 1 (never comes out)
    out = []
    for _ in range(4):
        out.append(fifo.tick()[0])
    assert out == [1.0, 2.0, 2.0, 2.0]


# -- the default ----------------------------------------------------------------------------------
NEUTRAL = Perturbation(payload_kg=0.0, mass_scale=(1.0, 1.0), com_offset=((0.0, 0.0, 0.0),) * 2,
                       friction=ms.FOOT_FRICTION[0], motor_strength=(1.0, 1.0), latency_s=0.0)


def test_the_default_perturbation_changes_nothing():
    """The default, and every field set to its neutral value (all apply code run), give the same
    compiled model and the same backend outputs, to the bit; a 1 ppm heavier trunk does not
    (the comparison can see a change)."""
    default = ms.build(pair())
    assert ms.SceneSpec(bases=BASES).perturbation == Perturbation()
    assert default.body_mass.sum() == pytest.approx(2 * 13.741 + ms.ROD_MASS, abs=1e-6)
    assert np.all(default.actuator_gainprm[:, 0] == 1.0)
    arrays, neutral = model_arrays(default), model_arrays(ms.build(pair(NEUTRAL)))
    assert arrays.keys() == neutral.keys()
    for name in arrays:
        np.testing.assert_array_equal(neutral[name], arrays[name], err_msg=name)
    runs = [standing_run(MujocoBackend.from_scene(pair(p), SensorNoise(seed=3)))
            for p in (Perturbation(), NEUTRAL, Perturbation(mass_scale=(1.0 + 1e-6, 1.0)))]
    for a, b in zip(runs[0], runs[1]):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(runs[0][1], runs[2][1])


def test_default_per_robot_fields_fit_any_scene_and_perturbed_ones_must_match():
    ms.build(single())  # (1.0, 1.0) etc. are neutral: fine for one robot
    with pytest.raises(PerturbationError, match=r"mass_scale has 2 entries.*1 robots"):
        ms.build(single(Perturbation(mass_scale=(1.1, 1.0))))
    assert ms.build(single(Perturbation(motor_strength=(0.5,)))).actuator_gainprm[0, 0] == 0.5


@pytest.mark.parametrize("field, value, allowed", [
    ("payload_kg", -1.0, "≥ 0"), ("payload_kg", float("nan"), "finite"),
    ("payload_offset", 1.5, r"\[0, 1\]"), ("payload_offset", -0.1, r"\[0, 1\]"),
    ("mass_scale", (1.0, 0.0), "> 0"), ("mass_scale", (1.0, float("inf")), "finite"),
    ("mass_scale", 1.1, "one entry per robot"),
    ("com_offset", ((0.0, 0.0), (0.0, 0.0, 0.0)), r"\(x, y, z\)"),
    ("com_offset", ((0.0, 0.0, float("nan")), (0.0, 0.0, 0.0)), "finite"),
    ("friction", 0.0, "> 0"), ("friction", -0.5, "> 0"),
    ("motor_strength", (1.0, -0.9), "> 0"), ("latency_s", -0.001, "≥ 0"), ("latency_s", float("inf"), "finite"),
])
def test_bad_fields_are_refused_by_name_value_and_what_is_allowed(field, value, allowed):
    with pytest.raises(ValueError, match=rf"Perturbation\.{field}.*{allowed}"):
        Perturbation(**{field: value})
