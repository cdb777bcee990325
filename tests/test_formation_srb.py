"""The N-body SRB model (runtime/formation_srb.py) and its MPC: the runtime's chain of the
generated per-agent and per-rod terms against the pair's generated model, against CasADi's
`formation_dynamics` of chains and loops, against finite differences; the MPC's QP solutions
against their constraints and an independent solver."""

import casadi as ca
import numpy as np
import pytest

from safecoop.codegen import srb_model
from safecoop.runtime.formation_srb import FormationModel
from safecoop.runtime.library import FunctionCall, load_robot_library, load_srb_library
from safecoop.runtime.mpc import MpcWeights, SrbMpc
from safecoop.runtime.srb import SrbParams, exp_so3, stacked_vector

TOPOLOGIES = {"pair": (2, [(0, 1)]), "chain-3": (3, [(0, 1), (1, 2)]), "triangle": (3, [(0, 1), (1, 2), (2, 0)]),
              "star-4": (4, [(0, 1), (0, 2), (0, 3)])}


@pytest.fixture(scope="module")
def srb():
    return load_srb_library()


@pytest.fixture(scope="module")
def params():
    a1 = load_robot_library("a1")
    # different mounts per agent, so the chain rule's per-agent terms cannot hide a swapped index
    return [SrbParams.from_library(a1, mount=(0.01 * i, -0.02 * i, 0.07)) for i in range(4)]


def _point(n, m, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=12 * n) * 0.3
    f = rng.normal(size=12 * n) * 20.0
    lam = rng.normal(size=m) * 5.0
    feet = rng.normal(size=12 * n)
    contact = rng.integers(0, 2, size=4 * n).astype(float)
    R_op = np.concatenate([exp_so3(rng.normal(size=3)).ravel(order="F") for _ in range(n)])
    return x, f, lam, feet, contact, R_op


def test_one_rod_is_the_generated_pair_model(srb, params):
    """The chained terms for one rod equal `srb_pair_discrete`, value and sparsity pattern."""
    model = FormationModel(srb, params[:2], [(0, 1)])
    disc = FunctionCall(srb, "srb_pair_discrete")
    for seed in range(5):
        x, f, lam, feet, contact, R_op = _point(2, 1, seed)
        for buf, value in zip(disc.inputs, (x, f, lam, feet, contact, R_op, stacked_vector(params[:2]), [0.005])):
            buf[:] = value
        ref = dict(zip(["A", "B", "C", "e", "Lx", "Lf", "Llam", "beta"], (o.copy() for o in disc())))
        ours = model.discrete(x, f, lam, feet, contact, R_op, 0.005)
        for name, value in ref.items():
            np.testing.assert_allclose(np.reshape(ours[name], value.shape), value, rtol=0, atol=1e-12 * max(1, np.abs(value).max()))
    for name in ("A", "B", "C", "Lx", "Lf", "Llam"):
        pattern = srb.entry["sparsity"][f"srb_pair_discrete.{name}"]
        assert model.patterns[name]["row"] == pattern["row"] and model.patterns[name]["colind"] == pattern["colind"]


@pytest.mark.parametrize("topology", ["chain-3", "triangle", "star-4"])
def test_chain_of_terms_equals_the_symbolic_n_body_model(srb, params, topology):
    """Γ, Λ̈ and every Jacobian against CasADi's `formation_dynamics` of the same graph (each
    agent pushed by a known force), and every nonzero inside the structural pattern the MPC's QP
    is built on."""
    n, rods = TOPOLOGIES[topology]
    m = len(rods)
    model = FormationModel(srb, params[:n], rods)
    x, f, lam = ca.SX.sym("x", 12 * n), ca.SX.sym("f", 12 * n), ca.SX.sym("lam", m)
    feet, contact, R_op = ca.SX.sym("feet", 12 * n), ca.SX.sym("contact", 4 * n), ca.SX.sym("R_op", 9 * n)
    p = ca.SX.sym("params", srb_model.N_PARAMS * n)
    gamma, Lddot = srb_model.formation_dynamics(x, f, lam, feet, contact, R_op, p, rods)
    symbolic = ca.Function("n_body", [x, f, lam, feet, contact, R_op, p],
                           [gamma, Lddot, *(ca.jacobian(g, v) for g in (gamma, Lddot) for v in (x, f, lam))])
    k = srb_model.PARAMS.index("known_fx")
    for seed in range(3):
        point = _point(n, m, seed)
        p_value = stacked_vector(params[:n]).reshape(n, -1)
        p_value[:, k:k + 3] = model.params[:, k:k + 3] = np.random.default_rng(seed).normal(0, 30, (n, 3))
        ref = [np.array(v) for v in symbolic(*point, p_value.ravel())]
        ours = model.continuous(*point)
        names = ["xdot", "Lddot", "Gx", "Gf", "Gl", "Lx", "Lf", "Ll"]
        for name, value in zip(names, ref):
            np.testing.assert_allclose(np.reshape(ours[name], value.shape), value, rtol=0,
                                       atol=1e-11 * max(1.0, np.abs(value).max()), err_msg=name)
        step = model.discrete(*point, 0.005)
        for name in ("A", "B", "C", "Lx", "Lf", "Llam"):
            pattern = model.patterns[name]
            inside = np.zeros(pattern["shape"], dtype=bool)
            cols = np.repeat(np.arange(pattern["shape"][1]), np.diff(pattern["colind"]))
            inside[np.array(pattern["row"], dtype=int), cols] = True
            assert not np.any(step[name][~inside]), name


