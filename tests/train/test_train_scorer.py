"""Scorer training on human walks: candidates (made as the planner makes them, cached, resumable), labels,
the loop (learns, checkpoints, resumes bit for bit) and the `train-scorer` entry point; tiny models only."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.data.human import human_samples
from crowdfm.errors import CrowdFMError, CheckpointError, ConfigError, DataError
from crowdfm.models.checkpoint import load_training_state, save_model
from crowdfm.models.encoders import EncoderConfig
from crowdfm.models.flow import FlowModel
from crowdfm.models.inputs import observation_batch
from crowdfm.models.scorer import ScorerConfig, closest_candidate, path_distance
from crowdfm.models.scorer_checkpoint import load_scorer, load_scorer_meta
from crowdfm.observation import Observation
from crowdfm.planning.base import make_planner
from crowdfm.planning.crowdfm_planner import CrowdFMConfig
from crowdfm.planning.guidance import GuidanceConfig
from crowdfm.planning.selection import CostConfig
from crowdfm.train import candidates as candidates_module
from crowdfm.train import scorer as train_module
from crowdfm.train.candidates import (
    HUMAN, OBS_KEYS, CandidateConfig, CandidateSet, candidate_planner, generate_candidates, load_flow,
)
from crowdfm.train.optim import OptimizerConfig
from crowdfm.train.scorer import TrainScorerConfig, evaluate, fit_scorer, train_scorer
from crowdfm.trajectory import DEFAULT_BASIS

from tiny_configs import TINY_ENCODER as ENCODER, TINY_FLOW_ONE_LEVEL as TINY_FLOW, TINY_SCORER

K = 8
FAST = CandidateConfig(planner=CrowdFMConfig(num_samples=K, steps=2), stride=3)


def write_tracks(path: Path, people: dict) -> Path:
    """people: id -> (frames (T,), xy (T, 2)); tab-separated rows in frame order, like ETH/UCY."""
    rows = sorted((f, pid, x, y) for pid, (frames, xy) in people.items() for f, (x, y) in zip(frames, xy))
    path.write_text("".join(f"{f:.1f}\t{pid:.1f}\t{float(x)!r}\t{float(y)!r}\n" for f, pid, x, y in rows))
    return path


def walkers(path: Path, speeds=(1.2, 0.7, 1.8)) -> Path:
    """Straight walkers at the given speeds in different directions, frames 0..300 (2.5 Hz)."""
    frames = np.arange(0, 310, 10)
    t = frames / 10 * 0.4
    people = {}
    for i, v in enumerate(speeds):
        angle = 2.0 * i
        start = np.array([3.0 * i, -2.0 * i])
        people[i + 1] = (frames, start + t[:, None] * v * np.array([np.cos(angle), np.sin(angle)]))
    return write_tracks(path, people)


@pytest.fixture(scope="module")
def flow_dir(tmp_path_factory) -> Path:
    """A random-init tiny flow whose normaliser is fitted to straight lines (samples look like paths in metres)."""
    torch.manual_seed(0)
    model = FlowModel(TINY_FLOW)
    rng = np.random.default_rng(0)
    lines = np.stack([DEFAULT_BASIS.straight_line(np.zeros(2), s * np.array([np.cos(a), np.sin(a)]))
                      for s, a in zip(rng.uniform(0.3, 1.5, 128), rng.uniform(-0.6, 0.6, 128))])
    model.normalizer.fit(torch.as_tensor(lines, dtype=torch.float32), observation_batch([Observation.empty()]))
    return save_model(model, tmp_path_factory.mktemp("flow"))


@pytest.fixture(scope="module")
def flow(flow_dir):
    return load_flow(str(flow_dir))


def synthetic_set(n: int, k: int = K, seed: int = 0) -> CandidateSet:
    """A learnable toy: candidates are straight lines in random directions and speeds, the person walks on
    at their current velocity, so the right candidate is the one that matches `velocity`."""
    rng = np.random.default_rng(seed)
    angles, speeds = rng.uniform(-1.0, 1.0, (n, k)), rng.uniform(0.4, 1.6, (n, k))
    vel = np.stack([speeds * np.cos(angles), speeds * np.sin(angles)], -1)  # (n, k, 2)
    cands = vel[..., None] * DEFAULT_BASIS.straight_line(np.zeros(2), np.ones(2))[None, None]  # (n, k, 2, 11)
    truth = rng.integers(0, k, n)
    v0 = vel[np.arange(n), truth] + rng.normal(0, 0.03, (n, 2))  # (n, 2)
    obs = [Observation.empty(goal=tuple(5 * v0[i] / np.linalg.norm(v0[i])), velocity=tuple(v0[i])) for i in range(n)]
    return CandidateSet(
        observation={key: np.stack([getattr(o, key) for o in obs]) for key in OBS_KEYS},
        future=(v0[:, None, :] * DEFAULT_BASIS.times[:, None]).astype(np.float32),
        speed=np.linalg.norm(v0, axis=1).astype(np.float32), scale=np.ones(n, np.float32),
        candidates=cands.astype(np.float32), residual=rng.uniform(0, 0.5, (n, k)).astype(np.float32),
        ped_id=np.arange(n), frame=np.zeros(n, np.int64), source=np.array(["toy"] * n), scene=np.array(["toy"] * n),
    )


# ---------------------------------------------------------------------------------------------- labels
@given(b=st.integers(1, 3), k=st.integers(1, 6), seed=st.integers(0, 2**31))
@settings(max_examples=25, deadline=None)
def test_label_is_the_argmin_of_the_path_distance(b, k, seed):
    rng = np.random.default_rng(seed)
    paths, future = rng.normal(size=(b, k, 50, 2)), rng.normal(size=(b, 50, 2))
    slow = np.array([[np.mean([np.hypot(*(paths[i, j, t] - future[i, t])) for t in range(50)]) for j in range(k)]
                     for i in range(b)])
    dist = path_distance(torch.as_tensor(paths), torch.as_tensor(future)).numpy()
    np.testing.assert_allclose(dist, slow, rtol=1e-12)
    assert closest_candidate(torch.as_tensor(paths), torch.as_tensor(future)).tolist() == slow.argmin(1).tolist()


# ---------------------------------------------------------------------------------------------- candidates
def test_candidate_config_validation_and_world_scale():
    with pytest.raises(ConfigError, match="stride"):
        CandidateConfig(stride=0)
    with pytest.raises(ConfigError, match="planner.checkpoint"):  # the flow is --flow, never silently another
        CandidateConfig(planner=CrowdFMConfig(checkpoint="runs/flow"))
    with pytest.raises(ConfigError, match="speed_reference"):
        CandidateConfig(speed_reference=float("nan"))
    with pytest.raises(ConfigError, match="scale_range"):
        CandidateConfig(scale_range=(2.0, 1.0))
    with pytest.raises(ConfigError, match="min_speed"):
        CandidateConfig(min_speed=-1.0)
    cfg = CandidateConfig()  # the person walks at 1 m/s in the scaled world, s within (0.4, 2)
    assert cfg.scale(1.0) == 1.0 and cfg.scale(1.6) == pytest.approx(0.625) and cfg.scale(0.8) == pytest.approx(1.25)
    assert cfg.scale(5.0) == 0.4 and cfg.scale(0.1) == 2.0 and cfg.scale(0.0) == 2.0


def test_observation_scaling_is_a_similarity():
    obs = Observation.empty(goal=(4.0, 3.0), velocity=(1.2, 0.1))
    obs.points[0], obs.points_mask[0] = (1.0, 2.0), True
    obs.peds[0], obs.peds_mask[0] = (3.0, -1.0, 0.5, 0.2), True
    big = obs.scaled(2.0)
    np.testing.assert_allclose(big.points[0], [2.0, 4.0])
    np.testing.assert_allclose(big.peds[0], [6.0, -2.0, 1.0, 0.4])
    np.testing.assert_allclose(big.goal, [8.0, 6.0])
    np.testing.assert_allclose(big.velocity, [2.4, 0.2])
    np.testing.assert_allclose(big.heading, obs.heading)  # a direction
    with pytest.raises(CrowdFMError, match="scale factor"):
        obs.scaled(0.0)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-5, 5), min_size=10, max_size=10))
def test_mirror_reflects_every_field_across_the_x_axis(v):
    obs = Observation.empty(goal=(v[0], v[1]), velocity=(v[2], v[3]))
    obs.points[0], obs.points_mask[0] = (v[4], v[5]), True
    obs.peds[0], obs.peds_mask[0] = (v[6], v[7], v[8], v[9]), True
    m = obs.mirrored()
    np.testing.assert_array_equal(m.points[0], obs.points[0] * [1, -1])
    np.testing.assert_array_equal(m.peds[0], obs.peds[0] * [1, -1, 1, -1])
    assert m.peds[0, 1] == -np.float32(v[7]) and m.peds[0, 3] == -np.float32(v[9])
    np.testing.assert_array_equal(m.goal * [1, -1], obs.goal)
    np.testing.assert_array_equal(m.velocity * [1, -1], obs.velocity)
    np.testing.assert_array_equal(m.heading * [1, -1], obs.heading)
    np.testing.assert_array_equal(m.points_mask, obs.points_mask)
    back = m.mirrored()
    for name in OBS_KEYS:
        np.testing.assert_array_equal(getattr(back, name), getattr(obs, name))


def test_mirrored_candidate_set(flow, tmp_path):
    """A mirrored set is the mirror image sample by sample: its observations are `Observation.mirrored`, its
    candidates' paths and its futures are reflected, so every path distance (and label) is unchanged."""
    cands = generate_candidates(walkers(tmp_path / "w.txt"), *flow, FAST, tmp_path / "cache", progress=False)
    m = cands.mirrored()
    assert len(m) == len(cands)
    for i in (0, len(cands) - 1):
        want = cands.observation_at(i).mirrored()
        for name in OBS_KEYS:
            np.testing.assert_array_equal(m.observation_at(i).__dict__[name], want.__dict__[name])
    paths, mpaths = DEFAULT_BASIS.positions(cands.candidates), DEFAULT_BASIS.positions(m.candidates)  # (S, K, N, 2)
    np.testing.assert_allclose(mpaths, paths * [1, -1], atol=1e-6)
    np.testing.assert_array_equal(m.future, cands.future * [1, -1])
    d = path_distance(torch.as_tensor(paths), torch.as_tensor(cands.future))
    dm = path_distance(torch.as_tensor(mpaths), torch.as_tensor(m.future))
    torch.testing.assert_close(dm, d)
    np.testing.assert_array_equal(m.scale, cands.scale)
    np.testing.assert_array_equal(m.mirrored().candidates, cands.candidates)


