"""Camera intrinsics from ChArUco views: capture with feedback (or a folder of images), OpenCV's calibration, checks."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calib.board import BoardDetector, Detection
from fame.errors import CalibrationError, ConfigError
from fame.jsondoc import NUMBER, Where

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
COVERAGE_GRID = (8, 6)  # cells across and down the image that the views' corners are counted in


@dataclass(frozen=True)
class IntrinsicsConfig:
    """When a view counts, how many are needed, and what error is acceptable."""

    views: int = 20  # a live capture stops once it has kept this many
    min_views: int = 8  # fewer kept views than this: refuse to calibrate
    min_corners: int = 8  # a view needs this many board corners to be kept
    novelty_px: float = 40.0  # a live view is kept only when its corners' centre or spread moved this far (px)
    max_rms: float = 1.0  # px; a larger RMS reprojection error is refused (a blurred or bent board, a wrong board)
    min_coverage: float = 0.35  # share of the image grid the views' corners must touch (the edges fix distortion)
    fix_k3: bool = True  # k3 is poorly determined by a few dozen views of a modest lens; the usual choice is to fix it
    # Tangential distortion (p1, p2) is tiny on RealSense and most USB cameras, and when free it trades off against
    # the principal point: on the mock's distortion-free renders, 20 views put cy 2-3 px off with it free and within
    # 1.3 px with it held at zero (6 seeds). Estimate it (--tangential) for a lens known to be decentred.
    tangential: bool = False
    timeout_s: float = 180.0  # a live capture gives up after this long

    def __post_init__(self) -> None:
        if self.min_views < 4 or self.views < self.min_views:
            raise ConfigError(f"views ({self.views}) must be >= min_views ({self.min_views}) >= 4")
        if self.min_corners < 6:
            raise ConfigError("min_corners must be >= 6 (a pose needs 6 corners)")


@dataclass
class Intrinsics:
    """A pinhole camera with OpenCV's distortion: K (3, 3), distortion (5,), image size, and how it was found."""

    width: int
    height: int
    camera_matrix: np.ndarray
    dist: np.ndarray
    rms: float | None = None  # px, over the views used
    views: int = 0
    coverage: float | None = None
    source: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def fx(self) -> float:
        """Focal length along x (px)."""
        return float(self.camera_matrix[0, 0])

    @property
    def fy(self) -> float:
        """Focal length along y (px)."""
        return float(self.camera_matrix[1, 1])

    @property
    def cx(self) -> float:
        """Principal point x (px, pixel centres at integers)."""
        return float(self.camera_matrix[0, 2])

    @property
    def cy(self) -> float:
        """Principal point y (px)."""
        return float(self.camera_matrix[1, 2])

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera at another resolution of the same aspect (a resized image)."""
        sx, sy = width / self.width, height / self.height
        if abs(sx - sy) > 1e-3 * max(sx, sy):
            raise CalibrationError(
                f"the calibration is for {self.width}x{self.height}; {width}x{height} has another aspect ratio "
                "(a crop, not a resize): calibrate at that size"
            )
        if (width, height) == (self.width, self.height):
            return self
        k = self.camera_matrix.copy()
        k[0, 0] *= sx
        k[1, 1] *= sy
        # Pixel centres at integers: a centre c maps to (c + 0.5) * s - 0.5.
        k[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
        k[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
        return Intrinsics(width, height, k, self.dist.copy(), self.rms, self.views, self.coverage, self.source)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form: the keys a camera's info() uses (fx, fy, cx, cy, coeffs) and the calibration's figures."""
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "model": "opencv",
            "coeffs": [float(c) for c in self.dist],
            "rms_px": self.rms,
            "views": self.views,
            "coverage": self.coverage,
            "source": self.source,
            **self.extra,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Intrinsics:
        """From the JSON form, or a camera's info()['intrinsics'] (factory intrinsics)."""
        try:
            k = np.array([[d["fx"], 0.0, d["cx"]], [0.0, d["fy"], d["cy"]], [0.0, 0.0, 1.0]], float)
            at, maybe = Where("", CalibrationError), (*NUMBER, type(None))  # the caller names the file
            coeffs = np.zeros(5)
            given = np.asarray(at.get(d, "coeffs", (list, type(None)), "a list of distortion coefficients", None)
                               or [], float).ravel()[:5]  # fmt: skip
            coeffs[: len(given)] = given
            rms = at.get(d, "rms_px", maybe, "the reprojection error in px, or null", None)
            cover = at.get(d, "coverage", maybe, "the share of the image covered, or null", None)
            return cls(int(d["width"]), int(d["height"]), k, coeffs, rms, int(d.get("views") or 0), cover,
                       str(d.get("source", "")))  # fmt: skip
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationError(f"intrinsics need width, height, fx, fy, cx, cy ({e})") from None


