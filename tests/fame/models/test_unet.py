"""The conditional 1-D U-Net."""

import pytest
import torch

from fame.errors import ConfigError
from fame.models.unet import ConditionalUnet1D


def test_shapes_and_condition_matters():
    torch.manual_seed(0)
    net = ConditionalUnet1D(action_dim=4, global_cond_dim=10, down_dims=(16, 32, 64), step_embed_dim=16)
    x = torch.randn(3, 16, 4)
    out = net(x, torch.tensor([5]), torch.randn(3, 10))
    assert out.shape == (3, 16, 4)
    out2 = net(x, torch.tensor([5]), torch.randn(3, 10))
    assert not torch.allclose(out, out2)  # FiLM conditioning reaches the output
    assert not torch.allclose(out, net(x, torch.tensor([60]), torch.zeros(3, 10)))


def test_horizon_must_fit_the_downsampling():
    net = ConditionalUnet1D(action_dim=2, global_cond_dim=3, down_dims=(16, 32, 64), step_embed_dim=16)
    with pytest.raises(ConfigError, match="divisible"):
        net(torch.randn(1, 6, 2), torch.tensor([1]), torch.randn(1, 3))
