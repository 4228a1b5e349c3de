"""The report's pictures are written and contain what they are given."""

import numpy as np
from PIL import Image

from fame.plots import gate_heatmap, training_curves, tsne_scatter


def test_pictures_are_written(tmp_path):
    curves = {"FAME": [[(100, 0.2), (200, 0.5)], [(100, 0.3), (200, 0.6)]], "DINO-DP": [[(100, 0.1), (200, 0.2)]]}
    a = training_curves(curves, tmp_path / "curves.png")
    b = gate_heatmap(np.array([[0.7, 0.2], [0.3, 0.8]]), ["lighting", "camera"], ["env 1", "env 2"], tmp_path / "g.png")
    rng = np.random.default_rng(0)
    c = tsne_scatter(
        {"f'": {"D0": rng.normal(size=(12, 8)), "Dmulti": rng.normal(3, 1, size=(12, 8))}}, tmp_path / "t.png"
    )
    for path in (a, b, c):
        image = np.asarray(Image.open(path).convert("L"))
        assert image.shape[0] > 100 and image.std() > 5  # a real picture, not a blank canvas
