"""HLP: the distance and the planners' selection rule against plain references, a hand-made case with known
answers, and `crowdfm hlp` end to end (a saved scorer, and leave-one-scene-out) on hand-made straight walkers."""

import inspect
import json
import typing
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from crowdfm.data.human import human_samples
from crowdfm.errors import CheckpointError, ConfigError
from crowdfm.eval import hlp as hlp_module
from crowdfm.eval.hlp import SELECTORS, hlp, scene_hlp
from crowdfm.models.checkpoint import save_model
from crowdfm.models.flow import FlowModel
from crowdfm.models.inputs import observation_batch
from crowdfm.models.scorer import Scorer
from crowdfm.models.scorer_checkpoint import load_scorer_meta, save_scorer
from crowdfm.observation import Observation
from crowdfm.planning.crowdfm_planner import CrowdFMConfig
from crowdfm.planning.selection import CostConfig, choosable, free_first
from crowdfm.train.candidates import HUMAN, OBS_KEYS, CandidateConfig, CandidateSet, cost_and_free, load_candidates, load_flow
from crowdfm.train.scorer import TrainScorerConfig, evaluate, fit_scorer, train_scorer
from crowdfm.trajectory import DEFAULT_BASIS, mean_waypoint_distance

from tiny_configs import TINY_FLOW_ONE_LEVEL, TINY_SCORER

TIMES = DEFAULT_BASIS.times  # (50,)
K = 8
FAST = CandidateConfig(planner=CrowdFMConfig(num_samples=K), stride=4)


def write_walkers(path: Path, speeds, frames=np.arange(0, 310, 10)) -> Path:
    """Straight walkers (2.5 Hz, tab-separated like ETH/UCY) at `speeds` m/s in different directions."""
    t = frames / 10 * 0.4
    rows = []
    for i, v in enumerate(speeds):
        xy = np.array([4.0 * i, 1.0]) + t[:, None] * v * np.array([np.cos(1.3 * i), np.sin(1.3 * i)])
        rows += [(f, i + 1, x, y) for f, (x, y) in zip(frames, xy)]
    path.write_text("".join(f"{f:.1f}\t{p:.1f}\t{float(x)!r}\t{float(y)!r}\n" for f, p, x, y in sorted(rows)))
    return path


@pytest.fixture(scope="module")
def flow_dir(tmp_path_factory) -> Path:
    """A random-init tiny flow, normaliser fitted to straight lines (samples look like paths in metres)."""
    torch.manual_seed(0)
    model = FlowModel(TINY_FLOW_ONE_LEVEL)
    rng = np.random.default_rng(0)
    lines = np.stack([DEFAULT_BASIS.straight_line(np.zeros(2), s * np.array([np.cos(a), np.sin(a)]))
                      for s, a in zip(rng.uniform(0.3, 1.5, 128), rng.uniform(-0.6, 0.6, 128))])
    model.normalizer.fit(torch.as_tensor(lines, dtype=torch.float32), observation_batch([Observation.empty()]))
    return save_model(model, tmp_path_factory.mktemp("flow"))


class FixedLogits(nn.Module):
    """A stand-in scorer that returns the same logits (K,) for every sample."""

    def __init__(self, logits):
        super().__init__()
        self.logits = torch.as_tensor(logits, dtype=torch.float32)

    def forward(self, inputs, candidates, mask=None):
        return self.logits.expand(candidates.shape[0], -1)


# ---------------------------------------------------------------------------------------------- pieces
@given(shape=st.sampled_from([(3,), (2, 4), ()]), seed=st.integers(0, 2**31))
@settings(max_examples=20, deadline=None)
def test_hlp_distance_matches_a_plain_loop(shape, seed):
    rng = np.random.default_rng(seed)
    paths, future = rng.normal(size=(*shape, 50, 2)), rng.normal(size=(*shape, 50, 2))
    slow = np.zeros(shape)
    for idx in np.ndindex(*shape):
        slow[idx] = sum(np.hypot(*(paths[idx][t] - future[idx][t])) for t in range(50)) / 50
    np.testing.assert_allclose(mean_waypoint_distance(paths, future), slow, rtol=1e-12)


