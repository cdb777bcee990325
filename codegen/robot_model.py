"""Full-order terms of a quadruped (the A1, Go1, Go2, …) in CasADi, built from Pinocchio's
parsed model of its URDF (paper Sec. IV).

`pin`'s PyPI wheel has no `pinocchio.casadi`, so the recursions are written here in
Pinocchio's conventions, from the joint placements, joint types and link inertias Pinocchio
parsed from the URDF: q = (base position [m], quaternion (x, y, z, w), 12 joints [rad]),
v = (base linear and angular velocity in the base frame, 12 joint rates), spatial motion
vectors (linear; angular) in each joint's local frame.

Recursive Newton–Euler (Featherstone), with liMi = placement_i · X_J(q_i):

    v_i = liMiᵀ v_λ(i) + S_i v̇_J,      a_i = liMiᵀ a_λ(i) + S_i a_J + v_i × S_i v_J,
    f_i = I_i a_i + v_i ×* I_i v_i,    τ_i = S_iᵀ f_i,   f_λ(i) += liMi f_i,

with a_0 = −g. Then, for  D(q) v̇ + H(q, v) = Bτ + Σ Jᵀ f  (paper eq. for the full-order model):

    H(q, v) = RNEA(q, v, 0)   (Coriolis, centrifugal and gravity [N, N m])
    D(q)    = ∂RNEA(q, v, a)/∂a   (RNEA is affine in a), computed by the CRBA (`crba`) [kg, kg m, kg m²]

Feet: p_ℓ(q) [m] in the world; J_ℓ with ṗ_ℓ = J_ℓ v (world-aligned); J̇_ℓ v the classical
acceleration of the foot point at v̇ = 0 without gravity [m/s²]. COM: c(q), J_c, J̇_c v alike.
Trunk orientation: R(q) (the base rotation; its body angular velocity is v[3:6], so the
orientation output's Jacobian is [0₃ I₃ 0] and its drift is zero — no Euler-angle singularity).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin

from safecoop.models import robot as robots

NQ, NV = 19, 18


def _quat_to_rot(q):
    x, y, z, w = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        ca.horzcat(2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        ca.horzcat(2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)))


def _axis_rot(axis, angle):
    c, s = ca.cos(angle), ca.sin(angle)
    if axis == "X":
        return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))
    if axis == "Y":
        return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))
    return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))


def _act_inv(R, p, lin, ang):
    """Motion from the parent frame to the child frame M = (R, p): (Rᵀ(v − p × ω), Rᵀω)."""
    return R.T @ (lin - ca.cross(p, ang)), R.T @ ang


def _act_force(R, p, f, n):
    """Force from the child frame to the parent frame: (R f, R n + p × R f)."""
    Rf = R @ f
    return Rf, R @ n + ca.cross(p, Rf)


def pinocchio_model(robot: robots.Robot) -> pin.Model:
    """The robot's URDF with a free flyer, as Pinocchio parses it (joint order checked)."""
    model = pin.buildModelFromXML(robots.clean_urdf(robot), pin.JointModelFreeFlyer())
    if (model.nq, model.nv) != (NQ, NV):
        raise ValueError(f"{robot.name}: expected a quadruped with a free flyer (nq 19, nv 18), "
                         f"got {model.nq}, {model.nv}")
    order = [model.names[i] for i in range(2, model.njoints)]
    if order != list(robots.JOINTS):
        raise ValueError(f"{robot.name}: joints {order} are not in the order {list(robots.JOINTS)}")
    return model


