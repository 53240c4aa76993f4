"""The frozen TorchScript vector field against the eager model (float rounding at most)."""

from dataclasses import replace

import numpy as np
import pytest
import torch
from tiny_configs import TINY_ENCODER, TINY_FLOW, TINY_FLOW_ONE_LEVEL, TINY_SCORER

from crowdfm.errors import ConfigError
from crowdfm.models.flow import FlowModel, FlowModelConfig, sample
from crowdfm.models.frozen import FrozenEncoder, FrozenField, FrozenScorer
from crowdfm.models.inputs import observation_batch
from crowdfm.models.scorer import Scorer
from crowdfm.models.unet import UNetConfig
from crowdfm.observation import Observation

CROSS = FlowModelConfig(encoder=TINY_ENCODER, unet=UNetConfig(channels=(16, 32), time_dim=8, cross_attention=True))


def scenes(n: int) -> list[Observation]:
    rng = np.random.default_rng(n)
    out = []
    for _ in range(n):
        obs = Observation.empty(goal=(5.0, rng.uniform(-2, 2)), velocity=(rng.uniform(0, 1), 0.0))
        obs.points[:5] = rng.uniform(-3, 3, (5, 2))
        obs.points_mask[:5] = True
        obs.peds[0] = [2.0, 1.0, 0.0, -0.5]
        obs.peds_mask[0] = True
        out.append(obs)
    return out


@pytest.mark.parametrize("config", [TINY_FLOW, TINY_FLOW_ONE_LEVEL, CROSS], ids=["two-level", "one-level", "cross"])
@pytest.mark.parametrize("batch,draws", [(1, 64), (2, 3)])
def test_frozen_field_matches_the_eager_velocity(config, batch, draws):
    torch.manual_seed(0)
    model = FlowModel(config).eval()
    context = model.encode(observation_batch(scenes(batch)))
    frozen = FrozenField(model)
    with torch.inference_mode():
        for tau in (0.0, 0.37, torch.tensor(0.8), 1.0):  # one trace serves every tau (tau is an input, not a constant)
            z = torch.randn(batch * draws, 2, 11)
            torch.testing.assert_close(frozen(z, tau, context), model.velocity(z, tau, context), rtol=1e-5, atol=1e-5)
    assert len(frozen._unet.copies) == 1


def test_frozen_samples_equal_eager_samples_and_one_copy_per_shape():
    torch.manual_seed(1)
    model = FlowModel(TINY_FLOW).eval()
    frozen = FrozenField(model)
    for k in (4, 7):
        context = model.encode(observation_batch(scenes(1)))
        eager = sample(model, context, k, steps=3, generator=torch.Generator().manual_seed(k), solver="heun")
        fast = sample(model, context, k, steps=3, generator=torch.Generator().manual_seed(k), solver="heun",
                      velocity=frozen)
        torch.testing.assert_close(fast, eager, rtol=1e-5, atol=1e-5)
    assert len(frozen._unet.copies) == 2  # K = 4 and K = 7


def test_frozen_modules_refuse_a_training_model():
    for frozen in (FrozenField, FrozenEncoder):
        with pytest.raises(ConfigError, match="eval-mode"):
            frozen(FlowModel(TINY_FLOW).train())
    with pytest.raises(ConfigError, match="eval-mode"):
        FrozenScorer(Scorer(TINY_SCORER).train())


def varied_scenes() -> list[Observation]:
    """Observations the trace never saw: empty sets, full sets, a few of each, other velocities."""
    full = Observation.empty(goal=(4.0, -1.0), velocity=(0.9, 0.1))
    full.points_mask[:] = True
    full.points[:] = np.random.default_rng(5).uniform(-4, 4, full.points.shape)
    full.peds_mask[:] = True
    full.peds[:] = np.random.default_rng(6).uniform(-3, 3, full.peds.shape)
    return [Observation.empty(), full, *scenes(3)]


def test_frozen_encoder_matches_the_eager_one_on_unseen_masks():
    torch.manual_seed(2)
    model = FlowModel(TINY_FLOW).eval()
    encode = FrozenEncoder(model)
    with torch.inference_mode():
        for obs in varied_scenes():  # one trace (one shape), every mask pattern
            inputs = observation_batch([obs])
            got, want = encode(inputs), model.encode(inputs)
            torch.testing.assert_close(got.tokens, want.tokens, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(got.pooled, want.pooled, rtol=1e-5, atol=1e-5)
    assert len(encode._encode.copies) == 1


@pytest.mark.parametrize("relative", [False, True])
def test_frozen_scorer_matches_the_eager_one(relative):
    torch.manual_seed(3)
    scorer = Scorer(replace(TINY_SCORER, relative_to_velocity=relative)).eval()
    score = FrozenScorer(scorer)
    rng = np.random.default_rng(0)
    with torch.inference_mode():
        for obs in varied_scenes():
            candidates = torch.as_tensor(rng.normal(0, 1, (1, 6, 2, 11)), dtype=torch.float32)
            inputs = observation_batch([obs])
            torch.testing.assert_close(score(inputs, candidates), scorer(inputs, candidates), rtol=1e-5, atol=1e-5)
    assert len(score._score.copies) == 1