def test_candidates_are_the_planners(flow, flow_dir, tmp_path):
    """A sample's candidates are exactly what `crowdfm` computes for the same (scaled) observation and
    noise seed: the whole planner runs in the scaled world."""
    path = walkers(tmp_path / "w.txt", speeds=(1.4,))
    s = next(iter(human_samples(path, config=HUMAN)))
    config = CandidateConfig(planner=CrowdFMConfig(num_samples=K, steps=3))
    scaled = s.observation.scaled(config.scale(np.linalg.norm(s.observation.velocity)))
    assert np.linalg.norm(scaled.velocity) == pytest.approx(1.0, rel=1e-5)
    xi, residual, _ = candidate_planner(flow[0], config).candidates(scaled.sanitized(), torch.Generator().manual_seed(3))
    assert xi.shape == (K, 2, 11) and residual.shape == (K,)
    plan = make_planner("crowdfm", config=CrowdFMConfig(checkpoint=str(flow_dir), num_samples=K, steps=3, seed=3)).plan(scaled)
    np.testing.assert_allclose(xi, plan.candidates, atol=1e-6)


def test_generation_caches_resumes_and_does_not_depend_on_chunking(flow, tmp_path, monkeypatch):
    path = walkers(tmp_path / "w.txt")
    whole = generate_candidates(path, *flow, FAST, tmp_path / "whole", progress=False)
    expected = len(list(human_samples(path, FAST.stride, FAST.min_speed, HUMAN)))
    assert len(whole) == expected > 10
    assert whole.candidates.shape == (expected, K, 2, 11) and whole.residual.shape == (expected, K)
    speeds = np.linalg.norm(whole.observation["velocity"], axis=1) / whole.scale  # current speeds, real world
    np.testing.assert_allclose(whole.scale, [FAST.scale(u) for u in speeds], rtol=1e-5)
    starts = DEFAULT_BASIS.positions(whole.candidates)[:, :, 0]  # (S, K, 2) the projection pins the start
    np.testing.assert_allclose(starts, 0.0, atol=1e-4)

    # killed after the first chunk of 4: the rerun finishes from there and matches the uninterrupted run
    monkeypatch.setattr(candidates_module, "CHUNK", 4)
    real_chunk, calls = candidates_module._chunk, []

    def dies_on_second(*args):
        calls.append(args[2])  # index of the chunk's first sample
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_chunk(*args)

    monkeypatch.setattr(candidates_module, "_chunk", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        generate_candidates(path, *flow, FAST, tmp_path / "killed", progress=False)
    monkeypatch.setattr(candidates_module, "_chunk", real_chunk)
    resumed = generate_candidates(path, *flow, FAST, tmp_path / "killed", progress=False)
    for key, value in whole.arrays().items():
        np.testing.assert_array_equal(resumed.arrays()[key], value, err_msg=key)

    # a complete cache is read back without touching the flow, also under other cost weights, selector or
    # scorer (they do not change the candidates); settings that do get another folder
    monkeypatch.setattr(candidates_module, "candidate_planner", lambda *a: pytest.fail("the cache was not used"))
    again = generate_candidates(path, *flow, FAST, tmp_path / "killed", progress=False)
    np.testing.assert_array_equal(again.candidates, whole.candidates)
    selection_only = replace(FAST.planner, cost=CostConfig(w_goal=9.0), selector="scorer", scorer_checkpoint="x")
    generate_candidates(path, *flow, replace(FAST, planner=selection_only), tmp_path / "killed", progress=False)
    monkeypatch.undo()
    generate_candidates(path, *flow, replace(FAST, stride=4), tmp_path / "killed", progress=False)
    guided = replace(FAST, planner=replace(FAST.planner, guidance=GuidanceConfig(scale=10.0)))
    generate_candidates(path, *flow, guided, tmp_path / "killed", progress=False)
    assert len(list((tmp_path / "killed").iterdir())) == 3


def test_a_faster_person_is_matched_by_a_smaller_world_and_no_sample_file_gives_none(flow, tmp_path):
    """Someone walking at 2 m/s: the world is halved, so the candidates (scaled back) are about 2 m/s fast."""
    path = walkers(tmp_path / "w.txt", speeds=(2.0,))
    cands = generate_candidates(path, *flow, FAST, tmp_path / "cache", progress=False)
    np.testing.assert_allclose(cands.scale, 0.5, rtol=1e-2)
    np.testing.assert_allclose(np.linalg.norm(cands.future[:, -1], axis=1) / DEFAULT_BASIS.horizon, 1.0, rtol=2e-2)
    slow = walkers(tmp_path / "slow.txt", speeds=(0.1,))
    assert generate_candidates(slow, *flow, FAST, tmp_path / "cache", progress=False) is None  # all below min_speed


def test_a_corrupt_cache_chunk_is_an_error_naming_it(flow, tmp_path):
    path = walkers(tmp_path / "w.txt", speeds=(1.0,))
    generate_candidates(path, *flow, FAST, tmp_path / "cache", progress=False)
    (chunk,) = (tmp_path / "cache").glob("*/chunk_00000.npz")
    chunk.write_bytes(b"truncated")
    with pytest.raises(DataError, match="chunk_00000.npz: unreadable candidate cache chunk"):
        generate_candidates(path, *flow, FAST, tmp_path / "cache", progress=False)


def test_split_by_person_keeps_each_person_on_one_side():
    cands = synthetic_set(400)
    cands.ped_id[:] = np.arange(400) // 4  # 100 people, 4 samples each
    train, val = cands.split_by_person(0.2)
    assert len(train) + len(val) == 400
    assert not set(train.ped_id.tolist()) & set(val.ped_id.tolist())
    assert 0.08 < len(val) / 400 < 0.35
    assert cands.split_by_person(0.0)[1] is None
    with pytest.raises(ConfigError, match="val_fraction"):
        cands.split_by_person(1.0)
    with pytest.raises(ConfigError, match="TrainScorerConfig.val_fraction"):
        TrainScorerConfig(val_fraction=-0.1)


# ---------------------------------------------------------------------------------------------- training
def test_learns_to_pick_the_candidate_the_person_follows(tmp_path):
    torch.set_num_threads(1)
    config = TrainScorerConfig(steps=120, batch_size=32, optim=OptimizerConfig(lr=3e-3, warmup=10), val_every=60,
                               ckpt_every=120, init_from_flow=False, model=TINY_SCORER)
    result = fit_scorer(synthetic_set(256), synthetic_set(64, seed=1), tmp_path, config, progress=False)
    first, last = result.history["val"][0], result.history["val"][-1]
    assert [v["step"] for v in result.history["val"]] == [60, 120]
    assert last["accuracy"] > 0.6 > 1 / K  # chance is 1/8
    torch.manual_seed(0)
    untrained = train_module._init_scorer(config, synthetic_set(8), None)
    assert last["hlp"] < 0.5 * evaluate(untrained, synthetic_set(64, seed=1), config.lam)["hlp"]
    assert last["best_of_k"] < 0.1 and last["loss"] < first["loss"]


def test_resume_after_a_kill_is_bit_identical(tmp_path, monkeypatch):
    config = TrainScorerConfig(steps=10, batch_size=8, optim=OptimizerConfig(lr=3e-4, warmup=2), val_every=5,
                               ckpt_every=4, init_from_flow=False, model=TINY_SCORER)
    train, val = synthetic_set(24), synthetic_set(8, seed=1)
    whole = fit_scorer(train, val, tmp_path / "whole", config, progress=False)

    real_save = train_module.save_scorer
    monkeypatch.setattr(train_module, "save_scorer", lambda *a: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):  # dies right after the first training state (step 4) is on disk
        fit_scorer(train, val, tmp_path / "killed", config, progress=False)
    monkeypatch.setattr(train_module, "save_scorer", real_save)
    assert load_training_state(tmp_path / "killed")["step"] == 4
    real_clip, updates = torch.nn.utils.clip_grad_norm_, []
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", lambda *a, **kw: updates.append(1) or real_clip(*a, **kw))
    resumed = fit_scorer(train, val, tmp_path / "killed", config, progress=False)
    assert len(updates) == 6  # it went on from step 4, it did not start over
    assert resumed.history == whole.history
    for name, value in whole.scorer.state_dict().items():
        assert torch.equal(value, resumed.scorer.state_dict()[name]), name
    other = TrainScorerConfig(**{**config.__dict__, "model": ScorerConfig(encoder=ENCODER, d_model=32, num_layers=1)})
    with pytest.raises(CheckpointError, match="d_model is 16, expected 32"):  # another model refuses to resume
        fit_scorer(train, val, tmp_path / "killed", other, progress=False)


def test_init_from_flow_copies_the_encoder_and_checks_it_matches(flow):
    model = flow[0]
    config = TrainScorerConfig(steps=1, model=TINY_SCORER)
    scorer = train_module._init_scorer(config, synthetic_set(4), model)
    for name, value in model.encoder.state_dict().items():
        assert torch.equal(scorer.encoder.state_dict()[name], value), name
    assert torch.equal(scorer.normalizer.xi_std, model.normalizer.xi_std)
    with pytest.raises(ConfigError, match="differs from the flow's"):
        train_module._init_scorer(TrainScorerConfig(steps=1, model=ScorerConfig(encoder=EncoderConfig(d_model=32),
                                                                                d_model=32)), synthetic_set(4), model)
    with pytest.raises(ConfigError, match="lam"):
        TrainScorerConfig(lam=-1.0)


def test_freeze_encoder_keeps_the_flows_encoder(flow, tmp_path):
    """freeze_encoder: the context encoder stays the flow's, bit for bit; the scorer's own layers learn."""
    config = TrainScorerConfig(steps=6, batch_size=8, optim=OptimizerConfig(lr=3e-4, warmup=1), val_every=3,
                               ckpt_every=3, freeze_encoder=True, model=replace(TINY_SCORER, encoder=flow[0].config.encoder))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)  # the weights fit_scorer starts from
        start = train_module._init_scorer(config, synthetic_set(24), flow[0])
    trained = fit_scorer(synthetic_set(24), synthetic_set(8, seed=1), tmp_path / "s", config, flow[0],
                         progress=False).scorer
    for name, value in flow[0].encoder.state_dict().items():
        assert torch.equal(trained.encoder.state_dict()[name], value), name
    assert not torch.equal(trained.modality, start.modality)  # the scorer's own layers moved
    assert not torch.equal(trained.head[0].weight, start.head[0].weight)


