"""Pretrained image encoders (DINOv2, ResNet-18, CLIP, R3M) behind one interface: [0, 1] images -> features (B, D)."""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import socket
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import safetensors.torch
import timm
import torch
import torch.nn.functional as F
import torchvision
from timm.data import IMAGENET_DEFAULT_MEAN, IMAGENET_DEFAULT_STD, OPENAI_CLIP_MEAN, OPENAI_CLIP_STD
from timm.models.vision_transformer import checkpoint_filter_fn as _vit_checkpoint_filter
from torch import Tensor, nn

from fame.errors import EncoderError

logger = logging.getLogger(__name__)

ENCODER_NAMES: tuple[str, ...] = ("dinov2_vits14", "dinov2_vitb14", "resnet18", "clip_vitb32", "r3m_resnet18")

_WEIGHT_MODES = ("none", "hub", "auto")
PRETRAIN_METADATA_KEY = "fame_pretrain"  # a kit-pretrained file's provenance (JSON) in its safetensors header
_NETWORK_PROBE_TIMEOUT_S = 3.0
_R3M_URL = "https://drive.google.com/uc?id=1A1ic-p4KtYlKXdXHcV2QV0cUzI4kn0u-"
_TORCHVISION_WEIGHTS = torchvision.models.ResNet18_Weights.IMAGENET1K_V1


@dataclass(frozen=True)
class EncoderSpec:
    """Everything `build_encoder` needs to know about one encoder name."""

    name: str
    out_dim: int
    mean: tuple[float, float, float]  # per-channel, of the encoder's pretraining, applied to [0, 1] images
    std: tuple[float, float, float]
    timm_model: str | None = None  # None: torchvision resnet18
    timm_tag: str | None = None  # pretrained tag on the HF hub ("timm/<model>.<tag>")
    timm_kwargs: tuple[tuple[str, Any], ...] = ()
    patch_multiple: int | None = None  # resize H, W to the nearest multiple (ViTs with interpolated pos-embed)
    fixed_size: int | None = None  # resize to (fixed_size, fixed_size) (ViTs with a fixed pos-embed)
    key_prefix: str | None = None  # prefix of the backbone's keys in a third-party checkpoint (R3M: "convnet.")
    weights_help: str = ""  # where the pretrained file comes from and which layouts a file may have


def _dinov2_spec(name: str, size: str, dim: int) -> EncoderSpec:
    url = f"https://dl.fbaipublicfiles.com/dinov2/{name}/{name}_pretrain.pth"
    return EncoderSpec(
        name=name,
        out_dim=dim,
        mean=IMAGENET_DEFAULT_MEAN,
        std=IMAGENET_DEFAULT_STD,
        timm_model=f"vit_{size}_patch14_dinov2",
        timm_tag="lvd142m",
        # dynamic_img_size: the 37x37 pos-embed (518 px) is interpolated to any grid at forward time.
        timm_kwargs=(("num_classes", 0), ("dynamic_img_size", True)),
        patch_multiple=14,
        weights_help=(
            f"Download the official DINOv2 checkpoint {url} (or model.safetensors from "
            f"https://huggingface.co/timm/vit_{size}_patch14_dinov2.lvd142m) on a machine with internet access, "
            f"copy it here and pass weights=PATH. Accepted layouts: the official DINOv2 *_pretrain.pth "
            f"(mask_token is dropped, pos_embed resampled) and timm's vit_{size}_patch14_dinov2."
        ),
    )


