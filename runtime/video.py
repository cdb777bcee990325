"""Offscreen video of a MuJoCo run as an animated GIF (Pillow), via MuJoCo's Renderer.

Headless machines need an OpenGL provider: Debian's `libosmesa6` with MUJOCO_GL=osmesa (set
before MuJoCo is first imported; the CLI does that for --video when there is no display).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from safecoop.models.errors import SafecoopError

WIDTH, HEIGHT = 320, 240


def render_gif(model, qpos_frames: list, path: Path, fps: float) -> None:
    import mujoco
    from PIL import Image

    try:
        renderer = mujoco.Renderer(model, HEIGHT, WIDTH)
    except Exception as exc:  # no GL context: say exactly what is missing
        raise SafecoopError(
            f"cannot render offscreen ({type(exc).__name__}: {exc}); install an OpenGL provider, "
            "e.g. `apt-get install libosmesa6`, and run with MUJOCO_GL=osmesa") from None
    data = mujoco.MjData(model)
    camera = mujoco.MjvCamera()
    camera.distance, camera.elevation, camera.azimuth = 1.6, -20.0, 120.0
    images = []
    try:
        for qpos in qpos_frames:
            data.qpos[:] = qpos
            mujoco.mj_forward(model, data)
            camera.lookat[:] = data.qpos[0:3]
            renderer.update_scene(data, camera)
            images.append(Image.fromarray(np.array(renderer.render())))
    finally:
        renderer.close()
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
