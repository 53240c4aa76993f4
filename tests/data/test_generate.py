"""Expert data generation: the pieces against closed forms, then tiny real runs (resume == uninterrupted)."""

import importlib
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.data import generate as gen
from crowdfm.data.generate import (
    FAMILIES,
    GenerateConfig,
    HeldPlan,
    OUNoise,
    generate,
    time_shift_matrix,
    work_item,
)
from crowdfm.data.store import ShardStore, synthetic_sample
from crowdfm.errors import ConfigError, DataError
from crowdfm.trajectory import DEFAULT_BASIS


def _random_coeffs(rng):
    return rng.normal(size=(2, DEFAULT_BASIS.num_coeffs))


@settings(max_examples=30, deadline=None)
@given(shift=st.floats(0.0, 2.0), seed=st.integers(0, 2**31 - 1))
def test_time_shift_is_the_same_polynomial_started_later(shift, seed):
    c = _random_coeffs(np.random.default_rng(seed))
    shifted = c @ time_shift_matrix(DEFAULT_BASIS, shift).T
    tau = np.linspace(0, 1, 17)
    late = DEFAULT_BASIS.matrices_at(tau + shift / DEFAULT_BASIS.horizon)[0] @ c.T  # (17, 2) closed form
    np.testing.assert_allclose(DEFAULT_BASIS.matrices_at(tau)[0] @ shifted.T, late, atol=1e-7)


def test_held_plan_is_reexpressed_in_the_current_ego_frame():
    rng = np.random.default_rng(0)
    c = _random_coeffs(rng)
    pose0 = np.array([2.0, -1.0, 0.7])
    held = HeldPlan(DEFAULT_BASIS, 0.1, steps=3)
    held.set(c, pose0)
    np.testing.assert_allclose(held.plan(pose0).coeffs, c, atol=1e-9)  # age 0, same pose: unchanged
    pose1 = np.array([2.5, -0.4, -1.2])
    plan = held.plan(pose1)  # age 1: 0.1 s later, seen from pose1
    world_late = DEFAULT_BASIS.matrices_at(DEFAULT_BASIS.tau + 0.1 / DEFAULT_BASIS.horizon)[0] @ c.T  # (N, 2) pose0 ego
    r0 = np.array([[math.cos(0.7), -math.sin(0.7)], [math.sin(0.7), math.cos(0.7)]])
    r1 = np.array([[math.cos(-1.2), -math.sin(-1.2)], [math.sin(-1.2), math.cos(-1.2)]])
    expected = (world_late @ r0.T + pose0[:2] - pose1[:2]) @ r1  # (N, 2) in pose1's ego frame
    np.testing.assert_allclose(plan.waypoints, expected, atol=1e-7)
    assert plan.safe
    held.plan(pose1)
    assert not held.plan(pose1).safe  # older than `steps`: brake
    held.set(None, pose0)
    assert not held.plan(pose0).safe


def test_ou_noise_has_the_stationary_std_and_correlation():
    noise = OUNoise(np.array([0.3, 0.8]), tau=1.0, dt=0.1, rng=np.random.default_rng(0))
    x = np.array([noise() for _ in range(40000)])  # (T, 2)
    np.testing.assert_allclose(x.std(axis=0), [0.3, 0.8], rtol=0.1)
    lag1 = np.corrcoef(x[:-1, 0], x[1:, 0])[0, 1]
    assert lag1 == pytest.approx(math.exp(-0.1), abs=0.03)


def test_work_items_are_a_pure_function_of_seed_and_index():
    cfg = GenerateConfig(seed=3, executors=("expert", "noisy"))
    items = [work_item(cfg, i) for i in range(40)]
    assert items == [work_item(cfg, i) for i in range(40)]
    assert [it.family for it in items[:8]] == list(cfg.worlds)
    assert all(it.seed >= gen.EPISODE_SEED_BASE for it in items)
    assert all(it.agents in FAMILIES[it.family][1] for it in items)
    assert {it.executor for it in items} == {"expert", "noisy"}
    assert len({it.seed for it in items}) == 40
    other = [work_item(GenerateConfig(seed=4, executors=("expert", "noisy")), i) for i in range(40)]
    assert [it.seed for it in other] != [it.seed for it in items]
    barn = [it for it in items if it.family == "barn"]
    assert all(0 <= it.layout < gen.BARN_WORLDS for it in barn)


