"""The whole-body QP's dynamics are the simulator's: what it plans is what MuJoCo does."""

import dataclasses

import mujoco
import pytest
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


def _recorded_trot(robot: str, seconds: float = 1.5):
    """(q, v, contact, targets) of every WBC tick of a 0.3 m/s trot (truth-fed controller)."""
    from safecoop.runtime import loop, walk
    from safecoop.runtime.stacks.estimators import TruthEstimator
    from safecoop.runtime.stacks.single import SingleRobotStack

    model = robot_models.load(robot)
    backend = MujocoBackend.from_scene(ms.SceneSpec(bases=((0.0, 0.0, model.start_height),), robots=(robot,)))
    backend.set_state([standing_state(robot=model)])
    rates = loop.Rates(loop.BASE_RATE_HZ, mpc_hz=loop.MPC_RATE_HZ, record_hz=loop.BASE_RATE_HZ)
    stack = SingleRobotStack(TruthEstimator(backend, 0), rates, robot=robot,
                             command=lambda t: walk.Command(vx=0.3) if t >= 0.5 else walk.Command())
    ticks = []
    loop.run(backend, stack, rates, seconds, loop.Recorder(
        lambda k, t, y: ticks.append((stack.state.q.copy(), stack.state.v.copy(), *stack.last_inputs)) or {}))
    return ticks[300:]


@pytest.mark.parametrize("robot", ["a1", "go2"])
def test_the_generated_tick_is_the_numpy_daqp_qp(robot, rng):
    """On a recorded trot (stance changes, swing feet, the MPC's forces), with and without a
    known external force on the trunk, with the terms evaluated in C or given: the generated C
    tick's torques, forces and v̇ are the numpy + DAQP path's (the reference) to 1e-9."""
    from safecoop.runtime.wbc import WbcGains

    model = robot_models.load(robot)
    library = load_robot_library(robot)
    generated = WholeBodyController(RobotTerms(library), robot=model)
    reference = WholeBodyController(RobotTerms(library), WbcGains(solver="daqp"), robot=model)
    assert generated._tick is not None and reference._tick is None
    worst = {"tau": 0.0, "forces": 0.0, "vdot": 0.0}
    for k, (q, v, contact, targets) in enumerate(_recorded_trot(robot)[::3]):
        if k % 2:  # the pair's case: the rod's planned force at the mount
            targets = dataclasses.replace(targets, external_force=rng.normal(0, 30, 3),
                                          external_point=np.array(model.rod_mount))
        if k % 3 == 0:  # the stacks' way: the terms evaluated already (the tick reads them)
            generated.terms(q, v)
            a = generated.solve(q, v, contact, targets, evaluated=True)
        else:
            a = generated.solve(q, v, contact, targets)
        b = reference.solve(q, v, contact, targets)
        assert a.status == b.status == "solved", (a.status, b.status)
        for key in worst:
            worst[key] = max(worst[key], float(np.abs(getattr(a, key) - getattr(b, key)).max()))
    print(robot, worst)
    assert worst["tau"] < 1e-9 and worst["forces"] < 1e-8 and worst["vdot"] < 1e-8


def test_a_non_finite_target_is_refused_and_the_last_torques_resent():
    """A NaN in the COM target (a broken upstream layer): the generated tick refuses it, as the
    reference path does, and the controller resends its last good torques."""
    from safecoop.runtime.wbc import WbcGains

    library = load_robot_library("a1")
    q, v, contact, targets = _recorded_trot("a1", 0.7)[0]
    broken = dataclasses.replace(targets, c=np.array([np.nan, 0.0, 0.26]))
    for solver in ("generated", "daqp"):
        wbc = WholeBodyController(RobotTerms(library), WbcGains(solver=solver))
        good = wbc.solve(q, v, contact, targets)
        assert good.status == "solved"
        result = wbc.solve(q, v, contact, broken)
        assert result.status != "solved" and result.forces is None, (solver, result.status)
        np.testing.assert_array_equal(result.tau, good.tau)
        assert wbc.failures == 1 and np.all(np.isfinite(result.tau))


@pytest.mark.parametrize("theta", [None, 0.7])
def test_the_generated_tick_is_the_numpy_daqp_qp_with_the_friction_pyramid_active(theta):
    """At μ = 0.05 the recorded trot's MPC forces leave the pyramid |f_a| + |f_b| ≤ μ f_z (about
    the world's x, or about an axis at θ as under a push): the rows bind on stance feet, and the
    generated tick still equals numpy + DAQP."""
    from safecoop.runtime.wbc import WbcGains

    model, library = robot_models.load("a1"), load_robot_library("a1")
    generated = WholeBodyController(RobotTerms(library), WbcGains(mu=0.05), robot=model)
    reference = WholeBodyController(RobotTerms(library), WbcGains(mu=0.05, solver="daqp"), robot=model)
    axis = (1.0, 0.0) if theta is None else (np.cos(theta), np.sin(theta))
    binding, worst = 0, 0.0
    for q, v, contact, targets in _recorded_trot("a1")[::10]:
        if theta is not None:
            targets = dataclasses.replace(targets, friction_axis=np.array(axis))
        a, b = generated.solve(q, v, contact, targets), reference.solve(q, v, contact, targets)
        assert a.status == b.status == "solved", (a.status, b.status)
        worst = max(worst, float(np.abs(a.tau - b.tau).max()), float(np.abs(a.forces - b.forces).max()))
        f = a.forces.reshape(4, 3)[contact > 0]
        along, across = f[:, 0] * axis[0] + f[:, 1] * axis[1], f[:, 1] * axis[0] - f[:, 0] * axis[1]
        assert np.all(np.abs(along) + np.abs(across) <= 0.05 * f[:, 2] + 1e-6)
        binding += int(np.sum(np.abs(along) + np.abs(across) >= 0.05 * f[:, 2] - 1e-6))
    assert binding >= 10 and worst < 1e-8, (binding, worst)
