"""`crowdfm eval-crowdsurfer` end to end on a tiny dataset and two tiny checkpoints (autoregressive and factorised
priors sharing one VQ-VAE), and a closed-loop episode of `crowdfm run --planner crowdsurfer`."""

import json

import numpy as np
import pytest
import torch
from tiny_configs import TINY_CROWDSURFER

from crowdfm.cli import main as cli_main
from crowdfm.data.store import ShardStore, make_schema, stack_samples, synthetic_sample
from crowdfm.eval.crowdsurfer_quality import eval_crowdsurfer
from crowdfm.eval.flow_quality import METRICS
from crowdfm.models.crowdsurfer.checkpoint import save_crowdsurfer
from crowdfm.models.crowdsurfer.model import CrowdSurferModel, CrowdSurferModelConfig
from crowdfm.models.crowdsurfer.pixelcnn import PriorConfig


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("cs_eval")
    rng = np.random.default_rng(0)
    store = ShardStore(root / "data", schema=make_schema())
    store.meta["config"] = {"label_every": 5}
    store.append(stack_samples([synthetic_sample(rng, world=f"w{e % 2}", seed=e, step=5 * t)
                                for e in range(10) for t in range(3)]))
    torch.manual_seed(0)
    ar = CrowdSurferModel(TINY_CROWDSURFER)
    fact = CrowdSurferModel(CrowdSurferModelConfig(**{**TINY_CROWDSURFER.__dict__,
                                                      "prior": PriorConfig(channels=8, layers=3, autoregressive=False)}))
    fact.vqvae.load_state_dict(ar.vqvae.state_dict())
    save_crowdsurfer(ar, root / "ar", {"stages": ["vqvae", "prior"]})
    save_crowdsurfer(fact, root / "fact", {"stages": ["vqvae", "prior"]})
    return root


def test_eval_crowdsurfer_tables_and_json(setup):
    result = eval_crowdsurfer(str(setup / "data"), checkpoint=str(setup / "ar"), compare=(str(setup / "fact"),),
                              out=str(setup / "out"), samples=3, num_candidates=5, progress=False)
    assert list(result["models"]) == ["autoregressive (ar)", "factorised (fact)"]
    ar, fact = result["models"].values()
    for key in ("position_mse", "distance", "perplexity", "codes_used"):
        assert ar[key] == fact[key]  # one VQ-VAE
    assert 1.0 <= ar["perplexity"] <= 8.0 and ar["prior_nll"] > 0
    rows = list(result["summary"])
    assert rows == ["autoregressive (ar): prior", "autoregressive (ar): prior + projection", "factorised (fact): prior",
                    "factorised (fact): prior + projection", "expert (data)"]
    for row in rows:
        s = result["summary"][row]
        assert set(s) == set(METRICS) and 0.0 <= s["collision_free"] <= 1.0 and s["best_of_k"] >= 0
    assert result["samples"] == 3
    assert json.loads((setup / "out" / "crowdsurfer_quality.json").read_text())["summary"] == result["summary"]
    again = eval_crowdsurfer(str(setup / "data"), checkpoint=str(setup / "ar"), samples=3, num_candidates=5,
                             progress=False)
    assert again["summary"]["autoregressive (ar): prior"] == result["summary"]["autoregressive (ar): prior"]  # seeded


def test_closed_loop_episode_through_the_runner(setup, tmp_path):
    assert cli_main(["run", "--planner", "crowdsurfer", "--scenario", "corridor", "--episodes", "1", "--agents", "2",
                     "--time-limit", "3", "--out", str(tmp_path / "run"), "--planner-config",
                     f"checkpoint={setup / 'ar'}", "num_samples=6"]) == 0
    results = json.loads((tmp_path / "run" / "results.json").read_text())
    assert results["episodes"][0]["outcome"] in ("success", "collision_pedestrian", "collision_wall", "timeout")
