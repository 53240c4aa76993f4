"""Golden outputs of the CrowdSurfer weights of the README (`crowdfm train-crowdsurfer ... --vqvae-steps 6000
--prior-steps 6000`, SHA-256 847486e5...) when they are placed in `src/crowdfm/weights/crowdsurfer/`: a refactor
that changes what the prior draws and the VQ-VAE decodes for a fixed seed fails here. The package does not ship
them (20 MB: over the repository's size limit for a tracked file), so without them these tests skip. After
deliberately retraining, regenerate the numbers with `golden_crowdsurfer_endpoints()` (and say so in the commit)."""

import numpy as np
import pytest
import torch

from crowdfm.observation import Observation
from crowdfm.planning.base import make_planner
from crowdfm.planning.crowdsurfer_planner import SHIPPED_CROWDSURFER

pytestmark = pytest.mark.skipif(not (SHIPPED_CROWDSURFER / "model.safetensors").exists(),
                                reason="no CrowdSurfer weights in the package (train them: README)")

GOLDEN = [[4.36192, 0.45707], [4.13194, 0.68471], [4.22986, 0.77262], [1.75789, 0.37002]]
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
    assert (SHIPPED_CROWDSURFER / "model.safetensors").stat().st_size < 25e6  # 5.0 M parameters in float32: the sizes
    plan = make_planner("crowdsurfer").plan(Observation.empty(goal=(6.0, 0.0)))
    assert plan.safe and np.all(np.isfinite(plan.coeffs))
    assert plan.waypoints[-1, 0] > 1.0  # open space: it goes forward, towards the goal
    assert plan.command[0] > 0.0
