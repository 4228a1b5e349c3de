"""Load a `fame-teleop export --format lerobot` dataset with LeRobot's own LeRobotDataset and compare every frame.

LeRobot pins its own torch (below the kit's), so run this from a separate environment that has lerobot installed:

    python -m venv /tmp/lerobot && /tmp/lerobot/bin/pip install lerobot==0.4.4
    HF_HUB_OFFLINE=1 /tmp/lerobot/bin/python scripts/lerobot_load_check.py DATASET_DIR

(HF_HUB_OFFLINE: LeRobot tries the Hugging Face Hub for any file it misses; offline, a gap fails loudly.) It needs
only lerobot, pyarrow and PyAV, not the kit. Exit status 0 when every sample LeRobot returns equals the parquet rows
and the frames PyAV decodes from the MP4 at the episode's offset.
"""

import json
import sys
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
from lerobot.datasets.lerobot_dataset import LeRobotDataset


def _check(root: Path, backend: str) -> int:
    """Samples LeRobot returns through one video backend that differ from the parquet rows and the MP4 frames."""
    info = json.loads((root / "meta/info.json").read_text())
    keys = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    ds = LeRobotDataset("local/fame-kit-export", root=root, video_backend=backend)
    tables = [pq.read_table(p).to_pydict() for p in sorted((root / "data").glob("*/*.parquet"))]
    rows = {k: [v for t in tables for v in t[k]] for k in tables[0]}
    order = np.argsort(rows["index"])
    actions = np.asarray(rows["action"], np.float32)[order]
    episodes = [r for p in sorted((root / "meta/episodes").glob("*/*.parquet")) for r in pq.read_table(p).to_pylist()]
    bad, decoded = 0, {}
    for i in range(len(ds)):
        item = ds[i]
        bad += int(not np.allclose(item["action"].numpy(), actions[i]))
        ep = episodes[int(item["episode_index"])]
        for key in keys:
            path = root / info["video_path"].format(video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"],
                                                    file_index=ep[f"videos/{key}/file_index"])  # fmt: skip
            if path not in decoded:
                with av.open(str(path)) as c:
                    decoded[path] = [f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])]
            want = decoded[path][round(ep[f"videos/{key}/from_timestamp"] * ds.fps) + int(item["frame_index"])]
            got = (item[key].numpy().transpose(1, 2, 0) * 255).round().astype(np.int16)
            bad += int(np.abs(got - want).max() > 1)
    # A diffusion policy's query: two frames and eight actions around a sample, padded at the episode's ends.
    period = 1 / ds.fps
    windows = {key: [-period, 0.0] for key in keys} | {"action": [k * period for k in range(8)]}
    dw = LeRobotDataset("local/fame-kit-export", root=root, video_backend=backend, delta_timestamps=windows)
    last = episodes[0]["dataset_to_index"] - 1  # the first episode's last frame: the window runs past its end
    item = dw[last]
    bad += int(tuple(item["action"].shape) != (8, actions.shape[1]) or not bool(item["action_is_pad"][1:].all()))
    print(f"{backend}: LeRobotDataset {ds.num_episodes} episodes, {ds.num_frames} frames at {ds.fps} fps, task "
          f"{ds[0]['task']!r}; {bad} samples differ from the files")  # fmt: skip
    return bad


def main(root: Path) -> int:
    """Both of LeRobot's video backends where installed; 0 when every sample agrees."""
    bad = 0
    for backend in ("torchcodec", "pyav"):
        try:
            bad += _check(root, backend)
        except ImportError as e:
            print(f"{backend}: not installed ({e})")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