_SPECS: dict[str, EncoderSpec] = {
    "dinov2_vits14": _dinov2_spec("dinov2_vits14", "small", 384),
    "dinov2_vitb14": _dinov2_spec("dinov2_vitb14", "base", 768),
    "resnet18": EncoderSpec(
        name="resnet18",
        out_dim=512,
        mean=IMAGENET_DEFAULT_MEAN,
        std=IMAGENET_DEFAULT_STD,
        weights_help=(
            f"Download {_TORCHVISION_WEIGHTS.url} (torchvision's ResNet18_Weights.IMAGENET1K_V1) on a machine with "
            "internet access, copy it here and pass weights=PATH (or put it in $TORCH_HOME/hub/checkpoints/). "
            "Accepted layout: a torchvision resnet18 state dict (fc.* is ignored)."
        ),
    ),
    "clip_vitb32": EncoderSpec(
        name="clip_vitb32",
        # 512 = CLIP's image embedding (after the visual projection, the space aligned with text); timm exposes the
        # projection as `head`, so the pooled 768-d token is one layer earlier.
        out_dim=512,
        mean=OPENAI_CLIP_MEAN,
        std=OPENAI_CLIP_STD,
        timm_model="vit_base_patch32_clip_224",
        timm_tag="openai",
        # OpenAI's CLIP was trained with QuickGELU; timm's plain variant uses GELU (same weights, other features).
        timm_kwargs=(("num_classes", 512), ("act_layer", "quick_gelu")),
        fixed_size=224,
        weights_help=(
            "Download model.safetensors from https://huggingface.co/timm/vit_base_patch32_clip_224.openai on a "
            "machine with internet access, copy it here and pass weights=PATH. Accepted layouts: timm's "
            "vit_base_patch32_clip_224, and OpenAI/open_clip state dicts (visual.* keys; OpenAI's own ViT-B-32.pt is "
            "TorchScript: load it with open_clip and save its state_dict() to .safetensors first)."
        ),
    ),
    "r3m_resnet18": EncoderSpec(
        name="r3m_resnet18",
        out_dim=512,
        # R3M divides [0, 255] pixels by 255 then applies ImageNet mean/std: on [0, 1] images that is exactly this.
        mean=IMAGENET_DEFAULT_MEAN,
        std=IMAGENET_DEFAULT_STD,
        key_prefix="convnet.",
        weights_help=(
            "R3M's weights are on no model hub: download R3M's ResNet-18 model.pt from "
            f"{_R3M_URL} (what `r3m.load_r3m('resnet18')` fetches into ~/.r3m/r3m_18/model.pt) on a machine with "
            "internet access and pass weights=PATH. Accepted layouts: R3M's model.pt ({'r3m': {'module.convnet.*'}}, "
            "language heads ignored) and a plain torchvision resnet18 state dict."
        ),
    ),
}


def encoder_spec(name: str) -> EncoderSpec:
    """The spec of encoder `name`; EncoderError listing the valid names when it is unknown."""
    spec = _SPECS.get(name)
    if spec is None:
        raise EncoderError(f"unknown encoder {name!r}: choose one of {', '.join(ENCODER_NAMES)}")
    return spec


