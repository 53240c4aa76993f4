"""Scorer checkpoints: round trip, mismatch errors that name the field or tensor, and the `crowdfm` planner
selecting with a saved scorer."""

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from crowdfm.errors import CheckpointError
from crowdfm.models.checkpoint import save_model
from crowdfm.models.encoders import EncoderConfig
from crowdfm.models.flow import FlowModel
from crowdfm.models.inputs import observation_batch
from crowdfm.models.scorer import Scorer, ScorerConfig
from crowdfm.models.scorer_checkpoint import load_scorer, load_scorer_config, load_scorer_meta, save_scorer
from crowdfm.observation import Observation
from crowdfm.planning.base import make_planner
from crowdfm.planning.crowdfm_planner import CrowdFMConfig

from tiny_configs import TINY_ENCODER as ENCODER, TINY_FLOW_ONE_LEVEL, TINY_SCORER as TINY



def crowded() -> Observation:
    rng = np.random.default_rng(0)
    obs = Observation.empty(goal=(6.0, 1.0), velocity=(0.6, 0.0))
    obs.points[:30] = rng.uniform(-5, 5, (30, 2))
    obs.points_mask[:30] = True
    obs.peds[:4] = np.concatenate([rng.uniform(-4, 4, (4, 2)), rng.normal(size=(4, 2))], axis=1)
    obs.peds_mask[:4] = True
    return obs


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    scorer = Scorer(TINY).eval()
    scorer.normalizer.xi_mean.uniform_()  # non-default statistics must travel too
    scorer.normalizer.peds_std.fill_(3.0)
    save_scorer(scorer, tmp_path / "scorer", meta={"scenes": ["eth", "zara"], "flow": "abc"})
    return scorer, tmp_path / "scorer"


def test_round_trip_preserves_config_weights_logits_and_meta(saved):
    scorer, folder = saved
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors"]
    loaded = load_scorer(folder, expected=TINY)
    assert loaded.config == TINY and not loaded.training
    for name, value in scorer.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[name]), name
    inputs = observation_batch([crowded(), Observation.empty()])
    candidates = torch.randn(2, 5, 2, 11, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        assert torch.equal(scorer(inputs, candidates), loaded(inputs, candidates))
    assert load_scorer_meta(folder) == {"scenes": ["eth", "zara"], "flow": "abc"}
    assert load_scorer_config(folder) == TINY


def test_config_mismatch_names_the_field_and_both_values(saved):
    _, folder = saved
    with pytest.raises(CheckpointError, match=r"checkpoint config field num_layers is 1, expected 2"):
        load_scorer(folder, expected=ScorerConfig(encoder=ENCODER, d_model=16, traj_channels=16, num_heads=4, num_layers=2))
    with pytest.raises(CheckpointError, match=r"encoder\.point_hidden is 16, expected 64"):
        load_scorer(folder, expected=ScorerConfig(encoder=EncoderConfig(d_model=16, fusion_layers=1), d_model=16,
                                                  traj_channels=16, num_heads=4, num_layers=1))


def test_tensor_mismatches_name_the_tensor(saved):
    _, folder = saved
    original = load_file(str(folder / "model.safetensors"))
    tensors = {**original, "normalizer.xi_mean": torch.zeros(2, 12)}
    save_file(tensors, str(folder / "model.safetensors"))
    with pytest.raises(CheckpointError, match=r"normalizer\.xi_mean has shape \(2, 12\), the model expects \(2, 11\)"):
        load_scorer(folder)
    save_file({k: v for k, v in original.items() if k != "head.0.weight"}, str(folder / "model.safetensors"))
    with pytest.raises(CheckpointError, match=r"lacks tensor head\.0\.weight"):
        load_scorer(folder)
    save_file({**original, "extra": torch.zeros(3)}, str(folder / "model.safetensors"))
    with pytest.raises(CheckpointError, match="unexpected tensor extra"):
        load_scorer(folder)
    (folder / "model.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_scorer(folder)


def test_bad_folders_and_configs_are_refused_clearly(saved, tmp_path):
    _, folder = saved
    with pytest.raises(CheckpointError, match="no config.json in scorer checkpoint folder .*nowhere"):
        load_scorer(tmp_path / "nowhere")
    torch.manual_seed(0)
    flow_dir = save_model(FlowModel(TINY_FLOW_ONE_LEVEL),
                          tmp_path / "flow")
    with pytest.raises(CheckpointError, match="format must be 'crowdfm.scorer/1', got 'crowdfm.flow/1'"):
        load_scorer(flow_dir)
    saved_json = json.loads((folder / "config.json").read_text())
    saved_json["config"]["encoder"]["no_such_field"] = 1
    (folder / "config.json").write_text(json.dumps(saved_json))
    with pytest.raises(CheckpointError, match="bad scorer config.*no_such_field"):
        load_scorer(folder)
    saved_json["config"]["encoder"].pop("no_such_field")
    saved_json["config"]["num_heads"] = 3
    (folder / "config.json").write_text(json.dumps(saved_json))
    with pytest.raises(CheckpointError, match="divisible by num_heads"):
        load_scorer(folder)
    (folder / "config.json").write_text("{")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_scorer(folder)


def test_crowdfm_planner_selects_with_a_saved_scorer(saved, tmp_path):
    """selector='scorer': the plan is the top-logit candidate among the collision-free ones."""
    scorer, folder = saved
    torch.manual_seed(0)
    flow_dir = save_model(FlowModel(TINY_FLOW_ONE_LEVEL),
                          tmp_path / "flow")
    config = CrowdFMConfig(checkpoint=str(flow_dir), num_samples=8, steps=2, selector="scorer", scorer_checkpoint=str(folder))
    cost = make_planner("crowdfm", config=CrowdFMConfig(checkpoint=str(flow_dir), num_samples=8, steps=2))
    for obs in (crowded(), Observation.empty(goal=(6.0, 1.0), velocity=(0.6, 0.0))):
        plan = make_planner("crowdfm", config=config).plan(obs)
        with torch.no_grad():
            logits = scorer(observation_batch([obs]), torch.as_tensor(plan.candidates)[None])[0].numpy()
        np.testing.assert_allclose(plan.costs, -logits, rtol=1e-5, atol=1e-6)
        cost.reset()
        np.testing.assert_allclose(cost.plan(obs).candidates, plan.candidates, atol=1e-6)  # same candidates
    assert plan.info["num_collision_free"] == 8 and plan.chosen == int(np.argmax(logits))  # nothing to collide with
    with pytest.raises(CheckpointError, match="no scorer weights in .*no_scorer"):
        make_planner("crowdfm", config=CrowdFMConfig(checkpoint=str(flow_dir), selector="scorer",
                                                     scorer_checkpoint=str(tmp_path / "no_scorer")))
