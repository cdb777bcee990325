"""The controllers' friction pyramid (models.world.friction_pyramid) against its definition and
against what MuJoCo's ground (Coulomb's cone, `mujoco_scene.CONE`) actually holds."""

import mujoco
import numpy as np
import pytest

from safecoop.models.world import BASE_PERIOD, GRAVITY, friction_pyramid
from safecoop.runtime.backends import mujoco_scene as ms


@pytest.mark.parametrize("theta", [0.0, 0.3, np.pi / 4, 2.0, -1.1])
def test_the_rows_are_the_l1_pyramid_about_its_axis_inscribed_in_the_coulomb_cone(rng, theta):
    mu, axis = 0.5, (np.cos(theta), np.sin(theta))
    S = friction_pyramid(mu, axis)
    f = rng.normal(size=(5000, 3)) * [1.0, 1.0, 2.0]
    along = f[:, 0] * axis[0] + f[:, 1] * axis[1]
    across = f[:, 1] * axis[0] - f[:, 0] * axis[1]
    inside = (f @ S.T).max(axis=1) <= 0
    np.testing.assert_array_equal(inside, np.abs(along) + np.abs(across) <= mu * f[:, 2])
    # every admitted force holds on Coulomb ground of friction mu, and f_z >= 0 follows
    assert np.all(np.hypot(f[inside, 0], f[inside, 1]) <= mu * f[inside, 2] + 1e-12)
    assert np.all(f[inside, 2] >= 0)
    # the pyramid's edges n ± mu a, n ± mu b touch the cone: the full mu along and across the axis
    a, b = np.array([*axis, 0.0]), np.array([-axis[1], axis[0], 0.0])
    for edge in (mu * a, -mu * a, mu * b, -mu * b):
        assert (S @ (edge + [0, 0, 1])).max() == pytest.approx(0.0, abs=1e-15)


def _block_on_ground(mu: float, cone=ms.CONE) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """A 2 kg flat block on the scene's ground (its cone and contact parameters), friction mu."""
    spec = mujoco.MjSpec()
    spec.option.timestep = BASE_PERIOD
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = cone
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05], friction=[mu, 0.02, 0.01],
                            solref=ms.FOOT_SOLREF, solimp=[*ms.FOOT_SOLIMP, 0.5, 2.0])
    block = spec.worldbody.add_body(pos=[0, 0, 0.02])
    block.add_freejoint()
    block.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 0.05, 0.02], mass=2.0,
                   friction=[mu, 0.02, 0.01], solref=ms.FOOT_SOLREF, solimp=[*ms.FOOT_SOLIMP, 0.5, 2.0])
    model = spec.compile()
    return model, mujoco.MjData(model)


@pytest.mark.parametrize("direction, fraction, slides", [
    ((1.0, 0.0), 0.9, False),   # along x: 0.9 mu f_z holds
    ((1.0, 1.0), 0.9, False),   # diagonal, 0.9 mu f_z: holds (MuJoCo's default pyramid slides here)
    ((0.3, 1.0), 0.9, False),   # any direction inside the cone holds
    ((1.0, 1.0), 1.1, True),    # beyond the cone: slides
])
def test_the_scene_ground_holds_the_coulomb_cone(direction, fraction, slides):
    """The scene's ground holds ‖f_t‖ ≤ μ f_n in every direction (an elliptic cone), so a
    controller pyramid about any axis (all inscribed in the cone) is what the plant holds."""
    mu = 0.5
    model, data = _block_on_ground(mu)
    assert model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    d = np.array(direction) / np.linalg.norm(direction)
    force = fraction * mu * model.body_mass[1] * GRAVITY * d
    held = (friction_pyramid(mu, d) @ [*force, model.body_mass[1] * GRAVITY]).max() <= 0
    assert held == (not slides)  # the pyramid turned onto the force admits exactly what holds
    assert _slides(model, data, direction, fraction, mu) == slides


def test_mujocos_default_pyramid_holds_less_diagonally():
    """Why the scene sets the cone: MuJoCo's default (pyramidal) ground holds |f_x| + |f_y| ≤ μ f_n
    in the world's axes, so 0.9 μ f_n diagonally slides on it, which no real floor does."""
    model, data = _block_on_ground(0.5, mujoco.mjtCone.mjCONE_PYRAMIDAL)
    assert _slides(model, data, (1.0, 1.0), 0.9, 0.5)
    model, data = _block_on_ground(0.5, mujoco.mjtCone.mjCONE_PYRAMIDAL)
    assert not _slides(model, data, (1.0, 0.0), 0.9, 0.5)


def _slides(model, data, direction, fraction: float, mu: float) -> bool:
    """Whether the block moves more than 5 cm in 1 s under fraction · μ m g along direction (and
    less than 2 mm if not)."""
    for _ in range(300):  # settle
        mujoco.mj_step(model, data)
    start = data.qpos[:2].copy()
    d = np.array(direction) / np.linalg.norm(direction)
    data.xfrc_applied[1, :2] = fraction * mu * model.body_mass[1] * GRAVITY * d
    for _ in range(1000):
        mujoco.mj_step(model, data)
    moved = np.linalg.norm(data.qpos[:2] - start)
    assert moved > 0.05 or moved < 0.002, moved
    return moved > 0.05