class Encoder(nn.Module):
    """Images (B, 3, H, W) float in [0, 1] -> features (B, D). Normalisation (mean/std of the encoder's pretraining)
    happens inside.

    Resizing, also inside (bilinear): DINOv2 ViTs take any H, W and resize each to the nearest multiple of 14 (at
    least 14) when it is not one already; CLIP resizes to 224x224 (its position embedding is fixed); ResNets take any
    size as it is.
    """

    name: str
    out_dim: int
    weights_source: str  # "random", "hub:<id>" or "file:<path>#sha256=<first 16 hex>"; recorded in checkpoints
    pretrained: bool

    def __init__(self, spec: EncoderSpec, backbone: nn.Module, *, weights_source: str, pretrained: bool) -> None:
        super().__init__()
        self.spec = spec
        self.name = spec.name
        self.out_dim = spec.out_dim
        self.weights_source = weights_source
        self.pretrained = pretrained
        self.frozen = False
        self.backbone = backbone
        # Not persistent: constants of the encoder name, so checkpoints hold only learnt weights.
        self.register_buffer("mean", torch.tensor(spec.mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(spec.std).view(1, 3, 1, 1), persistent=False)

    def backbone_size(self, height: int, width: int) -> tuple[int, int]:
        """(H, W) the backbone sees for an input of (height, width)."""
        if self.spec.fixed_size is not None:
            return self.spec.fixed_size, self.spec.fixed_size
        if self.spec.patch_multiple is not None:
            m = self.spec.patch_multiple
            return max(m, math.floor(height / m + 0.5) * m), max(m, math.floor(width / m + 0.5) * m)
        return height, width

    def forward(self, images: Tensor) -> Tensor:
        """(B, 3, H, W) float in [0, 1] -> (B, out_dim)."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise EncoderError(f"{self.name} expects images (B, 3, H, W), got shape {tuple(images.shape)}")
        if not images.is_floating_point():
            raise EncoderError(f"{self.name} expects float images in [0, 1], got {images.dtype}: divide by 255 first")
        size = self.backbone_size(images.shape[-2], images.shape[-1])
        if size != tuple(images.shape[-2:]):
            images = F.interpolate(images, size=size, mode="bilinear", align_corners=False, antialias=True)
        return self.backbone((images - self.mean) / self.std)

    def freeze(self) -> Encoder:
        """Stop gradients and stay in eval mode (BatchNorm statistics, dropout) even under a parent's `.train()`."""
        self.frozen = True
        self.requires_grad_(False)
        return self.train(False)

    def train(self, mode: bool = True) -> Encoder:
        """Train mode, except that a frozen encoder stays in eval mode."""
        return super().train(mode and not self.frozen)

    def extra_repr(self) -> str:
        """The name and weights in the module's repr."""
        return f"name={self.name!r}, out_dim={self.out_dim}, weights_source={self.weights_source!r}"


def build_encoder(name: str, *, weights: str | os.PathLike[str] | None = "none", group_norm: bool = False) -> Encoder:
    """Build encoder `name` (one of ENCODER_NAMES).

    weights: "none" (random init, logs a warning), "hub" (the library's pretrained weights: timm / torchvision; an
        actionable EncoderError when offline), "auto" (hub, else a warning and random init), or a path to a .pth/.pt
        or .safetensors file in one of the encoder's accepted layouts (see EncoderSpec.weights_help).
    group_norm: ResNets only; swap every BatchNorm2d for GroupNorm(channels // 16) after loading, keeping the affine
        weight/bias (as diffusion policy does; BatchNorm statistics are lost).
    Offline: HF_HUB_OFFLINE=1 makes "hub"/"auto" use cached files only (torchvision's cache too), never the network.
    """
    spec = encoder_spec(name)
    if group_norm and spec.timm_model is not None:
        raise EncoderError(f"group_norm=True applies to ResNet encoders only, not {name!r} (a ViT has no BatchNorm)")
    mode = "none" if weights is None else os.fspath(weights)

    if mode == "auto":
        try:
            return build_encoder(name, weights="hub", group_norm=group_norm)
        except EncoderError as err:
            logger.warning("Encoder %r: pretrained weights unavailable, falling back to random init. %s", name, err)
            mode = "none"

    if mode == "none":
        logger.warning(
            "Encoder %r has no pretrained weights (weights='none'): it is randomly initialised, so results will not "
            "reflect the paper. Pass weights='hub' (online) or weights=PATH to a checkpoint file.",
            name,
        )
        backbone, source, pretrained = _new_backbone(spec), "random", False
    elif mode == "hub":
        backbone, source = _hub_backbone(spec, group_norm=group_norm)
        pretrained = True
    else:
        path = Path(mode).expanduser()
        if not path.is_file():
            raise EncoderError(
                f"weights file for {name!r} not found: {path}. Pass weights='none' | 'hub' | 'auto' or the path of "
                f"an existing .pth/.pt/.safetensors file. {spec.weights_help}"
            )
        backbone = _load_state(
            _new_backbone(spec), spec, _read_state_dict(path), origin=str(path), group_norm=group_norm
        )
        source, pretrained = f"file:{path.resolve()}#sha256={_sha256(path)[:16]}", True
        made = kit_pretraining(path)
        if made is not None:
            source += f" ({describe_pretraining(made)})"

    if group_norm:
        _batchnorm_to_groupnorm(backbone)
    return Encoder(spec, backbone, weights_source=source, pretrained=pretrained)


def _new_backbone(spec: EncoderSpec) -> nn.Module:
    """Randomly initialised backbone: images normalised (B, 3, H, W) -> (B, out_dim)."""
    if spec.timm_model is not None:
        return timm.create_model(spec.timm_model, pretrained=False, **dict(spec.timm_kwargs))
    resnet = torchvision.models.resnet18(weights=None)
    resnet.fc = nn.Identity()
    return resnet


# ---------------------------------------------------------------------------------------------------------------- hub


def _hub_backbone(spec: EncoderSpec, *, group_norm: bool) -> tuple[nn.Module, str]:
    if spec.key_prefix is not None:  # R3M
        raise EncoderError(f"weights='hub' is not available for {spec.name!r}. {spec.weights_help}")
    if spec.timm_model is not None:
        return _timm_hub_backbone(spec)
    url = _TORCHVISION_WEIGHTS.url
    # torchvision's own cache: a file there loads without the network.
    cached = Path(torch.hub.get_dir()) / "checkpoints" / Path(urlparse(url).path).name
    if not cached.is_file():
        _require_network(spec, url)
    try:
        state = _TORCHVISION_WEIGHTS.get_state_dict(progress=False, check_hash=True, weights_only=True)
    except Exception as err:
        raise EncoderError(f"could not get {spec.name!r} weights from {url}: {err}. {spec.weights_help}") from err
    backbone = _load_state(_new_backbone(spec), spec, state, origin=url, group_norm=group_norm)
    return backbone, f"hub:torchvision/{_TORCHVISION_WEIGHTS}"


def _timm_hub_backbone(spec: EncoderSpec) -> tuple[nn.Module, str]:
    hub_id = f"timm/{spec.timm_model}.{spec.timm_tag}"
    cache_dir = _hf_cache_dir()
    cached = _hf_cached_file(hub_id, cache_dir)
    if cached is None:
        _require_network(spec, f"{os.environ.get('HF_ENDPOINT', 'https://huggingface.co')}/{hub_id}")
    try:
        backbone = timm.create_model(
            f"{spec.timm_model}.{spec.timm_tag}",
            pretrained=True,
            cache_dir=cache_dir,
            # A cached file is loaded directly, so huggingface_hub never touches the network for it.
            pretrained_cfg_overlay={"file": cached} if cached else None,
            **dict(spec.timm_kwargs),
        )
    except Exception as err:
        raise EncoderError(f"could not get {spec.name!r} weights from {hub_id}: {err}. {spec.weights_help}") from err
    return backbone, f"hub:{hub_id}"


def _hf_cache_dir() -> str:
    """huggingface_hub's cache folder, read from the environment now (its constants are frozen at import)."""
    if os.environ.get("HF_HUB_CACHE"):
        return os.environ["HF_HUB_CACHE"]
    cache_home = os.environ.get("XDG_CACHE_HOME", os.path.join("~", ".cache"))
    return os.path.join(os.path.expanduser(os.environ.get("HF_HOME", os.path.join(cache_home, "huggingface"))), "hub")


def _hf_cached_file(hub_id: str, cache_dir: str) -> str | None:
    from huggingface_hub import try_to_load_from_cache

    for filename in ("model.safetensors", "pytorch_model.bin"):
        found = try_to_load_from_cache(hub_id, filename, cache_dir=cache_dir)
        if isinstance(found, str):
            return found
    return None


def _offline() -> bool:
    return os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in ("1", "true", "yes", "on")


def _require_network(spec: EncoderSpec, url: str) -> None:
    """Fail fast, before a download that could wait on an unreachable network (urllib has no default timeout)."""
    if _offline():
        raise EncoderError(
            f"weights='hub' for {spec.name!r} needs {url}, but HF_HUB_OFFLINE is set and no cached copy was found. "
            f"{spec.weights_help}"
        )
    parsed = urlparse(url)
    if any(os.environ.get(v) for v in ("HTTPS_PROXY", "https_proxy", "ALL_PROXY", "all_proxy")):
        return  # behind a proxy a direct probe says nothing: let the library try
    try:
        socket.create_connection((parsed.hostname, parsed.port or 443), timeout=_NETWORK_PROBE_TIMEOUT_S).close()
    except OSError as err:
        raise EncoderError(
            f"weights='hub' for {spec.name!r} needs {url}, but {parsed.hostname} cannot be reached ({err}). "
            f"{spec.weights_help}"
        ) from err


# ------------------------------------------------------------------------------------------------------- local files


def _read_state_dict(path: Path) -> dict[str, Tensor]:
    """A checkpoint file -> flat {key: tensor}; never unpickles Python objects."""
    try:
        if path.suffix == ".safetensors":
            obj: Any = safetensors.torch.load_file(str(path), device="cpu")
        else:
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise EncoderError(
            f"could not read weights file {path}: {err}. The kit reads .safetensors and tensor-only torch files "
            "(torch.load weights_only=True), never pickled objects or TorchScript. If you trust the file, convert "
            "it once, on a machine you trust, with the library that wrote it: take its state dict and save it with "
            "safetensors.torch.save_file(state_dict, PATH), then pass that file"
        ) from err
    # Unwrap training-checkpoint containers (R3M: {"r3m": ...}; many trainers: {"state_dict"|"model": ...}).
    for key in ("r3m", "state_dict", "model"):
        if isinstance(obj, Mapping) and isinstance(obj.get(key), Mapping):
            obj = obj[key]
    if not isinstance(obj, Mapping):
        raise EncoderError(f"weights file {path} holds a {type(obj).__name__}, not a state dict of tensors")
    state = {k: v for k, v in obj.items() if isinstance(v, Tensor)}
    if not state:
        raise EncoderError(f"weights file {path} contains no tensors")
    return state


def kit_pretraining(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The provenance `fame-train pretrain-encoder` wrote into a weights file's header; None for any other file."""
    if Path(path).suffix != ".safetensors":
        return None
    try:
        with safetensors.safe_open(str(path), "pt") as f:
            meta = f.metadata() or {}
        value = json.loads(meta[PRETRAIN_METADATA_KEY]) if PRETRAIN_METADATA_KEY in meta else None
    except (OSError, ValueError, safetensors.SafetensorError):
        return None  # an unreadable header: _read_state_dict says why
    return value if isinstance(value, dict) else None


def describe_pretraining(provenance: dict[str, Any]) -> str:
    """A kit-pretrained file's provenance in one line a table can print: objective, data and seed."""
    varied = provenance.get("varied_factors") or []
    scene = f"scenes varying {'+'.join(varied)}" if varied else "the standard scene"
    return (
        f"kit-pretrained: {provenance.get('objective')}, {provenance.get('episodes')} episodes of {scene}, data "
        f"{str(provenance.get('data_hash', ''))[:8]}, seed {provenance.get('seed')}"
    )


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _load_state(
    backbone: nn.Module, spec: EncoderSpec, state: Mapping[str, Tensor], *, origin: str, group_norm: bool
) -> nn.Module:
    """Convert `state` to the backbone's layout, check it fits exactly, load it. Returns the backbone."""
    state = dict(state)
    if state and all(k.startswith("module.") for k in state):  # saved from DataParallel
        state = {k.removeprefix("module."): v for k, v in state.items()}
    if spec.timm_model is not None:
        # timm's converter: official DINOv2 (drops mask_token), OpenAI/open_clip CLIP, pos-embed resampling.
        try:
            state = _vit_checkpoint_filter(state, backbone)
        except Exception as err:
            raise EncoderError(
                f"weights from {origin} cannot be converted to encoder {spec.name!r}: {err}. {spec.weights_help}"
            ) from err
    else:
        if spec.key_prefix is not None and any(k.startswith(spec.key_prefix) for k in state):
            state = {k.removeprefix(spec.key_prefix): v for k, v in state.items() if k.startswith(spec.key_prefix)}
        state = {k: v for k, v in state.items() if not k.startswith("fc.")}  # classifier; our fc is Identity
        saved_with_groupnorm = not any(k.endswith("running_mean") for k in state)
        if group_norm and saved_with_groupnorm:
            _batchnorm_to_groupnorm(backbone)  # a file saved after the swap (e.g. a trained student)
        elif saved_with_groupnorm and any(k.startswith("bn1.") for k in state):
            raise EncoderError(
                f"weights from {origin} are a GroupNorm {spec.name} (no BatchNorm statistics), but the encoder was "
                "asked for with BatchNorm: build it with group_norm=True (--group-norm; a ResNet-DP and the student "
                "use it), or pretrain a BatchNorm encoder for it"
            )
    _check_fit(backbone, spec, state, origin)
    backbone.load_state_dict(state, strict=False)  # strict checked above; tolerates missing num_batches_tracked
    return backbone


def _check_fit(backbone: nn.Module, spec: EncoderSpec, state: Mapping[str, Tensor], origin: str) -> None:
    expected = backbone.state_dict()
    # Old torchvision files predate BatchNorm's num_batches_tracked; its default is fine.
    missing = [k for k in expected if k not in state and not k.endswith("num_batches_tracked")]
    unexpected = [k for k in state if k not in expected]
    mismatched = [
        f"{k} (file {tuple(state[k].shape)}, model {tuple(expected[k].shape)})"
        for k in state
        if k in expected and state[k].shape != expected[k].shape
    ]
    if not (missing or unexpected or mismatched):
        return
    problems = [
        f"{label}: {', '.join(keys[:5])}" + (f" (+{len(keys) - 5} more)" if len(keys) > 5 else "")
        for label, keys in (("missing keys", missing), ("unexpected keys", unexpected), ("shape mismatch", mismatched))
        if keys
    ]
    raise EncoderError(
        f"weights from {origin} do not fit encoder {spec.name!r}: {'; '.join(problems)}. "
        f"Is it a checkpoint of {spec.name}? {spec.weights_help}"
    )


def _batchnorm_to_groupnorm(module: nn.Module) -> None:
    """Replace every BatchNorm2d in `module` (in place) by GroupNorm(C // 16 groups, C), keeping weight and bias."""
    for child_name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            norm = nn.GroupNorm(child.num_features // 16, child.num_features, eps=child.eps, affine=child.affine)
            if child.affine:
                with torch.no_grad():
                    norm.weight.copy_(child.weight)
                    norm.bias.copy_(child.bias)
            setattr(module, child_name, norm)
        else:
            _batchnorm_to_groupnorm(child)
