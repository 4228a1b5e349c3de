"""Policies for on-device inference: an exported policy run by ONNX Runtime behind the PyTorch policy's interface.

`fame-distill export` writes three graphs beside a checkpoint, with `onnx.json` naming the weights they came from:
`encoder.onnx` (frames -> the features f the head consumes, and the gate weights of an MoE policy), `sampler.onnx`
(the whole DDIM loop for the exported step count, unrolled: condition and start noise -> the normalised chunk) and
`denoiser.onnx` (one noise prediction, which the DDIM loop here, the PyTorch policy's own code in fame.models.ddim,
calls for any other step count). Normalisation and noise stay here, so a generator gives both runtimes the same noise.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from fame.checkpoint import WEIGHTS_FILE, check_config, load_policy, read_config
from fame.data.normalize import MinMaxNormalizer
from fame.errors import CheckpointError, ConfigError
from fame.jsondoc import Where, load_object
from fame.models.ddim import DDIMSampler, Prefix, training_schedule
from fame.models.policy import ChunkPolicy, DiffusionPolicy, PolicyConfig

ENCODER_GRAPH = "encoder.onnx"
DENOISER_GRAPH = "denoiser.onnx"
SAMPLER_GRAPH = "sampler.onnx"
EXPORT_RECORD = "onnx.json"
RUNTIMES = ("torch", "onnx")


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of a file, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _providers(device: str) -> list[str]:
    """ONNX Runtime's execution providers for `device`: CUDA (TensorRT first when present) on a GPU, else the CPU."""
    import onnxruntime as ort

    available = ort.get_available_providers()
    wanted = ["CPUExecutionProvider"]
    if device.startswith("cuda") or device == "auto":
        wanted = [p for p in ("TensorrtExecutionProvider", "CUDAExecutionProvider") if p in available] + wanted
    return wanted


