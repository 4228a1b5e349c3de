"""`fame-distill export`: a checkpoint's inference graphs as ONNX, written only after ONNX Runtime matches PyTorch.

The encoder is a graph of its own (frames uint8 (N, 3, H, W) -> the features f the head consumes (N, D), and an MoE
policy's gate weights (N, K)), so a runner can encode each frame once and reuse its feature in the next window. The
sampler is exported twice: unrolled for the export's step count (condition (B, G), start noise (B, T_pred, A) -> the
normalised chunk: one call, ~5 % faster than a call per step in an interleaved A/B on this 2-core machine), and as one
denoising step (sample, timestep (1,), condition -> predicted noise) that fame.runtime's DDIM loop calls for any
other step count.
"""

from __future__ import annotations

import copy
import json
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

import fame
from distill.int8 import FP32_ENCODER_GRAPH, INT8_ACTION_BOUND, calibration_windows, swap_in_int8
from fame.checkpoint import WEIGHTS_FILE, load_policy, write_json_atomic
from fame.errors import CheckpointError, ConfigError
from fame.models.policy import DiffusionPolicy, cond_dim
from fame.runtime import (
    DENOISER_GRAPH,
    ENCODER_GRAPH,
    EXPORT_RECORD,
    SAMPLER_GRAPH,
    OnnxPolicy,
    file_sha256,
    policy_graphs,
)

OPSET = 17
# The graphs themselves must agree to float32 rounding: the denoiser's noise prediction (unit variance) on the same
# inputs, and the encoder's features relative to their scale.
GRAPH_TOLERANCE = 1e-4
# The whole chunk, end to end, in normalised action units. Looser than the graphs' limit because the sampler itself
# amplifies rounding: the first DDIM step divides the noise prediction by sqrt(alpha_bar_99) = 4.9e-4 (squaredcos,
# 100 training steps), so rounding differences between two CPU kernels grow 2029-fold in every chunk entry the clip to
# [-1, 1] leaves alone. Measured on the 2-core AMD EPYC with the test suite's tiny student: noise predictions up to
# 1.0e-6 apart, chunks 1.8e-4 and 6.4e-4 apart (two trainings). 5e-3 is 2.5 times the 2e-3 that 1e-6 can become, and
# 25 um of a +-5 mm delta action; a wrong coefficient in the unrolled sampler (1 %) moves chunks by ~1e-2.
TOLERANCE = 5e-3


class EncoderGraph(nn.Module):
    """Frames (N, 3, H, W) uint8 -> f (N, D) [, gate weights (N, K)], for the policy's fixed image size."""

    def __init__(self, policy: DiffusionPolicy) -> None:
        super().__init__()
        self.policy = copy.deepcopy(policy)
        backbone = self.policy.encoder.backbone
        if getattr(backbone, "dynamic_img_size", False):
            # A DINOv2 resamples its position embedding to the patch grid at every call (bicubic with antialias,
            # which ONNX has no operator for). The size is fixed here: resample once, the same way; the call then
            # finds the grid unchanged and resamples nothing.
            backbone.set_input_size(img_size=self.policy.encoder.backbone_size(*policy.config.image_size))

    def forward(self, images: Tensor) -> tuple[Tensor, ...]:
        """The per-frame features (and gate weights, for an MoE policy)."""
        p = self.policy
        features = p.fuse(p.encode(images[:, None]))[:, 0]
        return (features, p.moe.last_weights) if p.config.mode == "moe" else (features,)


class SamplerGraph(nn.Module):
    """The DDIM loop for `steps` steps, unrolled: condition (B, G), start noise (B, T_pred, A) -> normalised chunk."""

    def __init__(self, policy: DiffusionPolicy, steps: int) -> None:
        super().__init__()
        self.policy, self.steps = policy, steps

    def forward(self, cond: Tensor, noise: Tensor) -> Tensor:
        """The sampled chunk, in [-1, 1]."""
        return self.policy.sample(cond, self.steps, noise=noise)


class DenoiserGraph(nn.Module):
    """One noise prediction: sample (B, T_pred, A), timestep (1,) int64, condition (B, G) -> noise (B, T_pred, A)."""

    def __init__(self, policy: DiffusionPolicy) -> None:
        super().__init__()
        self.head = policy.head

    def forward(self, sample: Tensor, timestep: Tensor, cond: Tensor) -> Tensor:
        """The U-Net's noise prediction."""
        return self.head(sample, timestep, cond)


