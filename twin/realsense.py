"""Intel RealSense D435 behind the Camera interface (optional extra: ``pip install twin[realsense]``).

Colour and depth at 640x480 and 30 fps; depth is aligned to colour with ``rs.align``, so the colour
stream's intrinsics (read from the device, not assumed) describe both images, and depth is
converted to metres with the depth sensor's scale. The RealSense camera frame is the OpenCV frame
(x right, y down, z forward), the project's convention. pyrealsense2 is imported only when a
camera is opened, with a clear message when it or the device is missing.
"""

from __future__ import annotations

import contextlib
import importlib
from typing import Any

import numpy as np

from twin.camera import Camera, CameraIntrinsics, Frame
from twin.errors import ConfigError, TwinError

WIDTH, HEIGHT, FPS = 640, 480, 30


def import_pyrealsense2() -> Any:
    """The pyrealsense2 module, or a TwinError saying how to install it."""
    try:
        return importlib.import_module("pyrealsense2")
    except ImportError:
        raise TwinError(
            "the RealSense camera needs pyrealsense2, which is not installed: pip install 'twin[realsense]' "
            "(Intel publishes wheels for x86-64 and arm64 Linux, Windows and macOS); or use --camera sim"
        ) from None


def intrinsics_from_rs(intr: Any) -> CameraIntrinsics:
    """CameraIntrinsics from a pyrealsense2 ``rs.intrinsics`` (fx, fy, ppx, ppy, width, height)."""
    K = np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0.0, 0.0, 1.0]])
    return CameraIntrinsics(K, int(intr.width), int(intr.height))


class RealSenseCamera(Camera):
    """A D435 (or any RealSense with colour + depth) as an aligned RGB-D camera.

    Args:
        serial: Serial number of the device to open (the first one found when None).
        width: Image width [px]. height: Image height [px]. fps: Frame rate [1/s].
        warmup_frames: Frames dropped after start while auto exposure settles.
        timeout: Longest wait for a frame [s].
    """

    def __init__(
        self,
        serial: str | None = None,
        *,
        width: int = WIDTH,
        height: int = HEIGHT,
        fps: int = FPS,
        warmup_frames: int = 15,
        timeout: float = 5.0,
    ):
        rs = import_pyrealsense2()
        self._rs = rs
        devices = list(rs.context().query_devices())
        if not devices:
            raise TwinError(
                "no RealSense device found: plug the D435 into a USB 3 port, check `rs-enumerate-devices`, "
                "and on Linux install Intel's udev rules; or use --camera sim"
            )
        serials = [d.get_info(rs.camera_info.serial_number) for d in devices]
        if serial is not None and serial not in serials:
            raise ConfigError(f"no RealSense with serial {serial!r}; connected: {', '.join(serials)}")
        self.timeout_ms = int(timeout * 1000)
        config = rs.config()
        if serial is not None:
            config.enable_device(serial)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        self._pipeline = rs.pipeline()
        try:
            profile = self._pipeline.start(config)
        except RuntimeError as exc:
            raise TwinError(
                f"the RealSense would not start {width}x{height} colour + depth at {fps} fps: {exc} "
                "(another program may hold it, or the port is USB 2)"
            ) from None
        self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self._align = rs.align(rs.stream.color)
        color = profile.get_stream(rs.stream.color).as_video_stream_profile()
        self._rs_intrinsics = color.get_intrinsics()
        self._intrinsics = intrinsics_from_rs(self._rs_intrinsics)
        self._t0: float | None = None
        for _ in range(warmup_frames):
            self._pipeline.wait_for_frames(self.timeout_ms)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    def capture(self) -> Frame:
        """One aligned frame: RGB uint8 (H, W, 3), depth float32 [m] (0 = no reading)."""
        try:
            frames = self._align.process(self._pipeline.wait_for_frames(self.timeout_ms))
        except RuntimeError as exc:
            raise TwinError(f"no frame from the RealSense within {self.timeout_ms} ms: {exc} (unplugged?)") from None
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        rgb = np.asanyarray(color.get_data()).copy()
        depth_m = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(self.depth_scale)
        t = color.get_timestamp() / 1000.0
        self._t0 = t if self._t0 is None else self._t0
        return Frame(rgb=rgb, depth=depth_m, intrinsics=self._intrinsics, timestamp=t - self._t0)

    def deproject(self, u: float, v: float, depth_m: float) -> np.ndarray:
        """Camera-frame point (3,) [m] of pixel (u, v) at ``depth_m``, with the device's own model."""
        return np.asarray(self._rs.rs2_deproject_pixel_to_point(self._rs_intrinsics, [u, v], depth_m), dtype=float)

    def close(self) -> None:
        pipeline, self._pipeline = getattr(self, "_pipeline", None), None
        if pipeline is not None:
            with contextlib.suppress(RuntimeError):
                pipeline.stop()
