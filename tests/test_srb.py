"""The interconnected SRB model: generated = symbolic, Jacobians = finite differences, the
model against independent Newton–Euler formulas, LTV prediction order, the constrained plant."""

import casadi as ca
import numpy as np
import pytest

from safecoop.codegen import srb_model
from safecoop.runtime.library import FunctionCall, load_robot_library
from safecoop.runtime.srb import SrbParams, SrbPlant, exp_so3, hat

REL_TOL = 1e-12


@pytest.fixture(scope="module")
def functions():
    return {f.name(): f for f in srb_model.build_functions()}


def _random_rotation(rng, scale=0.3):
    return exp_so3(rng.normal(0, scale, 3))


def _random_pair_inputs(rng, params):
    x = np.concatenate([np.r_[rng.normal(0, 0.1, 2) + [0, -k], 0.26 + rng.normal(0, 0.02),
                              rng.normal(0, 0.3, 3), rng.normal(0, 0.05, 3), rng.normal(0, 0.5, 3)]
                        for k in range(2)])
    f = rng.normal(0, 10, 24) + np.tile([0, 0, 30], 8)
    lam = rng.normal(0, 5, 1)
    feet = np.concatenate([(x[12 * i:12 * i + 3] + params.nominal_feet).ravel() for i in range(2)])
    feet += rng.normal(0, 0.02, 24)
    contact = rng.integers(0, 2, 8).astype(float)
    R_op = np.concatenate([_random_rotation(rng).ravel(order="F") for _ in range(2)])
    p = np.tile(params.vector(), 2).reshape(2, -1)
    assert srb_model.PARAMS[11:14] == ["known_fx", "known_fy", "known_fz"]
    p[:, 11:14] = rng.normal(0.0, 30.0, (2, 3))  # a known force at each COM [N] (a push)
    return [x, f, lam, feet, contact, R_op, p.ravel()]


