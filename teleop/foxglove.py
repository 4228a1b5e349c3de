"""A Foxglove layout for the kit's episodes (camera, action and proprio plots, gate weights, chunk latency, TCP in 3D).

The file is Foxglove's exported-layout format (`LayoutData`: configById, layout, globalVariables, playbackConfig,
userNodes), read from Foxglove Studio 1.86's open-source code (`context/CurrentLayoutContext/actions.ts`,
`panels/Plot/config.ts`, `panels/ThreeDeeRender/IRenderer.ts`) and checked against layouts exported from the 2026
app. Two details decide whether it shows anything: every plot series reads `receiveTime`, which for an MCAP file is
the message's log time (the kit's channels have no ROS `header`, so the default `headerStamp` would plot nothing),
and the 3D panel follows the pose's own frame, since no /tf is recorded and Foxglove would not pick "base" itself.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any

from fame.data.episode import ACTION_TOPIC, CHUNK_TOPIC, GATE_TOPIC, IMAGE_TOPIC, PROPRIO_TOPIC, TCP_FRAME, TCP_TOPIC

LAYOUT_FILE = "fame-episode.layout.json"  # shipped in teleop/layouts/, made by layout() with SHIPPED_EXPERTS
SHIPPED_EXPERTS = 3  # the cell's twin's factors (camera pose, table texture, lighting)
_COLOURS = ("#e5484d", "#3fb950", "#4e98e2", "#f7df71", "#a371f7", "#f76b15", "#12a594", "#d6409f")
ACTION_LABELS = ("dx", "dy", "dz", "gripper", "yaw")
PROPRIO_LABELS = ("x", "y", "z", "gripper_opening")
CHUNK_LABELS = ("latency_ms", "observation_age_ms")


def _series(topic: str, labels: tuple[str, ...] | list[str], enabled: int | None = None) -> list[dict[str, Any]]:
    """One plot series per array entry: `values[i]` (Foxglove slices are inclusive; `[i]` is one entry)."""
    n = len(labels) if enabled is None else enabled
    return [
        {
            "value": f"{topic}.values[{i}]",
            "label": label,
            "color": _COLOURS[i % len(_COLOURS)],
            "enabled": i < n,
            "timestampMethod": "receiveTime",
            "showLine": True,
            "lineSize": 1.5,
        }
        for i, label in enumerate(labels)
    ]


def _plot(title: str, paths: list[dict[str, Any]], **extra: Any) -> dict[str, Any]:
    return {
        "foxglovePanelTitle": title,
        "lichtblickPanelTitle": title,
        "paths": paths,
        "xAxisVal": "timestamp",
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": True,
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "isSynced": True,
        "sidebarDimension": 240,
        **extra,
    }


def _split(direction: str, first: Any, second: Any, percent: float = 50.0) -> dict[str, Any]:
    return {"direction": direction, "first": first, "second": second, "splitPercentage": percent}


def layout(experts: int = SHIPPED_EXPERTS, action_dim: int = 4) -> dict[str, Any]:
    """The layout as a dict, for `experts` gate weights and `action_dim` (4, or 5 with yaw) action entries."""
    if experts < 1 or action_dim not in (4, 5):
        raise ValueError(f"a layout needs experts >= 1 and action_dim 4 or 5, got {experts}, {action_dim}")
    gate_labels = [f"w_{k + 1}" for k in range(experts)]
    panels = {
        "Image!fame-camera": {"foxglovePanelTitle": "camera", "imageMode": {"imageTopic": IMAGE_TOPIC}},
        "3D!fame-tcp": {
            "foxglovePanelTitle": f"TCP pose (frame {TCP_FRAME})",
            "followTf": TCP_FRAME,
            "followMode": "follow-pose",
            # near 0.01 m: the default 0.5 m clips an arm's workspace seen from 1.5 m.
            "cameraState": {
                "distance": 1.5,
                "perspective": True,
                "phi": 55,
                "thetaOffset": 135,
                "target": [0, 0, 0],
                "targetOffset": [0, 0, 0.2],
                "targetOrientation": [0, 0, 0, 1],
                "fovy": 45,
                "near": 0.01,
                "far": 100,
            },
            "topics": {TCP_TOPIC: {"visible": True, "type": "axis", "axisScale": 0.1}},  # poses are hidden by default
            "layers": {
                "fame-grid": {
                    "visible": True,
                    "frameLocked": True,
                    "label": "grid 1 m",
                    "instanceId": "fame-grid",
                    "layerId": "foxglove.Grid",
                    "size": 1,
                    "divisions": 10,
                    "lineWidth": 1,
                    "color": "#248eff",
                    "position": [0, 0, 0],
                    "rotation": [0, 0, 0],
                    "order": 1,
                }
            },
        },
        "Plot!fame-action": _plot(
            "action: EE change per step (m), gripper command", _series(ACTION_TOPIC, ACTION_LABELS[:action_dim])
        ),
        "Plot!fame-proprio": _plot("proprio: EE position (m), gripper opening", _series(PROPRIO_TOPIC, PROPRIO_LABELS)),
        "Plot!fame-gate": _plot(
            "gate weights (deployed runs)", _series(GATE_TOPIC, gate_labels), minYValue=0, maxYValue=1
        ),
        # x = expert index, y = its weight in the newest message at the playhead: the mixture now, for any K.
        "Plot!fame-gate-now": _plot(
            "gate weights now (x: expert index)",
            [
                {
                    "value": f"{GATE_TOPIC}.values[:]",
                    "label": "weight",
                    "color": _COLOURS[4],
                    "enabled": True,
                    "timestampMethod": "receiveTime",
                    "showLine": False,
                    "lineSize": 1.5,
                }
            ],
            xAxisVal="index",
            minYValue=0,
            maxYValue=1,
        ),
        "Plot!fame-chunks": _plot("chunk arrival (deployed runs, ms)", _series(CHUNK_TOPIC, CHUNK_LABELS)),
    }
    left = _split("column", "Image!fame-camera", "3D!fame-tcp")
    gates = _split("row", "Plot!fame-gate", "Plot!fame-gate-now", 65)
    right = _split(
        "column",
        _split("column", "Plot!fame-action", "Plot!fame-proprio"),
        _split("column", gates, "Plot!fame-chunks", 60),
    )
    return {
        "configById": panels,
        "layout": _split("row", left, right, 45),
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
    }


def shipped_layout() -> Path:
    """The layout file installed with the kit."""
    return Path(str(resources.files("teleop") / "layouts" / LAYOUT_FILE))


def write_layout(path: str | Path, experts: int = SHIPPED_EXPERTS, action_dim: int = 4) -> Path:
    """Write layout(experts, action_dim) as JSON to `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(layout(experts, action_dim), indent=2) + "\n")
    return path


def how_to_open(episode: str | Path, layout_path: str | Path) -> str:
    """The steps to look at an episode in Foxglove with the kit's layout."""
    return "\n".join(
        [
            f"open {episode} in Foxglove with the kit's layout {layout_path}:",
            "  1. Foxglove (desktop app, or https://app.foxglove.dev in a browser): Open local file(s), pick the .mcap",
            "     (or drop it on the window; the file opens as it is, no conversion)",
            "  2. Layout menu (top bar) > Import from file... > pick the layout JSON",
            "  panels: camera, TCP pose in 3D (frame 'base'), action and proprio plots, gate weights over time and",
            "  now, chunk latency (gate weights and chunks exist in `fame-deploy run` logs only)",
        ]
    )
