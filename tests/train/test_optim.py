"""The trainers' optimiser and schedule (`crowdfm.train.optim`): the factor against its closed form, the
schedule the optimiser follows, and validation naming the field."""

import math

import pytest
import torch

from crowdfm.errors import ConfigError
from crowdfm.train.optim import OptimizerConfig, lr_factor, make_optimizer


def test_lr_factor_warms_up_linearly_then_decays_along_a_cosine():
    assert [lr_factor(s, 4, 20) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert lr_factor(4, 4, 20) == 1.0  # the decay starts at the peak
    assert lr_factor(12, 4, 20) == pytest.approx(0.5)  # half way through the decay
    assert lr_factor(19, 4, 20) == pytest.approx(0.5 * (1 + math.cos(math.pi * 15 / 16)))
    assert lr_factor(20, 4, 20) == pytest.approx(0.0, abs=1e-12) and lr_factor(50, 4, 20) == lr_factor(20, 4, 20)
    assert lr_factor(0, 0, 10) == 1.0  # no warm-up
    assert lr_factor(3, 5, 5) == 0.8  # warm-up as long as the run: no division by zero


def test_the_optimizer_follows_the_schedule():
    weight = torch.nn.Parameter(torch.ones(3))
    config = OptimizerConfig(lr=0.1, weight_decay=0.0, warmup=2)
    optimizer, schedule = make_optimizer([weight], config, steps=6)
    seen = []
    for _ in range(6):
        seen.append(optimizer.param_groups[0]["lr"])
        weight.sum().backward()
        optimizer.step()
        schedule.step()
    assert seen == pytest.approx([0.1 * lr_factor(s, 2, 6) for s in range(6)])
    assert isinstance(optimizer, torch.optim.AdamW)


@pytest.mark.parametrize("field,value", [("lr", 0.0), ("lr", float("nan")), ("grad_clip", -1.0),
                                         ("weight_decay", -0.1), ("warmup", -1), ("warmup", 2.5)])
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ConfigError, match=f"OptimizerConfig.{field} must be"):
        OptimizerConfig(**{field: value})
