"""The demo on tiny settings: every phase runs, freezes what it should, and the final checkpoint reloads."""

from pathlib import Path

from fame.demo import DemoConfig, run_demo


def test_demo_runs_all_three_phases(tmp_path, capsys):
    cfg = DemoConfig(
        out=Path(tmp_path),
        episodes=2,
        image_size=(28, 28),
        encoder="resnet18",
        weights="none",
        down_dims=(16, 32),
        warmup_epochs=2,
        adapter_epochs=1,
        moe_epochs=2,
        batch_size=16,
    )
    report = run_demo(cfg)
    assert report["reload_identical"] is True
    assert [p["phase"].split(":")[0] for p in report["phases"]] == ["phase 1", "phase 2", "phase 3"]
    phase2, phase3 = report["phases"][1]["changes"], report["phases"][2]["changes"]
    assert phase2["head"].startswith("frozen") and phase2["encoder"].startswith("frozen")
    assert all(phase3[f"moe.adapters.{k}"].startswith("frozen") for k in range(4))
    assert phase3["moe.gate"].startswith("new") and phase3["head"].startswith("new")
    for weights in report["gate_weights"].values():
        assert abs(sum(weights) - 1) < 1e-5
    assert (tmp_path / "report.json").is_file()
    assert "mean gate weights" in capsys.readouterr().out
    pictures = sorted(p.name for p in (tmp_path / "report").glob("*.png"))
    assert pictures == ["gate_heatmap_datasets.png", "tsne.png"]
    summary = (tmp_path / "report" / "summary.md").read_text()
    assert "tsne.png" in summary and "no pretrained weights" in summary  # the tiny demo ran a random ResNet
