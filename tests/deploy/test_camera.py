"""Cameras: the mock renders the scene on the robot's clock, OpenCV sources deliver fresh RGB frames and fail loudly,
RealSense is optional, and make_camera parses every spec."""

import itertools
import sys
import threading
import time
import types

import cv2
import numpy as np
import pytest

from deploy.camera import (
    CameraConfig,
    MockCamera,
    OpenCVCamera,
    RealSenseCamera,
    make_camera,
)
from deploy.robot import MockConfig, MockRobot
from fame.errors import CameraError, ConfigError

# Wall clock (live sources deliver frames at their rate): these run alone, after the parallel part (conftest).
pytestmark = pytest.mark.serial

W, H = 64, 48
SQUARE = 8


# ------------------------------------------------------------------------------------------------------- mock
@pytest.fixture(scope="module")
def robot():
    with MockRobot(MockConfig(realtime=False)) as r:
        yield r


def test_mock_renders_scene_frames_on_the_sim_clock(robot):
    robot.reset()
    with MockCamera(robot, width=W, height=H) as cam:
        robot.advance_to(0.1)
        a = cam.read()
        robot.advance_to(0.25)
        b = cam.read()
    for f in (a, b):
        assert f.image.shape == (H, W, 3) and f.image.dtype == np.uint8
    assert a.image.std() > 10 and len(np.unique(a.image.reshape(-1, 3), axis=0)) > 20  # a scene, not a blank
    step = robot.model.opt.timestep
    assert 0.1 <= a.stamp < 0.1 + step + 1e-9
    assert 0.25 <= b.stamp < 0.25 + step + 1e-9
    assert b.index == a.index + 1


def test_mock_shows_the_current_physics_state(robot):
    robot.reset()
    robot.recover()
    with MockCamera(robot, width=W, height=H) as cam:
        before = cam.read().image.astype(float)
        q = robot.read_state().q.copy()
        q[0] += 0.4  # swing the base
        robot.servo(q)
        robot.advance_to(robot.sim_time + 1.0)
        after = cam.read().image.astype(float)
    assert np.abs(after - before).mean() > 1.0


def test_mock_info_and_bad_camera(robot):
    cam = MockCamera(robot, width=W, height=H)
    intr = cam.info()["intrinsics"]
    # fovy 42 degrees in scene.xml: f = (H / 2) / tan(21 degrees), square pixels
    assert intr["fy"] == pytest.approx(0.5 * H / np.tan(np.radians(21)))
    assert intr["fx"] == intr["fy"] and intr["cx"] == pytest.approx((W - 1) / 2)
    with pytest.raises(CameraError, match="realsense"):
        MockCamera(robot, camera="nope").open()
    with pytest.raises(CameraError, match="offscreen"):
        MockCamera(robot, width=4000, height=3000).open()
    with pytest.raises(CameraError, match="not open"):
        cam.read()


# ----------------------------------------------------------------------------------------------- OpenCV, file
def _square_x(i: int) -> int:
    return 4 * i


def _write_video(path, n=12, fps=20.0):
    """n MJPG frames (H, W) with a pure red square that moves 4 px right per frame, on black."""
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    assert out.isOpened()
    for i in range(n):
        bgr = np.zeros((H, W, 3), np.uint8)
        x = _square_x(i)
        bgr[20 : 20 + SQUARE, x : x + SQUARE] = (0, 0, 255)  # red, in OpenCV's BGR order
        out.write(bgr)
    out.release()
    return path


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    return _write_video(tmp_path_factory.mktemp("video") / "square.avi")


