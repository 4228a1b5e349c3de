"""`fame-distill head`: a one- or few-step head distilled from a policy's own multi-step head, on cached conditions.

The product is the policy with a new head that predicts the clean chunk ("sample", fame.models.ddim.DDIMSampler)
and runs `steps` DDIM steps; everything else (encoder, adapters, gate, normalisation) is the policy's, frozen. What
it learns: for start noises z drawn per training window, the teacher's chunk from z after its own step count (DDIM is
deterministic, so this is a function of z and the observation: knowledge distillation as in Luhman & Luhman 2021 and
ManiCM's one step predicting the sample). Each of the head's steps is trained on the sample its own earlier steps
produce (not the teacher's trajectory), so it learns to finish from where it will be at run time. An optional DP
loss on the demonstrations (sample prediction at random diffusion steps) can sit beside it (`dp_weight`); at the
first step it pulls the head towards the demonstrations' mean chunk, where the distillation target depends on the
start noise, so it is off by default.

The head is trained at its own step count's timesteps only: at other step counts it runs on weights never trained
for them (the policy warns), and a committed prefix (`--prefix`) feeds its later steps inputs it did not see.

Why not the policy's noise head at fewer steps, or a noise head trained for them: at the first timestep (T - 1) a
noise head's clean estimate divides by sqrt(alpha_bar), about 1 / 2029 on the squared-cosine schedule, so its
output would have to match the noise to about 5e-4 for the estimate to leave the clip (the kit's earlier attempts,
noted in the README's "A few-step head" section).
"""

from __future__ import annotations

import copy
import dataclasses
import datetime as dt
import hashlib
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import Tensor, nn
from torch.utils.data import Dataset

import fame
from fame.checkpoint import WEIGHTS_FILE, load_policy, read_config, save_policy, save_tensors_atomic
from fame.contracts import delta_dims
from fame.data.dataset import EpisodeArrays, SequenceDataset
from fame.errors import CheckpointError, ConfigError
from fame.features import cached_features
from fame.models.policy import DiffusionPolicy, PolicyConfig
from fame.runtime import file_sha256
from fame.training import TrainConfig, Trainer, TrainResult
from fame.training import dist as _dist
from fame.training.loop import TRAIN_LOG
from fame.training.state import STATE_DIR, check_identity, has_state

log = logging.getLogger(__name__)
LOSSES = ("mse", "l1")
# The teacher's chunks the run trains on (kept beside its state, reused on resume).
PAIRS_FILE = "head_pairs.safetensors"


def _head_training() -> TrainConfig:
    # Only the head trains, on cached conditions and precomputed targets: large batches and a larger step than the
    # DP head's 1e-4; 10 epochs as measured on the mock's state policy (benchmarks/fewstep.py). The rate suits a
    # head up to 128 wide: `head_lr` gives the one measured for the head at hand.
    return TrainConfig(epochs=10, batch_size=256, lr=1e-3, lr_warmup_steps=50)


# The widest U-Net level up to which the head trains at 1e-3. Measured on the mock's state policies (fewstep.py, 1-step
# L1 heads, 10 epochs, batch 256): 32/64/128 at 1e-3 solved 63 of 70 (chunks 0.052 from the teacher's); 128/256/512 at
# 1e-3 stayed at L1 0.37-0.40 for 5 epochs, until the cosine schedule lowered the rate, and solved 0 of 70 (chunks
# 0.188 away, two teacher draws 0.060 apart); at 1e-4, Diffusion Policy's own rate, its loss fell every epoch (0.043).
# Only these two widths were tried at 1e-3, and 1e-4 only on the wide one.
NARROW_HEAD = 128
WIDE_HEAD_LR = 1e-4


def head_lr(teacher: PolicyConfig, narrow: float = _head_training().lr) -> float:
    """The distillation's learning rate for `teacher`'s head: `narrow` up to NARROW_HEAD wide, WIDE_HEAD_LR wider."""
    return narrow if max(teacher.down_dims) <= NARROW_HEAD else WIDE_HEAD_LR