@given(s=st.integers(1, 4), k=st.integers(1, 7), seed=st.integers(0, 2**31))
@settings(max_examples=40, deadline=None)
def test_choosable_is_the_mask_of_the_planners_rule(s, k, seed):
    """The first of `free_first` (what hlp and the planners take) is the lowest rank, first index on ties, among
    the `choosable` candidates: the collision-free ones, or all when none is (a plain loop); numpy and torch."""
    rng = np.random.default_rng(seed)
    rank = rng.integers(0, 3, (s, k)).astype(float)  # ties on purpose
    free = rng.random((s, k)) < 0.5
    mask = choosable(free)
    np.testing.assert_array_equal(choosable(torch.as_tensor(free)).numpy(), mask)
    first = free_first(rank, free)[:, 0]
    for row in range(s):
        allowed = [j for j in range(k) if free[row, j]] or list(range(k))
        assert mask[row].tolist() == [j in allowed for j in range(k)]
        assert first[row] == min(allowed, key=lambda j: (rank[row, j], j))


def hand_made_set() -> CandidateSet:
    """One person walking straight ahead at 1 m/s. Candidate j is the same line shifted sideways by
    offsets[j] metres (HLP exactly |offset|); a standing pedestrian blocks candidate 3's line."""
    offsets = np.array([0.0, 2.0, -1.0, 1.0, 3.0, -2.0, 2.5, -3.0])  # (K,)
    line = DEFAULT_BASIS.straight_line(np.zeros(2), np.array([1.0, 0.0]))  # (2, 11)
    cands = np.repeat(line[None], K, 0)
    cands[:, 1] += offsets[:, None]  # Bernstein coefficients: adding a constant shifts the path
    obs = Observation.empty(goal=(10.0, 0.0), velocity=(1.0, 0.0))
    obs.peds[0] = [2.5, 1.0, 0.0, 0.0]
    obs.peds_mask[0] = True
    return CandidateSet(
        observation={key: getattr(obs, key)[None] for key in OBS_KEYS},
        future=np.stack([TIMES, 0 * TIMES], 1)[None].astype(np.float32), speed=np.ones(1, np.float32),
        scale=np.ones(1, np.float32), candidates=cands[None].astype(np.float32), residual=np.zeros((1, K), np.float32),
        ped_id=np.zeros(1, np.int64), frame=np.zeros(1, np.int64), source=np.array(["hand"]), scene=np.array(["hand"]),
    )


def test_scene_row_on_a_hand_made_case():
    cands = hand_made_set()
    J, cands.free = cost_and_free(cands, CrowdFMConfig().cost_function())
    free = cands.free
    assert free[0].tolist() == [True, True, True, False, True, True, True, True]  # the pedestrian at (2.5, 1)
    assert J[0].argmin() == 0  # the line on the reference is the cheapest
    # the scorer likes candidate 3 best (blocked), then 6: it gets 6, |offset| = 2.5 m
    row = scene_hlp(cands, FixedLogits([0, 1, 2, 9, 0, 0, 5, 0]), J)
    assert row == {"samples": 1, "scorer": pytest.approx(2.5), "cost": pytest.approx(0.0, abs=1e-6),
                   "constant_velocity": pytest.approx(0.0, abs=1e-6), "best_of_k": pytest.approx(0.0, abs=1e-6),
                   "scorer_without_rule": pytest.approx(1.0)}  # without the rule: candidate 3, |offset| 1 m
    without_best = cands.subset(np.array([0]))
    without_best.candidates[0, 0, 1] += 5.0  # candidate 0 moved 5 m away: the floor becomes 1 m (candidates 2, 3)
    assert scene_hlp(without_best, FixedLogits([0] * K), J)["best_of_k"] == pytest.approx(1.0, abs=1e-5)