def coverage(views: list[Detection], size: tuple[int, int]) -> float:
    """The share of COVERAGE_GRID cells of a (width, height) image that some view's corners fall in."""
    gx, gy = COVERAGE_GRID
    hit = np.zeros((gy, gx), bool)
    for det in views:
        ix = np.clip((det.image_points[:, 0] / size[0] * gx).astype(int), 0, gx - 1)
        iy = np.clip((det.image_points[:, 1] / size[1] * gy).astype(int), 0, gy - 1)
        hit[iy, ix] = True
    return float(hit.mean())


def calibrate(views: list[Detection], size: tuple[int, int], cfg: IntrinsicsConfig, source: str = "") -> Intrinsics:
    """OpenCV's calibration from the kept views; refuses (CalibrationError) with too few views, too little of the
    image covered, or a high reprojection error, and says which."""
    good = [v for v in views if len(v) >= cfg.min_corners]
    if len(good) < cfg.min_views:
        raise CalibrationError(
            f"{len(good)} views with >= {cfg.min_corners} board corners; calibration needs {cfg.min_views}: show the "
            "whole board, tilted different ways, at several places in the image"
        )
    cov = coverage(good, size)
    if cov < cfg.min_coverage:
        raise CalibrationError(
            f"the board covered {100 * cov:.0f} % of the image; {100 * cfg.min_coverage:.0f} % is needed: move it "
            "towards the corners and edges too, where the lens distorts most"
        )
    flags = (cv2.CALIB_FIX_K3 if cfg.fix_k3 else 0) | (0 if cfg.tangential else cv2.CALIB_ZERO_TANGENT_DIST)
    obj = [v.object_points.astype(np.float32) for v in good]
    img = [v.image_points.astype(np.float32) for v in good]
    rms, k, dist, _, _, _, _, per_view = cv2.calibrateCameraExtended(obj, img, size, None, None, flags=flags)
    if not math.isfinite(rms) or rms > cfg.max_rms:
        per_view = np.asarray(per_view, float).reshape(-1)
        worst = int(np.argmax(per_view))
        raise CalibrationError(
            f"reprojection error {rms:.2f} px is above {cfg.max_rms:g} px (the worst view, {worst}, has "
            f"{float(per_view[worst]):.2f} px): check that the board is flat, the print true to scale and the "
            "board file the one printed, and avoid blurred views"
        )
    return Intrinsics(size[0], size[1], k, dist.reshape(-1)[:5], float(rms), len(good), cov, source)


def compare(measured: Intrinsics, factory: Intrinsics) -> dict[str, float]:
    """How a calibration differs from the factory's intrinsics (scaled to the same size): px and per cent."""
    f = factory.scaled(measured.width, measured.height)
    out = {}
    for key in ("fx", "fy", "cx", "cy"):
        a, b = getattr(measured, key), getattr(f, key)
        out[f"{key}_px"] = a - b
        if key in ("fx", "fy"):
            out[f"{key}_percent"] = 100 * (a - b) / b
    return out


