"""Flow-model checkpoints: a folder with `model.safetensors` (weights, normaliser statistics included),
`config.json` (the `FlowModelConfig`) and, while training, `training_state.pt` (optimiser, schedule, EMA,
step, RNG states) for resuming. Every file is written atomically (`crowdfm.io.atomic_write`), so a
kill mid-write leaves the previous version intact. config.json also holds the SHA-256 of model.safetensors
(`weights_sha256`), checked on load: flipped bytes raise a CheckpointError naming the file.

    save_model(model, "runs/flow")
    model = load_model("runs/flow")                       # builds the model from config.json
    load_model("runs/flow", expected=FlowModelConfig())   # also checks the saved config field by field

Loading fails with a `CheckpointError` naming the mismatching config field or tensor and both values.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, fields, is_dataclass
from pathlib import Path
from typing import Any, Callable

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from crowdfm.errors import CheckpointError, ConfigError
from crowdfm.io import atomic_write, file_sha256
from crowdfm.models.flow import FlowModel, FlowModelConfig
from crowdfm.models.quantize import dequantize_tensors

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
STATE_FILE = "training_state.pt"
FORMAT = "crowdfm.flow/1"
"""identifies the checkpoint kind and layout version inside config.json"""
HASH_KEY = "weights_sha256"
"""config.json entry: hex SHA-256 of model.safetensors, checked on load (older checkpoints have none)"""


def save_weights(module: nn.Module, directory: str | os.PathLike, config: dict, format: str) -> Path:
    """Write `module`'s tensors to `directory/model.safetensors` and `config` (a JSON-able dict, with the
    weights' SHA-256 added as `HASH_KEY`) to `directory/config.json`, each atomically; the JSON text is made
    first, so a `config` that is not JSON fails before any file is touched. Returns the directory."""
    tensors = {k: v.detach().contiguous().cpu() for k, v in module.state_dict().items()}
    return save_tensors(tensors, directory, config, {"format": format})


def save_tensors(tensors: dict[str, torch.Tensor], directory: str | os.PathLike, config: dict,
                 metadata: dict[str, str]) -> Path:
    """`save_weights` for a state dict as it is (e.g. `crowdfm.models.quantize`'s int8 form), with the
    safetensors header's `metadata`."""
    directory = Path(directory)
    json.dumps(config)
    digest = {}

    def write(tmp: Path) -> None:
        save_file(tensors, str(tmp), metadata=metadata)
        digest["sha256"] = file_sha256(tmp)

    atomic_write(directory / WEIGHTS_FILE, write)
    text = json.dumps({**config, HASH_KEY: digest["sha256"]}, indent=2) + "\n"
    atomic_write(directory / CONFIG_FILE, lambda p: p.write_text(text))
    return directory


def save_model(model: FlowModel, directory: str | os.PathLike, meta: dict | None = None) -> Path:
    """Write `model.safetensors` and `config.json` (the config and, when given, the JSON-serialisable `meta`:
    how it was made) into `directory`; returns the directory."""
    config = {"format": FORMAT, "config": model.config.to_dict(), **({"meta": meta} if meta else {})}
    return save_weights(model, directory, config, FORMAT)


def read_checkpoint_json(directory: str | os.PathLike, format: str, kind: str = "") -> dict:
    """The parsed `directory/config.json` of a checkpoint whose "format" must be `format` (CheckpointError
    naming the file otherwise); `kind` ("scorer ", ...) only words the message."""
    path = Path(directory) / CONFIG_FILE
    try:
        saved = json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"no {CONFIG_FILE} in {kind}checkpoint folder {Path(directory)}") from None
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(saved, dict) or saved.get("format") != format:
        found = saved.get("format") if isinstance(saved, dict) else type(saved).__name__
        raise CheckpointError(f"{path}: format must be {format!r}, got {found!r}")
    return saved


