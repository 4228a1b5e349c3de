"""`fame-calib board`: a ChArUco board as a PDF or PNG to print at true scale, with its parameters and a scale bar."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calib.board import BoardSpec
from fame.errors import ConfigError

MM_PER_INCH = 25.4
PAGES_MM = {"A4": (210.0, 297.0), "A3": (297.0, 420.0), "A2": (420.0, 594.0)}
MARGIN_MM = 12.0  # white space around the board (printers cannot print to the edge; detection needs a quiet zone)
TEXT_MM = 22.0  # room below the board for the label and the 50 mm scale bar


def page_size(board: BoardSpec) -> tuple[str, float, float]:
    """The smallest ISO page (portrait or landscape) the board, margins and label fit on: (name, width, height) mm;
    a board larger than A2 gets a page of its own size."""
    w = board.squares[0] * board.square_mm + 2 * MARGIN_MM
    h = board.squares[1] * board.square_mm + 2 * MARGIN_MM + TEXT_MM
    for name, (pw, ph) in PAGES_MM.items():
        for orient, (a, b) in (("portrait", (pw, ph)), ("landscape", (ph, pw))):
            if w <= a and h <= b:
                return f"{name} {orient}", a, b
    return "custom", w, h


def write_board(board: BoardSpec, out: str | Path, dpi: int = 300) -> tuple[Path, Path]:
    """Write the board to `out` (.pdf or .png, true scale at `dpi`) and its JSON beside it; returns both paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    if out.suffix.lower() not in (".pdf", ".png"):
        raise ConfigError(f"--out {out}: write the board as .pdf or .png")
    if dpi < 150:
        raise ConfigError(f"--dpi {dpi} is too coarse to print markers sharply (150 or more)")
    name, pw, ph = page_size(board)
    bw, bh = board.squares[0] * board.square_mm, board.squares[1] * board.square_mm
    fig = plt.figure(figsize=(pw / MM_PER_INCH, ph / MM_PER_INCH))
    # One axes spanning the page in millimetres, y down, so every element is placed at its printed size.
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, pw)
    ax.set_ylim(ph, 0)
    ax.axis("off")
    x0, y0 = (pw - bw) / 2, MARGIN_MM
    image = board.image(px_per_mm=max(8.0, dpi / MM_PER_INCH))
    ax.imshow(image, cmap="gray", vmin=0, vmax=255, extent=(x0, x0 + bw, y0 + bh, y0), interpolation="nearest")
    ty = y0 + bh + 7
    ax.text(x0, ty, board.label(), fontsize=9, va="center", family="monospace")
    ax.plot([x0, x0 + 50], [ty + 8, ty + 8], color="black", lw=1.5)
    for x in (x0, x0 + 50):
        ax.plot([x, x], [ty + 6, ty + 10], color="black", lw=1.5)
    ax.text(x0 + 54, ty + 8, "50 mm: print at 100 % (no 'fit to page'), check with a ruler", fontsize=7, va="center")
    ax.text(pw - MARGIN_MM, ty + 8, f"fame-calib board ({name})", fontsize=6, va="center", ha="right", color="0.4")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out, board.save(out.with_suffix(".json"))


def measured_scale(png: str | Path, board: BoardSpec, dpi: int) -> float:
    """The printed square side (mm) a PNG of the board gives at `dpi`: 1.0x means true scale (a test's check)."""
    import cv2

    from calib.board import BoardDetector

    image = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ConfigError(f"cannot read {png}")
    det = BoardDetector(board).detect(image)
    if det is None:
        raise ConfigError(f"no board found in {png}")
    px = det.image_points
    obj = det.object_points[:, :2] * 1000
    # Pixels per mm from every pair of corners in a row: a least-squares fit of pixel to board distances.
    d_px = np.linalg.norm(px[:, None] - px[None], axis=2).ravel()
    d_mm = np.linalg.norm(obj[:, None] - obj[None], axis=2).ravel()
    scale = float(d_px @ d_mm / (d_mm @ d_mm))  # px per board mm
    return scale / (dpi / MM_PER_INCH)
