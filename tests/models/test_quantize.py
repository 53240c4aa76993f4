"""Int8 checkpoint storage: the per-row rounding against a plain loop and its error bound (hypothesis), the
dequantizing load of every model kind through `load_weights`, the command's copy and its one-line errors."""

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.torch import load_file, save_file

from crowdfm.cli import main
from crowdfm.errors import CheckpointError, ConfigError
from crowdfm.models.checkpoint import load_model, save_model
from crowdfm.models.crowdsurfer.checkpoint import load_crowdsurfer, save_crowdsurfer
from crowdfm.models.crowdsurfer.model import CrowdSurferModel
from crowdfm.models.flow import FlowModel, sample
from crowdfm.models.inputs import observation_batch
from crowdfm.models.quantize import (
    SCALE_SUFFIX, dequantize_tensors, is_quantized, max_error, quantize_checkpoint, quantize_tensors,
)
from crowdfm.observation import Observation

from tiny_configs import TINY_CROWDSURFER, TINY_FLOW


def reference_quantize(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A plain loop over rows: q = round(w / s), s = max |row| / 127 (1 for an all-zero row)."""
    rows = w.reshape(w.shape[0], -1)
    q = np.zeros(rows.shape, dtype=np.int8)
    s = np.zeros(rows.shape[0], dtype=np.float32)
    for i, row in enumerate(rows):
        m = max(abs(float(x)) for x in row)
        s[i] = m / 127.0 if m > 0 else 1.0
        for j, x in enumerate(row):
            q[i, j] = int(np.clip(np.round(np.float32(x) / s[i]), -127, 127))
    return q.reshape(w.shape), s


@settings(max_examples=40, deadline=None)
@given(rows=st.integers(1, 6), cols=st.integers(1, 9), depth=st.integers(1, 3), seed=st.integers(0, 2**31 - 1),
       scale=st.floats(1e-4, 1e3), zero_row=st.booleans())
def test_int8_matches_a_plain_loop_and_keeps_the_error_bound(rows, cols, depth, seed, scale, zero_row):
    w = (np.random.default_rng(seed).standard_normal((rows, cols, depth)) * scale).astype(np.float32)
    if zero_row:
        w[0] = 0.0
    out = quantize_tensors({"w": torch.from_numpy(w), "b": torch.ones(3)}, min_numel=1)
    q_ref, s_ref = reference_quantize(w)
    assert out["w"].dtype == torch.int8 and torch.equal(out["b"], torch.ones(3))  # 1-d tensors stay float
    np.testing.assert_allclose(out["w" + SCALE_SUFFIX].numpy(), s_ref, rtol=1e-6)
    assert np.abs(out["w"].numpy().astype(int) - q_ref.astype(int)).max() <= 1  # ties of round-half-even vs float error
    restored = dequantize_tensors(out)["w"].numpy()
    bound = s_ref[:, None, None] * 0.5 + 1e-6 * np.abs(w).max()
    assert np.all(np.abs(restored - w) <= bound + s_ref[:, None, None] * (np.abs(out["w"].numpy() - q_ref) > 0))
    if zero_row:
        assert np.all(restored[0] == 0.0)


def test_small_tensors_stay_float_and_a_float_dict_passes_through():
    tensors = {"big": torch.randn(300, 300), "small": torch.randn(10, 10), "bias": torch.randn(300)}
    out = quantize_tensors(tensors)
    assert out["big"].dtype == torch.int8 and ("big" + SCALE_SUFFIX) in out
    assert out["small"].dtype == torch.float32 and out["bias"].dtype == torch.float32
    assert is_quantized(out) and not is_quantized(tensors)
    assert dequantize_tensors(tensors) is tensors
    assert 0 < max_error(tensors, out) <= float(tensors["big"].abs().max()) / 127 / 2 + 1e-6
    with pytest.raises(ValueError, match="quantized already"):
        quantize_tensors(out)


def test_malformed_int8_files_are_refused_by_name():
    q = quantize_tensors({"w": torch.randn(4, 5)}, min_numel=1)
    with pytest.raises(ValueError, match="scale tensor w.int8_scale has no int8 tensor w"):
        dequantize_tensors({"w.int8_scale": q["w.int8_scale"]})
    with pytest.raises(ValueError, match="tensor w .* does not fit its scales"):
        dequantize_tensors({"w": q["w"], "w.int8_scale": torch.ones(3)})
    with pytest.raises(ValueError, match="does not fit its scales"):
        dequantize_tensors({"w": q["w"].float(), "w.int8_scale": q["w.int8_scale"]})


def test_a_quantized_flow_checkpoint_loads_and_samples_close_to_the_float_one(tmp_path):
    torch.manual_seed(0)
    model = FlowModel(TINY_FLOW).eval()
    save_model(model, tmp_path / "f32")
    assert quantize_checkpoint(source=str(tmp_path / "f32"), out=str(tmp_path / "i8"), min_numel=256) == 0
    saved = json.loads((tmp_path / "i8" / "config.json").read_text())
    source = json.loads((tmp_path / "f32" / "config.json").read_text())
    assert saved["meta"]["quantized"]["source_sha256"] == source["weights_sha256"] != saved["weights_sha256"]
    assert saved["config"] == source["config"]
    assert is_quantized(load_file(str(tmp_path / "i8" / "model.safetensors")))
    loaded = load_model(tmp_path / "i8", expected=TINY_FLOW).eval()  # the hash of the int8 file is checked
    for name, value in model.state_dict().items():
        got = loaded.state_dict()[name]
        assert got.dtype == value.dtype and float((got - value).abs().max()) <= saved["meta"]["quantized"]["max_weight_error"] + 1e-9
    batch = observation_batch([Observation.empty(goal=(5.0, 1.0))])
    a = sample(model, model.encode(batch), 4, generator=torch.Generator().manual_seed(0))
    b = sample(loaded, loaded.encode(batch), 4, generator=torch.Generator().manual_seed(0))
    assert 0 < float((a - b).abs().max()) < 0.05 * float(a.abs().max())


def test_a_quantized_crowdsurfer_checkpoint_loads(tmp_path):
    torch.manual_seed(0)
    model = CrowdSurferModel(TINY_CROWDSURFER).eval()
    save_crowdsurfer(model, tmp_path / "f32", meta={"stages": ["vqvae", "prior"]})
    quantize_checkpoint(source=str(tmp_path / "f32"), out=str(tmp_path / "i8"), min_numel=256)
    loaded = load_crowdsurfer(tmp_path / "i8", expected=TINY_CROWDSURFER)
    assert json.loads((tmp_path / "i8" / "config.json").read_text())["meta"]["stages"] == ["vqvae", "prior"]
    assert any(not torch.equal(v, loaded.state_dict()[k]) for k, v in model.state_dict().items())


def test_the_int8_file_is_hash_checked(tmp_path):
    save_model(FlowModel(TINY_FLOW), tmp_path / "f32")
    quantize_checkpoint(source=str(tmp_path / "f32"), out=str(tmp_path / "i8"), min_numel=256)
    path = tmp_path / "i8" / "model.safetensors"
    tensors = load_file(str(path))
    name = next(k for k in tensors if k.endswith(SCALE_SUFFIX))
    tensors[name] = tensors[name] * 2
    save_file(tensors, str(path))
    with pytest.raises(CheckpointError, match="corrupted or was replaced"):
        load_model(tmp_path / "i8")


def test_command_errors_are_one_line(tmp_path, capsys):
    save_model(FlowModel(TINY_FLOW), tmp_path / "f32")
    with pytest.raises(ConfigError, match="same folder"):
        quantize_checkpoint(source=str(tmp_path / "f32"), out=str(tmp_path / "f32"))
    with pytest.raises(ConfigError, match="has no model.safetensors"):
        quantize_checkpoint(source=str(tmp_path), out=str(tmp_path / "x"))
    quantize_checkpoint(source=str(tmp_path / "f32"), out=str(tmp_path / "i8"), min_numel=256)
    with pytest.raises(ConfigError, match="int8 already"):
        quantize_checkpoint(source=str(tmp_path / "i8"), out=str(tmp_path / "i8b"))
    with pytest.raises(ConfigError, match="min_numel must be a positive integer"):
        quantize_checkpoint(source=str(tmp_path / "f32"), out=str(tmp_path / "y"), min_numel=0)
    capsys.readouterr()
    assert main(["quantize-checkpoint", "--source", str(tmp_path / "nothing"), "--out", str(tmp_path / "z")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nothing" in err[0] and "model.safetensors" in err[0]
