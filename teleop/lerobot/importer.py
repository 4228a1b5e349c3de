"""`fame-teleop import --format lerobot`: a LeRobot v3.0 dataset on disk as the kit's episodes, so FAME trains on it.

The kit's own exports come back as they were (their columns carry the kit's units and each episode's record). Any
other dataset must say how its state and action become the kit's contracts (teleop/lerobot/mapping.py), or is refused.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from fame.data.episode import EpisodeMeta, EpisodeWriter
from fame.errors import EpisodeError, InteropError
from teleop.lerobot import format as fmt
from teleop.lerobot import metadata
from teleop.lerobot.mapping import PRESETS, ActionMap, StateMap, parse_action_map, parse_state_map
from teleop.lerobot.output import staged
from teleop.lerobot.video import decode

log = logging.getLogger(__name__)


@dataclass
class ImportConfig:
    """How to read a LeRobot dataset: the camera key, the state and action maps (None: the kit's own export)."""

    camera: str | None = None
    state_map: str | None = None
    action_map: str | None = None
    overwrite: bool = False
    progress: bool = True


@dataclass
class ImportResult:
    """The episodes written, and how the columns were read."""

    out: Path
    episodes: int
    frames: int
    camera: str
    mapping: str  # "kit" or the maps used


def _camera(info: dict[str, Any], wanted: str | None) -> str:
    cams = [k for k, ft in info["features"].items() if ft["dtype"] in ("video", "image")]
    if wanted is not None:
        key = wanted if wanted in cams else fmt.IMAGE_PREFIX + wanted
        if key not in cams:
            raise InteropError(f"--camera {wanted}: the dataset's cameras are {', '.join(cams) or 'none'}")
        return key
    if len(cams) != 1:
        raise InteropError(f"the dataset has {len(cams)} cameras ({', '.join(cams) or 'none'}); pick one with --camera")
    return cams[0]


# The kit's own columns read through the same maps: proprio and action as they are (gripper ends included).
KIT_STATE_MAP = f"position={fmt.STATE_KEY}[0:3],gripper={fmt.STATE_KEY}[3]@1:0"
KIT_ACTION_MAP = f"delta={fmt.ACTION_KEY}[0:3],gripper={fmt.ACTION_KEY}[3]@-1:1"
KIT_YAW = f",yaw={fmt.ACTION_KEY}[4]"


def _kit_columns(info: dict[str, Any]) -> tuple[bool, bool]:
    """Whether the state and the action are in the kit's contract (named as the kit's export names them)."""
    feats = info["features"]
    state, action = feats.get(fmt.STATE_KEY, {}), feats.get(fmt.ACTION_KEY, {})
    kit_state = state.get("names") == fmt.STATE_NAMES and list(state.get("shape", [])) == [4]
    n = (action.get("shape") or [0])[0]
    return kit_state, n in (4, 5) and action.get("names") == fmt.ACTION_NAMES[:n]


def _maps(info: dict[str, Any], cfg: ImportConfig) -> tuple[StateMap | None, ActionMap | None, str]:
    """The state and action maps to use; None, None when both columns are the kit's own."""
    state_text, action_text = cfg.state_map, cfg.action_map
    for name in {state_text, action_text} & set(PRESETS):
        state_text = PRESETS[name][0] if state_text == name else state_text
        action_text = PRESETS[name][1] if action_text == name else action_text
    kit_state, kit_action = _kit_columns(info)
    if state_text is None and action_text is None and kit_state and kit_action:
        return None, None, "kit"
    state_text = state_text or (KIT_STATE_MAP if kit_state else None)
    five = (info["features"].get(fmt.ACTION_KEY, {}).get("shape") or [0])[0] == 5
    action_text = action_text or ((KIT_ACTION_MAP + (KIT_YAW if five else "")) if kit_action else None)
    feats = info["features"]

    def describe(key: str) -> str:
        ft = feats.get(key)
        if ft is None:
            return f"the dataset has no {key!r}"
        return f"its {key} is {ft['dtype']} {list(ft['shape'])} named {ft.get('names')}"

    missing = []
    if state_text is None:
        missing.append(f"--state-map ({describe(fmt.STATE_KEY)}, not the kit's proprio {fmt.STATE_NAMES})")
    if action_text is None:
        missing.append(f"--action-map ({describe(fmt.ACTION_KEY)}, not the kit's action {fmt.ACTION_NAMES[:4]})")
    if missing:
        joint, action = PRESETS["ufactory-joint"]
        raise InteropError(
            "this dataset's state or action is not in the kit's contract; it needs "
            + " and ".join(missing)
            + f". E.g. --state-map '{joint}' --action-map '{action}' (the preset ufactory-joint names both, for "
            "UFACTORY's xArm joint-space recordings); the map language: fame-teleop import --help"
        )
    return parse_state_map(state_text), parse_action_map(action_text), f"state {state_text}; action {action_text}"


def _read_table(root: Path, folder: str, need: dict[str, str], numbers: dict[str, int | None],
                texts: tuple[str, ...] = (), info: dict[str, Any] | None = None) -> dict[str, np.ndarray]:  # fmt: skip
    """All chunk-*/file-*.parquet under `folder` as columns: number lists as (N, D) arrays, the rest (N,) arrays.
    Each file must have the columns `need` names (column -> what it holds), and those of `numbers` and `texts` it has
    must be of their kind (metadata.check_columns). Per-episode statistics are left out (the kit recomputes what it
    needs)."""
    pa, pq = fmt.arrow()
    paths = sorted((root / folder).glob("*/*.parquet"))
    if not paths:
        raise InteropError(f"{root} has no {folder}/chunk-*/file-*.parquet files")
    tables = []
    for p in paths:
        try:
            table = pq.read_table(p)
        except (OSError, pa.ArrowException) as e:
            raise InteropError(f"{p}: not a readable parquet file ({e}); {metadata.REPAIR}") from None
        missing = [f"{c!r} ({why})" for c, why in need.items() if c not in table.column_names]
        if missing:
            raise InteropError(
                f"{p} has no column {', '.join(missing)}; its columns: {', '.join(table.column_names)}; "
                + metadata.REPAIR
            )
        metadata.check_columns(p, table, numbers, texts, info)
        tables.append(table)
    table = pa.concat_tables(tables, promote_options="default")
    out = {}
    for name in table.column_names:
        if name.startswith("stats/"):
            continue
        col = table.column(name).combine_chunks()
        is_list = pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type)
        if is_list and (pa.types.is_floating(col.type.value_type) or pa.types.is_integer(col.type.value_type)):
            out[name] = np.asarray(col.to_pylist(), np.float64)
        elif is_list:
            out[name] = np.array([*col.to_pylist(), None], dtype=object)[:-1]  # lists of text stay lists
        else:
            out[name] = col.to_numpy(zero_copy_only=False)
    return out