def test_opencv_file_frames_in_order_rgb_then_end(video):
    frames, err = [], None
    with OpenCVCamera(str(video), width=W, height=H, timeout=2.0) as cam:
        for _ in range(50):
            try:
                frames.append(cam.read())
            except CameraError as e:
                err = e
                break
        assert err is not None and "ended" in str(err)
        t0 = time.monotonic()
        with pytest.raises(CameraError):
            cam.read(timeout=1.0)
        assert time.monotonic() - t0 < 5.0
    assert len(frames) >= 3
    idx = [f.index for f in frames]
    stamps = [f.stamp for f in frames]
    assert idx == sorted(set(idx)) and idx[-1] <= 11
    assert all(b > a for a, b in itertools.pairwise(stamps))
    # the file plays at its own 20 fps, like a live camera (a lower bound only: a busy machine is slower)
    assert stamps[-1] - stamps[0] >= 0.5 * (idx[-1] - idx[0]) / 20.0
    for f in frames:
        assert f.image.shape == (H, W, 3) and f.image.dtype == np.uint8
        red = f.image[:, :, 0].astype(int) - f.image[:, :, 2]
        cols = np.flatnonzero(red.max(axis=0) > 128)
        assert cols.size, f"frame {f.index} has no red square"
        assert abs(cols.mean() - (_square_x(f.index) + (SQUARE - 1) / 2)) <= 1.5  # the frame its index says
        r, g, b = f.image[20 + SQUARE // 2, _square_x(f.index) + SQUARE // 2].astype(int)
        assert r > 200 and g < 60 and b < 60  # RGB, not OpenCV's BGR


def test_opencv_resizes_to_requested_size(video):
    with OpenCVCamera(str(video), width=32, height=24) as cam:
        f = cam.read()
        info = cam.info()
    assert f.image.shape == (24, 32, 3)
    assert info["native_resolution"] == [W, H] and info["resolution"] == [32, 24]


def test_opencv_bad_sources(tmp_path):
    with pytest.raises(CameraError, match="no video file"):
        OpenCVCamera(str(tmp_path / "missing.avi")).open()
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video" * 100)
    with pytest.raises(CameraError, match=r"junk\.avi"):
        OpenCVCamera(str(junk)).open()
    with pytest.raises(CameraError, match=r"/dev/video99.*another index"):
        OpenCVCamera(99).open()


# ----------------------------------------------------------------------------------------------- OpenCV, live
class FakeCapture:
    """A live device: 8x10 BGR frames every 5 ms whose blue channel is the frame number; it ignores size requests
    and, after `limit` frames, stops delivering (grab fails, as after an unplug)."""

    def __init__(self, limit=None):
        self.limit = limit
        self.grabs = 0
        self.released = threading.Event()

    def __call__(self, source):
        return self

    def isOpened(self):
        return True

    def set(self, prop, value):
        return False

    def get(self, prop):
        return 0.0

    def getBackendName(self):
        return "FAKE"

    def grab(self):
        time.sleep(0.005)
        if self.limit is not None and self.grabs >= self.limit:
            return False
        self.grabs += 1
        return True

    def retrieve(self):
        bgr = np.zeros((8, 10, 3), np.uint8)
        bgr[..., 0] = (self.grabs - 1) % 256
        return True, bgr

    def release(self):
        self.released.set()


def test_opencv_live_reads_newest_frame_not_queued_ones(monkeypatch):
    fake = FakeCapture()
    monkeypatch.setattr(cv2, "VideoCapture", fake)
    with OpenCVCamera(0, width=20, height=16) as cam:
        first = cam.read()
        time.sleep(0.3)  # ~60 frames arrive meanwhile
        grabbed = fake.grabs
        f = cam.read()
        g = cam.read()
    assert fake.released.is_set()
    assert f.image.shape == (16, 20, 3)
    assert f.index >= grabbed - 2 and f.index > first.index + 10  # the newest, not the next in a queue
    assert int(f.image[0, 0, 2]) == f.index % 256 and f.image[..., 0].max() == 0  # blue stays blue after BGR->RGB
    assert g.index > f.index and g.stamp > f.stamp


def test_opencv_live_camera_that_stops_raises_within_timeout(monkeypatch):
    monkeypatch.setattr(cv2, "VideoCapture", FakeCapture(limit=3))
    with OpenCVCamera(0, width=10, height=8) as cam:
        indices = []
        with pytest.raises(CameraError, match=r"no new frame.*/dev/video0.*grab\(\) failed"):
            for _ in range(10):
                t0 = time.monotonic()
                indices.append(cam.read(timeout=0.3).index)
        assert time.monotonic() - t0 < 5.0
    assert indices and indices == sorted(set(indices)) and indices[-1] <= 2


# -------------------------------------------------------------------------------------------------- RealSense
def test_realsense_without_pyrealsense2_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import fails, installed or not
    with pytest.raises(CameraError, match=r"pip install 'fame-kit\[realsense\]'"):
        with RealSenseCamera():
            pass


def _fake_realsense(frames=3, fail_start=None):
    """A stand-in for pyrealsense2 with the calls RealSenseCamera makes; it records what it was asked."""
    rs = types.ModuleType("pyrealsense2")
    rs.calls = []
    rs.stream = types.SimpleNamespace(color="color")
    rs.format = types.SimpleNamespace(rgb8="rgb8")
    rs.camera_info = types.SimpleNamespace(serial_number="serial_number", name="name", firmware_version="fw")
    intr = types.SimpleNamespace(
        width=32, height=24, fx=30.0, fy=31.0, ppx=15.5, ppy=11.5, model="Brown Conrady", coeffs=[0.1, 0, 0, 0, 0]
    )
    profile = types.SimpleNamespace(
        get_stream=lambda s: types.SimpleNamespace(
            as_video_stream_profile=lambda: types.SimpleNamespace(get_intrinsics=lambda: intr)
        ),
        get_device=lambda: types.SimpleNamespace(get_info=lambda k: {"serial_number": "123"}.get(k, "D435")),
    )

    class config:
        def enable_device(self, serial):
            rs.calls.append(("enable_device", serial))

        def enable_stream(self, *args):
            rs.calls.append(("enable_stream", *args))

    class pipeline:
        n = 0

        def start(self, cfg):
            if fail_start:
                raise RuntimeError(fail_start)
            return profile

        def wait_for_frames(self, timeout_ms):
            time.sleep(0.01)
            if self.n >= frames:
                time.sleep(min(timeout_ms, 50) / 1000)
                raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
            self.n += 1
            img = np.full((24, 32, 3), (200, 10, 20), np.uint8)
            colour = types.SimpleNamespace(get_data=lambda: img)
            return types.SimpleNamespace(get_color_frame=lambda: colour)

        def stop(self):
            rs.calls.append(("stop",))

    rs.config, rs.pipeline = config, pipeline
    return rs


def test_realsense_stream_intrinsics_and_timeout(monkeypatch):
    rs = _fake_realsense(frames=3)
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    with RealSenseCamera("123", width=32, height=24, fps=30, timeout=0.3) as cam:
        f = cam.read()
        info = cam.info()
        with pytest.raises(CameraError, match="didn't arrive"):
            for _ in range(10):
                cam.read()
    assert ("enable_device", "123") in rs.calls
    assert ("enable_stream", "color", 32, 24, "rgb8", 30) in rs.calls
    assert rs.calls[-1] == ("stop",)
    assert f.image.shape == (24, 32, 3) and tuple(f.image[0, 0]) == (200, 10, 20)  # rgb8 passes through as is
    assert info["intrinsics"]["fx"] == 30.0 and info["intrinsics"]["cy"] == 11.5 and info["serial"] == "123"


def test_realsense_start_failure_is_actionable(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", _fake_realsense(fail_start="No device connected"))
    with pytest.raises(CameraError, match=r"No device connected.*rs-enumerate-devices"):
        RealSenseCamera().open()


# ------------------------------------------------------------------------------------------------ make_camera
def test_make_camera_parses_every_form(robot):
    cam = make_camera("mock", robot=robot, width=W, height=H)
    assert isinstance(cam, MockCamera) and cam.camera == "realsense" and (cam.width, cam.height) == (W, H)
    assert make_camera("mock:realsense", robot=robot).camera == "realsense"
    assert make_camera("mock:top", robot=robot).camera == "top"
    cam = make_camera("opencv:2")
    assert isinstance(cam, OpenCVCamera) and cam.source == 2 and (cam.width, cam.height) == (640, 480)
    assert make_camera("opencv:/tmp/v.avi").source == "/tmp/v.avi"
    cam = make_camera("realsense", cfg=CameraConfig(width=848, height=480, fps=15))
    assert isinstance(cam, RealSenseCamera) and cam.serial is None and cam.width == 848 and cam.fps == 15
    assert make_camera("realsense:0123456789").serial == "0123456789"


@pytest.mark.parametrize("spec", ["", "opencv", "opencv:", "usb:0", "kinect"])
def test_make_camera_rejects_bad_specs(spec):
    with pytest.raises(ConfigError, match=r"opencv:N.*realsense:SERIAL"):
        make_camera(spec)


def test_make_camera_mock_needs_a_mock_robot():
    with pytest.raises(CameraError, match="renders the mock robot"):
        make_camera("mock")
    with pytest.raises(ConfigError):
        CameraConfig(width=0)
