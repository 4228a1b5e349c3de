"""MP4 video in and out through PyAV (the FFmpeg it bundles), as LeRobot stores camera streams."""

from __future__ import annotations

import os
from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from fame.errors import InteropError

# LeRobot's encode_video_frames defaults (lerobot 0.4.4, datasets/video_utils.py): AV1 through SVT-AV1 at preset
# 12, yuv420p, a keyframe every 2 frames so that a random frame decodes fast, constant rate factor 30. SVT-AV1 and
# libx264 are in every PyPI PyAV wheel from 14.2 to 18.1.
DEFAULT_CODEC = "libsvtav1"
CODEC_NAMES = {"libsvtav1": "av1", "libaom-av1": "av1", "libx264": "h264", "h264": "h264", "mpeg4": "mpeg4"}
PIX_FMT = "yuv420p"
GOP = 2
CRF = 30


def _av() -> Any:
    try:
        import av
    except ImportError as e:
        raise InteropError(
            "LeRobot datasets need PyAV and pyarrow: pip install 'fame-kit[lerobot]' (or pip install av pyarrow)"
        ) from e
    return av


class VideoWriter:
    """One MP4 stream at `fps`, written frame by frame across episodes; frame i is stamped i / fps exactly (time
    base 1 / fps), which is where LeRobot's loader looks for it."""

    def __init__(self, path: str | Path, fps: float, codec: str = DEFAULT_CODEC) -> None:
        av = _av()
        if codec not in av.codecs_available:
            raise InteropError(f"this PyAV's FFmpeg has no encoder {codec!r}; try libx264 or mpeg4")
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr otherwise
        self.path, self.codec, self.frames = Path(path), codec, 0
        self.rate = Fraction(fps).limit_denominator(1001)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._av, self._out, self._stream = av, av.open(str(self.path), mode="w"), None

    def write(self, images: Iterable[np.ndarray]) -> None:
        """Append frames, each (H, W, 3) uint8 RGB of the stream's size."""
        for img in images:
            if self._stream is None:
                h, w = img.shape[:2]
                if h % 2 or w % 2:
                    raise InteropError(f"frames of {w}x{h}: yuv420p video needs an even width and height")
                options = {"g": str(GOP), "crf": str(CRF)}
                if self.codec == "libsvtav1":
                    options["preset"] = "12"  # LeRobot's preset for SVT-AV1 (its fastest)
                self._stream = self._out.add_stream(self.codec, rate=self.rate, options=options)
                self._stream.width, self._stream.height, self._stream.pix_fmt = w, h, PIX_FMT
            frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self.frames  # in the encoder's time base, 1 / rate
            self._out.mux(self._stream.encode(frame))
            self.frames += 1

    @property
    def bytes(self) -> int:
        """Bytes on disk so far (the muxer buffers a little)."""
        return self.path.stat().st_size if self.path.exists() else 0

    def close(self) -> None:
        """Flush the encoder and finish the file."""
        if self._out is None:
            return
        try:
            if self._stream is not None:
                self._out.mux(self._stream.encode(None))
        finally:
            self._out.close()
            self._out = None


def probe(path: str | Path) -> dict[str, Any]:
    """Codec, size, pixel format, rate and frame count of an MP4's first video stream."""
    av = _av()
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        frames = sum(1 for _ in c.demux(s) if _.size)
        return {
            "codec": s.codec.canonical_name,  # as get_video_info names it ("av1", "h264")
            "width": s.codec_context.width,
            "height": s.codec_context.height,
            "pix_fmt": s.pix_fmt,
            "fps": float(s.average_rate) if s.average_rate else None,
            "frames": frames,
        }


def decode(path: str | Path, start_s: float = 0.0, end_s: float = float("inf")) -> tuple[np.ndarray, np.ndarray]:
    """The frames with start_s <= t < end_s (half a frame's tolerance): images (N, H, W, 3) uint8, times (N,) s."""
    av = _av()
    images, times = [], []
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                raise InteropError(f"{path} has no video stream")
            s = c.streams.video[0]
            rate = float(s.average_rate or s.guessed_rate or 0) or None
            tol = 0.5 / rate if rate else 1e-4
            if start_s > 0:
                c.seek(int(max(start_s - 1.0, 0.0) / s.time_base), stream=s, backward=True)  # then decode forward
            for frame in c.decode(s):
                t = float(frame.pts * s.time_base)
                if t < start_s - tol:
                    continue
                if t >= end_s - tol:
                    break
                images.append(frame.to_ndarray(format="rgb24"))
                times.append(t)
    except (OSError, av.error.FFmpegError) as e:  # missing, not a video, or damaged part-way
        raise InteropError(f"{path}: cannot read it as a video ({e})") from None
    if not images:
        raise InteropError(f"{path} has no frames between {start_s:.3f} s and {end_s:.3f} s")
    return np.stack(images), np.asarray(times)
