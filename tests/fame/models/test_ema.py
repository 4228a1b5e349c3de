"""The exponential moving average of trainable weights."""

import torch

from fame.models.ema import EMA


def test_ema_follows_the_schedule_and_is_applied_temporarily():
    net = torch.nn.Linear(3, 2)
    net.bias.requires_grad_(False)  # frozen parameters are not tracked
    ema = EMA(net, power=0.75)
    assert set(ema.shadow) == {"weight"}
    start = net.weight.detach().clone()
    with torch.no_grad():
        net.weight.add_(1.0)
    ema.update(net)  # the first update copies
    torch.testing.assert_close(ema.shadow["weight"], start + 1.0)
    with torch.no_grad():
        net.weight.add_(1.0)
    ema.update(net)  # the second: decay 1 - 2 ** -0.75
    d = 1 - 2**-0.75
    torch.testing.assert_close(ema.shadow["weight"], d * (start + 1.0) + (1 - d) * (start + 2.0))
    trained = net.weight.detach().clone()
    with ema.applied(net):
        torch.testing.assert_close(net.weight, ema.shadow["weight"])
    assert torch.equal(net.weight, trained)  # restored afterwards


def test_ema_decay_is_capped():
    net = torch.nn.Linear(2, 2)
    ema = EMA(net, max_decay=0.99)
    ema.step_count = 10**9
    assert ema.decay() == 0.99