def _image_frames(root: Path, info: dict[str, Any], key: str, ep: dict[str, Any], rows: dict[str, np.ndarray]):
    """(T, H, W, 3) uint8 RGB frames of one episode, from its stretch of the MP4, or PNG/JPEG bytes in the parquet."""
    if info["features"][key]["dtype"] == "image":
        imgs = []
        for i, cell in enumerate(rows[key]):
            data = cell.get("bytes") if isinstance(cell, dict) else cell
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if isinstance(data, bytes) else None
            if bgr is None:
                raise InteropError(
                    f"episode {ep['episode_index']} of {root}/data: frame {i} of column {key!r} is not a PNG or JPEG "
                    f"image; {metadata.REPAIR}"
                )
            imgs.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        return np.stack(imgs)
    path = metadata.video_path(root, info, key, int(ep[f"videos/{key}/chunk_index"]),
                               int(ep[f"videos/{key}/file_index"]))  # fmt: skip
    start = float(ep[f"videos/{key}/from_timestamp"])
    end = ep.get(f"videos/{key}/to_timestamp")
    end = start + len(rows["frame_index"]) / float(info["fps"]) if end is None else float(end)
    try:
        images, _ = decode(path, start, end)
    except InteropError as e:
        raise InteropError(f"episode {ep['episode_index']}'s frames: {e}; {metadata.REPAIR}") from None
    return images


def import_lerobot(root: str | Path, out: str | Path, cfg: ImportConfig | None = None) -> ImportResult:
    """Write each episode of the LeRobot dataset at `root` as an episode file in `out` (episode_NNNN.mcap).

    The dataset's metadata and tables are checked first (teleop/lerobot/metadata.py), so that a malformed one is
    refused before anything is written. Staged in OUT.partial/ (teleop/lerobot/output.py): an error or Ctrl-C leaves
    nothing behind.
    """
    cfg = cfg or ImportConfig()
    root, out = Path(root), Path(out)
    info = metadata.read_info(root)
    metadata.check_stats(root)
    key = _camera(info, cfg.camera)
    state_map, action_map, mapping = _maps(info, cfg)
    need = metadata.data_columns(info, key, state_map is None)
    data = _read_table(root, "data", need, metadata.number_columns(info), info=info)
    episodes = _read_table(root, "meta/episodes", metadata.episode_columns(info, key),
                           metadata.episode_numbers(info, key), texts=("tasks",))  # fmt: skip
    tasks = _tasks(root)
    with staged(out, root, cfg.overwrite, "folder of episodes", lambda p: any(p.glob("*.mcap"))) as tmp:
        frames = _write(root, info, key, data, episodes, tasks, state_map, action_map, mapping, cfg, tmp)
    return ImportResult(out, len(episodes["episode_index"]), frames, key, mapping)


