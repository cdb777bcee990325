"""Base-state estimation for one A1 from what it measures: encoders, the trunk IMU, the gait.

A linear Kalman filter in the world frame (the MIT Cheetah / legged_control filter) with three
changes that the numbers in notebooks/estimator.ipynb justify: the stance foot centre rolls
(a sphere of radius ρ), a stance foot is trusted gradually after touchdown, and a stance
foot whose kinematic velocity disagrees with the filter is down-weighted (it has not landed
yet, or it slips).

State, world frame [m, m/s]:

    x = (p, v, s_1 … s_4) ∈ R¹⁸    base position, base velocity, foot (sphere) centres

Orientation is not estimated: R = R(q_IMU) (world ← trunk) is the IMU's quaternion. The A1's
IMU runs its own attitude filter (gyro + accelerometer; yaw drifts slowly, roll and pitch
are gravity-referenced), and with R given the model below is linear. The IMU sits at the
trunk origin = the base origin, so its accelerometer measures the base's specific force.

Process model (tick Δt [s]; a = R f + g, f the accelerometer [m/s²], g = (0, 0, −9.81)):

    p⁺ = p + Δt v + ½ Δt² a,    v⁺ = v + Δt a,    s_i⁺ = s_i + Δt w_i ρ_roll,i

i.e. x⁺ = F x + B u with F = [[I, Δt I, 0], [0, I, 0], [0, 0, I₁₂]]. A stance foot's centre is
not fixed: with no slip at the contact point, the centre moves with the calf,
ρ_roll,i = ω_calf,i × (0, 0, ρ), ω_calf,i = R (ω + q̇_hip e_x + (q̇_thigh + q̇_calf)(0, cos q_hip,
sin q_hip)) [rad/s] (the A1's hip axis is the trunk's x, thigh and calf axes are parallel). On
a 0.3 m/s trot this is ≈ 2 cm/s forward during stance: ignored, it becomes ≈ 1.5 cm/s of
velocity bias and 0.3–0.5 m of position drift in 30 s. The process noise per tick is diagonal,
Q = Δt diag(σ_p² I, σ_a² I, σ_s,i² I), with σ_s,i² = w_i σ_stance² + (1 − w_i) σ_swing² per foot:
a foot with trust w_i = 0 (swing) moves freely, a trusted stance foot only creeps.

Measurements per foot i, from the leg kinematics at base position 0 (`A1Terms` with q =
(0, q_IMU, joints), v = (0, ω_gyro, q̇)): r_i = R r_i^B (foot from base, world axes) and
u_i = R(ω × r_i^B + ṙ_i^B) (foot velocity relative to the base, world axes):

    s_i − p = r_i                    (every foot: kinematics)
    v       = −u_i + ρ_roll,i        (stance: the foot's contact point does not slip)
    s_i,z   = h_c                    (stance: flat ground at z = 0, h_c = FOOT_RADIUS)

so y = H x with a constant H (28 × 18). Swing feet keep the first row (their huge process
noise makes it move only their own foot state, so a foot lands where the legs say it is); the
other two rows are weighted by the foot's trust w_i ∈ [0, 1] (0 drops them):

    w_i = c_i · min(1, τ_i / T_ramp) · min(1, χ²/d_i²)

with c_i the contact flag (the gait's schedule; fractions allowed), τ_i the time since the
flag rose [s], and d_i² = Σ_j e_ij² / (P_vv,jj + σ_v,j²) the normalized disagreement of foot
i's velocity measurement with the predicted velocity. The ramp and the gate exist because the
schedule is not contact: on the current controller a foot lands 10–20 ms after its scheduled
touchdown, still falling at ≈1.5 m/s, and a soft contact then sinks it by up to 15 mm and lets
it rise again at ≈0.2 m/s over the stance.

Update: with the square-root information S = diag(√w_j / σ_j) (one w_j, σ_j per row) the
whitened measurement G = S H, e = S (y − H x⁻) gives the exact Kalman update with rows of zero
weight dropped and fixed sizes:

    M = G P⁻ Gᵀ + I,   x⁺ = x⁻ + (G P⁻)ᵀ M⁻¹ e,   P⁺ = P⁻ − (G P⁻)ᵀ M⁻¹ (G P⁻)

(M ⪰ I: always well conditioned; one 28 × 28 Cholesky solve per tick).

Noise (`KfNoise`; σ per sample for measurements, densities for the process): the values are
the sensors' (backends.mujoco_backend.SensorNoise: gyro 0.005 rad/s, accelerometer 0.04 m/s²,
orientation 0.002 rad, encoders 1e-4 rad and 0.02 rad/s) propagated through the legs and then
widened for what is not white: accelerometer bias (0.05 m/s²) and attitude error (0.002 rad ·
g ≈ 0.02 m/s²) in the process, contact compliance and rolling in the stance feet. Output
(`RobotState`, Pinocchio's conventions): q = (p, q_IMU, joints), v = (Rᵀ v, ω_gyro, q̇): the
linear velocity in the BASE frame, the angular velocity and joints as measured.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

from safecoop.models import a1
from safecoop.models.world import GRAVITY

from .backends.base import Measurement, RobotState
from .library import A1Terms

NX, NY = 18, 28
IDX_P, IDX_V = slice(0, 3), slice(3, 6)
ROWS_POS, ROWS_VEL, ROWS_HEIGHT = slice(0, 12), slice(12, 24), slice(24, 28)


@dataclass(frozen=True)
class KfNoise:
    """Standard deviations: process densities (variance Δt σ² per tick) and measurements per sample."""

    # process
    position: float = 0.002  # [m/√s]: p beyond ∫v (integration, the IMU's 1 ms lag)
    accelerometer: float = 0.3  # [m/s²·√s]: white 0.0013 m/s²·√s + bias 0.05 + attitude error
    stance_foot: float = 0.005  # [m/√s]: ≈ 2 mm of creep over a 0.15 s stance (compliance, rolling)
    swing_foot: float = 1.0  # [m/√s]: a swing foot moves freely (3 cm per 1 ms tick)
    # measurements
    kinematics: float = 0.002  # [m]: encoders (3e-5 m) + attitude (0.6 mm at 0.3 m) + link lengths
    foot_velocity: float = 0.03  # [m/s] horizontal: encoders 0.02 rad/s · 0.25 m, gyro, creep
    foot_velocity_z: float = 0.1  # [m/s] vertical: the contact's compliance (≈0.2 m/s in MuJoCo)
    foot_height: float = 0.005  # [m]: foot and ground compliance (MuJoCo: 4–15 mm)
    # trust in a scheduled stance foot
    touchdown_ramp: float = 0.03  # [s] from the scheduled touchdown to full trust
    gate: float | None = 16.3  # χ²(3) at 99.9 %: above, a foot's weight falls as χ²/d²; None: off
    # initial uncertainty (reset)
    initial_position: float = 0.01  # [m]
    initial_velocity: float = 0.05  # [m/s]


class LegKalmanFilter:
    """Base position and linear velocity of one A1 from its legs and IMU (see module docstring).

    `terms` must be this filter's own `A1Terms` (it is overwritten every update); `dt` [s] is the
    update period; `position0` [m] the base position at the first update (at rest).
    """

    def __init__(self, terms: A1Terms, dt: float, position0, noise: KfNoise = KfNoise(),
                 foot_height: float = a1.FOOT_RADIUS, rolling_radius: float = a1.FOOT_RADIUS):
        if dt <= 0:
            raise ValueError(f"dt must be positive, got {dt}")
        self.terms, self.dt, self.noise = terms, float(dt), noise
        self.foot_height, self.rolling_radius = float(foot_height), float(rolling_radius)
        n = noise
        self.x = np.zeros(NX)
        self.P = np.zeros((NX, NX))
        self.H = np.zeros((NY, NX))
        for i in range(4):
            self.H[3 * i:3 * i + 3, IDX_P] = -np.eye(3)
            self.H[3 * i:3 * i + 3, 6 + 3 * i:9 + 3 * i] = np.eye(3)
            self.H[12 + 3 * i:15 + 3 * i, IDX_V] = np.eye(3)
            self.H[24 + i, 8 + 3 * i] = 1.0
        # 1/σ per row (before trust) and σ² of the velocity rows for the gate
        self._inv_sigma = np.concatenate([np.full(12, 1 / n.kinematics),
                                          np.tile([1 / n.foot_velocity] * 2 + [1 / n.foot_velocity_z], 4),
                                          np.full(4, 1 / n.foot_height)])
        self._var_vel = np.array([n.foot_velocity, n.foot_velocity, n.foot_velocity_z]) ** 2
        self._q_base = np.concatenate([np.full(3, n.position**2), np.full(3, n.accelerometer**2)]) * dt
        self._q_stance, self._q_swing = n.stance_foot**2 * dt, n.swing_foot**2 * dt
        # preallocated work
        self._qk, self._vk = np.zeros(19), np.zeros(18)
        self._qk[6] = 1.0
        self._y = np.zeros(NY)
        self._s = np.zeros(NY)  # √w / σ per row
        self._G = np.zeros((NY, NX))
        self._GP = np.zeros((NY, NX))
        self._rhs = np.zeros((NY, NX + 1), order="F")
        self._M = np.zeros((NY, NY), order="F")
        self._u = np.zeros(12)
        self._roll = np.zeros((4, 3))
        self._omega_calf = np.zeros((4, 3))
        self._a = np.zeros(3)
        self._ramp_ticks = max(1, int(round(n.touchdown_ramp / dt))) if n.touchdown_ramp > 0 else 0
        self._since = np.zeros(4)  # ticks since the contact flag rose
        self.trust = np.zeros(4)  # w_i of the last update
        self.R = np.eye(3)
        self.ticks = 0
        self.reset(position0)

    # -- public -----------------------------------------------------------------------------
    def reset(self, position, velocity=None) -> None:
        """Restart at base `position` [m] (world) and `velocity` [m/s] (world, default rest)."""
        n = self.noise
        self.x[:] = 0.0
        self.x[IDX_P] = position
        if velocity is not None:
            self.x[IDX_V] = velocity
        self.P[:] = 0.0
        self.P[IDX_V, IDX_V] = n.initial_velocity**2 * np.eye(3)
        # feet are placed by the kinematics at the first update: s_i = p + r_i, so their error
        # is p's plus the kinematics'
        var_p = n.initial_position**2
        self.P[IDX_P, IDX_P] = var_p * np.eye(3)
        for i in range(4):
            f = slice(6 + 3 * i, 9 + 3 * i)
            self.P[f, IDX_P] = self.P[IDX_P, f] = var_p * np.eye(3)
            for j in range(4):
                self.P[f, 6 + 3 * j:9 + 3 * j] = var_p * np.eye(3)
            self.P[f, f] += n.kinematics**2 * np.eye(3)
        self._since[:] = 0.0
        self.trust[:] = 0.0
        self._placed = False

    @property
    def position(self) -> np.ndarray:
        """Base position, world [m]."""
        return self.x[IDX_P].copy()

    @property
    def world_velocity(self) -> np.ndarray:
        """Base linear velocity, world frame [m/s]."""
        return self.x[IDX_V].copy()

    @property
    def feet(self) -> np.ndarray:
        """(4, 3) estimated foot centres, world [m]."""
        return self.x[6:].reshape(4, 3).copy()

    def update(self, measurement: Measurement, contact) -> RobotState:
        """One tick: predict with the accelerometer, correct with the legs. `contact` (4,) is
        the gait's stance flag per leg (1 stance, 0 swing; values in between scale the trust)."""
        m, n, dt = measurement, self.noise, self.dt
        contact = np.asarray(contact, dtype=float)
        x, P = self.x, self.P
        # leg kinematics at base position 0: p_feet = R r_i, J_feet v = R(ω × r_i + ṙ_i)
        qk, vk = self._qk, self._vk
        qk[3:7] = m.quaternion_xyzw
        qk[7:19] = m.joint_q
        vk[3:6] = m.gyro
        vk[6:18] = m.joint_v
        T = self.terms(qk, vk)
        R = self.R
        R[:] = T.R
        np.dot(T.J_feet, vk, out=self._u)
        if not self._placed:  # first update after reset: feet where the legs say
            x[6:] = np.tile(x[IDX_P], 4) + T.p_feet
            self._placed = True
        self._rolling(m)
        # predict the mean: a = R f + g
        a = self._a
        np.dot(R, m.accelerometer, out=a)
        a[2] -= GRAVITY
        x[IDX_P] += dt * x[IDX_V] + 0.5 * dt * dt * a
        x[IDX_V] += dt * a
        # trust per foot: schedule × touchdown ramp × velocity gate
        self._since = np.where(contact > 0, self._since + 1, 0.0)
        w = contact.copy()
        if self._ramp_ticks:
            w *= np.minimum(1.0, self._since / self._ramp_ticks)
        y = self._y
        y[ROWS_VEL] = (self._roll - self._u.reshape(4, 3)).ravel()
        if n.gate is not None:
            e = y[ROWS_VEL].reshape(4, 3) - x[IDX_V]
            d2 = (e * e / (np.diag(P)[IDX_V] + self._var_vel)).sum(axis=1)
            w *= np.minimum(1.0, n.gate / np.maximum(d2, 1e-12))
        self.trust[:] = w
        x[6:] += dt * (w[:, None] * self._roll).ravel()
        # predict the covariance: F P Fᵀ (F = I + Δt E_pv) as a row then a column operation, + Q
        P[IDX_P, :] += dt * P[IDX_V, :]
        P[:, IDX_P] += dt * P[:, IDX_V]
        d = np.einsum("ii->i", P)  # a view of P's diagonal
        d[0:6] += self._q_base
        d[6:] += np.repeat(w * self._q_stance + (1.0 - w) * self._q_swing, 3)
        # measurements and their weights √w/σ
        y[ROWS_POS] = T.p_feet
        y[ROWS_HEIGHT] = self.foot_height
        s = self._s
        s[:] = self._inv_sigma
        sw = np.sqrt(w)
        s[ROWS_VEL] *= np.repeat(sw, 3)
        s[ROWS_HEIGHT] *= sw
        self._correct()
        self.ticks += 1
        return self._state(m)

    # -- internals --------------------------------------------------------------------------
    def _rolling(self, m: Measurement) -> None:
        """ρ_roll,i = ω_calf,i × (0, 0, ρ), world frame [m/s] (into self._roll)."""
        W = self._omega_calf
        hip, thigh, calf = m.joint_q[0::3], m.joint_v[1::3] + m.joint_v[2::3], m.joint_v[0::3]
        W[:] = m.gyro
        W[:, 0] += calf  # hip joint rate (axis e_x)
        W[:, 1] += thigh * np.cos(hip)
        W[:, 2] += thigh * np.sin(hip)
        Ww = W @ self.R.T  # world frame, one row per leg
        rho = self.rolling_radius
        self._roll[:, 0] = rho * Ww[:, 1]
        self._roll[:, 1] = -rho * Ww[:, 0]
        self._roll[:, 2] = 0.0

    def _correct(self) -> None:
        x, P, G, GP, M, rhs, s = self.x, self.P, self._G, self._GP, self._M, self._rhs, self._s
        np.multiply(self.H, s[:, None], out=G)
        np.dot(G, P, out=GP)
        np.dot(GP, G.T, out=M)
        M[np.diag_indices(NY)] += 1.0
        rhs[:, :NX] = GP
        rhs[:, NX] = s * (self._y - self.H @ x)
        _, sol, info = lapack.dposv(M, rhs, overwrite_a=1, overwrite_b=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"Kalman update: dposv info {info}")
        x += GP.T @ sol[:, NX]
        P -= GP.T @ sol[:, :NX]
        P += P.T  # keep P symmetric against round-off
        P *= 0.5

    def _state(self, m: Measurement) -> RobotState:
        q = np.empty(19)
        v = np.empty(18)
        q[0:3] = self.x[IDX_P]
        q[3:7] = m.quaternion_xyzw
        q[7:19] = m.joint_q
        v[0:3] = self.R.T @ self.x[IDX_V]
        v[3:6] = m.gyro
        v[6:18] = m.joint_v
        return RobotState(q, v)
