"""The team's 1 kHz tick in C (`stacks/team_tick.c`) against the Python reference
(`TeamStack(generated_tick=False)`), and the MuJoCo backend's C gather and scatter
(`backends/mujoco_io.c`) against its numpy reference.

Both stacks see the same measurements of one MuJoCo run, driven by the C stack's torques, so
they agree only if every estimate, reference, MPC input and whole-body QP does."""

from dataclasses import replace

import numpy as np
import pytest

from safecoop.models import robot as robot_models
from safecoop.models import scenario as scenarios
from safecoop.runtime.backends import mujoco_scene
from safecoop.runtime.backends.mujoco_backend import MujocoBackend, SensorNoise, standing_state
from safecoop.runtime.formation_planner import FormationPlanner
from safecoop.runtime.loop import Rates
from safecoop.runtime.planner import Planner
from safecoop.runtime.stacks import estimators
from safecoop.runtime.stacks.team import TeamStack


def _scene(starts, robots, rods, obstacles=(), noise=SensorNoise()):
    """A MuJoCo scene of `robots` standing at `starts` on `rods` ((i, j, length [m]), ...)."""
    team = [robot_models.load(r) for r in robots]
    bases = [(*p, r.start_height) for p, r in zip(starts, team)]
    scene = mujoco_scene.SceneSpec(bases=tuple(bases), obstacles=obstacles, robots=robots,
                                   rod_mounts=tuple(map(tuple, robot_models.rod_mounts(team))), rods=tuple(rods))
    backend = MujocoBackend.from_scene(scene, noise)
    backend.set_state([standing_state(p, robot=r) for p, r in zip(starts, team)])
    return backend, bases


def _paper4(robots=("a1", "a1"), obstacles=True):
    """paper-4's pair standing at its starts: (scenario, rates, backend, bases)."""
    s = scenarios.load("paper-4")
    starts = [(s.starts[0], s.starts[1]), (s.starts[2], s.starts[3])]
    backend, bases = _scene(starts, robots, [(0, 1, s.rod_length)],
                            tuple((*o.center, o.radius) for o in s.obstacles) if obstacles else ())
    return s, Rates.for_scenario(s), backend, bases


def _lockstep(backend, make_stack, ticks):
    """Run the C stack in MuJoCo and the reference beside it on the same measurements;
    the largest torque difference [N m] and both stacks."""
    c_stack, reference = make_stack(True), make_stack(False)
    assert c_stack._tick is not None and reference._tick is None
    worst = 0.0
    for k in range(ticks):
        t = k * backend.dt
        y = backend.read()
        tau = c_stack.step(k, t, y)
        tau_ref = reference.step(k, t, y)
        worst = max(worst, max(float(np.abs(a - b).max()) for a, b in zip(tau, tau_ref)))
        backend.write(tau)
        backend.step()
    return worst, c_stack, reference


def _compare(c_stack, reference):
    assert c_stack.wbc_status == reference.wbc_status
    assert [w.ticks for w in c_stack.wbc] == [w.ticks for w in reference.wbc]
    assert [e.ticks for e in c_stack.estimators] == [e.ticks for e in reference.estimators]
    for name in ("mounts", "u", "phi", "_f_des", "_lam"):
        np.testing.assert_allclose(getattr(c_stack, name), getattr(reference, name), rtol=0, atol=1e-9,
                                   err_msg=name)
    for a, b in zip(c_stack.states, reference.states):
        np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.v, b.v, rtol=0, atol=1e-11)


@pytest.mark.parametrize("robots", [("a1", "a1"), ("a1", "go1")])
def test_the_c_tick_gives_the_reference_torques_on_the_pair(robots):
    s, rates, backend, bases = _paper4(robots)

    def make(generated):
        ests = [estimators.make("kf", backend, i, rates.dt, bases[i], robots[i], simulated=True) for i in range(2)]
        return TeamStack(Planner(s), ests, rates, robots=robots, generated_tick=generated)

    worst, c_stack, reference = _lockstep(backend, make, 1200)  # 240 planner and MPC ticks, a trot
    assert worst < 1e-9
    _compare(c_stack, reference)
    assert c_stack.mpc.failures == 0 and all(w.failures == 0 for w in c_stack.wbc)
    assert np.abs(c_stack.u).max() > 0.05  # the pair walks: the comparison covers a moving plan


