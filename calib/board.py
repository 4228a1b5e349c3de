"""The ChArUco calibration board: its parameters (a small JSON file), OpenCV's board, detection and the board's pose."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fame.errors import CalibrationError, ConfigError
from fame.jsondoc import describe, load

BOARD_KIND = "charuco"


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares across x (the long side) and y, their side and the markers' side (mm), and the ArUco
    dictionary. Its frame is OpenCV's: origin at the top-left outer corner of the chessboard, x along the columns,
    y down the rows, z into the board (away from a camera that sees its face)."""

    squares: tuple[int, int] = (7, 5)
    square_mm: float = 30.0
    marker_mm: float = 22.0
    dictionary: str = "DICT_4X4_50"  # 4x4 bits: the largest cells for a given marker, read best at low resolution

    def __post_init__(self) -> None:
        sx, sy = self.squares
        if min(sx, sy) < 3:
            raise ConfigError(f"a ChArUco board needs at least 3x3 squares, not {sx}x{sy}")
        if not 0 < self.marker_mm < self.square_mm:
            raise ConfigError(f"markers ({self.marker_mm} mm) must be smaller than the squares ({self.square_mm} mm)")
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            names = [d for d in dir(cv2.aruco) if d.startswith("DICT_4X4") or d.startswith("DICT_5X5")]
            raise ConfigError(f"unknown ArUco dictionary {self.dictionary!r}: use one of OpenCV's, e.g. {names}")
        markers = sx * sy // 2
        size = int(self.dictionary.rsplit("_", 1)[-1]) if self.dictionary.rsplit("_", 1)[-1].isdigit() else 10**6
        if markers > size:
            raise ConfigError(f"a {sx}x{sy} board needs {markers} markers; {self.dictionary} has {size}")

    # ------------------------------------------------------------------ geometry
    @property
    def size_m(self) -> tuple[float, float]:
        """The chessboard's outer size (width, height) in metres."""
        return self.squares[0] * self.square_mm / 1000, self.squares[1] * self.square_mm / 1000

    @property
    def corners(self) -> int:
        """The number of inner chessboard corners (what ChArUco detection finds)."""
        return (self.squares[0] - 1) * (self.squares[1] - 1)

    def corner_points(self) -> np.ndarray:
        """Every inner corner (corners, 3) in the board frame (m), indexed as OpenCV's corner ids."""
        return np.asarray(self.cv().getChessboardCorners(), float).reshape(-1, 3)

    def centre(self) -> np.ndarray:
        """The board's centre (3,) in its frame (m)."""
        w, h = self.size_m
        return np.array([w / 2, h / 2, 0.0])

    def cv(self) -> cv2.aruco.CharucoBoard:
        """OpenCV's board object (lengths in metres, so poses come out in metres)."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(tuple(self.squares), self.square_mm / 1000, self.marker_mm / 1000, d)

    def image(self, px_per_mm: float) -> np.ndarray:
        """The board's face (H, W) uint8, exactly squares x square_mm at `px_per_mm`, no margin."""
        w = round(self.squares[0] * self.square_mm * px_per_mm)
        h = round(self.squares[1] * self.square_mm * px_per_mm)
        return self.cv().generateImage((w, h), marginSize=0, borderBits=1)

    def label(self) -> str:
        """The parameters as one line, printed on the board."""
        sx, sy = self.squares
        return f"ChArUco {sx}x{sy}, squares {self.square_mm:g} mm, markers {self.marker_mm:g} mm, {self.dictionary}"

    # ------------------------------------------------------------------ file
    def to_dict(self) -> dict[str, Any]:
        """The board JSON's contents."""
        return {"kind": BOARD_KIND, **asdict(self), "squares": list(self.squares)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BoardSpec:
        """A board from its JSON contents (the `kind` is checked)."""
        if not isinstance(d, dict):
            raise ConfigError(
                f"a board file holds an object (squares, square_mm, marker_mm, dictionary), not {describe(d)}"
            )
        if d.get("kind", BOARD_KIND) != BOARD_KIND:
            raise ConfigError(f"a board file describes a {BOARD_KIND} board, not {d.get('kind')!r}")
        try:
            return cls(tuple(int(v) for v in d["squares"]), float(d["square_mm"]), float(d["marker_mm"]),
                       str(d["dictionary"]))  # fmt: skip
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"a board file needs squares, square_mm, marker_mm and dictionary ({e})") from None

    def save(self, path: str | Path) -> Path:
        """Write the board JSON; returns its path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path | None) -> BoardSpec:
        """The board JSON `fame-calib board` wrote; None: the kit's default board (the one the mock carries)."""
        if path is None:
            return cls()
        hint = "; `fame-calib board` writes one"
        doc = load(path, ConfigError, hint)
        try:
            return cls.from_dict(doc)
        except ConfigError as e:
            raise ConfigError(f"--board {path}: {e}{hint}") from None


