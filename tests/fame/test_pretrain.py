"""Encoder pretraining on rendered mock scenes: it trains and resumes bit for bit, its weights load into the encoders
they fit (with their provenance) and are refused where they do not, the probe scores held-out layouts, and the
feature norm lets the state objective leave the targets' mean. Whether pretrained features locate workpieces better
than random ones is measured by benchmarks/pretrain.py, not here: no pretraining of test size showed a probe margin
(measured at 24x32 and 48x64 on 128-512 rendered layouts, 5-40 epochs, with and without the feature norm: within a
few tenths of a centimetre of random features in the standard scene, worse under a moved camera or light); 40
episodes and 8 epochs (2 min here) are the smallest run measured with one."""

import numpy as np
import pytest
import torch

from fame.data.dataset import EpisodeArrays
from fame.errors import ConfigError, EncoderError
from fame.models.encoders import build_encoder, kit_pretraining
from fame.models.policy import DiffusionPolicy, PolicyConfig
from fame.pretrain import PretrainConfig, PretrainModel, augment, nt_xent, pretrain_encoder
from fame.probe import linear_probe, probe_targets
from fame.train import TrainConfig

SIZE = (24, 32)  # (H, W)


def _layouts(n: int, seed: int) -> EpisodeArrays:
    """n frames of the mock's scene camera, each a fresh layout of the standard scene, with its privileged state
    (one one-frame episode each, as the recorder would name their state)."""
    from deploy.robot import MockConfig, MockRobot
    from deploy.task import STATE_NAMES, STATE_SOURCE, PickPlaceTask

    images, states, proprio = [], [], []
    with MockRobot(MockConfig(realtime=False)) as robot:
        task = PickPlaceTask(robot)
        for i in range(n):
            task.reset(seed * 10_000 + i)
            images.append(robot.render("realsense", SIZE[1], SIZE[0]))
            states.append(task.state_vector())
            proprio.append(robot.read_state().proprio(1.0))
    meta = [{"factors": {}, "extra": {"state": {"source": STATE_SOURCE, "names": list(STATE_NAMES)}}}] * n
    return EpisodeArrays(images=np.stack(images), proprio=np.stack(proprio).astype(np.float32),
                         actions=np.zeros((n, 4), np.float32), episode_ends=np.arange(1, n + 1), meta=meta,
                         states=np.stack(states).astype(np.float32), state_source=STATE_SOURCE)  # fmt: skip


@pytest.fixture(scope="module")
def layouts():
    return {"train": _layouts(48, seed=1), "test": _layouts(16, seed=2)}


def _cfg(objective="state", epochs=12, batch_size=32, **kw) -> PretrainConfig:
    train = TrainConfig(epochs=epochs, batch_size=batch_size, lr=1e-3, lr_warmup_steps=5, checkpoint_every=100,
                        progress=False, **kw)  # fmt: skip
    return PretrainConfig(objective=objective, image_size=SIZE, stride=1, train=train)


def _pretrain_on(data: EpisodeArrays, out, cfg: PretrainConfig, monkeypatch):
    """pretrain_encoder on in-memory frames (the folder reader is the dataset module's, tested there)."""
    monkeypatch.setattr(EpisodeArrays, "load", classmethod(lambda cls, folders, image_size=None, recover=False: data))
    return pretrain_encoder("rendered", out, cfg)


@pytest.fixture(scope="module")
def pretrained(layouts, tmp_path_factory):
    mp = pytest.MonkeyPatch()
    try:
        return _pretrain_on(layouts["train"], tmp_path_factory.mktemp("pre") / "state", _cfg(epochs=1), mp)
    finally:
        mp.undo()


def test_the_probe_names_its_targets_and_scores_held_out_layouts(layouts):
    names, y = probe_targets(layouts["train"])
    assert names == ["workpiece0_x", "workpiece0_y", "workpiece1_x", "workpiece1_y"] and y.shape == (48, 4)
    torch.manual_seed(0)
    enc = build_encoder("resnet18", weights="none", group_norm=True)
    (score,), ridge = linear_probe(enc, layouts["train"], {"held-out layouts": layouts["test"]})
    assert score.frames == 16 and score.name == "held-out layouts" and ridge in (1e-4, 1e-3, 1e-2, 1e-1, 1.0)
    # The same frames as training and test set: a ridge this small fits them almost exactly.
    (same,), _ = linear_probe(enc, layouts["train"], {"seen": layouts["train"]}, ridge=1e-4)
    assert same.rmse_cm < 0.5 * score.rmse_cm and same.r2 > 0.9


