"""Encoder pretraining on rendered scenes (`fame-train pretrain-encoder`): a ResNet-18 that learns to see the scene
from the simulator's privileged state (supervised), from agreeing with itself across augmentations (contrastive), or
both, for machines where no pretrained weights can be fetched.

The product is `encoder.safetensors`, a torchvision-layout state dict that every `--weights PATH` of a ResNet-18
encoder accepts; its header carries the provenance (objective, data and its hash, seed), which the encoder then
records in every checkpoint built on it (`Encoder.weights_source`).
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import safetensors.torch
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.data import Dataset

import fame
from fame.checkpoint import write_json_atomic
from fame.data.dataset import EpisodeArrays
from fame.errors import ConfigError
from fame.models.encoders import PRETRAIN_METADATA_KEY, Encoder, build_encoder
from fame.training.loop import TrainConfig, Trainer, TrainResult

log = logging.getLogger(__name__)

OBJECTIVES = ("state", "contrastive", "both")
WEIGHTS_NAME = "encoder.safetensors"
RECORD_NAME = "pretrain.json"
RESNETS = ("resnet18", "r3m_resnet18")  # the kit's ResNet-18 encoders: one torchvision layout


def _train_default() -> TrainConfig:
    return TrainConfig(epochs=30, batch_size=64, lr=3e-4, lr_warmup_steps=100, checkpoint_every=5)


@dataclass
class PretrainConfig:
    """What an encoder pretraining learns from and how (defaults sized for a 2-core machine, 64x48 frames)."""

    objective: str = "state"  # state | contrastive | both
    encoder: str = "resnet18"
    group_norm: bool = True  # the student's and ResNet-DP's normalisation (BatchNorm statistics do not transfer)
    image_size: tuple[int, int] = (48, 64)  # (H, W) the encoder sees
    # Augmentation, per sample: a crop of this fraction of each side at a random place, resized back to the image
    # size (Diffusion Policy crops 84 of 96 px, 0.875), and brightness and contrast scaled by 1 +- jitter.
    crop: float = 0.875
    jitter: float = 0.2
    # Every stride-th frame of each episode: at 10 Hz neighbours are near copies; the layouts are what varies.
    stride: int = 3
    temperature: float = 0.1  # the contrastive loss's (SimCLR's NT-Xent)
    projection_dim: int = 128
    hidden: int = 256
    # BatchNorm1d on the pooled features before the heads. A random GroupNorm ResNet-18's pooled features barely
    # differ between frames of one scene (std over a batch 0.03); without it the heads first learn the targets' mean
    # and the features collapse further (std 2e-4 after 15 steps on 64 rendered layouts at 24x32), so a short run
    # stays at the mean (40 standard-scene episodes, 8 epochs: probe 3.39 cm with it off, as random weights; 1.88 cm
    # with it on). On by default for that gain; a full run is a trade (120 episodes, 20 epochs, with / without:
    # standard 0.82 / 0.83 cm, lighting 2.81 / 3.05, camera moved 3.50 / 3.13, table texture 17.5 / 13.6, neither
    # usable there).
    feature_norm: bool = True
    train: TrainConfig = field(default_factory=_train_default)

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ConfigError(f"unknown pretraining objective {self.objective!r}: choose {', '.join(OBJECTIVES)}")
        if self.encoder not in RESNETS:
            raise ConfigError(
                f"pretraining trains the kit's ResNet-18 encoders ({', '.join(RESNETS)}), not {self.encoder!r}"
            )
        if not 0.5 <= self.crop <= 1.0 or not 0.0 <= self.jitter < 1.0 or self.stride < 1:
            raise ConfigError("crop must lie in [0.5, 1], jitter in [0, 1) and stride be at least 1")
        self.image_size = tuple(int(v) for v in self.image_size)

    @property
    def uses_state(self) -> bool:
        """Whether the objective regresses the privileged state."""
        return self.objective in ("state", "both")

    @property
    def uses_contrastive(self) -> bool:
        """Whether the objective contrasts two views."""
        return self.objective in ("contrastive", "both")


def augment(images: Tensor, crop: float, jitter: float, generator: torch.Generator | None = None) -> Tensor:
    """Frames (B, 3, H, W) float in [0, 1] -> a random crop of each (side fraction `crop`, anywhere in the frame)
    resized back to (H, W), with brightness and contrast scaled by 1 +- `jitter`: (B, 3, H, W) in [0, 1]."""
    b = images.shape[0]
    u = torch.rand(b, 4, generator=generator, device=images.device)
    # The crop, as an affine map of the output's [-1, 1] grid into the input's: scale `crop`, shift anywhere inside.
    theta = torch.zeros(b, 2, 3, device=images.device)
    theta[:, 0, 0] = theta[:, 1, 1] = crop
    theta[:, 0, 2] = (2 * u[:, 0] - 1) * (1 - crop)
    theta[:, 1, 2] = (2 * u[:, 1] - 1) * (1 - crop)
    grid = F.affine_grid(theta, list(images.shape), align_corners=False)
    out = F.grid_sample(images, grid, mode="bilinear", padding_mode="border", align_corners=False)
    brightness = (1 + jitter * (2 * u[:, 2] - 1)).view(b, 1, 1, 1)
    contrast = (1 + jitter * (2 * u[:, 3] - 1)).view(b, 1, 1, 1)
    mean = out.mean(dim=(1, 2, 3), keepdim=True)
    return ((out - mean) * contrast + mean * brightness).clamp(0.0, 1.0)


def nt_xent(z1: Tensor, z2: Tensor, temperature: float) -> Tensor:
    """SimCLR's loss: projections of two views (B, E) -> scalar; each view's positive is the other view of its frame,
    its negatives the other 2B - 2 views in the batch."""
    z = F.normalize(torch.cat([z1, z2]), dim=1)
    sim = z @ z.T / temperature
    n = z1.shape[0]
    sim.fill_diagonal_(float("-inf"))
    positives = torch.cat([torch.arange(n, 2 * n), torch.arange(0, n)]).to(z.device)
    return F.cross_entropy(sim, positives)


def _mlp(d_in: int, hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.GELU(), nn.Linear(hidden, d_out))


class PretrainModel(nn.Module):
    """The encoder with its pretraining heads: forward(batch) is the loss of {"image" (B, 3, H, W) uint8,
    "target" (B, S) standardised privileged state and proprio}."""

    def __init__(self, encoder: Encoder, cfg: PretrainConfig, target_dim: int) -> None:
        super().__init__()
        self.encoder, self.cfg = encoder, cfg
        d = encoder.out_dim
        self.norm = nn.BatchNorm1d(d) if cfg.feature_norm else nn.Identity()
        self.state_head = _mlp(d, cfg.hidden, target_dim) if cfg.uses_state else None
        self.projector = _mlp(d, cfg.hidden, cfg.projection_dim) if cfg.uses_contrastive else None

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """The objective's loss (the sum of both for "both")."""
        x = batch["image"].float() / 255.0
        c = self.cfg
        v1 = augment(x, c.crop, c.jitter)
        f1 = self.norm(self.encoder(v1))
        loss = torch.zeros((), device=x.device)
        if self.state_head is not None:
            loss = loss + F.mse_loss(self.state_head(f1), batch["target"])
        if self.projector is not None:
            f2 = self.norm(self.encoder(augment(x, c.crop, c.jitter)))
            loss = loss + nt_xent(self.projector(f1), self.projector(f2), c.temperature)
        return loss


