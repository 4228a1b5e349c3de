"""Camera drivers: the MuJoCo mock's scene camera, any OpenCV source (USB webcam, video file), and Intel RealSense."""

from __future__ import annotations

import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from fame.errors import CameraError, ConfigError

if TYPE_CHECKING:
    from deploy.robot import MockRobot

log = logging.getLogger(__name__)

SPEC_FORMS = ("mock", "mock:CAMNAME", "opencv:N", "opencv:/path/to/video", "realsense", "realsense:SERIAL")
REALSENSE_HINT = "pip install 'fame-kit[realsense]'"


@dataclass
class CameraConfig:
    """Which camera to use and how long to wait for it. 640x480 is what USB cameras and the RealSense colour stream
    deliver natively; a policy's smaller input size is the runner's resize, not the camera's."""

    spec: str = "mock"  # one of SPEC_FORMS
    width: int = 640
    height: int = 480
    fps: float = 30.0  # requested from real devices; the mock renders on demand
    timeout: float = 1.0  # s a read waits for a new frame before raising CameraError
    open_timeout: float = 5.0  # s open() waits for the first frame (RealSense auto-exposure takes ~1-2 s)

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ConfigError(f"camera size {self.width}x{self.height} must be positive")
        if not self.fps > 0:
            raise ConfigError(f"camera fps {self.fps} must be positive")
        if not (self.timeout > 0 and self.open_timeout > 0):
            raise ConfigError(f"camera timeouts ({self.timeout}, {self.open_timeout} s) must be positive")


@dataclass
class Frame:
    """One camera image: RGB uint8 (H, W, 3), the monotonic time (s) it was captured at, and its index (frames the
    camera produced since it was opened, counting from 0; a gap means frames were skipped in favour of newer ones)."""

    image: np.ndarray
    stamp: float
    index: int


