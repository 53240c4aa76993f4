"""ExpertDataset: item contents against the stored rows, the leak-free episode split, caching."""

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.data.dataset import TENSOR_FIELDS, ExpertDataset, split_groups
from crowdfm.data.store import MANIFEST, ExpertSample, ShardStore, make_schema, stack_samples, synthetic_sample
from crowdfm.errors import ConfigError, DataError

EXPECTED = {
    "points": ((100, 2), torch.float32),
    "points_mask": ((100,), torch.bool),
    "peds": ((10, 4), torch.float32),
    "peds_mask": ((10,), torch.bool),
    "heading": ((2,), torch.float32),
    "subgoal": ((2,), torch.float32),
    "goal": ((2,), torch.float32),
    "velocity": ((2,), torch.float32),
    "acceleration": ((2,), torch.float32),
    "expert_coeffs": ((8, 2, 11), torch.float32),
    "expert_mask": ((8,), torch.bool),
    "expert_costs": ((8,), torch.float32),
    "expert_residuals": ((8,), torch.float32),
}


def _episodes(num_episodes, per_episode=4, seed=0):
    """Samples of `num_episodes` episodes over 3 worlds, in episode order."""
    rng = np.random.default_rng(seed)
    return [synthetic_sample(rng, world=f"world{e % 3}", seed=100 + e // 3, step=5 * t)
            for e in range(num_episodes) for t in range(per_episode)]


def _write(root, samples, shard_size):
    store = ShardStore(root, schema=make_schema())
    for i in range(0, len(samples), shard_size):
        store.append(stack_samples(samples[i:i + shard_size]))
    return store


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("expert")
    _write(root, _episodes(30), shard_size=7)  # shard boundaries cut through episodes
    return root


def test_items_hold_the_documented_tensors_equal_to_the_stored_rows(dataset_dir):
    store = ShardStore(dataset_dir)
    cols = {k: np.concatenate([store.load(s)[k] for s in store.shards]) for k in store.schema}
    rows = {(str(w), int(s), int(t)): i for i, (w, s, t) in enumerate(zip(cols["world"], cols["seed"], cols["step"]))}
    for split in ("train", "val"):
        ds = ExpertDataset(dataset_dir, split=split, val_fraction=0.2)
        for i in range(len(ds)):
            item = ds[i]
            assert set(item) == set(TENSOR_FIELDS)
            ref = ExpertSample.from_columns(cols, rows[ds.provenance(i)])
            for name, (shape, dtype) in EXPECTED.items():
                assert item[name].shape == shape and item[name].dtype == dtype, name
            for name, v in ref.observation.as_dict().items():
                np.testing.assert_array_equal(item[name].numpy(), v, err_msg=name)
            k = len(ref.coeffs)
            np.testing.assert_array_equal(item["expert_coeffs"][:k].numpy(), ref.coeffs)
            np.testing.assert_array_equal(item["expert_costs"][:k].numpy(), ref.costs)
            assert item["expert_mask"].sum() == k


def test_split_partitions_episodes_without_leakage(dataset_dir):
    train = ExpertDataset(dataset_dir, split="train", val_fraction=0.2)
    val = ExpertDataset(dataset_dir, split="val", val_fraction=0.2)
    assert len(train) + len(val) == 120
    assert train.groups.isdisjoint(val.groups)
    assert len(train.groups | val.groups) == 30 and len(val.groups) == 6
    assert {train.provenance(i)[:2] for i in range(len(train))} == train.groups
    assert {val.provenance(i)[:2] for i in range(len(val))} == val.groups
    other = ExpertDataset(dataset_dir, split="val", val_fraction=0.2, seed=1)
    assert other.groups != val.groups  # the seed picks the split


def test_split_does_not_depend_on_how_samples_are_sharded(tmp_path):
    samples = _episodes(12)
    a = ExpertDataset(_write(tmp_path / "a", samples, 5).root, split="val", val_fraction=0.25)
    b = ExpertDataset(_write(tmp_path / "b", samples[::-1], 48).root, split="val", val_fraction=0.25)
    assert a.groups == b.groups and len(a) == len(b) == 12


@settings(max_examples=40, deadline=None)
@given(n=st.integers(0, 60), frac=st.floats(0.0, 0.95), seed=st.integers(0, 1000))
def test_split_groups_properties(n, frac, seed):
    groups = [(f"w{i % 4}", i) for i in range(n)]
    val = split_groups(groups, frac, seed)
    assert val <= set(groups)
    if n >= 2 and frac > 0:
        assert 1 <= len(val) <= n - 1
        assert abs(len(val) - frac * n) <= 1.0
    elif frac == 0:
        assert not val
    assert split_groups(list(reversed(groups)), frac, seed) == val


def test_small_cache_still_returns_the_right_items(dataset_dir):
    full = ExpertDataset(dataset_dir, val_fraction=0.1)
    tiny = ExpertDataset(dataset_dir, val_fraction=0.1, cache_shards=1)
    order = np.random.default_rng(0).permutation(len(full))
    for i in order[:40]:
        a, b = full[int(i)], tiny[int(i)]
        assert all(torch.equal(a[k], b[k]) for k in TENSOR_FIELDS)
    assert len(tiny._cache) == 1


def test_dataloader_batches(dataset_dir):
    loader = torch.utils.data.DataLoader(ExpertDataset(dataset_dir), batch_size=16, shuffle=True,
                                         generator=torch.Generator().manual_seed(0))
    batch = next(iter(loader))
    assert batch["expert_coeffs"].shape == (16, 8, 2, 11) and batch["peds_mask"].dtype == torch.bool


def test_bad_arguments_and_corruption(dataset_dir, tmp_path):
    with pytest.raises(ConfigError, match="split"):
        ExpertDataset(dataset_dir, split="test")
    with pytest.raises(ConfigError, match="val_fraction"):
        ExpertDataset(dataset_dir, val_fraction=1.0)
    with pytest.raises(ConfigError, match="cache_shards"):
        ExpertDataset(dataset_dir, cache_shards=0)
    ds = ExpertDataset(dataset_dir)
    with pytest.raises(IndexError):
        ds[len(ds)]
    root = _write(tmp_path / "c", _episodes(3), 4).root
    manifest = json.loads((root / MANIFEST).read_text())
    manifest["shards"][1]["sha256"] = "f" * 64
    (root / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(DataError, match="shard_00001.h5"):
        ExpertDataset(root)
    assert len(ExpertDataset(root, verify=False, val_fraction=0.0)) == 12
