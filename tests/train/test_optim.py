"""What the trainers share (`crowdfm.train.optim`): the factor against its closed form, the schedule the optimiser
follows, validation naming the field, and the resume state (a resumed run continues bit for bit)."""

import math

import numpy as np
import pytest
import torch

from crowdfm.errors import CheckpointError, ConfigError
from crowdfm.models.checkpoint import load_training_state, save_training_state
from crowdfm.train.optim import EMA, OptimizerConfig, lr_factor, make_optimizer, restore_training, training_state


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


def _run(ema: bool, seed: int = 0):
    """A tiny trainer's parts: model (3 -> 2), AdamW + schedule, EMA (or None), numpy rng."""
    torch.manual_seed(seed)
    model = torch.nn.Linear(3, 2)
    optimizer, schedule = make_optimizer(model.parameters(), OptimizerConfig(lr=0.05, warmup=2), steps=10)
    return model, optimizer, schedule, (EMA(model, 0.9) if ema else None), np.random.default_rng(seed)


def _steps(parts, n: int) -> None:
    model, optimizer, schedule, ema, rng = parts
    for _ in range(n):
        x = torch.as_tensor(rng.normal(size=(4, 3)), dtype=torch.float32)  # (4, 3), drawn from the trainer's rng
        loss = model(x).square().mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        if ema is not None:
            ema.update(model)


@pytest.mark.parametrize("ema", [True, False])
def test_a_restored_run_continues_exactly_like_the_uninterrupted_one(tmp_path, ema):
    straight = _run(ema)
    _steps(straight, 7)

    first = _run(ema)
    _steps(first, 4)
    save_training_state(tmp_path, {**training_state(*first), "history": {"train": [1.0]}, "step": 4})
    resumed = _run(ema, seed=1)  # other initial weights and rng: everything must come from the state
    history, step = restore_training(load_training_state(tmp_path), *resumed, tmp_path)
    assert (history, step) == ({"train": [1.0]}, 4)
    _steps(resumed, 3)

    for a, b in zip(straight[0].parameters(), resumed[0].parameters()):
        assert torch.equal(a, b)
    assert resumed[2].last_epoch == straight[2].last_epoch == 7
    assert resumed[1].param_groups[0]["lr"] == straight[1].param_groups[0]["lr"]
    assert resumed[4].bit_generator.state == straight[4].bit_generator.state
    if ema:
        assert resumed[3].updates == straight[3].updates == 7
        for a, b in zip(straight[3].model.parameters(), resumed[3].model.parameters()):
            assert torch.equal(a, b)


def test_a_run_with_ema_refuses_a_state_saved_without_it(tmp_path):
    saved = _run(ema=False)
    state = {**training_state(*saved), "history": {}, "step": 0}
    assert state["ema"] is None and state["ema_updates"] == 0
    with pytest.raises(CheckpointError, match=f"{tmp_path}: the saved run trained without EMA"):
        restore_training(state, *_run(ema=True), tmp_path)
    restore_training({**training_state(*_run(ema=True)), "history": {}, "step": 0}, *_run(ema=False), tmp_path)
