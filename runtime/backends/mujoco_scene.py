"""MuJoCo worlds built with `mujoco.MjSpec` from the same URDFs the models use (A1, Go1, Go2, …).

Per robot (`models.robot`): its URDF without visuals and mesh collisions (`models.robot.clean_urdf`:
the feet become spheres of the robot's foot radius), a free joint on the URDF's root link, the link
the legs hang from named `trunk`, 12 torque motors with the URDF's effort limits, joint
damping / armature / friction loss (the robot file's), sphere feet with
rubber-like friction, a near-rigid ground contact (values below) and a touch sensor each (the
A1's foot force sensors: the normal force [N] inside a site 20 % larger than the ball), and the trunk IMU (the
URDF's imu_link sits at the trunk origin): a site `imu` with an orientation (framequat), a gyro
and an accelerometer sensor (at the trunk origin for every robot, not the URDF's own IMU link), noise-free here (the backend adds the noise a real IMU has). The
world: a ground plane with Coulomb's friction cone (`CONE`), a 1 ms physics step (the 1 kHz control rate), optional obstacles as
cylinders, and optionally rods: each a capsule body on a ball joint at robot i's mount, tied to
robot j's mount by a `connect` equality. The pair's rod (robots 0 and 1, `rod_length`) is named
`rod`; any rod graph (`rods`: chains, trees, closed loops, whose extra equalities MuJoCo solves
as redundant constraints) names rod k `rod{k}` (k ≥ 1) and keeps rod 0 as `rod`. A scene's
`perturbation` (`perturbation.Perturbation`: payload on the rod, trunk mass and COM, ground
friction, motor strength) is applied last, to the plant only; the default changes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from safecoop.models import robot as robots
from safecoop.models.world import BASE_PERIOD

from .perturbation import Perturbation

FOOT_FRICTION = (1.0, 0.02, 0.01)  # sliding, torsional, rolling
# Coulomb's friction cone ‖f_t‖ ≤ μ f_n, as a real floor has it (and MuJoCo Menagerie's A1 model,
# without its impratio = 100), not MuJoCo's default pyramid |f_x| + |f_y| ≤ μ f_n in the world's axes, which holds
# only 71 % of μ f_n diagonally: a floor that holds less when pushed diagonally is the
# simulator's, not the world's (`tests/test_friction_pyramid.py`).
CONE = mujoco.mjtCone.mjCONE_ELLIPTIC
# Foot–ground contact: a rubber foot on a hard floor sinks about a millimetre. MuJoCo's default
# (20 ms time constant, impedance 0.9–0.95) lets the 20 mm ball sink 4–12 mm under a trotting A1
# and creep backwards by 2–4 cm/s while it rises out again, which no leg odometry can tell from
# walking (measured: 10 s trotting in place, 0.9 cm/s of estimator drift; 0.1 cm/s with these
# values).
# A 5 ms time constant keeps ≥ 5 physics steps per contact time constant.
FOOT_SOLREF = (0.005, 1.0)  # time constant [s], damping ratio
FOOT_SOLIMP = (0.95, 0.99, 0.001)  # impedance at zero and full width, width [m]
ROD_RADIUS = 0.01  # [m]
ROD_MASS = 0.2  # [kg]
OBSTACLE_HEIGHT = 0.5  # [m]
ROD_SOLREF = (0.004, 1.0)  # connect equality: time constant [s], damping ratio


@dataclass(frozen=True)
class SceneSpec:
    """Where robots start (base position [m], yaw [rad]), which robots, the rod, the obstacles
    (x, y, r)."""

    bases: tuple  # ((x, y, z), ...)
    yaws: tuple | None = None
    rod_length: float | None = None  # join robots 0 and 1
    obstacles: tuple = ()
    robots: tuple | None = None  # names of models/robots/ per base (default: all "a1")
    rod_mounts: tuple | None = None  # the rod's mount on each robot, trunk frames [m]
    rods: tuple | None = None  # ((i, j, length [m]), ...) 0-based; None: `rod_length` between 0 and 1
    perturbation: Perturbation = Perturbation()  # the plant's errors (default: none)

    @property
    def rod_list(self) -> tuple:
        """Every rod as (i, j, length)."""
        if self.rods is not None:
            return tuple(self.rods)
        return ((0, 1, self.rod_length),) if self.rod_length is not None else ()

    def robot(self, i: int) -> robots.Robot:
        return robots.load(self.robots[i] if self.robots else "a1")

    def rod_mount(self, i: int) -> tuple:
        return self.rod_mounts[i] if self.rod_mounts else self.robot(i).rod_mount


def robot_spec(robot: robots.Robot | None = None) -> mujoco.MjSpec:
    """One robot (default the A1) from its URDF, with a free joint, motors and joint/foot
    properties."""
    robot = robot or robots.load("a1")
    spec = mujoco.MjSpec.from_string(robots.clean_urdf(robot))
    spec.compiler.discardvisual = True
    spec.body(robots.Urdf(robot.urdf).root).add_freejoint(name="root")
    trunk = spec.body(robot.trunk)
    trunk.name = "trunk"  # one name for every robot (the IMU and the rod live on it)
    for joint in spec.joints:
        if joint.name == "root":
            continue
        joint.damping = [robot.joint_damping, 0.0, 0.0]  # MuJoCo 4: polynomial damping coefficients
        joint.armature = robot.joint_armature
        joint.frictionloss = robot.joint_frictionloss
    for name, limit in zip(robots.JOINTS, robot.torque_limits):  # the model's joint order
        act = spec.add_actuator(name=name[:-len("_joint")], target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.ctrlrange = [-limit, limit]
        act.ctrllimited = True
        act.gainprm[0] = 1.0  # motor: torque = ctrl
    imu = trunk.add_site(name="imu", pos=[0, 0, 0])
    spec.add_sensor(name="imu_quat", type=mujoco.mjtSensor.mjSENS_FRAMEQUAT,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname=imu.name)
    spec.add_sensor(name="imu_gyro", type=mujoco.mjtSensor.mjSENS_GYRO,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname=imu.name)
    spec.add_sensor(name="imu_acc", type=mujoco.mjtSensor.mjSENS_ACCELEROMETER,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname=imu.name)
    for geom in spec.geoms:
        if geom.type == mujoco.mjtGeom.mjGEOM_SPHERE:  # the feet
            geom.friction = FOOT_FRICTION
            geom.condim = 3
            geom.solref, geom.solimp[:3] = FOOT_SOLREF, FOOT_SOLIMP
    for leg in robots.LEGS:
        foot = spec.body(f"{leg}_foot")
        ball = next(g for g in foot.geoms if g.type == mujoco.mjtGeom.mjGEOM_SPHERE)
        site = foot.add_site(name=f"{leg}_touch", pos=list(ball.pos), size=[1.2 * ball.size[0], 0, 0])
        spec.add_sensor(name=f"{leg}_touch", type=mujoco.mjtSensor.mjSENS_TOUCH,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname=site.name)
    return spec


def build(scene: SceneSpec) -> mujoco.MjModel:
    world = mujoco.MjSpec()
    world.option.timestep = BASE_PERIOD
    world.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    world.option.cone = CONE
    world.worldbody.add_geom(name="ground", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05],
                             friction=FOOT_FRICTION, solref=FOOT_SOLREF,
                             solimp=[*FOOT_SOLIMP, 0.5, 2.0], rgba=[0.85, 0.85, 0.8, 1])
    world.worldbody.add_light(pos=[0, 0, 4], dir=[0, 0, -1], diffuse=[0.8, 0.8, 0.8])
    yaws = scene.yaws or (0.0,) * len(scene.bases)
    for i, (pos, yaw) in enumerate(zip(scene.bases, yaws)):
        frame = world.worldbody.add_frame(pos=list(pos), quat=[np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        world.attach(robot_spec(scene.robot(i)), frame=frame, prefix=f"r{i}_")
    for k, (x, y, r) in enumerate(scene.obstacles):
        world.worldbody.add_geom(name=f"obstacle{k}", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                                 pos=[x, y, OBSTACLE_HEIGHT / 2], size=[r, OBSTACLE_HEIGHT / 2, 0],
                                 rgba=[0.5, 0.5, 0.5, 0.8], contype=0, conaffinity=0)
    rods = scene.rod_list
    for k, (i, j, length) in enumerate(rods):
        _add_rod(world, scene, k, i, j, length)
    pair_rod = next((rod_name(k) for k, (i, j, _) in enumerate(rods) if (i, j) == (0, 1)), None)
    scene.perturbation.apply(world, [f"r{i}_" for i in range(len(scene.bases))],
                             None if pair_rod is None else (pair_rod, f"{pair_rod}_end"))
    return world.compile()


def rod_name(k: int) -> str:
    return "rod" if k == 0 else f"rod{k}"


def _add_rod(world: mujoco.MjSpec, scene: SceneSpec, k: int, i: int, j: int, rod_length: float) -> None:
    """Rod k from robot i's mount (a ball joint) to robot j's (a connect equality). Yaws are 0 at
    the start of every multi-rod scene (`rods`), so mount offsets add to the bases directly."""
    mount_i, mount_j = np.array(scene.rod_mount(i)), np.array(scene.rod_mount(j))
    d = (np.array(scene.bases[j]) + mount_j) - (np.array(scene.bases[i]) + mount_i)
    length = float(np.linalg.norm(d))
    if abs(length - rod_length) > 1e-6:
        raise ValueError(f"robots {i} and {j} are {length:.6f} m apart at the mounts, rod is {rod_length} m")
    name = rod_name(k)
    rod = world.body(f"r{i}_trunk").add_body(name=name, pos=list(mount_i))
    rod.add_joint(name=f"{name}_ball", type=mujoco.mjtJoint.mjJNT_BALL, damping=0.0)
    rod.add_geom(name=f"{name}_geom", type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, *d],
                 size=[ROD_RADIUS, 0, 0], mass=ROD_MASS, contype=0, conaffinity=0,
                 rgba=[0.1, 0.1, 0.1, 1])
    rod.add_site(name=f"{name}_end", pos=list(d))
    eq = world.add_equality(type=mujoco.mjtEq.mjEQ_CONNECT, name1=name, name2=f"r{j}_trunk",
                            objtype=mujoco.mjtObj.mjOBJ_BODY, data=[*d, *mount_j, *([0.0] * 6)])
    # MuJoCo's constraints are soft; the default (0.02 s time constant) lets the rod stretch by
    # ~1 cm under walking loads. A 4 ms time constant (≥ 2 physics steps) keeps it near rigid.
    eq.solref = ROD_SOLREF