def format_comparison(diff: dict[str, float]) -> str:
    """The comparison as one line."""
    return (
        f"measured - factory: fx {diff['fx_px']:+.1f} px ({diff['fx_percent']:+.2f} %), fy {diff['fy_px']:+.1f} px "
        f"({diff['fy_percent']:+.2f} %), cx {diff['cx_px']:+.1f} px, cy {diff['cy_px']:+.1f} px"
    )


# ---------------------------------------------------------------------------------------------------- views
def _signature(det: Detection) -> np.ndarray:
    """Where the corners are and how spread (px): two views whose signatures are close add little."""
    p = det.image_points
    return np.array([*p.mean(axis=0), p[:, 0].std(), p[:, 1].std()])


def is_novel(det: Detection, kept: list[Detection], novelty_px: float) -> bool:
    """Whether a view differs enough from every kept one (corner centre or spread moved by novelty_px)."""
    sig = _signature(det)
    return all(np.linalg.norm(sig - _signature(k)) >= novelty_px for k in kept)


def views_from_folder(folder: str | Path, detector: BoardDetector) -> tuple[list[Detection], tuple[int, int], int]:
    """Every image in a folder: (detections, image size, images read); all images must share one size."""
    folder = Path(folder)
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) if folder.is_dir() else []
    if not paths:
        raise CalibrationError(f"--from {folder}: no images ({', '.join(IMAGE_SUFFIXES)}) in that folder")
    views, size = [], None
    for p in paths:
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if bgr is None:
            raise CalibrationError(f"cannot read {p} as an image")
        s = (bgr.shape[1], bgr.shape[0])
        if size is not None and s != size:
            raise CalibrationError(f"{p} is {s[0]}x{s[1]}, the others {size[0]}x{size[1]}: one camera mode per set")
        size = s
        det = detector.detect(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        if det is not None:
            views.append(det)
    assert size is not None
    return views, size, len(paths)


@dataclass
class CaptureStatus:
    """What a live capture has so far: frames seen, views kept, corners in the last frame, coverage."""

    frames: int = 0
    kept: int = 0
    corners: int = 0
    coverage: float = 0.0
    message: str = ""

    def line(self, cfg: IntrinsicsConfig) -> str:
        """The one-line progress a terminal shows."""
        return (
            f"views kept {self.kept}/{cfg.views}  corners in view {self.corners:2d}  image covered "
            f"{100 * self.coverage:3.0f} %  frames {self.frames}  {self.message}"
        )


def capture_views(
    read: Callable[[], np.ndarray],
    detector: BoardDetector,
    cfg: IntrinsicsConfig,
    on_status: Callable[[CaptureStatus, np.ndarray, Detection | None], None] | None = None,
    max_frames: int | None = None,
) -> tuple[list[Detection], tuple[int, int]]:
    """Read frames until cfg.views novel views with enough corners are kept (or the time or max_frames runs out);
    `on_status` is told after every frame (for the screen and a preview picture)."""
    kept: list[Detection] = []
    status = CaptureStatus()
    size = None
    start = time.monotonic()
    while len(kept) < cfg.views and time.monotonic() - start < cfg.timeout_s:
        if max_frames is not None and status.frames >= max_frames:
            break
        image = read()
        size = (image.shape[1], image.shape[0])
        status.frames += 1
        det = detector.detect(image)
        status.corners = 0 if det is None else len(det)
        if det is None:
            status.message = "no board in view"
        elif len(det) < cfg.min_corners:
            status.message = f"too few corners (need {cfg.min_corners}): show more of the board"
        elif not is_novel(det, kept, cfg.novelty_px):
            status.message = "like a kept view: move or tilt the board"
        else:
            kept.append(det)
            status.kept = len(kept)
            status.coverage = coverage(kept, size)
            status.message = "kept"
        if on_status is not None:
            on_status(status, image, det)
    if size is None:
        raise CalibrationError("the camera delivered no frame")
    return kept, size
