"""Adapters, the gate and their mixture."""

import torch

from fame.models.moe import Adapter, FactorMoE


def test_fresh_adapter_is_identity_and_trains_away_from_it():
    torch.manual_seed(0)
    adapter = Adapter(12, 6)
    x = torch.randn(5, 12)
    assert torch.equal(adapter(x), x)
    adapter.up.weight.data.normal_()
    assert not torch.allclose(adapter(x), x)


def test_gate_weights_are_a_distribution():
    torch.manual_seed(0)
    moe = FactorMoE(10, 8, 8, ["lighting", "texture", "camera"])
    w = moe.weights(torch.randn(7, 10) * 5)
    assert w.shape == (7, 3)
    assert (w >= 0).all()
    torch.testing.assert_close(w.sum(-1), torch.ones(7))


def test_one_hot_gate_reproduces_that_adapter():
    torch.manual_seed(0)
    moe = FactorMoE(10, 8, 8, ["a", "b", "c"])
    for adapter in moe.adapters:
        torch.nn.init.normal_(adapter.up.weight)  # make the experts differ from each other
    last = moe.gate.net[-1]
    torch.nn.init.zeros_(last.weight)
    with torch.no_grad():
        last.bias.copy_(torch.tensor([-1e4, 1e4, -1e4]))  # softmax -> exactly one-hot on expert 1
    x = torch.randn(4, 10)
    torch.testing.assert_close(moe(x), moe.adapters[1](x))
    assert not torch.allclose(moe(x), moe.adapters[0](x))
    torch.testing.assert_close(moe.last_weights, torch.tensor([[0.0, 1.0, 0.0]]).expand(4, 3))


def test_mixture_of_identity_adapters_is_identity():
    moe = FactorMoE(6, 4, 4, ["a", "b"])
    x = torch.randn(3, 6)
    torch.testing.assert_close(moe(x), x)