def parse_squares(text: str) -> tuple[int, int]:
    """'7x5' -> (7, 5)."""
    try:
        sx, sy = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"squares {text!r}: give columns x rows, e.g. 7x5") from None
    return sx, sy


# ---------------------------------------------------------------------------------------------------- detection
@dataclass
class Detection:
    """The board's inner corners found in one image: their ids (N,), pixel positions (N, 2) and board-frame
    positions (N, 3) m, and how many markers were read."""

    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray
    markers: int
    image_size: tuple[int, int]  # (width, height) of the image it was found in

    def __len__(self) -> int:
        return len(self.ids)


class BoardDetector:
    """Finds a BoardSpec's corners in images (OpenCV's CharucoDetector, sub-pixel corners)."""

    def __init__(self, board: BoardSpec) -> None:
        self.board = board
        self._cv = board.cv()
        self._detector = cv2.aruco.CharucoDetector(self._cv)

    def detect(self, image: np.ndarray) -> Detection | None:
        """The corners in an RGB (H, W, 3) or grey (H, W) uint8 image; None when fewer than 4 are found."""
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        corners, ids, _, marker_ids = self._detector.detectBoard(grey)
        if ids is None or len(ids) < 4:
            return None
        obj, img = self._cv.matchImagePoints(corners, ids)
        return Detection(
            ids=ids.reshape(-1).astype(int),
            image_points=np.asarray(img, float).reshape(-1, 2),
            object_points=np.asarray(obj, float).reshape(-1, 3),
            markers=0 if marker_ids is None else len(marker_ids),
            image_size=(grey.shape[1], grey.shape[0]),
        )


def board_pose(det: Detection, camera_matrix: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, float]:
    """The board's pose in the camera frame (4, 4) from one detection, and the RMS reprojection error (px).

    Needs 6 corners or more: fewer leave the pose poorly conditioned."""
    if len(det) < 6:
        raise CalibrationError(f"{len(det)} board corners are too few for a pose (6 or more)")
    ok, rvec, tvec = cv2.solvePnP(det.object_points, det.image_points, camera_matrix, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise CalibrationError("solvePnP found no board pose in this view")
    rvec, tvec = cv2.solvePnPRefineLM(det.object_points, det.image_points, camera_matrix, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(det.object_points, rvec, tvec, camera_matrix, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - det.image_points) ** 2, axis=1))))
    t = np.eye(4)
    t[:3, :3] = cv2.Rodrigues(rvec)[0]
    t[:3, 3] = tvec.reshape(3)
    return t, rms


def draw_detection(image: np.ndarray, det: Detection | None, colour: tuple[int, int, int] = (0, 220, 0)) -> np.ndarray:
    """A copy of an RGB image with the detected corners marked."""
    out = np.ascontiguousarray(image.copy())
    if det is not None:
        for x, y in det.image_points:
            cv2.circle(out, (round(x), round(y)), 3, colour, -1, cv2.LINE_AA)
    return out
