"""Flow-model checkpoints: a folder with `model.safetensors` (weights, normaliser statistics included),
`config.json` (the `FlowModelConfig`) and, while training, `training_state.pt` (optimiser, schedule, EMA,
step, RNG states) for resuming. Every file is written atomically (temporary file, then rename), so a
kill mid-write leaves the previous version intact.

    save_model(model, "runs/flow")
    model = load_model("runs/flow")                       # builds the model from config.json
    load_model("runs/flow", expected=FlowModelConfig())   # also checks the saved config field by field

Loading fails with a `CheckpointError` naming the mismatching config field or tensor and both values.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any, Callable

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from crowdfm.errors import CheckpointError, ConfigError
from crowdfm.models.flow import FlowModel, FlowModelConfig

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
STATE_FILE = "training_state.pt"
FORMAT = "crowdfm.flow/1"
"""identifies the checkpoint kind and layout version inside config.json"""


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call write(tmp) for a temporary file beside `path`, then rename it onto `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    write(tmp)
    os.replace(tmp, path)


def save_model(model: FlowModel, directory: str | os.PathLike) -> Path:
    """Write `model.safetensors` and `config.json` into `directory`; returns the directory."""
    directory = Path(directory)
    tensors = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    config = {"format": FORMAT, "config": model.config.to_dict()}
    atomic_write(directory / WEIGHTS_FILE, lambda p: save_file(tensors, str(p), metadata={"format": FORMAT}))
    atomic_write(directory / CONFIG_FILE, lambda p: p.write_text(json.dumps(config, indent=2) + "\n"))
    return directory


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


def load_config(directory: str | os.PathLike) -> FlowModelConfig:
    """The `FlowModelConfig` stored in `directory/config.json`."""
    path = Path(directory) / CONFIG_FILE
    saved = read_checkpoint_json(directory, FORMAT)
    try:
        return FlowModelConfig.from_dict(saved["config"])
    except (ConfigError, TypeError) as e:
        raise CheckpointError(f"{path}: bad model config: {e}") from None


def load_model(directory: str | os.PathLike, expected: FlowModelConfig | None = None) -> FlowModel:
    """Build the model from `directory` and load its weights (every tensor's name and shape checked).
    With `expected`, the saved config must equal it field by field."""
    config = load_config(directory)
    if expected is not None:
        check_config(expected, config)
    model = FlowModel(config)
    load_weights(model, directory)
    return model


def load_weights(module: nn.Module, directory: str | os.PathLike, kind: str = "") -> None:
    """Load `directory/model.safetensors` into `module` (every tensor's name and shape checked by `load_state`);
    `kind` ("scorer ", ...) only words the message."""
    path = Path(directory) / WEIGHTS_FILE
    try:
        tensors = load_file(str(path))
    except FileNotFoundError:
        raise CheckpointError(f"no {WEIGHTS_FILE} in {kind}checkpoint folder {Path(directory)}") from None
    except SafetensorError as e:
        raise CheckpointError(f"{path} is not a readable safetensors file: {e}") from None
    load_state(module, tensors, source=str(path))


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
    module.load_state_dict(tensors)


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
