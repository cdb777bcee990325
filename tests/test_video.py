"""Offscreen video: an MP4 where a GL provider exists, one clear line where it does not."""

import ctypes.util
import subprocess
import sys

import pytest

from safecoop.models.errors import SafecoopError
from safecoop.runtime.app import video


def test_a_missing_offscreen_gl_is_one_line_naming_the_package(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
    with pytest.raises(SafecoopError, match="apt-get install libosmesa6"):
        video.prepare_offscreen()


@pytest.mark.skipif(ctypes.util.find_library("OSMesa") is None, reason="no libosmesa6 on this machine")
def test_walk_video_is_an_mp4(tmp_path):
    out = tmp_path / "w"
    r = subprocess.run([sys.executable, "-m", "safecoop.runtime.app.cli", "walk", "--duration", "0.5",
                        "--video", "--estimator", "truth", "--out", str(out)],
                       capture_output=True, text=True, timeout=300, env={"PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    data = (out / "walk.mp4").read_bytes()
    assert data[4:8] == b"ftyp" and len(data) > 5_000  # an ISO-BMFF (MP4) file with frames in it
