"""Facts about the world every layer assumes, defined once."""

import numpy as np

GRAVITY = 9.81  # [m/s²]
# μ the MPC and the whole-body QP assume unless a scenario says its floor's ([ground] friction):
# the scene's rubber is 1.0, this leaves 30 % [-]
GROUND_FRICTION = 0.7
# the legged plants' step: physics, estimator, whole-body QP, and the robots' low-level link
# (the A1's SDK runs its LowCmd/LowState exchange at 1 kHz)
BASE_RATE_HZ = 1000.0  # [Hz]
BASE_PERIOD = 1.0 / BASE_RATE_HZ  # [s]
FRICTION_MAX = 2.0  # a friction coefficient a floor can be told to have is in (0, FRICTION_MAX] [-]
GOAL_TOLERANCE = 0.05  # a planner agent has arrived within this distance [m]
ROBOT_GOAL_TOLERANCE = 0.1  # a walking robot's rod mount has arrived within this distance [m]


def friction_pyramid(mu: float, axis=(1.0, 0.0)) -> np.ndarray:
    """The rows S (4 × 3) of S f ≤ 0 that keep a stance foot's force f = (f_x, f_y, f_z) [N] in
    the friction pyramid |f_a| + |f_b| ≤ μ f_z (which implies f_z ≥ 0), where f_a = f · a and
    f_b = f · b are the force along the unit `axis` a = (cos θ, sin θ) and across it,
    b = (−sin θ, cos θ).

    The pyramid's four edges are n ± μ a and n ± μ b, on the Coulomb cone ‖(f_x, f_y)‖ ≤ μ f_z
    for every θ, so the pyramid is inscribed in it: a force inside it does not slip on any floor
    of friction ≥ μ. It holds the full μ f_z along ±a and ±b and μ f_z / √2 halfway between; the
    controllers turn a onto the push a robot observes (`disturbance.friction_axis`), so that a
    push across the world's axes gets all of μ instead of 71 % of it. (The box |f_a|, |f_b| ≤ μ f_z
    that circumscribes the cone lets a force reach √2 μ f_z between its axes: feet slipped on
    ground of friction 0.5–0.6 and the odometry drifted with them.)
    """
    c, s = axis
    return np.array([[sa * c - sb * s, sa * s + sb * c, -mu] for sa in (1.0, -1.0) for sb in (1.0, -1.0)])
