"""SRB parameters and the nonlinear interconnected SRB plant (no MuJoCo needed).

The plant integrates the same dynamics Γ as the MPC's model (generated from
`codegen/srb_model.py`), evaluated with R_op = R and ξ = 0, so the rotation is exact: R is
propagated on SO(3) by R⁺ = R exp(Δt [ω⁺]×). Velocities are integrated first (semi-implicit
Euler). For two agents the rod multiplier comes from the constraint with Baumgarte
stabilization,

    Λ̈(x, f, λ) + 2 ζ ω_n Λ̇ + ω_n² (Λ − √ψ) = 0,

which is affine in λ: λ = −(Λ̈|_{λ=0} + 2ζω_nΛ̇ + ω_n²(Λ − √ψ)) / (∂Λ̈/∂λ). That λ is then
refined so that the discrete step itself lands on the constraint (SHAKE-style: the secant
method on g(λ) = Λ(x⁺(λ)) − √ψ, where x⁺ depends on λ through ẋ = ẋ|_{λ=0} + ∂ẋ/∂λ λ);
Baumgarte alone leaves O(Δt) drift of a few µm over 10 s at 1 kHz.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from safecoop.models.world import GRAVITY

from .library import FunctionCall, GeneratedLibrary

MOUNT = (0.0, 0.0, 0.05)  # rod mount above the COM, trunk frame [m]


def hat(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues: exp([w]×)."""
    th = np.linalg.norm(w)
    K = hat(w)
    if th < 1e-9:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K


def log_so3(R: np.ndarray) -> np.ndarray:
    """vee(log R) [rad], valid away from rotations by π."""
    c = min(max(0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0), -1.0), 1.0)  # scalar: np.clip costs µs
    th = np.arccos(c)
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return v if th < 1e-9 else v * th / np.sin(th)


def cross3(a, b) -> np.ndarray:
    """a × b for 3-vectors (np.cross's generality costs ≈20 µs a call in the 1 kHz path)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class SrbParams:
    """One agent's physical parameters in the generated layout (manifest:
    libraries.safecoop_srb.layouts.params)."""

    mass: float  # [kg]
    inertia: np.ndarray  # 3×3 about the COM, trunk frame [kg m²]
    gravity: float = GRAVITY
    mount: tuple = MOUNT  # [m]
    nominal_feet: np.ndarray = field(default_factory=lambda: np.zeros((4, 3)))  # from the COM [m]

    @classmethod
    def from_library(cls, library: GeneratedLibrary, mass: float | None = None,
                     mount: tuple = MOUNT) -> "SrbParams":
        """A robot from its URDF: `library` is its full-order library (`load_robot_library`),
        whose manifest entry's 'robot' Pinocchio computed; `mass` overrides the URDF's (the
        A1's 13.741 kg; inertia scaled with it)."""
        robot = library.entry["robot"]
        inertia = np.array(robot["inertia"])
        if mass is not None:
            inertia = inertia * (mass / robot["mass"])
        # Standing feet relative to the COM, shifted so their centroid is under it: a diagonal
        # pair then supports the COM on its line (the URDF's COM is 1 cm behind the hips' centre).
        feet = np.array(robot["feet_from_com"])
        feet[:, :2] -= feet[:, :2].mean(axis=0)
        return cls(mass=mass or robot["mass"], inertia=inertia, mount=tuple(mount), nominal_feet=feet)

    def vector(self) -> np.ndarray:
        I = self.inertia
        return np.array([self.mass, I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2],
                         self.gravity, *self.mount, 0.0, 0.0, 0.0])  # the known force F_i: none
        # (an input, not a property of the robot: `SrbMpc.set_known_forces` writes the MPC's copy)


def stacked_vector(params) -> np.ndarray:
    """The generated `params` input for a sequence of agents (the pair: agent 1's, agent 2's)."""
    return np.concatenate([p.vector() for p in params])


def per_agent(params, n: int) -> tuple:
    """One SrbParams per agent: a single SrbParams means every agent is the same robot."""
    agents = (params,) * n if isinstance(params, SrbParams) else tuple(params)
    if len(agents) != n:
        raise ValueError(f"expected SRB parameters for {n} agents, got {len(agents)}")
    return agents


