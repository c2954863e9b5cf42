import math

import pytest
import torch

from effloc.loss import EffLocLoss


def test_known_value_with_paper_weights():
    loss = EffLocLoss(alpha=-5.0, beta=-1.0)
    pred = torch.zeros(2, 6)
    target = torch.tensor([[1.0, 1.0, 1.0, 0.5, 0.5, 0.5], [1.0, 1.0, 1.0, 0.5, 0.5, 0.5]])
    expected = 1.0 * math.exp(5.0) - 5.0 + 0.5 * math.exp(1.0) - 1.0
    assert loss(pred, target).item() == pytest.approx(expected, rel=1e-6)


def test_zero_error_leaves_only_the_weights():
    loss = EffLocLoss(alpha=0.3, beta=-0.7)
    x = torch.randn(4, 6)
    assert loss(x, x).item() == pytest.approx(0.3 - 0.7, abs=1e-6)


def test_gradients_reach_alpha_beta_and_the_prediction():
    loss = EffLocLoss()
    pred = torch.randn(8, 6, requires_grad=True)
    loss(pred, torch.randn(8, 6)).backward()
    assert loss.alpha.grad is not None and loss.alpha.grad.abs().item() > 0
    assert loss.beta.grad is not None and loss.beta.grad.abs().item() > 0
    assert pred.grad.abs().sum().item() > 0


def test_fixed_weights_are_not_learned():
    loss = EffLocLoss(learn_weights=False)
    assert not loss.alpha.requires_grad and not loss.beta.requires_grad


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError):
        EffLocLoss()(torch.zeros(2, 6), torch.zeros(2, 7))
