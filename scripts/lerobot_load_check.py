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


def main(root: Path) -> int:
    """Compare LeRobotDataset's samples with the files; print a summary; 0 when all agree."""
    info = json.loads((root / "meta/info.json").read_text())
    keys = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    ds = LeRobotDataset("local/fame-kit-export", root=root)
    rows = pq.read_table(sorted((root / "data").glob("*/*.parquet"))[0]).to_pydict()
    episodes = pq.read_table(sorted((root / "meta/episodes").glob("*/*.parquet"))[0]).to_pylist()
    bad, decoded = 0, {}
    for i in range(len(ds)):
        item = ds[i]
        if not np.allclose(item["action"].numpy(), rows["action"][i]):
            bad += 1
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
    print(f"LeRobotDataset: {ds.num_episodes} episodes, {ds.num_frames} frames at {ds.fps} fps, "
          f"task {ds[0]['task']!r}; {bad} samples differ from the files")  # fmt: skip
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