def test_jacobians_against_finite_differences(srb, params):
    """Γ_x, Γ_λ, L_x, L_λ of the triangle against central differences of Γ and Λ̈ themselves."""
    n, rods = TOPOLOGIES["triangle"]
    model = FormationModel(srb, params[:n], rods)
    x, f, lam, feet, contact, R_op = _point(n, 3, 7)
    c = model.continuous(x, f, lam, feet, contact, R_op)
    h = 1e-6
    for k in range(0, 12 * n, 5):
        dx = np.zeros(12 * n)
        dx[k] = h
        hi, lo = (model.continuous(x + s * dx, f, lam, feet, contact, R_op) for s in (1, -1))
        np.testing.assert_allclose((hi["xdot"] - lo["xdot"]) / (2 * h), c["Gx"][:, k], atol=1e-5 * max(1, np.abs(c["Gx"]).max()))
        np.testing.assert_allclose((hi["Lddot"] - lo["Lddot"]) / (2 * h), c["Lx"][:, k], atol=1e-5 * max(1, np.abs(c["Lx"]).max()))
    for r in range(3):
        dl = np.zeros(3)
        dl[r] = h
        hi, lo = (model.continuous(x, f, lam + s * dl, feet, contact, R_op) for s in (1, -1))
        np.testing.assert_allclose((hi["xdot"] - lo["xdot"]) / (2 * h), c["Gl"][:, r], atol=1e-7)
        np.testing.assert_allclose((hi["Lddot"] - lo["Lddot"]) / (2 * h), c["Ll"][:, r], atol=1e-7)


def _standing(params, n, mpc):
    """A row of robots 1 m apart asked to stand still, a trot's contacts, feet under the hips."""
    com = np.array([[0.0, -1.0 * i, 0.3] for i in range(n)])
    x0 = np.concatenate([np.concatenate([c, np.zeros(9)]) for c in com])
    feet = np.concatenate([(com[i] + params[i].nominal_feet).ravel() for i in range(n)])
    contact = np.tile(np.array([1.0, 0.0, 0.0, 1.0]), n)
    return x0, np.tile(feet, (mpc.N, 1)), np.tile(contact, (mpc.N, 1)), np.tile(x0, (mpc.N, 1))