class QuadrupedSymbolic:
    """The recursions over Pinocchio's model, evaluated on CasADi symbols."""

    def __init__(self, robot: robots.Robot, model: pin.Model | None = None):
        self.robot = robot
        self.model = model or pinocchio_model(robot)
        m = self.model
        self.joints = []
        for i in range(1, m.njoints):
            kind = m.joints[i].shortname()
            if kind not in ("JointModelFreeFlyer", "JointModelRX", "JointModelRY", "JointModelRZ"):
                raise ValueError(f"joint {m.names[i]} has unsupported type {kind}")
            place = m.jointPlacements[i]
            inertia = m.inertias[i]
            self.joints.append({
                "index": i, "parent": m.parents[i], "kind": kind,
                "idx_q": m.joints[i].idx_q, "idx_v": m.joints[i].idx_v,
                "R0": np.array(place.rotation), "p0": np.array(place.translation),
                "mass": float(inertia.mass), "com": np.array(inertia.lever),
                "I_com": np.array(inertia.inertia),
            })
        self.feet = []
        for leg in robots.LEGS:
            frame = m.frames[m.getFrameId(f"{leg}_foot")]
            self.feet.append({"joint": frame.parentJoint, "R": np.array(frame.placement.rotation),
                              "p": np.array(frame.placement.translation)})
        self.total_mass = sum(j["mass"] for j in self.joints)

    def _passes(self, q, v, a, gravity: bool):
        """Forward pass: world poses, local velocities and accelerations; joint motions."""
        pose = {0: (ca.SX.eye(3), ca.SX.zeros(3))}
        vel = {0: (ca.SX.zeros(3), ca.SX.zeros(3))}
        g = -np.array(self.model.gravity.linear) if gravity else np.zeros(3)
        acc = {0: (ca.DM(g), ca.SX.zeros(3))}
        local = {}
        for j in self.joints:
            i, lam = j["index"], j["parent"]
            if j["kind"] == "JointModelFreeFlyer":
                RJ, pJ = _quat_to_rot(q[3:7]), q[0:3]
                vJ_lin, vJ_ang = v[0:3], v[3:6]
                aJ_lin, aJ_ang = a[0:3], a[3:6]
            else:
                axis = j["kind"][-1]
                e = ca.DM([1.0 if axis == c else 0.0 for c in "XYZ"])
                RJ, pJ = _axis_rot(axis, q[j["idx_q"]]), ca.SX.zeros(3)
                vJ_lin, vJ_ang = ca.SX.zeros(3), e * v[j["idx_v"]]
                aJ_lin, aJ_ang = ca.SX.zeros(3), e * a[j["idx_v"]]
            R = ca.DM(j["R0"]) @ RJ
            p = ca.DM(j["p0"]) + ca.DM(j["R0"]) @ pJ
            local[i] = (R, p)
            Rl, pl = pose[lam]
            pose[i] = (Rl @ R, pl + Rl @ p)
            vl_lin, vl_ang = _act_inv(R, p, *vel[lam])
            v_lin, v_ang = vl_lin + vJ_lin, vl_ang + vJ_ang
            vel[i] = (v_lin, v_ang)
            al_lin, al_ang = _act_inv(R, p, *acc[lam])
            # v_i × S v_J  (motion cross product)
            c_lin = ca.cross(v_ang, vJ_lin) + ca.cross(v_lin, vJ_ang)
            c_ang = ca.cross(v_ang, vJ_ang)
            acc[i] = (al_lin + aJ_lin + c_lin, al_ang + aJ_ang + c_ang)
        return pose, vel, acc, local

    def rnea(self, q, v, a):
        pose, vel, acc, local = self._passes(q, v, a, gravity=True)
        force = {}
        for j in self.joints:
            i = j["index"]
            m, c, Ic = j["mass"], ca.DM(j["com"]), ca.DM(j["I_com"])
            v_lin, v_ang = vel[i]
            a_lin, a_ang = acc[i]
            # I·a and I·v for a spatial inertia (m, c, I_c): lin = m(v + ω × c), ang = I_c ω + c × lin
            Ia_lin = m * (a_lin + ca.cross(a_ang, c))
            Ia_ang = Ic @ a_ang + ca.cross(c, Ia_lin)
            Iv_lin = m * (v_lin + ca.cross(v_ang, c))
            Iv_ang = Ic @ v_ang + ca.cross(c, Iv_lin)
            # v ×* (I v): (ω × f, ω × n + v × f)
            force[i] = [Ia_lin + ca.cross(v_ang, Iv_lin),
                        Ia_ang + ca.cross(v_ang, Iv_ang) + ca.cross(v_lin, Iv_lin)]
        tau = [None] * NV
        for j in reversed(self.joints):
            i, lam = j["index"], j["parent"]
            f_lin, f_ang = force[i]
            if j["kind"] == "JointModelFreeFlyer":
                for k in range(3):
                    tau[k], tau[3 + k] = f_lin[k], f_ang[k]
            else:
                axis = "XYZ".index(j["kind"][-1])
                tau[j["idx_v"]] = f_ang[axis]
            if lam > 0:
                R, p = local[i]
                pf_lin, pf_ang = _act_force(R, p, f_lin, f_ang)
                force[lam][0] = force[lam][0] + pf_lin
                force[lam][1] = force[lam][1] + pf_ang
        return ca.vertcat(*tau)

    def crba(self, q):
        """D(q) by the composite-rigid-body algorithm (Featherstone, RBDA ch. 6), in each
        joint's frame. A spatial inertia about a frame's origin is (m, h, I_o): mass, first
        moment h = m c and rotational inertia I_o = I_c − m [c]ₓ² [kg, kg m, kg m²]; it maps a
        motion (v, ω) to the momentum (m v + ω × h, h × v + I_o ω). A child's composite moves
        to its parent's frame through the joint placement (R, p) as
            h' = R h + m p,  I_o' = R I_o Rᵀ − m [p]ₓ² − [p]ₓ [R h]ₓ − [R h]ₓ [p]ₓ,
        and adds to the parent's. For each joint i the momentum F of its motion subspace's
        columns under the composite inertia gives D[i, i] = Sᵢᵀ F; carried up the tree as a
        force (`_act_force`), D[j, i] = Sⱼᵀ F at every ancestor j. S is I₆ for the free flyer
        (v local, ω local: Pinocchio's), the axis' angular column for a revolute joint.
        A third of the instructions of ∂RNEA/∂a (1.5 k against 4.6 k for the A1), the same matrix
        (tests: Pinocchio's crba)."""
        _, _, _, local = self._passes(q, ca.SX.zeros(NV), ca.SX.zeros(NV), gravity=False)
        skew = ca.skew
        composite = {}
        for j in self.joints:
            m, c, Ic = j["mass"], ca.DM(j["com"]), ca.DM(j["I_com"])
            composite[j["index"]] = [m, m * c, Ic - m * (skew(c) @ skew(c))]
        for j in reversed(self.joints):  # children before parents
            i, lam = j["index"], j["parent"]
            if lam > 0:
                m, h, I_o = composite[i]
                R, p = local[i]
                Rh = R @ h
                P = skew(p)
                moved = (m, Rh + m * p, R @ I_o @ R.T - m * (P @ P) - P @ skew(Rh) - skew(Rh) @ P)
                composite[lam] = [a + b for a, b in zip(composite[lam], moved)]

        def columns(j):  # the joint's motion subspace: (dof, linear, angular) per column
            if j["kind"] == "JointModelFreeFlyer":
                return [(k, ca.DM(np.eye(3)[k]) if k < 3 else ca.DM.zeros(3),
                         ca.DM(np.eye(3)[k - 3]) if k >= 3 else ca.DM.zeros(3)) for k in range(6)]
            e = ca.DM(["XYZ".index(j["kind"][-1]) == k for k in range(3)])
            return [(j["idx_v"], ca.DM.zeros(3), e)]

        by_index = {j["index"]: j for j in self.joints}
        D = ca.SX.zeros(NV, NV)
        for j in self.joints:
            m, h, I_o = composite[j["index"]]
            for dof, lin, ang in columns(j):
                f_lin, f_ang = m * lin + ca.cross(ang, h), ca.cross(h, lin) + I_o @ ang
                node = j
                while True:
                    for row, s_lin, s_ang in columns(node):
                        value = ca.dot(s_lin, f_lin) + ca.dot(s_ang, f_ang)
                        D[row, dof] = value
                        D[dof, row] = value
                    if node["parent"] == 0:
                        break
                    R, p = local[node["index"]]
                    f_lin, f_ang = _act_force(R, p, f_lin, f_ang)
                    node = by_index[node["parent"]]
        return D

    def points(self, q, v):
        """Feet and COM: positions, velocities (world) and classical drifts at v̇ = 0."""
        zero = ca.SX.zeros(NV)
        pose, vel, acc, _ = self._passes(q, v, zero, gravity=False)

        def point(joint, r):
            R, p = pose[joint]
            v_lin, v_ang = vel[joint]
            a_lin, a_ang = acc[joint]
            vp = v_lin + ca.cross(v_ang, r)
            ap = a_lin + ca.cross(a_ang, r) + ca.cross(v_ang, vp)
            return p + R @ r, R @ vp, R @ ap

        feet = [point(f["joint"], ca.DM(f["p"])) for f in self.feet]
        com_p, com_v, com_a = ca.SX.zeros(3), ca.SX.zeros(3), ca.SX.zeros(3)
        for j in self.joints:
            pp, vp, ap = point(j["index"], ca.DM(j["com"]))
            com_p, com_v, com_a = com_p + j["mass"] * pp, com_v + j["mass"] * vp, com_a + j["mass"] * ap
        M = self.total_mass
        return feet, (com_p / M, com_v / M, com_a / M), pose[1][0]