def test_choose_free_trains_and_measures_the_planners_choice(tmp_path):
    """choose_free: the loss and the validation choose among the collision-free candidates (the planners' rule),
    the scorer still sees all K; without the masks it is an error naming the setting."""
    cands = hand_made_set()
    _, cands.free = cost_and_free(cands, CrowdFMConfig().cost_function())
    scorer = FixedLogits([0, 1, 2, 9, 0, 0, 5, 0])  # likes candidate 3 (blocked, 1 m off) best, then 6 (2.5 m)
    free = evaluate(scorer, cands, lam=0.0, choose_free=True)
    assert free["hlp"] == pytest.approx(2.5) and free["accuracy"] == 0.0 and free["best_of_k"] == pytest.approx(0, abs=1e-6)
    plain = evaluate(scorer, cands, lam=0.0)
    assert plain["hlp"] == pytest.approx(1.0)
    cands.free[0, 0] = False  # the closest choosable one is now candidate 2 or 3 -> 3 is blocked: 2 (1 m)
    assert evaluate(scorer, cands, lam=0.0, choose_free=True)["best_of_k"] == pytest.approx(1.0, abs=1e-5)
    assert choosable(np.zeros((1, K), bool)).all()  # none collision-free: all may be chosen
    cands.free = None
    with pytest.raises(ConfigError, match="choose_free"):
        fit_scorer(cands, None, tmp_path / "s", TrainScorerConfig(steps=1, choose_free=True, init_from_flow=False))