@dataclass
class HeadDistillConfig:
    """A few-step head's distillation: its step count, the teacher's, the targets per window, the losses."""

    steps: int = 1  # the new head's DDIM steps per chunk
    teacher_steps: int | None = None  # the teacher's steps for the targets (None: the policy's num_inference_steps)
    draws: int = 8  # start noises per training window, each with the teacher's chunk from it
    dp_weight: float = 0.0  # weight of the DP loss on the demonstrations beside the distillation (0: off)
    # The distillation's error per entry: "l1", whose minimiser is the median of what the head cannot tell apart (a
    # gripper switch whose timing depends on the start noise stays a switch instead of a ramp), or "mse". Measured on
    # the mock's state policy (benchmarks/fewstep.py, 1 step, 70 paired episodes): l1 63/70, mse 31/70, the 10-step
    # head 60/70; the mse head ramped the gripper over 4-5 slots, which the kit executes as a slow close.
    loss: str = "l1"
    check_windows: int = 512  # windows (fresh noise) on which the chunks are compared with the teacher's
    recover: bool = False
    train: TrainConfig = field(default_factory=_head_training)

    def __post_init__(self) -> None:
        small = [f"{k}={getattr(self, k)}" for k in ("steps", "draws", "check_windows") if getattr(self, k) < 1]
        if small:
            raise ConfigError(f"{', '.join(small)}: steps, draws and check_windows must be at least 1")
        if self.teacher_steps is not None and self.teacher_steps <= self.steps:
            raise ConfigError(f"the teacher's steps ({self.teacher_steps}) must exceed the head's ({self.steps})")
        if self.dp_weight < 0:
            raise ConfigError(f"dp_weight must be >= 0, not {self.dp_weight}")
        if self.loss not in LOSSES:
            raise ConfigError(f"the head's loss is one of {', '.join(LOSSES)}, not {self.loss!r}")


@dataclass
class HeadDistillResult:
    """What a head distillation did: the chunks' distance to the teacher's before and after, and the training."""

    checkpoint: Path | None
    chunk_error: dict[str, float]  # mean |chunk - teacher's chunk| (normalised) from the same noise
    train: TrainResult


class EncoderFeatures(nn.Module):
    """A policy's encoder output f' per frame (before its standardisation and mode), what `condition` takes.
    Images (B, 3, H, W) float in [0, 1] -> (B, D); keyed for the feature cache like any encoder."""

    def __init__(self, policy: DiffusionPolicy) -> None:
        super().__init__()
        # Only the encoder side is registered, so the cache key's weights are its own (a head that trains, or is
        # resumed, leaves the features' key alone); the policy itself is kept for its preprocessing.
        self.encoder, self.projection = policy.encoder, policy.projection
        object.__setattr__(self, "_policy", policy)
        self.name = "policy-encoder"
        self.spec = repr((policy.config.encoder, policy.config.image_size, policy.config.crop, policy.feature_dim))
        self.out_dim = policy.encoder.out_dim if policy.projection is None else policy.config.feature_dim

    def forward(self, images: Tensor) -> Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, D), as the policy encodes at inference (centre crop, no augmentation)."""
        policy = self._policy
        was = policy.training
        policy.eval()
        try:
            return policy.encode(images[:, None])[:, 0]
        finally:
            policy.train(was)


class PairSet(Dataset):
    """The training pairs: window index, start noise (T_pred, A) and the teacher's chunk from it (T_pred, A)."""

    def __init__(self, pairs: dict[str, Tensor]) -> None:
        self.pairs = pairs

    def __len__(self) -> int:
        """How many (window, noise) pairs."""
        return len(self.pairs["index"])

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        """Pair i."""
        return {k: v[i] for k, v in self.pairs.items()}


