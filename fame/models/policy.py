"""The diffusion policy over a frozen encoder, with FAME's three feature modes: dp, adapter:k and moe."""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from fame.contracts import ACTION_DIM, PROPRIO_DIM, TEACHER_CAMERA, TEACHER_IMAGE_SIZE
from fame.data.normalize import MinMaxNormalizer
from fame.errors import ConfigError
from fame.models.ddim import PREDICTIONS, DDIMSampler, Prefix, training_schedule
from fame.models.encoders import Encoder, build_encoder
from fame.models.moe import FactorMoE
from fame.models.unet import ConditionalUnet1D

log = logging.getLogger(__name__)

CPU_DOWN_DIMS = (128, 256, 512)
# What a policy observes: camera frames (the paper's), the simulator's privileged state (a diagnosis of the head and
# the runner: nothing to learn from pixels; refused on a real arm), or both.
OBS_MODES = ("image", "state", "image+state")
PAPER_DOWN_DIMS = (256, 512, 1024)


@dataclass
class PolicyConfig:
    """Everything needed to rebuild a policy; saved as the checkpoint's config.json."""

    encoder: str = "dinov2_vits14"
    encoder_weights: str = "auto"  # how a fresh build gets weights: auto | hub | none | PATH
    encoder_weights_source: str = ""  # what was actually loaded (filled in at build time)
    group_norm: bool = False
    train_encoder: bool = False  # the end-to-end ResNet-DP baseline, and a distilled student
    feature_dim: int | None = None  # a linear projection of the encoder's output to this size (a student's)
    image_size: tuple[int, int] = TEACHER_IMAGE_SIZE  # (H, W) the encoder sees (fame.data.frames makes them)
    # Diffusion Policy's crop augmentation: the encoder sees crops of this side fraction (84 of 96 px is 0.875), at
    # a random place while an end-to-end encoder trains, in the centre otherwise (1.0: the whole frame, no crop).
    crop: float = 1.0
    frame_size: tuple[int, int] | None = None  # (H, W) the training frames were captured at (set by training)
    camera: str = TEACHER_CAMERA
    obs_horizon: int = 2
    pred_horizon: int = 16
    action_horizon: int = 8
    action_dim: int = ACTION_DIM
    proprio_dim: int = PROPRIO_DIM
    obs: str = "image"  # one of OBS_MODES
    state_dim: int = 0  # S, the privileged state's size (obs state or image+state)
    state_source: str = ""  # which state it is (deploy.task.STATE_SOURCE, fame.sim.metaworld.STATE_SOURCE)
    factors: list[str] = field(default_factory=list)
    mode: str = "dp"  # dp | adapter:K | moe
    adapter_hidden: int = 128
    gate_hidden: int = 128
    down_dims: tuple[int, ...] = CPU_DOWN_DIMS
    step_embed_dim: int = 128
    kernel_size: int = 5
    n_groups: int = 8
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    num_inference_steps: int = 10  # DDIM steps per chunk (any of 1..num_train_timesteps is exact)
    # What the head predicts: "epsilon" (the noise, as Diffusion Policy trains) or "sample" (the clean chunk: a
    # few-step head distilled by `fame-distill head`, whose first step at t = T - 1 a noise head cannot take).
    prediction: str = "epsilon"
    action_stats: dict[str, list[float]] | None = None
    proprio_stats: dict[str, list[float]] | None = None
    state_stats: dict[str, list[float]] | None = None
    provenance: list[dict[str, Any]] = field(default_factory=list)  # one record per training phase
    teacher: dict[str, Any] | None = None  # a distilled student's teacher: path, weights sha256, its provenance

    def __post_init__(self) -> None:
        self.image_size = tuple(int(v) for v in self.image_size)  # JSON gives lists
        if self.frame_size is not None:
            self.frame_size = tuple(int(v) for v in self.frame_size)
        self.down_dims = tuple(int(v) for v in self.down_dims)
        self.factors = list(self.factors)
        if not 0.5 <= self.crop <= 1.0:
            raise ConfigError(f"crop is the side fraction the encoder sees, in [0.5, 1]: got {self.crop}")
        if self.crop < 1.0 and not self.train_encoder:
            raise ConfigError(
                "crop augments an encoder trained end to end (ResNet-DP, a student); a frozen encoder's features are "
                "cached from whole frames: leave crop at 1 or train the encoder (--train-encoder)"
            )
        if self.obs_horizon < 1 or self.pred_horizon < 1:
            raise ConfigError("obs_horizon and pred_horizon must be at least 1")
        if not 1 <= self.action_horizon <= self.pred_horizon - self.obs_horizon + 1:
            raise ConfigError(
                f"action_horizon={self.action_horizon} must lie in 1..pred_horizon - obs_horizon + 1 "
                f"= {self.pred_horizon - self.obs_horizon + 1}: the executed actions start at the current step"
            )
        factor = 2 ** (len(self.down_dims) - 1)
        if self.pred_horizon % factor:
            raise ConfigError(
                f"pred_horizon={self.pred_horizon} must be divisible by {factor} for down_dims={self.down_dims}"
            )
        if any(d % self.n_groups for d in self.down_dims):
            raise ConfigError(f"every down_dims entry must be divisible by n_groups={self.n_groups}: {self.down_dims}")
        check_inference_steps(self.num_inference_steps, self.num_train_timesteps)
        if self.prediction not in PREDICTIONS:
            raise ConfigError(
                f"prediction is one of {', '.join(PREDICTIONS)} (what the head outputs), not {self.prediction!r}"
            )
        if self.obs not in OBS_MODES:
            raise ConfigError(f"obs is one of {', '.join(OBS_MODES)}, not {self.obs!r}")
        if not self.uses_image and (self.mode != "dp" or self.factors or self.train_encoder):
            raise ConfigError(
                "a state-only policy has no image features for adapters or a gate: use mode dp, or obs image+state"
            )
        self.mode_index()  # validates the mode

    @property
    def uses_image(self) -> bool:
        """Whether the policy sees camera frames (through its encoder)."""
        return self.obs in ("image", "image+state")

    @property
    def uses_state(self) -> bool:
        """Whether the policy sees the simulator's privileged state."""
        return self.obs in ("state", "image+state")

    def mode_index(self) -> int | None:
        """The adapter index of an `adapter:K` mode (K a number or a factor name), else None."""
        if self.mode in ("dp", "moe"):
            if self.mode == "moe" and not self.factors:
                raise ConfigError("mode 'moe' needs adapters: train phase 2 (adapters) first")
            return None
        kind, _, key = self.mode.partition(":")
        if kind != "adapter" or not key:
            raise ConfigError(f"unknown mode {self.mode!r}: use dp, adapter:K or moe")
        if key in self.factors:
            return self.factors.index(key)
        if key.isdigit() and int(key) < len(self.factors):
            return int(key)
        raise ConfigError(f"mode {self.mode!r} names no adapter; the policy has {self.factors or 'none'}")

    def to_dict(self) -> dict[str, Any]:
        """The configuration as JSON-able values."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicyConfig:
        """A configuration from to_dict()'s output; unknown keys are refused."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown policy config keys {unknown}: was it written by a newer fame-kit?")
        return cls(**d)