class OnnxPolicy(ChunkPolicy):
    """An exported policy under ONNX Runtime, with DiffusionPolicy's `predict_action`, `frame_features` and
    `chunk_from_features` (ChunkPolicy's). Images (B, T_obs, 3, H, W) uint8, proprio (B, T_obs, P) and actions in
    real units.

    Refuses (CheckpointError, saying why) when onnxruntime is missing, a graph is missing or unreadable, or the
    checkpoint's weights changed since the export.
    """

    def __init__(self, directory: str | Path, device: str = "cpu", threads: int | None = None) -> None:
        self.directory = Path(directory)
        self.config: PolicyConfig = read_config(self.directory)
        try:
            import onnxruntime as ort
        except ImportError:
            raise CheckpointError(
                "runtime 'onnx' needs ONNX Runtime: pip install 'fame-kit[onnx]' (or use runtime 'torch')"
            ) from None
        record = self.directory / EXPORT_RECORD
        graphs = [self.directory / g for g in policy_graphs(self.config)]
        missing = [p.name for p in [record, *graphs] if not p.is_file()]
        if missing:
            raise CheckpointError(
                f"{self.directory} has no exported policy ({', '.join(missing)} missing): run "
                f"`fame-distill export --policy {self.directory}`"
            )
        again = f"; export again with `fame-distill export --policy {self.directory}`"
        self.export = load_object(record, CheckpointError, "an object (the export's record)", again[2:])
        if not isinstance(self.export.get("weights_sha256"), str):
            raise CheckpointError(f"{record} has no weights_sha256 (the exported weights' hash){again}")
        at = Where(record, CheckpointError, again[2:])
        unrolled = at.get(self.export, "sampler_steps", int, "the DDIM step count sampler.onnx runs", 0)
        weights = self.directory / WEIGHTS_FILE
        if not weights.is_file() or file_sha256(weights) != self.export.get("weights_sha256"):
            raise CheckpointError(
                f"{self.directory}'s ONNX graphs are older than its weights ({WEIGHTS_FILE} changed since the "
                f"export): export again with `fame-distill export --policy {self.directory}`"
            )
        providers = _providers(device)

        def options(spin: bool) -> ort.SessionOptions:
            o = ort.SessionOptions()
            if threads:
                o.intra_op_num_threads = threads
            o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            o.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
            return o

        try:
            # The encoder runs just before a sampler: its threads must not spin-wait after their run (ONNX Runtime's
            # default), or they hold the cores the sampler needs (a student chunk took 100 ms instead of 63 on 2
            # cores). The samplers' threads spin: between their many small nodes it pays (54 vs 85 ms per chunk).
            *encoder, denoiser, unrolled = graphs
            self.encoder = (
                ort.InferenceSession(str(encoder[0]), options(False), providers=providers) if encoder else None
            )
            self.denoiser = ort.InferenceSession(str(denoiser), options(True), providers=providers)
            self.unrolled = ort.InferenceSession(str(unrolled), options(True), providers=providers)
        except Exception as e:  # a damaged file: ONNX Runtime's own exception types vary by version
            raise CheckpointError(f"{self.directory}: an ONNX graph cannot be loaded ({e}); export again") from e
        c = self.config
        self.action_norm = MinMaxNormalizer.from_dict(c.action_stats) if c.action_stats else None
        self.proprio_norm = MinMaxNormalizer.from_dict(c.proprio_stats) if c.proprio_stats else None
        self.state_norm = MinMaxNormalizer.from_dict(c.state_stats) if c.state_stats else None
        if self.action_norm is None or self.proprio_norm is None or (c.uses_state and self.state_norm is None):
            raise CheckpointError(f"{self.directory} holds an untrained policy (no normalisation statistics)")
        self.noise_scheduler = training_schedule(c.num_train_timesteps, c.beta_schedule)
        self._samplers: dict[int, DDIMSampler] = {}
        self.last_gate_weights: Tensor | None = None
        self.providers = self.denoiser.get_providers()
        self.unrolled_steps = unrolled

    def sampler(self, steps: int) -> DDIMSampler:
        """The DDIM sampler for `steps` steps (the PyTorch policy's own)."""
        if steps not in self._samplers:
            self._samplers[steps] = DDIMSampler(self.noise_scheduler, steps, prediction=self.config.prediction)
        return self._samplers[steps]

    def initial_noise(self, batch: int, generator: torch.Generator | None = None) -> Tensor:
        """The sampler's start (B, T_pred, A), drawn as DiffusionPolicy.initial_noise draws it (on the generator's
        device), then on the CPU where ONNX Runtime reads it."""
        shape = (batch, self.config.pred_horizon, self.config.action_dim)
        return torch.randn(shape, generator=generator, device="cpu" if generator is None else generator.device).cpu()

    @property
    def device(self) -> torch.device:
        """Where inputs go: ONNX Runtime reads host memory."""
        return torch.device("cpu")

    def frame_features(self, images: Tensor) -> Tensor:
        """Frames (N, 3, H, W) uint8 (float in [0, 1] is quantised to uint8, as a camera's frames are) -> features f
        (N, D); an MoE policy's gate weights go to `last_gate_weights`."""
        if self.encoder is None:
            raise ConfigError("the policy observes the simulator's state, not frames: it has no encoder")
        if tuple(images.shape[-2:]) != self.config.image_size:
            raise ConfigError(
                f"images are {tuple(images.shape[-2:])} but the policy was built for {self.config.image_size} (H, W)"
            )
        if images.is_floating_point():
            images = (images * 255.0).round().clamp(0, 255).to(torch.uint8)
        outputs = self.encoder.run(None, {"images": np.ascontiguousarray(images.cpu().numpy(), dtype=np.uint8)})
        self.last_gate_weights = torch.from_numpy(outputs[1]) if len(outputs) > 1 else None
        return torch.from_numpy(outputs[0])

    def sample_normalised(
        self, cond: Tensor, steps: int | None, generator, noise: Tensor | None, prefix: Prefix | None = None
    ) -> Tensor:
        """Condition (B, G) -> normalised chunk (B, T_pred, A), by the unrolled graph or the kit's DDIM loop (that
        one also when a committed prefix is kept: the replacement runs between the denoiser's calls)."""
        steps = steps or self.config.num_inference_steps
        x = self.initial_noise(cond.shape[0], generator) if noise is None else noise.float().cpu()
        cond_np = cond.cpu().numpy()
        if steps == self.unrolled_steps and prefix is None:  # one call: ~5 % faster than one per step (2 cores)
            return torch.from_numpy(self.unrolled.run(None, {"cond": cond_np, "noise": x.numpy()})[0])
        sampler = self.sampler(steps)
        prefix = None if prefix is None else (prefix[0].float().cpu(), prefix[1].float().cpu())
        for i, t in enumerate(sampler.timesteps):
            feeds = {"sample": x.numpy(), "timestep": t.reshape(1).numpy(), "cond": cond_np}
            out = torch.from_numpy(self.denoiser.run(None, feeds)[0])
            x = sampler.advance(out, i, x, prefix)
        return x


def policy_graphs(config: PolicyConfig) -> list[str]:
    """The graphs an export of this policy holds: the encoder (an image policy's), the denoiser, the sampler."""
    return [*([ENCODER_GRAPH] if config.uses_image else []), DENOISER_GRAPH, SAMPLER_GRAPH]


def load_runtime(
    directory: str | Path,
    runtime: str = "torch",
    expect: dict[str, Any] | None = None,
    device: str = "cpu",
    threads: int | None = None,
) -> DiffusionPolicy | OnnxPolicy:
    """A checkpoint as the runtime asked for: the PyTorch policy, or its ONNX export (see OnnxPolicy)."""
    if runtime == "torch":
        return load_policy(directory, expect, device)
    if runtime != "onnx":
        raise ConfigError(f"unknown runtime {runtime!r}: use {' or '.join(RUNTIMES)}")
    policy = OnnxPolicy(directory, device, threads)
    check_config(policy.config, expect or {}, str(directory))
    return policy