def test_feet_beyond_the_floors_lowest_friction_leave_the_filter_in_c_as_in_the_reference():
    """With the floor's lowest friction below what the controllers assume, a foot whose last
    ground force leaned beyond it is not a contact for the filter (`estimation.within_friction`),
    in C as in Python. At μ_min = 0.05 a trot's own forces lean past it, so the rule acts here."""
    s, rates, backend, bases = _paper4()
    s = replace(s, ground_friction_min=0.05)
    dropped = {True: 0, False: 0}  # sensed contacts the filter was not given, C and reference

    def make(generated):
        ests = [estimators.make("kf", backend, i, rates.dt, bases[i], "a1", simulated=True) for i in range(2)]
        stack = TeamStack(Planner(s), ests, rates, generated_tick=generated)
        step = stack.step

        def counted(k, t, y):  # what each filter's update read as its contacts (its inputs 34–37)
            out = step(k, t, y)
            dropped[generated] += sum(int((legs.contact - e._generated._inputs[34:38]).sum())
                                      for legs, e in zip(stack.legs, stack.estimators))
            return out
        stack.step = counted
        return stack

    worst, c_stack, reference = _lockstep(backend, make, 600)
    assert worst < 1e-9
    _compare(c_stack, reference)
    assert dropped[True] == dropped[False] > 100


def test_within_friction_keeps_the_feet_inside_the_floors_cone():
    from safecoop.runtime.estimation import within_friction

    contact = np.array([1.0, 1.0, 0.0, 1.0])
    forces = np.array([[30.0, 40.0, 100.0], [30.0, 40.0, 99.0], [0.0, 0.0, 0.0], [0.0, 0.0, 50.0]]).ravel()
    np.testing.assert_array_equal(within_friction(contact, forces, 0.5), [1.0, 0.0, 0.0, 1.0])  # |f_xy| = 50
    odd = np.array([[np.nan, 0.0, 100.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 1.0, -5.0]]).ravel()
    np.testing.assert_array_equal(within_friction(np.ones(4), odd, 0.5), [0.0, 0.0, 1.0, 0.0])  # NaN, f_z ≤ 0
    for off in (None, 0.0):
        assert within_friction(contact, forces, off) is contact


def test_standing_at_rest_in_c_is_the_reference_and_stops_the_filters_drift():
    """A pair asked to stay where it is stands after the rest policy's hold, at a trot
    boundary, in C as in Python; standing, every foot is down and loaded and the estimate
    stays put (the zero-velocity update), and neither filter's covariance grows."""
    s, rates, backend, bases = _paper4(obstacles=False)
    s = replace(s, goals=s.starts.copy())  # nothing to do: stand

    def make(generated):
        ests = [estimators.make("kf", backend, i, rates.dt, bases[i], "a1", simulated=True) for i in range(2)]
        return TeamStack(Planner(s), ests, rates, generated_tick=generated)

    worst, c_stack, reference = _lockstep(backend, make, 1300)
    assert worst < 1e-9
    _compare(c_stack, reference)
    assert c_stack.standing and reference.standing and c_stack.rest_switches == 1  # at 1.05 s
    assert all(legs.contact.all() for legs in c_stack.legs)
    before = [(e.position, e.P[0, 0]) for e in c_stack.estimators]
    truth_before = [backend.data.xpos[b].copy() for b in backend._trunk]
    for k in range(1300, 3300):  # two more seconds, standing
        y = backend.read()
        backend.write(c_stack.step(k, k * backend.dt, y))
        backend.step()
    assert c_stack.standing and np.abs(c_stack.u).max() == 0.0
    for (p0, var0), e, b, x0 in zip(before, c_stack.estimators, backend._trunk, truth_before):
        moved_est, moved_true = e.position - p0, backend.data.xpos[b] - x0
        assert np.linalg.norm((moved_est - moved_true)[:2]) < 5e-4  # [m] in 2 s
        assert e.P[0, 0] < var0 * 1.01  # trotting, it grew ≈ 3 %/s here


def _recording_mpc_inputs(stack) -> list:
    """Every (x0, R_op, feet, contacts, x_des) `stack` hands its MPC, copied."""
    inputs, solve = [], stack.mpc.solve

    def recorded(*args):
        inputs.append([np.array(a, copy=True) for a in args])
        return solve(*args)

    stack.mpc.solve = recorded
    return inputs


