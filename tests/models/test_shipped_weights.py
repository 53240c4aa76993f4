"""Golden outputs of the shipped flow weights: a refactor that changes what the shipped model samples for a fixed
seed fails here. After deliberately retraining the weights, regenerate the numbers with the snippet in
`golden_endpoints` / `golden_logits` (and say so in the commit)."""

import numpy as np
import pytest
import torch

from crowdfm.models.checkpoint import load_model
from crowdfm.models.flow import draw_noise, sample
from crowdfm.models.inputs import observation_batch
from crowdfm.observation import Observation
from crowdfm.models.scorer_checkpoint import load_scorer
from crowdfm.planning.crowdfm_planner import SHIPPED_FLOW, SHIPPED_REFLOW, SHIPPED_SCORER, CrowdFMConfig
from crowdfm.planning.guidance import CollisionGuidance, GuidanceConfig
from crowdfm.planning.obstacles import build_obstacles
from crowdfm.trajectory import DEFAULT_BASIS

GOLDEN = {  # guidance scale -> end points (K=4, 2) of the samples for generator seed 0
    0.0: [[2.07779, 0.26840], [3.22116, 0.60634], [2.76768, 0.62164], [4.69749, 0.90290]],
    100.0: [[3.02105, 0.10732], [3.35229, 0.62151], [3.26129, 0.70644], [4.70597, 0.84564]],
}


def golden_observation() -> Observation:
    """Three points ahead, a pedestrian crossing from the left, the robot at 0.5 m/s."""
    obs = Observation.empty(goal=(6.0, 1.0), velocity=(0.5, 0.0))
    obs.points[:3] = [[2.0, 0.0], [2.0, 0.2], [2.0, -0.2]]
    obs.points_mask[:3] = True
    obs.peds[0] = [3.0, 2.0, 0.0, -0.8]
    obs.peds_mask[0] = True
    return obs


def golden_endpoints(scale: float) -> np.ndarray:
    obs = golden_observation()
    model = load_model(SHIPPED_FLOW).eval()
    inputs = observation_batch([obs])
    config = CrowdFMConfig(guidance=GuidanceConfig(scale=scale))
    near = build_obstacles(obs, config.guidance.max_points, None)  # as the planner builds its guidance
    guidance = CollisionGuidance(config.guidance, near, config.safety.distance(near, "guidance", config.robot)) if scale else None
    xi = sample(model, model.encode(inputs), 4, steps=5, generator=torch.Generator().manual_seed(0), guidance=guidance)
    return xi[0, :, :, -1].numpy()


@pytest.mark.parametrize("scale", sorted(GOLDEN))
def test_shipped_flow_samples_are_pinned(scale):
    np.testing.assert_allclose(golden_endpoints(scale), GOLDEN[scale], atol=2e-3)


SCORER_GOLDEN = [-9.7252, -9.0239, -11.0919, -3.8902]  # logits of the shipped scorer for the 4 candidates of `golden_logits`


def golden_logits() -> np.ndarray:
    """The shipped scorer on a fixed scene: 4 straight candidates (ahead, into a pedestrian's path, left, short)."""
    obs = Observation.empty(goal=(6.0, 0.0), velocity=(0.8, 0.0))
    obs.peds[0] = [3.0, 1.5, 0.0, -0.6]
    obs.peds_mask[0] = True
    ends = [(4.0, 0.0), (4.0, 1.0), (3.0, 2.5), (1.5, 0.0)]
    candidates = np.stack([DEFAULT_BASIS.straight_line((0.0, 0.0), e) for e in ends])[None]  # (1, 4, 2, 11)
    scorer = load_scorer(SHIPPED_SCORER)
    with torch.no_grad():
        return scorer(observation_batch([obs]), torch.as_tensor(candidates, dtype=torch.float32))[0].numpy()


def test_shipped_scorer_logits_are_pinned():
    np.testing.assert_allclose(golden_logits(), SCORER_GOLDEN, atol=2e-3)


def test_shipped_weights_are_small_and_load_through_the_planner():
    from crowdfm.planning.base import make_planner

    assert (SHIPPED_FLOW / "model.safetensors").stat().st_size < 5e6
    plan = make_planner("crowdfm").plan(Observation.empty())
    assert plan.safe and np.all(np.isfinite(plan.coeffs))
    scored = make_planner("crowdfm-scorer")  # the shipped scorer loads too
    assert scored.scorer is not None and scored.plan(Observation.empty()).safe
    assert plan.waypoints[-1, 0] > 1.0  # open space: it goes forward, towards the goal


def test_the_reflowed_flow_gives_the_5_step_samples_in_2_steps():
    """What the reflow is for (`crowdfm-fast`): from the same noise, the shipped reflowed flow at 2 Euler steps lands
    within 0.1 m (mean waypoint distance) of every sample of the shipped flow at 5 steps; the shipped flow itself at
    2 steps does not (median 0.13 m, up to 0.42 m when this was written)."""
    obs = golden_observation()
    teacher, student = load_model(SHIPPED_FLOW).eval(), load_model(SHIPPED_REFLOW).eval()
    inputs = observation_batch([obs])
    noise = draw_noise(teacher, 64, torch.Generator().manual_seed(0))
    with torch.no_grad():
        def positions(model, steps):
            xi = sample(model, model.encode(inputs), 64, steps=steps, generator=None, noise=noise)[0]  # (64, 2, n+1)
            return DEFAULT_BASIS.positions(xi.numpy())  # (64, N, 2)

        reference = positions(teacher, 5)
        reflowed = np.linalg.norm(positions(student, 2) - reference, axis=-1).mean(axis=-1)  # (64,)
        teacher_2 = np.linalg.norm(positions(teacher, 2) - reference, axis=-1).mean(axis=-1)
    assert reflowed.max() < 0.1
    assert np.median(teacher_2) > 0.1


def test_crowdfm_fast_is_crowdfm_with_the_reflowed_flow_at_2_steps():
    from crowdfm.planning.base import make_planner
    from crowdfm.planning.crowdfm_planner import FAST_CHOICE

    assert (SHIPPED_REFLOW / "model.safetensors").stat().st_size < 5e6
    fast, full = make_planner("crowdfm-fast"), make_planner("crowdfm")
    assert fast.config.steps == 2 and fast.config.checkpoint == str(SHIPPED_REFLOW)
    assert fast.config == CrowdFMConfig(**{**full.config.__dict__, **FAST_CHOICE})
    plan = fast.plan(Observation.empty())
    assert plan.safe and plan.waypoints[-1, 0] > 1.0  # open space: forward, towards the goal