def build_functions(robot: robots.Robot, symbolic: QuadrupedSymbolic | None = None) -> list[ca.Function]:
    """`<name>_dynamics`, `<name>_feet`, `<name>_com`, `<name>_rnea` of the robot `name`, and
    `<name>_all_terms`: the first three's outputs in one function."""
    s = symbolic or QuadrupedSymbolic(robot)
    n = robot.name
    q, v, a = ca.SX.sym("q", NQ), ca.SX.sym("v", NV), ca.SX.sym("a", NV)
    tau = s.rnea(q, v, a)
    D = ca.densify(s.crba(q))
    H = ca.substitute(tau, a, ca.SX.zeros(NV))
    feet, (c, c_dot, c_drift), R = s.points(q, v)
    p_feet = ca.vertcat(*[f[0] for f in feet])
    v_feet = ca.vertcat(*[f[1] for f in feet])
    drift_feet = ca.vertcat(*[f[2] for f in feet])
    dense = ca.densify
    feet_out = [dense(p_feet), dense(ca.jacobian(v_feet, v)), dense(drift_feet)]
    com_out = [dense(c), dense(ca.jacobian(c_dot, v)), dense(c_drift), dense(ca.reshape(R, 9, 1))]
    return [
        ca.Function(f"{n}_dynamics", [q, v], [D, dense(H)], ["q", "v"], ["D", "H"]),
        ca.Function(f"{n}_feet", [q, v], feet_out, ["q", "v"], ["p", "J", "Jdot_v"]),
        ca.Function(f"{n}_com", [q, v], com_out, ["q", "v"], ["c", "J", "Jdot_v", "R_base"]),
        ca.Function(f"{n}_rnea", [q, v, a], [dense(tau)], ["q", "v", "a"], ["tau"]),
        # all of the above at once, the kinematics the three share computed once (common
        # subexpressions merged: 7.3k instructions against 9.1k for the three): the WBC's terms
        ca.Function(f"{n}_all_terms", [q, v], ca.cse([D, dense(H), *feet_out, *com_out]), ["q", "v"],
                    ["D", "H", "p", "J", "Jdot_v", "c", "J_c", "Jdot_v_c", "R_base"]),
    ]
