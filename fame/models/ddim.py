"""Deterministic DDIM sampling (eta = 0) over a DDPM training schedule, each step landing exactly on the next timestep.

Why not diffusers' `DDIMScheduler` as it is (0.43): its `step` always moves a sample from timestep t to t - T // n
(T training steps, n inference steps). With "trailing" spacing and an n that does not divide T the schedule is not
evenly spaced (T=100, n=16: 99, 93, 87, 80, ...), so from 87 it moves the sample to noise level 81 while the network
is asked about 80 next. Its trailing `set_timesteps` also returns n + 1 timesteps ending in -1 for some n (T=100:
n = 29, 31, 58, 62, 97), a float `arange` overshoot. Here the trailing schedule is computed directly (the same
values otherwise) and step i goes to the schedule's entry i + 1, so every step count in 1..T is exact.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from fame.errors import ConfigError

if TYPE_CHECKING:
    from diffusers import DDPMScheduler

# A committed prefix for the sampler: the normalised actions y (B, T_pred, A) and their weights w (1, T_pred, 1) in
# [0, 1] (1: the arm executes this action anyway; 0: free).
Prefix = tuple[Tensor, Tensor]


def training_schedule(num_train_timesteps: int, beta_schedule: str) -> DDPMScheduler:
    """The DDPM noise schedule a policy trains with (its betas and noising; samples clipped to [-1, 1]). What the
    head predicts is the policy's `prediction`, which DDIMSampler takes: this object's prediction_type is not read."""
    from diffusers import DDPMScheduler  # here: importing diffusers costs seconds every CLI would pay at start

    return DDPMScheduler(
        num_train_timesteps=num_train_timesteps,
        beta_schedule=beta_schedule,
        clip_sample=True,
        prediction_type="epsilon",
    )


PREDICTIONS = ("epsilon", "sample")


class DDIMSampler:
    """The n-step DDIM update over the DDPM schedule `train_scheduler`, for a head predicting the noise ("epsilon",
    Diffusion Policy's default) or the clean chunk ("sample", a few-step head: distill.head).

    `timesteps` (n,) descend from T - 1; step i moves a sample from noise level timesteps[i] to timesteps[i + 1]
    (to the clean sample after the last one). The per-step coefficients are precomputed tensors, so the loop is plain
    tensor arithmetic (traceable for export).

    Why a sample-predicting head for few steps: at T - 1 = 99 of the squared-cosine schedule sqrt(alpha_bar) is
    about 1 / 2029, so a noise head's clean estimate (x - sqrt(1 - a) eps) / sqrt(a) multiplies the head's error by
    about 2000 and the first step lands on the clip; with ten steps later ones repair it, with one or two they cannot.
    A head that outputs the clean chunk has no such factor; its implied noise (x - sqrt(a) x0) / sqrt(1 - a) divides
    by sqrt(1 - a) >= 0.01 and only feeds the steps after. With clipping, a sample head's implied noise is taken
    from the clipped chunk (so the next sample lies on the line through it), a noise head keeps its own noise (as
    diffusers' DDIMScheduler does): the head's training (distill.head) runs this same step, so each is consistent.
    """

    def __init__(
        self,
        train_scheduler: DDPMScheduler,
        num_inference_steps: int,
        clip_sample: bool = True,
        prediction: str = "epsilon",
    ) -> None:
        if prediction not in PREDICTIONS:
            raise ConfigError(f"a head predicts one of {', '.join(PREDICTIONS)}, not {prediction!r}")
        total = int(train_scheduler.config.num_train_timesteps)
        if not 1 <= num_inference_steps <= total:
            raise ConfigError(
                f"DDIM step count {num_inference_steps} must lie in 1..{total} (the number of training diffusion steps)"
            )
        self.timesteps = trailing_timesteps(total, num_inference_steps)  # (n,) int64, descending
        alphas = train_scheduler.alphas_cumprod.double()
        prev = torch.cat([self.timesteps[1:], torch.tensor([-1])])
        alpha_t = alphas[self.timesteps]
        # After the last step the sample is the clean one: alpha 1, as DDIMScheduler(set_alpha_to_one=True).
        alpha_prev = torch.where(prev >= 0, alphas[prev.clamp_min(0)], torch.ones_like(alpha_t))
        self.prev_timesteps = prev
        self.num_steps = int(num_inference_steps)
        self.clip_sample = clip_sample
        self.prediction = prediction
        # x0 = (x - sqrt(1 - a_t) eps) / sqrt(a_t);  x_prev = sqrt(a_prev) x0 + sqrt(1 - a_prev) eps
        self._inv_sqrt_alpha = (1.0 / alpha_t.sqrt()).float()
        self._sqrt_alpha = alpha_t.sqrt().float()
        self._sqrt_one_minus_alpha = (1.0 - alpha_t).sqrt().float()
        self._inv_sqrt_one_minus_alpha = (1.0 / (1.0 - alpha_t).sqrt()).float()
        self._sqrt_alpha_prev = alpha_prev.sqrt().float()
        self._sqrt_one_minus_alpha_prev = (1.0 - alpha_prev).sqrt().float()

    def clean_and_noise(self, out: Tensor, i: int, x: Tensor) -> tuple[Tensor, Tensor]:
        """Step i's head output and sample x (B, T, A) at noise level timesteps[i] -> (clean estimate x0, noise eps),
        the one the head predicts and the other implied by x; x0 clipped to [-1, 1] when the sampler clips."""
        if self.prediction == "sample":
            x0 = out.clamp(-1.0, 1.0) if self.clip_sample else out
            return x0, (x - self._sqrt_alpha[i] * x0) * self._inv_sqrt_one_minus_alpha[i]
        x0 = (x - self._sqrt_one_minus_alpha[i] * out) * self._inv_sqrt_alpha[i]
        return (x0.clamp(-1.0, 1.0) if self.clip_sample else x0), out

    def step(self, out: Tensor, i: int, x: Tensor) -> Tensor:
        """Step i: sample x (B, T, A) at noise level timesteps[i] and the head's output -> the sample at the next."""
        x0, eps = self.clean_and_noise(out, i, x)
        return self._sqrt_alpha_prev[i] * x0 + self._sqrt_one_minus_alpha_prev[i] * eps

    def advance(self, out: Tensor, i: int, x: Tensor, prefix: Prefix | None = None) -> Tensor:
        """Step i with a committed prefix kept (keep_prefix): what every runtime's loop runs per step."""
        x0, eps = self.clean_and_noise(out, i, x)
        x_next = self._sqrt_alpha_prev[i] * x0 + self._sqrt_one_minus_alpha_prev[i] * eps
        return self.keep_prefix(x_next, eps, i, prefix)

    def keep_prefix(self, x_next: Tensor, eps: Tensor, i: int, prefix: Prefix | None) -> Tensor:
        """After step i, the committed actions put back where the mask holds them (inpainting, as Real-Time Chunking's
        hard-masked variant): x_next + w * (y_next - x_next), y_next the committed sample y (B, T, A) noised to the
        next level along the step's own noise (sqrt(a_prev) y + sqrt(1 - a_prev) eps). After the last step a_prev is
        1, so where w = 1 the chunk equals y exactly; where 0 < w < 1 it is pulled towards it."""
        if prefix is None:
            return x_next
        y, w = prefix
        y_next = self._sqrt_alpha_prev[i] * y + self._sqrt_one_minus_alpha_prev[i] * eps
        return x_next + w * (y_next - x_next)


def trailing_timesteps(num_train_timesteps: int, steps: int) -> torch.Tensor:
    """The "trailing" DDIM schedule (n,) int64: round(T - i * T / n) - 1 for i = 0..n-1, from T - 1 (pure noise) down.

    Distinct and >= 0 for every n in 1..T, since consecutive values lie at least T / n >= 1 apart before rounding.
    """
    i = np.arange(steps)
    return torch.from_numpy(np.round((steps - i) * num_train_timesteps / steps).astype(np.int64) - 1)
