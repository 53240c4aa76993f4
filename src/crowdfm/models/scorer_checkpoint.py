"""Scorer checkpoints: a folder with `model.safetensors` (weights, normaliser statistics included) and
`config.json` (the `ScorerConfig`, the weights' SHA-256, plus free-form provenance such as the flow checkpoint and the scenes it
was trained on). Files are written atomically, and loading checks the config field by field and every
tensor's name and shape, with the helpers of `crowdfm.models.checkpoint` (the flow model's checkpoints).

    save_scorer(scorer, "runs/scorer", meta={"scenes": ["eth", "zara"]})
    scorer = load_scorer("runs/scorer")                        # builds the scorer from config.json
    load_scorer("runs/scorer", expected=ScorerConfig())         # also checks the saved config
    load_scorer_meta("runs/scorer")                             # {"scenes": [...]}

A mismatch raises `CheckpointError` naming the config field or tensor and both values; a flow checkpoint
passed by mistake is refused by its `format`.
"""

from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

from crowdfm.models.checkpoint import (
    CONFIG_FILE,
    HASH_KEY,
    build_config,
    check_config,
    load_weights,
    read_checkpoint_json,
    save_weights,
)
from crowdfm.models.scorer import Scorer, ScorerConfig

FORMAT = "crowdfm.scorer/1"
"""identifies the checkpoint kind and layout version inside config.json"""


def save_scorer(scorer: Scorer, directory: str | os.PathLike, meta: dict | None = None) -> Path:
    """Write `model.safetensors` and `config.json` (config and the JSON-serialisable `meta`) into `directory`."""
    config = {"format": FORMAT, "config": asdict(scorer.config), "meta": meta or {}}
    return save_weights(scorer, directory, config, FORMAT)  # fails before any file is touched if meta is not JSON


def _read(directory: str | os.PathLike) -> dict:
    """The parsed config.json of a scorer checkpoint (format checked)."""
    return read_checkpoint_json(directory, FORMAT, kind="scorer ")


def load_scorer_config(directory: str | os.PathLike) -> ScorerConfig:
    """The `ScorerConfig` stored in `directory/config.json`."""
    return build_config(_read(directory), lambda section: ScorerConfig(**section), Path(directory) / CONFIG_FILE,
                        "scorer")


def load_scorer_meta(directory: str | os.PathLike) -> dict:
    """The provenance dict saved beside the scorer (empty when none was given)."""
    return _read(directory).get("meta", {})


def load_scorer(directory: str | os.PathLike, expected: ScorerConfig | None = None) -> Scorer:
    """Build the scorer from `directory` and load its weights (in eval mode). With `expected`, the saved
    config must equal it field by field."""
    saved = _read(directory)
    config = build_config(saved, lambda section: ScorerConfig(**section), Path(directory) / CONFIG_FILE, "scorer")
    if expected is not None:
        check_config(expected, config)
    scorer = Scorer(config)
    load_weights(scorer, directory, kind="scorer ", sha256=saved.get(HASH_KEY))
    return scorer.eval()
