"""The episode runner: a small real run writes everything, resumes, recomputes, parallelises and renders."""

import json
import shutil

import numpy as np
import pytest

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.eval.metrics import episode_metrics
from crowdfm.eval.runner import MAX_CANDIDATES, PlanLog, build_planner, parse_overrides, run
from crowdfm.eval.trace import Trace, outcome_from_trace
from crowdfm.planning.base import Plan
from crowdfm.trajectory import DEFAULT_BASIS, BernsteinBasis

# seeds 3 and 4 of dwa in the corridor: a collision and a success
SMALL = dict(planner="dwa", scenario="corridor", episodes=2, seed=3, agents=4, time_limit=20.0)
EPISODE_KEYS = ["episode", "seed", "outcome", "time", "path_length", "mean_speed", "min_ped_distance",
                "personal_space_violation", "stalled_time", "jerk", "spl", "plan_ms_median"]


def test_parse_overrides():
    assert parse_overrides(("k=64", "w=0.5", "flag=True", "name=cfm_small", "pair=(1, 2)", "steer.turn_time=1")) == {
        "k": 64, "w": 0.5, "flag": True, "name": "cfm_small", "pair": (1, 2), "steer.turn_time": 1}
    for bad in ("k", "=3", "a b=1", "a..b=1"):
        with pytest.raises(ConfigError, match="KEY=VALUE"):
            parse_overrides((bad,))


def test_planner_overrides_reach_constructor_and_config_fields():
    planner = build_planner("goal", {"dt": 0.2, "steer.turn_time": 0.3})
    assert planner.config.dt == 0.2 and planner.config.steer.turn_time == 0.3
    assert build_planner("goal", {}).config.steer.turn_time != 0.3
    basis = BernsteinBasis(num_samples=20)
    assert build_planner("goal", {"basis": basis}).basis is basis
    with pytest.raises(ConfigError, match="steer.nope"):
        build_planner("goal", {"steer.nope": 1})
    with pytest.raises(ConfigError, match="turn_time"):
        build_planner("goal", {"steer.turn_time": -1.0})  # the config's own validation


def test_plan_log_puts_waypoints_and_candidates_in_the_world_frame():
    log = PlanLog()
    pose = np.array([2.0, -1.0, np.pi / 2])  # facing +y: ego x is world +y, ego y is world -x
    coeffs = np.stack([DEFAULT_BASIS.straight_line([0, 0], [0.2 * k, 0.1]) for k in range(40)])  # (40, 2, 11)
    plan = Plan(coeffs=coeffs[0], waypoints=DEFAULT_BASIS.positions(coeffs[0]), safe=False, candidates=coeffs)
    log.add(0.0, pose, plan, 1.5)
    log.add(0.1, pose, Plan(coeffs=coeffs[1], waypoints=DEFAULT_BASIS.positions(coeffs[1])), 2.5)
    a = log.arrays()
    ego = DEFAULT_BASIS.positions(coeffs[0])  # (N, 2)
    np.testing.assert_allclose(a["plan_waypoints"][0], np.c_[2.0 - ego[:, 1], -1.0 + ego[:, 0]], atol=1e-12)
    assert a["plan_candidates"].shape == (2, MAX_CANDIDATES, DEFAULT_BASIS.num_samples, 2)
    assert a["plan_candidates_mask"].sum(axis=1).tolist() == [MAX_CANDIDATES, 0]
    last = DEFAULT_BASIS.positions(coeffs[-1])  # the subsample keeps the first and the last candidate
    np.testing.assert_allclose(a["plan_candidates"][0, -1], np.c_[2.0 - last[:, 1], -1.0 + last[:, 0]], atol=1e-12)
    np.testing.assert_allclose(a["plan_candidates"][0, 0], a["plan_waypoints"][0], atol=1e-12)
    assert a["plan_safe"].tolist() == [False, True] and a["plan_ms"].tolist() == [1.5, 2.5]


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    pytest.importorskip("crowdfm.sim.world")
    out = tmp_path_factory.mktemp("runs") / "goal_corridor"
    assert run(out=str(out), **SMALL) == 0
    return out


