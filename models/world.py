"""Facts about the world every layer assumes, defined once."""

import numpy as np

GRAVITY = 9.81  # [m/s²]
# μ the MPC and the whole-body QP assume unless a scenario says its floor's ([ground] friction):
# the scene's rubber is 1.0, this leaves 30 % [-]
GROUND_FRICTION = 0.7
FRICTION_MAX = 2.0  # a friction coefficient a floor can be told to have is in (0, FRICTION_MAX] [-]
GOAL_TOLERANCE = 0.05  # a planner agent has arrived within this distance [m]
ROBOT_GOAL_TOLERANCE = 0.1  # a walking robot's rod mount has arrived within this distance [m]


def friction_pyramid(mu: float) -> np.ndarray:
    """The rows S (4 × 3) of S f ≤ 0 that keep a stance foot's force f = (f_x, f_y, f_z) [N] in
    the friction pyramid |f_x| + |f_y| ≤ μ f_z (which implies f_z ≥ 0).

    The pyramid's four edges are n ± μ t_x and n ± μ t_y, so it is inscribed in the Coulomb cone
    ‖(f_x, f_y)‖ ≤ μ f_z: a force inside it does not slip on any ground of friction ≥ μ. It is
    also exactly MuJoCo's default (pyramidal) contact cone, whose tangents are the world's x and
    y on flat ground. The box |f_x|, |f_y| ≤ μ f_z that circumscribes the cone lets a diagonal
    force reach √2 μ f_z, twice what MuJoCo's pyramid holds: feet slipped on ground of friction
    0.5–0.6 and the odometry drifted with them.
    """
    return np.array([[sx, sy, -mu] for sx in (1.0, -1.0) for sy in (1.0, -1.0)])