class Camera(ABC):
    """A colour camera. Use it as a context manager: open on enter, close on exit.

    `read()` returns the newest frame, never one older than (or the same as) the previous read, and raises
    CameraError when no new frame arrives within the timeout: a control loop must not act on a frozen image.
    """

    name: str
    width: int
    height: int

    @abstractmethod
    def open(self) -> None:
        """Start delivering frames."""

    @abstractmethod
    def close(self) -> None:
        """Stop and release the device (idempotent)."""

    @abstractmethod
    def read(self, timeout: float | None = None) -> Frame:
        """The newest frame, (height, width, 3) RGB uint8; timeout None: the camera's own (CameraConfig.timeout)."""

    def info(self) -> dict[str, Any]:
        """What the camera says about itself, for logs, episode metadata and `fame-deploy doctor`."""
        return {
            "name": self.name,
            "device": None,
            "resolution": [self.width, self.height],
            "fps": None,
            "intrinsics": None,
        }

    def __enter__(self) -> Camera:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _resize(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """(h, w, 3) -> (height, width, 3); area averaging when shrinking (no aliasing), bilinear when growing."""
    if image.shape[:2] == (height, width):
        return image
    shrink = width * height < image.shape[0] * image.shape[1]
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


# ---------------------------------------------------------------------------------------------------------- mock
class MockCamera(Camera):
    """A camera of a MockRobot's MuJoCo scene, rendered at the physics state of the moment it is read.

    Stamps come from the robot's clock (wall or simulated), taken under the robot's lock together with the render,
    so a frame's stamp is the physics time it shows.
    """

    def __init__(
        self, robot: MockRobot, camera: str = "realsense", width: int = 640, height: int = 480, name: str | None = None
    ) -> None:
        self.robot = robot
        self.camera = camera
        self.width, self.height = int(width), int(height)
        self.name = name or camera  # the scene's "realsense" stands in for the real one, under the same name
        self._index = 0
        self._open = False

    def open(self) -> None:
        """Start rendering the robot's scene."""
        model = self.robot.model
        try:
            model.camera(self.camera)
        except KeyError:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise CameraError(f"the mock scene has no camera {self.camera!r}; it has {names}") from None
        off = model.vis.global_
        if self.width > off.offwidth or self.height > off.offheight:
            raise CameraError(
                f"{self.width}x{self.height} is larger than the scene's offscreen buffer {off.offwidth}x"
                f"{off.offheight}: render smaller, or raise <visual><global offwidth=.. offheight=../></visual> in "
                f"{self.robot.cfg.scene}"
            )
        self._index = 0
        self._open = True

    def close(self) -> None:
        """Stop rendering (idempotent)."""
        self._open = False  # the robot owns the renderers and frees them when it disconnects

    def read(self, timeout: float | None = None) -> Frame:
        """Render now; `timeout` is accepted for the interface (rendering is synchronous)."""
        if not self._open:
            raise CameraError(f"camera {self.name} is not open: use it as a context manager or call open()")
        # The stamp is the clock's time of the physics state the image shows (taken with the scene update).
        image, stamp = self.robot.render_stamped(self.camera, self.width, self.height)
        index = self._index
        self._index += 1
        return Frame(image=image, stamp=stamp, index=index)

    def intrinsics(self) -> dict[str, Any] | None:
        """The pinhole the renderer uses (OpenCV convention: pixel centres at integer coordinates), or None where
        the camera is given by sensor size and focal length instead of a vertical field of view."""
        model = self.robot.model
        cam = model.camera(self.camera).id
        if np.any(model.cam_sensorsize[cam] > 0):
            return None
        f = 0.5 * self.height / math.tan(math.radians(float(model.cam_fovy[cam])) / 2)  # square pixels: fx = fy
        w, h = self.width, self.height
        return {
            "width": w,
            "height": h,
            "fx": f,
            "fy": f,
            "cx": (w - 1) / 2,
            "cy": (h - 1) / 2,
            "model": "none",
            "coeffs": [0.0] * 5,
        }

    def info(self) -> dict[str, Any]:
        """What the camera is: kind, scene camera, size, intrinsics."""
        return {**super().info(), "device": f"mock:{self.camera}", "intrinsics": self.intrinsics()}


# ---------------------------------------------------------------------------------------------------- streaming
class _StreamEnded(Exception):
    """Raised by _grab when no frame will ever come again (a video file ended); the message says why."""


class _StreamingCamera(Camera):
    """A camera that delivers frames on its own schedule. A thread grabs every frame as it arrives and keeps only
    the newest, so drivers' buffers never fill and a read never returns a frame that waited in a queue."""

    def __init__(self, name: str, width: int, height: int, timeout: float, open_timeout: float) -> None:
        self.name = name
        self.width, self.height = int(width), int(height)
        self.timeout = timeout
        self.open_timeout = open_timeout
        self.native: tuple[int, int] | None = None  # (width, height) the device actually delivers
        self._cond = threading.Condition()
        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None
        self._stale: threading.Thread | None = None  # a grab thread that outlived close(), still holding the device
        self._latest: tuple[np.ndarray, float, int] | None = None  # (raw frame, stamp, index)
        self._last_index = -1
        self._count = 0
        self._ended: str | None = None
        self._miss: str | None = None  # the last reason a grab came back empty, for the timeout message

    # Subclasses: open the device (raise CameraError), grab one frame, release the device, say where it is.
    @abstractmethod
    def _start(self) -> None: ...

    @abstractmethod
    def _grab(self) -> tuple[np.ndarray, float] | None:
        """(raw frame, monotonic stamp at arrival), None on a miss (setting self._miss), or raise _StreamEnded."""

    @abstractmethod
    def _release(self) -> None: ...

    @abstractmethod
    def _device(self) -> str: ...

    def _stall_hint(self) -> str:
        return "check the cable and that no other program is using the camera"

    def _to_rgb(self, raw: np.ndarray) -> np.ndarray:
        return raw

    def open(self) -> None:
        """Open the device and start the grab thread."""
        if self._thread is not None:
            return
        if self._stale is not None and self._stale.is_alive():
            raise CameraError(f"camera {self._device()} is still closing (a driver call hangs): try again shortly")
        self._start()
        self._stop_event.clear()
        self._latest, self._last_index, self._count, self._ended, self._miss = None, -1, 0, None, None
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
        self._thread.start()
        with self._cond:
            self._cond.wait_for(lambda: self._latest is not None or self._ended is not None, self.open_timeout)
            first, ended = self._latest, self._ended
        if first is None:
            self.close()
            why = ended or f"it opened but sent no frame within {self.open_timeout:g} s"
            extra = f" (last error: {self._miss})" if self._miss else ""
            raise CameraError(f"camera {self._device()}: {why}{extra}; {self._stall_hint()}")
        self.native = (first[0].shape[1], first[0].shape[0])
        if self.native != (self.width, self.height):
            log.info("%s delivers %dx%d, resizing to %dx%d", self._device(), *self.native, self.width, self.height)

    def close(self) -> None:
        """Stop the grab thread and release the device (idempotent)."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop_event.set()
        thread.join(timeout=max(2.0, self.timeout))
        if thread.is_alive():  # stuck in a driver call; it releases the device itself when that returns
            self._stale = thread
            log.warning("camera %s: the grab thread did not stop within its timeout", self._device())

    def _run(self) -> None:
        try:
            while not self._stop_event.is_set():
                got = self._grab()
                if got is None:
                    continue
                with self._cond:
                    self._latest = (got[0], got[1], self._count)
                    self._count += 1
                    self._cond.notify_all()
        except _StreamEnded as e:
            self._end(str(e))
        except Exception as e:  # a driver error must reach the reader, not die silently with the thread
            self._end(f"the grab thread failed: {e!r}")
        finally:
            self._release()

    def _end(self, why: str) -> None:
        with self._cond:
            self._ended = why
            self._cond.notify_all()

    def read(self, timeout: float | None = None) -> Frame:
        """The newest grabbed frame, never the one read before; CameraError when none arrives in time."""
        if self._thread is None:
            raise CameraError(f"camera {self._device()} is not open: use it as a context manager or call open()")
        timeout = self.timeout if timeout is None else timeout

        def newer() -> bool:
            return self._latest is not None and self._latest[2] > self._last_index

        with self._cond:
            self._cond.wait_for(lambda: newer() or self._ended is not None, timeout)
            if newer():
                raw, stamp, index = self._latest
                self._last_index = index
            elif self._ended is not None:
                raise CameraError(f"camera {self._device()}: {self._ended}")
            else:
                extra = f" (last error: {self._miss})" if self._miss else ""
                raise CameraError(
                    f"no new frame from camera {self._device()} within {timeout:g} s{extra}; {self._stall_hint()}"
                )
        # Colour conversion and resizing happen here, on the frames a reader takes, not on every frame grabbed.
        return Frame(image=_resize(self._to_rgb(raw), self.width, self.height), stamp=stamp, index=index)

    def info(self) -> dict[str, Any]:
        """What the camera is: kind, size, rate, frames grabbed and dropped."""
        return {**super().info(), "device": self._device(), "native_resolution": list(self.native or ()) or None}


# ------------------------------------------------------------------------------------------------------- OpenCV
class OpenCVCamera(_StreamingCamera):
    """Any source cv2.VideoCapture opens: a device index (/dev/videoN), a device path, a stream URL or a video file.

    A video file plays at its own frame rate (as if it were a live camera) and, when it ends, reads raise
    CameraError. Frames are stamped with time.monotonic() as they arrive.
    """

    def __init__(
        self,
        source: int | str,
        width: int = 640,
        height: int = 480,
        fps: float = 30.0,
        timeout: float = 1.0,
        open_timeout: float = 5.0,
        name: str | None = None,
    ) -> None:
        super().__init__(name or f"opencv:{source}", width, height, timeout, open_timeout)
        self.source = source
        self.fps = float(fps)
        self._cap: cv2.VideoCapture | None = None
        self._is_file = False
        self._period = 0.0
        self._next = 0.0
        self._failures = 0
        self._device_fps: float | None = None
        self._backend: str | None = None

    def _device(self) -> str:
        return f"/dev/video{self.source}" if isinstance(self.source, int) else str(self.source)

    def _open_hint(self) -> str:
        if isinstance(self.source, int):
            return (
                f"cannot open camera index {self.source} ({self._device()}): check it is plugged in (ls /dev/video*, "
                "v4l2-ctl --list-devices), that you may read it (sudo usermod -aG video $USER, then log in again), "
                "that no other program holds it, or try another index (one camera often shows up as two nodes)"
            )
        return (
            f"OpenCV cannot open {self.source}: check the path or URL and that it is a video OpenCV's FFmpeg can "
            "decode (convert it with `ffmpeg -i IN -c:v mjpeg OUT.avi`)"
        )

    def _start(self) -> None:
        src = self.source
        if isinstance(src, str) and "://" not in src and not Path(src).exists():
            raise CameraError(f"no video file or device at {src}: check the path (a camera index is opencv:N)")
        cap = cv2.VideoCapture(src)
        if not cap.isOpened():
            cap.release()
            raise CameraError(self._open_hint())
        self._is_file = isinstance(src, str) and Path(src).is_file()
        if self._is_file:
            file_fps = cap.get(cv2.CAP_PROP_FPS)
            self._period = 1.0 / (file_fps if math.isfinite(file_fps) and file_fps > 0 else self.fps)
        else:
            # Requests only: many devices ignore them, which is why read() resizes.
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
            cap.set(cv2.CAP_PROP_FPS, self.fps)
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # fewer queued driver buffers: less latency where supported
            self._period = 0.0
        self._device_fps = cap.get(cv2.CAP_PROP_FPS) or None
        try:
            self._backend = cap.getBackendName()
        except cv2.error:
            self._backend = None
        self._cap, self._next, self._failures = cap, 0.0, 0

    def _grab(self) -> tuple[np.ndarray, float] | None:
        assert self._cap is not None
        if self._period:  # pace a file like a live camera, waking early when closed
            wait = self._next - time.monotonic()
            if wait > 0 and self._stop_event.wait(wait):
                return None
        ok = self._cap.grab()
        stamp = time.monotonic()  # grab() returns when the frame is in; decoding in retrieve() comes after
        raw = None
        if ok:
            ok, raw = self._cap.retrieve()
        if not ok or raw is None:
            if self._is_file:
                raise _StreamEnded(f"the video file ended after {self._count} frames")
            # A device may recover (a USB hiccup); keep trying, and let read() time out meanwhile.
            self._failures += 1
            self._miss = f"VideoCapture.grab() failed {self._failures} times in a row"
            self._stop_event.wait(0.01)
            return None
        self._failures = 0
        self._next = stamp + self._period
        return raw, stamp

    def _release(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _stall_hint(self) -> str:
        if self._is_file:
            return "the file has no more frames"
        return (
            "check the cable and USB bandwidth (several cameras on one hub), that no other program took the camera, "
            "and that a dark scene is not slowing auto-exposure below the frame rate"
        )

    def _to_rgb(self, raw: np.ndarray) -> np.ndarray:
        if raw.ndim == 2:  # a mono device with conversion switched off
            return cv2.cvtColor(raw, cv2.COLOR_GRAY2RGB)
        return cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)  # OpenCV decodes to BGR

    def info(self) -> dict[str, Any]:
        """What the camera is: the OpenCV source, size, rate and the streaming counters."""
        return {**super().info(), "fps": self._device_fps or self.fps, "backend": self._backend}


# ---------------------------------------------------------------------------------------------------- RealSense
def _import_realsense() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        raise CameraError(f"RealSense cameras need pyrealsense2: {REALSENSE_HINT} ({e})") from None
    return rs


class RealSenseCamera(_StreamingCamera):
    """The colour stream (rgb8) of an Intel RealSense (D400 series), the first one found or the one with `serial`.
    Its intrinsics, read from the stream profile, go into info()."""

    def __init__(
        self,
        serial: str | None = None,
        width: int = 640,
        height: int = 480,
        fps: float = 30.0,
        timeout: float = 1.0,
        open_timeout: float = 5.0,
        name: str = "realsense",
    ) -> None:
        super().__init__(name, width, height, timeout, open_timeout)
        self.serial = serial
        self.fps = float(fps)
        self._pipe: Any = None
        self._intrinsics: dict[str, Any] | None = None
        self._device_info: dict[str, str] = {}
        self._wait_ms = max(100, int(1000 * min(timeout, 0.5)))  # short, so close() is not kept waiting

    def _device(self) -> str:
        return f"realsense:{self._device_info.get('serial') or self.serial or 'first found'}"

    def _start(self) -> None:
        rs = _import_realsense()
        pipe, cfg = rs.pipeline(), rs.config()
        if self.serial:
            cfg.enable_device(self.serial)
        cfg.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, round(self.fps))
        try:
            profile = pipe.start(cfg)
        except RuntimeError as e:
            raise CameraError(
                f"cannot start {self._device()} colour {self.width}x{self.height} at {self.fps:g} fps: {e}; check "
                "that `rs-enumerate-devices` lists it (serial number, a USB 3 port) and supports that mode"
            ) from None
        try:
            intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
            self._intrinsics = {
                "width": int(intr.width),
                "height": int(intr.height),
                "fx": float(intr.fx),
                "fy": float(intr.fy),
                "cx": float(intr.ppx),
                "cy": float(intr.ppy),
                "model": str(intr.model),
                "coeffs": [float(c) for c in intr.coeffs],
            }
            dev = profile.get_device()
            for key, attr in (("serial", "serial_number"), ("model", "name"), ("firmware", "firmware_version")):
                self._device_info[key] = str(dev.get_info(getattr(rs.camera_info, attr)))
        except RuntimeError as e:
            pipe.stop()
            raise CameraError(f"{self._device()} started but its colour profile cannot be read: {e}") from None
        self._pipe = pipe

    def _grab(self) -> tuple[np.ndarray, float] | None:
        try:
            frames = self._pipe.wait_for_frames(self._wait_ms)
        except RuntimeError as e:  # "Frame didn't arrive within N": read() decides when that is too long
            self._miss = str(e)
            return None
        # Device timestamps are on the camera's clock (or host wall time, which jumps), not the host's monotonic
        # clock the rest of the kit stamps with, so stamp on arrival.
        stamp = time.monotonic()
        colour = frames.get_color_frame()
        if not colour:
            self._miss = "a frameset without a colour frame"
            return None
        # Copy: get_data() borrows librealsense's buffer, which goes back to its pool with the frame.
        return np.asanyarray(colour.get_data()).copy(), stamp

    def _release(self) -> None:
        if self._pipe is not None:
            try:
                self._pipe.stop()
            except RuntimeError as e:
                log.warning("stopping %s: %s", self._device(), e)
            self._pipe = None

    def _stall_hint(self) -> str:
        return "check the USB 3 cable and port (`rs-enumerate-devices`), and that no other program streams from it"

    def info(self) -> dict[str, Any]:
        """What the camera is: serial, size, rate, factory intrinsics and the streaming counters."""
        return {**super().info(), **self._device_info, "fps": self.fps, "intrinsics": self._intrinsics}


# ------------------------------------------------------------------------------------------------------ factory
def make_camera(
    spec: str,
    robot: MockRobot | None = None,
    width: int | None = None,
    height: int | None = None,
    cfg: CameraConfig | None = None,
) -> Camera:
    """A camera from a spec (SPEC_FORMS); width/height default to cfg's. A mock needs the MockRobot it renders."""
    cfg = cfg or CameraConfig()
    w, h = width or cfg.width, height or cfg.height
    kind, _, arg = spec.strip().partition(":")
    kind = kind.lower()
    if kind == "mock":
        if robot is None or not callable(getattr(robot, "render", None)):
            from deploy.xarm.sim import current

            sim = current()  # `fame-deploy xarm-sim -- ...`: the simulated controller's physics, in this process
            if sim is None:
                raise CameraError(
                    f"camera {spec!r} renders the mock robot's scene: use --robot mock, or run the command inside "
                    "`fame-deploy xarm-sim -- COMMAND` so the simulated xArm's scene is in the same process"
                )
            robot = sim.robot
        return MockCamera(robot, arg or "realsense", w, h)
    if kind == "opencv" and arg:
        source: int | str = int(arg) if arg.isdigit() else arg
        return OpenCVCamera(source, w, h, cfg.fps, cfg.timeout, cfg.open_timeout)
    if kind == "realsense":
        return RealSenseCamera(arg or None, w, h, cfg.fps, cfg.timeout, cfg.open_timeout)
    raise ConfigError(f"unknown camera {spec!r}: use one of {', '.join(SPEC_FORMS)}")
