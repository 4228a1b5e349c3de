"""`fame-train` end to end on tiny synthetic data: synthetic -> warmup -> adapters -> moe, a baseline, info."""

import json
import sys

import pytest

from fame.checkpoint import read_config
from fame.cli import main
from tests.conftest import TINY_CLI

TINY = TINY_CLI


def _train(tmp_path, epochs="2"):
    return ["--epochs", epochs, "--batch-size", "16", "--cache-dir", str(tmp_path / "cache")]


def test_the_three_phases_from_the_command_line(tmp_path, capsys):
    data = tmp_path / "data"
    assert main(["synthetic", "--out", str(data), "--episodes", "2", "--image-size", "28", "28"]) == 0
    later = [str(data / "D_lighting"), str(data / "D_camera")]  # the adapters keep the warm-up's normalisation
    warmup = ["warmup", "--data", str(data / "D0"), "--norm-data", *later, "--out", str(tmp_path / "w")]
    assert main([*warmup, *TINY, *_train(tmp_path)]) == 0
    assert read_config(tmp_path / "w").provenance[-1]["normalization"]["fit_on"] == [str(data / "D0"), *later]
    assert (
        main(
            [
                "adapters",
                "--from",
                str(tmp_path / "w"),
                "--data",
                f"lighting={data / 'D_lighting'}",
                f"camera={data / 'D_camera'}",
                "--out",
                str(tmp_path / "a"),
                *_train(tmp_path),
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "moe",
                "--from",
                str(tmp_path / "a"),
                "--data",
                str(data / "Dmulti"),
                "--out",
                str(tmp_path / "m"),
                *_train(tmp_path),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "phase 1 done" in out and "adapter lighting" in out and "phase 3 done" in out
    cfg = read_config(tmp_path / "m")
    assert cfg.mode == "moe" and cfg.factors == ["lighting", "camera"] and cfg.down_dims == (16, 32)
    assert [p["phase"] for p in cfg.provenance] == ["warmup", "adapter", "adapter", "moe"]
    assert (tmp_path / "a" / "lighting" / "model.safetensors").is_file()  # each adapter's own checkpoint
    assert main(["info", str(tmp_path / "m")]) == 0
    assert json.loads(capsys.readouterr().out)["factors"] == ["lighting", "camera"]


def test_baseline_end_to_end_resnet(tmp_path, synthetic):
    assert (
        main(
            [
                "baseline",
                "--data",
                str(synthetic["D0"]),
                str(synthetic["Dmulti"]),
                "--out",
                str(tmp_path / "b"),
                "--train-encoder",
                "--group-norm",
                "--no-cache",
                *TINY,
                *_train(tmp_path, "1"),
            ]
        )
        == 0
    )
    cfg = read_config(tmp_path / "b")
    assert cfg.train_encoder and cfg.group_norm and cfg.provenance[0]["phase"] == "baseline"
    assert len(cfg.provenance[0]["datasets"]) == 2


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["adapters", "--from", "x", "--data", "lighting", "--out", "y"], "FACTOR=DIR"),
        (["moe", "--from", "/nonexistent", "--data", "d", "--out", "y"], "not a checkpoint directory"),
        (["warmup", "--data", "/nonexistent", "--out", "y", *TINY], "nonexistent"),
    ],
)
def test_bad_input_is_an_error_message_not_a_traceback(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "fame-train: error:" in err and message in err and "Traceback" not in err


@pytest.mark.filterwarnings("ignore:'fame.cli' found in sys.modules")  # imported by this module already: expected
def test_module_entry_point_prints_help(capsys, monkeypatch):
    # `python -m fame.cli` in this process (a new interpreter would spend ~10 s importing torch for the same check)
    import runpy

    monkeypatch.setattr(sys, "argv", ["fame-train", "--help"])
    with pytest.raises(SystemExit) as end:
        runpy.run_module("fame.cli", run_name="__main__")
    assert end.value.code == 0
    out = capsys.readouterr().out
    for command in ("warmup", "adapters", "moe", "baseline", "demo"):
        assert command in out


def test_collect_from_the_command_line(tmp_path, capsys):
    out = tmp_path / "D3"
    argv = [
        "collect",
        "--task",
        "handle-pull-v3",
        "--dataset",
        "D3",
        "--episodes",
        "1",
        "--out",
        str(out),
        "--image-size",
        "32",
        "32",
    ]
    assert main(argv) == 0
    from fame.data.episode import read_episodes

    (episode,) = read_episodes(out)
    assert episode.meta.success and set(episode.meta.factors) == {"lighting"}
    assert episode.images.shape[1:] == (32, 32, 3)
    assert (
        main(
            ["collect", "--task", "no-such-task-v3", "--dataset", "D0", "--episodes", "1", "--out", str(tmp_path / "x")]
        )
        == 2
    )
    assert "no-such-task-v3" in capsys.readouterr().err


def test_training_refuses_episodes_of_another_camera(synthetic, tmp_path, capsys):
    other_camera = [a if a != "top" else "corner" for a in TINY]
    assert (
        main(
            [
                "warmup",
                "--data",
                str(synthetic["D0"]),
                "--out",
                str(tmp_path / "w"),
                *other_camera,
                *_train(tmp_path, "1"),
            ]
        )
        == 2
    )
    assert "--camera top" in capsys.readouterr().err