def _write(root, info, key, data, episodes, tasks, state_map, action_map, mapping, cfg, tmp) -> int:
    """Each episode of the dataset as an episode file in `tmp`; returns the frame count."""
    order = np.argsort(data["index"], kind="stable")
    data = {k: v[order] for k, v in data.items()}
    frames = 0
    for i in tqdm(range(len(episodes["episode_index"])), desc="import from LeRobot", unit="ep",
                  disable=not cfg.progress):  # fmt: skip
        ep = {k: v[i] for k, v in episodes.items()}
        sel = data["episode_index"] == ep["episode_index"]
        rows = {k: v[sel] for k, v in data.items()}
        rows = {k: v[np.argsort(rows["frame_index"], kind="stable")] for k, v in rows.items()}
        n = len(rows["frame_index"])
        if n == 0:
            raise InteropError(
                f"episode {ep['episode_index']} of {root}/meta/episodes has no rows in {root}/data (no row's "
                f"episode_index is {ep['episode_index']}); {metadata.REPAIR}"
            )
        images = _image_frames(root, info, key, ep, rows)
        if len(images) != n:
            raise InteropError(f"episode {ep['episode_index']} has {n} rows but {len(images)} frames of {key}")
        if state_map is None:
            proprio = rows[fmt.STATE_KEY].astype(np.float32)
            actions = rows[fmt.ACTION_KEY].astype(np.float32)
        else:
            proprio = state_map.proprio(rows)
            actions = action_map.actions(rows, proprio[:, :3].astype(np.float64))
        meta = _meta(ep, info, tasks, key, mapping, root, int(rows["task_index"][0]) if "task_index" in rows else 0)
        if fmt.STAMP_KEY in rows:  # the kit's own clock
            stamps = rows[fmt.STAMP_KEY].reshape(-1)
        else:
            stamps = np.round(rows["timestamp"].astype(np.float64) * 1e9).astype(np.int64)
        joints = rows.get(fmt.JOINTS_KEY)
        if joints is None and state_map is not None and state_map.position.fk is not None:
            q = state_map.position.columns.read(rows)  # the joint angles FK was given: the episode keeps them
            joints = np.deg2rad(q) if state_map.position.fk == "deg" else q
        names = info["features"].get(fmt.JOINTS_KEY, {}).get("names")
        joint_vel = rows.get(fmt.JOINT_VEL_KEY) if joints is not None else None
        try:
            with EpisodeWriter(tmp / f"episode_{i:04d}.mcap", meta, joint_names=names) as w:
                for t in range(n):
                    w.add_step(int(stamps[t]), images[t], proprio[t], actions[t],
                               joints=None if joints is None else joints[t],
                               joint_velocities=None if joint_vel is None else joint_vel[t],
                               tcp_pose=rows[fmt.TCP_KEY][t] if fmt.TCP_KEY in rows else None,
                               gate_weights=rows[fmt.GATE_KEY][t] if fmt.GATE_KEY in rows else None)  # fmt: skip
                w.close(success=meta.success, complete=meta.complete)
        except EpisodeError as e:
            raise InteropError(f"episode {ep['episode_index']} of {root} cannot be written: {e}") from e
        frames += n
    return frames


def _tasks(root: Path) -> dict[int, str]:
    _, pq = fmt.arrow()
    path = root / fmt.TASKS_PATH
    if not path.is_file():
        return {}
    try:
        table = pq.read_table(path)
    except (OSError, fmt.arrow()[0].ArrowException) as e:
        raise InteropError(f"{path}: not a readable parquet file ({e}); {metadata.REPAIR}") from None
    if "task_index" not in table.column_names:
        raise InteropError(
            f"{path} has no column 'task_index' (each task's index, as data/ rows carry it); its columns: "
            f"{', '.join(table.column_names)}; {metadata.REPAIR}"
        )
    metadata.check_columns(path, table, {"task_index": 1})
    text = [c for c in table.column_names if c != "task_index"]
    if not text:
        return {}
    return dict(zip(table.column("task_index").to_pylist(), table.column(text[0]).to_pylist(), strict=True))


def _meta(ep: dict[str, Any], info: dict[str, Any], tasks: dict[int, str], key: str, mapping: str, root: Path,
          task_index: int) -> EpisodeMeta:  # fmt: skip
    """The kit's record back from the kit's export; otherwise what the dataset says, and where it came from."""
    if fmt.META_COLUMN in ep and isinstance(ep[fmt.META_COLUMN], str):
        try:
            record = json.loads(ep[fmt.META_COLUMN])
            if not isinstance(record, dict):
                raise EpisodeError(f"it holds {type(record).__name__}, not an object of fields")
            return EpisodeMeta.from_record(record)
        except (json.JSONDecodeError, TypeError, EpisodeError) as e:
            raise InteropError(
                f"episode {ep['episode_index']} of {root}/meta/episodes: its {fmt.META_COLUMN} column (the kit's "
                f"episode record) is not one the kit wrote ({e}); export the episodes again"
            ) from None
    source = {"format": f"lerobot {info['codebase_version']}", "dataset": str(root), "camera": key,
              "episode_index": int(ep["episode_index"]), "mapping": mapping}  # fmt: skip
    ep_tasks = list(ep.get("tasks") or []) or [tasks.get(int(task_index), "unknown task")]
    return EpisodeMeta(task=str(ep_tasks[0]), robot=str(info.get("robot_type") or "lerobot"),
                       rate_hz=float(info["fps"]), camera=key.removeprefix(fmt.IMAGE_PREFIX),
                       extra={"source": source}, complete=True)  # fmt: skip
