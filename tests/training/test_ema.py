"""The weight average of train.ema: the formula, and that the averaged weights are only swapped in."""

import pytest
import torch
from torch import nn

from transcamp.config import load_config
from transcamp.errors import TransCampError
from transcamp.training.ema import WeightAverage


def test_average_follows_the_ramped_decay():
    torch.manual_seed(0)
    model = nn.Linear(3, 2)
    ema = WeightAverage(model, 0.5)
    expected = model.weight.detach().clone()
    for n in range(1, 6):
        with torch.no_grad():
            model.weight.add_(torch.randn_like(model.weight))
        ema.update(model)
        d = min(0.5, (1 + n) / (10 + n))
        expected = d * expected + (1 - d) * model.weight.detach()
    assert torch.allclose(ema.shadow["weight"], expected, atol=1e-6)
    raw = model.weight.detach().clone()
    with ema.applied(model):
        assert torch.equal(model.weight, ema.shadow["weight"])
    assert torch.equal(model.weight, raw)


def test_integer_buffers_are_copied_not_averaged():
    model = nn.BatchNorm1d(2)
    ema = WeightAverage(model, 0.9)
    model.num_batches_tracked += 7
    ema.update(model)
    assert int(ema.shadow["num_batches_tracked"]) == 7


@pytest.mark.parametrize("value", [0, 1, 1.5, -0.1, "x"])
def test_bad_decay_names_the_key(value):
    with pytest.raises(TransCampError, match="train.ema"):
        load_config("synth", ["data.root=/x", f"train.ema={value}"])
