"""Golden outputs of the shipped flow weights: a refactor that changes what the shipped model samples for a fixed
seed fails here. After deliberately retraining the weights, regenerate the numbers with the snippet in
`golden_endpoints` (and say so in the commit)."""

import numpy as np
import pytest
import torch

from crowdfm.models.checkpoint import load_model
from crowdfm.models.flow import CollisionGuidance, GuidanceConfig, sample
from crowdfm.models.inputs import observation_batch
from crowdfm.observation import Observation
from crowdfm.planning.crowdfm_planner import SHIPPED_FLOW

GOLDEN = {  # guidance scale -> end points (K=4, 2) of the samples for generator seed 0
    0.0: [[2.15975, 0.24178], [3.40174, 0.58519], [2.97359, 0.57047], [4.71428, 0.71224]],
    100.0: [[2.73257, -0.00325], [3.36850, 0.64171], [3.26872, 0.63224], [4.67891, 0.71756]],
}


def golden_endpoints(scale: float) -> np.ndarray:
    obs = Observation.empty(goal=(6.0, 1.0), velocity=(0.5, 0.0))
    obs.points[:3] = [[2.0, 0.0], [2.0, 0.2], [2.0, -0.2]]
    obs.points_mask[:3] = True
    obs.peds[0] = [3.0, 2.0, 0.0, -0.8]
    obs.peds_mask[0] = True
    model = load_model(SHIPPED_FLOW).eval()
    inputs = observation_batch([obs])
    guidance = CollisionGuidance(GuidanceConfig(scale=scale), inputs) if scale else None
    xi = sample(model, model.encode(inputs), 4, steps=5, generator=torch.Generator().manual_seed(0), guidance=guidance)
    return xi[0, :, :, -1].numpy()


@pytest.mark.parametrize("scale", sorted(GOLDEN))
def test_shipped_flow_samples_are_pinned(scale):
    np.testing.assert_allclose(golden_endpoints(scale), GOLDEN[scale], atol=2e-3)


def test_shipped_weights_are_small_and_load_through_the_planner():
    from crowdfm.planning.base import make_planner

    assert (SHIPPED_FLOW / "model.safetensors").stat().st_size < 5e6
    plan = make_planner("crowdfm-cost").plan(Observation.empty())
    assert plan.safe and np.all(np.isfinite(plan.coeffs))
    assert plan.waypoints[-1, 0] > 1.0  # open space: it goes forward, towards the goal
