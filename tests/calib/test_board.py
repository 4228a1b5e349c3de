"""The printable board: true scale, its parameters in a JSON the other commands read, bad boards refused."""

import pytest

from calib.board import BoardSpec
from calib.cli import main
from calib.printable import measured_scale, page_size
from fame.errors import ConfigError


def test_the_png_is_at_true_scale_and_the_json_describes_it(tmp_path):
    assert main(["board", "--out", str(tmp_path / "b.png"), "--squares", "6x4", "--square-mm", "35",
                 "--marker-mm", "26", "--dpi", "200"]) == 0  # fmt: skip
    board = BoardSpec.load(tmp_path / "b.json")
    assert board == BoardSpec((6, 4), 35.0, 26.0)
    # The corners found in the PNG are 35 mm apart at 200 dpi, to 0.5 %.
    assert measured_scale(tmp_path / "b.png", board, 200) == pytest.approx(1.0, abs=0.005)
    assert main(["board", "--out", str(tmp_path / "b.pdf"), "--dpi", "150"]) == 0
    assert (tmp_path / "b.pdf").read_bytes().startswith(b"%PDF")
    assert page_size(BoardSpec())[0] == "A4 landscape"  # 210 x 150 mm of squares and the margins


@pytest.mark.parametrize(
    "fields, words",
    [
        ({"marker_mm": 30.0}, "smaller than the squares"),
        ({"squares": (2, 5)}, "at least 3x3"),
        ({"squares": (11, 11), "dictionary": "DICT_4X4_50"}, "needs 60 markers"),
        ({"dictionary": "DICT_NOPE"}, "unknown ArUco dictionary"),
    ],
)
def test_an_impossible_board_is_refused_with_the_reason(fields, words):
    with pytest.raises(ConfigError, match=words):
        BoardSpec(**fields)


def test_a_bad_board_file_says_what_writes_one(tmp_path):
    (tmp_path / "x.json").write_text("{}")
    with pytest.raises(ConfigError, match="squares"):
        BoardSpec.load(tmp_path / "x.json")
    with pytest.raises(ConfigError, match="fame-calib board"):
        BoardSpec.load(tmp_path / "missing.json")


@pytest.mark.parametrize(
    "doc, match",
    [("[7, 5]", "holds an object .*, not a list of 2 items"), ('{"squares": 7}', "needs squares, square_mm")],
)
def test_a_board_file_of_another_shape_names_the_file(tmp_path, doc, match):
    (tmp_path / "b.json").write_text(doc)
    with pytest.raises(ConfigError, match=f"--board {tmp_path / 'b.json'}: .*{match}.*fame-calib board"):
        BoardSpec.load(tmp_path / "b.json")
