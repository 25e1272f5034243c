"""The RealSense backend without hardware: lazy import, clear messages, intrinsics conversion."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import types

import numpy as np
import pytest

from twin.camera import Camera
from twin.errors import TwinError
from twin.realsense import RealSenseCamera, import_pyrealsense2, intrinsics_from_rs


def test_module_imports_without_loading_pyrealsense2():
    assert issubclass(RealSenseCamera, Camera)
    code = "import sys, twin.realsense; print('pyrealsense2' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "False"


@pytest.mark.skipif(importlib.util.find_spec("pyrealsense2") is not None, reason="pyrealsense2 is installed")
def test_missing_package_says_how_to_install():
    with pytest.raises(TwinError, match=r"pip install 'twin\[realsense\]'.*--camera sim"):
        import_pyrealsense2()
    with pytest.raises(TwinError, match="pyrealsense2"):
        RealSenseCamera()


def test_no_device_is_a_clear_message(monkeypatch):
    """With pyrealsense2 present but no camera plugged in (a stand-in module reporting zero devices)."""
    fake = types.SimpleNamespace(context=lambda: types.SimpleNamespace(query_devices=lambda: []))
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake)
    with pytest.raises(TwinError, match="no RealSense device found.*USB 3"):
        RealSenseCamera()


def test_intrinsics_from_device_fields():
    intr = types.SimpleNamespace(fx=612.3, fy=611.9, ppx=314.2, ppy=238.7, width=640, height=480)
    k = intrinsics_from_rs(intr)
    np.testing.assert_allclose(k.K, [[612.3, 0, 314.2], [0, 611.9, 238.7], [0, 0, 1]])
    assert (k.width, k.height) == (640, 480)
    # deprojection of the principal point at 0.5 m lies on the optical axis
    depth = np.zeros((480, 640))
    depth[238, 314] = 0.5
    p = k.deproject(depth)[238, 314]
    np.testing.assert_allclose(p, [(314 - 314.2) / 612.3 * 0.5, (238 - 238.7) / 611.9 * 0.5, 0.5])