@pytest.mark.parametrize("field,value,match", [
    ("worlds", ("moon",), "moon"),
    ("worlds", (), "worlds"),
    ("executors", ("teleport",), "teleport"),
    ("label_every", 0, "label_every"),
    ("max_modes", 1.5, "max_modes"),
    ("mode_distance", -1.0, "mode_distance"),
    ("noise_v", float("nan"), "noise_v"),
])
def test_config_validation_names_the_field(field, value, match):
    with pytest.raises(ConfigError, match=match):
        GenerateConfig(**{"executors": ("expert",), field: value})


def test_bad_arguments(tmp_path):
    cfg = GenerateConfig(executors=("expert",))
    with pytest.raises(ConfigError, match="samples"):
        generate(tmp_path, 0, cfg)
    with pytest.raises(ConfigError, match="workers"):
        generate(tmp_path, 5, cfg, workers=-1)


# ------------------------------------------------------------------------------------------------ the job
def _fake_episode(config, item):
    """A stand-in episode: 0-3 synthetic samples that depend only on the work item."""
    rng = np.random.default_rng(item.seed)
    samples = [synthetic_sample(rng, world=item.world, seed=item.seed, step=5 * t) for t in range(item.index % 4)]
    return gen.EpisodeResult(item.index, samples, 10, "success", 0)


def test_job_resume_append_and_kill_with_stand_in_episodes(tmp_path, monkeypatch):
    monkeypatch.setattr(gen, "run_episode", _fake_episode)
    cfg = GenerateConfig(seed=1, executors=("expert",), episodes_per_shard=3)
    whole = generate(tmp_path / "whole", 10, cfg, workers=0, progress=False)
    # items 0..5 give 0+1+2+3+0+1 = 7 samples, items 6..8 give 2+3+0: the second shard reaches 10 -> stop at 12
    assert whole["total_samples"] == 12 and [s.num_samples for s in ShardStore(tmp_path / "whole").shards] == [3, 4, 5]

    def killed_at_item_7(config, item):
        if item.index == 7:
            (tmp_path / "parts" / "shard_00002.h5.tmp").write_bytes(b"half a shard")
            raise KeyboardInterrupt
        return _fake_episode(config, item)

    monkeypatch.setattr(gen, "run_episode", killed_at_item_7)
    with pytest.raises(KeyboardInterrupt):
        generate(tmp_path / "parts", 10, cfg, workers=0, progress=False)
    assert ShardStore(tmp_path / "parts").meta["next_item"] == 6  # shards 0-1 kept, the one in progress lost
    monkeypatch.setattr(gen, "run_episode", _fake_episode)
    generate(tmp_path / "parts", 4, cfg, workers=0, progress=False)  # already enough: nothing to do
    assert ShardStore(tmp_path / "parts").num_samples == 7
    generate(tmp_path / "parts", 10, cfg, workers=0, progress=False)
    assert not list((tmp_path / "parts").glob("*.tmp"))
    (na, a), (nb, b) = _columns(tmp_path / "whole"), _columns(tmp_path / "parts")
    assert na == nb
    for x, y in zip(a, b):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)
    generate(tmp_path / "parts", 20, cfg, workers=0, progress=False)  # extends: item order continues
    assert ShardStore(tmp_path / "parts").meta["next_item"] % 3 == 0
    assert ShardStore(tmp_path / "parts").num_samples >= 20
    with pytest.raises(ConfigError, match="seed"):
        generate(tmp_path / "parts", 30, GenerateConfig(seed=2, executors=("expert",), episodes_per_shard=3),
                 workers=0, progress=False)


