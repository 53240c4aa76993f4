"""Golden outputs of the shipped CrowdSurfer weights (`src/crowdfm/weights/crowdsurfer/`: the int8 copy, made by
`crowdfm quantize-checkpoint`, of the README's `crowdfm train-crowdsurfer ... --vqvae-steps 6000 --prior-steps 6000`,
float32 SHA-256 847486e5...): a refactor that changes what the prior draws and the VQ-VAE decodes for a fixed seed
fails here. The float32 original gives the same codes and end points within 1 mm of these. After deliberately
retraining, regenerate the numbers with `golden_crowdsurfer_endpoints()` (and say so in the commit). A checkout
without the weights skips these tests."""

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from crowdfm.models.quantize import is_quantized
from crowdfm.observation import Observation
from crowdfm.planning.base import make_planner
from crowdfm.planning.crowdsurfer_planner import SHIPPED_CROWDSURFER

pytestmark = pytest.mark.skipif(not (SHIPPED_CROWDSURFER / "model.safetensors").exists(),
                                reason="no CrowdSurfer weights in this checkout")

GOLDEN = [[4.36276, 0.45769], [4.13235, 0.68443], [4.22978, 0.77312], [1.75872, 0.37015]]
"""end points (K=4, 2) of the decoded prior samples for generator seed 0"""


def golden_observation() -> Observation:
    """A wall segment ahead, a pedestrian crossing from the left, the goal ahead and slightly left."""
    obs = Observation.empty(goal=(6.0, 1.0), velocity=(0.5, 0.0))
    obs.points[:3] = [[2.0, 0.0], [2.0, 0.2], [2.0, -0.2]]
    obs.points_mask[:3] = True
    obs.peds[0] = [3.0, 2.0, 0.0, -0.8]
    obs.peds_mask[0] = True
    return obs


def golden_crowdsurfer_endpoints() -> np.ndarray:
    planner = make_planner("crowdsurfer", num_samples=4)
    obs = golden_observation()
    planner.history.push(obs.peds, obs.peds_mask)
    inputs = planner.inputs(obs, planner.history.window())
    xi = planner.model.sample(inputs, 4, torch.Generator().manual_seed(0))  # (1, 4, 2, n+1)
    return xi[0, :, :, -1].numpy()


def test_shipped_crowdsurfer_samples_are_pinned():
    np.testing.assert_allclose(golden_crowdsurfer_endpoints(), GOLDEN, atol=2e-3)


def test_shipped_crowdsurfer_is_small_and_plans_forward_in_open_space():
    assert (SHIPPED_CROWDSURFER / "model.safetensors").stat().st_size < 6.5e6  # 5.0 M parameters, 4.8 M of them int8
    assert is_quantized(load_file(str(SHIPPED_CROWDSURFER / "model.safetensors")))
    plan = make_planner("crowdsurfer").plan(Observation.empty(goal=(6.0, 0.0)))
    assert plan.safe and np.all(np.isfinite(plan.coeffs))
    assert plan.waypoints[-1, 0] > 1.0  # open space: it goes forward, towards the goal
    assert plan.command[0] > 0.0