def _int8_encoder(fp32: OnnxPolicy, staging: Path, folder: Path, bound: float) -> dict[str, Any]:
    """Quantize the staged encoder, compare its chunks with the fp32 encoder's on the folder's windows (same noise;
    each window's newest frame one the calibration did not use), and swap it in as encoder.onnx (the fp32 graph kept
    as encoder.fp32.onnx); refuses above `bound`."""
    calibration, frames, proprio, states = calibration_windows(folder, fp32.config)
    swap_in_int8(staging, calibration)
    int8 = OnnxPolicy(staging)
    noise = [fp32.initial_noise(1, torch.Generator().manual_seed(i)) for i in range(len(frames))]

    def chunks(runtime: OnnxPolicy) -> Tensor:  # (W, T_action, A), normalised
        out = []
        for w, (f, p, z) in enumerate(zip(frames, proprio, noise, strict=True)):
            obs = {"image": torch.from_numpy(f)[None], "proprio": torch.from_numpy(p)[None]}
            if states is not None:  # a policy that sees the state as well as the frames
                obs["state"] = torch.from_numpy(states[w])[None]
            out.append(fp32.action_norm.normalize(runtime.predict_action(obs, noise=z)))
        return torch.cat(out)

    error = float((chunks(fp32) - chunks(int8)).abs().mean())
    images = torch.from_numpy(frames[:, -1])
    a, b = fp32.frame_features(images), int8.frame_features(images)
    features = float((a - b).norm(dim=1).mean() / a.norm(dim=1).mean())
    if not error <= bound:
        raise CheckpointError(
            f"the INT8 encoder moves the chunks by {error:.3f} on average (normalised; bound {bound}; its features "
            f"{features:.1%} off): nothing was written. Export without --int8, or for a GroupNorm student try a "
            "BatchNorm one (`fame-distill distill --batch-norm`), whose norms fold into its convolutions"
        )
    return {
        "graph": ENCODER_GRAPH,
        "fp32_graph": FP32_ENCODER_GRAPH,
        "scheme": "ONNX Runtime static quantization, QDQ, per-channel QInt8 weights, QUInt8 activations",
        "calibration": str(folder),
        "calibration_frames": len(calibration),
        "check_windows": len(frames),
        "action_error_mean_abs": error,
        "action_error_bound": bound,
        "feature_error_rel": features,
        "task_success": None,  # not measured by the export: `fame-deploy eval` both forms on the same draws
    }


@dataclass
class Parity:
    """How closely ONNX Runtime follows PyTorch on the same observations and start noise (largest differences)."""

    chunk: float  # the sampled chunk end to end, normalised action units
    noise: float  # the denoiser's noise prediction at each step of PyTorch's own DDIM trajectory
    features: float  # the encoder's features (and gate weights), relative to max(1, their largest magnitude)

    def worse(self, other: Parity) -> Parity:
        """The larger of each difference."""
        return Parity(max(self.chunk, other.chunk), max(self.noise, other.noise), max(self.features, other.features))

    def failures(self, tolerance: float, graph_tolerance: float) -> list[str]:
        """What exceeds its limit, in words (empty when everything agrees)."""
        out = []
        if self.chunk > tolerance:
            out.append(f"the chunks by {self.chunk:.2e} (normalised units; the limit is {tolerance:g})")
        if self.noise > graph_tolerance:
            out.append(f"the noise predictions by {self.noise:.2e} (limit {graph_tolerance:g})")
        if self.features > graph_tolerance:
            out.append(f"the features by {self.features:.2e} (relative; limit {graph_tolerance:g})")
        return out


@dataclass
class ExportResult:
    """What an export wrote and how closely ONNX Runtime followed PyTorch."""

    directory: Path
    files: list[Path]
    parity: Parity  # over the parity observations, both sampler forms
    steps: int
    providers: list[str]
    int8: dict[str, Any] | None = None  # the INT8 encoder's record in onnx.json, when one was exported

    @property
    def max_difference(self) -> float:
        """The chunks' largest difference, normalised action units."""
        return self.parity.chunk


