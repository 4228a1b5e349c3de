"""The linear probe of an encoder: how well its frozen features, by ridge regression, say where the workpieces are,
in the scene it was fitted on and in scenes with a factor changed."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fame.data.dataset import EpisodeArrays
from fame.errors import DatasetError
from fame.features import encode_all

# The workpieces' positions on the table: the state entries named <workpiece>_x / _y (not the drawer's, not the
# TCP-relative ones), as the mock's recorder names them.
DEFAULT_TARGETS = r"^(?!drawer)(?!.*_from_).*_(x|y)$"


@dataclass
class ProbeScore:
    """One test set: its frames, the position error (root mean square over the targets, cm) and R^2."""

    name: str
    frames: int
    rmse_cm: float
    r2: float


def state_names(data: EpisodeArrays) -> list[str]:
    """The names of the episodes' state entries (as their recorder wrote them)."""
    names = {tuple(((m.get("extra") or {}).get("state") or {}).get("names") or ()) for m in data.meta}
    if len(names) != 1 or not next(iter(names)):
        raise DatasetError("the episodes do not all name their state entries the same way: record them with this kit")
    return list(names.pop())


def probe_targets(data: EpisodeArrays, pattern: str = DEFAULT_TARGETS) -> tuple[list[str], np.ndarray]:
    """The state entries the probe predicts (names, and values (N, K) in metres)."""
    names = state_names(data)
    keep = [i for i, n in enumerate(names) if re.match(pattern, n)]
    if not keep:
        raise DatasetError(f"no state entry matches {pattern!r} (the episodes have {', '.join(names)})")
    return [names[i] for i in keep], data.require_state()[:, keep].astype(np.float64)


def _features(encoder: torch.nn.Module, data: EpisodeArrays) -> np.ndarray:
    return encode_all(encoder, torch.from_numpy(data.images), progress=False).double().numpy()


def fit_ridge(x: np.ndarray, y: np.ndarray, ridge: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ridge regression on standardised features: x (N, D), y (N, K) -> (mean (D,), scale (D,), weights (D + 1, K))."""
    mean, scale = x.mean(axis=0), x.std(axis=0) + 1e-8
    z = np.concatenate([(x - mean) / scale, np.ones((len(x), 1))], axis=1)
    reg = ridge * len(x) * np.eye(z.shape[1])
    reg[-1, -1] = 0.0  # the intercept is not shrunk
    return mean, scale, np.linalg.solve(z.T @ z + reg, z.T @ y)


def _predict(fit: tuple[np.ndarray, np.ndarray, np.ndarray], x: np.ndarray) -> np.ndarray:
    mean, scale, w = fit
    return np.concatenate([(x - mean) / scale, np.ones((len(x), 1))], axis=1) @ w


def _score(name: str, y: np.ndarray, pred: np.ndarray) -> ProbeScore:
    rmse = float(np.sqrt(((pred - y) ** 2).mean()))
    r2 = float(1 - ((pred - y) ** 2).sum() / max(((y - y.mean(axis=0)) ** 2).sum(), 1e-12))
    return ProbeScore(name, len(y), 100 * rmse, r2)


RIDGES = (1e-4, 1e-3, 1e-2, 1e-1, 1.0)  # per frame, on standardised features


def choose_ridge(x: np.ndarray, y: np.ndarray, ends: np.ndarray, ridges: tuple[float, ...] = RIDGES) -> float:
    """The ridge whose fit on the first 80 % of the training episodes best predicts the last 20 % (whole episodes
    held out, so neighbouring frames do not leak)."""
    cut = int(ends[max(0, int(0.8 * len(ends)) - 1)])
    if cut <= 0 or cut >= len(x):
        return ridges[len(ridges) // 2]
    errors = [float(((_predict(fit_ridge(x[:cut], y[:cut], r), x[cut:]) - y[cut:]) ** 2).mean()) for r in ridges]
    return ridges[int(np.argmin(errors))]


def linear_probe(
    encoder: torch.nn.Module,
    train: EpisodeArrays,
    tests: dict[str, EpisodeArrays],
    ridge: float | None = None,
    pattern: str = DEFAULT_TARGETS,
) -> tuple[list[ProbeScore], float]:
    """Fit a ridge regression from the frozen features of `train` to the workpieces' positions (the ridge chosen on
    held-out training episodes unless given); score it on each test set (their own frames, never the training
    ones). The encoder sees frames at the data's image size. Returns the scores and the ridge used."""
    names, y = probe_targets(train, pattern)
    x = _features(encoder, train)
    ridge = choose_ridge(x, y, train.episode_ends) if ridge is None else ridge
    fit = fit_ridge(x, y, ridge)
    scores = []
    for name, data in tests.items():
        test_names, y_test = probe_targets(data, pattern)
        if test_names != names:
            raise DatasetError(f"test set {name!r} names its state {test_names}, the training set {names}")
        scores.append(_score(name, y_test, _predict(fit, _features(encoder, data))))
    return scores, ridge


def _named_weights(items: list[str]) -> dict[str, str]:
    """[NAME=]PATH items -> {name: path}; a bare path is named by its folder, `none` is the random encoder."""
    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep:
            name, path = ("random" if item == "none" else Path(item).parent.name or item), item
        out[name] = path
    return out


def probe_table(
    weights: list[str],
    train: list[str],
    tests: dict[str, list[str]],
    encoder: str = "resnet18",
    group_norm: bool = True,
    image_size: tuple[int, int] = (48, 64),
    json_path: str | None = None,
) -> str:
    """`fame-train probe-encoder`: each weights file's probe on the same data, as a markdown table (and JSON)."""
    import json

    from fame.models.encoders import build_encoder

    fit_on = EpisodeArrays.load(train, image_size=image_size)
    test_sets = {name: EpisodeArrays.load(dirs, image_size=image_size) for name, dirs in tests.items()}
    rows = []
    for name, path in _named_weights(weights).items():
        enc = build_encoder(encoder, weights=path, group_norm=group_norm)
        scores, ridge = linear_probe(enc, fit_on, test_sets)
        rows.append({"encoder": name, "weights": enc.weights_source, "ridge": ridge,
                     "scores": [s.__dict__ for s in scores]})  # fmt: skip
    names = list(test_sets)
    lines = [
        f"Linear probe of the workpieces' table positions ({', '.join(probe_targets(fit_on)[0])}) from frozen "
        f"{encoder} features at {image_size[0]}x{image_size[1]}: RMSE in cm (R^2), fitted on {fit_on.num_frames} "
        f"frames of {fit_on.num_episodes} episodes",
        "",
        "| encoder | " + " | ".join(f"{n} ({len(test_sets[n].actions)} frames)" for n in names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for row in rows:
        cells = [f"{s['rmse_cm']:.2f} ({s['r2']:.2f})" for s in row["scores"]]
        lines.append(f"| {row['encoder']} | " + " | ".join(cells) + " |")
    lines += ["", *[f"{r['encoder']}: {r['weights']}" for r in rows]]
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps({"train": train, "tests": tests, "rows": rows}, indent=2))
    return "\n".join(lines)
