"""Base-state estimation for one quadruped from what it measures: encoders, the trunk IMU, the gait.

The MIT Cheetah / legged_control linear Kalman filter in the world frame, plus an accelerometer
bias, a rolling foot, and a per-foot trust that does not take the gait's schedule for contact
(notebooks/estimator.ipynb derives and checks the model; the numbers below are from MuJoCo runs).

Attitude (not a filter state). The A1's IMU runs its own attitude filter, so its quaternion
q_IMU (world ← trunk) is taken as the orientation; it is only smoothed around the gyro's
propagation, q ← q ⊗ (½ω Δt, 1), q ← normalize(q + k (q_IMU − q)), k = Δt/τ_att: the gyro
carries the motion, q_IMU the level, and white quaternion noise falls by √(k/2) (MuJoCo's
0.002 rad per axis → 0.3 mrad at τ_att = 20 ms; the lag is gyro bias · τ_att ≈ 0.06 mrad).
The gyro's constant bias b_g is removed first, ω = ω_gyro − b̂_g, and estimated as the integral
of the smoothed attitude's disagreement with q_IMU (a Mahony-style complementary filter):
b̂_g ← b̂_g − Δt k_b e, e = 2 vec(q* ⊗ q_IMU) [rad], k_b = 1/(τ_att T_b). Without it, a roll or
pitch bias b corrupts every stance foot's velocity row by b × r (≈ b · 0.25 m): MuJoCo's
0.003 rad/s bias made 1.8 of the 2.6 cm of paper-4's estimate error after 40 s. With a bias of
0.006 rad/s the error after 60 s was 2.9 cm at T_b = 20 s, 1.7 cm at 5 s and 1.3 cm at 2 s
(the default; measured, paper-4).
With R = R(q) given, the rest of the model is linear. The IMU sits at the trunk origin = the
base origin, so the accelerometer reads the base's specific force f = Rᵀ(a − g) [m/s²].

State (world frame unless noted):

    x = (p, v, s_1 … s_4, b) ∈ R²¹    base position [m], base velocity [m/s], foot (sphere)
                                      centres [m], accelerometer bias (trunk frame) [m/s²]

Process (tick Δt [s], g = (0, 0, −9.81) m/s²):

    a = R (f − b) + g
    p⁺ = p + Δt v + ½Δt² a,   v⁺ = v + Δt a,   s_i⁺ = s_i + Δt w_i u_roll,i,   b⁺ = b

so F = I + [Δt E_pv − ½Δt² R E_pb − Δt R E_vb] (E_xy: identity block from y into x). A stance
foot's centre rolls: the contact point does not slip, so the centre moves with the calf,
u_roll,i = ω_calf,i × (0, 0, ρ_roll), ω_calf,i = R (ω + q̇_hip e_x + (q̇_thigh + q̇_calf)
(0, cos q_hip, sin q_hip)) [rad/s] (the hip axis is the trunk's x; thigh and calf axes are
parallel), ρ_roll = the loaded ball's effective rolling radius, its centre's distance to the
contact point (final horizontal error after 30 s at 0.3 m/s / 15 s at 0.5 m/s in MuJoCo,
replayed: 0.68/0.58 m without rolling, 0.32/0.28 m at 10 mm; with today's landing, 0.023 m at
the unloaded 20 mm and 0.005 m at 19.5 mm).

ρ_roll scales the odometry, and the pair walks slower than that fit. Over the certificate's
randomized pair runs (`certificate-pair.toml`, mean speed 0.1 m/s) the filter at ρ_roll = h_c
put the robots ahead of the truth, along their travel, by 0.26 % (σ 0.16 %) of the distance
walked (draws 900–929; at 18.6 mm: 0.06 % behind) and by 0.30 % (draws 900–909; at 19.0 mm:
0.12 %): 0.35–0.37 % per mm of ρ_roll. A stance foot's centre moves ρ_roll Δθ_calf while the
trunk passes over it, and the calf turns by about the stride over the hip height (0.25 m), so
the prediction is 0.4 %/mm. The error is not a pure scale: a lone A1 walking 25 s at 0.1 m/s
ends 0.39 % ahead at 19.5 mm and 0.05 % at 18.7 mm, at 0.3 m/s 0.07 % ahead and 0.26 % behind,
i.e. a forward drift of about 0.5 mm per second of trotting plus a scale. Its cause is not
found: MuJoCo's ball sinks only 0.1–0.35 mm at 30–135 N (so it is not the load), and weighting
a stance foot's trust by its normal force made it worse (0.37 %). A simulated robot's filter
uses ρ_roll = h_c − 0.8 mm = 18.7 mm, which fits the pair's speeds (on draws 930–959, unseen by
the fit: 0.02 % ± 0.16 % behind), and costs a lone A1 at 0.3 m/s 0.26 % of its distance
(`stacks.estimators`, with its other simulated values). Process noise per tick,
diagonal: Q = Δt diag(σ_p², σ_a², σ_s,i² (per foot), σ_b²) with σ_s,i² = w_i σ_stance² +
(1 − w_i) σ_swing², plus the odometry's dV below on x and y: a foot of trust 0 moves freely, a
trusted stance foot only creeps.

The odometry's error comes with the steps (slips, landings, the rolling feet), not with the
time: over the certificate's randomized pair runs the error grew with the distance walked s,
as a scale error over the first metre or two (rms ∝ s) and more slowly after. Modelled as a
velocity error that is a Gauss–Markov process over the distance (σ_o of the speed, correlated
over λ metres), its position error has the variance

    V(s) = 2 σ_o² λ² (s/λ − 1 + e^{−s/λ})   (≈ σ_o² s² for s ≪ λ, ≈ 2 σ_o² λ s for s ≫ λ)

per horizontal axis. The filter adds its increment dV = 2 σ_o² λ (1 − e^{−s/λ}) ds to P_xx and
P_yy each tick, ds = ‖v̂_xy‖ Δt, s counted from the reset or the last pose fix (`travelled`):
the variance the error has, not its correlation with the velocity (no state is added), and
nothing while standing.

Measurements per foot i, from the legs at base position 0 (`RobotTerms` with q = (0, q, joints),
v = (0, ω_gyro, q̇)): r_i = R r_i^B (foot from base, world axes) and u_i = R(ω × r_i^B + ṙ_i^B)
(foot velocity relative to the base, world axes):

    s_i − p = r_i                  every foot (kinematics)
    v       = −u_i + u_roll,i      stance: the contact point does not slip
    s_i,z   = h_c                  stance: flat ground at z = 0; h_c = `stance_foot_height`

i.e. y = H x with a constant H (28 × 21). Swing feet keep the first row (their large process
noise makes it move only their own foot, so a foot lands where its leg says). The other rows
are weighted by the trust w_i ∈ [0, 1] (0 drops them):

    w_i = c_i · clip((τ_i − T_land) / T_ramp, 0, 1) · min(1, χ²/d_i²),  d_i² = Σ_j e_ij² / (P_vv,jj + σ_g,j²)

with c_i the contact flag (sensed: `locomotion.Legs.sense`; a robot without foot sensors
passes the schedule; a pair on a floor that may be more slippery than its controllers assume
drops the feet pressed beyond the floor's lowest friction: `within_friction`), τ_i the time
since it rose [s], e_i = (−u_i + u_roll,i) − v⁻ the no-slip residual and σ_g = (σ_v, σ_v, σ_g,z). The ramp T_ramp = 50 ms lets a landing foot in
gradually while it settles. The delay T_land waits for a landing the flag cannot see: with the
schedule as the flag and the earlier swing (feet landing ≈12 ms late at ≈1.5 m/s, recoiling
for ≈30 ms) 20 ms was best; with sensed contact and feet arriving at 0.3 m/s it is 0
(replayed, 30 s at 0.3 m/s: 0.005 m final error at 0, 0.008 m at 10 ms, 0.011 m at 20 ms). The gate (tight in z: a foot that still rises is not settled,
σ_g,z = 3 cm/s) changes nothing on these runs; it is there for feet that do slip (a push, a
foot that lands on an edge): a stance foot whose no-slip residual is improbable loses its
weight. The vertical no-slip row
itself is weak (σ_vz = 0.5 m/s): v_z comes from the accelerometer and the height rows.

Update, with the square-root information S = diag(√w_j / σ_j) per row, G = S H and the
whitened innovation e = S (y − H x⁻) — the exact Kalman update with zero-weight rows dropped,
at fixed sizes:

    M = G P⁻ Gᵀ + I,   x⁺ = x⁻ + (G P⁻)ᵀ M⁻¹ e,   P⁺ = P⁻ − (G P⁻)ᵀ M⁻¹ (G P⁻)

(M ⪰ I is always well conditioned: one 28 × 28 Cholesky solve per tick, here in numpy). The whole
update runs in the robot's generated C by default (`_GeneratedUpdate`), which applies the
whitened rows one at a time, each a scalar update of the running (x, P) — the same update, as
the rows' noises are independent: ≈ 4 µs in C, 17 µs through Python, against ≈ 140 µs for the
numpy reference below, the same state to 2.3e-14 m.

Noise (`KfNoise`): σ per sample for measurements, densities for the process. They start from
the sensors (backends.mujoco_backend.SensorNoise: gyro 0.005 rad/s, accelerometer 0.04 m/s²
(0.0013 m/s²·√s), orientation 0.002 rad, encoders 1e-4 rad and 0.02 rad/s) propagated through
the legs, and are widened for what is not white: the accelerometer's bias is a state (with
the bias MuJoCo draws (σ 0.05 m/s² per axis) it changes nothing measurable; it is there for a real IMU),
its attitude-error term (0.3 mrad · g) and the 1 ms IMU lag sit in σ_a; contact compliance,
rolling and slip set the stance-foot rows. Measured for consistency (`consistency`: NEES, the
3σ disc) over the certificate's randomized pair runs, a simulated robot's filter creeps less
(σ_stance = 0.002 m/√s: at 0.005, P grew ≈ 6× faster than the error's square) and starts from
the exact start (1 mm). With σ_p = 2 mm/√s alone P grew with the time while the error grew
with the distance (NEES 0.5–0.8 of 2, rising from 15 to 30 s); a simulated robot's filter takes
the odometry's error over the distance above instead (σ_o = 0.21 %, λ = 1.5 m) and keeps
σ_p = 0.3 mm/√s (`stacks.estimators`; chosen and checked on draws of the certificate's envelope
under another seed, notebooks/estimator.ipynb). The model's shape is not quite the error's: on
the choosing draws its best fit leaves robot 1's NEES 16–18 % higher at 30 s than at 15 and 45 s. The error has a heavy tail (runs with 2.5–3 ms
of torque latency drift more) that no Gaussian noise level fits: the disc, not the band, is what
the planner's margin needs. A real robot keeps σ_p = 2 mm/√s and no odometry term: nothing here
was fitted on hardware.

Output (`RobotState`, Pinocchio's conventions): q = (p, q, joints), v = (Rᵀ v, ω_gyro, q̇) — the
linear velocity in the BASE frame, the angular velocity and the joints as measured. Nothing
here reads the simulator: the estimator sees only `Measurement`s and contact flags.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

from safecoop.models import robot as robots
from safecoop.models.world import GRAVITY

from .backends.base import Measurement, RobotState
from .library import RobotTerms

NX, NY = 21, 28
IDX_P, IDX_V, IDX_FEET, IDX_B = slice(0, 3), slice(3, 6), slice(6, 18), slice(18, 21)
ROWS_POS, ROWS_VEL, ROWS_HEIGHT = slice(0, 12), slice(12, 24), slice(24, 28)

# A loaded foot's centre sits this far below its ball's radius [m]: the 20 mm ball sinks
# 0.2–0.8 mm into the ground contact of `mujoco_scene` (the A1's rubber foot compresses by about
# as much).
FOOT_SINK = 0.0005


def stance_foot_height(robot: robots.Robot) -> float:
    """h_c [m]: a loaded foot's centre above flat ground (the rolling radius ρ_roll by default)."""
    return robot.foot_radius - FOOT_SINK