class HeadDistillModule(nn.Module):
    """The loss of a batch of pairs: each of the student's steps, run from its own previous sample, regressed onto the
    teacher's chunk; plus `dp_weight` times the DP loss (sample prediction) on the windows' demonstrated actions."""

    def __init__(
        self, student: DiffusionPolicy, cond: Tensor, actions: Tensor, dp_weight: float, loss: str = "l1"
    ) -> None:
        super().__init__()
        self.student = student
        self.error = nn.functional.l1_loss if loss == "l1" else nn.functional.mse_loss
        self.register_buffer("cond", cond)  # (N, G) per window
        self.register_buffer("actions", actions)  # (N, T_pred, A) normalised
        self.dp_weight = dp_weight
        self.sampler = student.sampler(student.config.num_inference_steps)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """{"index" (B,), "noise" (B, T_pred, A), "target" (B, T_pred, A)} -> the scalar loss."""
        head, sampler = self.student.head, self.sampler
        cond = self.cond[batch["index"]]
        x, target = batch["noise"], batch["target"]
        loss = x.new_zeros(())
        for i, t in enumerate(sampler.timesteps.to(x.device)):
            out = head(x, t.expand(len(x)), cond)
            loss = loss + self.error(out, target)
            x = sampler.advance(out.detach(), i, x)  # the next step starts where this one lands at run time
        loss = loss / sampler.num_steps
        if self.dp_weight:
            action = self.actions[batch["index"]]
            noise = torch.randn_like(action)
            steps = torch.randint(0, self.student.config.num_train_timesteps, (len(action),), device=action.device)
            noisy = self.student.noise_scheduler.add_noise(action, noise, steps)
            loss = loss + self.dp_weight * nn.functional.mse_loss(head(noisy, steps, cond), action)
        return loss


def window_conditions(policy: DiffusionPolicy, data: EpisodeArrays, cfg: TrainConfig) -> tuple[Tensor, Tensor]:
    """Every training window's global condition (N, G) and its demonstrated actions (N, T_pred, A), normalised as
    the policy's head sees them; an image policy's frames encoded once (cached)."""
    c = policy.config
    features = None
    if c.uses_image:
        features = cached_features(
            EncoderFeatures(policy).eval(), data, cfg.cache_dir, policy.device, progress=cfg.progress,
            write=cfg.feature_cache,
        )  # fmt: skip
    windows = SequenceDataset(
        data,
        c.obs_horizon,
        c.pred_horizon,
        c.action_horizon,
        policy.action_norm,
        policy.proprio_norm,
        features,
        hold_dims=delta_dims(c.action_dim),
        state_norm=policy.state_norm if c.uses_state else None,
        images=False,
    )
    conds, actions = [], []
    with torch.no_grad():
        for start in range(0, len(windows), 512):
            items = [windows[i] for i in range(start, min(len(windows), start + 512))]
            b = {k: torch.stack([torch.as_tensor(it[k]) for it in items]).to(policy.device) for k in items[0]}
            conds.append(policy.condition(b.get("feature"), b["proprio"], b.get("state")).cpu())
            actions.append(b["action"].cpu())
    return torch.cat(conds), torch.cat(actions)


def _identity_hash(
    teacher: Path, teacher_sha: str, data: EpisodeArrays, teacher_steps: int, draws: int, seed: int
) -> str:
    """What the training pairs depend on: the teacher's weights and configuration (normalisation, horizons), the
    kit's version, the data (frames, actions, proprio, state), the teacher's step count, the draws and the seed."""
    h = hashlib.blake2b(digest_size=16)
    config = json.dumps(read_config(teacher).to_dict() | {"provenance": None}, sort_keys=True)
    h.update(f"{teacher_sha} {config} {fame.__version__} {data.content_hash()} {teacher_steps} {draws} {seed}".encode())
    for a in (data.actions, data.proprio, data.states):
        if a is not None:
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def teacher_pairs(
    teacher: DiffusionPolicy, cond: Tensor, steps: int, draws: int, seed: int, path: Path, key: str, progress: bool
) -> dict[str, Tensor]:
    """`draws` start noises per window and the teacher's `steps`-step chunk from each (index (M,), noise and
    target (M, T_pred, A)), read from `path` when it holds this key's pairs, else computed and written there."""
    if path.is_file():
        try:
            from safetensors import safe_open

            with safe_open(str(path), "pt") as f:
                same = (f.metadata() or {}).get("key") == key
            if same:
                return load_file(path)
        except (SafetensorError, OSError) as e:
            log.warning("recomputing the head's training pairs: %s is unreadable (%s)", path, e)
    from tqdm import tqdm

    g = torch.Generator().manual_seed(seed)
    c = teacher.config
    index, noise, target = [], [], []
    chunks = [(d, s) for d in range(draws) for s in range(0, len(cond), 512)]
    for _, start in tqdm(chunks, desc="teacher chunks", unit="batch", disable=not progress):
        idx = torch.arange(start, min(len(cond), start + 512))
        z = torch.randn(len(idx), c.pred_horizon, c.action_dim, generator=g)
        index.append(idx)
        noise.append(z)
        target.append(teacher.sample(cond[idx].to(teacher.device), steps, noise=z).cpu())
    pairs = {"index": torch.cat(index), "noise": torch.cat(noise), "target": torch.cat(target)}
    save_tensors_atomic(path, pairs, {"key": key})
    return pairs


