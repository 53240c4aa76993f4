"""The CrowdSurfer training loop on a tiny in-memory split: both stages learn, resume after a kill is bit for bit,
the outputs and the CLI, the second prior against the first's VQ-VAE."""

import json

import numpy as np
import pytest
import torch
from tiny_configs import TINY_CROWDSURFER

from crowdfm.cli import main
from crowdfm.data.history import from_items
from crowdfm.data.store import ShardStore, make_schema, stack_samples, synthetic_sample
from crowdfm.errors import CheckpointError, ConfigError
from crowdfm.models.crowdsurfer.checkpoint import (
    load_crowdsurfer,
    load_crowdsurfer_meta,
    save_crowdsurfer,
)
from crowdfm.models.crowdsurfer.inputs import HistoryConfig
from crowdfm.models.crowdsurfer.model import CrowdSurferModelConfig
from crowdfm.models.crowdsurfer.pixelcnn import PriorConfig
from crowdfm.train import crowdsurfer as train_module
from crowdfm.train.crowdsurfer import TrainCrowdSurferConfig, fit_crowdsurfer
from crowdfm.train.optim import OptimizerConfig
from crowdfm.trajectory import DEFAULT_BASIS

LEFT = DEFAULT_BASIS.straight_line((0, 0), (0.0, 0.8))
RIGHT = DEFAULT_BASIS.straight_line((0, 0), (0.0, -0.8))