_stance_foot_height = stance_foot_height  # for `LegKalmanFilter`, whose argument has the name



@dataclass(frozen=True)
class KfNoise:
    """Process densities (variance Δt σ² per tick) and measurement σ per sample."""

    # process
    position: float = 0.002  # [m/√s]: p beyond ∫v (the ½Δt² a step, the IMU's 1 ms lag)
    # the odometry's velocity error over the distance walked (module docstring): σ_o, a
    # fraction of the speed per axis (0: none), correlated over odometry_length [m]
    odometry: float = 0.0
    odometry_length: float = 1.0
    accelerometer: float = 0.05  # [m/s²·√s]: white 0.0013 + attitude error (0.3 mrad · g) + lag
    accelerometer_bias_walk: float = 1e-3  # [m/s²/√s]: slow bias drift
    # [m/√s]: ≈2 mm of creep over a 0.15 s stance (a simulated robot's filter is given 0.002:
    # `stacks.estimators`, the module docstring)
    stance_foot: float = 0.005
    # [m/√s] a foot of a robot standing at rest (`set_standing`): nothing lands, nothing creeps —
    # the zero-velocity update; measured: 60 s standing moved the estimate < 1 mm against the truth
    standing_foot: float = 1e-4
    swing_foot: float = 1.0  # [m/√s]: a swing foot moves freely (3 cm per 1 ms tick)
    # measurements
    kinematics: float = 0.002  # [m]: encoders (3e-5 m), attitude (0.1 mm at 0.3 m), link lengths
    foot_velocity: float = 0.02  # [m/s] horizontal: encoders 0.02 rad/s · 0.25 m, gyro, creep
    foot_velocity_z: float = 0.5  # [m/s] vertical: a stance foot rises at up to 0.2 m/s (compliance)
    foot_height: float = 0.005  # [m]: sinkage varies 4–14 mm over a stance in MuJoCo
    # attitude smoothing (0: the IMU quaternion as is)
    attitude_time_constant: float = 0.02  # [s]
    # the gyro's bias, the integral of the attitude's disagreement with the IMU quaternion, over
    # this time constant [s] (0: not estimated): k_b = 1 / (τ_att · T_b)
    gyro_bias_time_constant: float = 2.0
    # trust in a scheduled stance foot
    touchdown_delay: float = 0.0  # [s] after the contact flag rises before any trust (a landing
    # lag; 0 for sensed contact, ≈0.02 when the flag is the schedule: module docstring)
    touchdown_ramp: float = 0.05  # [s] from there to full trust (0: none)
    gate: float | None = 16.3  # χ²(3) at 99.9 %; above it a foot's weight falls as χ²/d² (None: off)
    gate_velocity_z: float = 0.03  # [m/s]: σ of the vertical no-slip residual in the gate
    # initial uncertainty (reset)
    initial_position: float = 0.01  # [m]: a robot placed at its start by hand (simulated: `stacks.estimators`)
    initial_velocity: float = 0.05  # [m/s]
    initial_accelerometer_bias: float = 0.1  # [m/s²] per axis (2σ of 0.05); 0: no bias estimate