@torch.no_grad()
def chunk_error(policy: DiffusionPolicy, steps: int, cond: Tensor, noise: Tensor, reference: Tensor) -> float:
    """Mean |chunk - reference| (normalised) of `policy` sampled in `steps` steps from `noise` (B, T_pred, A), on
    the policy's device."""
    chunk = policy.sample(cond.to(policy.device), steps, noise=noise.to(policy.device)).cpu()
    return float((chunk - reference.cpu()).abs().mean())


def run_head_distill(
    policy_path: str | Path, folders: list[str | Path], out: str | Path, cfg: HeadDistillConfig | None = None
) -> HeadDistillResult:
    """Distil the head of the policy at `policy_path` into a `cfg.steps`-step head on the episodes in `folders`
    (the policy's demonstrations); writes the new policy to `out`. Resumable, like every training run."""
    cfg = cfg or HeadDistillConfig()
    out = Path(out)
    if out.resolve() == Path(policy_path).resolve():
        raise ConfigError(f"--out {out} is the policy's own directory: write the few-step one beside it")
    teacher = load_policy(policy_path).requires_grad_(False).eval()
    c = teacher.config
    teacher_steps = cfg.teacher_steps or c.num_inference_steps
    if teacher_steps <= cfg.steps:
        raise ConfigError(
            f"{policy_path} samples in {teacher_steps} steps: a head distilled from it needs fewer than that, not "
            f"{cfg.steps} (or give --teacher-steps)"
        )
    if teacher.action_norm is None:
        raise CheckpointError(f"{policy_path} holds an untrained policy (no normalisation statistics)")
    data = EpisodeArrays.load(folders, image_size=c.image_size if c.uses_image else None, recover=cfg.recover)
    if c.uses_state:
        got = data.require_state().shape[1]
        if got != c.state_dim:
            raise ConfigError(f"the episodes carry a state of size {got}; {policy_path} observes {c.state_dim}")
    _dist.seed_everything(cfg.train.seed)
    device = _dist.setup(cfg.train.device)[2]
    teacher.to(device)
    teacher_sha = file_sha256(Path(policy_path) / WEIGHTS_FILE)
    key = _identity_hash(Path(policy_path), teacher_sha, data, teacher_steps, cfg.draws, cfg.train.seed)
    identity = {
        "phase": "head",
        "teacher": teacher_sha,
        "pairs": key,
        # the teacher's step count resolved: --teacher-steps 10 and its default are one run
        "head": {k: v for k, v in asdict(cfg).items() if k not in ("train", "recover")}
        | {"teacher_steps": teacher_steps},
    }
    whole = json.loads(json.dumps({**identity, "train_config": cfg.train.identity()}))  # as the Trainer keeps it
    done = _finished(out, whole) if cfg.train.resume else None
    if done is not None:
        return done
    if max(c.down_dims) > NARROW_HEAD and cfg.train.lr > 3 * WIDE_HEAD_LR:
        log.warning(
            "a head %s wide at lr %g: the 128/256/512 head did not learn at 1e-3 (0 of 70 on the mock); "
            "%g is the rate measured to work for it (README: A one-step head)",
            "/".join(map(str, c.down_dims)),
            cfg.train.lr,
            head_lr(c),
        )
    if cfg.train.resume and has_state(out / STATE_DIR):  # before the pairs: a run of other settings keeps its own
        check_identity(out / STATE_DIR, whole)
    cond, actions = window_conditions(teacher, data, cfg.train)
    pairs = teacher_pairs(teacher, cond, teacher_steps, cfg.draws, cfg.train.seed, out / PAIRS_FILE, key,
                          cfg.train.progress)  # fmt: skip

    student = copy.deepcopy(teacher)
    student.config = dataclasses.replace(c, prediction="sample", num_inference_steps=cfg.steps,
                                         provenance=list(c.provenance))  # fmt: skip
    student._samplers = {}
    student.requires_grad_(False)
    student.head.requires_grad_(True)
    # Fresh noise on some windows, the same for every comparison: is the head nearer the teacher's chunks?
    g = torch.Generator().manual_seed(cfg.train.seed + 1)
    check = torch.randperm(len(cond), generator=g)[: cfg.check_windows]
    check_noise = torch.randn(len(check), c.pred_horizon, c.action_dim, generator=g)
    reference = teacher.sample(cond[check].to(device), teacher_steps, noise=check_noise.to(device)).cpu()
    other = torch.randn(check_noise.shape, generator=torch.Generator().manual_seed(cfg.train.seed + 2))
    errors = {  # the scale to read the head's error on: the teacher at the head's steps, and its own spread
        "teacher_at_steps": chunk_error(teacher, cfg.steps, cond[check], check_noise, reference),
        "teachers_two_draws": chunk_error(teacher, teacher_steps, cond[check], other, reference),
    }
    module = HeadDistillModule(student, cond, actions, cfg.dp_weight, cfg.loss)
    trainer = Trainer(module, cfg.train, out, lambda m, d: save_policy(m.student, d), identity, "head", seed=False)

    def hook(epoch: int, checkpoint: Path) -> dict[str, Any]:
        return {"chunk_error": chunk_error(student, cfg.steps, cond[check], check_noise, reference)}

    def record(result: TrainResult) -> None:
        errors["head"] = chunk_error(student, cfg.steps, cond[check], check_noise, reference)
        student.config.provenance.append(
            {
                "phase": "head",
                "teacher": str(Path(policy_path).resolve()),
                "teacher_sha256": teacher_sha,
                "teacher_steps": teacher_steps,
                "steps": cfg.steps,
                "prediction": "sample",
                "draws": cfg.draws,
                "dp_weight": cfg.dp_weight,
                "loss": cfg.loss,
                "datasets": [str(f) for f in folders],
                "windows": len(cond),
                "pairs": len(pairs["index"]),
                "epochs": cfg.train.epochs,
                "seed": cfg.train.seed,
                "final_loss": result.epoch_losses[-1] if result.epoch_losses else None,
                "chunk_error": dict(errors),
                "trainable": ["head"],
                "kit_version": fame.__version__,
                "finished": dt.datetime.now(dt.UTC).isoformat(),
                "train_config": asdict(cfg.train),
                "identity": whole,
            }
        )

    result = trainer.fit(PairSet(pairs), on_checkpoint=hook, on_finish=record, log_extra={"phase": "head"})
    return HeadDistillResult(result.checkpoint, errors, result)


def _finished(out: Path, identity: dict[str, Any]) -> HeadDistillResult | None:
    """A finished run of these settings in `out` (its train_log and its product's head record), read back instead
    of trained again; None when there is none."""
    log_path = out / TRAIN_LOG
    if not log_path.is_file() or has_state(out / STATE_DIR) or not (out / WEIGHTS_FILE).is_file():
        return None
    try:
        record = read_config(out).provenance[-1]
    except (CheckpointError, ConfigError, IndexError):
        return None
    if record.get("phase") != "head" or record.get("identity") != identity:
        return None
    summary = json.loads(log_path.read_text())
    train = TrainResult(
        phase="head",
        epoch_losses=summary.get("epoch_losses", []),
        trainable=["head"],
        checkpoint=out,
        seconds=summary.get("seconds", 0.0),
        curve=summary.get("curve", []),
    )
    log.warning("%s holds a finished head of these settings: kept (pass --no-resume to train it again)", out)
    return HeadDistillResult(out, dict(record["chunk_error"]), train)
