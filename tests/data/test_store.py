"""HDF5 shard store: round trips, padding, manifest, and detection of missing/corrupted/truncated shards."""

import json
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.data.store import (
    MANIFEST,
    MAX_MODES,
    ExpertSample,
    ShardStore,
    file_sha256,
    make_schema,
    stack_samples,
    synthetic_sample,
)
from crowdfm.errors import DataError
from crowdfm.observation import Observation


def _samples(n, seed=0, world="w"):
    rng = np.random.default_rng(seed)
    return [synthetic_sample(rng, world=world, seed=i // 3, step=5 * i) for i in range(n)]


def test_round_trip_restores_every_field(tmp_path):
    samples = _samples(7)
    store = ShardStore(tmp_path, schema=make_schema())
    info = store.append(stack_samples(samples))
    cols = ShardStore(tmp_path).load(info)
    for i, s in enumerate(samples):
        back = ExpertSample.from_columns(cols, i)
        for name, v in s.observation.as_dict().items():
            np.testing.assert_array_equal(getattr(back.observation, name), v, err_msg=name)
        np.testing.assert_array_equal(back.coeffs, s.coeffs)
        np.testing.assert_array_equal(back.costs, s.costs)
        np.testing.assert_array_equal(back.residuals, s.residuals)
        assert (back.world, back.seed, back.step, back.executor) == (s.world, s.seed, s.step, s.executor)


@settings(max_examples=25, deadline=None)
@given(k=st.integers(1, MAX_MODES), seed=st.integers(0, 2**31 - 1))
def test_record_pads_modes_with_zeros_and_masks_them(k, seed):
    s = synthetic_sample(np.random.default_rng(seed), num_modes=k)
    row = s.record()
    assert row["expert_coeffs"].shape == (MAX_MODES, 2, 11)
    np.testing.assert_array_equal(row["expert_mask"], np.arange(MAX_MODES) < k)
    np.testing.assert_array_equal(row["expert_coeffs"][:k], s.coeffs)
    assert not row["expert_coeffs"][k:].any() and not row["expert_costs"][k:].any()
    np.testing.assert_array_equal(row["expert_residuals"][:k], s.residuals)


def test_manifest_lists_shards_with_counts_and_checksums(tmp_path):
    store = ShardStore(tmp_path, schema=make_schema())
    store.append(stack_samples(_samples(4)))
    store.append(stack_samples(_samples(6, seed=1)))
    manifest = json.loads((tmp_path / MANIFEST).read_text())
    assert [s["num_samples"] for s in manifest["shards"]] == [4, 6]
    assert manifest["num_samples"] == 10
    for s in manifest["shards"]:
        assert s["sha256"] == file_sha256(tmp_path / s["name"])
    reopened = ShardStore(tmp_path)
    assert reopened.num_samples == 10 and [s.name for s in reopened.shards] == ["shard_00000.h5", "shard_00001.h5"]
    assert not list(tmp_path.glob("*.tmp"))


def test_checksum_mismatch_names_the_shard_and_fast_option_skips_it(tmp_path):
    store = ShardStore(tmp_path, schema=make_schema())
    store.append(stack_samples(_samples(3)))
    manifest = json.loads((tmp_path / MANIFEST).read_text())
    manifest["shards"][0]["sha256"] = "0" * 64
    (tmp_path / MANIFEST).write_text(json.dumps(manifest))
    store = ShardStore(tmp_path)
    with pytest.raises(DataError, match="shard_00000.h5 is corrupted"):
        store.load(store.shards[0])
    assert len(store.load(store.shards[0], verify=False)["world"]) == 3


def test_flipped_bytes_are_detected(tmp_path):
    store = ShardStore(tmp_path, schema=make_schema())
    info = store.append(stack_samples(_samples(50)))
    path = tmp_path / info.name
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(DataError, match="shard_00000.h5"):
        store.load(info)


def test_truncated_shard_is_reported_even_without_verification(tmp_path):
    store = ShardStore(tmp_path, schema=make_schema())
    info = store.append(stack_samples(_samples(20)))
    path = tmp_path / info.name
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    with pytest.raises(DataError, match="shard_00000.h5 is unreadable"):
        store.load(info, verify=False)


def test_missing_shard_and_missing_manifest(tmp_path):
    store = ShardStore(tmp_path / "d", schema=make_schema())
    info = store.append(stack_samples(_samples(2)))
    (tmp_path / "d" / info.name).unlink()
    with pytest.raises(DataError, match="shard_00000.h5 is missing"):
        store.load(info)
    with pytest.raises(DataError, match="manifest.json not found"):
        ShardStore(tmp_path / "nothing")
    (tmp_path / "d" / MANIFEST).write_text("{not json")
    with pytest.raises(DataError, match="malformed"):
        ShardStore(tmp_path / "d")


def test_append_rejects_columns_that_do_not_match_the_schema(tmp_path):
    store = ShardStore(tmp_path, schema=make_schema())
    cols = stack_samples(_samples(3))
    cols["points"] = cols["points"][:, :50]
    with pytest.raises(DataError, match="points"):
        store.append(cols)
    with pytest.raises(DataError, match="schema"):
        ShardStore(tmp_path, schema=make_schema(num_points=50)).append(stack_samples(_samples(1)))


def test_a_crash_before_the_rename_leaves_no_shard_and_the_manifest_unchanged(tmp_path, monkeypatch):
    store = ShardStore(tmp_path, schema=make_schema())
    store.append(stack_samples(_samples(2)))
    before = (tmp_path / MANIFEST).read_text()

    def crash(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        store.append(stack_samples(_samples(2, seed=1)))
    monkeypatch.undo()
    assert (tmp_path / MANIFEST).read_text() == before
    assert not (tmp_path / "shard_00001.h5").exists()
    reopened = ShardStore(tmp_path)
    assert reopened.num_samples == 2
    assert reopened.remove_stale_temporaries() == ["shard_00001.h5.tmp"]
    assert not list(tmp_path.glob("*.tmp"))


def test_expert_sample_validation_names_the_field():
    obs = Observation.empty()
    c = np.zeros((2, 2, 11))
    with pytest.raises(DataError, match="coeffs"):
        ExpertSample(obs, np.zeros((0, 2, 11)), [], [], "w", 0, 0)
    with pytest.raises(DataError, match="costs"):
        ExpertSample(obs, c, [1.0], [0.0, 0.0], "w", 0, 0)
    with pytest.raises(DataError, match="residuals"):
        ExpertSample(obs, c, [1.0, 2.0], [0.0, np.nan], "w", 0, 0)
    with pytest.raises(DataError, match="max_modes"):
        ExpertSample(obs, np.zeros((9, 2, 11)), np.zeros(9), np.zeros(9), "w", 0, 0).record()
    with pytest.raises(DataError, match="empty"):
        stack_samples([])
