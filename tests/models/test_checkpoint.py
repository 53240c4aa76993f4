"""Checkpoint round trip, and mismatch errors that name the field or tensor with both values."""

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from crowdfm.errors import CheckpointError
from crowdfm.models.checkpoint import (
    atomic_write, load_config, load_model, load_training_state, save_model, save_training_state,
)
from crowdfm.models.flow import FlowModel, FlowModelConfig, sample
from crowdfm.models.inputs import observation_batch
from crowdfm.models.unet import UNetConfig
from crowdfm.observation import Observation

from tiny_configs import TINY_FLOW as TINY



@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    model = FlowModel(TINY).eval()
    model.normalizer.xi_mean.uniform_()  # non-default statistics must travel too
    model.normalizer.peds_std.fill_(3.0)
    save_model(model, tmp_path / "ckpt")
    return model, tmp_path / "ckpt"


def test_round_trip_preserves_config_weights_and_samples(saved):
    model, folder = saved
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors"]
    loaded = load_model(folder, expected=TINY).eval()
    assert loaded.config == TINY
    for name, value in model.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[name]), name
    batch = observation_batch([Observation.empty()])
    a = sample(model, model.encode(batch), 4, generator=torch.Generator().manual_seed(0))
    b = sample(loaded, loaded.encode(batch), 4, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, b)


def test_config_mismatch_names_the_field_and_both_values(saved):
    _, folder = saved
    other = FlowModelConfig(encoder=TINY.encoder, unet=UNetConfig(channels=(16, 16), time_dim=8))
    with pytest.raises(CheckpointError, match=r"unet\.channels is \(16, 32\), expected \(16, 16\)"):
        load_model(folder, expected=other)


def test_tensor_shape_mismatch_names_the_tensor_and_both_shapes(saved):
    _, folder = saved
    tensors = load_file(str(folder / "model.safetensors"))
    tensors["normalizer.xi_mean"] = torch.zeros(2, 12)
    save_file(tensors, str(folder / "model.safetensors"))
    with pytest.raises(CheckpointError, match=r"normalizer\.xi_mean has shape \(2, 12\), the model expects \(2, 11\)"):
        load_model(folder)


def test_missing_and_unexpected_tensors(saved):
    _, folder = saved
    tensors = load_file(str(folder / "model.safetensors"))
    save_file({k: v for k, v in tensors.items() if k != "unet.final.1.bias"}, str(folder / "model.safetensors"))
    with pytest.raises(CheckpointError, match=r"lacks tensor unet\.final\.1\.bias \(shape \(2,\)\)"):
        load_model(folder)
    save_file({**tensors, "extra.weight": torch.zeros(3)}, str(folder / "model.safetensors"))
    with pytest.raises(CheckpointError, match=r"unexpected tensor extra\.weight \(shape \(3,\)\)"):
        load_model(folder)


def test_bad_config_files(saved, tmp_path):
    _, folder = saved
    with pytest.raises(CheckpointError, match="no config.json"):
        load_config(tmp_path)
    (folder / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_config(folder)
    (folder / "config.json").write_text(json.dumps({"format": "other/9", "config": {}}))
    with pytest.raises(CheckpointError, match="format must be 'crowdfm.flow/1', got 'other/9'"):
        load_config(folder)
    (folder / "config.json").write_text(json.dumps({"format": "crowdfm.flow/1", "config": {"unet": {"channels": [12]}}}))
    with pytest.raises(CheckpointError, match="bad model config.*groups=8 must divide"):
        load_config(folder)
    (folder / "model.safetensors").write_bytes(b"garbage")
    (folder / "config.json").write_text(json.dumps({"format": "crowdfm.flow/1", "config": TINY.to_dict()}))
    with pytest.raises(CheckpointError, match="not a readable safetensors"):
        load_model(folder)


def test_training_state_round_trip_keeps_rng_states(tmp_path):
    rng = np.random.default_rng(7)
    rng.random(3)
    gen = torch.Generator().manual_seed(3)
    torch.rand(2, generator=gen)
    save_training_state(tmp_path, {"rng": rng.bit_generator.state, "noise": gen.get_state(), "step": 12, "history": {"train": [1.0]}})
    state = load_training_state(tmp_path)
    restored, regen = np.random.default_rng(), torch.Generator()
    restored.bit_generator.state = state["rng"]
    regen.set_state(state["noise"])
    assert restored.random() == rng.random() and torch.equal(torch.rand(2, generator=regen), torch.rand(2, generator=gen))
    assert state["step"] == 12 and load_training_state(tmp_path / "none") is None
    (tmp_path / "training_state.pt").write_bytes(b"truncated")
    with pytest.raises(CheckpointError, match="not a readable training state"):
        load_training_state(tmp_path)


def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path):
    target = tmp_path / "f.txt"
    target.write_text("old")

    def crash(p):
        p.write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, crash)
    assert target.read_text() == "old"