def cond_dim(config: PolicyConfig, feature_dim: int) -> int:
    """The head's condition per observed step: image features (D, when seen), state (S, when seen), proprio (P)."""
    image = feature_dim if config.uses_image else 0
    return image + (config.state_dim if config.uses_state else 0) + config.proprio_dim


def check_state(state: Tensor | None, config: PolicyConfig) -> Tensor:
    """A state policy's state input (B, T_obs, S), refused with what is wrong when absent or of the wrong size."""
    if state is None:
        raise ConfigError(
            f"the policy observes the simulator's state ({config.state_source or 'privileged state'}), and none was "
            "given: state policies run on the mock or in Meta-World, where the simulator provides it"
        )
    if state.shape[-1] != config.state_dim:
        raise ConfigError(f"the state has {state.shape[-1]} entries; the policy was trained on {config.state_dim}")
    return state


@functools.cache
def _warn_untrained_steps(trained: int, asked: int) -> None:
    """Once per process and step counts: a sample head run at a step count it was not distilled for."""
    log.warning(
        "this head was distilled for %d DDIM step(s) (fame-distill head); at %d its weights were never trained for "
        "the timesteps they meet: expect other chunks than either head's (judge it by task success, or run it at %d)",
        trained, asked, trained,
    )  # fmt: skip