def test_small_run_writes_results_and_traces(small_run, capsys):
    results = json.loads((small_run / "results.json").read_text())
    assert {k: results[k] for k in ("planner", "scenario", "agents", "seed")} == {
        "planner": "dwa", "scenario": "corridor", "agents": 4, "seed": 3}
    assert [e["seed"] for e in results["episodes"]] == [3, 4]
    for e in results["episodes"]:
        assert list(e) == EPISODE_KEYS
        trace = Trace.load(small_run / "traces" / f"episode_{e['episode']:04d}.npz")
        assert e["outcome"] == trace.outcome
        assert e == {"episode": e["episode"], "seed": e["seed"], **episode_metrics(trace)}
        assert trace.t[-1] <= 20.0 + 1e-9 and len(trace.plan_t) == int(np.ceil(trace.t[-1] / 0.1 - 1e-9))
    s = results["summary"]
    assert list(s) == ["episodes", "success_rate", "success_ci95", "collision_rate", "timeout_rate", "path_length",
                       "time", "mean_speed"]
    assert s["episodes"] == 2 and s["success_ci95"][0] <= s["success_rate"] <= s["success_ci95"][1]


def test_outcomes_recomputed_from_traces_match(small_run):
    for path in sorted((small_run / "traces").glob("episode_*.npz")):
        trace = Trace.load(path)
        assert outcome_from_trace(trace) == trace.outcome, path.name


def test_resume_skips_finished_episodes_and_refuses_another_config(small_run, tmp_path):
    out = tmp_path / "resumed"
    shutil.copytree(small_run, out)
    kept = (out / "traces" / "episode_0000.npz").stat().st_mtime_ns
    (out / "episodes" / "episode_0001.json").unlink()  # as if killed before episode 1 finished
    assert run(out=str(out), **SMALL) == 0
    assert (out / "traces" / "episode_0000.npz").stat().st_mtime_ns == kept
    before = json.loads((small_run / "results.json").read_text())
    after = json.loads((out / "results.json").read_text())
    for e in before["episodes"] + after["episodes"]:
        e.pop("plan_ms_median")  # wall time, not simulation
    assert after == before
    with pytest.raises(ConfigError, match="seed"):
        run(out=str(out), **{**SMALL, "seed": 4})


def test_two_workers_give_the_same_results(small_run, tmp_path):
    out = tmp_path / "parallel"
    assert run(out=str(out), workers=2, **SMALL) == 0
    for path in sorted((small_run / "traces").glob("*.npz")):
        a, b = Trace.load(path), Trace.load(out / "traces" / path.name)
        for name, value in vars(a).items():
            if name != "plan_ms":
                np.testing.assert_array_equal(getattr(b, name), value, err_msg=name)


def test_render_writes_gifs_and_the_paths_png(small_run, tmp_path):
    out = tmp_path / "rendered"
    shutil.copytree(small_run, out)  # rendering a finished run renders from its traces
    assert run(out=str(out), render=True, **{**SMALL, "episodes": 1}) == 0
    assert (out / "renders" / "episode_0000.gif").stat().st_size > 0
    assert (out / "paths.png").stat().st_size > 0


@pytest.mark.parametrize("change, error", [
    ({"planner": "no_such_planner"}, "no_such_planner"),
    ({"scenario": "no_such_world"}, "no_such_world"),
    ({"start": (-5.0, -5.0)}, "start"),
    ({"episodes": 0}, "episodes"),
    ({"planner_config": ("nonsense=1",)}, "nonsense"),
])
def test_bad_input_raises_a_named_error(change, error, tmp_path):
    pytest.importorskip("crowdfm.sim.world")
    with pytest.raises(CrowdFMError, match=error):
        run(out=str(tmp_path / "bad"), **{**SMALL, **change})


def test_cli_parses_the_run_command(tmp_path, capsys):
    pytest.importorskip("crowdfm.sim.world")
    from crowdfm.cli import main

    out = tmp_path / "cli"
    argv = ["run", "--planner", "goal", "--scenario", "corridor", "--agents", "2", "--episodes", "1", "--seed", "9",
            "--start", "1.0", "1.5", "--goal", "6.0", "1.5", "--time-limit", "8", "--out", str(out)]
    assert main(argv) == 0
    assert "goal" in capsys.readouterr().out.splitlines()[-1]
    assert json.loads((out / "run.json").read_text())["start"] == [1.0, 1.5]
    assert main(["run", "--planner", "goal", "--scenario", "nowhere", "--out", str(out)]) == 2