def test_the_weights_load_where_they_fit_with_their_provenance_and_are_refused_elsewhere(pretrained):
    path = pretrained.weights
    made = kit_pretraining(path)
    assert made["objective"] == "state" and made["frames"] == 48 and made["varied_factors"] == []
    assert made["feature_norm"] is True  # the default, recorded with the weights
    for name in ("resnet18", "r3m_resnet18"):  # one torchvision layout
        enc = build_encoder(name, weights=path, group_norm=True)
        assert enc.pretrained and "kit-pretrained: state, 48 episodes of the standard scene" in enc.weights_source
    policy = DiffusionPolicy(PolicyConfig(encoder="resnet18", encoder_weights=str(path), group_norm=True,
                                          image_size=SIZE, down_dims=(16, 32), camera="realsense"))  # fmt: skip
    assert "kit-pretrained: state" in policy.config.encoder_weights_source  # so every checkpoint on it says so
    with pytest.raises(EncoderError, match=r"GroupNorm resnet18 .* group_norm=True"):
        build_encoder("resnet18", weights=path)  # a BatchNorm encoder
    with pytest.raises(EncoderError, match="do not fit encoder 'dinov2_vits14'"):
        build_encoder("dinov2_vits14", weights=path)


def test_an_interrupted_pretraining_resumes_to_the_uninterrupted_result(layouts, tmp_path, monkeypatch):
    data = layouts["train"]
    cfg = _cfg("both", epochs=3, batch_size=16)
    ref = _pretrain_on(data, tmp_path / "ref", cfg, monkeypatch)
    real = PretrainModel.forward
    calls = {"n": 0}

    def interrupt(self, batch):
        calls["n"] += 1
        if calls["n"] == 5:  # the second batch of the second epoch (three batches an epoch)
            raise KeyboardInterrupt
        return real(self, batch)

    monkeypatch.setattr(PretrainModel, "forward", interrupt)
    with pytest.raises(KeyboardInterrupt):
        _pretrain_on(data, tmp_path / "run", cfg, monkeypatch)
    monkeypatch.setattr(PretrainModel, "forward", real)
    resumed = _pretrain_on(data, tmp_path / "run", cfg, monkeypatch)
    assert resumed.train.step_losses == ref.train.step_losses
    a = build_encoder("resnet18", weights=ref.weights, group_norm=True).state_dict()
    b = build_encoder("resnet18", weights=resumed.weights, group_norm=True).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_too_few_frames_for_the_feature_norms_batches_are_refused(layouts, tmp_path, monkeypatch):
    cfg = PretrainConfig(image_size=SIZE, stride=20, train=_cfg().train)  # 48 frames: 3 kept
    with pytest.raises(ConfigError, match=r"3 frames left after the stride of 20: .* --no-feature-norm"):
        _pretrain_on(layouts["train"], tmp_path / "few", cfg, monkeypatch)


def test_augmentation_and_the_contrastive_loss():
    x = torch.rand(4, 3, SIZE[0], SIZE[1])
    torch.testing.assert_close(augment(x, 1.0, 0.0), x, atol=1e-5, rtol=0)  # no crop, no jitter: the frames
    y = augment(x, 0.75, 0.2)
    assert y.shape == x.shape and 0.0 <= float(y.min()) and float(y.max()) <= 1.0 and not torch.allclose(x, y)
    z = torch.randn(8, 16)
    assert float(nt_xent(z, z, 0.1)) < float(nt_xent(z, torch.randn(8, 16), 0.1))  # agreeing views: lower loss
    with pytest.raises(ConfigError, match="unknown pretraining objective"):
        PretrainConfig(objective="byol")
    with pytest.raises(ConfigError, match="ResNet-18"):
        PretrainConfig(encoder="dinov2_vits14")


