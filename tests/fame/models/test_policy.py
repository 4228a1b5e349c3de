"""The diffusion policy: configuration checks, modes, DDIM sampling."""

import pytest
import torch

from fame.data.normalize import MinMaxNormalizer
from fame.errors import ConfigError
from fame.models.policy import DiffusionPolicy
from tests.conftest import TINY_IMAGE, tiny_policy_config


def _policy(**kw):
    torch.manual_seed(0)
    p = DiffusionPolicy(tiny_policy_config(**kw))
    p.set_normalizers(
        MinMaxNormalizer(torch.full((4,), -0.02).numpy(), torch.full((4,), 0.02).numpy()),
        MinMaxNormalizer(torch.full((4,), -0.1).numpy(), torch.full((4,), 0.1).numpy()),
    )
    return p.eval()


def _obs(b=2):
    g = torch.Generator().manual_seed(1)
    return {
        "image": torch.randint(0, 255, (b, 2, 3, *TINY_IMAGE), generator=g, dtype=torch.uint8),
        "proprio": torch.rand(b, 2, 4, generator=g) * 0.1,
    }


def test_ddim_is_deterministic_under_a_seed_and_has_the_right_shape():
    policy, obs = _policy(), _obs()
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(3))
    b = policy.predict_action(obs, generator=torch.Generator().manual_seed(3))
    c = policy.predict_action(obs, generator=torch.Generator().manual_seed(4))
    assert a.shape == (2, policy.config.action_horizon, 4)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    # Outputs are in real units: the normaliser's range is +-0.02 and DDIM clips to [-1, 1] before unnormalising.
    assert a.abs().max() <= 0.02 + 1e-6


class _Oracle(torch.nn.Module):
    """A noise predictor that knows the clean chunk x0: it answers the exact noise of x at the level it is asked about,
    and records each question (timestep, that noise). It has the U-Net's sampling interface (the condition's terms
    once, then `denoise` per step) and ignores the condition."""

    def __init__(self, policy, x0):
        super().__init__()
        self.alphas, self.x0, self.calls = policy.noise_scheduler.alphas_cumprod, x0, []

    def forward(self, x, t, cond):
        a = self.alphas[int(t)]
        eps = (x - a.sqrt() * self.x0) / (1 - a).sqrt()
        self.calls.append((int(t), eps))
        return eps

    def condition_terms(self, cond):
        return cond

    def denoise(self, x, t, terms):
        return self(x, t, terms)


@pytest.mark.parametrize("steps", range(1, 101))
def test_each_ddim_step_lands_exactly_on_the_next_timestep_of_the_schedule(steps):
    # With a perfect noise predictor, a step that lands on noise level t_next leaves the predicted noise unchanged
    # at t_next; one that lands elsewhere (diffusers' t - T // n when n does not divide T) changes it.
    policy = _policy()
    x0 = torch.rand(1, 16, 4, generator=torch.Generator().manual_seed(steps)) * 1.8 - 0.9
    oracle = policy.head = _Oracle(policy, x0)
    out = policy.sample(torch.zeros(1, 8), steps, generator=torch.Generator().manual_seed(0))
    asked = [t for t, _ in oracle.calls]
    assert asked == policy.sampler(steps).timesteps.tolist() and len(set(asked)) == steps
    assert asked[0] == 99 and min(asked) >= 0
    first = oracle.calls[0][1]
    for t, eps in oracle.calls[1:]:
        torch.testing.assert_close(eps, first, rtol=0, atol=1e-3, msg=f"{steps} steps: off the schedule at t={t}")
    # 1e-3 here and above: the first step divides by sqrt(alpha_99) ~ 5e-4, which magnifies float32 rounding
    torch.testing.assert_close(out, x0, rtol=0, atol=1e-3)  # the last step lands on the clean chunk


def test_ddim_step_count_larger_than_training_steps_is_refused():
    policy = _policy()
    with pytest.raises(ConfigError, match=r"1\.\.100"):
        policy.predict_action(_obs(), num_inference_steps=101)
    with pytest.raises(ConfigError, match="DDIM step count"):
        tiny_policy_config(num_inference_steps=500)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"action_horizon": 16}, "action_horizon"),
        ({"pred_horizon": 9}, "divisible"),
        ({"mode": "moe"}, "adapters"),
        ({"mode": "adapter:lighting"}, "names no adapter"),
        ({"mode": "sparse"}, "unknown mode"),
    ],
)
def test_bad_configurations_are_refused(kw, match):
    with pytest.raises(ConfigError, match=match):
        tiny_policy_config(**kw)


def test_modes_route_the_feature():
    policy = _policy()
    policy.add_factor("lighting")
    policy.add_factor("colour")
    torch.nn.init.normal_(policy.moe.adapters[1].up.weight)
    f = torch.randn(2, 2, policy.encoder.out_dim)
    policy.config.mode = "dp"
    assert torch.equal(policy.fuse(f), f)
    policy.config.mode = "adapter:lighting"  # still the identity: adapter 0 is fresh
    assert torch.equal(policy.fuse(f), f)
    policy.config.mode = "adapter:colour"
    assert not torch.allclose(policy.fuse(f), f)
    policy.config.mode = "moe"
    policy.moe.reset_gate()
    out = policy.fuse(f)
    assert out.shape == f.shape
    assert policy.moe.last_weights.shape == (4, 2)


def test_images_of_the_wrong_size_are_refused():
    policy = _policy()
    obs = _obs()
    obs["image"] = obs["image"][..., :20, :20]
    with pytest.raises(ConfigError, match="resize"):
        policy.predict_action(obs)


def test_untrained_policy_has_no_statistics():
    policy = DiffusionPolicy(tiny_policy_config())
    with pytest.raises(ConfigError, match="normalisation"):
        policy.predict_action(_obs())


def test_the_executed_chunk_starts_at_the_current_step(monkeypatch):
    policy = _policy(obs_horizon=2, pred_horizon=16, action_horizon=8)
    # A chunk whose entries name their time index (in normalised units, -1 .. 1 over the 16 steps).
    ramp = torch.linspace(-1, 1, 16)[None, :, None].expand(2, 16, 4)
    monkeypatch.setattr(policy, "sample", lambda cond, *a, **k: ramp.clone())
    out = policy.predict_action(_obs())
    expected = policy.action_norm.unnormalize(ramp)[:, 1:9]  # T_obs - 1 .. T_obs - 1 + T_action - 1
    torch.testing.assert_close(out, expected)


def test_gate_weights_need_phase_three():
    policy = _policy()
    policy.add_factor("lighting")
    with pytest.raises(ConfigError, match="phase 3"):
        policy.gate_weights(torch.randn(1, policy.encoder.out_dim))


def test_param_groups_put_the_encoder_side_at_its_scaled_rate_and_only_what_trains():
    student = DiffusionPolicy(tiny_policy_config(train_encoder=True, feature_dim=24))  # a student's projection
    side, rest = student.param_groups(1e-3, 0.1)
    side_ids = {id(p) for p in side["params"]}
    assert side["lr"] == pytest.approx(1e-4) and rest["lr"] == 1e-3
    assert side_ids == {id(p) for m in (student.encoder, student.projection) for p in m.parameters()}
    assert {id(p) for p in rest["params"]} == {id(p) for p in student.head.parameters()}
    frozen = DiffusionPolicy(tiny_policy_config())  # a frozen encoder: nothing of it trains
    side, rest = frozen.param_groups(1e-3, 0.1)
    assert side["params"] == [] and len(rest["params"]) == sum(1 for p in frozen.parameters() if p.requires_grad)
