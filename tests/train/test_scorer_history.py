"""The scorer's history inputs (issue 21): the recent past of a person and of the people around them, read from
the tracks (`crowdfm.data.human.sample_history`), attached to candidate sets and seen by the scorer."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.data.human import PAST_TIMES, HumanConfig, human_samples, sample_history, track_positions
from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.models.scorer import Scorer
from crowdfm.observation import NUM_PEDS
from crowdfm.train.candidates import HISTORY_KEYS, CandidateConfig, CandidateSet, attach_history
from crowdfm.train.optim import OptimizerConfig
from crowdfm.train.scorer import TrainScorerConfig, fit_scorer
from crowdfm.trajectory import DEFAULT_BASIS

from test_train_scorer import synthetic_set, write_tracks
from tiny_configs import TINY_SCORER

NO_SCAN = replace(HumanConfig(), scan=False)
H = len(PAST_TIMES)


# ---------------------------------------------------------------------------------------------- the tracks
def slow_track_positions(frames, xy, query, step):
    """A plain loop: the recorded frame equal to q, else the two consecutive frames around it."""
    pos, ok = np.zeros((len(query), 2)), np.zeros(len(query), bool)
    for i, q in enumerate(query):
        for j in range(len(frames)):
            if frames[j] == q:
                pos[i], ok[i] = xy[j], True
                break
            if j + 1 < len(frames) and frames[j] < q < frames[j + 1] and frames[j + 1] - frames[j] == step:
                w = (q - frames[j]) / step
                pos[i], ok[i] = (1 - w) * xy[j] + w * xy[j + 1], True
                break
    return pos, ok


@given(steps=st.lists(st.sampled_from([1, 1, 1, 2, 3]), min_size=1, max_size=12), seed=st.integers(0, 2**31),
       start=st.integers(-5, 5))
@settings(max_examples=60, deadline=None)
def test_track_positions_match_a_plain_loop(steps, seed, start):
    rng = np.random.default_rng(seed)
    step = 10
    frames = start * step + step * np.r_[0, np.cumsum(steps)]  # gaps where a difference is 2 or 3 steps
    xy = rng.normal(size=(len(frames), 2))
    query = rng.uniform(frames[0] - 2 * step, frames[-1] + 2 * step, 20)
    query = np.r_[query, frames[rng.integers(0, len(frames), 3)]].astype(float)  # recorded frames exactly too
    pos, ok = track_positions(frames, xy, query, step)
    want_pos, want_ok = slow_track_positions(frames, xy, query, step)
    assert ok.tolist() == want_ok.tolist()
    np.testing.assert_allclose(pos, want_pos, atol=1e-12)


def test_sample_history_of_straight_walkers(tmp_path):
    """Three people walking straight at constant speeds: each one's past is -v t in its own ego frame (masked
    before its track starts), and its neighbours' past positions are theirs then, in the same rows as
    `Observation.peds`."""
    frames = np.arange(0, 310, 10)
    t = frames / 10 * 0.4
    people = {1: (frames, np.c_[1.2 * t, 0 * t]), 2: (frames[5:], np.c_[20 - 0.8 * t[5:], 1.0 + 0 * t[5:]]),
              3: (frames, np.c_[3 + 0 * t, -4 + 1.0 * t])}
    path = write_tracks(tmp_path / "walk.txt", people)
    history = sample_history(path, 1, 0.0, NO_SCAN)
    samples = list(human_samples(path, 1, 0.0, NO_SCAN))
    assert [(s.ped_id, s.frame) for s in samples] == list(zip(history["ped_id"], history["frame"]))
    assert history["past"].shape == (len(samples), H, 2) and history["peds_past"].shape == (len(samples), NUM_PEDS, H, 2)
    times = np.asarray(PAST_TIMES)
    for i, s in enumerate(samples):
        v = s.observation.velocity  # ego frame: (speed, 0)
        first = people[s.ped_id][0][0]
        assert history["past_mask"][i].tolist() == (s.frame - times / 0.4 * 10 >= first).tolist()
        m = history["past_mask"][i]
        np.testing.assert_allclose(history["past"][i][m], -v * times[m, None], atol=1e-5)
        peds, peds_mask = s.observation.peds, s.observation.peds_mask
        for j in np.flatnonzero(peds_mask):
            pm = history["peds_past_mask"][i, j]
            np.testing.assert_allclose(history["peds_past"][i, j][pm], peds[j, :2] - peds[j, 2:] * times[pm, None],
                                       atol=1e-5)  # constant-velocity people: where they were (float32 observation)
        assert not history["peds_past_mask"][i][~peds_mask].any()
    assert (~history["past_mask"]).any() and history["past_mask"].any()  # both cases met


def test_attach_history_scales_matches_and_mirrors(tmp_path):
    frames = np.arange(0, 310, 10)
    t = frames / 10 * 0.4
    path = write_tracks(tmp_path / "walk.txt", {1: (frames, np.c_[1.5 * t, 0.1 * t]), 2: (frames, np.c_[t, 5 - t])})
    config = CandidateConfig(stride=3)
    history = sample_history(path, 3, config.min_speed, NO_SCAN)
    n = len(history["frame"])
    rng = np.random.default_rng(0)
    toy = synthetic_set(n)
    order = rng.permutation(n)  # any order of the samples: matched by (file, person, frame)
    cands = toy.subset(np.arange(n))
    cands.source = np.array(["walk"] * n)
    cands.ped_id, cands.frame = history["ped_id"][order], history["frame"][order]
    cands.scale = rng.uniform(0.5, 2.0, n).astype(np.float32)
    attach_history(cands, (str(path),), config)
    assert set(cands.history) == set(HISTORY_KEYS)
    np.testing.assert_allclose(cands.history["past"], history["past"][order] * cands.scale[:, None, None], rtol=1e-6)
    assert (cands.history["peds_past_mask"] == history["peds_past_mask"][order]).all()
    mirrored = cands.mirrored()
    np.testing.assert_allclose(mirrored.history["past"], cands.history["past"] * [1, -1])
    assert (cands.subset(np.arange(3)).history["past"] == cands.history["past"][:3]).all()
    assert CandidateSet.concat([cands, cands]).history["past"].shape[0] == 2 * n
    cands.frame = cands.frame + 1  # no such sample
    with pytest.raises(Exception, match="no history for sample"):
        attach_history(cands, (str(path),), config)


# ---------------------------------------------------------------------------------------------- the scorer
def random_history(b: int, m: int, g: torch.Generator) -> dict[str, torch.Tensor]:
    return {"past": torch.randn(b, H, 2, generator=g), "past_mask": torch.rand(b, H, generator=g) > 0.3,
            "peds_past": torch.randn(b, m, H, 2, generator=g), "peds_past_mask": torch.rand(b, m, H, generator=g) > 0.3}


def test_scorer_with_history_shapes_errors_and_equivariance():
    g = torch.Generator().manual_seed(0)
    scorer = Scorer(replace(TINY_SCORER, history=True)).eval()
    inputs = {"points": torch.randn(2, 6, 2, generator=g), "points_mask": torch.rand(2, 6, generator=g) > 0.3,
              "peds": torch.randn(2, 4, 4, generator=g), "peds_mask": torch.tensor([[True, True, False, True]] * 2),
              "heading": torch.tensor([[1.0, 0.0], [0.6, 0.8]]), "velocity": torch.randn(2, 2, generator=g),
              "acceleration": torch.randn(2, 2, generator=g)}
    cand = 2 * torch.randn(2, 6, 2, 11, generator=g)  # (B, K, 2, n+1)
    m = inputs["peds"].shape[1]
    past = random_history(2, m, g)
    logits = scorer(inputs, cand, None, past)
    assert logits.shape == (2, 6) and torch.isfinite(logits).all()
    perm = torch.randperm(6, generator=g)
    torch.testing.assert_close(scorer(inputs, cand[:, perm], None, past), logits[:, perm])
    other = {**past, "past": past["past"] + 1.0}
    assert not torch.allclose(scorer(inputs, cand, None, other), logits)  # the past is seen
    hidden = {**past, "past": past["past"] + 100.0, "past_mask": torch.zeros(2, H, dtype=torch.bool)}
    masked = {**past, "past_mask": torch.zeros(2, H, dtype=torch.bool)}
    torch.testing.assert_close(scorer(inputs, cand, None, hidden), scorer(inputs, cand, None, masked))  # unknown = unseen
    with pytest.raises(CrowdFMError, match="history=True"):
        scorer(inputs, cand)
    with pytest.raises(CrowdFMError, match="peds_past"):
        scorer(inputs, cand, None, {**past, "peds_past": past["peds_past"][:, :, :2]})
    with pytest.raises(CrowdFMError, match="non-finite"):
        scorer(inputs, cand, None, {**past, "past": past["past"] * float("nan")})
    with pytest.raises(ConfigError, match="past_times"):
        replace(TINY_SCORER, past_times=(0.5, -1.0))


def turning_set(n: int, seed: int) -> CandidateSet:
    """A toy only the past can solve: two candidates, arcs bending left and right; every person walks at 1 m/s
    along x now and keeps turning the way they were turning (their past path is the same arc, run backwards),
    so the present observation (the same for everybody) cannot tell the two apart."""
    rng = np.random.default_rng(seed)
    toy = synthetic_set(n, k=2, seed=seed)
    side = rng.choice([-1.0, 1.0], n)  # +1: turning left
    rate = 0.25  # rad/s
    t = DEFAULT_BASIS.times
    arc = lambda s, tt: np.stack([np.sin(rate * tt) / rate, s * (1 - np.cos(rate * tt)) / rate], -1)  # noqa: E731
    paths = np.stack([arc(1.0, t), arc(-1.0, t)])  # (2, N, 2)
    coeffs = np.stack([DEFAULT_BASIS.fit(p) for p in paths])  # (2 candidates, 2 axes, n+1)
    toy.candidates = np.broadcast_to(coeffs, (n, *coeffs.shape)).astype(np.float32).copy()
    toy.future = np.stack([arc(s, t) for s in side]).astype(np.float32)
    toy.observation["velocity"] = np.tile([1.0, 0.0], (n, 1)).astype(np.float32)
    toy.observation["heading"] = np.tile([1.0, 0.0], (n, 1)).astype(np.float32)
    toy.observation["goal"] = np.tile([5.0, 0.0], (n, 1)).astype(np.float32)
    toy.observation["subgoal"] = np.tile([3.0, 0.0], (n, 1)).astype(np.float32)
    times = np.asarray(PAST_TIMES)
    m = toy.observation["peds"].shape[1]
    toy.history = {"past": np.stack([arc(s, -times) for s in side]).astype(np.float32),
                   "past_mask": np.ones((n, H), bool), "peds_past": np.zeros((n, m, H, 2), np.float32),
                   "peds_past_mask": np.zeros((n, m, H), bool)}
    return toy


@pytest.mark.parametrize("history", [False, True])
def test_the_past_tells_which_way_a_turning_person_goes(tmp_path, history):
    torch.set_num_threads(1)
    config = TrainScorerConfig(steps=150, batch_size=32, optim=OptimizerConfig(lr=3e-3, warmup=10), val_every=150,
                               ckpt_every=150, init_from_flow=False, label_temperature=0.0,
                               model=replace(TINY_SCORER, history=history))
    result = fit_scorer(turning_set(256, 0), turning_set(128, 1), tmp_path, config, progress=False)
    accuracy = result.history["val"][-1]["accuracy"]
    if history:
        assert accuracy > 0.95
    else:
        assert accuracy < 0.7  # the same observation for both sides: chance, 0.5


def test_the_cache_key_follows_keep_going_and_its_speed(monkeypatch, tmp_path):
    """Caches made before keep_going existed keep their keys; keep_going, and the speed below which it adds no
    candidate, give new ones (never stale candidates)."""
    from crowdfm.planning.crowdfm_planner import CrowdFMConfig
    from crowdfm.train import candidates as module

    path = write_tracks(tmp_path / "walk.txt", {1: (np.arange(0, 100, 10), np.c_[np.arange(10.0), np.zeros(10)])})
    plain = module._cache_key(path, "f", CandidateConfig())
    assert "keep_going" not in CandidateConfig().key_settings()["planner"]
    keep = module._cache_key(path, "f", CandidateConfig(planner=CrowdFMConfig(keep_going=True)))
    monkeypatch.setattr(module, "KEEP_GOING_MIN_SPEED", 0.3)
    slower = module._cache_key(path, "f", CandidateConfig(planner=CrowdFMConfig(keep_going=True)))
    assert len({plain, keep, slower}) == 3
