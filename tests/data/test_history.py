"""The CrowdSurfer data: each sample's pedestrian history from the earlier samples of its episode, against a
direct lookup, and the same window as the live planner's `TrackHistory` when every step is there."""

import numpy as np
import pytest

from crowdfm.data.history import from_items, history_index, load_split
from crowdfm.data.store import ShardStore, make_schema, stack_samples, synthetic_sample
from crowdfm.errors import DataError
from crowdfm.models.crowdsurfer.inputs import HistoryConfig, TrackHistory


def test_history_index_finds_the_lagged_samples_of_the_same_episode():
    world = np.array(["a", "a", "a", "b", "a", "b"])
    seed = np.array([1, 1, 1, 1, 2, 1])
    step = np.array([0, 5, 15, 5, 5, 10])
    index = history_index(world, seed, step, (10, 5, 0))
    np.testing.assert_array_equal(index, [[-1, -1, 0], [-1, 0, 1], [1, -1, 2], [-1, -1, 3], [-1, -1, 4], [-1, 3, 5]])
    with pytest.raises(DataError, match="same episode and step"):
        history_index(np.array(["a", "a"]), np.array([1, 1]), np.array([5, 5]), (0,))


def _episode(rng, steps, world="w", seed=7):
    """Samples of one episode at the given steps, the pedestrian x of each report = its step."""
    samples = []
    for step in steps:
        s = synthetic_sample(rng, world=world, seed=seed, step=step)
        s.observation.peds[:] = 0.0
        s.observation.peds_mask[:] = False
        s.observation.peds[0] = [float(step), 1.0, 0.0, 0.0]
        s.observation.peds_mask[0] = True
        samples.append(s)
    return samples


def _items(samples):
    items = [{**s.observation.as_dict(), "expert_coeffs": np.pad(s.coeffs, ((0, 8 - len(s.coeffs)), (0, 0), (0, 0))),
              "expert_mask": np.arange(8) < len(s.coeffs)} for s in samples]
    return items, [(s.world, s.seed, s.step) for s in samples]


def test_window_of_a_full_episode_is_the_live_planners_window():
    """Labelled every 5 steps with none missing: the data's window at step s is what TrackHistory, pushed the report
    of every control step, returns at step s (the reports between labels do not enter a stride-5 window)."""
    config = HistoryConfig()
    rng = np.random.default_rng(0)
    samples = _episode(rng, range(0, 60, 5))
    split = from_items(*_items(samples), config)
    live = TrackHistory(config)
    for step in range(60):
        live.push(np.array([[float(step), 1.0, 0.0, 0.0]]), np.array([True]))
        if step % 5 == 0:
            peds, mask = split.window([step // 5])
            want_peds, want_mask = live.window()
            np.testing.assert_array_equal(mask[0], want_mask)
            np.testing.assert_array_equal(peds[0], want_peds)


def test_missing_steps_and_other_episodes_are_masked():
    rng = np.random.default_rng(1)
    samples = _episode(rng, [0, 5, 15, 20]) + _episode(rng, [5, 10], seed=8)
    split = from_items(*_items(samples), HistoryConfig())
    peds, mask = split.window([3, 5])
    # step 20 of seed 7: reports at 0, 5, (10 missing), 15, 20
    np.testing.assert_array_equal(mask[0, :, 0], [True, True, False, True, True])
    np.testing.assert_array_equal(peds[0, :, 0, 0], [0.0, 5.0, 0.0, 15.0, 20.0])
    # step 10 of seed 8: only its own episode's step 5 and itself
    np.testing.assert_array_equal(mask[1, :, 0], [False, False, False, True, True])
    assert not mask[:, :, 1:].any()
    inputs = split.inputs([3, 5])
    assert inputs["peds"].shape == (2, 5, 10, 4) and inputs["occupancy"].shape == (2, 1, 60, 60)


def test_choose_modes_takes_valid_modes_only():
    rng = np.random.default_rng(2)
    samples = _episode(rng, [0, 5])
    split = from_items(*_items(samples), HistoryConfig())
    chosen = split.choose_modes(np.zeros(200, int), np.random.default_rng(0)).numpy()
    valid = split.coeffs[0][split.coeffs_mask[0]]
    assert all(np.any(np.all(np.isclose(c, valid), axis=(1, 2))) for c in chosen)
    modes, sample = split.all_modes()
    assert len(modes) == split.coeffs_mask.sum() and set(sample) == {0, 1}


def test_load_split_checks_the_stride_against_the_datasets_labelling(tmp_path):
    rng = np.random.default_rng(3)
    store = ShardStore(tmp_path / "d", schema=make_schema())
    store.meta["config"] = {"label_every": 5}
    store.append(stack_samples(_episode(rng, range(0, 40, 5), seed=1) + _episode(rng, range(0, 40, 5), seed=2)))
    split = load_split(str(tmp_path / "d"), "train", HistoryConfig(), val_fraction=0.5)
    assert len(split) == 8
    assert load_split(str(tmp_path / "d"), "val", HistoryConfig(stride=10), val_fraction=0.5).history.shape == (8, 5)
    with pytest.raises(DataError, match="multiple of it"):
        load_split(str(tmp_path / "d"), "train", HistoryConfig(stride=3), val_fraction=0.5)