def _parity_inputs(policy: DiffusionPolicy, n: int, seed: int) -> list[dict[str, Tensor]]:
    """Observations to compare on: random frames, proprio (and a state policy's state) inside the training range."""
    c, g = policy.config, torch.Generator().manual_seed(seed)

    def within(norm) -> Tensor:
        lo, hi = torch.as_tensor(norm.min), torch.as_tensor(norm.max)
        return lo + (hi - lo) * torch.rand(1, c.obs_horizon, norm.dim, generator=g)

    obs = []
    for _ in range(n):
        o = {"proprio": within(policy.proprio_norm)}
        if c.uses_image:
            o["image"] = torch.randint(0, 256, (1, c.obs_horizon, 3, *c.image_size), generator=g, dtype=torch.uint8)
        if c.uses_state:
            o["state"] = within(policy.state_norm)
        obs.append(o)
    return obs


def parity(policy: DiffusionPolicy, onnx: OnnxPolicy, steps: int, n: int = 4, seed: int = 0) -> Parity:
    """The two runtimes on the same observations and noise: the chunks end to end, the denoiser along PyTorch's
    DDIM trajectory (the same sample, step and condition into both), and the encoder on the same frames."""
    chunk = noise = features = 0.0
    sampler = policy.sampler(steps)
    for i, obs in enumerate(_parity_inputs(policy, n, seed)):
        a = policy.predict_action(obs, steps, generator=torch.Generator().manual_seed(seed + i))
        b = onnx.predict_action(obs, steps, generator=torch.Generator().manual_seed(seed + i))
        chunk = max(chunk, float((policy.action_norm.normalize(a) - policy.action_norm.normalize(b)).abs().max()))
        feats = None
        if policy.config.uses_image:
            frames = obs["image"].flatten(0, 1)
            ours = [policy.frame_features(frames), policy.moe.last_weights if policy.config.mode == "moe" else None]
            theirs = [onnx.frame_features(frames), onnx.last_gate_weights]
            for x, y in zip(ours, theirs, strict=True):
                if x is not None:
                    scale = max(1.0, float(x.abs().max()))
                    features = max(features, float((x - y).abs().max()) / scale)
            feats = ours[0].view(1, policy.config.obs_horizon, -1)
        cond = policy.global_condition(feats, obs["proprio"], obs.get("state"))
        x = policy.initial_noise(1, torch.Generator().manual_seed(seed + i))
        with torch.no_grad():
            for k, t in enumerate(sampler.timesteps):
                eps = policy.head(x, t.reshape(1), cond)
                feeds = {"sample": x.numpy(), "timestep": t.reshape(1).numpy(), "cond": cond.numpy()}
                theirs = torch.from_numpy(onnx.denoiser.run(None, feeds)[0])
                noise = max(noise, float((eps - theirs).abs().max()))
                x = sampler.step(eps, k, x)
    return Parity(chunk, noise, features)


def _export_graphs(policy: DiffusionPolicy, directory: Path, steps: int | None = None) -> None:
    c = policy.config
    images = torch.zeros(2, 3, *c.image_size, dtype=torch.uint8)
    outputs = ["features", "gate_weights"] if c.mode == "moe" else ["features"]
    g = c.obs_horizon * cond_dim(c, policy.feature_dim)
    sample = torch.zeros(1, c.pred_horizon, c.action_dim)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice and tracer warnings
        if c.uses_image:  # a state policy has no encoder: its condition is the state and proprio alone
            torch.onnx.export(
                EncoderGraph(policy).eval(), (images,), str(directory / ENCODER_GRAPH), dynamo=False,
                opset_version=OPSET, input_names=["images"], output_names=outputs,
                dynamic_axes={"images": {0: "frames"}, **{k: {0: "frames"} for k in outputs}},
            )  # fmt: skip
        torch.onnx.export(
            DenoiserGraph(policy).eval(), (sample, torch.tensor([99]), torch.zeros(1, g)),
            str(directory / DENOISER_GRAPH), dynamo=False, opset_version=OPSET,
            input_names=["sample", "timestep", "cond"], output_names=["noise"],
            dynamic_axes={"sample": {0: "batch"}, "cond": {0: "batch"}, "noise": {0: "batch"}},
        )  # fmt: skip
        torch.onnx.export(
            SamplerGraph(policy, steps or c.num_inference_steps).eval(), (torch.zeros(1, g), sample),
            str(directory / SAMPLER_GRAPH), dynamo=False, opset_version=OPSET,
            input_names=["cond", "noise"], output_names=["chunk"],
            dynamic_axes={"cond": {0: "batch"}, "noise": {0: "batch"}, "chunk": {0: "batch"}},
        )  # fmt: skip