def test_train_scorer_entry_point_writes_outputs(flow_dir, tmp_path):
    eth = walkers(tmp_path / "biwi_eth_toy.txt")
    zara = walkers(tmp_path / "crowds_zara_toy.txt", speeds=(1.0, 1.4))
    out = tmp_path / "run"
    training = TrainScorerConfig(steps=4, batch_size=4, optim=OptimizerConfig(lr=3e-4, warmup=1), val_fraction=0.4,
                                 val_every=2, ckpt_every=2, model=TINY_SCORER)
    candidates = CandidateConfig(planner=CrowdFMConfig(num_samples=K), stride=3)
    result = train_scorer(human=(str(eth), str(zara)), out=str(out), flow=str(flow_dir), exclude_scene="zara",
                          train=training, candidates=candidates, progress=False)
    names = {p.name for p in out.iterdir()}
    assert {"model.safetensors", "config.json", "training_state.pt", "history.json", "curves.png", "cache"} <= names
    assert [p.name.split("-")[0] for p in (out / "cache").iterdir()] == ["biwi_eth_toy"]  # zara left out
    meta = load_scorer_meta(out)
    assert meta["scenes"] == ["eth"] and meta["files"] == ["biwi_eth_toy"]
    assert meta["training"]["optim"] == {"lr": 3e-4, "weight_decay": 1e-4, "warmup": 1, "grad_clip": 1.0}
    assert meta["training"]["val_fraction"] == 0.4 and meta["candidates"]["planner"]["num_samples"] == K
    loaded = load_scorer(out, expected=TINY_SCORER)
    for name, value in result.scorer.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[name]), name
    assert len(json.loads((out / "history.json").read_text())["train"]) == 4
    assert (out / "curves.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ConfigError, match="leaves none"):
        train_scorer(human=(str(zara),), out=str(out), flow=str(flow_dir), exclude_scene="zara")
    with pytest.raises(CheckpointError, match="no_flow_here"):
        train_scorer(human=(str(eth),), out=str(out), flow=str(tmp_path / "no_flow_here"))
    with pytest.raises(DataError, match="no human samples"):
        train_scorer(human=(str(walkers(tmp_path / "still.txt", speeds=(0.05,))),), out=str(tmp_path / "x"),
                     flow=str(flow_dir), candidates=candidates, progress=False)


def test_cli_signature_parses():
    tyro = pytest.importorskip("tyro")
    with pytest.raises(SystemExit) as exit_info:
        tyro.cli(train_scorer, args=["--help"])
    assert exit_info.value.code == 0


def test_the_command_hands_its_flags_to_the_config_dataclasses(monkeypatch):
    """`--train.*` and `--candidates.*` are the fields of TrainScorerConfig and CandidateConfig (nested ones
    too): what the command line sets is what the loop and the candidate generation get."""
    tyro = pytest.importorskip("tyro")
    seen = {}
    monkeypatch.setattr(train_module, "load_flow", lambda flow: (None, "fingerprint"))
    monkeypatch.setattr(train_module, "load_candidates",
                        lambda files, flow, fp, config, cache, progress: seen.setdefault("candidates", config) and synthetic_set(40))
    monkeypatch.setattr(train_module, "fit_scorer", lambda train, val, out, config, *a, **kw: seen.setdefault("train", config))
    tyro.cli(train_scorer, args=["--human", "biwi_eth.txt", "--out", "unused", "--train.steps", "7",
                                 "--train.optim.lr", "0.01", "--train.optim.grad-clip", "0.5", "--train.eval-batch", "16",
                                 "--train.model.d-model", "32", "--candidates.stride", "2",
                                 "--candidates.planner.num-samples", "8", "--candidates.planner.cost.w-goal", "3.5"])
    train, candidates = seen["train"], seen["candidates"]
    assert (train.steps, train.optim.lr, train.optim.grad_clip, train.eval_batch, train.model.d_model) == (7, 0.01, 0.5, 16, 32)
    assert train.optim.warmup == TrainScorerConfig().optim.warmup  # the rest keeps the defaults
    assert (candidates.stride, candidates.planner.num_samples, candidates.planner.cost.w_goal) == (2, 8, 3.5)
