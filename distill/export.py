"""`fame-distill export`: a checkpoint's two inference graphs as ONNX, written only after ONNX Runtime matches PyTorch.

Two graphs, not one unrolled sampler: `encoder.onnx` (frames uint8 (N, 3, H, W) -> the features f the head consumes
(N, D), and an MoE policy's gate weights (N, K)) and `denoiser.onnx` (sample (B, T_pred, A), timestep (1,), condition
(B, G) -> predicted noise). The DDIM loop stays in fame.runtime (the PyTorch policy's own code), so the step count is
free at run time and the runner can encode each frame once and reuse its feature in the next window; the cost of a
session call per step is measured in benchmarks/distill.py against one unrolled graph.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

import fame
from fame.checkpoint import WEIGHTS_FILE, load_policy, write_json_atomic
from fame.errors import CheckpointError
from fame.models.policy import DiffusionPolicy
from fame.runtime import DENOISER_GRAPH, ENCODER_GRAPH, EXPORT_RECORD, OnnxPolicy, file_sha256

OPSET = 17
TOLERANCE = 1e-4  # the largest action difference allowed between the runtimes, in normalised units


class EncoderGraph(nn.Module):
    """Frames (N, 3, H, W) uint8 -> f (N, D) [, gate weights (N, K)]."""

    def __init__(self, policy: DiffusionPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, images: Tensor) -> tuple[Tensor, ...]:
        """The per-frame features (and gate weights, for an MoE policy)."""
        p = self.policy
        features = p.fuse(p.encode(images[:, None]))[:, 0]
        return (features, p.moe.last_weights) if p.config.mode == "moe" else (features,)


class DenoiserGraph(nn.Module):
    """One noise prediction: sample (B, T_pred, A), timestep (1,) int64, condition (B, G) -> noise (B, T_pred, A)."""

    def __init__(self, policy: DiffusionPolicy) -> None:
        super().__init__()
        self.head = policy.head

    def forward(self, sample: Tensor, timestep: Tensor, cond: Tensor) -> Tensor:
        """The U-Net's noise prediction."""
        return self.head(sample, timestep, cond)


@dataclass
class ExportResult:
    """What an export wrote and how closely ONNX Runtime followed PyTorch."""

    directory: Path
    files: list[Path]
    max_difference: float  # normalised action units, over the parity observations
    steps: int
    providers: list[str]


def _parity_inputs(policy: DiffusionPolicy, n: int, seed: int) -> list[dict[str, Tensor]]:
    """Observations to compare on: random frames, proprio inside the training range."""
    c, g = policy.config, torch.Generator().manual_seed(seed)
    lo, hi = (torch.as_tensor(policy.proprio_norm.min), torch.as_tensor(policy.proprio_norm.max))
    obs = []
    for _ in range(n):
        image = torch.randint(0, 256, (1, c.obs_horizon, 3, *c.image_size), generator=g, dtype=torch.uint8)
        proprio = lo + (hi - lo) * torch.rand(1, c.obs_horizon, c.proprio_dim, generator=g)
        obs.append({"image": image, "proprio": proprio})
    return obs


def parity(policy: DiffusionPolicy, onnx: OnnxPolicy, steps: int, n: int = 4, seed: int = 0) -> float:
    """The largest difference of the two runtimes' actions (normalised units) on the same observations and noise."""
    worst = 0.0
    for i, obs in enumerate(_parity_inputs(policy, n, seed)):
        a = policy.predict_action(obs, steps, generator=torch.Generator().manual_seed(seed + i))
        b = onnx.predict_action(obs, steps, generator=torch.Generator().manual_seed(seed + i))
        diff = policy.action_norm.normalize(a) - policy.action_norm.normalize(b)
        worst = max(worst, float(diff.abs().max()))
    return worst


def _export_graphs(policy: DiffusionPolicy, directory: Path) -> None:
    c = policy.config
    images = torch.zeros(2, 3, *c.image_size, dtype=torch.uint8)
    outputs = ["features", "gate_weights"] if c.mode == "moe" else ["features"]
    cond_dim = c.obs_horizon * (policy.feature_dim + c.proprio_dim)
    sample = torch.zeros(1, c.pred_horizon, c.action_dim)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice and tracer warnings
        torch.onnx.export(
            EncoderGraph(policy).eval(), (images,), str(directory / ENCODER_GRAPH), dynamo=False,
            opset_version=OPSET, input_names=["images"], output_names=outputs,
            dynamic_axes={"images": {0: "frames"}, **{k: {0: "frames"} for k in outputs}},
        )  # fmt: skip
        torch.onnx.export(
            DenoiserGraph(policy).eval(), (sample, torch.tensor([99]), torch.zeros(1, cond_dim)),
            str(directory / DENOISER_GRAPH), dynamo=False, opset_version=OPSET,
            input_names=["sample", "timestep", "cond"], output_names=["noise"],
            dynamic_axes={"sample": {0: "batch"}, "cond": {0: "batch"}, "noise": {0: "batch"}},
        )  # fmt: skip


def export_policy(directory: str | Path, steps: int | None = None, tolerance: float = TOLERANCE) -> ExportResult:
    """Export the checkpoint in `directory` beside its weights; refuses (writing nothing) when ONNX Runtime's
    actions differ from PyTorch's by more than `tolerance` in normalised units."""
    directory = Path(directory)
    policy = load_policy(directory).eval()
    steps = steps or policy.config.num_inference_steps
    if policy.action_norm is None:
        raise CheckpointError(f"{directory} holds an untrained policy: train it before exporting")
    with tempfile.TemporaryDirectory(dir=directory, prefix=".onnx-") as tmp:
        staging = Path(tmp)
        _export_graphs(policy, staging)
        shutil.copy2(directory / "config.json", staging / "config.json")
        record = {
            "format": "fame-onnx/1",
            "weights_sha256": file_sha256(directory / WEIGHTS_FILE),
            "graphs": [ENCODER_GRAPH, DENOISER_GRAPH],
            "opset": OPSET,
            "torch": torch.__version__,
            "kit_version": fame.__version__,
            "parity_steps": steps,
        }
        (staging / EXPORT_RECORD).write_text(json.dumps(record))
        (staging / WEIGHTS_FILE).symlink_to((directory / WEIGHTS_FILE).resolve())
        onnx = OnnxPolicy(staging)
        worst = parity(policy, onnx, steps)
        if worst > tolerance:
            raise CheckpointError(
                f"ONNX Runtime's actions differ from PyTorch's by {worst:.2e} (normalised units; the limit is "
                f"{tolerance:g}): nothing was written. Report the model's configuration with this message"
            )
        record["parity_max_abs"] = worst
        record["providers"] = onnx.providers
        files = []
        (directory / EXPORT_RECORD).unlink(missing_ok=True)  # no record names half-replaced graphs
        for name in (ENCODER_GRAPH, DENOISER_GRAPH):
            shutil.move(str(staging / name), str(directory / name))
            files.append(directory / name)
        write_json_atomic(directory / EXPORT_RECORD, record)  # last: graphs without a record are never loaded
        files.append(directory / EXPORT_RECORD)
    return ExportResult(directory, files, worst, steps, onnx.providers)