def export_policy(
    directory: str | Path,
    steps: int | None = None,
    tolerance: float = TOLERANCE,
    graph_tolerance: float = GRAPH_TOLERANCE,
    int8_calibration: str | Path | None = None,
    int8_bound: float = INT8_ACTION_BOUND,
) -> ExportResult:
    """Export the checkpoint in `directory` beside its weights; refuses (writing nothing) when ONNX Runtime's chunks
    differ from PyTorch's by more than `tolerance` in normalised units, or its graphs' outputs (noise predictions,
    features) by more than `graph_tolerance`.

    With `int8_calibration` (a folder of episodes) the encoder is also quantized to INT8 (distill/int8.py) and becomes
    encoder.onnx (the fp32 one is kept as encoder.fp32.onnx), unless its chunks differ from the fp32 encoder's by more
    than `int8_bound` (mean absolute, normalised): then nothing is written."""
    directory = Path(directory)
    weights_sha = file_sha256(directory / WEIGHTS_FILE) if (directory / WEIGHTS_FILE).is_file() else None
    policy = load_policy(directory).eval()
    steps = steps or policy.config.num_inference_steps
    if policy.action_norm is None:
        raise CheckpointError(f"{directory} holds an untrained policy: train it before exporting")
    if int8_calibration is not None and not policy.config.uses_image:
        raise ConfigError(f"{directory} is a state policy: it has no encoder to quantize (drop --int8)")
    with tempfile.TemporaryDirectory(dir=directory, prefix=".onnx-") as tmp:
        staging = Path(tmp)
        _export_graphs(policy, staging, steps)
        shutil.copy2(directory / "config.json", staging / "config.json")
        graphs = policy_graphs(policy.config)
        record = {
            "format": "fame-onnx/1",
            "weights_sha256": weights_sha,
            "graphs": graphs,
            "sampler_steps": steps,
            # what denoiser.onnx's output is (its name stays "noise"): the noise, or the clean chunk of a few-step
            # head (fame.models.ddim.DDIMSampler's two forms)
            "prediction": policy.config.prediction,
            "opset": OPSET,
            "torch": torch.__version__,
            "kit_version": fame.__version__,
            "parity_steps": steps,
        }
        (staging / EXPORT_RECORD).write_text(json.dumps(record))
        (staging / WEIGHTS_FILE).symlink_to((directory / WEIGHTS_FILE).resolve())
        onnx = OnnxPolicy(staging)
        worst = parity(policy, onnx, steps).worse(parity(policy, onnx, 1 if steps != 1 else 2))  # both sampler forms
        if file_sha256(directory / WEIGHTS_FILE) != weights_sha:
            raise CheckpointError(
                f"{directory / WEIGHTS_FILE} changed during the export (is a training run writing there?): nothing was "
                "written; export again once it is done"
            )
        failures = worst.failures(tolerance, graph_tolerance)
        if failures:
            raise CheckpointError(
                f"ONNX Runtime differs from PyTorch: {'; '.join(failures)}. Nothing was written. Report the model's "
                "configuration with this message"
            )
        record["parity_max_abs"] = worst.chunk
        record["parity_noise_max_abs"] = worst.noise
        record["parity_features_max_rel"] = worst.features
        record["providers"] = onnx.providers
        if int8_calibration is not None:
            record["int8_encoder"] = _int8_encoder(onnx, staging, Path(int8_calibration), int8_bound)
            graphs = [*graphs, FP32_ENCODER_GRAPH]
        files = []
        (directory / EXPORT_RECORD).unlink(missing_ok=True)  # no record names half-replaced graphs
        (directory / ENCODER_GRAPH).unlink(missing_ok=True)  # a state policy's export leaves no stale encoder
        (directory / FP32_ENCODER_GRAPH).unlink(missing_ok=True)  # nor an fp32 export a stale INT8 one's reference
        for name in graphs:
            shutil.move(str(staging / name), str(directory / name))
            files.append(directory / name)
        write_json_atomic(directory / EXPORT_RECORD, record)  # last: graphs without a record are never loaded
        files.append(directory / EXPORT_RECORD)
    return ExportResult(directory, files, worst, steps, onnx.providers, record.get("int8_encoder"))