def test_the_c_tick_gives_the_reference_mpc_inputs_and_torques_on_a_chain_of_three():
    """N robots: the MPC is PIQP's, which stops at its tolerance, so inputs equal to round-off
    (x0 to ~1e-17 m) give forces equal to ~1e-6 N; the inputs are held to round-off."""
    from safecoop.models import formation as formations

    f = formations.load("chain-3")
    rates = Rates.for_scenario(f)
    robots = ("a1",) * 3
    backend, bases = _scene([tuple(p) for p in f.starts], robots, [(*rod.agents, rod.length) for rod in f.rods])
    recorded = []

    def make(generated):
        ests = [estimators.make("kf", backend, i, rates.dt, bases[i], robots[i], simulated=True) for i in range(3)]
        stack = TeamStack(FormationPlanner(f), ests, rates, robots=robots, generated_tick=generated)
        recorded.append(_recording_mpc_inputs(stack))
        return stack

    worst, c_stack, reference = _lockstep(backend, make, 300)
    assert len(recorded[0]) == len(recorded[1]) == 60
    for c_inputs, ref_inputs in zip(*recorded):
        for a, b in zip(c_inputs, ref_inputs):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    assert worst < 1e-4
    assert c_stack.wbc_status == reference.wbc_status
    np.testing.assert_allclose(c_stack._f_des, reference._f_des, rtol=0, atol=1e-4)


def test_the_scenarios_floor_friction_reaches_the_mpc_and_every_whole_body_qp():
    s, rates, backend, bases = _paper4(obstacles=False)
    ests = [estimators.make("kf", backend, i, rates.dt, bases[i], "a1", simulated=True) for i in range(2)]
    stack = TeamStack(Planner(replace(s, ground_friction=0.45)), ests, rates)
    assert stack.mpc.mu == 0.45 and stack.mpc._tick.io.mu == 0.45
    assert [w.gains.mu for w in stack.wbc] == [0.45, 0.45] and [w._tick.io.mu for w in stack.wbc] == [0.45, 0.45]


def test_the_truth_estimator_runs_the_reference_path():
    s, rates, backend, bases = _paper4(obstacles=False)
    ests = [estimators.make("truth", backend, i, rates.dt, bases[i], simulated=True) for i in range(2)]
    assert TeamStack(Planner(s), ests, rates)._tick is None


@pytest.mark.parametrize("n, noise", [(2, SensorNoise()), (2, SensorNoise.none()), (4, SensorNoise())])
def test_the_c_gather_and_scatter_equal_numpy_to_the_bit(n, noise):
    """Four robots: the white noise (148 values) is past numpy's small-array cache, where a
    temporary handed to C would be freed and overwritten."""
    starts = [(float(i), 0.0) for i in range(n)]
    robots, rods = ("a1",) * n, [(i, i + 1, 1.0) for i in range(n - 1)]
    c, _ = _scene(starts, robots, rods, noise=noise)
    numpy_path, _ = _scene(starts, robots, rods, noise=noise)
    rng = np.random.default_rng(1)
    for _ in range(200):
        for m, r in zip(c.read(), numpy_path.read_reference()):
            for field in ("joint_q", "joint_v", "gyro", "accelerometer", "quaternion_xyzw", "foot_force"):
                assert np.array_equal(getattr(m, field), getattr(r, field)), field
        tau = [rng.normal(0.0, 40.0, 12) for _ in range(n)]  # beyond the limits: clipped alike
        c.write(tau)
        numpy_path.write_reference(tau)
        assert np.array_equal(c.data.ctrl, numpy_path.data.ctrl)
        c.step()
        numpy_path.step()
    assert np.abs(c.data.ctrl).max() < 40.0  # some were clipped
    before = c.data.ctrl.copy()
    with pytest.raises(ValueError, match="robot 1: torques must be 12 finite numbers"):
        c.write([np.zeros(12), np.full(12, np.nan)] + [np.zeros(12)] * (n - 2))
    assert np.array_equal(c.data.ctrl, before)  # nothing written


