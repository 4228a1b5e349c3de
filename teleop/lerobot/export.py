"""`fame-teleop export --format lerobot`: a folder of the kit's episodes as a LeRobot v3.0 dataset on disk."""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from fame.contracts import GRIPPER_INDEX
from fame.data.episode import Episode, episode_paths, read_episode
from fame.errors import InteropError
from teleop.lerobot import format as fmt
from teleop.lerobot.output import staged
from teleop.lerobot.video import CODEC_NAMES, DEFAULT_CODEC, GOP, PIX_FMT, VideoWriter

log = logging.getLogger(__name__)


@dataclass
class ExportConfig:
    """What `fame-teleop export --format lerobot` writes; fps None keeps the recording rate."""

    fps: int | None = None
    codec: str = DEFAULT_CODEC
    camera_key: str | None = None  # default observation.images.<the episodes' camera name>
    include_incomplete: bool = False  # interrupted episodes are left out unless asked for
    overwrite: bool = False
    progress: bool = True


@dataclass
class ExportResult:
    """What was written: the dataset folder, its counts, and the episodes left out (with why)."""

    root: Path
    episodes: int
    frames: int
    fps: int
    skipped: list[str] = field(default_factory=list)


def _resample(ep: Episode, stride: int) -> dict[str, np.ndarray]:
    """Every `stride`-th frame; the actions of the steps in between add up (deltas), the gripper keeps the last."""
    keep = np.arange(0, len(ep), stride)
    out = {"images": ep.images[keep], "proprio": ep.proprio[keep], "t": ep.timestamps[keep]}
    if stride == 1:
        out["actions"] = ep.actions
    else:
        sums = np.add.reduceat(ep.actions, keep, axis=0)
        last = ep.actions[np.minimum(keep + stride - 1, len(ep) - 1)]
        sums[:, GRIPPER_INDEX] = last[:, GRIPPER_INDEX]
        out["actions"] = sums.astype(np.float32)
    for name in ("joints", "joint_velocities", "tcp_pose", "gate_weights"):
        value = getattr(ep, name)
        if value is not None:
            out[name] = value[keep]
    return out


class _Episodes:
    """The folder's readable, usable episodes in order, checked to agree with the first one."""

    def __init__(self, folder: Path, cfg: ExportConfig) -> None:
        self.folder, self.recover = folder, cfg.include_incomplete
        self.paths, self.skipped = [], []
        heads = []
        for p in episode_paths(folder):
            try:
                ep = read_episode(p, recover=self.recover, decode_images=False)
            except Exception as e:  # a broken file is reported and left out, not fatal
                self.skipped.append(f"{p.name}: unreadable ({e})")
                continue
            if not ep.complete and not cfg.include_incomplete:
                self.skipped.append(f"{p.name}: incomplete (pass --include-incomplete to export it)")
                continue
            self.paths.append(p)
            heads.append(ep)
        if not heads:
            raise InteropError(
                f"{folder} has no complete episodes to export" + "".join(f"\n  {s}" for s in self.skipped)
            )
        first = heads[0]
        for ep in heads[1:]:
            for what, a, b in (
                ("rate", ep.meta.rate_hz, first.meta.rate_hz),
                ("camera", ep.meta.camera, first.meta.camera),
                ("action size", ep.actions.shape[1], first.actions.shape[1]),
            ):
                if a != b:
                    raise InteropError(
                        f"{ep.path.name} has {what} {a} but {first.path.name} has {b}: a LeRobot "
                        "dataset has one of each; export them to separate datasets"
                    )
        self.rate, self.camera, self.action_dim = first.meta.rate_hz, first.meta.camera, first.actions.shape[1]
        # Optional streams become features only when every episode has them (a dataset's columns are fixed).
        optional = ("joints", "joint_velocities", "tcp_pose", "gate_weights")
        self.has = {n: all(getattr(e, n) is not None for e in heads) for n in optional}
        self.joint_names = first.joint_names
        self.sizes = {n: getattr(first, n).shape[1] for n, ok in self.has.items() if ok}
        self.tasks = list(dict.fromkeys(e.meta.task for e in heads))
        self.robot = first.meta.robot

    def __iter__(self) -> Iterator[Episode]:
        for p in self.paths:
            yield read_episode(p, recover=self.recover)