def _single_inputs(pair_inputs):
    x, f, _, feet, contact, R_op, p = pair_inputs
    return [x[:12], f[:12], feet[:12], contact[:4], R_op[:9], p[:len(p) // 2]]


def test_pair_agents_have_their_own_parameters(srb, functions, rng):
    """Mixed pairs: with λ = 0 the pair's rates are each agent's single-agent rates under its
    own mass, inertia and mount (an A1 and a Go2)."""
    a1, go2 = (SrbParams.from_library(load_robot_library(name)) for name in ("a1", "go2"))
    assert abs(a1.mass - go2.mass) > 2
    x, f, lam, feet, contact, R_op, _ = _random_pair_inputs(rng, a1)
    params = np.concatenate([a1.vector(), go2.vector()])
    xdot = np.asarray(functions["srb_pair_dynamics"](x, f, 0.0, feet, contact, R_op, params)[0]).ravel()
    single = functions["srb_single_dynamics"]
    for i, p in enumerate((a1, go2)):
        rows = slice(12 * i, 12 * i + 12)
        want = np.asarray(single(x[rows], f[rows], feet[rows], contact[4 * i:4 * i + 4],
                                 R_op[9 * i:9 * i + 9], p.vector())).ravel()
        np.testing.assert_allclose(xdot[rows], want, atol=1e-12)


def _compare(call, f, inputs):
    for buf, value in zip(call.inputs, inputs):
        buf[:] = value
    got = call()
    out = f(*inputs)
    want = [np.asarray(ca.DM(v).full()) for v in (out if isinstance(out, (tuple, list)) else [out])]
    for g, w in zip(got, want):
        scale = np.maximum(1.0, np.abs(w))
        assert np.all(np.abs(g - w) <= REL_TOL * scale), np.max(np.abs(g - w) / scale)


def test_generated_srb_functions_equal_casadi(srb, params, functions, rng):
    calls = {name: FunctionCall(srb, name) for name in functions}
    for _ in range(40):
        pair = _random_pair_inputs(rng, params)
        dt = rng.uniform(1e-3, 1e-2)
        _compare(calls["srb_pair_dynamics"], functions["srb_pair_dynamics"], pair)
        _compare(calls["srb_pair_jacobians"], functions["srb_pair_jacobians"], pair)
        _compare(calls["srb_pair_discrete"], functions["srb_pair_discrete"], pair + [dt])
        single = _single_inputs(pair)
        _compare(calls["srb_single_dynamics"], functions["srb_single_dynamics"], single)
        _compare(calls["srb_single_discrete"], functions["srb_single_discrete"], single + [dt])


def test_jacobians_equal_finite_differences(srb, params, rng):
    dyn, jac = FunctionCall(srb, "srb_pair_dynamics"), FunctionCall(srb, "srb_pair_jacobians")

    def evaluate(inputs):
        for buf, value in zip(dyn.inputs, inputs):
            buf[:] = value
        out = dyn()
        return np.concatenate([out[0].ravel(), out[3].ravel()])  # Γ, Λ̈

    for _ in range(10):
        inputs = _random_pair_inputs(rng, params)
        for buf, value in zip(jac.inputs, inputs):
            buf[:] = value
        Gx, Gf, Gl, Lx, Lf, Ll = (o.copy() for o in jac())
        for which, (G, L) in enumerate([(Gx, Lx), (Gf, Lf), (Gl, Ll)]):
            base = inputs[which]
            fd = np.zeros((25, base.size))
            for j in range(base.size):
                step = 1e-6 * max(1.0, abs(base[j]))
                plus, minus = [v.copy() for v in inputs], [v.copy() for v in inputs]
                plus[which][j] += step
                minus[which][j] -= step
                fd[:, j] = (evaluate(plus) - evaluate(minus)) / (2 * step)
            analytic = np.vstack([G, L])
            np.testing.assert_allclose(analytic, fd, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(fd).max()))


def test_discrete_matrices_are_the_jacobians_and_single_mode_matches_fd(srb, params, rng):
    jac, disc = FunctionCall(srb, "srb_pair_jacobians"), FunctionCall(srb, "srb_pair_discrete")
    sdyn, sdisc = FunctionCall(srb, "srb_single_dynamics"), FunctionCall(srb, "srb_single_discrete")
    dt = 0.005
    for _ in range(5):
        inputs = _random_pair_inputs(rng, params)
        for buf, value in zip(jac.inputs, inputs):
            buf[:] = value
        for buf, value in zip(disc.inputs, inputs + [[dt]]):
            buf[:] = value
        Gx, Gf, Gl = (o.copy() for o in jac()[:3])
        A, B, C = (o.copy() for o in disc()[:3])
        np.testing.assert_allclose((A - np.eye(24)) / dt, Gx, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(B / dt, Gf, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(C / dt, Gl, rtol=1e-12, atol=1e-9)
        single = _single_inputs(inputs)
        for buf, value in zip(sdisc.inputs, single + [[dt]]):
            buf[:] = value
        As, Bs = (o.copy() for o in sdisc()[:2])

        def rate(which, value):
            args = [v.copy() for v in single]
            args[which] = value
            for buf, v in zip(sdyn.inputs, args):
                buf[:] = v
            return sdyn()[0].ravel().copy()

        for which, M in ((0, (As - np.eye(12)) / dt), (1, Bs / dt)):
            base = single[which]
            fd = np.column_stack([(rate(which, base + e) - rate(which, base - e)) / 2e-6
                                  for e in 1e-6 * np.eye(base.size)])
            np.testing.assert_allclose(M, fd, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(fd).max()))


def test_model_matches_independent_newton_euler(srb, params, rng):
    """At ξ = 0 the model is the rigid-body Newton–Euler equations (with each agent's known force
    at its COM: no torque); write those out in numpy."""
    dyn = FunctionCall(srb, "srb_pair_dynamics")
    m, I, g, b = params.mass, params.inertia, params.gravity, np.array(params.mount)
    for _ in range(20):
        x, f, lam, feet, contact, R_op, p = _random_pair_inputs(rng, params)
        x = x.reshape(2, 12).copy()
        x[:, 6:9] = 0.0  # ξ = 0: R = R_op exactly
        for buf, value in zip(dyn.inputs, [x.ravel(), f, lam, feet, contact, R_op, p]):
            buf[:] = value
        xdot = dyn()[0].reshape(2, 12)
        R = [R_op[9 * i:9 * i + 9].reshape(3, 3, order="F") for i in range(2)]
        mounts = [x[i, 0:3] + R[i] @ b for i in range(2)]
        for i in range(2):
            rod = (mounts[i] - mounts[1 - i]) * lam[0]
            known = p[srb_model.N_PARAMS * i + 11:srb_model.N_PARAMS * i + 14]
            F = rod + known + sum(contact[4 * i + l] * f[12 * i + 3 * l:12 * i + 3 * l + 3] for l in range(4))
            tau = np.cross(mounts[i] - x[i, 0:3], rod) + sum(
                contact[4 * i + l] * np.cross(feet[12 * i + 3 * l:12 * i + 3 * l + 3] - x[i, 0:3],
                                              f[12 * i + 3 * l:12 * i + 3 * l + 3]) for l in range(4))
            w = x[i, 9:12]
            np.testing.assert_allclose(xdot[i, 0:3], x[i, 3:6], atol=1e-12)
            np.testing.assert_allclose(xdot[i, 3:6], F / m - [0, 0, g], rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(xdot[i, 6:9], w, atol=1e-12)
            np.testing.assert_allclose(xdot[i, 9:12], np.linalg.solve(I, R[i].T @ tau - np.cross(w, I @ w)),
                                       rtol=1e-10, atol=1e-10)


def _rk4(fun, x, h, n):
    for _ in range(n):
        k1 = fun(x)
        k2 = fun(x + 0.5 * h * k1)
        k3 = fun(x + 0.5 * h * k2)
        k4 = fun(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def test_ltv_prediction_error_shrinks_with_the_step(srb, params, rng):
    """One LTV step from the operating point against RK4 of the nonlinear model: local error
    O(Δt²) (forward Euler); and over the paper's horizon (6 × 5 ms) it stays below 1 mm."""
    dyn, disc = FunctionCall(srb, "srb_pair_dynamics"), FunctionCall(srb, "srb_pair_discrete")
    x, f, lam, feet, contact, R_op, p = _random_pair_inputs(rng, params)
    contact[:] = 1.0
    x = x.reshape(2, 12).copy()
    x[:, 6:9] = 0.0
    x = x.ravel()

    def gamma(state):
        for buf, value in zip(dyn.inputs, [state, f, lam, feet, contact, R_op, p]):
            buf[:] = value
        return dyn()[0].ravel().copy()

    def predict(dt, steps):
        for buf, value in zip(disc.inputs, [x, f, lam, feet, contact, R_op, p, [dt]]):
            buf[:] = value
        A, B, C, e = (o.copy() for o in disc()[:4])
        state = x.copy()
        for _ in range(steps):
            state = A @ state + B @ f + C.ravel() * lam[0] + e.ravel()
        return state

    steps_dt = [0.01, 0.005, 0.0025, 0.00125]
    errors = [np.abs(predict(dt, 1) - _rk4(gamma, x, dt / 50, 50)).max() for dt in steps_dt]
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    print("one-step LTV error", dict(zip(steps_dt, errors)), "observed order", orders)
    assert np.all(orders > 1.8)
    # over one fixed horizon (30 ms) the error falls with the step at first order (Euler)
    reference = _rk4(gamma, x, 0.03 / 3000, 3000)
    counts = [3, 6, 12, 24]
    horizon = [np.abs(predict(0.03 / n, n) - reference).max() for n in counts]
    horizon_orders = np.log2(np.array(horizon[:-1]) / np.array(horizon[1:]))
    print("30 ms horizon error", dict(zip(counts, horizon)), "observed order", horizon_orders)
    assert np.all(horizon_orders > 0.85)
    paper = np.abs(predict(0.005, 6) - reference).reshape(2, 12)
    assert paper[:, 0:3].max() < 1e-3  # positions after the paper's horizon: < 1 mm


def _consistent_pair(params, srb):
    pos = np.array([[0.0, 0.0, 0.26], [0.0, -1.0, 0.26]])
    plant = SrbPlant(srb, params, pos, rod_length=1.0)
    plant.v[:] = [[0.3, 0.0, 0.0], [-0.1, 0.0, 0.05]]  # relative velocity ⟂ rod
    plant.w[:] = [[0.0, 0.0, 0.3], [0.0, 0.0, -0.2]]  # about z: mounts move ⟂ rod too
    return plant


def test_constrained_plant_keeps_the_rod_and_forces_cancel(srb, params):
    plant = _consistent_pair(params, srb)
    feet_offsets = np.array([[0.18, 0.13, -0.26], [0.18, -0.13, -0.26], [-0.18, 0.13, -0.26], [-0.18, -0.13, -0.26]])
    f = np.tile([0.0, 0.0, params.mass * params.gravity / 4], 8)
    f[12 + 2::3] += 3.0  # agent 2 slightly heavier-pushed: the rod has to work
    momentum0 = params.mass * plant.v.sum(axis=0)
    external = np.zeros(3)
    errors = []
    h = 0.001
    for _ in range(10_000):
        feet = np.concatenate([(plant.p[i] + feet_offsets).ravel() for i in range(2)])
        plant.step(h, f, feet, np.ones(8))
        forces = plant.rod_forces()
        np.testing.assert_allclose(forces[0], -forces[1], atol=1e-12)
        external += h * (f.reshape(2, 4, 3).sum(axis=(0, 1)) - [0, 0, 2 * params.mass * params.gravity])
        m = plant.mount_points()
        errors.append(abs(np.linalg.norm(m[0] - m[1]) - 1.0))
    assert max(errors) <= 1e-6, max(errors)
    assert abs(plant.lam) > 1e-3  # the rod did carry load
    # rod forces are internal: total momentum changes by the external impulse only
    np.testing.assert_allclose(params.mass * plant.v.sum(axis=0) - momentum0, external, atol=1e-6)


def test_exp_so3_is_a_rotation():
    R = exp_so3(np.array([0.3, -1.2, 2.0]))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(hat([1, 2, 3]) @ [4, 5, 6], np.cross([1, 2, 3], [4, 5, 6]))


def test_srb_parameters_come_from_the_urdf():
    a1 = load_robot_library("a1")
    assert a1.entry["robot"]["mass"] == pytest.approx(13.741, abs=1e-6)  # the URDF, not the paper's 12.45
    p = SrbParams.from_library(a1)
    assert p.mass == pytest.approx(13.741, abs=1e-6)
    heavy = SrbParams.from_library(a1, mass=12.45)
    np.testing.assert_allclose(heavy.inertia, p.inertia * 12.45 / p.mass)
    np.testing.assert_allclose(p.nominal_feet[:, :2].mean(axis=0), 0, atol=1e-12)


def test_rod_length_derivatives_equal_an_exact_rotating_motion(srb, params, rng):
    """Λ̇ and Λ̈ (generated) against central differences of ‖p₁ᵐ(t) − p₂ᵐ(t)‖ along the exact
    motion the rates describe: p(t) = p + v t + ½ v̇ t², R(t) = R exp([ω t + ½ ω̇ t²]×) (body
    rates ω + ω̇ t to first order), at ξ = 0, R_op = R, with fast spins (the centripetal term)."""
    dyn = FunctionCall(srb, "srb_pair_dynamics")
    b = np.asarray(params.mount)
    worst = 0.0
    for _ in range(10):
        inputs = _random_pair_inputs(rng, params)
        x = inputs[0]
        for i in range(2):
            x[12 * i + 6:12 * i + 9] = 0.0  # ξ = 0: R_op is the rotation
            x[12 * i + 9:12 * i + 12] = rng.normal(0, 2.0, 3)  # up to ~4 rad/s
        for buf, value in zip(dyn.inputs, inputs):
            buf[:] = value
        xdot, Lam, Lam_dot, Lam_ddot = (np.asarray(o).ravel().copy() for o in dyn()[:4])
        R = [inputs[5][9 * i:9 * i + 9].reshape(3, 3, order="F") for i in range(2)]

        def length(t):
            m = []
            for i in range(2):
                xi, ri = x[12 * i:12 * i + 12], xdot[12 * i:12 * i + 12]
                p = xi[0:3] + xi[3:6] * t + 0.5 * ri[3:6] * t * t
                Rt = R[i] @ exp_so3(xi[9:12] * t + 0.5 * ri[9:12] * t * t)
                m.append(p + Rt @ b)
            return np.linalg.norm(m[0] - m[1])

        h = 1e-4
        fd_dot = (length(h) - length(-h)) / (2 * h)
        fd_ddot = (length(h) - 2 * length(0.0) + length(-h)) / h**2
        assert Lam[0] == pytest.approx(length(0.0), abs=1e-12)
        assert Lam_dot[0] == pytest.approx(fd_dot, abs=1e-7)
        worst = max(worst, abs(Lam_ddot[0] - fd_ddot))
    assert worst < 1e-4, worst  # the first-order model's error here: ~0.1–1 m/s²
