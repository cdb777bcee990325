"""Offscreen pictures of MuJoCo runs: MP4 videos (imageio-ffmpeg), GIF fallback, snapshots.

Headless machines need an OpenGL provider: Debian's `libosmesa6` with MUJOCO_GL=osmesa, set
before MuJoCo is first imported — `prepare_offscreen()` does both checks and says what to
install, so a missing library is a one-line error, not a traceback inside `import mujoco`.
"""

from __future__ import annotations

import ctypes.util
import os
from pathlib import Path

import numpy as np

from safecoop.models.errors import SafecoopError

WIDTH, HEIGHT = 640, 480


def prepare_offscreen() -> None:
    """Choose an offscreen GL before MuJoCo is imported; raise if none can work."""
    if os.environ.get("DISPLAY") and not os.environ.get("MUJOCO_GL"):
        return  # the display's GL
    backend = os.environ.setdefault("MUJOCO_GL", "osmesa")
    library = {"osmesa": "OSMesa", "egl": "EGL"}.get(backend)
    if library and ctypes.util.find_library(library) is None:
        package = {"osmesa": "libosmesa6", "egl": "libegl1"}[backend]
        raise SafecoopError(f"--video needs offscreen OpenGL (MUJOCO_GL={backend}) but lib{library} is "
                            f"not installed: `apt-get install {package}` (or run with a display)")


def _renderer(model, width: int = WIDTH, height: int = HEIGHT):
    import mujoco

    try:
        return mujoco.Renderer(model, height, width)
    except Exception as exc:  # no GL context: say exactly what is missing
        raise SafecoopError(
            f"cannot render offscreen ({type(exc).__name__}: {exc}); install an OpenGL provider, "
            "e.g. `apt-get install libosmesa6`, and run with MUJOCO_GL=osmesa") from None


def _frames(model, qpos_frames, follow, distance: float, elevation: float, azimuth: float):
    """Rendered RGB frames; the camera looks at `follow(data)` (a world point)."""
    import mujoco

    renderer = _renderer(model)
    data = mujoco.MjData(model)
    camera = mujoco.MjvCamera()
    camera.distance, camera.elevation, camera.azimuth = distance, elevation, azimuth
    try:
        for qpos in qpos_frames:
            data.qpos[:] = qpos
            mujoco.mj_forward(model, data)
            camera.lookat[:] = follow(data)
            renderer.update_scene(data, camera)
            yield np.array(renderer.render())
    finally:
        renderer.close()


def robots_centre(data) -> np.ndarray:
    """Mean of the robots' base positions (free joints r*_root)."""
    model = data.model
    roots = [model.joint(i).qposadr[0] for i in range(model.njnt) if model.joint(i).name.endswith("root")]
    return np.mean([data.qpos[a:a + 3] for a in roots], axis=0)


def write_video(model, qpos_frames: list, path: Path, fps: float, pair: bool = False) -> Path:
    """MP4 (H.264 via imageio-ffmpeg), or an animated GIF if imageio-ffmpeg is missing; the path
    actually written. `pair`: the pair from above; otherwise one robot from the side."""
    view = dict(distance=3.2, elevation=-70.0, azimuth=90.0) if pair else \
        dict(distance=1.6, elevation=-20.0, azimuth=120.0)
    frames = _frames(model, qpos_frames, robots_centre, **view)
    try:
        import imageio_ffmpeg
    except ImportError:
        from PIL import Image

        path = path.with_suffix(".gif")
        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
        return path
    writer = imageio_ffmpeg.write_frames(str(path), (WIDTH, HEIGHT), fps=fps, macro_block_size=16,
                                         output_params=["-loglevel", "error"])
    writer.send(None)
    for frame in frames:
        writer.send(np.ascontiguousarray(frame))
    writer.close()
    return path


def save_snapshots(model, qpos_frames: list, times: list, path: Path, title: str) -> None:
    """Fig. 7-style snapshots: the pair among the obstacles from above at a few times."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    images = list(_frames(model, qpos_frames, robots_centre, distance=4.5, elevation=-75.0, azimuth=90.0))
    fig, axes = plt.subplots(1, len(images), figsize=(3.2 * len(images), 2.8))
    for ax, img, t in zip(np.atleast_1d(axes), images, times):
        ax.imshow(img)
        ax.set_title(f"t = {t:.0f} s", fontsize=9)
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
