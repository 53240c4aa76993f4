"""The expert dataset as a map-style torch ``Dataset`` with a leak-free train/validation split.

    ds = ExpertDataset("data/expert", split="train", val_fraction=0.1, seed=0)
    item = ds[0]   # dict of tensors: points (100, 2), ..., expert_coeffs (8, 2, 11), expert_mask (8,), ...

Split: samples are grouped by episode, the pair (world, seed). Each group gets a score from a hash of
(split seed, world, episode seed); the `val_fraction` of groups with the lowest scores (at least one when there
are two or more groups and val_fraction > 0) form the validation split. No episode is in both splits, and the
split does not depend on shard order.

Caching: a shard is read whole (decompressed) on first access and kept, ``cache_shards`` at a time (least
recently used dropped first; None keeps all). About 2 kB per sample: 100k samples take ~200 MB. DataLoader
workers each hold their own cache.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from crowdfm.data.store import OBSERVATION_FIELDS, ShardStore
from crowdfm.errors import ConfigError

TENSOR_FIELDS = (*OBSERVATION_FIELDS, "expert_coeffs", "expert_mask", "expert_costs", "expert_residuals")
"""the fields each item holds, as tensors"""


def _group_score(seed: int, world: str, episode_seed: int) -> float:
    """A stable pseudo-random number in [0, 1) for an episode group."""
    digest = hashlib.sha256(f"{seed}|{world}|{episode_seed}".encode()).digest()
    return int.from_bytes(digest[:8], "little") / 2.0**64


def split_groups(groups: list[tuple[str, int]], val_fraction: float, seed: int) -> set[tuple[str, int]]:
    """The validation groups among distinct (world, seed) `groups`."""
    if not 0.0 <= val_fraction < 1.0:
        raise ConfigError(f"val_fraction must be in [0, 1), got {val_fraction!r}")
    ranked = sorted(groups, key=lambda g: _group_score(seed, *g))
    n_val = round(val_fraction * len(ranked))
    if val_fraction > 0 and len(ranked) >= 2:
        n_val = min(max(n_val, 1), len(ranked) - 1)
    return set(ranked[:n_val])


class ExpertDataset(Dataset):
    """Map-style dataset over the samples of one split of an expert dataset folder."""

    def __init__(self, root: str | Path, split: str = "train", val_fraction: float = 0.1, seed: int = 0,
                 verify: bool = True, cache_shards: int | None = None):
        """root: dataset folder (manifest.json + shards); split: "train" or "val"; val_fraction: share of
        episode groups held out; seed: split seed; verify: check shard checksums on first read;
        cache_shards: shards kept decompressed in memory (None: all)."""
        if split not in ("train", "val"):
            raise ConfigError(f"split must be 'train' or 'val', got {split!r}")
        if cache_shards is not None and cache_shards < 1:
            raise ConfigError(f"cache_shards must be None or >= 1, got {cache_shards!r}")
        self.store = ShardStore(root)
        self.split, self.verify, self.cache_shards = split, verify, cache_shards
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        provenance = [self.store.load(s, verify=verify, fields=("world", "seed")) for s in self.store.shards]
        pairs = [list(zip(p["world"].tolist(), p["seed"].tolist())) for p in provenance]
        val = split_groups(sorted({g for shard in pairs for g in shard}), val_fraction, seed)
        keep = [(i, r) for i, shard in enumerate(pairs) for r, g in enumerate(shard) if (g in val) == (split == "val")]
        self._index = np.array(keep, dtype=np.int64).reshape(-1, 2)  # (len, 2): shard, row
        self._groups = {g for shard in pairs for g in shard if (g in val) == (split == "val")}

    def __len__(self) -> int:
        return len(self._index)

    @property
    def groups(self) -> set[tuple[str, int]]:
        """The (world, episode seed) groups in this split."""
        return set(self._groups)

    def _shard(self, i: int) -> dict[str, np.ndarray]:
        if i in self._cache:
            self._cache.move_to_end(i)
        else:
            # The checksum was verified at construction when `verify`; shapes are checked here.
            self._cache[i] = self.store.load(self.store.shards[i], verify=False)
            if self.cache_shards is not None and len(self._cache) > self.cache_shards:
                self._cache.popitem(last=False)
        return self._cache[i]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"ExpertDataset index {index} out of range for {len(self)} samples")
        shard, row = self._index[index]
        cols = self._shard(int(shard))
        return {name: torch.tensor(cols[name][row]) for name in TENSOR_FIELDS}

    def provenance(self, index: int) -> tuple[str, int, int]:
        """(world, episode seed, step) of sample `index`."""
        shard, row = self._index[index]
        cols = self._shard(int(shard))
        return str(cols["world"][row]), int(cols["seed"][row]), int(cols["step"][row])