@pytest.mark.parametrize("topology", ["chain-3", "triangle"])
def test_n_body_mpc_solves_a_qp_that_holds_its_constraints(srb, params, topology):
    """The MPC's QP for three robots: PIQP's solution meets the dynamics, the linearized rod
    constraints, the friction pyramids and the contact bounds, and equals
    an independent solver's (Clarabel, interior point) in cost and forces."""
    import qpsolvers

    n, rods = TOPOLOGIES[topology]
    mpc = SrbMpc(srb, params[:n], n, solver="piqp", rods=rods, weights=MpcWeights(multiplier=1e-2))
    x0, feet, contact, x_des = _standing(params, n, mpc)
    R_op = np.tile(np.eye(3).ravel(order="F"), n)
    sol = mpc.solve(x0, R_op, feet, contact, x_des)
    assert sol.ok, sol.status
    z = sol.z
    assert np.abs(mpc._A @ z - mpc._b).max() <= 1e-6
    assert (mpc._G @ z - mpc._h_u).max() <= 1e-6 and (mpc._x_l - z).max() <= 1e-6 and (z - mpc._x_u).max() <= 1e-6
    assert sol.lam.shape == (len(rods),)
    ref = qpsolvers.solve_qp(mpc._P, mpc._c, mpc._G, mpc._h_u, mpc._A, mpc._b, mpc._x_l, mpc._x_u,
                             solver="clarabel", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert ref is not None

    def cost(v):
        return 0.5 * v @ (mpc._P @ v) + mpc._c @ v

    assert abs(cost(z) - cost(ref)) <= 1e-6 * max(1.0, abs(cost(ref)))
    np.testing.assert_allclose(z[:mpc.nf], ref[:mpc.nf], atol=0.05)  # the forces applied now [N]


def test_generated_tick_is_refused_for_other_graphs(srb, params):
    with pytest.raises(ValueError, match="solver='piqp'"):
        SrbMpc(srb, params[:3], 3, rods=[(0, 1), (1, 2)])


def test_a_rank_deficient_graph_is_solved(srb, params):
    """A braced square (four robots, six rods, every mount at one height) has five independent
    lengths, not six: L_λ has rank 5. The redundant linearized rows are consistent, R_λ makes
    the multipliers unique, and the QP is solved with its constraints met."""
    rods = [(0, 1), (1, 2), (2, 3), (3, 0), (0, 2), (1, 3)]
    a1 = params[0]
    mpc = SrbMpc(srb, [a1] * 4, 4, solver="piqp", rods=rods, weights=MpcWeights(multiplier=1e-2))
    com = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, -1.0], [0.0, -1.0]]) - np.array(a1.mount[:2])
    x0 = np.concatenate([np.concatenate([[*c, 0.3], [0.2, 0.0, 0.0], np.zeros(6)]) for c in com])
    feet = np.concatenate([(np.array([*c, 0.3]) + a1.nominal_feet).ravel() for c in com])
    contact = np.tile([1.0, 0.0, 0.0, 1.0], 4)
    R_op = np.tile(np.eye(3).ravel(order="F"), 4)
    L = mpc.model.continuous(x0, np.zeros(48), np.zeros(6), feet, contact, R_op)["Ll"]
    assert np.linalg.matrix_rank(L) == 5
    sol = mpc.solve(x0, R_op, np.tile(feet, (mpc.N, 1)), np.tile(contact, (mpc.N, 1)), np.tile(x0, (mpc.N, 1)))
    assert sol.ok, sol.status
    assert np.abs(mpc._A @ sol.z - mpc._b).max() <= 1e-6


def test_horizon_copies_only_steps_that_repeat(srb, params, monkeypatch):
    """`horizon` fills every step as `discrete` would, and evaluates only the steps whose feet or
    contacts differ from the step before (here steps 0, 2, 3 and 4 of 6)."""
    n, rods = TOPOLOGIES["chain-3"]
    model = FormationModel(srb, params[:n], rods)
    x, f, lam, feet, contact, R_op = _point(n, 2, 11)
    other_feet, other_contact = feet + 0.05, 1.0 - contact
    feet_k = np.array([feet, feet, other_feet, other_feet, feet, feet])
    contact_k = np.array([contact, contact, contact, other_contact, other_contact, other_contact])
    expected = [model.discrete(x, f, lam, feet_k[k], contact_k[k], R_op, 0.005) for k in range(6)]
    evaluated = []
    discrete = model.discrete
    monkeypatch.setattr(model, "discrete", lambda *a: evaluated.append(a) or discrete(*a))
    vals, rhs = np.zeros(6 * model.step_values), np.zeros(6 * model.step_rhs)
    model.horizon(x, f, lam, feet_k, contact_k, R_op, 0.005, 6, vals, rhs)
    assert len(evaluated) == 4
    for k, step in enumerate(expected):
        for name, seg in model.segments.items():
            got = vals[k * model.step_values + seg["offset"]:][:seg["nnz"]]
            np.testing.assert_array_equal(got, step[name].ravel(order="F")[model._flat[name]], err_msg=f"{name}, step {k}")
        np.testing.assert_array_equal(rhs[k * model.step_rhs:][:model.step_rhs], np.concatenate([step["e"], step["beta"]]))