class LegKalmanFilter:
    """Base position and linear velocity of one quadruped from its legs and IMU (module docstring).

    `terms` must be this filter's own `RobotTerms` (it is overwritten every update), `dt` [s] the
    update period, `position0` [m] the base position (world) at the first update, at rest.
    `stance_foot_height` [m] is a stance foot centre's height above the ground (h_c),
    `rolling_radius` [m] the effective radius its centre rolls on (both default to the robot's
    h_c, the robot being the one `terms` belong to; a simulated robot's filter is given 0.8 mm
    less, `stacks.estimators`). `generated` (default): each
    update is one call into the robot's generated library (`safecoop_<robot>_kf_update`, the
    same model in C, on the same arrays); False: the numpy reference below.

    A measurement that carries the robot's clock (`tick` [µs], an `A1Measurement`) is
    integrated over the time since the last one, not over `dt` (generated path): a real-time
    loop that overran a tick skips it (`loop.run`), and integrating 1 ms for 2 ms of motion
    made the twin walk's estimate drift ≈ 7 % of the distance walked. The same state read twice
    (no time passed) is not integrated again.
    """

    def __init__(self, terms: RobotTerms, dt: float, position0, noise: KfNoise = KfNoise(),
                 stance_foot_height: float | None = None, rolling_radius: float | None = None,
                 generated: bool = True):
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        self.terms, self.dt, self.noise = terms, float(dt), noise
        h_c = _stance_foot_height(robots.load(terms.library.name.removeprefix("safecoop_")))
        stance_foot_height = h_c if stance_foot_height is None else stance_foot_height
        rolling_radius = h_c if rolling_radius is None else rolling_radius
        self.stance_foot_height, self.rolling_radius = float(stance_foot_height), float(rolling_radius)
        n = noise
        self.x = np.zeros(NX)
        self.P = np.zeros((NX, NX))
        self._P_diag = self.P.reshape(-1)[::NX + 1]  # a view: P is only ever updated in place
        self.H = np.zeros((NY, NX))
        for i in range(4):
            self.H[3 * i:3 * i + 3, IDX_P] = -np.eye(3)
            self.H[3 * i:3 * i + 3, 6 + 3 * i:9 + 3 * i] = np.eye(3)
            self.H[12 + 3 * i:15 + 3 * i, IDX_V] = np.eye(3)
            self.H[24 + i, 8 + 3 * i] = 1.0
        self.F = np.eye(NX)
        self.F[IDX_P, IDX_V] = dt * np.eye(3)
        # 1/σ per row before trust; σ_g² of the gate
        self._inv_sigma = np.concatenate([np.full(12, 1 / n.kinematics),
                                          np.tile([1 / n.foot_velocity] * 2 + [1 / n.foot_velocity_z], 4),
                                          np.full(4, 1 / n.foot_height)])
        self._var_gate = np.array([n.foot_velocity, n.foot_velocity, n.gate_velocity_z]) ** 2
        self._q_base = np.concatenate([np.full(3, n.position**2), np.full(3, n.accelerometer**2)]) * dt
        self._q_stance, self._q_swing = n.stance_foot**2 * dt, n.swing_foot**2 * dt
        self._q_bias = n.accelerometer_bias_walk**2 * dt if n.initial_accelerometer_bias > 0 else 0.0
        self._delay_ticks, self._ramp_ticks = n.touchdown_delay / dt, n.touchdown_ramp / dt
        # preallocated work
        self._qk, self._vk = np.zeros(19), np.zeros(18)
        self._y, self._s = np.zeros(NY), np.zeros(NY)  # measurements, √w/σ per row
        self._G, self._GP = np.zeros((NY, NX)), np.zeros((NY, NX))
        self._FP = np.zeros((NX, NX))
        self._M = np.zeros((NY, NY))
        self._rhs = np.zeros((NY, NX + 1), order="F")
        self._u = np.zeros(12)
        self._roll = np.zeros((4, 3))
        self._a = np.zeros(3)
        self._since = np.zeros(4)  # ticks since each contact flag rose
        self.trust = np.zeros(4)  # w_i of the last update
        self.R = np.eye(3)  # attitude of the last update, world ← trunk
        self._quat = np.array([0.0, 0.0, 0.0, 1.0])
        self.gyro_bias = np.zeros(3)  # b_g, trunk frame [rad/s] (module docstring)
        if not (np.isfinite(n.odometry_length) and n.odometry_length > 0):  # inf: 0 · inf = NaN in P
            raise ValueError(f"odometry_length must be a finite length > 0 [m], got {n.odometry_length}")
        if not (np.isfinite(n.odometry) and n.odometry >= 0):
            raise ValueError(f"odometry must be a finite fraction of the speed ≥ 0, got {n.odometry}")
        self.travelled = np.zeros(1)  # s [m] since the reset or the last pose fix (C writes it too)
        self._gyro_bias_gain = (1.0 / (n.attitude_time_constant * n.gyro_bias_time_constant)
                                if n.attitude_time_constant > 0 and n.gyro_bias_time_constant > 0 else 0.0)
        self.ticks = 0
        self._generated = _GeneratedUpdate(self) if generated else None
        self.reset(position0)

    # -- public -------------------------------------------------------------------------------
    def reset(self, position, velocity=None) -> None:
        """Restart at base `position` [m] and `velocity` [m/s] (world; default at rest)."""
        n = self.noise
        self.x[:] = 0.0
        self.x[IDX_P] = position
        if velocity is not None:
            self.x[IDX_V] = velocity
        P = self.P
        P[:] = 0.0
        # the first update puts the feet at s_i = p + r_i: their error is p's plus the kinematics'
        var_p = n.initial_position**2 * np.eye(3)
        for i in (0, 6, 9, 12, 15):  # p and the four feet
            for j in (0, 6, 9, 12, 15):
                P[i:i + 3, j:j + 3] = var_p
        P[IDX_FEET, IDX_FEET] += n.kinematics**2 * np.eye(12)
        P[IDX_V, IDX_V] = n.initial_velocity**2 * np.eye(3)
        P[IDX_B, IDX_B] = n.initial_accelerometer_bias**2 * np.eye(3)
        self._since[:] = 0.0
        self.trust[:] = 0.0
        self.gyro_bias[:] = 0.0
        self.travelled[:] = 0.0
        self._placed = False
        self._attitude_ready = False
        if self._generated is not None:
            self._generated.io.placed = self._generated.io.attitude_ready = 0
            self._generated._tick, self._generated.io.dt = None, self.dt

    def set_standing(self, standing: bool) -> None:
        """A robot standing at rest (all feet down, `rest.RestPolicy`) has feet that stay where
        they are: their process noise falls from `stance_foot` to `standing_foot`, and the
        stance rows (no slip, the kinematics to fixed feet) become a zero-velocity update that
        stops the odometry's drift and the covariance's growth. False: trotting again."""
        n = self.noise
        self._q_stance = (n.standing_foot if standing else n.stance_foot) ** 2 * self.dt
        if self._generated is not None:
            self._generated.io.q_stance = self._q_stance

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
        """(4, 3) foot centres, world [m]."""
        return self.x[IDX_FEET].reshape(4, 3).copy()

    @property
    def accelerometer_bias(self) -> np.ndarray:
        """Accelerometer bias, trunk frame [m/s²]."""
        return self.x[IDX_B].copy()

    def leg_kinematics(self, measurement: Measurement, quaternion_xyzw=None) -> tuple[np.ndarray, np.ndarray]:
        """(4, 3) r_i = R r_i^B [m] and (4, 3) u_i = R(ω × r_i^B + ṙ_i^B) [m/s]: each foot centre
        relative to the base, world axes, from the legs and the gyro alone, at the attitude
        `quaternion_xyzw` (default: the IMU's). Overwrites `terms`, not the filter."""
        T = self._legs(measurement, measurement.quaternion_xyzw if quaternion_xyzw is None else quaternion_xyzw)
        return T.p_feet.reshape(4, 3).copy(), (T.J_feet @ self._vk).reshape(4, 3)

    @staticmethod
    def calf_angular_velocity(measurement: Measurement, gyro=None) -> np.ndarray:
        """(4, 3) each calf's angular velocity, trunk frame [rad/s]: ω + q̇_hip e_x +
        (q̇_thigh + q̇_calf)(0, cos q_hip, sin q_hip), ω = `gyro` (default the measured)."""
        m = measurement
        W = np.empty((4, 3))
        q_hip = m.joint_q[0::3]
        rate_pitch = m.joint_v[1::3] + m.joint_v[2::3]  # thigh and calf turn about one axis
        W[:] = m.gyro if gyro is None else gyro
        W[:, 0] += m.joint_v[0::3]
        W[:, 1] += rate_pitch * np.cos(q_hip)
        W[:, 2] += rate_pitch * np.sin(q_hip)
        return W

    def update(self, measurement: Measurement, contact) -> RobotState:
        """One tick: predict with the accelerometer, correct with the legs. `contact` (4,) is the
        gait's stance flag per leg (1 stance, 0 swing; values in between scale the trust)."""
        if self._generated is not None:
            if self._generated(measurement, contact):
                self.ticks += 1
            return self.state(measurement)
        m, n, dt = measurement, self.noise, self.dt
        contact = np.asarray(contact, dtype=float)
        x, P = self.x, self.P
        gyro = m.gyro - self.gyro_bias  # this tick's bias, before `_attitude` updates it (as C)
        T = self._legs(m, self._attitude(m, gyro), gyro)
        R = self.R
        R[:] = T.R
        np.dot(T.J_feet, self._vk, out=self._u)
        if not self._placed:  # first update after a reset: the feet are where the legs say
            x[IDX_FEET] = np.tile(x[IDX_P], 4) + T.p_feet
            self._placed = True
        self._rolling(m, gyro)
        # predict the mean: a = R (f − b) + g
        a = self._a
        np.dot(R, m.accelerometer - x[IDX_B], out=a)
        a[2] -= GRAVITY
        x[IDX_P] += dt * x[IDX_V] + 0.5 * dt * dt * a
        x[IDX_V] += dt * a
        # trust: schedule × touchdown ramp × no-slip gate (against the predicted velocity)
        y = self._y
        y[ROWS_VEL] = (self._roll - self._u.reshape(4, 3)).ravel()
        self._since[:] = np.where(contact > 0, self._since + 1.0, 0.0)
        w = contact.copy()
        settled = self._since - self._delay_ticks
        w *= np.clip(settled / self._ramp_ticks, 0.0, 1.0) if self._ramp_ticks > 0 else settled > 0
        if n.gate is not None:
            e = y[ROWS_VEL].reshape(4, 3) - x[IDX_V]
            d2 = (e * e / (self._P_diag[IDX_V] + self._var_gate)).sum(axis=1)
            w *= np.minimum(1.0, n.gate / np.maximum(d2, 1e-12))
        self.trust[:] = w
        x[IDX_FEET] += dt * (w[:, None] * self._roll).ravel()
        # predict the covariance: F P Fᵀ + Q
        F = self.F
        F[IDX_P, IDX_B] = -0.5 * dt * dt * R
        F[IDX_V, IDX_B] = -dt * R
        np.dot(F, P, out=self._FP)
        np.dot(self._FP, F.T, out=P)
        d = self._P_diag
        d[0:6] += self._q_base
        ds = dt * np.hypot(x[3], x[4])  # the odometry's error over the distance (module docstring)
        d[0:2] += 2.0 * n.odometry**2 * n.odometry_length * (1.0 - np.exp(-self.travelled[0] / n.odometry_length)) * ds
        self.travelled[0] += ds
        d[IDX_FEET] += np.repeat(w * self._q_stance + (1.0 - w) * self._q_swing, 3)
        d[IDX_B] += self._q_bias
        # measurements and their weights √w/σ
        y[ROWS_POS] = T.p_feet
        y[ROWS_HEIGHT] = self.stance_foot_height
        s = self._s
        s[:] = self._inv_sigma
        sw = np.sqrt(w)
        s[ROWS_VEL] *= np.repeat(sw, 3)
        s[ROWS_HEIGHT] *= sw
        self._correct()
        self.ticks += 1
        return self.state(m)

    # -- internals ----------------------------------------------------------------------------
    def _attitude(self, m: Measurement, gyro: np.ndarray) -> np.ndarray:
        """q ← normalize(q ⊗ (½ω Δt, 1) + k (q_IMU − q)), k = Δt/τ_att (x, y, z, w), ω = `gyro`
        (bias removed); and the bias's integral b_g ← b_g − Δt k_b e, e = 2 vec(q* ⊗ q_IMU)."""
        q = self._quat
        tau = self.noise.attitude_time_constant
        if tau <= 0 or not self._attitude_ready:
            q[:] = m.quaternion_xyzw
            self._attitude_ready = True
            return q
        hx, hy, hz = 0.5 * self.dt * gyro
        x, y, z, w = q
        q[0], q[1], q[2], q[3] = (x + w * hx + y * hz - z * hy, y + w * hy + z * hx - x * hz,
                                  z + w * hz + x * hy - y * hx, w - x * hx - y * hy - z * hz)
        target = m.quaternion_xyzw
        sign = 1.0 if np.dot(q, target) >= 0 else -1.0  # the same hemisphere
        if self._gyro_bias_gain > 0:  # vec(q* ⊗ m), q = (v, w): w_q v_m − w_m v_q − v_q × v_m
            e = q[3] * target[0:3] - target[3] * q[0:3] - np.cross(q[0:3], target[0:3])
            self.gyro_bias -= 2.0 * sign * self.dt * self._gyro_bias_gain * e
        k = min(1.0, self.dt / tau)
        q += k * (sign * target - q)
        q /= np.sqrt(np.dot(q, q))
        return q

    def _legs(self, m: Measurement, quaternion_xyzw, gyro=None) -> RobotTerms:
        """The terms at base position 0: p_feet = r_i, J_feet v = u_i for v = (0, ω, q̇), ω =
        `gyro` (default the measured)."""
        qk, vk = self._qk, self._vk
        qk[3:7] = quaternion_xyzw
        qk[7:19] = m.joint_q
        vk[3:6] = m.gyro if gyro is None else gyro
        vk[6:18] = m.joint_v
        return self.terms(qk, vk)

    def _rolling(self, m: Measurement, gyro: np.ndarray) -> None:
        """u_roll,i = ω_calf,i × (0, 0, ρ_roll), world frame [m/s] (into self._roll)."""
        world = self.calf_angular_velocity(m, gyro) @ self.R.T  # a row per leg
        rho = self.rolling_radius
        self._roll[:, 0] = rho * world[:, 1]
        self._roll[:, 1] = -rho * world[:, 0]

    def _correct(self) -> None:
        x, P, G, GP, M, rhs, s = self.x, self.P, self._G, self._GP, self._M, self._rhs, self._s
        np.multiply(self.H, s[:, None], out=G)
        np.dot(G, P, out=GP)
        np.dot(GP, G.T, out=M)
        M[np.diag_indices(NY)] += 1.0
        rhs[:, :NX] = GP
        rhs[:, NX] = s * (self._y - self.H @ x)
        # M is symmetric: its transpose is the Fortran-ordered array LAPACK takes without a copy
        _, sol, info = lapack.dposv(M.T, rhs, overwrite_a=1, overwrite_b=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"Kalman update: dposv info {info}")
        x += GP.T @ sol[:, NX]
        P -= GP.T @ sol[:, :NX]
        P += P.T  # keep P symmetric against round-off
        P *= 0.5

    def state(self, m: Measurement) -> RobotState:
        """The current estimate as a `RobotState`, with the joints and gyro of `m`."""
        q, v = np.empty(19), np.empty(18)
        q[0:3] = self.x[IDX_P]
        q[3:7] = self._quat
        q[7:19] = m.joint_q
        v[0:3] = self.R.T @ self.x[IDX_V]
        v[3:6] = m.gyro
        v[6:18] = m.joint_v
        return RobotState(q, v)


