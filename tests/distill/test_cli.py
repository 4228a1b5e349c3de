"""`fame-distill` end to end on tiny settings: distill -> finetune -> export, and errors as messages."""

from distill.cli import main
from tests.conftest import TINY_IMAGE

TINY = ["--weights", "none", "--image-size", str(TINY_IMAGE[0]), str(TINY_IMAGE[1]), "--camera", "top"]
FAST = ["--epochs", "1", "--batch-size", "32"]


def test_distill_finetune_export_from_the_command_line(teachers, distill_data, tmp_path, capsys):
    student, tuned = tmp_path / "student", tmp_path / "tuned"
    cache = ["--cache-dir", str(tmp_path / "cache")]
    data = ["--data", str(distill_data["D0"]), str(distill_data["Dmulti"])]
    args = ["distill", "--teacher", str(teachers["moe"]), *data, "--out", str(student), "--require-moe"]
    assert main([*args, *TINY, *FAST, *cache]) == 0
    out = capsys.readouterr().out
    assert "D0: held-out cosine to the teacher" in out and "Dmulti:" in out and (student / "config.json").is_file()
    assert main(["finetune", "--student", str(student), "--data", str(distill_data["D0"]), "--out", str(tuned),
                 *FAST, *cache]) == 0  # fmt: skip
    assert main(["export", "--policy", str(tuned)]) == 0
    assert "largest action difference" in capsys.readouterr().out and (tuned / "encoder.onnx").is_file()


def test_errors_are_one_line_messages(teachers, distill_data, tmp_path, capsys):
    code = main(["distill", "--teacher", str(teachers["warmup"]), "--data", str(distill_data["D0"]),
                 "--out", str(tmp_path / "s"), "--require-moe", *TINY, *FAST])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "fame-distill: error:" in err and "no phase-3 gate" in err and "Traceback" not in err
    assert main(["export", "--policy", str(tmp_path / "nothing")]) == 2
    assert "not a checkpoint directory" in capsys.readouterr().err
