"""An expert-dataset split in memory, with each sample's pedestrian history: the CrowdSurfer baseline's data.

    split = load_split("data/expert", "train", history=HistoryConfig())
    inputs = split.inputs(indices)            # network_inputs of those samples, the history window included
    xi = split.choose_modes(indices, rng)     # (B, 2, n+1): one valid expert mode per sample

The dataset stores the tracker's report (`peds`) of each labelled step only, every `label_every` control steps. The
history window of a sample (`HistoryConfig.lags`, in control steps) is therefore the `peds` of the samples of the
same episode (world, seed) at `step - lag`; one that is not in the dataset (before the episode's start, or a state
the expert could not label) is masked. The window's stride must be a multiple of the dataset's `label_every`
(checked against the manifest), else the lagged steps would not exist. The live planner builds the same window from
its own reports (`crowdfm.models.crowdsurfer.inputs.TrackHistory`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from crowdfm.data.dataset import ExpertDataset
from crowdfm.data.store import OBSERVATION_FIELDS
from crowdfm.errors import DataError
from crowdfm.models.crowdsurfer.inputs import (
    HistoryConfig,
    OccupancyConfig,
    nearest_tracks,
    network_inputs,
)

DEFAULT_OCCUPANCY = OccupancyConfig()


def history_index(world: np.ndarray, seed: np.ndarray, step: np.ndarray, lags: tuple[int, ...]) -> np.ndarray:
    """(S, T) int64: for each sample (provenance world (S,), seed (S,), step (S,)) and each lag, the index of the
    sample of the same episode at step - lag, or -1 when there is none."""
    at = {(str(w), int(s), int(k)): i for i, (w, s, k) in enumerate(zip(world, seed, step))}
    if len(at) != len(world):
        raise DataError("the dataset holds two samples of the same episode and step (world, seed, step)")
    return np.array([[at.get((str(w), int(s), int(k) - lag), -1) for lag in lags] for w, s, k in zip(world, seed, step)],
                    np.int64).reshape(len(world), len(lags))


@dataclass
class SplitArrays:
    """The samples of one split as arrays (S = samples, M = expert modes, n+1 coefficients)."""

    observation: dict[str, np.ndarray]
    """the `Observation` fields, each (S, ...)"""
    coeffs: np.ndarray
    """(S, M, 2, n+1) expert modes, ego frame"""
    coeffs_mask: np.ndarray
    """(S, M) bool, True for a real mode"""
    history: np.ndarray
    """(S, T) the sample index of each report of the window (`history_index`), -1 where there is none"""
    history_config: HistoryConfig
    occupancy_config: OccupancyConfig = field(default_factory=OccupancyConfig)

    def __post_init__(self):
        k, obs = self.history_config.num_peds, self.observation
        nearest = [nearest_tracks(p, m, k) for p, m in zip(obs["peds"], obs["peds_mask"])]
        self._tracks = np.stack([t for t, _ in nearest]).reshape(-1, k, 4)  # (S, K, 4): each report's nearest tracks
        self._tracks_mask = np.stack([m for _, m in nearest]).reshape(-1, k)  # (S, K)

    def __len__(self) -> int:
        return len(self.coeffs)

    def window(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, T, K, 4) float32 and (B, T, K) bool: the history window of the samples `indices` (K = the config's
        num_peds nearest real tracks of each report)."""
        rows = self.history[np.asarray(indices)]  # (B, T)
        present = rows >= 0
        peds = np.where(present[..., None, None], self._tracks[rows], 0.0).astype(np.float32)
        mask = present[..., None] & self._tracks_mask[rows]
        return peds, mask

    def inputs(self, indices) -> dict[str, torch.Tensor]:
        """`network_inputs` of the samples `indices`."""
        idx = np.asarray(indices)
        peds, mask = self.window(idx)
        obs = self.observation
        return network_inputs(obs["points"][idx], obs["points_mask"][idx], peds, mask, obs["heading"][idx],
                              self.occupancy_config)

    def choose_modes(self, indices, rng: np.random.Generator) -> torch.Tensor:
        """(B, 2, n+1): one valid expert mode of each sample, uniformly (seeded by `rng`)."""
        idx = np.asarray(indices)
        mask = self.coeffs_mask[idx]
        scores = np.where(mask, rng.random(mask.shape), -1.0)
        return torch.as_tensor(self.coeffs[idx, scores.argmax(axis=1)])

    def all_modes(self) -> tuple[np.ndarray, np.ndarray]:
        """(modes (E, 2, n+1), their sample index (E,)): every valid expert mode of every sample."""
        sample, mode = np.nonzero(self.coeffs_mask)
        return self.coeffs[sample, mode], sample


def from_items(items: list[dict], provenance: list[tuple[str, int, int]], history: HistoryConfig,
               occupancy: OccupancyConfig = DEFAULT_OCCUPANCY) -> SplitArrays:
    """SplitArrays from dataset items (dicts with the Observation fields, expert_coeffs, expert_mask) and their
    provenance (world, episode seed, step)."""
    if not items:
        raise DataError("no samples to build the split from")
    empty = [i for i, it in enumerate(items) if not np.asarray(it["expert_mask"]).any()]
    if empty:
        raise DataError(f"sample {empty[0]} has no valid expert mode (expert_mask all False)")
    stack = lambda key, dtype=None: np.stack([np.asarray(it[key], dtype) for it in items])
    world, seed, step = (np.array([p[k] for p in provenance]) for k in range(3))
    return SplitArrays(
        observation={key: stack(key) for key in OBSERVATION_FIELDS},
        coeffs=stack("expert_coeffs", np.float32), coeffs_mask=stack("expert_mask", bool),
        history=history_index(world, seed, step, history.lags), history_config=history, occupancy_config=occupancy)


def label_every(dataset: ExpertDataset) -> int | None:
    """The dataset's labelling interval in control steps (its manifest's generator config), None if unrecorded."""
    value = dataset.store.meta.get("config", {}).get("label_every")
    return int(value) if value is not None else None


def load_split(data: str, split: str, history: HistoryConfig, occupancy: OccupancyConfig = DEFAULT_OCCUPANCY,
               val_fraction: float = 0.1, seed: int = 0, progress: bool = False) -> SplitArrays:
    """One split of the expert dataset folder `data` in memory (the split of `ExpertDataset`)."""
    dataset = ExpertDataset(data, split=split, val_fraction=val_fraction, seed=seed)
    every = label_every(dataset)
    if every is not None and history.stride % every:
        raise DataError(f"{data} labels every {every} control steps: the history stride {history.stride} must be a "
                        f"multiple of it (HistoryConfig.stride)")
    if len(dataset) == 0:
        raise DataError(f"the {split} split of {data} is empty")
    indices = tqdm(range(len(dataset)), disable=not progress, desc=f"load {split}", dynamic_ncols=True, leave=False)
    items = [{k: v.numpy() for k, v in dataset[i].items()} for i in indices]
    return from_items(items, [dataset.provenance(i) for i in range(len(dataset))], history, occupancy)