# ---------------------------------------------------------------------------------------------- end to end
def test_hlp_with_a_checkpoint_on_straight_walkers(flow_dir, tmp_path):
    """Straight walkers: constant velocity is exact (HLP 0); the other numbers are the per-sample means."""
    files = (write_walkers(tmp_path / "biwi_eth_a.txt", (1.2, 0.8)), write_walkers(tmp_path / "crowds_zara_a.txt", (1.0,)))
    torch.manual_seed(0)
    save_scorer(Scorer(TINY_SCORER), tmp_path / "scorer")
    out = tmp_path / "hlp"
    result = hlp(human=tuple(map(str, files)), out=str(out), checkpoint=str(tmp_path / "scorer"), flow=str(flow_dir),
                 candidates=FAST, progress=False)
    assert json.loads((out / "hlp.json").read_text()) == result
    assert list(result["scenes"]) == ["eth", "zara"]
    for scene, path in zip(["eth", "zara"], files):
        row = result["scenes"][scene]
        assert set(row) == {"samples", *SELECTORS, "scorer_without_rule"}
        assert row["samples"] == len(list(human_samples(path, 4, 0.2, HUMAN)))
        assert row["constant_velocity"] == pytest.approx(0.0, abs=1e-5)
        assert 0 < row["best_of_k"] <= min(row["scorer"], row["cost"])
    assert (out / "hlp.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(CheckpointError, match="no_scorer_here"):
        hlp(human=(str(files[0]),), out=str(out), checkpoint=str(tmp_path / "no_scorer_here"), flow=str(flow_dir),
            candidates=FAST, progress=False)
    with pytest.raises(ConfigError, match="not both"):
        hlp(human=(str(files[0]),), out=str(out), checkpoint=str(tmp_path / "scorer"), leave_one_out=True)


def test_the_cost_column_is_the_configured_planners_cost(flow_dir, tmp_path):
    """Other cost weights in `candidates.planner`: the same cached candidates (no new cache folder), the cost
    column is that cost function's choice (collision-free first), and hlp.json records the weights."""
    files = (write_walkers(tmp_path / "biwi_eth_c.txt", (1.2, 0.8)), write_walkers(tmp_path / "crowds_zara_c.txt", (1.0,)))
    torch.manual_seed(0)
    save_scorer(Scorer(TINY_SCORER), tmp_path / "scorer")
    common = dict(human=tuple(map(str, files)), checkpoint=str(tmp_path / "scorer"), flow=str(flow_dir),
                  cache=str(tmp_path / "cache"), progress=False)
    default = hlp(out=str(tmp_path / "a"), candidates=FAST, **common)
    short = CandidateConfig(planner=CrowdFMConfig(num_samples=K, cost=CostConfig(desired_speed=0.2, w_goal=50.0)), stride=4)
    result = hlp(out=str(tmp_path / "b"), candidates=short, **common)
    assert len(list((tmp_path / "cache").iterdir())) == 2  # one per file: the cost does not change the candidates
    assert result["settings"]["candidates"]["planner"]["cost"]["w_goal"] == 50.0
    cands = load_candidates(common["human"], *load_flow(str(flow_dir)), short, tmp_path / "cache", progress=False)
    J, free = cost_and_free(cands, short.planner.cost_function())
    pick = free_first(J, free)[:, 0]
    dist = mean_waypoint_distance(DEFAULT_BASIS.positions(cands.candidates), cands.future[:, None]) / cands.scale[:, None]
    for scene in ("eth", "zara"):
        rows = np.flatnonzero(cands.scene == scene)
        assert result["scenes"][scene]["cost"] == pytest.approx(float(dist[rows, pick[rows]].mean()), rel=1e-6)
        for column in ("scorer", "best_of_k", "constant_velocity"):  # the same candidates and scorer
            assert result["scenes"][scene][column] == pytest.approx(default["scenes"][scene][column], rel=1e-6)
    assert [result["scenes"][s]["cost"] for s in ("eth", "zara")] != [default["scenes"][s]["cost"] for s in ("eth", "zara")]


def test_leave_one_out_never_trains_on_the_scene_it_reports(flow_dir, tmp_path):
    files = (write_walkers(tmp_path / "biwi_eth_b.txt", (1.2, 0.8)), write_walkers(tmp_path / "crowds_zara_b.txt", (1.0, 1.5)))
    out = tmp_path / "hlp"
    train = TrainScorerConfig(steps=2, batch_size=4, val_fraction=0.0, model=TINY_SCORER, label_temperature=0.1,
                              mirror=True, choose_free=True, freeze_encoder=True)
    result = hlp(human=tuple(map(str, files)), out=str(out), flow=str(flow_dir), leave_one_out=True, train=train,
                 candidates=FAST, progress=False)
    assert result["settings"]["training"]["steps"] == 2
    assert set(result["scenes"]) == {"eth", "zara"} and result["settings"]["scorer"] == "leave-one-out"
    for scene, other in (("eth", "zara"), ("zara", "eth")):
        meta = load_scorer_meta(out / "loo" / scene)
        assert meta["held_out"] == scene and meta["scenes"] == [other]
        keys = ("steps", "label_temperature", "mirror", "choose_free", "freeze_encoder")
        assert {k: meta["training"][k] for k in keys} == dict(zip(keys, (2, 0.1, True, True, True)))
    assert len(list((out / "cache").iterdir())) == 2  # one candidate cache per file, shared by the folds
    with pytest.raises(ConfigError, match="at least two scenes"):
        hlp(human=(str(files[0]),), out=str(out), flow=str(flow_dir), leave_one_out=True, candidates=FAST,
            progress=False)


def test_cli_signature_parses():
    tyro = pytest.importorskip("tyro")
    with pytest.raises(SystemExit) as exit_info:
        tyro.cli(hlp, args=["--help"])
    assert exit_info.value.code == 0


def test_hlp_and_train_scorer_take_the_same_config_dataclasses():
    """One definition each: a field added to TrainScorerConfig or CandidateConfig is an option of both commands."""
    for name, cls in (("train", TrainScorerConfig), ("candidates", CandidateConfig)):
        assert typing.get_type_hints(hlp)[name] is cls and typing.get_type_hints(train_scorer)[name] is cls
    assert hlp_module.LOO_TRAINING.steps == 1000  # the leave-one-out default, shorter than train-scorer's
    assert inspect.signature(hlp).parameters["candidates"].default == inspect.signature(train_scorer).parameters["candidates"].default