MAX_INTERVAL = 0.02  # [s] a longer gap between two states is integrated as one nominal dt (a stall)


class _KfIO(ctypes.Structure):
    """`safecoop_<robot>_kf_io` of the generated robot header (field order and types as there)."""

    _p, _d, _i = ctypes.c_void_p, ctypes.c_double, ctypes.c_int
    _fields_ = [("joint_q", _p), ("joint_v", _p), ("gyro", _p), ("accelerometer", _p),
                ("quaternion_xyzw", _p), ("contact", _p), ("dt", _d), ("stance_foot_height", _d),
                ("rolling_radius", _d), ("attitude_time_constant", _d), ("delay_ticks", _d),
                ("ramp_ticks", _d), ("gate", _d), ("var_gate", _p), ("q_base", _p), ("q_stance", _d),
                ("q_swing", _d), ("q_bias", _d), ("inv_sigma", _p), ("x", _p), ("P", _p), ("quat", _p),
                ("since", _p), ("trust", _p), ("R", _p), ("placed", _i), ("attitude_ready", _i),
                ("gyro_bias", _p), ("gyro_bias_gain", _d), ("odometry_var", _d), ("odometry_length", _d),
                ("travelled", _p)]


class _GeneratedUpdate:
    """`LegKalmanFilter.update` as one call into the robot's generated library, on the filter's
    own arrays (x, P, the quaternion, the counters, the trust and R are shared, so
    `fuse_rod_length`, `state` and `reset` see and change what C sees)."""

    def __init__(self, kf: "LegKalmanFilter"):
        library, n = kf.terms.library, kf.noise
        self._inputs = np.zeros(12 + 12 + 3 + 3 + 4 + 4)
        views = np.split(self._inputs, np.cumsum([12, 12, 3, 3, 4]))
        self._measured = self._inputs[0:34]  # all but the contacts
        self._params = [kf._var_gate, kf._q_base, kf._inv_sigma]  # kept alive: C reads them
        for name, array in (("x", kf.x), ("P", kf.P), ("_quat", kf._quat), ("_since", kf._since),
                            ("trust", kf.trust), ("R", kf.R), ("gyro_bias", kf.gyro_bias),
                            ("travelled", kf.travelled)):
            if not (array.flags.c_contiguous and array.dtype == np.float64):
                raise ValueError(f"the filter's {name} must be C-contiguous float64")
        self.io = _KfIO(*(v.ctypes.data for v in views), kf.dt, kf.stance_foot_height, kf.rolling_radius,
                        n.attitude_time_constant, kf._delay_ticks, kf._ramp_ticks,
                        n.gate if n.gate is not None else 0.0, kf._var_gate.ctypes.data,
                        kf._q_base.ctypes.data, kf._q_stance, kf._q_swing, kf._q_bias,
                        kf._inv_sigma.ctypes.data, kf.x.ctypes.data, kf.P.ctypes.data,
                        kf._quat.ctypes.data, kf._since.ctypes.data, kf.trust.ctypes.data,
                        kf.R.ctypes.data, 0, 0, kf.gyro_bias.ctypes.data, kf._gyro_bias_gain,
                        n.odometry**2, n.odometry_length, kf.travelled.ctypes.data)
        self._io = ctypes.byref(self.io)
        fn = getattr(library.lib, f"{library.name}_kf_update")
        fn.restype, fn.argtypes = ctypes.c_int, [ctypes.POINTER(_KfIO)]
        self._fn = fn
        fuse = getattr(library.lib, f"{library.name}_kf_fuse_rod")
        fuse.restype = ctypes.c_double
        fuse.argtypes = [ctypes.c_void_p] * 8 + [ctypes.c_double, ctypes.c_double]
        self._fuse = fuse
        self._arrays = (kf.x.ctypes.data, kf.P.ctypes.data, kf.R.ctypes.data)
        self._dt, self._tick = kf.dt, None  # the nominal period; the robot's clock at the last update

    def fuse_rod(self, other: "_GeneratedUpdate", mount_a, mount_b, length: float, sigma: float) -> float:
        """`fuse_rod_length` in C, on both filters' arrays."""
        xa, Pa, Ra = self._arrays
        xb, Pb, Rb = other._arrays
        return self._fuse(xa, Pa, Ra, mount_a.ctypes.data, xb, Pb, Rb, mount_b.ctypes.data, length, sigma)

    def interval(self, m: Measurement) -> bool:
        """Set the update's dt from the robot's clock, if `m` carries it; False for a state
        already integrated (the same robot tick): no update."""
        tick = getattr(m, "tick", None)
        if tick is not None:
            if self._tick is not None:
                elapsed = ((tick - self._tick) % 2**32) * 1e-6  # the robot's µs clock wraps
                if elapsed == 0.0:
                    return False
                self.io.dt = elapsed if elapsed <= MAX_INTERVAL else self._dt
            self._tick = tick
        return True

    def load(self, m: Measurement) -> None:
        """The measurement into the update's inputs (the contacts, the last 4, are the caller's)."""
        np.concatenate((m.joint_q, m.joint_v, m.gyro, m.accelerometer, m.quaternion_xyzw), out=self._measured)

    def __call__(self, m: Measurement, contact) -> bool:
        """One update; False (nothing done) for a state already integrated (same robot tick)."""
        if not self.interval(m):
            return False
        self.load(m)
        self._inputs[34:38] = contact
        status = self._fn(self._io)
        if status != 0:
            raise np.linalg.LinAlgError(f"generated Kalman update failed with status {status}")
        return True