# ------------------------------------------------------------------------------------------------ real runs
def _requirements():
    for module in ("crowdfm.planning.cem", "crowdfm.sim.world", "crowdfm.sim.crowd", "crowdfm.sim.global_path",
                   "crowdfm.sim.perception", "crowdfm.sim.procedural", "crowdfm.planning.baselines.goal"):
        try:
            importlib.import_module(module)
        except ImportError as e:
            return f"{module} is not available yet: {e}"
    return None


needs_sim = pytest.mark.skipif(_requirements() is not None, reason=str(_requirements()))

TINY = dict(seed=7, worlds=("procedural",), executors=("expert", "noisy", "goal"), episodes_per_shard=2,
            label_every=5, max_steps=10)


def _columns(root):
    store = ShardStore(root)
    return [s.name for s in store.shards], [store.load(s) for s in store.shards]


@needs_sim
def test_tiny_run_writes_labelled_samples(tmp_path):
    cfg = GenerateConfig(**TINY)
    run = generate(tmp_path / "d", 3, cfg, workers=0, progress=False)
    names, shards = _columns(tmp_path / "d")
    assert run["total_samples"] >= 3 and run["samples_per_second"] > 0
    cols = shards[0]
    assert set(cols["step"].tolist()) <= {0, 5}
    assert cols["expert_mask"][:, 0].all() and (cols["expert_mask"].sum(1) <= cfg.max_modes).all()
    assert np.all(np.diff(cols["expert_costs"][:, :2], axis=1)[cols["expert_mask"][:, 1]] >= -1e-6)  # best first
    # the first expert waypoint is the robot (ego frame origin)
    start = DEFAULT_BASIS.positions(cols["expert_coeffs"][:, 0].astype(float))[:, 0]
    np.testing.assert_allclose(start, 0.0, atol=0.05)
    assert ShardStore(tmp_path / "d").meta["runs"][-1]["samples"] == run["samples"]


@needs_sim
def test_killed_and_resumed_run_gives_the_samples_of_an_uninterrupted_one(tmp_path, monkeypatch):
    cfg = GenerateConfig(**TINY)
    target = 6
    generate(tmp_path / "whole", target, cfg, workers=0, progress=False)
    whole_names, whole = _columns(tmp_path / "whole")
    assert len(whole) >= 2

    real = gen.run_episode

    def killed_at_item_3(config, item):
        if item.index == 3:
            (tmp_path / "parts" / "shard_00001.h5.tmp").write_bytes(b"half a shard")
            raise KeyboardInterrupt
        return real(config, item)

    monkeypatch.setattr(gen, "run_episode", killed_at_item_3)
    with pytest.raises(KeyboardInterrupt):
        generate(tmp_path / "parts", target, cfg, workers=0, progress=False)
    assert len(ShardStore(tmp_path / "parts").shards) == 1  # items 0-1 made it; items 2-3 were lost
    monkeypatch.setattr(gen, "run_episode", real)
    generate(tmp_path / "parts", target, cfg, workers=0, progress=False)
    names, parts = _columns(tmp_path / "parts")
    assert names == whole_names
    for a, b in zip(whole, parts):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not list((tmp_path / "parts").glob("*.tmp"))
    with pytest.raises(ConfigError, match="label_every"):
        generate(tmp_path / "parts", target, GenerateConfig(**{**TINY, "label_every": 4}), workers=0, progress=False)


@needs_sim
@pytest.mark.slow
def test_worker_processes_give_the_same_samples(tmp_path):
    """Spawned workers (each importing torch: ~10 s on 2 busy cores) reproduce the in-process samples."""
    cfg = GenerateConfig(**TINY)
    generate(tmp_path / "a", 3, cfg, workers=0, progress=False)
    generate(tmp_path / "b", 3, cfg, workers=2, progress=False)
    (na, a), (nb, b) = _columns(tmp_path / "a"), _columns(tmp_path / "b")
    assert na == nb
    for x, y in zip(a, b):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)


def test_no_labelled_state_in_a_shard_is_an_error(tmp_path, monkeypatch):
    monkeypatch.setattr(gen, "run_episode", lambda config, item: gen.EpisodeResult(item.index, [], 1, "collision_wall", 1))
    with pytest.raises(DataError, match="no labelled state"):
        generate(tmp_path, 5, GenerateConfig(executors=("expert",), episodes_per_shard=2), workers=0, progress=False)


