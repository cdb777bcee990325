"""The controllers' friction pyramid (models.world.friction_pyramid) against its definition and
against what MuJoCo's ground actually holds."""

import mujoco
import numpy as np
import pytest

from safecoop.models.world import GRAVITY, friction_pyramid
from safecoop.runtime.backends import mujoco_scene as ms


def test_the_rows_are_the_l1_pyramid_inscribed_in_the_coulomb_cone(rng):
    mu = 0.5
    S = friction_pyramid(mu)
    f = rng.normal(size=(5000, 3)) * [1.0, 1.0, 2.0]
    inside = (f @ S.T).max(axis=1) <= 0
    np.testing.assert_array_equal(inside, np.abs(f[:, 0]) + np.abs(f[:, 1]) <= mu * f[:, 2])
    # every admitted force holds on Coulomb ground of friction mu, and f_z >= 0 follows
    assert np.all(np.hypot(f[inside, 0], f[inside, 1]) <= mu * f[inside, 2] + 1e-12)
    assert np.all(f[inside, 2] >= 0)
    # the pyramid's edges n ± mu t_x, n ± mu t_y touch the cone: it is the largest such pyramid
    for edge in ([mu, 0, 1], [-mu, 0, 1], [0, mu, 1], [0, -mu, 1]):
        assert (S @ edge).max() == pytest.approx(0.0, abs=1e-15)


def _block_on_ground(mu: float) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """A 2 kg flat block on the scene's ground (its contact parameters), friction mu."""
    spec = mujoco.MjSpec()
    spec.option.timestep = ms.TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05], friction=[mu, 0.02, 0.01],
                            solref=ms.FOOT_SOLREF, solimp=[*ms.FOOT_SOLIMP, 0.5, 2.0])
    block = spec.worldbody.add_body(pos=[0, 0, 0.02])
    block.add_freejoint()
    block.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 0.05, 0.02], mass=2.0,
                   friction=[mu, 0.02, 0.01], solref=ms.FOOT_SOLREF, solimp=[*ms.FOOT_SOLIMP, 0.5, 2.0])
    model = spec.compile()
    return model, mujoco.MjData(model)


@pytest.mark.parametrize("direction, fraction, slides", [
    ((1.0, 0.0), 0.9, False),   # along x: |f_x| + |f_y| = 0.9 mu f_z holds
    ((1.0, 1.0), 0.65, False),  # diagonal, |f_x| + |f_y| = 0.92 mu f_z holds
    ((1.0, 1.0), 0.85, True),   # diagonal, inside the Coulomb cone (0.85) but 1.2 mu f_z: slides
])
def test_mujoco_holds_exactly_the_pyramid(direction, fraction, slides):
    """MuJoCo's default contact cone on flat ground is the pyramid |f_x| + |f_y| <= mu f_z in the
    world's x and y (not the circle), so the controllers' pyramid is what the plant holds."""
    mu = 0.5
    model, data = _block_on_ground(mu)
    assert model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    for _ in range(300):  # settle
        mujoco.mj_step(model, data)
    start = data.qpos[:2].copy()
    d = np.array(direction) / np.linalg.norm(direction)
    force = fraction * mu * model.body_mass[1] * GRAVITY * d
    assert ((friction_pyramid(mu) @ [*force, model.body_mass[1] * GRAVITY]).max() > 0) == slides
    data.xfrc_applied[1, :2] = force
    for _ in range(1000):
        mujoco.mj_step(model, data)
    moved = np.linalg.norm(data.qpos[:2] - start)
    assert (moved > 0.05) if slides else (moved < 0.002), moved