def test_the_c_tick_follows_the_robots_clocks_like_the_reference():
    """The A1s' own states (`A1Measurement`): each carries its robot's µs clock and no foot
    forces (contact from the schedule). A state seen twice (the link's last one again), a lost
    one (the filter integrates 2 ms) and robot 1's clock wrapping at 2³²: the C tick's
    `skip_update` and its no-force path against the reference's, and each update's interval
    against the clocks."""
    from safecoop.runtime.backends.a1_udp import A1Measurement

    s, rates, backend, bases = _paper4()
    clocks, last, expected_dt = [0, 2**32 - 300_000], [None, None], [None, None]

    def as_a1(k, measurements):
        out = []
        for r, m in enumerate(measurements):
            if k % 7 == 3 and last[r] is not None:  # the same state again
                out.append(last[r])
                continue
            step = 2000 if k % 13 == 5 else 1000
            clocks[r] = (clocks[r] + step) % 2**32
            expected_dt[r] = step * 1e-6
            fields = {f: getattr(m, f) for f in ("joint_q", "joint_v", "gyro", "accelerometer", "quaternion_xyzw")}
            last[r] = A1Measurement(**fields, foot_force=None, tick=clocks[r])
            out.append(last[r])
        return out

    c_stack, reference = (TeamStack(Planner(s), [estimators.make("kf", backend, i, rates.dt, bases[i], simulated=True) for i in range(2)],
                                    rates, generated_tick=g) for g in (True, False))
    assert c_stack._tick is not None
    worst, intervals = 0.0, set()
    for k in range(600):
        expected_dt[:] = [None, None]
        y = as_a1(k, backend.read())
        tau, tau_ref = c_stack.step(k, k * backend.dt, y), reference.step(k, k * backend.dt, y)
        worst = max(worst, max(float(np.abs(a - b).max()) for a, b in zip(tau, tau_ref)))
        for e, dt in zip(c_stack.estimators, expected_dt):
            if dt is not None and k > 0:
                assert e._generated.io.dt == pytest.approx(dt, abs=1e-12), k
                intervals.add(round(dt, 6))
        backend.write(tau)
        backend.step()
    assert clocks[1] < 300_000 and intervals == {0.001, 0.002}  # wrapped; lost states seen
    ticks = [e.ticks for e in c_stack.estimators]
    assert ticks == [e.ticks for e in reference.estimators] and 480 < ticks[0] < 530  # 1 in 7 skipped
    assert worst < 1e-9
    _compare(c_stack, reference)


def test_a_failed_filter_update_in_the_c_tick_names_its_robot():
    """A covariance gone NaN makes the update fail in both paths: the reference's LAPACK
    factorization, the C tick's scalar updates (its code −(1 + 2i) becomes the robot's error)."""
    s, rates, backend, bases = _paper4(obstacles=False)
    for generated, match in ((True, "robot 1: the generated Kalman update failed"), (False, "Kalman update")):
        stack = TeamStack(Planner(s), [estimators.make("kf", backend, i, rates.dt, bases[i], simulated=True) for i in range(2)],
                          rates, generated_tick=generated)
        y = backend.read()
        stack.step(0, 0.0, y)
        stack.estimators[1].P[:] = np.nan
        with pytest.raises(np.linalg.LinAlgError, match=match):
            stack.step(1, backend.dt, y)


def test_a_nan_force_estimate_fails_the_whole_body_qp_in_both_paths():
    """A NaN external-force estimate leans the footholds NaN in C as in Python, so robot 0's
    whole-body QP fails alike (and resends its last torques) rather than walking on a zero lean."""
    s, rates, backend, bases = _paper4(obstacles=False)
    outcomes, y = [], backend.read()
    for generated in (True, False):
        stack = TeamStack(Planner(s), [estimators.make("kf", backend, i, rates.dt, bases[i], simulated=True) for i in range(2)],
                          rates, generated_tick=generated)
        good = stack.step(0, 0.0, y)
        stack.observers[0].force[:] = np.nan
        tau = stack.step(1, backend.dt, y)
        outcomes.append((list(stack.wbc_status), [w.failures for w in stack.wbc], good, tau))
    (status, failures, good, tau), (status_ref, failures_ref, _, tau_ref) = outcomes
    assert status == status_ref and failures == failures_ref == [1, 0] and status[0] != "solved"
    np.testing.assert_array_equal(tau[0], good[0])  # the last good torques again
    np.testing.assert_allclose(tau[1], tau_ref[1], atol=1e-9)
