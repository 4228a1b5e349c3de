"""LeRobot's on-disk dataset format v3.0, as lerobot 0.4.4 writes and reads it (`lerobot/datasets/utils.py`,
`lerobot_dataset.py`, `compute_stats.py`, `video_utils.py`): paths, features, the parquet schemas, statistics."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from fame.errors import InteropError

CODEBASE_VERSION = "v3.0"
LEROBOT_VERSION = "0.4.4"  # the release whose source this module follows
CHUNK_SIZE = 1000  # DEFAULT_CHUNK_SIZE: files per chunk folder
DATA_FILE_MB = 100  # DEFAULT_DATA_FILE_SIZE_IN_MB
VIDEO_FILE_MB = 200  # DEFAULT_VIDEO_FILE_SIZE_IN_MB
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # DEFAULT_QUANTILES, stored as q01, q10, q50, q90, q99

# The kit's columns. Names say the kit's units, so an importer can tell its own exports from foreign data.
STATE_KEY, ACTION_KEY, IMAGE_PREFIX = "observation.state", "action", "observation.images."
JOINTS_KEY, JOINT_VEL_KEY, TCP_KEY = "observation.joints", "observation.joint_velocities", "observation.tcp_pose"
GATE_KEY, STAMP_KEY = "fame.gate_weights", "fame.t_ns"
STATE_NAMES = ["ee_x_m", "ee_y_m", "ee_z_m", "gripper_opening"]
ACTION_NAMES = ["ee_dx_m", "ee_dy_m", "ee_dz_m", "gripper_cmd", "ee_dyaw_rad"]
TCP_NAMES = ["x", "y", "z", "qx", "qy", "qz", "qw"]
META_COLUMN, FACTORS_COLUMN = "fame/episode", "fame/factors"  # extra episode-table columns (JSON text)


def arrow() -> tuple[Any, Any]:
    """pyarrow and pyarrow.parquet, or an error saying how to install them."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:
        raise InteropError(
            "LeRobot datasets need pyarrow and PyAV: pip install 'fame-kit[lerobot]' (or pip install pyarrow av)"
        ) from e
    return pa, pq


def hf_feature(ft: dict[str, Any]) -> dict[str, Any]:
    """A numeric LeRobot feature -> its Hugging Face `datasets` feature, as get_hf_features_from_features makes it
    (a (1,) shape is a plain Value, an (N,) shape a fixed-length List)."""
    value = {"dtype": ft["dtype"], "_type": "Value"}
    if list(ft["shape"]) == [1]:
        return value
    if len(ft["shape"]) == 1:
        return {"feature": value, "length": int(ft["shape"][0]), "_type": "List"}
    raise InteropError(f"feature of shape {ft['shape']} is not a vector; the kit writes vectors only")


def arrow_type(ft: dict[str, Any]) -> Any:
    """The arrow type of a numeric feature's data column: float32/int64, or a fixed-size list of them."""
    pa, _ = arrow()
    scalar = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_()}[ft["dtype"]]
    return scalar if list(ft["shape"]) == [1] else pa.list_(scalar, int(ft["shape"][0]))


def data_schema(features: dict[str, dict[str, Any]]) -> Any:
    """The data parquet's schema, with the `huggingface` metadata that `datasets` writes beside it."""
    pa, _ = arrow()
    numeric = {k: ft for k, ft in features.items() if ft["dtype"] not in ("video", "image")}
    meta = {"info": {"features": {k: hf_feature(ft) for k, ft in numeric.items()}}}
    return pa.schema([pa.field(k, arrow_type(ft)) for k, ft in numeric.items()],
                     metadata={"huggingface": json.dumps(meta)})  # fmt: skip


def feature_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """compute_stats.get_feature_stats of numbers x (T, D) or (T,): min, max, mean, std, count, quantiles over T."""
    flat = np.asarray(x, np.float64).reshape(len(x), -1)
    stats = {"min": flat.min(0), "max": flat.max(0), "mean": flat.mean(0), "std": flat.std(0)}
    stats |= {f"q{round(q * 100):02d}": np.quantile(flat, q, axis=0) for q in QUANTILES}
    return {**stats, "count": np.array([len(x)])}


def image_histogram(images: np.ndarray) -> np.ndarray:
    """Per-channel counts of each value 0..255 of images (T, H, W, 3) uint8: (3, 256), summable over episodes."""
    return np.stack([np.bincount(images[..., c].ravel(), minlength=256) for c in range(3)])


def image_stats(hist: np.ndarray, frames: int) -> dict[str, np.ndarray]:
    """LeRobot's per-channel image statistics, scaled to [0, 1], each (3, 1, 1), exactly from value counts (3, 256):
    the quantiles interpolate as np.quantile does on the sorted pixels."""
    v = np.arange(256, dtype=np.float64)
    n = hist.sum(1, keepdims=True).astype(np.float64)
    mean = (hist * v).sum(1, keepdims=True) / n
    std = np.sqrt((hist * (v - mean) ** 2).sum(1, keepdims=True) / n)
    cum = np.cumsum(hist, axis=1)

    def kth(k: np.ndarray) -> np.ndarray:  # the k-th smallest pixel (0-based) per channel
        return np.array([np.searchsorted(cum[c], k[c], side="right") for c in range(3)], np.float64)

    stats = {"min": kth(np.zeros(3)), "max": kth(n[:, 0] - 1), "mean": mean[:, 0], "std": std[:, 0]}
    for q in QUANTILES:
        pos = q * (n[:, 0] - 1)
        lo, hi = kth(np.floor(pos)), kth(np.ceil(pos))
        stats[f"q{round(q * 100):02d}"] = lo + (pos - np.floor(pos)) * (hi - lo)
    out = {k: (val / 255.0).reshape(3, 1, 1) for k, val in stats.items()}
    return {**out, "count": np.array([frames])}
