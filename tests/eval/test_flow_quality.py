"""Flow-quality metrics against plain loops and closed forms; `eval_flow` end to end on a tiny dataset."""

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.cli import main as cli_main
from crowdfm.data.store import ShardStore, make_schema, stack_samples, synthetic_sample
from crowdfm.errors import CheckpointError, ConfigError, DataError
from crowdfm.eval.flow_quality import (
    EXPERT, METRICS, PIPELINES, candidate_metrics, eval_flow,
)
from crowdfm.models.checkpoint import save_model
from crowdfm.models.encoders import EncoderConfig
from crowdfm.models.flow import FlowModel, FlowModelConfig
from crowdfm.models.unet import UNetConfig
from crowdfm.observation import Observation
from crowdfm.planning.selection import CostFunction
from crowdfm.trajectory import DEFAULT_BASIS, greedy_modes, mean_waypoint_distance

COST = CostFunction()  # the default safety model: free at 0.55 m from a pedestrian's centre, 0.3 m from a point


def lines(offsets, speed=0.8) -> torch.Tensor:
    """Straight lines along +x at lateral offsets y = d (a Bernstein curve with every y coefficient d): (K, 2, 11)."""
    base = DEFAULT_BASIS.straight_line(np.zeros(2), np.array([speed, 0.0]))
    out = np.repeat(base[None], len(offsets), axis=0)
    out[:, 1] = np.asarray(offsets, float)[:, None]
    return torch.as_tensor(out, dtype=torch.float32)


def scene(points=(), peds=()):
    """The cost function's scene of an observation with these points (P, 2) and pedestrians (M, 4)."""
    obs = Observation.empty(num_points=max(1, len(points)), num_peds=max(1, len(peds)), goal=(6.0, 0.0))
    obs.points[: len(points)] = np.reshape(points, (-1, 2))
    obs.points_mask[: len(points)] = True
    obs.peds[: len(peds)] = np.reshape(peds, (-1, 4))
    obs.peds_mask[: len(peds)] = True
    return COST.scene(obs)


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 5), st.integers(1, 4), st.integers(2, 7), st.integers(0, 2**31))
def test_mean_waypoint_distance_equals_a_loop(a, b, n, seed):
    rng = np.random.default_rng(seed)
    x, y = rng.normal(size=(a, n, 2)), rng.normal(size=(b, n, 2))
    want = np.array([[np.mean([np.hypot(*(x[i, t] - y[j, t])) for t in range(n)]) for j in range(b)] for i in range(a)])
    np.testing.assert_allclose(mean_waypoint_distance(torch.as_tensor(x)[:, None], torch.as_tensor(y)[None]).numpy(),
                               want, rtol=1e-12)
    np.testing.assert_allclose(mean_waypoint_distance(x[:, None], y[None]), want, rtol=1e-12)  # numpy alike


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(1, 6), min_size=1, max_size=5), st.integers(0, 2**31))
def test_greedy_modes_counts_well_separated_clusters(sizes, seed):
    """Clusters 2 m apart, members within 0.1 m of their centre, in shuffled order: one mode per cluster."""
    rng = np.random.default_rng(seed)
    centres = 2.0 * np.arange(len(sizes))
    offsets = np.concatenate([c + rng.uniform(-0.1, 0.1, k) for c, k in zip(centres, sizes)])
    positions = DEFAULT_BASIS.positions_torch(lines(rng.permutation(offsets)))
    assert len(greedy_modes(positions, 0.5)) == len(sizes)
    # every distinct trajectory is its own mode (distinct in float32: two draws may round to one line)
    assert len(greedy_modes(positions, 1e-9)) == len(np.unique(offsets.astype(np.float32)))
    assert greedy_modes(positions, 100.0) == [0]
    assert greedy_modes(positions.numpy(), 0.5) == greedy_modes(positions, 0.5)  # numpy alike
    assert greedy_modes(positions, 0.5, max_modes=1) == [0]


def test_greedy_modes_follows_the_order_like_expert_modes():
    """Offsets 0, 0.4, 0.8: 0 opens a mode, 0.4 is within 0.5 of it, 0.8 is not (0.4 never opened one)."""
    positions = DEFAULT_BASIS.positions_torch(lines([0.0, 0.4, 0.8]))
    assert greedy_modes(positions, 0.5) == [0, 2]
    assert greedy_modes(positions[[1, 0, 2]], 0.5) == [0]  # 0.4 first covers both others
    assert greedy_modes(positions[:0], 0.5) == []


def test_distances_of_parallel_lines_have_closed_forms():
    cands, experts = lines([0.0, 1.0, 3.0]), lines([0.9, 2.0])
    m = candidate_metrics(cands, experts, COST, scene(), 0.5)
    assert m["best_of_k"] == pytest.approx(0.1, abs=1e-5)  # |1.0 - 0.9|
    assert m["mean_to_expert"] == pytest.approx((0.9 + 0.1 + 1.0) / 3, abs=1e-5)
    assert m["pairwise"] == pytest.approx((1 + 3 + 2) / 3, abs=1e-5)
    assert m["modes"] == 3 and m["collision_free"] == 1.0 and m["any_free"] == 1.0
    single = candidate_metrics(cands[:1], experts, COST, scene(), 0.5)
    assert single["pairwise"] == 0.0 and single["modes"] == 1