def check_inference_steps(steps: int, train_steps: int) -> None:
    """Refuse a DDIM step count outside 1..train_steps."""
    if not 1 <= steps <= train_steps:
        raise ConfigError(
            f"DDIM step count {steps} must lie in 1..{train_steps} (the number of training diffusion steps)"
        )


class ChunkPolicy:
    """What every runtime of a policy shares (PyTorch's DiffusionPolicy, fame.runtime.OnnxPolicy): observations to
    an action chunk by way of per-frame features, with the normalisation and the chunk's timing in one place.

    A runtime provides `config`, `action_norm`, `proprio_norm`, `state_norm` (a state policy's),
    `frame_features(images (N, 3, H, W))` -> (N, D) (an image policy's) and
    `sample_normalised(cond (B, G), steps, generator, noise, prefix)` -> (B, T_pred, A) in [-1, 1] (`prefix`: a
    committed (y, w) the sampler keeps, or None).
    """

    config: PolicyConfig
    action_norm: MinMaxNormalizer | None
    proprio_norm: MinMaxNormalizer | None
    state_norm: MinMaxNormalizer | None
    device: torch.device  # where the runtime computes (its inputs are moved there)
    last_gate_weights: Tensor | None  # an MoE policy's gate weights of the frames last encoded (N, K), else None

    def chunk_from_features(
        self,
        features: Tensor | None,
        proprio: Tensor,
        num_inference_steps: int | None = None,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
        state: Tensor | None = None,
        prefix: Tensor | None = None,
        prefix_weights: Tensor | None = None,
        horizon: int | None = None,
    ) -> Tensor:
        """Features f (B, T_obs, D) (None for a state policy), proprio (B, T_obs, P) and, for a state policy, the
        privileged state (B, T_obs, S), all real units -> actions (B, T_action, A) real units; T_action is `horizon`
        when given (at most pred_horizon - obs_horizon + 1: what the sample holds from the current step on), else the
        config's action_horizon.

        The chunk starts at the current (last observed) step. `prefix` (B, K, A) real units are actions already
        committed for the chunk's first K steps (the arm runs them while the chunk is computed) and `prefix_weights`
        (K,) how firmly each is kept (1: exactly; default all 1): the sampler inpaints the rest of the chunk to
        continue from them (DDIMSampler.keep_prefix).
        """
        c = self.config
        n = c.action_horizon if horizon is None else horizon
        if not 1 <= n <= c.pred_horizon - c.obs_horizon + 1:
            raise ConfigError(
                f"a chunk of {n} actions: this policy predicts 1..{c.pred_horizon - c.obs_horizon + 1} from the "
                "current step on"
            )
        cond = self.global_condition(features, proprio, state)
        if self.config.prediction == "sample" and (num_inference_steps or self.config.num_inference_steps) != (
            trained := self.config.num_inference_steps
        ):
            _warn_untrained_steps(trained, num_inference_steps)
        committed = self.committed(prefix, prefix_weights, cond.shape[0]) if prefix is not None else None
        chunk = self.sample_normalised(cond, num_inference_steps, generator, noise, committed)
        chunk = self.action_norm.unnormalize(chunk)
        return chunk[:, c.obs_horizon - 1 : c.obs_horizon - 1 + n]

    def committed(self, prefix: Tensor, weights: Tensor | None, batch: int) -> tuple[Tensor, Tensor]:
        """Committed actions (B, K, A) real units and their weights (K,) -> the sampler's (y (B, T_pred, A)
        normalised, w (1, T_pred, 1)), placed from the current step on."""
        c = self.config
        start = c.obs_horizon - 1
        prefix = torch.as_tensor(prefix, dtype=torch.float32)
        k = prefix.shape[1] if prefix.ndim == 3 else -1
        if k < 0 or prefix.shape[0] != batch or prefix.shape[2] != c.action_dim or k > c.pred_horizon - start:
            raise ConfigError(
                f"a committed prefix is (B={batch}, K <= {c.pred_horizon - start}, A={c.action_dim}) actions, got "
                f"{tuple(prefix.shape)}"
            )
        w = torch.ones(k) if weights is None else torch.as_tensor(weights, dtype=torch.float32).reshape(-1)
        if w.numel() != k or not bool(((w >= 0) & (w <= 1)).all()):
            raise ConfigError(f"prefix weights are {k} values in [0, 1], got {w.tolist()}")
        y = torch.zeros(batch, c.pred_horizon, c.action_dim)
        y[:, start : start + k] = self.action_norm.normalize(prefix.cpu())
        mask = torch.zeros(1, c.pred_horizon, 1)
        mask[0, start : start + k, 0] = w
        return y.to(self.device), mask.to(self.device)

    def global_condition(self, features: Tensor | None, proprio: Tensor, state: Tensor | None = None) -> Tensor:
        """Features f (B, T_obs, D) (None for a state policy), proprio (B, T_obs, P) and a state policy's state
        (B, T_obs, S), real units -> the head's global condition (B, G), normalised as the head was trained."""
        c = self.config
        if self.action_norm is None or self.proprio_norm is None or (c.uses_state and self.state_norm is None):
            raise ConfigError(
                "the policy has no normalisation statistics: train it (or load a trained checkpoint) first"
            )
        parts = []
        if c.uses_image:
            if features is None:
                raise ConfigError(f"the policy observes {c.obs!r}: give it image features")
            parts.append(features.to(self.device).float())
        if c.uses_state:
            parts.append(self.state_norm.normalize(check_state(state, c).to(self.device).float()))
        parts.append(self.proprio_norm.normalize(proprio.to(self.device).float()))
        return torch.cat(parts, dim=-1).flatten(1)

    def predict_action(
        self,
        obs: dict[str, Tensor],
        num_inference_steps: int | None = None,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        """{"image" (B, T_obs, 3, H, W) (an image policy's), "state" (B, T_obs, S) (a state policy's), "proprio"
        (B, T_obs, P) real units} -> actions (B, T_action, A) real units.

        `noise` (B, T_pred, A) is the sampler's start, else drawn from `generator`. With an MoE policy the gate
        weights of the frames are then in `last_gate_weights`.
        """
        c = self.config
        t_obs = c.obs_horizon
        keys = ["proprio"] + (["image"] if c.uses_image else []) + (["state"] if c.uses_state else [])
        missing = [k for k in keys if k not in obs]
        if missing:
            raise ConfigError(f"the policy observes {c.obs!r} and proprio; the observations lack {missing}")
        if any(obs[k].shape[1] != t_obs for k in keys):
            raise ConfigError(f"observations must hold the last {t_obs} steps (B, {t_obs}, ...)")
        b = obs["proprio"].shape[0]
        with torch.no_grad():
            features = None
            if c.uses_image:
                features = self.frame_features(obs["image"].flatten(0, 1)).view(b, t_obs, -1)
            return self.chunk_from_features(
                features, obs["proprio"], num_inference_steps, generator, noise, state=obs.get("state")
            )


class DiffusionPolicy(nn.Module, ChunkPolicy):
    """Frozen encoder -> feature (mode dp | adapter:k | moe) -> conditional U-Net over an action chunk.

    Observations: images (B, T_obs, 3, H, W) uint8 or float in [0, 1], proprio (B, T_obs, P) in real units.
    Actions: (B, T_pred, A) normalised to [-1, 1] inside, real units at `predict_action`'s output.
    """

    def __init__(self, config: PolicyConfig, encoder: Encoder | None = None) -> None:
        super().__init__()
        self.config = config
        if config.uses_state and config.state_dim < 1:
            raise ConfigError(f"obs {config.obs!r} needs the state's size (state_dim >= 1): set it from the data")
        if encoder is None and config.uses_image:
            encoder = build_encoder(config.encoder, weights=config.encoder_weights, group_norm=config.group_norm)
            config.encoder_weights_source = encoder.weights_source
        if not config.uses_image:  # a state policy: no encoder, no adapters; the head sees state and proprio
            encoder = None
            config.encoder_weights_source = "none (state observations)"
        self.encoder = encoder
        if encoder is not None and not config.train_encoder:
            encoder.freeze()  # no gradients, and eval mode (BatchNorm statistics, no dropout) even under .train()
        # A student's projection maps its encoder's output to the teacher's feature size, so the copied head applies.
        self.projection = nn.Linear(encoder.out_dim, config.feature_dim) if encoder and config.feature_dim else None
        dim = self.feature_dim
        # The gate exists once phase 3 has built it, so a phase-2 checkpoint holds no untrained gate.
        self.moe = FactorMoE(dim, config.adapter_hidden, config.gate_hidden, config.factors, gate=config.mode == "moe")
        self.head = self._build_head()
        # Per-dimension standardisation of the frozen encoder's features, fitted on the warm-up data and frozen with
        # it: a random or pretrained encoder's features carry large constant offsets and small image-dependent
        # variation, which a head cannot use well unscaled. Identity until fitted.
        self.register_buffer("feature_mean", torch.zeros(dim))
        self.register_buffer("feature_std", torch.ones(dim))
        self.noise_scheduler = training_schedule(config.num_train_timesteps, config.beta_schedule)
        self._samplers: dict[int, DDIMSampler] = {}  # per step count: building one reads diffusers' config (slow)
        self.action_norm = MinMaxNormalizer.from_dict(config.action_stats) if config.action_stats else None
        self.proprio_norm = MinMaxNormalizer.from_dict(config.proprio_stats) if config.proprio_stats else None
        self.state_norm = MinMaxNormalizer.from_dict(config.state_stats) if config.state_stats else None

    def _build_head(self) -> ConditionalUnet1D:
        c = self.config
        return ConditionalUnet1D(
            c.action_dim,
            c.obs_horizon * cond_dim(c, self.feature_dim),
            c.down_dims,
            c.step_embed_dim,
            c.kernel_size,
            c.n_groups,
        )

    @property
    def device(self) -> torch.device:
        """Where the policy's weights are."""
        return self.feature_mean.device

    @property
    def last_gate_weights(self) -> Tensor | None:
        """The gate weights of the frames last encoded (N, K), for an MoE policy; None otherwise."""
        return self.moe.last_weights if self.config.mode == "moe" else None

    @property
    def feature_dim(self) -> int:
        """D, the size of the encoder features f' (after the projection, when there is one); 0 without images."""
        if self.encoder is None:
            return 0
        return self.config.feature_dim or self.encoder.out_dim

    # ----- structure changes between phases -----------------------------------------------------------------------
    def param_groups(self, lr: float, encoder_lr_scale: float) -> list[dict[str, Any]]:
        """The optimiser's groups of the parameters that train: the encoder side (encoder and a student's projection)
        at lr * encoder_lr_scale, the rest (head, adapters, gate) at lr."""
        side = [p for m in (self.encoder, self.projection) if m is not None for p in m.parameters() if p.requires_grad]
        ids = {id(p) for p in side}
        rest = [p for p in self.parameters() if p.requires_grad and id(p) not in ids]
        return [{"params": side, "lr": lr * encoder_lr_scale}, {"params": rest, "lr": lr}]

    def reset_head(self) -> None:
        """A fresh DP head (phase 3 trains a new head over the mixed feature)."""
        device = next(self.head.parameters()).device
        self.head = self._build_head().to(device)

    def add_factor(self, factor: str) -> int:
        """Add an identity adapter for `factor` (dropping any gate: phase 3 builds one over all adapters)."""
        k = self.moe.add_adapter(factor)
        self.moe.to(next(self.head.parameters()).device)
        self.config.factors = list(self.moe.factors)
        return k

    def set_normalizers(
        self,
        action_norm: MinMaxNormalizer,
        proprio_norm: MinMaxNormalizer,
        state_norm: MinMaxNormalizer | None = None,
    ) -> None:
        """Set the action, proprio (and a state policy's state) normalisers, sizes checked; record their statistics."""
        c = self.config
        if action_norm.dim != c.action_dim or proprio_norm.dim != c.proprio_dim:
            raise ConfigError(
                f"data has action size {action_norm.dim} and proprio size {proprio_norm.dim}; the policy expects "
                f"{c.action_dim} and {c.proprio_dim}"
            )
        if c.uses_state and (state_norm is None or state_norm.dim != c.state_dim):
            got = "no state" if state_norm is None else f"state size {state_norm.dim}"
            raise ConfigError(f"data has {got}; the policy observes a state of size {c.state_dim}")
        self.action_norm, self.proprio_norm = action_norm, proprio_norm
        c.action_stats, c.proprio_stats = action_norm.to_dict(), proprio_norm.to_dict()
        if c.uses_state:
            self.state_norm, c.state_stats = state_norm, state_norm.to_dict()

    # ----- forward pieces ----------------------------------------------------------------------------------------
    def encode(self, images: Tensor) -> Tensor:
        """Images (B, T, 3, H, W) uint8 or float in [0, 1] -> encoder features f' (B, T, D) (projected, if so built)."""
        if tuple(images.shape[-2:]) != self.config.image_size:
            raise ConfigError(
                f"images are {tuple(images.shape[-2:])} but the policy was built for {self.config.image_size} (H, W): "
                "resize the camera frames first"
            )
        b, t = images.shape[:2]
        x = self.crop(images.flatten(0, 1))
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        features = self.encoder(x)
        if self.projection is not None:
            features = self.projection(features)
        return features.view(b, t, -1)

    def crop(self, images: Tensor) -> Tensor:
        """Frames (N, 3, H, W) -> the config's crop (N, 3, h, w): random per frame while an end-to-end encoder
        trains (Diffusion Policy's augmentation), centred otherwise; the frames themselves when crop is 1."""
        c = self.config.crop
        if c >= 1.0:
            return images
        (h, w), n = self.config.image_size, images.shape[0]
        ch, cw = max(1, round(h * c)), max(1, round(w * c))
        if not (self.training and self.config.train_encoder):
            top, left = (h - ch) // 2, (w - cw) // 2
            return images[:, :, top : top + ch, left : left + cw]
        top = torch.randint(0, h - ch + 1, (n, 1, 1), device=images.device)
        left = torch.randint(0, w - cw + 1, (n, 1, 1), device=images.device)
        rows = top + torch.arange(ch, device=images.device).view(1, ch, 1)
        cols = left + torch.arange(cw, device=images.device).view(1, 1, cw)
        return images[torch.arange(n, device=images.device).view(n, 1, 1), :, rows, cols].permute(0, 3, 1, 2)

    def set_feature_stats(self, features: Tensor) -> None:
        """Fit the feature standardisation to encoder features (N, D) of the training data."""
        self.feature_mean.copy_(features.mean(0))
        self.feature_std.copy_(features.std(0).clamp_min(1e-4))  # dead dimensions stay near zero, not amplified

    def fuse(self, feature: Tensor) -> Tensor:
        """Raw encoder features f' (..., D) -> standardised -> the feature the head sees, by mode."""
        shape = feature.shape
        flat = ((feature - self.feature_mean) / self.feature_std).reshape(-1, shape[-1])
        if self.config.mode == "dp":
            out = flat
        elif self.config.mode == "moe":
            out = self.moe(flat)
        else:
            out = self.moe.adapters[self.config.mode_index()](flat)
        return out.view(shape)

    def gate_weights(self, feature: Tensor) -> Tensor:
        """Raw encoder features (..., D) -> gate weights (..., K)."""
        if self.moe.gate is None:
            raise ConfigError("the policy has no gate yet: phase 3 (moe) builds and trains it")
        flat = ((feature - self.feature_mean) / self.feature_std).reshape(-1, feature.shape[-1])
        return self.moe.weights(flat).view(*feature.shape[:-1], -1)

    def condition(self, feature: Tensor | None, proprio: Tensor, state: Tensor | None = None) -> Tensor:
        """f' (B, T_obs, D) (None without images), normalised state (B, T_obs, S) (a state policy's) and proprio
        (B, T_obs, P) -> global condition (B, T_obs * (D + S + P)), in that order (ChunkPolicy's too)."""
        parts = [self.fuse(feature)] if self.config.uses_image else []
        if self.config.uses_state:
            if state is None:
                raise ConfigError("the policy observes the state: the batch has no 'state' (train on state episodes)")
            parts.append(state)
        return torch.cat([*parts, proprio], dim=-1).flatten(1)

    def features_of(self, batch: dict[str, Tensor]) -> Tensor | None:
        """A batch's encoder features: cached ("feature") or computed from "image"; None for a state policy."""
        if not self.config.uses_image:
            return None
        if "feature" in batch:
            return batch["feature"]
        if self.config.train_encoder:
            return self.encode(batch["image"])
        with torch.no_grad():
            return self.encode(batch["image"])

    def compute_loss(self, batch: dict[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """The DDPM loss on a batch of normalised "action" (B, T_pred, A) and "proprio" (B, T_obs, P): the noise's
        error (prediction "epsilon"), or the clean chunk's (prediction "sample", Diffusion Policy's other form).

        A `generator` fixes the noise and diffusion steps (for comparable evaluation losses).
        """
        action = batch["action"]
        cond = self.condition(self.features_of(batch), batch["proprio"], batch.get("state"))
        noise = torch.randn(action.shape, generator=generator, device=action.device)
        steps = torch.randint(
            0, self.config.num_train_timesteps, (action.shape[0],), device=action.device, generator=generator
        )
        noisy = self.noise_scheduler.add_noise(action, noise, steps)
        target = action if self.config.prediction == "sample" else noise
        return nn.functional.mse_loss(self.head(noisy, steps, cond), target)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """The training loss (so DistributedDataParallel can wrap the policy)."""
        return self.compute_loss(batch)

    @torch.no_grad()
    def sample(
        self,
        cond: Tensor,
        num_inference_steps: int | None = None,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
        prefix: Prefix | None = None,
    ) -> Tensor:
        """Global condition (B, G) -> normalised action chunk (B, T_pred, A) by DDIM (deterministic, eta = 0).

        The start is `noise` (B, T_pred, A) when given, else drawn from `generator` (on its device; CPU without one);
        a committed `prefix` (y, w) is kept at every step (DDIMSampler.keep_prefix).
        """
        sampler = self.sampler(num_inference_steps or self.config.num_inference_steps)
        x = self.initial_noise(cond.shape[0], generator) if noise is None else noise
        x = x.to(cond.device)
        terms = self.head.condition_terms(cond)  # the condition's FiLM terms: the same at every step
        for i, t in enumerate(sampler.timesteps.to(cond.device)):
            x = sampler.advance(self.head.denoise(x, t.reshape(1), terms), i, x, prefix)
        return x

    def initial_noise(self, batch: int, generator: torch.Generator | None = None) -> Tensor:
        """The sampler's start (B, T_pred, A), as every runtime draws it: one generator, one noise."""
        shape = (batch, self.config.pred_horizon, self.config.action_dim)
        return torch.randn(shape, generator=generator, device="cpu" if generator is None else generator.device)

    def sampler(self, steps: int) -> DDIMSampler:
        """The DDIM sampler for `steps` steps over this policy's training schedule (built once per step count)."""
        if steps not in self._samplers:
            self._samplers[steps] = DDIMSampler(self.noise_scheduler, steps, prediction=self.config.prediction)
        return self._samplers[steps]

    @torch.no_grad()
    def frame_features(self, images: Tensor) -> Tensor:
        """Frames (N, 3, H, W) uint8 or float in [0, 1] -> the features f the head consumes (N, D), one per frame.

        With mode moe, `self.moe.last_weights` then holds the gate weights (N, K).
        """
        return self.fuse(self.encode(images.to(self.device)[:, None])[:, 0])

    @torch.no_grad()
    def sample_normalised(
        self, cond: Tensor, steps: int | None, generator, noise: Tensor | None, prefix: Prefix | None = None
    ) -> Tensor:
        """ChunkPolicy's sampler: global condition (B, G) -> normalised chunk (B, T_pred, A)."""
        return self.sample(cond, steps, generator, noise, prefix)