class FrameDataset(Dataset):
    """Frames (N, H, W, 3) uint8 and targets (N, S) -> {"image" (3, H, W) uint8, "target" (S,)}."""

    def __init__(self, images: np.ndarray, targets: np.ndarray) -> None:
        self.images = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2)
        self.targets = torch.from_numpy(targets.astype(np.float32))

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        return {"image": self.images[i], "target": self.targets[i]}


def varied_factors(meta: list[dict[str, Any]]) -> list[str]:
    """The factors whose value differs between the episodes (none for the standard scene)."""
    values: dict[str, set[str]] = {}
    for m in meta:
        for k, v in (m.get("factors") or {}).items():
            values.setdefault(k, set()).add(json.dumps(v, sort_keys=True))
    return sorted(k for k, v in values.items() if len(v) > 1)


def state_targets(data: EpisodeArrays) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the supervised objective regresses: the privileged state and the proprio (N, S + P), standardised
    (constant entries become 0), with the mean and std (S + P,) it was standardised by."""
    raw = np.concatenate([data.require_state(), data.proprio], axis=1).astype(np.float64)
    mean, std = raw.mean(axis=0), raw.std(axis=0)
    std = np.where(std > 1e-8, std, 1.0)
    return ((raw - mean) / std).astype(np.float32), mean, std


@dataclass
class PretrainResult:
    """Where the weights went, what they learnt from, and what the run cost."""

    weights: Path
    provenance: dict[str, Any]
    train: TrainResult


def pretrain_encoder(
    data: str | Path | list[str | Path], out: str | Path, cfg: PretrainConfig | None = None
) -> PretrainResult:
    """Pretrain an encoder on the frames of the episode folders `data`; writes OUT/encoder.safetensors and
    OUT/pretrain.json. Resumable: the same call continues an interrupted run."""
    cfg = cfg or PretrainConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    folders = [data] if isinstance(data, str | Path) else list(data)
    arrays = EpisodeArrays.load(folders, image_size=cfg.image_size)
    targets, mean, std = state_targets(arrays) if cfg.uses_state else (np.zeros((arrays.num_frames, 1)), None, None)
    from fame.training import dist

    dist.seed_everything(cfg.train.seed)  # the encoder's and the heads' initialisation
    encoder = build_encoder(cfg.encoder, weights="none", group_norm=cfg.group_norm)
    model = PretrainModel(encoder, cfg, targets.shape[1])
    provenance = {
        "tool": "fame-train pretrain-encoder",
        "objective": cfg.objective,
        "encoder": cfg.encoder,
        "group_norm": cfg.group_norm,
        "feature_norm": cfg.feature_norm,
        "image_size": list(cfg.image_size),
        "data": [str(Path(f)) for f in folders],
        "data_hash": arrays.content_hash(),
        "episodes": arrays.num_episodes,
        "frames": arrays.num_frames,
        "state_source": arrays.state_source,
        "varied_factors": varied_factors(arrays.meta),
        "seed": cfg.train.seed,
        "epochs": cfg.train.epochs,
        "kit_version": fame.__version__,
    }
    settings = {k: v for k, v in asdict(cfg).items() if k != "train"}

    def save(module: nn.Module, directory: Path) -> Path:
        return write_weights(module.encoder, directory / WEIGHTS_NAME, provenance)

    keep = np.arange(0, arrays.num_frames, cfg.stride)
    if cfg.feature_norm and len(keep) < 4:  # a set this small is one batch, one frame a process under 2-rank DDP
        raise ConfigError(
            f"{len(keep)} frames left after the stride of {cfg.stride}: the feature norm needs at least 4 (a batch of "
            "one frame has no batch statistics); record more episodes, lower --stride, or pass --no-feature-norm"
        )
    provenance["frames_used"] = len(keep)
    trainer = Trainer(model, cfg.train, out, save, {"pretrain": settings, "data_hash": provenance["data_hash"]},
                      name=f"pretrain-{cfg.objective}", seed=False)  # fmt: skip
    result = trainer.fit(FrameDataset(arrays.images[keep], targets[keep]))
    record = {
        "provenance": provenance,
        "config": settings,
        "train_config": asdict(cfg.train),
        "minutes": round(result.seconds / 60, 2),
        "epoch_losses": result.epoch_losses,
        "target_mean": None if mean is None else mean.tolist(),
        "target_std": None if std is None else std.tolist(),
    }
    write_json_atomic(out / RECORD_NAME, record)
    log.info("pretrained %s (%s) in %.1f min: %s", cfg.encoder, cfg.objective, result.seconds / 60, out / WEIGHTS_NAME)
    return PretrainResult(out / WEIGHTS_NAME, provenance, result)


def write_weights(encoder: Encoder, path: Path, provenance: dict[str, Any]) -> Path:
    """The encoder's backbone as a torchvision-layout safetensors file with the provenance in its header."""
    state = {k: v.detach().contiguous() for k, v in encoder.backbone.state_dict().items()}
    tmp = path.with_suffix(".tmp")
    safetensors.torch.save_file(state, str(tmp), metadata={PRETRAIN_METADATA_KEY: json.dumps(provenance)})
    tmp.replace(path)
    return path
