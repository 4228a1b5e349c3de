"""Features of frozen models computed once per dataset and cached on disk: an encoder's (frozen in every FAME phase),
or a teacher's (distillation targets). Any module with `name`, `spec` and `out_dim` that maps images (B, 3, H, W) in
[0, 1] to (B, out_dim) can be cached; its weights are part of the key."""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import timm
import torch
import torchvision
from safetensors.torch import load_file
from tqdm import tqdm

import fame
from fame.checkpoint import save_tensors_atomic
from fame.data.dataset import EpisodeArrays
from fame.models.encoders import Encoder

log = logging.getLogger(__name__)

DEFAULT_CACHE_DIR = Path("~/.cache/fame-kit/features").expanduser()


def weights_fingerprint(module: torch.nn.Module) -> str:
    """Digest of a module's weights: two randomly initialised encoders differ, so the name alone is no key."""
    h = hashlib.blake2b(digest_size=16)
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def cache_key(encoder: Encoder | torch.nn.Module, data: EpisodeArrays) -> str:
    """Key of the cached features: the module's name, spec and weights, the image size and the data's content."""
    h = hashlib.blake2b(digest_size=16)
    # The code that turns pixels into features counts too: the kit's version (preprocessing), the model libraries'.
    code = f"fame {fame.__version__} timm {timm.__version__} torchvision {torchvision.__version__} {encoder.spec!r}"
    for part in (encoder.name, code, weights_fingerprint(encoder), str(data.image_size), data.content_hash()):
        h.update(part.encode())
    return f"{encoder.name}-{data.image_size[0]}x{data.image_size[1]}-{h.hexdigest()}"


@torch.no_grad()
def encode_all(
    encoder: Encoder | torch.nn.Module,
    images: torch.Tensor,
    batch_size: int = 64,
    device: str | torch.device = "cpu",
    progress: bool = True,
) -> torch.Tensor:
    """Images (N, H, W, 3) uint8 -> features (N, D) float32 on the CPU."""
    was_training = encoder.training
    encoder.eval()
    out = []
    for i in tqdm(
        range(0, len(images), batch_size),
        desc="encoding frames",
        unit="batch",
        disable=None if progress else True,
        leave=False,
    ):
        x = images[i : i + batch_size].to(device).permute(0, 3, 1, 2).float() / 255.0
        out.append(encoder(x).float().cpu())
    encoder.train(was_training)
    return torch.cat(out)


def cached_features(
    encoder: Encoder | torch.nn.Module,
    data: EpisodeArrays,
    cache_dir: str | Path | None = None,
    device: str | torch.device = "cpu",
    batch_size: int = 64,
    progress: bool = True,
    write: bool = True,
) -> torch.Tensor:
    """The encoder's features (N, D) of every frame in `data`, from the cache or computed (and stored when `write`)."""
    cache_dir = Path(cache_dir).expanduser() if cache_dir else DEFAULT_CACHE_DIR
    path = cache_dir / f"{cache_key(encoder, data)}.safetensors"
    if path.is_file():
        try:
            features = load_file(path)["features"]
            if features.shape == (data.num_frames, encoder.out_dim):
                log.info("features from the cache: %s", path)
                return features
        except Exception as e:  # a damaged cache file is recomputed, never trusted
            log.warning("ignoring unreadable feature cache %s (%s)", path, e)
    features = encode_all(encoder, torch.from_numpy(data.images), batch_size, device, progress)
    if write:
        save_tensors_atomic(path, {"features": features}, metadata={"encoder": encoder.name})
        log.info("features cached: %s", path)
    return features
