"""The paper's simulation chain on tiny settings: collect -> warmup -> adapters -> moe -> eval -> report."""

import json

from fame.evaluate import EvalConfig
from fame.models.policy import PolicyConfig
from fame.pipeline import ChainConfig, run_all
from fame.report import make_report
from fame.train import TrainConfig


def test_the_whole_chain_on_handle_pull(tmp_path):
    policy = PolicyConfig(
        encoder="resnet18",
        encoder_weights="none",
        image_size=(32, 32),
        down_dims=(16, 32),
        step_embed_dim=16,
        adapter_hidden=16,
        gate_hidden=16,
        num_inference_steps=2,
    )
    train = TrainConfig(epochs=1, batch_size=32, lr_warmup_steps=1, cache_dir=str(tmp_path / "cache"), progress=False)
    evaluation = EvalConfig(task="handle-pull-v3", episodes=1, max_steps=16)
    results = run_all(policy, tmp_path, train, ChainConfig(episodes=1, epochs_moe=2, evaluation=evaluation))
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == ["D0", "D1", "D2", "D3", "D4", "D5", "Dmulti"]
    assert set(results["per_env"]) == {"1", "2", "3", "4", "5"}
    assert 0.0 <= results["average"] <= 1.0
    assert all(len(v["gate_weights"]) == 5 for v in results["per_env"].values())  # five experts, one per factor
    saved = json.loads((tmp_path / "eval.json").read_text())
    assert saved["factors"] == ["object_size", "object_colour", "lighting", "friction", "camera_pose"]
    assert "Encoder without pretrained weights" in (tmp_path / "eval.md").read_text()
    summary = make_report(tmp_path)
    assert (summary.parent / "gate_heatmap_eval.png").is_file()
    moe = json.loads((tmp_path / "moe" / "config.json").read_text())["policy"]["provenance"]
    assert [p["epochs"] for p in moe] == [1, 1, 1, 1, 1, 1, 2]  # warmup, five adapters, moe: per-phase epochs
    assert moe[0]["train_config"]["epochs"] == 1