def test_a_policy_crop_is_random_while_the_encoder_trains_and_centred_otherwise():
    cfg = PolicyConfig(encoder="resnet18", encoder_weights="none", group_norm=True, image_size=(8, 8), crop=0.75,
                       down_dims=(16, 32), train_encoder=True)  # fmt: skip
    policy = DiffusionPolicy(cfg)
    frames = torch.arange(2 * 3 * 64, dtype=torch.float32).view(2, 3, 8, 8)
    policy.eval()
    assert torch.equal(policy.crop(frames), frames[:, :, 1:7, 1:7])
    policy.train()
    torch.manual_seed(0)
    crops = [policy.crop(frames) for _ in range(8)]
    assert all(c.shape == (2, 3, 6, 6) for c in crops) and any(not torch.equal(c, crops[0]) for c in crops)
    for c in crops:  # each is a window of its own frame
        top, left = int(c[0, 0, 0, 0]) // 8, int(c[0, 0, 0, 0]) % 8
        assert torch.equal(c[0], frames[0, :, top : top + 6, left : left + 6])
    with pytest.raises(ConfigError, match="crop"):
        PolicyConfig(crop=0.2, train_encoder=True)
    with pytest.raises(ConfigError, match="frozen encoder's features are cached from whole frames"):
        PolicyConfig(crop=0.875)


def test_pretrain_and_probe_from_the_command_line(twin_chain, tmp_path, capsys):
    from fame.cli import main

    out, demos = tmp_path / "enc", str(twin_chain.demos)
    size = ["--image-size", str(SIZE[0]), str(SIZE[1])]
    args = ["pretrain-encoder", "--data", demos, "--out", str(out), "--objective", "both", "--epochs", "1",
            "--batch-size", "16", "--stride", "4", "--no-feature-norm", *size]  # fmt: skip
    assert main(args) == 0
    assert kit_pretraining(out / "encoder.safetensors")["feature_norm"] is False
    assert f"--weights {out / 'encoder.safetensors'}" in capsys.readouterr().out
    assert main(["probe-encoder", "--weights", "none", f"both={out / 'encoder.safetensors'}", "--train", demos,
                 "--test", f"standard={demos}", "--json", str(tmp_path / "probe.json"), *size]) == 0  # fmt: skip
    table = capsys.readouterr().out
    assert "| random |" in table and "| both |" in table and "kit-pretrained: both, 2 episodes" in table
    assert main(["probe-encoder", "--weights", "none", "--train", demos, "--test", demos, *size]) == 2
    assert "--test takes NAME=DIR" in capsys.readouterr().err


def test_the_feature_norm_lets_the_state_objective_leave_the_mean_where_plain_heads_stay(layouts):
    # A random GroupNorm ResNet-18's pooled features barely differ between frames of one scene; plain heads learn the
    # targets' mean and the features collapse (measured on these 24 frames after 25 steps: 0.4445, the mean's 0.4443;
    # 0.478 still after 150 steps on 64). With the BatchNorm before the heads the same 25 steps reach 0.034.
    from fame.pretrain import state_targets

    target, _, _ = state_targets(layouts["train"])
    target = target[:24]
    batch = {"image": torch.from_numpy(layouts["train"].images[:24]).permute(0, 3, 1, 2).contiguous(),
             "target": torch.from_numpy(target)}  # fmt: skip
    losses = {}
    for norm in (False, True):
        torch.manual_seed(0)
        cfg = PretrainConfig(image_size=SIZE, stride=1, crop=1.0, jitter=0.0, feature_norm=norm)
        model = PretrainModel(build_encoder("resnet18", weights="none", group_norm=True), cfg, target.shape[1])
        opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
        for _ in range(25):
            loss = model(batch)
            opt.zero_grad()
            loss.backward()
            opt.step()
        losses[norm] = float(model(batch).detach())
    mean_level = float(torch.from_numpy(target).var(0, unbiased=False).mean())  # the loss of predicting the mean
    assert losses[False] > 0.9 * mean_level and losses[True] < 0.3 * mean_level, (losses, mean_level)