class SrbPlant:
    """n_agents SRBs (1, or 2 joined by the rod); state p, v [world], R, ω [body]."""

    def __init__(self, library: GeneratedLibrary, params: SrbParams, positions: np.ndarray,
                 rotations: np.ndarray | None = None, rod_length: float | None = None,
                 baumgarte: tuple[float, float] = (300.0, 1.0)):
        self.n = len(positions)
        if self.n not in (1, 2):
            raise ValueError("the SRB plant has 1 or 2 agents")
        self.params = params
        self._mounts = np.array([p.mount for p in per_agent(params, self.n)])  # per agent [m]
        self.p = np.array(positions, dtype=float).reshape(self.n, 3)
        self.v = np.zeros((self.n, 3))
        self.R = np.array(rotations, dtype=float) if rotations is not None else np.tile(np.eye(3), (self.n, 1, 1))
        self.w = np.zeros((self.n, 3))
        self.rod_length = rod_length
        self.omega_n, self.zeta = baumgarte
        self.lam = 0.0
        self._call = FunctionCall(library, "srb_pair_dynamics" if self.n == 2 else "srb_single_dynamics")
        self._call.inputs[-1][:] = stacked_vector(per_agent(params, self.n))

    def state(self) -> np.ndarray:
        """x with ξ = 0 (the operating point R_op = R): (p, v, 0, ω) per agent."""
        x = np.zeros((self.n, 12))
        x[:, 0:3], x[:, 3:6], x[:, 9:12] = self.p, self.v, self.w
        return x.ravel()

    def R_op(self) -> np.ndarray:
        return np.concatenate([R.ravel(order="F") for R in self.R])

    def mount_points(self) -> np.ndarray:
        return self.p + np.einsum("nij,nj->ni", self.R, self._mounts)

    def _evaluate(self, f, feet, contact):
        call = self._call
        if self.n == 2:
            x, fi, lam, ft, ct, Rop = call.inputs[:6]
            lam[:] = 0.0
        else:
            x, fi, ft, ct, Rop = call.inputs[:5]
        x[:], fi[:], ft[:], ct[:], Rop[:] = self.state(), f, feet, contact, self.R_op()
        return call()

    def rates(self, f: np.ndarray, feet: np.ndarray, contact: np.ndarray) -> np.ndarray:
        """ẋ (ξ̇ = ω) and, for the pair, λ from the Baumgarte-stabilized constraint."""
        out = self._evaluate(f, feet, contact)
        if self.n == 1:
            return out[0].ravel().copy()
        xdot, L, Ld, Ldd, dxdot_dlam, dLdd_dlam = out
        err = L[0, 0] - self.rod_length
        self.lam = -(Ldd[0, 0] + 2 * self.zeta * self.omega_n * Ld[0, 0]
                     + self.omega_n**2 * err) / dLdd_dlam[0, 0]
        return xdot.ravel() + dxdot_dlam.ravel() * self.lam

    def _advance(self, dt, xdot):
        """Semi-implicit Euler on (p, v, R, ω); returns the new state without storing it."""
        xdot = xdot.reshape(self.n, 12)
        v = self.v + dt * xdot[:, 3:6]
        w = self.w + dt * xdot[:, 9:12]
        p = self.p + dt * v
        R = np.array([self.R[i] @ exp_so3(dt * w[i]) for i in range(self.n)])
        return p, v, R, w

    def _rod_after(self, dt, xdot):
        p, _, R, _ = self._advance(dt, xdot)
        m = p + np.einsum("nij,nj->ni", R, self._mounts)
        return np.linalg.norm(m[0] - m[1]) - self.rod_length

    def step(self, dt: float, f: np.ndarray, feet: np.ndarray, contact: np.ndarray) -> None:
        xdot = self.rates(f, feet, contact)
        if self.n == 2:
            xdot = self._shake(dt, xdot)
        self.p, self.v, self.R, self.w = self._advance(dt, xdot)

    def _shake(self, dt, xdot):
        """Correct λ so the step lands on Λ = √ψ (secant method, ≤ 4 iterations)."""
        d_lam = self._call.outputs[4].ravel()  # ∂ẋ/∂λ from the evaluation in `rates`
        lam0 = self.lam
        g0 = self._rod_after(dt, xdot)
        if abs(g0) < 1e-13:
            return xdot
        lam1 = lam0 + 1e-3 * max(1.0, abs(lam0))
        g1 = self._rod_after(dt, xdot + d_lam * (lam1 - lam0))
        for _ in range(4):
            if g1 == g0:
                break
            lam0, lam1, g0 = lam1, lam1 - g1 * (lam1 - lam0) / (g1 - g0), g1
            g1 = self._rod_after(dt, xdot + d_lam * (lam1 - self.lam))
            if abs(g1) < 1e-13:
                break
        xdot = xdot + d_lam * (lam1 - self.lam)
        self.lam = lam1
        return xdot

    def rod_forces(self) -> np.ndarray:
        """Force of the rod on each agent [N] at the last `rates` call."""
        m = self.mount_points()
        d = m[0] - m[1]
        return np.array([d * self.lam, -d * self.lam])