@needs_sim
@pytest.mark.slow
@pytest.mark.timeout(900)  # Ray's start: bounded, but slow on a loaded machine
def test_ray_tasks_give_the_same_samples(tmp_path, ray_local):
    """Ray tasks on a local instance (two CPUs) reproduce the in-process samples; skipped without Ray."""
    cfg = GenerateConfig(**TINY)
    generate(tmp_path / "a", 3, cfg, workers=0, progress=False)
    run = generate(tmp_path / "b", 3, cfg, workers=2, progress=False, ray="local")
    assert run["executor"] == "ray"
    (na, a), (nb, b) = _columns(tmp_path / "a"), _columns(tmp_path / "b")
    assert na == nb
    for x, y in zip(a, b):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=k)


def test_manifest_records_every_episode_and_old_manifests_resume(tmp_path, monkeypatch):
    monkeypatch.setattr(gen, "run_episode", _fake_episode)
    cfg = GenerateConfig(seed=1, executors=("expert",), episodes_per_shard=3)
    generate(tmp_path, 4, cfg, workers=0, progress=False)
    store = ShardStore(tmp_path)
    episodes = store.meta["episodes"]
    assert [e["index"] for e in episodes] == list(range(store.meta["next_item"]))
    assert all(e["outcome"] == "success" and e["executor"] == "expert" for e in episodes)
    assert [e["samples"] for e in episodes] == [i % 4 for i in range(len(episodes))]
    assert [e["seed"] for e in episodes] == [work_item(cfg, i).seed for i in range(len(episodes))]
    # a dataset made before `expert_future` existed was made with its default: it resumes, other values do not
    for field in gen.ADDED_FIELDS:
        del store.meta["config"][field]
    store.save_manifest()
    generate(tmp_path, 8, cfg, workers=0, progress=False)
    with pytest.raises(ConfigError, match="expert_future"):
        generate(tmp_path, 12, GenerateConfig(seed=1, executors=("expert",), episodes_per_shard=3, expert_future=2.0),
                 workers=0, progress=False)


def test_paper_families_are_the_benchmark_worlds_at_its_crowd_sizes():
    cfg = GenerateConfig(worlds=gen.PAPER_FAMILIES, executors=("crowdfm",))
    items = [work_item(cfg, i) for i in range(30)]
    assert {it.family for it in items} == set(gen.PAPER_FAMILIES)
    assert {it.agents for it in items if it.family != "lobby_35"} == {35, 45}
    assert gen.DEFAULT_WORLDS == GenerateConfig().worlds and not set(gen.PAPER_FAMILIES) & set(gen.DEFAULT_WORLDS)


@needs_sim
def test_foresight_expert_labels_the_observation_the_student_sees(tmp_path, monkeypatch):
    """With expert_future the expert plans on the foresight observation, and the saved one is the episode's own."""
    seen = []
    real = gen.CEMPlanner.expert_modes

    def spy(self, obs, **kw):
        seen.append(obs)
        return real(self, obs, **kw)

    monkeypatch.setattr(gen.CEMPlanner, "expert_modes", spy)
    cfg = GenerateConfig(**{**TINY, "worlds": ("social_contexts",), "executors": ("expert",), "expert_future": 1.0})
    generate(tmp_path, 1, cfg, workers=0, progress=False)
    cols = ShardStore(tmp_path).load(ShardStore(tmp_path).shards[0])
    assert len(seen) >= 2
    first = seen[0]
    saved, mask = cols["peds"][0], cols["peds_mask"][0]
    assert mask.any() and np.array_equal(mask, first.peds_mask)
    # the default tracker has no noise: the same people at the same places, but the expert saw their fitted
    # future velocities and the student keeps the present ones
    np.testing.assert_allclose(saved[mask, :2], first.peds[mask, :2], atol=1e-4)
    assert np.abs(saved[mask, 2:] - first.peds[mask, 2:]).max() > 1e-3