def slow_free(coeffs, points, peds) -> np.ndarray:
    """Per candidate: at every basis time at least 0.3 m from every point and 0.55 m from every pedestrian
    (constant velocity), by loops."""
    positions = DEFAULT_BASIS.positions(coeffs.numpy().astype(np.float64))  # (K, N, 2)
    free = []
    for p in positions:
        gaps = [np.hypot(*(p[k] - q)) - 0.3 for q in points for k in range(len(p))]
        gaps += [np.hypot(*(p[k] - (s[:2] + s[2:] * t))) - 0.55 for s in peds for k, t in enumerate(DEFAULT_BASIS.times)]
        free.append(min(gaps, default=np.inf) >= 0)
    return np.array(free)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 4), st.integers(0, 2**31))
def test_collision_free_fraction_equals_a_loop(num_obstacles, seed):
    rng = np.random.default_rng(seed)
    cands = lines(rng.uniform(-1.5, 1.5, 6), speed=float(rng.uniform(0.2, 1.0)))
    points = rng.uniform([0, -1.5], [4, 1.5], (num_obstacles, 2))
    peds = np.concatenate([rng.uniform([0, -1.5], [4, 1.5], (num_obstacles, 2)), rng.normal(0, 0.3, (num_obstacles, 2))], axis=1)
    m = candidate_metrics(cands, cands[:1], COST, scene(points, peds), 0.5)
    want = slow_free(cands, points, peds)
    assert m["collision_free"] == pytest.approx(want.mean())
    assert m["any_free"] == float(want.any())


def test_candidate_metrics_rejects_empty_sets():
    with pytest.raises(DataError, match="expert mode"):
        candidate_metrics(lines([0.0]), lines([])[:0], COST, scene(), 0.5)


# ------------------------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A 6-episode synthetic dataset (one or two episodes land in validation) and a random-init tiny model."""
    root = tmp_path_factory.mktemp("expert")
    rng = np.random.default_rng(0)
    store = ShardStore(root, schema=make_schema())
    store.append(stack_samples([synthetic_sample(rng, world="w", seed=e, step=t) for e in range(6) for t in range(3)]))
    torch.manual_seed(0)
    model = FlowModel(FlowModelConfig(encoder=EncoderConfig(d_model=16, point_hidden=16, fusion_layers=1),
                                      unet=UNetConfig(channels=(16,), time_dim=8)))
    return str(root), str(save_model(model, tmp_path_factory.mktemp("flow")))


def test_eval_flow_writes_the_table_and_json(setup, tmp_path, capsys):
    data, checkpoint = setup
    result = eval_flow(data, checkpoint, out=str(tmp_path), samples=2, num_candidates=5, steps=2, progress=False)
    printed = capsys.readouterr().out
    assert all(row in printed for row in [*PIPELINES, EXPERT])
    saved = json.loads((tmp_path / "flow_quality.json").read_text())
    assert saved["summary"] == result["summary"] and saved["samples"] == 2 and saved["num_candidates"] == 5
    for row, s in saved["summary"].items():
        assert set(METRICS) <= set(s)
        assert 0 <= s["collision_free"] <= s["any_free"] <= 1
        assert 1 <= s["modes"] <= (5 if row in PIPELINES else 8)
        assert s["best_of_k"] <= s["mean_to_expert"] + 1e-6
    assert saved["summary"][EXPERT]["best_of_k"] == 0.0


def test_pipelines_share_the_noise_and_runs_repeat(setup):
    """With lambda = 0 the guided pipeline is the unguided one draw for draw; the same seed repeats the run."""
    data, checkpoint = setup
    kw = dict(samples=3, num_candidates=4, steps=2, progress=False)
    off = eval_flow(data, checkpoint, guidance_scale=0.0, **kw)["summary"]
    assert {m: off["guidance"][m] for m in METRICS} == {m: off["no guidance"][m] for m in METRICS}
    first, second = (eval_flow(data, checkpoint, seed=4, **kw)["summary"] for _ in range(2))
    assert all(first[r][m] == second[r][m] for r in first for m in METRICS)


def test_eval_flow_errors_name_the_problem(setup, tmp_path):
    data, checkpoint = setup
    with pytest.raises(ConfigError, match="samples"):
        eval_flow(data, checkpoint, samples=0, progress=False)
    with pytest.raises(CheckpointError, match="nowhere"):
        eval_flow(data, str(tmp_path / "nowhere"), samples=1, progress=False)
    with pytest.raises(ConfigError, match="mode_radius"):
        eval_flow(data, checkpoint, samples=1, mode_radius=0.0, progress=False)


def test_cli_runs_eval_flow(setup, tmp_path):
    data, checkpoint = setup
    rc = cli_main(["eval-flow", "--data", data, "--checkpoint", checkpoint, "--out", str(tmp_path),
                   "--samples", "1", "--num-candidates", "3", "--steps", "1", "--no-progress"])
    assert rc == 0 and (tmp_path / "flow_quality.json").exists()
    assert cli_main(["eval-flow", "--data", data, "--checkpoint", str(tmp_path / "none"), "--samples", "1"]) == 2