def build_config(saved: dict, build: Callable[[dict], Any], path: Path, kind: str = "model") -> Any:
    """build(saved["config"]), with every way a hand-edited or foreign config.json can fail (no "config" key, a
    section that is not an object, a field of the wrong type) as a CheckpointError naming the file."""
    if "config" not in saved:
        raise CheckpointError(f"{path}: no \"config\" entry (the {kind} configuration); keys: {sorted(saved)}")
    section = saved["config"]
    if not isinstance(section, dict):
        raise CheckpointError(f"{path}: \"config\" must be a JSON object, got {type(section).__name__}")
    try:
        return build(section)
    except (ConfigError, TypeError, ValueError, KeyError, AttributeError) as e:
        raise CheckpointError(f"{path}: bad {kind} config: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None


def _flow_config(section: dict) -> FlowModelConfig:
    for name, value in section.items():  # nested sections (encoder, unet, ...) are objects in the file
        if name in _NESTED and not isinstance(value, dict):
            raise ConfigError(f"field {name!r} must be a JSON object, got {json.dumps(value)}")
    return FlowModelConfig.from_dict(section)


_NESTED = {f.name for f in fields(FlowModelConfig) if isinstance(f.default_factory, type) and is_dataclass(f.default_factory)}


def load_config(directory: str | os.PathLike) -> FlowModelConfig:
    """The `FlowModelConfig` stored in `directory/config.json`."""
    return build_config(read_checkpoint_json(directory, FORMAT), _flow_config, Path(directory) / CONFIG_FILE)


def load_model(directory: str | os.PathLike, expected: FlowModelConfig | None = None) -> FlowModel:
    """Build the model from `directory` and load its weights (every tensor's name and shape checked, and the
    file's SHA-256 against config.json's when it has one). With `expected`, the saved config must equal it
    field by field."""
    saved = read_checkpoint_json(directory, FORMAT)
    config = build_config(saved, _flow_config, Path(directory) / CONFIG_FILE)
    if expected is not None:
        check_config(expected, config)
    model = FlowModel(config)
    load_weights(model, directory, sha256=saved.get(HASH_KEY))
    return model


def verify_weights(directory: str | os.PathLike, sha256: str | None) -> None:
    """CheckpointError naming the file when `directory/model.safetensors` does not hash to `sha256` (None:
    nothing to check)."""
    if sha256 is None:
        return
    path = Path(directory) / WEIGHTS_FILE
    if not path.is_file():
        return  # load_weights words this one
    actual = file_sha256(path)
    if actual != sha256:
        raise CheckpointError(f"{path} is corrupted or was replaced: its sha256 {actual[:16]}... does not match "
                              f"{HASH_KEY} {str(sha256)[:16]}... in {Path(directory) / CONFIG_FILE}")


def load_weights(module: nn.Module, directory: str | os.PathLike, kind: str = "", sha256: str | None = None) -> None:
    """Load `directory/model.safetensors` into `module`: every tensor's name and shape checked (`check_state`),
    then the file against `sha256` when given (a file of the right layout whose bytes changed), before anything
    is loaded; an int8 file (`crowdfm.models.quantize`) is dequantized to float32 first. `kind` ("scorer ", ...)
    only words the message."""
    path = Path(directory) / WEIGHTS_FILE
    try:
        tensors = load_file(str(path))
    except FileNotFoundError:
        raise CheckpointError(f"no {WEIGHTS_FILE} in {kind}checkpoint folder {Path(directory)}") from None
    except SafetensorError as e:
        raise CheckpointError(f"{path} is not a readable safetensors file: {e}") from None
    try:
        tensors = dequantize_tensors(tensors, source=str(path))
    except ValueError as e:
        raise CheckpointError(str(e)) from None
    check_state(module, tensors, source=str(path))
    verify_weights(directory, sha256)
    module.load_state_dict(tensors)


def check_config(expected: Any, saved: Any, prefix: str = "") -> None:
    """Raise CheckpointError naming the first (nested) dataclass field where `saved` differs from `expected`."""
    want = asdict(expected) if is_dataclass(expected) else expected
    got = asdict(saved) if is_dataclass(saved) else saved
    if isinstance(want, dict) and isinstance(got, dict):
        for key in sorted(set(want) | set(got)):
            check_config(want.get(key), got.get(key), f"{prefix}.{key}" if prefix else key)
    elif _plain(want) != _plain(got):
        raise CheckpointError(f"checkpoint config field {prefix} is {got!r}, expected {want!r}")


def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def load_state(module: nn.Module, tensors: dict[str, torch.Tensor], source: str = "checkpoint") -> None:
    """Load `tensors` into `module` after checking that names and shapes match exactly."""
    check_state(module, tensors, source)
    module.load_state_dict(tensors)


def check_state(module: nn.Module, tensors: dict[str, torch.Tensor], source: str = "checkpoint") -> None:
    """CheckpointError naming the first tensor of `tensors` whose name or shape does not match `module`'s."""
    own = module.state_dict()
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(set(tensors) - set(own))
    if missing:
        raise CheckpointError(f"{source} lacks tensor {missing[0]} (shape {tuple(own[missing[0]].shape)}); {len(missing)} missing in all")
    if unexpected:
        raise CheckpointError(f"{source} has unexpected tensor {unexpected[0]} (shape {tuple(tensors[unexpected[0]].shape)})")
    for name, value in own.items():
        if tuple(tensors[name].shape) != tuple(value.shape):
            raise CheckpointError(f"{source}: tensor {name} has shape {tuple(tensors[name].shape)}, the model expects {tuple(value.shape)}")


def save_training_state(directory: str | os.PathLike, state: dict) -> None:
    """Write the resume state (tensors, numbers, strings, nested dicts/lists) to `directory/training_state.pt`."""
    atomic_write(Path(directory) / STATE_FILE, lambda p: torch.save(state, p))


def load_training_state(directory: str | os.PathLike) -> dict | None:
    """The resume state saved in `directory`, or None when there is none."""
    path = Path(directory) / STATE_FILE
    if not path.exists():
        return None
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several unrelated types for a truncated or foreign file
        raise CheckpointError(f"{path} is not a readable training state: {e}") from None
