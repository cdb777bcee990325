"""Facts about the world every layer assumes, defined once."""

GRAVITY = 9.81  # [m/s²]
GROUND_FRICTION = 0.6  # μ the MPC and the whole-body QP assume (the scene's rubber is 1.0) [-]
GOAL_TOLERANCE = 0.05  # a planner agent has arrived within this distance [m]
ROBOT_GOAL_TOLERANCE = 0.1  # a walking robot's rod mount has arrived within this distance [m]
