"""The one observation preprocessing: what a policy sees of a camera frame, alike in training, evaluation, deployment.

Training reads recorded episodes, whose frames went through the recorder's JPEG encoding at the camera's size, and
resizes them to the policy's image size (INTER_AREA). A live frame (a Meta-World render in evaluation, a camera frame
on the robot) gets exactly that: the same JPEG round trip at the size it was captured, then the same resize. So a
policy never sees frames of another kind than it trained on (JPEG blocking and ringing included), and the features of
a recorded frame equal those of the same rendered frame bit for bit.
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING

import cv2
import numpy as np

from fame.errors import EpisodeError

if TYPE_CHECKING:
    import torch

JPEG_QUALITY = 90  # what episodes store; the policy's view of a live frame repeats it


def encode_jpeg(image: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """A frame (H, W, 3) uint8 RGB -> JPEG bytes, as episode files store camera frames."""
    bgr = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)  # OpenCV encodes BGR
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise EpisodeError(f"OpenCV could not JPEG-encode a {image.shape} frame")
    return buf.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """An encoded frame -> (H, W, 3) uint8 RGB."""
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise EpisodeError("a camera frame is not a decodable image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def resize_frames(images: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Frames (T, H, W, 3) uint8 -> (T, size[0], size[1], 3) uint8 (INTER_AREA; unchanged when already that size)."""
    h, w = size
    if images.shape[1:3] == (h, w):
        return images
    return np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in images])


def recorded_view(images: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Decoded frames of an episode file (T, H, W, 3) uint8 -> what the policy sees (T, h, w, 3) uint8."""
    return resize_frames(images, size)


def live_view(image: np.ndarray, size: tuple[int, int], quality: int = JPEG_QUALITY) -> np.ndarray:
    """A live frame (H, W, 3) uint8 RGB -> what the policy sees (h, w, 3) uint8: JPEG round trip, then the resize."""
    return recorded_view(decode_jpeg(encode_jpeg(image, quality))[None], size)[0]


class ObservationWindow:
    """The last `obs_horizon` live observations, each frame in the policy's view (live_view), as a policy batch."""

    def __init__(self, image_size: tuple[int, int], obs_horizon: int) -> None:
        self.image_size = tuple(image_size)
        self.images: deque[np.ndarray] = deque(maxlen=obs_horizon)
        self.proprio: deque[np.ndarray] = deque(maxlen=obs_horizon)
        self.state: deque[np.ndarray] = deque(maxlen=obs_horizon)

    def add(self, image: np.ndarray, proprio: np.ndarray, state: np.ndarray | None = None) -> None:
        """Append a live frame (H, W, 3) uint8, its proprio (P,) and the simulator's state (S,) when there is one;
        the first one fills the whole window."""
        view = live_view(image, self.image_size)
        for _ in range(1 if self.images else self.images.maxlen):
            self.images.append(view)
            self.proprio.append(np.asarray(proprio, np.float32))
            if state is not None:
                self.state.append(np.asarray(state, np.float32))

    def batch(self) -> dict[str, torch.Tensor]:
        """{"image": (1, T_obs, 3, h, w) uint8, "proprio": (1, T_obs, P) float32, and "state" (1, T_obs, S) float32
        when states were added}."""
        import torch  # here: the episode writer and reader use this module's JPEG and need no torch (start-up time)

        out = {
            "image": torch.from_numpy(np.stack(self.images)).permute(0, 3, 1, 2)[None],
            "proprio": torch.from_numpy(np.stack(self.proprio))[None],
        }
        if self.state:
            out["state"] = torch.from_numpy(np.stack(self.state))[None]
        return out
