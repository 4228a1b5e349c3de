"""A foreign LeRobot dataset's metadata (meta/info.json, meta/stats.json) and its tables' columns, checked before
anything is imported: each refusal names the file, the key or column, and what is wrong."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from fame.errors import InteropError
from fame.jsondoc import NUMBER, Where, describe, is_kind, load_object
from teleop.lerobot import format as fmt

REPAIR = "the dataset is not in LeRobot v3.0's layout: repair the file, or write the dataset again with lerobot"


def read_info(root: str | Path) -> dict[str, Any]:
    """meta/info.json of a dataset, refusing versions other than v3.x with what to do and any key of another shape."""
    path = Path(root) / fmt.INFO_PATH
    if not path.is_file():
        raise InteropError(f"{root} is not a LeRobot dataset: it has no {fmt.INFO_PATH}")
    info = load_object(path, InteropError, "an object (LeRobot's info.json)", REPAIR)
    version = str(info.get("codebase_version", "?"))
    if not version.startswith("v3."):
        hint = (
            " (convert it with lerobot's `python -m lerobot.datasets.v30.convert_dataset_v21_to_v30`)"
            if version.startswith("v2")
            else ""
        )
        raise InteropError(f"{root} is LeRobot format {version}; the kit reads {fmt.CODEBASE_VERSION}{hint}")
    at = Where(path, InteropError, REPAIR)
    feats = at.get(info, "features", dict, "an object of feature name -> {dtype, shape, names}")
    if not feats:
        (at / "features").fail("is empty (a dataset has at least a camera, a state and an action)")
    for name, ft in feats.items():
        f = at / "features" / name
        f.check(ft, dict, "an object with dtype, shape and names")
        f.get(ft, "dtype", str, "a string such as float32, int64, video or image")
        shape = f.get(ft, "shape", list, "a list of sizes, e.g. [4]")
        if not all(is_kind(n, int) and n >= 0 for n in shape):
            (f / "shape").fail(f"is {shape}, not a list of sizes (integers >= 0)")
        f.get(ft, "names", (list, dict, type(None)), "a list of names, an object of them, or null", None)
    if at.get(info, "fps", NUMBER, "the frame rate in Hz (a number > 0)") <= 0:
        (at / "fps").fail(f"is {info['fps']}, not a frame rate in Hz (a number > 0)")
    if any(ft["dtype"] == "video" for ft in feats.values()):
        at.get(info, "video_path", str, "the videos' path template, e.g. " + fmt.VIDEO_PATH)
    at.get(info, "robot_type", (str, type(None)), None, None)
    return info


def check_stats(root: str | Path) -> None:
    """meta/stats.json, where there is one: an object of feature name -> {statistic: a number or nested lists of
    numbers}. The kit computes its own statistics, but a garbled file says the dataset was not written whole (and
    LeRobot itself would fail on it when it normalises)."""
    path = Path(root) / fmt.STATS_PATH
    if not path.is_file():
        return
    want = "an object of feature name -> {statistic: numbers}"
    stats = load_object(path, InteropError, want, REPAIR)
    at = Where(path, InteropError, REPAIR)
    for name, st in stats.items():
        (at / name).check(st, dict, "an object of statistic name (mean, std, min, max, ...) -> numbers")
        for stat, value in st.items():
            if not _numbers(value):
                (at / name / stat).fail(f"is {describe(value)}, not a number or a list of numbers")


def _numbers(value: Any) -> bool:
    """A number, or a (nested, non-empty) list of numbers."""
    if isinstance(value, list):
        return bool(value) and all(_numbers(v) for v in value)
    return is_kind(value, NUMBER)


def data_columns(info: dict[str, Any], camera: str, kit_columns: bool) -> dict[str, str]:
    """The columns the importer reads from every data/ file, and why each (what LeRobot v3.0 keeps there)."""
    need = {
        "index": "the row's place in the dataset",
        "episode_index": "the episode a row belongs to",
        "frame_index": "the row's place in its episode",
    }
    if fmt.STAMP_KEY not in info["features"]:
        need["timestamp"] = "the frame's time in seconds"
    if info["features"][camera]["dtype"] == "image":
        need[camera] = "the camera's images"
    if kit_columns:  # a foreign map names its own columns and says which are missing
        need[fmt.STATE_KEY] = "the kit's proprio"
        need[fmt.ACTION_KEY] = "the kit's action"
    return need


def number_columns(info: dict[str, Any]) -> dict[str, int | None]:
    """The data/ columns that hold numbers, each with its count per row: every numeric feature of info.json (LeRobot
    stores a (1,) shape as a plain number, an (N,) shape as a list of N; None: more axes, not checked) and the row
    indices LeRobot always writes."""
    out: dict[str, int | None] = dict.fromkeys(fmt.DEFAULT_FEATURES, 1)
    for name, ft in info["features"].items():
        if ft["dtype"].startswith(("float", "int", "uint", "bool")):  # not video, image, string, audio...
            out[name] = (ft["shape"] or [1])[0] if len(ft["shape"]) <= 1 else None
    return out


def check_columns(path: Path, table: Any, numbers: dict[str, int | None], texts: tuple[str, ...] = (),
                  info: dict[str, Any] | None = None) -> None:  # fmt: skip
    """Refuse a column of `table` (the parquet file `path`) that the importer would misread: each of `numbers`
    (column -> numbers per row) must hold that many numbers in every row, each of `texts` lists of text; a width
    that `info` declares is named as its shape. Columns the table lacks are left to the caller, which knows which it
    needs."""
    pa, _ = fmt.arrow()
    import pyarrow.compute as pc

    def fail(name: str, problem: str) -> None:
        raise InteropError(f"{path}: column {name!r} {problem}; {REPAIR}")

    def is_list(t: Any) -> bool:
        return pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t)

    for name, width in numbers.items():
        if name not in table.column_names or width is None:
            continue
        col = table.column(name)
        listed = is_list(col.type)
        value = col.type.value_type if listed else col.type
        if not (pa.types.is_integer(value) or pa.types.is_floating(value) or pa.types.is_boolean(value)):
            fail(name, f"holds {col.type}, not numbers")
        if col.null_count or (listed and pc.list_flatten(col).null_count):
            fail(name, "has empty (null) cells where numbers belong")
        counts = set(pc.list_value_length(col).to_pylist()) if listed else {1}
        if counts - {width}:
            have = " to ".join(str(n) for n in sorted({min(counts), max(counts)}))
            declared = info is not None and name in info["features"]
            said = f' of {fmt.INFO_PATH}\'s features[{json.dumps(name)}]["shape"]' if declared else ""
            fail(name, f"holds {have} number{'s' * (max(counts) != 1)} per row, not the {width}{said}")
    for name in texts:
        kind = table.schema.field(name).type if name in table.column_names else None
        if kind is not None and not (is_list(kind) and pa.types.is_string(kind.value_type)):
            fail(name, f"holds {kind}, not lists of text")


def episode_columns(info: dict[str, Any], camera: str) -> dict[str, str]:
    """The columns the importer reads from every meta/episodes/ file, and why each."""
    need = {"episode_index": "the episode's index, as its rows in data/ carry it"}
    if info["features"][camera]["dtype"] == "video":
        for col in ("chunk_index", "file_index"):
            need[f"videos/{camera}/{col}"] = "which video file holds the episode's frames"
        need[f"videos/{camera}/from_timestamp"] = "where in the video the episode starts"
    return need


def episode_numbers(info: dict[str, Any], camera: str) -> dict[str, int | None]:
    """The meta/episodes/ columns that hold one number per row: those episode_columns names, and the video's end."""
    return dict.fromkeys([*episode_columns(info, camera), f"videos/{camera}/to_timestamp"], 1)


def video_path(root: Path, info: dict[str, Any], camera: str, chunk: int, file: int) -> Path:
    """The video file of `camera` in chunk `chunk`, file `file`, from info.json's video_path template."""
    try:
        return root / info["video_path"].format(video_key=camera, chunk_index=chunk, file_index=file)
    except (KeyError, IndexError, ValueError) as e:
        (Where(root / fmt.INFO_PATH, InteropError, REPAIR) / "video_path").fail(
            f"is {describe(info['video_path'])}, not a template with {{video_key}}, {{chunk_index}} and "
            f"{{file_index}} ({type(e).__name__}: {e})"
        )
