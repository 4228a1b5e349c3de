"""Tests of the encoders: every name builds, third-party checkpoint layouts load exactly, bad weights are refused."""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import pytest
import safetensors.torch
import torch
import torch.nn.functional as F
import torchvision
from timm.layers import resample_abs_pos_embed
from torch import nn

from fame.errors import EncoderError
from fame.models import encoders
from fame.models.encoders import ENCODER_NAMES, Encoder, build_encoder

B, H, W = 2, 28, 28
IMAGENET_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
IMAGENET_STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
LOGGER = "fame.models.encoders"
DINOV2_BLOCK_KEYS = (
    "norm1.weight", "norm1.bias", "attn.qkv.weight", "attn.qkv.bias", "attn.proj.weight", "attn.proj.bias",
    "ls1.gamma", "norm2.weight", "norm2.bias", "mlp.fc1.weight", "mlp.fc1.bias", "mlp.fc2.weight", "mlp.fc2.bias",
    "ls2.gamma",
)  # fmt: skip


@pytest.fixture
def images() -> torch.Tensor:
    return torch.rand(B, 3, H, W, generator=torch.Generator().manual_seed(0))


@pytest.fixture
def offline(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """No network and empty caches: HF_HUB_OFFLINE plus private torch / HF cache folders."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf" / "hub"))
    return tmp_path


def imagenet_normalise(x: torch.Tensor) -> torch.Tensor:
    return (x - IMAGENET_MEAN) / IMAGENET_STD


def official_dinov2_state(encoder: Encoder, depth: int = 12) -> dict[str, torch.Tensor]:
    """The facebookresearch/dinov2 `*_pretrain.pth` key layout, filled with `encoder`'s weights (+ a mask_token)."""
    timm_state = encoder.backbone.state_dict()
    keys = ["cls_token", "pos_embed", "patch_embed.proj.weight", "patch_embed.proj.bias", "norm.weight", "norm.bias"]
    keys += [f"blocks.{i}.{k}" for i in range(depth) for k in DINOV2_BLOCK_KEYS]
    assert set(keys) == set(timm_state), "timm's DINOv2 layout changed: update the official-layout mapping"
    state = {k: timm_state[k].clone() for k in keys}
    state["mask_token"] = torch.randn(1, encoder.out_dim)
    return state


def image_sensitive_dinov2() -> Encoder:
    """A random dinov2_vits14 whose features depend on the image: timm inits LayerScale to 1e-5, which makes a random
    ViT's CLS token nearly constant and would hide a wrong normalisation or a weight not loaded."""
    encoder = build_encoder("dinov2_vits14").eval()
    with torch.no_grad():
        for name, param in encoder.backbone.named_parameters():
            if name.endswith(".gamma"):
                param.uniform_(0.5, 1.5)
    return encoder


def perturbed_resnet18() -> nn.Module:
    """A random torchvision resnet18 whose BatchNorm statistics are not the defaults (so loading them matters)."""
    resnet = torchvision.models.resnet18(weights=None)
    for module in resnet.modules():
        if isinstance(module, nn.BatchNorm2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            nn.init.uniform_(module.weight, 0.5, 1.5)
            nn.init.uniform_(module.bias, -0.2, 0.2)
    return resnet.eval()


def sha256_16(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


# ------------------------------------------------------------------------------------------------------ random init


@pytest.mark.parametrize("name", ENCODER_NAMES)
def test_every_name_builds_random_with_a_warning(name, images, caplog):
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        encoder = build_encoder(name, weights="none")
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(name in m and "no pretrained weights" in m and "paper" in m for m in warnings), warnings
    assert encoder.name == name
    assert encoder.weights_source == "random"
    assert encoder.pretrained is False
    with torch.no_grad():
        features = encoder.eval()(images)
    assert features.shape == (B, encoder.out_dim)
    assert torch.isfinite(features).all()


def test_out_dims_and_no_state_for_normalisation():
    encoder = build_encoder("dinov2_vits14")
    assert encoder.out_dim == 384
    assert not any(k in ("mean", "std") for k in encoder.state_dict()), "normalisation constants are not weights"
    assert {build_encoder(n).out_dim for n in ("resnet18", "r3m_resnet18")} == {512}


def test_inputs_are_resized_to_what_the_backbone_takes(images):
    vit = build_encoder("dinov2_vits14")
    assert vit.backbone_size(28, 28) == (28, 28)
    assert vit.backbone_size(30, 20) == (28, 14)  # nearest multiple of 14
    assert vit.backbone_size(50, 5) == (56, 14)  # never below one patch
    clip = Encoder(encoders.encoder_spec("clip_vitb32"), nn.Identity(), weights_source="random", pretrained=False)
    assert clip.backbone_size(32, 48) == (224, 224)  # without building CLIP a second time
    assert build_encoder("resnet18").backbone_size(30, 41) == (30, 41)
    with torch.no_grad():
        assert vit(torch.rand(B, 3, 30, 44)).shape == (B, 384)


def test_bad_images_are_refused():
    encoder = build_encoder("resnet18")
    with pytest.raises(EncoderError, match="divide by 255"):
        encoder(torch.zeros(B, 3, H, W, dtype=torch.uint8))
    with pytest.raises(EncoderError, match=r"\(B, 3, H, W\)"):
        encoder(torch.zeros(B, H, W, 3))


def test_freeze_keeps_eval_mode_under_a_parent():
    encoder = build_encoder("resnet18").freeze()
    parent = nn.Sequential(encoder, nn.Linear(512, 4)).train()
    assert not encoder.training and not encoder.backbone.training
    assert parent[1].training
    assert not any(p.requires_grad for p in encoder.parameters())


# ---------------------------------------------------------------------------------------------------------- DINOv2


def test_official_dinov2_checkpoint_loads_exactly(tmp_path, images):
    source = image_sensitive_dinov2()
    state = official_dinov2_state(source)
    assert state["pos_embed"].shape == (1, 1 + 37 * 37, 384)
    path = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(state, path)

    loaded = build_encoder("dinov2_vits14", weights=str(path)).eval()  # strict: any missing/unexpected key raises
    assert loaded.pretrained is True
    assert loaded.weights_source.startswith("file:")
    assert loaded.weights_source == f"file:{path.resolve()}#sha256={sha256_16(path)}"
    with torch.no_grad():
        expected = source.backbone(imagenet_normalise(images))  # CLS token after the final norm, ImageNet mean/std
        torch.testing.assert_close(loaded(images), expected, atol=1e-5, rtol=0)
        shifted = source.backbone(imagenet_normalise(images) + 0.02)  # a small normalisation error must show
    assert (shifted - expected).abs().max() > 1e-3, "features must depend on the input, or the test proves nothing"


def test_dinov2_pos_embed_of_another_grid_is_resampled(tmp_path, images):
    source = build_encoder("dinov2_vits14")
    state = official_dinov2_state(source)
    state["pos_embed"] = resample_abs_pos_embed(state["pos_embed"], new_size=(16, 16), num_prefix_tokens=1)
    path = tmp_path / "dinov2_224.safetensors"
    safetensors.torch.save_file(state, str(path))
    loaded = build_encoder("dinov2_vits14", weights=path)
    assert loaded.backbone.pos_embed.shape == (1, 1 + 37 * 37, 384)
    with torch.no_grad():
        assert loaded(images).shape == (B, 384)


def test_dinov2_checkpoint_with_a_wrong_key_is_refused(tmp_path):
    state = official_dinov2_state(build_encoder("dinov2_vits14"))
    state["blocks.3.attn.qkvz.weight"] = state.pop("blocks.3.attn.qkv.weight")
    path = tmp_path / "renamed.pth"
    torch.save(state, path)
    with pytest.raises(EncoderError) as err:
        build_encoder("dinov2_vits14", weights=path)
    message = str(err.value)
    assert "missing keys: blocks.3.attn.qkv.weight" in message
    assert "unexpected keys: blocks.3.attn.qkvz.weight" in message
    assert "weights=PATH" in message  # says where a correct file comes from


def test_checkpoint_of_another_architecture_is_refused(tmp_path):
    vitb_like = official_dinov2_state(build_encoder("dinov2_vits14"))
    vitb_like["norm.weight"] = torch.ones(768)
    path = tmp_path / "wrong_width.safetensors"
    safetensors.torch.save_file(vitb_like, str(path))
    with pytest.raises(EncoderError, match=r"shape mismatch: norm\.weight \(file \(768,\), model \(384,\)\)"):
        build_encoder("dinov2_vits14", weights=path)


def test_unknown_name_missing_file_and_pickles_are_refused(tmp_path):
    with pytest.raises(EncoderError, match=r"unknown encoder 'dinov3'.*dinov2_vits14, dinov2_vitb14, resnet18"):
        build_encoder("dinov3")
    with pytest.raises(EncoderError, match="not found"):
        build_encoder("resnet18", weights=tmp_path / "nope.pth")
    pickled = tmp_path / "module.pth"
    torch.save(nn.Linear(2, 2), pickled)  # a whole pickled module, not a state dict
    with pytest.raises(EncoderError, match="weights_only=True"):
        build_encoder("resnet18", weights=pickled)
    with pytest.raises(EncoderError, match="group_norm=True applies to ResNet encoders only"):
        build_encoder("dinov2_vits14", group_norm=True)


# ---------------------------------------------------------------------------------------------------------- ResNet


@pytest.mark.parametrize("suffix", [".pth", ".safetensors"])
def test_torchvision_resnet18_file_round_trip(tmp_path, images, suffix):
    source = perturbed_resnet18()
    path = tmp_path / f"resnet18{suffix}"
    state = source.state_dict()  # includes the ImageNet classifier fc.*, which the encoder ignores
    if suffix == ".pth":
        torch.save(state, path)
    else:
        safetensors.torch.save_file(state, str(path))
    loaded = build_encoder("resnet18", weights=path).eval()
    assert loaded.pretrained and loaded.weights_source.startswith("file:")
    source.fc = nn.Identity()
    with torch.no_grad():
        torch.testing.assert_close(loaded(images), source(imagenet_normalise(images)), atol=1e-5, rtol=0)


def test_resnet18_missing_key_is_refused(tmp_path):
    state = perturbed_resnet18().state_dict()
    del state["layer2.0.conv1.weight"]
    path = tmp_path / "broken.pth"
    torch.save(state, path)
    with pytest.raises(EncoderError, match=r"missing keys: layer2\.0\.conv1\.weight"):
        build_encoder("resnet18", weights=path)


def test_group_norm_replaces_every_batchnorm_and_keeps_affine(tmp_path, images):
    source = perturbed_resnet18()
    path = tmp_path / "resnet18.pth"
    torch.save(source.state_dict(), path)
    encoder = build_encoder("resnet18", weights=path, group_norm=True)
    modules = list(encoder.modules())
    assert not any(isinstance(m, nn.BatchNorm2d) for m in modules)
    norms = [m for m in modules if isinstance(m, nn.GroupNorm)]
    assert len(norms) == 20  # resnet18: stem + 2 per basic block + 3 downsamples
    assert encoder.backbone.bn1.num_groups == 64 // 16 and encoder.backbone.layer4[0].bn1.num_groups == 512 // 16
    torch.testing.assert_close(encoder.backbone.layer3[1].bn2.weight, source.layer3[1].bn2.weight)
    torch.testing.assert_close(encoder.backbone.bn1.bias, source.bn1.bias)

    # A group-norm encoder's own weights (e.g. a trained student) load back as they are.
    student = tmp_path / "student.safetensors"
    safetensors.torch.save_file(encoder.backbone.state_dict(), str(student))
    reloaded = build_encoder("resnet18", weights=student, group_norm=True)
    with torch.no_grad():
        torch.testing.assert_close(reloaded(images), encoder(images), atol=1e-5, rtol=0)
    assert build_encoder("r3m_resnet18", group_norm=True).backbone.bn1.num_groups == 4


def test_r3m_checkpoint_layout_loads(tmp_path, images):
    source = perturbed_resnet18()
    source.fc = nn.Identity()  # R3M's convnet has no classifier
    state = {f"module.convnet.{k}": v for k, v in source.state_dict().items()}
    state["module.lang_enc.x"] = torch.randn(3)
    state["module.lang_rew.pred.0.weight"] = torch.randn(4, 2)
    path = tmp_path / "model.pt"
    torch.save({"r3m": state}, path)  # R3M's model.pt wraps its DataParallel state dict under "r3m"
    loaded = build_encoder("r3m_resnet18", weights=path).eval()
    assert loaded.pretrained
    with torch.no_grad():
        # R3M: pixels in [0, 255], / 255, ImageNet mean/std -- on [0, 1] inputs that is ImageNet normalisation.
        expected = source(imagenet_normalise((images * 255.0) / 255.0))
        torch.testing.assert_close(loaded(images), expected, atol=1e-5, rtol=0)


# ------------------------------------------------------------------------------------------------------------- hub


@pytest.mark.parametrize("name", ENCODER_NAMES)
def test_hub_offline_raises_an_actionable_error(name, offline):
    with pytest.raises(EncoderError) as err:
        build_encoder(name, weights="hub")
    message = str(err.value)
    assert "weights=PATH" in message and "https://" in message
    if name == "r3m_resnet18":
        assert "drive.google.com" in message
    else:
        assert "HF_HUB_OFFLINE" in message


def test_hub_fails_fast_when_the_network_is_unreachable(monkeypatch, offline):
    monkeypatch.delenv("HF_HUB_OFFLINE")
    for var in ("HTTPS_PROXY", "https_proxy", "ALL_PROXY", "all_proxy"):
        monkeypatch.delenv(var, raising=False)

    def unreachable(*args, **kwargs):
        raise OSError("network is unreachable")

    monkeypatch.setattr(encoders.socket, "create_connection", unreachable)
    with pytest.raises(EncoderError, match=r"download\.pytorch\.org cannot be reached"):
        build_encoder("resnet18", weights="hub")
    with pytest.raises(EncoderError, match=r"huggingface\.co cannot be reached"):
        build_encoder("dinov2_vits14", weights="hub")


def test_auto_falls_back_to_random_with_a_warning(offline, caplog):
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        encoder = build_encoder("dinov2_vits14", weights="auto")
    assert encoder.weights_source == "random" and not encoder.pretrained
    assert any("falling back to random init" in r.getMessage() for r in caplog.records)


def test_hub_loads_cached_files_without_network(offline, images):
    """Offline with a filled cache: torchvision's checkpoints folder and the HF hub cache (what timm downloads to)."""
    source = perturbed_resnet18()
    checkpoints = offline / "torch" / "hub" / "checkpoints"
    checkpoints.mkdir(parents=True)
    torch.save(source.state_dict(), checkpoints / "resnet18-f37072fd.pth")
    resnet = build_encoder("resnet18", weights="hub").eval()
    assert resnet.weights_source == "hub:torchvision/ResNet18_Weights.IMAGENET1K_V1" and resnet.pretrained
    source.fc = nn.Identity()
    with torch.no_grad():
        torch.testing.assert_close(resnet(images), source(imagenet_normalise(images)), atol=1e-5, rtol=0)

    vit_source = image_sensitive_dinov2()
    repo = offline / "hf" / "hub" / "models--timm--vit_small_patch14_dinov2.lvd142m"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text("0" * 40)
    (repo / "snapshots" / ("0" * 40)).mkdir(parents=True)
    safetensors.torch.save_file(
        vit_source.backbone.state_dict(), str(repo / "snapshots" / ("0" * 40) / "model.safetensors")
    )
    vit = build_encoder("dinov2_vits14", weights="hub").eval()
    assert vit.weights_source == "hub:timm/vit_small_patch14_dinov2.lvd142m"
    with torch.no_grad():
        torch.testing.assert_close(vit(images), vit_source(images), atol=1e-5, rtol=0)


def test_resize_matches_explicit_bilinear(images):
    encoder = image_sensitive_dinov2()
    big = torch.rand(B, 3, 31, 31)
    with torch.no_grad():
        explicit = F.interpolate(big, size=(28, 28), mode="bilinear", align_corners=False, antialias=True)
        torch.testing.assert_close(encoder(big), encoder(explicit), atol=1e-5, rtol=0)