def _features(eps: _Episodes, key: str, height: int, width: int, fps: int, codec: str) -> dict[str, Any]:
    action_names = fmt.ACTION_NAMES[: eps.action_dim]
    feats: dict[str, Any] = {
        key: {
            "dtype": "video",
            "shape": [height, width, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": height,
                "video.width": width,
                "video.codec": CODEC_NAMES.get(codec, codec),
                "video.pix_fmt": PIX_FMT,
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        },
        fmt.STATE_KEY: {"dtype": "float32", "shape": [4], "names": fmt.STATE_NAMES},
        fmt.ACTION_KEY: {"dtype": "float32", "shape": [eps.action_dim], "names": action_names},
    }
    if eps.has["joints"]:
        feats[fmt.JOINTS_KEY] = {"dtype": "float32", "shape": [eps.sizes["joints"]], "names": eps.joint_names}
    if eps.has["joint_velocities"]:
        names = [f"{n}_vel" for n in eps.joint_names]
        feats[fmt.JOINT_VEL_KEY] = {"dtype": "float32", "shape": [eps.sizes["joint_velocities"]], "names": names}
    if eps.has["tcp_pose"]:
        feats[fmt.TCP_KEY] = {"dtype": "float32", "shape": [7], "names": fmt.TCP_NAMES}
    if eps.has["gate_weights"]:
        k = eps.sizes["gate_weights"]
        feats[fmt.GATE_KEY] = {"dtype": "float32", "shape": [k], "names": [f"w_{i + 1}" for i in range(k)]}
    feats[fmt.STAMP_KEY] = {"dtype": "int64", "shape": [1], "names": None}  # the kit's monotonic clock, ns
    return {**feats, **fmt.DEFAULT_FEATURES}


def _record(ep: Episode, rate: int, fps: int) -> dict[str, str]:
    """The episode's record as the export holds it: at the exported rate, saying what it was recorded at."""
    meta = ep.meta
    if fps != rate:
        meta = dataclasses.replace(meta, rate_hz=float(fps), extra={**meta.extra, "recorded_rate_hz": meta.rate_hz})
    return meta.to_record()


def _columns(d: dict[str, np.ndarray], ep_index: int, start: int, task: int, fps: int) -> dict[str, np.ndarray]:
    n = len(d["t"])
    cols = {
        fmt.STATE_KEY: d["proprio"].astype(np.float32),
        fmt.ACTION_KEY: d["actions"].astype(np.float32),
        fmt.JOINTS_KEY: d.get("joints"),
        fmt.JOINT_VEL_KEY: d.get("joint_velocities"),
        fmt.TCP_KEY: d.get("tcp_pose"),
        fmt.GATE_KEY: d.get("gate_weights"),
        fmt.STAMP_KEY: d["t"].astype(np.int64),
        # LeRobot finds frame i of an episode at i / fps in its video: the timestamps are that grid, not the clock.
        "timestamp": (np.arange(n) / fps).astype(np.float32),
        "frame_index": np.arange(n, dtype=np.int64),
        "episode_index": np.full(n, ep_index, np.int64),
        "index": np.arange(start, start + n, dtype=np.int64),
        "task_index": np.full(n, task, np.int64),
    }
    return {k: v for k, v in cols.items() if v is not None}


def _table(cols: dict[str, np.ndarray], schema: Any) -> Any:
    pa, _ = fmt.arrow()
    arrays = []
    for f in schema:
        x = cols[f.name]
        if pa.types.is_fixed_size_list(f.type):
            flat = pa.array(np.ascontiguousarray(x, f.type.value_type.to_pandas_dtype()).reshape(-1))
            arrays.append(pa.FixedSizeListArray.from_arrays(flat, type=f.type))
        else:
            arrays.append(pa.array(x.reshape(-1), f.type))
    return pa.Table.from_arrays(arrays, schema=schema)


def _tasks_table(tasks: list[str]) -> Any:
    """meta/tasks.parquet as pandas writes LeRobot's DataFrame (index: the task text, column task_index), so
    `pd.read_parquet` gives LeRobot the same frame without the kit needing pandas."""
    pa, _ = fmt.arrow()
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": None,
                "field_name": "__index_level_0__",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    schema = pa.schema(
        [pa.field("task_index", pa.int64()), pa.field("__index_level_0__", pa.string())],
        metadata={"pandas": json.dumps(pandas_meta)},
    )
    return pa.Table.from_arrays([pa.array(range(len(tasks)), pa.int64()), pa.array(tasks, pa.string())], schema=schema)


def _stats_columns(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    return {f"stats/{k}/{s}": v.tolist() for k, st in stats.items() for s, v in st.items()}


def export_lerobot(episodes_dir: str | Path, out_dir: str | Path, cfg: ExportConfig | None = None) -> ExportResult:
    """Write the episodes in `episodes_dir` as a LeRobot v3.0 dataset in `out_dir`.

    Written to OUT.partial/ and moved into place at the end; an error or Ctrl-C removes it, so an interrupted export
    leaves nothing behind (rerun it).
    """
    cfg = cfg or ExportConfig()
    fmt.arrow()
    folder, out = Path(episodes_dir), Path(out_dir)
    if not folder.is_dir():
        raise InteropError(f"{folder} is not a folder of episodes")
    eps = _Episodes(folder, cfg)
    if abs(eps.rate - round(eps.rate)) > 1e-9:
        raise InteropError(f"the episodes were recorded at {eps.rate} Hz; LeRobot's fps is a whole number")
    rate = round(eps.rate)
    fps = cfg.fps or rate
    if fps <= 0 or rate % fps:
        raise InteropError(f"--fps {fps} does not divide the recording rate {rate} Hz; choose a divisor of it")
    key = cfg.camera_key or fmt.IMAGE_PREFIX + eps.camera
    with staged(out, folder, cfg.overwrite, "LeRobot dataset", lambda p: (p / fmt.INFO_PATH).is_file()) as tmp:
        episodes, frames = _write(eps, tmp, key, rate, fps, cfg)
    return ExportResult(out, episodes, frames, fps, eps.skipped)


def _write(eps: _Episodes, tmp: Path, key: str, rate: int, fps: int, cfg: ExportConfig) -> tuple[int, int]:
    """The dataset's files into `tmp`; returns (episodes, frames)."""
    pa, pq = fmt.arrow()
    stride = rate // fps
    features: dict[str, Any] | None = None
    schema = writer = video = None
    rows: list[dict[str, Any]] = []
    all_numbers: dict[str, list[np.ndarray]] = {}
    image_hist: np.ndarray | None = None
    frames = file_index = video_file = 0
    bar = tqdm(eps, total=len(eps.paths), desc="export to LeRobot", unit="ep", disable=not cfg.progress)
    try:
        for ep_index, ep in enumerate(bar):
            d = _resample(ep, stride)
            h, w = d["images"].shape[1:3]
            if features is None:
                features = _features(eps, key, h, w, fps, cfg.codec)
                schema = fmt.data_schema(features)
            elif features[key]["shape"][:2] != [h, w]:
                raise InteropError(
                    f"{ep.path.name} has {w}x{h} frames, the first episode {features[key]['shape'][1]}"
                    f"x{features[key]['shape'][0]}: a LeRobot video key has one size"
                )
            cols = _columns(d, ep_index, frames, eps.tasks.index(ep.meta.task), fps)
            cols = {k: v for k, v in cols.items() if k in features}  # streams only some episodes have are left out
            # A new data file once this one has passed LeRobot's size limit (counted in arrow bytes; LeRobot opens
            # one before the limit would be passed, on disk size: the loader reads either).
            table = _table(cols, schema)
            if writer is None or writer.bytes >= fmt.DATA_FILE_MB * 2**20:
                if writer is not None:
                    writer.close()
                    file_index += 1
                path = tmp / fmt.DATA_PATH.format(
                    chunk_index=file_index // fmt.CHUNK_SIZE, file_index=file_index % fmt.CHUNK_SIZE
                )
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = _SizedWriter(pq.ParquetWriter(path, schema=schema, compression="snappy"))
            writer.write(table)
            if video is None or video.bytes >= fmt.VIDEO_FILE_MB * 2**20:
                if video is not None:
                    video.close()
                    video_file += 1
                path = tmp / fmt.VIDEO_PATH.format(
                    video_key=key, chunk_index=video_file // fmt.CHUNK_SIZE, file_index=video_file % fmt.CHUNK_SIZE
                )
                video = VideoWriter(path, fps, cfg.codec)
            v_from = video.frames / fps
            video.write(d["images"])
            stats = {k: fmt.feature_stats(v) for k, v in cols.items()}
            hist = fmt.image_histogram(d["images"])
            stats[key] = fmt.image_stats(hist, len(d["images"]))
            image_hist = hist if image_hist is None else image_hist + hist
            for k, v in cols.items():
                all_numbers.setdefault(k, []).append(v)
            n = len(d["t"])
            rows.append(
                {
                    "episode_index": ep_index,
                    "tasks": [ep.meta.task],
                    "length": n,
                    "data/chunk_index": file_index // fmt.CHUNK_SIZE,
                    "data/file_index": file_index % fmt.CHUNK_SIZE,
                    "dataset_from_index": frames,
                    "dataset_to_index": frames + n,
                    f"videos/{key}/chunk_index": video_file // fmt.CHUNK_SIZE,
                    f"videos/{key}/file_index": video_file % fmt.CHUNK_SIZE,
                    f"videos/{key}/from_timestamp": v_from,
                    f"videos/{key}/to_timestamp": video.frames / fps,
                    **_stats_columns(stats),
                    "meta/episodes/chunk_index": 0,
                    "meta/episodes/file_index": 0,
                    # The kit's episode record, whole (task, robot, rate, factors, success, calibration, ...).
                    fmt.META_COLUMN: json.dumps(_record(ep, rate, fps)),
                    fmt.FACTORS_COLUMN: json.dumps(ep.meta.factors),
                }
            )
            frames += n
    finally:
        bar.close()
        if writer is not None:
            writer.close()
        if video is not None:
            video.close()
    assert features is not None
    path = tmp / fmt.EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), path, compression="snappy")
    pq.write_table(_tasks_table(eps.tasks), tmp / fmt.TASKS_PATH)
    stats = {k: fmt.feature_stats(np.concatenate(v)) for k, v in all_numbers.items()}
    stats[key] = fmt.image_stats(image_hist, frames)
    (tmp / fmt.STATS_PATH).write_text(
        json.dumps({k: {s: v.tolist() for s, v in st.items()} for k, st in stats.items()}, indent=4)
    )
    info = {
        "codebase_version": fmt.CODEBASE_VERSION,
        "robot_type": eps.robot,
        "total_episodes": len(rows),
        "total_frames": frames,
        "total_tasks": len(eps.tasks),
        "chunks_size": fmt.CHUNK_SIZE,
        "data_files_size_in_mb": fmt.DATA_FILE_MB,
        "video_files_size_in_mb": fmt.VIDEO_FILE_MB,
        "fps": fps,
        "splits": {"train": f"0:{len(rows)}"},
        "data_path": fmt.DATA_PATH,
        "video_path": fmt.VIDEO_PATH,
        "features": features,
        # Not read by LeRobot; says where the dataset came from.
        "fame_kit": {"source": str(eps.folder), "recorded_rate_hz": eps.rate, "stride": stride, "video_gop": GOP},
    }
    (tmp / fmt.INFO_PATH).write_text(json.dumps(info, indent=4))
    return len(rows), frames


class _SizedWriter:
    """A ParquetWriter that counts the bytes handed to it (LeRobot starts a new file past a size)."""

    def __init__(self, writer: Any) -> None:
        self.writer, self.bytes = writer, 0

    def write(self, table: Any) -> None:
        """Append a table (one episode's rows)."""
        self.writer.write_table(table)
        self.bytes += table.nbytes

    def close(self) -> None:
        """Finish the file."""
        self.writer.close()
