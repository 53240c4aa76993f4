"""CrowdSurfer checkpoints: a folder with `model.safetensors` (VQ-VAE, embedding and prior) and `config.json` (the
`CrowdSurferModelConfig`, the weights' SHA-256 and `meta`: which training stages are done, the data), written and
checked with the helpers of `crowdfm.models.checkpoint` (atomic files, every tensor's name and shape, the hash).

    save_crowdsurfer(model, "runs/crowdsurfer", meta={"stages": ["vqvae", "prior"]})
    model = load_crowdsurfer("runs/crowdsurfer")                  # needs both stages trained
    model = load_crowdsurfer("runs/crowdsurfer", need=("vqvae",))  # a VQ-VAE alone is enough
"""

from __future__ import annotations

import os
from pathlib import Path

from crowdfm.errors import CheckpointError
from crowdfm.models.checkpoint import (
    CONFIG_FILE,
    HASH_KEY,
    build_config,
    check_config,
    load_weights,
    read_checkpoint_json,
    save_weights,
)
from crowdfm.models.crowdsurfer.model import CrowdSurferModel, CrowdSurferModelConfig

FORMAT = "crowdfm.crowdsurfer/1"
"""identifies the checkpoint kind and layout version inside config.json"""
STAGES = ("vqvae", "prior")


def save_crowdsurfer(model: CrowdSurferModel, directory: str | os.PathLike, meta: dict) -> Path:
    """Write `model.safetensors` and `config.json` (config and the JSON-serialisable `meta`, whose "stages" lists the
    trained parts) into `directory`."""
    return save_weights(model, directory, {"format": FORMAT, "config": model.config.to_dict(), "meta": meta}, FORMAT)


def _read(directory) -> dict:
    return read_checkpoint_json(directory, FORMAT, kind="crowdsurfer ")


def load_crowdsurfer_meta(directory: str | os.PathLike) -> dict:
    return _read(directory).get("meta", {})


def load_crowdsurfer(directory: str | os.PathLike, expected: CrowdSurferModelConfig | None = None,
                     need: tuple[str, ...] = STAGES) -> CrowdSurferModel:
    """The model saved in `directory`, in eval mode; CheckpointError when a stage of `need` was not trained (meta
    "stages"), or when the config differs from `expected` (field by field)."""
    saved = _read(directory)
    path = Path(directory) / CONFIG_FILE
    config = build_config(saved, CrowdSurferModelConfig.from_dict, path, "crowdsurfer")
    if expected is not None:
        check_config(expected, config)
    done = saved.get("meta", {}).get("stages", [])
    missing = [s for s in need if s not in done]
    if missing:
        raise CheckpointError(f"{path}: the {' and '.join(missing)} stage{'s are' if len(missing) > 1 else ' is'} not "
                              f"trained yet (stages done: {done or 'none'}); finish `crowdfm train-crowdsurfer`")
    model = CrowdSurferModel(config)
    load_weights(model, directory, kind="crowdsurfer ", sha256=saved.get(HASH_KEY))
    return model.eval()
