"""The Crowd-FM planners (cfm, cfm-noguide, crowdfm, crowdfm-scorer) through the planner protocol, with a tiny
random-init flow model whose normaliser is fitted to straight-line trajectories (samples look like paths in
metres, so collisions, guidance and projection act as they do with trained weights)."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from crowdfm.errors import CheckpointError, CrowdFMError
from crowdfm.models.checkpoint import save_model
from crowdfm.models.encoders import EncoderConfig
from crowdfm.models.flow import FlowModel, FlowModelConfig
from crowdfm.planning.guidance import CollisionGuidance, GuidanceConfig
from crowdfm.planning.obstacles import build_obstacles
from crowdfm.models.inputs import observation_batch
from crowdfm.models.unet import UNetConfig
from crowdfm.observation import Observation
from crowdfm.planning.base import Plan, Planner, available_planners, make_planner
from crowdfm.planning.controller import Controller, ControllerConfig
from crowdfm.planning.crowdfm_planner import CrowdFMConfig
from crowdfm.trajectory import DEFAULT_BASIS

VARIANTS = ("cfm", "cfm-noguide", "crowdfm", "crowdfm-scorer")
PROJECTED = ("crowdfm", "crowdfm-scorer")
TINY = FlowModelConfig(encoder=EncoderConfig(d_model=16, point_hidden=16, fusion_layers=1),
                       unet=UNetConfig(channels=(16,), time_dim=8))
K = 16


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> str:
    """A random-init tiny model, normaliser fitted to straight lines at 0.3-1 m/s within +-0.6 rad of +x."""
    torch.manual_seed(0)
    model = FlowModel(TINY)
    rng = np.random.default_rng(0)
    speeds, angles = rng.uniform(0.3, 1.0, 256), rng.uniform(-0.6, 0.6, 256)
    lines = np.stack([DEFAULT_BASIS.straight_line(np.zeros(2), s * np.array([np.cos(a), np.sin(a)]))
                      for s, a in zip(speeds, angles)])  # (256, 2, 11)
    model.normalizer.fit(torch.as_tensor(lines, dtype=torch.float32), observation_batch([crowded()]))
    return str(save_model(model, tmp_path_factory.mktemp("flow")))


def planner(name: str, checkpoint: str, **changes):
    """The registered variant `name` (its own projection/guidance/selector) with these fields changed."""
    return make_planner(name, checkpoint=checkpoint, num_samples=K, steps=3, **changes)


def crowded(seed: int = 0) -> Observation:
    """Points and pedestrians around the robot, moving forward at 0.6 m/s."""
    rng = np.random.default_rng(seed)
    obs = Observation.empty(goal=(6.0, 1.0), velocity=(0.6, 0.0))
    obs.acceleration[:] = (0.1, -0.05)
    obs.points[:60] = rng.uniform(-5, 5, (60, 2))
    obs.points_mask[:60] = True
    obs.peds[:6] = np.concatenate([rng.uniform(-4, 4, (6, 2)), rng.normal(size=(6, 2))], axis=1)
    obs.peds_mask[:6] = True
    return obs


def assert_valid_plan(plan: Plan, k: int | None = None) -> None:
    k = K + int(plan.evasive) if k is None else k  # an evasive choice comes with the straight stop as candidate K
    assert plan.coeffs.shape == (2, 11) and plan.waypoints.shape == (DEFAULT_BASIS.num_samples, 2)
    assert plan.candidates.shape == (k, 2, 11) and plan.costs.shape == (k,)
    assert np.all(np.isfinite(plan.coeffs)) and np.all(np.isfinite(plan.candidates))
    np.testing.assert_array_equal(plan.coeffs, plan.candidates[plan.chosen])
    np.testing.assert_allclose(plan.waypoints, DEFAULT_BASIS.positions(plan.coeffs), atol=1e-5)
    assert plan.safe == (plan.info["num_collision_free"] > 0)


def test_every_variant_is_registered_and_plans_through_the_protocol(checkpoint):
    assert set(VARIANTS) <= set(available_planners())
    controller = Controller(ControllerConfig())
    for name in VARIANTS:
        p = planner(name, checkpoint)
        assert isinstance(p, Planner) and p.name == name
        p.reset()
        plan = p.plan(crowded())
        assert_valid_plan(plan)
        assert set(plan.timings) == {"encode", "flow", "projection", "selection", "total"}
        assert all(v >= 0 for v in plan.timings.values())
        assert sum(plan.timings[s] for s in ("encode", "flow", "projection", "selection")) <= plan.timings["total"] + 1e-6
        v, omega = controller.command(plan)
        assert np.isfinite(v) and np.isfinite(omega)


def test_variants_differ_as_documented(checkpoint):
    """cfm and cfm-noguide draw the same noise; guidance moves the samples; the projection changes them again."""
    plans = {name: planner(name, checkpoint).plan(crowded()) for name in VARIANTS}
    assert not np.allclose(plans["cfm"].candidates, plans["cfm-noguide"].candidates, atol=1e-3)
    assert not np.allclose(plans["cfm"].candidates, plans["crowdfm"].candidates, atol=1e-3)
    np.testing.assert_allclose(plans["crowdfm"].candidates, plans["crowdfm-scorer"].candidates, atol=1e-6)
    assert plans["cfm"].info["residual"] == 0.0 and plans["crowdfm"].info["residual"] >= 0.0


@pytest.mark.parametrize("case", ["nan_points", "nan_peds", "no_points", "no_peds", "empty"])
def test_degenerate_observations_give_finite_plans(checkpoint, case):
    obs = crowded()
    if case == "nan_points":
        obs.points[[0, 5, 9]] = np.nan
    elif case == "nan_peds":
        obs.peds[1, 2] = np.inf
    elif case in ("no_points", "empty"):
        obs.points_mask[:] = False
    if case in ("no_peds", "empty"):
        obs.peds_mask[:] = False
    for name in ("cfm", "crowdfm", "crowdfm-scorer"):
        plan = planner(name, checkpoint).plan(obs)
        assert_valid_plan(plan)
        assert np.isfinite(plan.info["residual"])
    if case == "empty":
        assert plan.safe and plan.info["clearance"] == np.inf


@pytest.mark.parametrize("field", ["velocity", "acceleration", "heading", "goal"])
def test_non_finite_robot_state_raises_naming_the_field(checkpoint, field):
    obs = crowded()
    getattr(obs, field)[0] = np.nan
    with pytest.raises(CrowdFMError, match=field):
        planner("crowdfm", checkpoint).plan(obs)


def test_boxed_in_robot_is_not_safe(checkpoint):
    """A ring of points 0.2 m from the robot: every trajectory starts inside the 0.4 m point clearance."""
    obs = Observation.empty(velocity=(0.3, 0.0))
    angles = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    obs.points[:] = 0.2 * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    obs.points_mask[:] = True
    for name in VARIANTS:
        plan = planner(name, checkpoint).plan(obs)
        assert_valid_plan(plan)
        assert plan.safe is False and plan.info["num_collision_free"] == 0
        assert plan.info["clearance"] < -0.1


def test_plan_is_deterministic_after_reset(checkpoint):
    for name in ("cfm", "crowdfm"):
        p = planner(name, checkpoint, seed=7)
        first = p.plan(crowded())
        second = p.plan(crowded())  # the generator has moved on: other samples
        assert not np.allclose(first.candidates, second.candidates)
        p.reset()
        again = p.plan(crowded())
        np.testing.assert_array_equal(first.candidates, again.candidates)
        assert first.chosen == again.chosen
        other = planner(name, checkpoint, seed=8).plan(crowded())
        assert not np.allclose(first.candidates, other.candidates)


@pytest.mark.parametrize("velocity,acceleration", [((0.6, 0.0), (0.1, -0.05)), ((0.0, 0.0), (0.0, 0.0)), ((0.95, 0.2), (-0.4, 0.3))])
def test_projected_candidates_meet_the_initial_conditions(checkpoint, velocity, acceleration):
    obs = crowded(seed=3)
    obs.velocity[:], obs.acceleration[:] = velocity, acceleration
    for name in PROJECTED:
        # (K, 2, 11): the projected ones; when nothing is free the evasion's options (the straight stop, a fit
        # that is not projected) follow them
        cands = planner(name, checkpoint).plan(obs).candidates[:K].astype(np.float64)
        np.testing.assert_allclose(cands @ DEFAULT_BASIS.P[0], 0.0, atol=1e-4)  # (K, 2) start at the origin
        np.testing.assert_allclose(cands @ DEFAULT_BASIS.Pdot[0], np.broadcast_to(velocity, (K, 2)), atol=1e-4)
        np.testing.assert_allclose(cands @ DEFAULT_BASIS.Pddot[0], np.broadcast_to(acceleration, (K, 2)), atol=1e-3)
    raw = planner("cfm", checkpoint).plan(obs).candidates.astype(np.float64)
    assert np.abs(raw @ DEFAULT_BASIS.Pdot[0] - np.asarray(velocity)).max() > 1e-2  # only the projection pins them


def test_missing_checkpoint_raises_naming_the_folder(tmp_path):
    missing = tmp_path / "no_such_run"
    for name in VARIANTS:
        with pytest.raises(CheckpointError, match="no_such_run"):
            planner(name, str(missing))


def test_guidance_lowers_the_collision_cost_of_the_candidates(checkpoint):
    """Pedestrians and points on the straight-ahead corridor: with the same noise, the guided samples
    (cfm) have a lower guidance hinge than the unguided ones (cfm-noguide), sample by sample on average."""
    obs = Observation.empty(goal=(6.0, 0.0), velocity=(0.6, 0.0))
    xs = np.linspace(0.8, 4.0, 40)
    obs.points[:40] = np.stack([xs, np.zeros(40)], axis=1)
    obs.points_mask[:40] = True
    obs.peds[:3] = [[2.0, 0.8, 0.0, -0.2], [3.0, -0.6, 0.0, 0.1], [1.5, 0.3, 0.2, 0.0]]
    obs.peds_mask[:3] = True
    config = GuidanceConfig()
    near = build_obstacles(obs, config.max_points, None)
    cost = CollisionGuidance(config, near, CrowdFMConfig().safety.distance(near, "guidance", CrowdFMConfig().robot)).cost
    guided = planner("cfm", checkpoint, guidance=config).plan(obs).candidates
    plain = planner("cfm-noguide", checkpoint).plan(obs).candidates
    l_guided = cost(torch.as_tensor(guided)[None])[0]  # (K,)
    l_plain = cost(torch.as_tensor(plain)[None])[0]
    assert float(l_plain.mean()) > 0.05  # the scene does put the unguided samples in the hinge
    assert float(l_guided.mean()) < 0.7 * float(l_plain.mean())
    assert float((l_guided <= l_plain + 1e-6).float().mean()) >= 0.75
    stronger = planner("cfm", checkpoint, guidance=GuidanceConfig(scale=300.0)).plan(obs).candidates
    weaker = planner("cfm", checkpoint, guidance=GuidanceConfig(scale=30.0)).plan(obs).candidates
    l_strong, l_weak = (float(cost(torch.as_tensor(c)[None]).mean()) for c in (stronger, weaker))
    assert l_strong < float(l_guided.mean()) < l_weak < float(l_plain.mean())  # monotone in lambda



def test_endpoint_guidance_reaches_the_sampler_and_lowers_the_cost(checkpoint):
    """GuidanceConfig(at="endpoint") is what the planner's sampler uses: its candidates differ from the default's
    on the same noise, and they too have a lower guidance hinge than the unguided ones."""
    obs = Observation.empty(goal=(6.0, 0.0), velocity=(0.6, 0.0))
    xs = np.linspace(0.8, 4.0, 40)
    obs.points[:40] = np.stack([xs, np.zeros(40)], axis=1)
    obs.points_mask[:40] = True
    config = GuidanceConfig(at="endpoint")
    near = build_obstacles(obs, config.max_points, None)
    cost = CollisionGuidance(config, near, CrowdFMConfig().safety.distance(near, "guidance", CrowdFMConfig().robot)).cost
    endpoint = planner("cfm", checkpoint, guidance=config).plan(obs).candidates
    current = planner("cfm", checkpoint, guidance=GuidanceConfig()).plan(obs).candidates
    plain = planner("cfm-noguide", checkpoint).plan(obs).candidates
    assert not np.allclose(endpoint, current)
    l_end, l_plain = (float(cost(torch.as_tensor(c)[None]).mean()) for c in (endpoint, plain))
    assert l_plain > 0.05 and l_end < 0.7 * l_plain

def test_selector_cost_selects_by_the_cost_function_by_every_route(checkpoint):
    """`crowdfm-scorer` configured with selector="cost" ranks by J, whether the config, a keyword or the command
    line's --planner-config says so; its default is the scorer, `crowdfm`'s the cost function (SELECTOR_CHOICE)."""
    from crowdfm.eval.runner import build_planner

    obs = crowded()
    routes = {
        "config": make_planner("crowdfm-scorer", config=CrowdFMConfig(checkpoint=checkpoint, num_samples=K, steps=3)),
        "keyword": make_planner("crowdfm-scorer", checkpoint=checkpoint, num_samples=K, steps=3, selector="cost"),
        "command line": build_planner("crowdfm-scorer", {"checkpoint": checkpoint, "num_samples": K, "steps": 3,
                                                  "selector": "cost"}),
    }
    for route, p in routes.items():
        assert p.config.selector == "cost" and p.scorer is None, route
        p.reset()
        plan = p.plan(obs)
        p.reset()  # the same noise again: the same candidates and residuals
        xi, residual, _ = p.candidates(obs.sanitized())
        J = p.cost.score(xi, residual, p.cost.scene(obs.sanitized()))
        np.testing.assert_allclose(plan.candidates, xi.numpy(), err_msg=route)
        np.testing.assert_allclose(plan.costs, J.numpy(), rtol=1e-6, err_msg=route)
    assert make_planner("crowdfm-scorer", checkpoint=checkpoint).config.selector == "scorer"
    default = make_planner("crowdfm", checkpoint=checkpoint)
    assert default.config.selector == "cost" and default.scorer is None


def test_evade_tier_picks_the_clearest_option_and_marks_it_evasive(checkpoint):
    """A pedestrian walking straight at the robot and a wall of points beside it block every candidate over the
    horizon; with safety.evade the choice is the largest evasion score (candidates and the straight stop) and is
    marked evasive; without it, the best-ranked candidate, not evasive."""
    from crowdfm.planning.selection import SafetyModel

    obs = Observation.empty(goal=(6.0, 0.0), velocity=(0.8, 0.0))
    obs.points[:60] = np.stack([np.linspace(0.5, 6.0, 60), np.full(60, 0.7)], axis=1)
    obs.points[60:100] = np.stack([np.linspace(0.5, 6.0, 40), np.full(40, -0.7)], axis=1)
    obs.points_mask[:] = True
    obs.peds[0] = [2.5, 0.0, -1.0, 0.0]
    obs.peds_mask[0] = True
    plain = planner("crowdfm", checkpoint, safety=SafetyModel()).plan(obs)
    assert plain.info["tier"] == "rank" and not plain.evasive
    p = planner("crowdfm", checkpoint, safety=SafetyModel(evade=True))
    plan = p.plan(obs)
    assert plan.info["tier"] == "evade" and plan.evasive and len(plan.candidates) == K + 1
    scene = p.cost.scene(obs.sanitized())
    score = p.cost.evasion(torch.as_tensor(plan.candidates), scene)
    assert plan.chosen == int(torch.argmax(score))
    assert plan.info["option"] == ("candidate" if plan.chosen < K else "stop")
    escaping = planner("crowdfm", checkpoint, safety=SafetyModel(evade=True, escapes=True)).plan(obs)
    assert escaping.info["tier"] == "evade" and len(escaping.candidates) > K + 1  # the escape manoeuvres joined
    assert escaping.info["option"] in ("candidate", "escape", "stop")


def test_frozen_and_eager_networks_plan_alike(checkpoint):
    """`freeze` (the default: encoder, U-Net and scorer frozen) changes nothing but float rounding: same
    candidates, same choice, same scores."""
    for name in ("cfm", "crowdfm-scorer"):
        frozen, eager = planner(name, checkpoint), planner(name, checkpoint, freeze=False)
        assert frozen.velocity is not None and eager.velocity is None
        for seed in range(3):
            a, b = frozen.plan(crowded(seed)), eager.plan(crowded(seed))
            np.testing.assert_allclose(a.candidates, b.candidates, atol=1e-4)
            np.testing.assert_allclose(a.costs, b.costs, rtol=1e-4, atol=1e-4)
            assert a.chosen == b.chosen


@pytest.mark.parametrize("solver,schedule", [("heun", "uniform"), ("midpoint", "late"), ("ab2", "early")])
def test_other_ode_solvers_plan_through_the_config(checkpoint, solver, schedule):
    p = make_planner("crowdfm", checkpoint=checkpoint, num_samples=K, steps=2, solver=solver, schedule=schedule)
    plan = p.plan(crowded())
    assert_valid_plan(plan)
    euler = make_planner("crowdfm", checkpoint=checkpoint, num_samples=K, steps=2).plan(crowded())
    assert not np.allclose(plan.candidates, euler.candidates)


@pytest.mark.parametrize("field,value,message", [("solver", "rk4", "solver must be one of"),
                                                 ("schedule", "cosine", "schedule must be one of"),
                                                 ("freeze", 1, "freeze must be True or False")])
def test_bad_solver_settings_are_named(field, value, message):
    from crowdfm.errors import ConfigError

    with pytest.raises(ConfigError, match=message):
        CrowdFMConfig(**{field: value})


def test_split_over_threads_plans_alike(checkpoint):
    """`split` runs parts of the K candidates on other threads from one noise draw: the same plan."""
    for name in ("cfm", "crowdfm"):
        one, two = planner(name, checkpoint), planner(name, checkpoint, split=3)
        for seed in range(2):
            a, b = one.plan(crowded(seed)), two.plan(crowded(seed))
            np.testing.assert_allclose(a.candidates, b.candidates, atol=1e-5)
            assert a.chosen == b.chosen
    from crowdfm.errors import ConfigError

    with pytest.raises(ConfigError, match="split must be at most num_samples"):
        CrowdFMConfig(num_samples=4, split=5)
    with pytest.raises(ConfigError, match="split must be an integer"):
        CrowdFMConfig(split=0)


def test_the_full_pipeline_uses_the_measured_safety_model_and_vanilla_cfm_the_plain_one(checkpoint):
    """crowdfm and crowdfm-scorer share CROWDFM_SAFETY (chosen by the paired 50-seed runs in the README); the flow-only
    baselines keep SafetyModel()'s defaults; a planner-config override still replaces a field of it."""
    from crowdfm.planning.crowdfm_planner import CROWDFM_SAFETY
    from crowdfm.planning.selection import SafetyModel

    assert CROWDFM_SAFETY != SafetyModel() and CROWDFM_SAFETY.evade and CROWDFM_SAFETY.ghost_radius > 0
    assert CROWDFM_SAFETY.ped_growth == 0.2 and SafetyModel().ped_growth == 0.0
    for name in ("crowdfm", "crowdfm-scorer"):
        assert planner(name, checkpoint).config.safety == CROWDFM_SAFETY
    for name in ("cfm", "cfm-noguide"):
        assert planner(name, checkpoint).config.safety == SafetyModel()
    from crowdfm.eval.runner import build_planner

    built = build_planner("crowdfm", {"safety.evade": False})
    assert built.config.safety.evade is False and built.config.safety.ghost_radius == CROWDFM_SAFETY.ghost_radius


def test_keep_going_makes_the_last_candidate_the_constant_velocity_path(checkpoint):
    obs = crowded().sanitized()
    plain, _, _ = planner("cfm-noguide", checkpoint).candidates(obs)
    kept, _, _ = planner("cfm-noguide", checkpoint, keep_going=True).candidates(obs)  # no guidance, no projection
    np.testing.assert_allclose(kept[-1].numpy(), DEFAULT_BASIS.straight_line(np.zeros(2), obs.velocity), atol=1e-6)
    torch.testing.assert_close(kept[:-1], plain[:-1])  # the same noise: the other K - 1 samples unchanged
    projected, residual, _ = planner("crowdfm", checkpoint, keep_going=True).candidates(obs)
    assert projected.shape == (K, 2, 11) and torch.isfinite(projected).all() and residual.shape == (K,)
    standing = replace(obs, velocity=np.zeros(2, np.float32))
    torch.testing.assert_close(planner("cfm-noguide", checkpoint, keep_going=True).candidates(standing)[0],
                               planner("cfm-noguide", checkpoint).candidates(standing)[0])  # standing: no such candidate
    with pytest.raises(Exception, match="keep_going"):
        CrowdFMConfig(keep_going="yes")
