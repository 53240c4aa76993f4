"""The frozen TorchScript vector field against the eager model (float rounding at most)."""

import numpy as np
import pytest
import torch
from tiny_configs import TINY_ENCODER, TINY_FLOW, TINY_FLOW_ONE_LEVEL

from crowdfm.errors import ConfigError
from crowdfm.models.flow import FlowModel, FlowModelConfig, sample
from crowdfm.models.frozen import FrozenField
from crowdfm.models.inputs import observation_batch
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
    assert len(frozen._frozen) == 1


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
    assert len(frozen._frozen) == 2  # K = 4 and K = 7


def test_frozen_field_refuses_a_training_model():
    with pytest.raises(ConfigError, match="eval-mode"):
        FrozenField(FlowModel(TINY_FLOW).train())