def within_friction(contact, forces, friction_min: float | None):
    """The contact flags the filter takes as standing still: `contact` (4) without the feet whose
    last ground force f = `forces` (12, [N], the whole-body QP's) left the Coulomb cone of the
    floor's lowest friction μ_min, ‖f_xy‖ > μ_min f_z. Such a foot may have slipped (the
    controllers plan with a larger μ than the floor guarantees), so its no-slip rows would feed
    the slip into the odometry; without them the filter carries the base on the IMU, and its
    covariance grows as that model says. Back inside the cone, the foot re-enters the filter as
    a landed foot does, over the landing ramp (`KfNoise.touchdown_ramp`, 50 ms). None (or not
    > 0): every contact (the floor is as the controllers assume). The team's C tick does the
    same (`within_friction` in team_tick.c)."""
    if friction_min is None or not friction_min > 0:
        return contact
    f = np.asarray(forces, dtype=float).reshape(4, 3)
    return np.asarray(contact, dtype=float) * (np.hypot(f[:, 0], f[:, 1]) <= friction_min * f[:, 2])


ROD_LENGTH_SIGMA = 0.002  # [m]: the rod's stretch (0.1 mm) and both legs' kinematics (2 mm)


def fuse_rod_length(a: LegKalmanFilter, b: LegKalmanFilter, mount, length: float,
                    sigma: float = ROD_LENGTH_SIGMA) -> float:
    """Both filters' means corrected by the rod between them; returns the innovation [m].

    The mounts m_a = p_a + R_a b_a, m_b = p_b + R_b b_b (b = `mount` [m], trunk frame, one for
    both or one per robot; R from each filter's last update) are a rigid rod's `length` L [m] apart: the scalar measurement
    L = ‖m_a − m_b‖ + ν, ν ~ N(0, σ²), with ∂‖m_a − m_b‖/∂p_a = dᵀ = −∂/∂p_b, d the unit
    vector from m_b to m_a. The Kalman gain of the stacked state (x_a, x_b) with the
    block-diagonal prior diag(P_a, P_b):

        S = dᵀP_a,pp d + dᵀP_b,pp d + σ²,   K_a = P_a,·p d / S,   K_b = −P_b,·p d / S,
        x_a ⁺= K_a r,  x_b ⁺= K_b r  (r = L − ‖m_a − m_b‖),

    and P_a, P_b are left as they are (a Schmidt-style update of the means only). The rod
    measures the bases' difference along it, never where the pair is: the joint update would
    make (e_a − e_b)·d small and leave (e_a + e_b)·d as uncertain as before, while each filter
    keeping only its marginal (P_a −= S K_a K_aᵀ), repeated at 1 kHz, drove each base's
    variance along the rod to ≈ 0 — a 3σ disc held the true error in 53 % of paper-4's
    samples, NEES 2300 against 2. The legs' own P is what the planner's margin needs: the
    projection on the rod (`margins`) keeps the sum along the rod and each mount's normal
    error, and the rod's update changes neither. The feet move with the base through P's
    correlations, so the legs agree with the correction at the next update. Why: the two legs' odometry drifts
    independently (≈0.1–0.2 cm/s each), the rod does not; without this the measured mounts of
    paper-4 ended 5 cm longer than the rod after 60 s and the two MPCs pulled against each
    other instead of turning the rod (goal error 0.22 m by truth)."""
    mount = np.ascontiguousarray(mount, dtype=float)
    mount_a, mount_b = (mount, mount) if mount.ndim == 1 else mount
    if a._generated is not None and b._generated is not None:  # the same update in C
        return a._generated.fuse_rod(b._generated, mount_a, mount_b, length, sigma)
    delta = (a.x[IDX_P] + a.R @ mount_a) - (b.x[IDX_P] + b.R @ mount_b)
    distance = float(np.sqrt(delta @ delta))
    d = delta / distance
    Pa_d, Pb_d = a.P[:, IDX_P] @ d, b.P[:, IDX_P] @ d
    S = float(d @ Pa_d[IDX_P] + d @ Pb_d[IDX_P]) + sigma**2
    r = length - distance
    for f, Pd, sign in ((a, Pa_d, 1.0), (b, Pb_d, -1.0)):
        f.x += (sign * r / S) * Pd
    return r