def _split(n: int, seed: int = 0):
    """n samples of n // 4 episodes: a pedestrian on the left -> the expert goes right, and vice versa."""
    rng = np.random.default_rng(seed)
    items, provenance = [], []
    for i in range(n):
        s = synthetic_sample(rng, world="w", seed=i // 4, step=5 * (i % 4), num_modes=1)
        side = 1.0 if i % 2 == 0 else -1.0
        s.observation.peds[:] = 0.0
        s.observation.peds_mask[:] = False
        s.observation.peds[0] = [2.0, side, 0.0, 0.0]
        s.observation.peds_mask[0] = True
        coeffs = np.zeros((8, 2, 11), np.float32)
        coeffs[0] = RIGHT if side > 0 else LEFT
        items.append({**s.observation.as_dict(), "expert_coeffs": coeffs, "expert_mask": np.arange(8) < 1})
        provenance.append((s.world, s.seed, s.step))
    return from_items(items, provenance, TINY_CROWDSURFER.history)


def _config(**kw) -> TrainCrowdSurferConfig:
    base = {"vqvae_steps": 30, "prior_steps": 30, "batch_size": 16, "optim": OptimizerConfig(lr=3e-3, warmup=5),
            "ema": True, "ema_decay": 0.9, "val_every": 10, "val_samples": 8, "ckpt_every": 10, "progress": False,
            "model": TINY_CROWDSURFER}
    return TrainCrowdSurferConfig(**{**base, **kw})


def test_both_stages_learn_and_write_their_outputs(tmp_path):
    result = fit_crowdsurfer(_split(16), _split(8, seed=1), tmp_path / "run",
                             _config(vqvae_steps=60, prior_steps=60, ckpt_every=60))
    vq, prior = result.history["vqvae"], result.history["prior"]
    assert np.mean(vq["train"][-10:]) < 0.5 * np.mean(vq["train"][:10])
    assert np.mean(prior["train"][-10:]) < 0.8 * np.mean(prior["train"][:10])
    assert [v["step"] for v in vq["val"]] == [10, 20, 30, 40, 50, 60] and "perplexity" in vq["val"][0]
    assert prior["val"][-1]["nll"] < prior["val"][0]["nll"]
    for name in ("model.safetensors", "config.json", "training_state.pt", "history.json", "curves.png"):
        assert (tmp_path / "run" / name).is_file(), name
    assert load_crowdsurfer_meta(tmp_path / "run")["stages"] == ["vqvae", "prior"]
    model = load_crowdsurfer(tmp_path / "run", expected=TINY_CROWDSURFER)
    assert json.loads((tmp_path / "run" / "history.json").read_text()) == result.history
    for name, value in result.model.state_dict().items():
        assert torch.equal(value, model.state_dict()[name]), name


def test_resume_after_a_kill_is_bit_identical(tmp_path, monkeypatch):
    """Killed right after a training state of the prior stage is on disk: the resumed run ends where an
    uninterrupted one does."""
    config = _config()
    whole = fit_crowdsurfer(_split(12), _split(4, seed=1), tmp_path / "whole", config)
    real_save, saves = train_module.save_crowdsurfer, []

    def killed(model, directory, meta):
        saves.append(list(meta["stages"]))
        if meta["stages"] == ["vqvae"] and len(saves) == 5:  # the prior's second checkpoint (step 10 of the prior)
            raise KeyboardInterrupt
        return real_save(model, directory, meta)

    monkeypatch.setattr(train_module, "save_crowdsurfer", killed)
    with pytest.raises(KeyboardInterrupt):
        fit_crowdsurfer(_split(12), _split(4, seed=1), tmp_path / "killed", config)
    monkeypatch.setattr(train_module, "save_crowdsurfer", real_save)
    resumed = fit_crowdsurfer(_split(12), _split(4, seed=1), tmp_path / "killed", config)
    assert resumed.history == whole.history
    for name, value in whole.model.state_dict().items():
        assert torch.equal(value, resumed.model.state_dict()[name]), name
    other = _config(model=CrowdSurferModelConfig(**{**TINY_CROWDSURFER.__dict__, "prior": PriorConfig(channels=4, layers=3)}))
    with pytest.raises(CheckpointError, match="prior.channels"):
        fit_crowdsurfer(_split(12), None, tmp_path / "killed", other)


def test_a_second_prior_trains_against_the_first_vqvae(tmp_path):
    first = fit_crowdsurfer(_split(12), None, tmp_path / "ar", _config(prior_steps=10))
    factorised = CrowdSurferModelConfig(**{**TINY_CROWDSURFER.__dict__,
                                           "prior": PriorConfig(channels=8, layers=3, autoregressive=False)})
    second = fit_crowdsurfer(_split(12), None, tmp_path / "fact", _config(prior_steps=10, model=factorised,
                                                                         vqvae_from=str(tmp_path / "ar")))
    assert second.history["vqvae"]["train"] == []
    for name, value in first.model.vqvae.state_dict().items():
        assert torch.equal(value, second.model.vqvae.state_dict()[name]), name
    assert not load_crowdsurfer(tmp_path / "fact").config.prior.autoregressive
    save_crowdsurfer(first.model, tmp_path / "unfinished", {"stages": []})
    with pytest.raises(CheckpointError, match="vqvae stage is not trained"):
        fit_crowdsurfer(_split(12), None, tmp_path / "x", _config(vqvae_from=str(tmp_path / "unfinished")))


def test_config_errors():
    with pytest.raises(ConfigError, match="vqvae_steps"):
        _config(vqvae_steps=0)
    with pytest.raises(ConfigError, match="ema_decay"):
        _config(ema_decay=1.0)


def test_cli_trains_on_a_dataset_folder(tmp_path):
    rng = np.random.default_rng(4)
    store = ShardStore(tmp_path / "data", schema=make_schema())
    store.meta["config"] = {"label_every": 5}
    store.append(stack_samples([synthetic_sample(rng, world="w", seed=e, step=5 * t) for e in range(4) for t in range(4)]))
    args = ["train-crowdsurfer", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "out"), "--vqvae-steps", "3",
            "--prior-steps", "3", "--batch-size", "4", "--val-every", "3", "--ckpt-every", "3", "--no-progress",
            "--prior.channels", "8", "--prior.layers", "2", "--embedding.dim", "8"]
    assert main(args) == 0
    model = load_crowdsurfer(tmp_path / "out")
    assert model.config.prior.channels == 8 and model.config.history == HistoryConfig()
    assert main([*args[:4], str(tmp_path / "out2"), *args[5:], "--factorised"]) == 0
    assert not load_crowdsurfer(tmp_path / "out2").config.prior.autoregressive
