"""The episode runner: a small real run writes everything, resumes, recomputes, parallelises and renders."""

import json
import os
import shutil

import numpy as np
import pytest

from crowdfm.errors import ConfigError, CrowdFMError
from crowdfm.eval.metrics import episode_metrics
from crowdfm.eval.runner import MAX_CANDIDATES, PlanLog, build_planner, parse_overrides, run
from crowdfm.eval.trace import Trace, outcome_from_trace
from crowdfm.planning.base import Plan
from crowdfm.trajectory import DEFAULT_BASIS, BernsteinBasis

# seeds 3 and 4 of dwa in the corridor (at least one collision)
SMALL = dict(planner="dwa", scenario="corridor", episodes=2, seed=3, agents=4, time_limit=20.0)
EPISODE_KEYS = ["episode", "seed", "outcome", "time", "path_length", "mean_speed", "min_ped_distance",
                "personal_space_violation", "stalled_time", "jerk", "spl", "plan_ms_median", "plan_ms_p99", "contact",
                "pedestrians", "tiers"]


def test_parse_overrides():
    assert parse_overrides(("k=64", "w=0.5", "flag=True", "name=cfm_small", "pair=(1, 2)", "steer.turn_time=1")) == {
        "k": 64, "w": 0.5, "flag": True, "name": "cfm_small", "pair": (1, 2), "steer.turn_time": 1}
    assert parse_overrides(("a=true", "b=FALSE", "c=null", "d=None", "e=truth", "f='true'")) == {
        "a": True, "b": False, "c": None, "d": None, "e": "truth", "f": "true"}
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
    assert {k: results[k] for k in ("planner", "scenario", "agents", "seed", "crowd")} == {
        "planner": "dwa", "scenario": "corridor", "agents": 4, "seed": 3, "crowd": "pedsim"}
    assert [e["seed"] for e in results["episodes"]] == [3, 4]
    for e in results["episodes"]:
        assert list(e) == EPISODE_KEYS
        trace = Trace.load(small_run / "traces" / f"episode_{e['episode']:04d}.npz")
        assert e["outcome"] == trace.outcome
        assert e == {"episode": e["episode"], "seed": e["seed"], **episode_metrics(trace)}
        assert trace.t[-1] <= 20.0 + 1e-9 and len(trace.plan_t) == int(np.ceil(trace.t[-1] / 0.1 - 1e-9))
    s = results["summary"]
    assert list(s) == ["episodes", "success_rate", "success_ci95", "collision_rate", "timeout_rate", "path_length",
                       "time", "mean_speed", "collisions"]
    for e in results["episodes"]:  # the contact found in the trace is the one that ended the episode
        if e["outcome"].startswith("collision_"):
            assert e["contact"]["kind"] == e["outcome"].removeprefix("collision_")
            assert e["contact"]["time"] == pytest.approx(e["time"])
        else:
            assert e["contact"] is None
    assert s["collisions"]["pedestrian"] == sum(e["outcome"] == "collision_pedestrian" for e in results["episodes"])
    assert s["collisions"]["pedestrian"] >= 1  # SMALL's seeds collide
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
        e.pop("plan_ms_median"), e.pop("plan_ms_p99")  # wall time, not simulation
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


@pytest.mark.parametrize("damage", ["truncated_trace", "truncated_episode_json", "other_episode_json"])
def test_resume_runs_a_damaged_episode_again_with_one_warning(small_run, tmp_path, capsys, damage):
    out = tmp_path / damage
    shutil.copytree(small_run, out)
    trace, row = out / "traces" / "episode_0001.npz", out / "episodes" / "episode_0001.json"
    kept = (out / "traces" / "episode_0000.npz").stat().st_mtime_ns
    if damage == "truncated_trace":
        trace.write_bytes(trace.read_bytes()[: trace.stat().st_size // 2])
        culprit = trace
    elif damage == "truncated_episode_json":
        row.write_text(row.read_text()[:20])
        culprit = row
    else:
        row.write_text((out / "episodes" / "episode_0000.json").read_text())  # episode 0's results
        culprit = row
    capsys.readouterr()
    assert run(out=str(out), **SMALL) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warnings) == 1 and str(culprit) in warnings[0] and "running episode 1 again" in warnings[0], warnings
    assert (out / "traces" / "episode_0000.npz").stat().st_mtime_ns == kept  # the intact episode is not rerun
    Trace.load(trace)
    before = json.loads((small_run / "results.json").read_text())
    after = json.loads((out / "results.json").read_text())
    for e in before["episodes"] + after["episodes"]:
        e.pop("plan_ms_median"), e.pop("plan_ms_p99")
    assert after == before


def test_resume_deletes_temporaries_of_dead_writers_only(small_run, tmp_path):
    import subprocess
    import sys

    out = tmp_path / "stale"
    shutil.copytree(small_run, out)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    stale = out / "traces" / f".episode_0001.npz.{dead_pid}.tmp"
    stale.write_bytes(b"\0" * 1000)  # what a SIGKILL during Trace.save leaves
    old_style = out / "episodes" / ".episode_0001.json.tmp"  # no writer id: stale
    old_style.write_text("{")
    live = out / "traces" / f".episode_0005.npz.{os.getppid()}.tmp"  # a running process's write in progress
    live.write_bytes(b"\0")
    assert run(out=str(out), **SMALL) == 0
    assert not stale.exists() and not old_style.exists()
    assert live.exists()


def test_planning_runs_at_torch_threads_in_process_and_restores(small_run, tmp_path, monkeypatch):
    import torch

    from crowdfm.eval import runner

    seen = []
    original = runner.simulate_episode

    def probe(world, planner, seed):
        seen.append(torch.get_num_threads())
        return original(world, planner, seed)

    monkeypatch.setattr(runner, "simulate_episode", probe)
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert run(out=str(tmp_path / "t1"), **{**SMALL, "episodes": 1, "time_limit": 1.0}) == 0
        assert seen == [1] and torch.get_num_threads() == 2  # default 1 while planning, restored after
        assert run(out=str(tmp_path / "t2"), torch_threads=2, **{**SMALL, "episodes": 1, "time_limit": 1.0}) == 0
        assert seen == [1, 2]
    finally:
        torch.set_num_threads(previous)
    with pytest.raises(ConfigError, match="torch_threads"):
        run(out=str(tmp_path / "t3"), torch_threads=0, **SMALL)


@pytest.mark.parametrize("planner, overrides, error", [
    ("dwa", {"num_v": True}, "num_v must be int, got True"),  # a bool is not an int
    ("dwa", {"num_v": 2.0}, "num_v must be int, got 2.0"),
    ("dwa", {"robot.v_max": "fast"}, "robot.v_max must be float"),
    ("dwa", {"robot": 5}, "robot must be RobotSpec"),
    ("dwa", {"config": "fast"}, "config must be DWAConfig or None"),
    ("dwa", {"robot": {"v_max": 1}}, "robot must be RobotSpec"),
    ("goal", {"basis": 3}, "basis must be BernsteinBasis"),
    ("cem", {"config": 1}, "config must be CEMConfig or str"),
    ("cem", {"warm_start": 1}, "warm_start must be bool, got 1"),
    ("cem", {"projection.iterations": None}, "projection.iterations must be int, got None"),
])
def test_planner_config_values_are_checked_against_annotations(planner, overrides, error):
    with pytest.raises(ConfigError, match=error.replace("(", r"\(")):
        build_planner(planner, overrides)


def test_planner_config_accepts_ints_for_floats_and_none_for_optionals():
    assert build_planner("dwa", {"sim_time": 2, "robot.v_max": 1}).config.sim_time == 2
    assert build_planner("dwa", {"config": None}).config.num_v == build_planner("dwa", {}).config.num_v
    assert build_planner("cem", {"config": "fast", "warm_start": False}).config.warm_start is False


def test_check_type_covers_literals_tuples_and_unions():
    from typing import Literal, Optional

    from crowdfm.eval.runner import check_type

    check_type("a", Literal["a", "b"], "x")
    check_type((1, 2.5), tuple[float, float], "x")
    check_type((1, 2, 3), tuple[int, ...], "x")
    check_type(None, Optional[int], "x")
    for value, tp in (("c", Literal["a", "b"]), (True, Literal[1]), ((1,), tuple[float, float]), ((1, "a"), tuple[int, ...]),
                      (1.5, Optional[int]), ([1], str)):
        with pytest.raises(ConfigError, match="x must be"):
            check_type(value, tp, "x")


def test_results_record_how_many_pedestrians_were_placed(tmp_path):
    """60 asked of the corridor, 50 fit: results.json says both and carries the spawn warning."""
    with pytest.warns(RuntimeWarning, match="placed"):
        run(planner="goal", scenario="corridor", out=str(tmp_path / "r"), episodes=1, seed=0, agents=60,
            time_limit=0.5)
    results = json.loads((tmp_path / "r" / "results.json").read_text())
    assert results["agents_requested"] == 60 and results["agents"] < 60
    assert len(results["spawn_warnings"]) >= 1 and "placed" in results["spawn_warnings"][0]


def test_crowd_model_is_checked_recorded_and_passed_to_the_world(tmp_path):
    import dataclasses

    from crowdfm.eval.runner import RunSpec
    from crowdfm.sim.crowd import CrowdConfig

    spec = dict(planner="goal", planner_config={}, scenario="corridor", scenario_dir=None, agents=2, start=None,
                goal=None, time_limit=1.0, seed=0)
    assert RunSpec(**spec).crowd == "pedsim"
    assert RunSpec(**spec).world_config().crowd == CrowdConfig()
    with pytest.raises(ConfigError, match="crowd must be one of pedsim, body, got 'rvo'"):
        RunSpec(**spec, crowd="rvo")
    if "robot_interaction" in {f.name for f in dataclasses.fields(CrowdConfig)}:
        assert RunSpec(**spec, crowd="body").world_config().crowd.robot_interaction == "body"
        assert RunSpec(**spec).world_config().crowd.robot_interaction == "pedsim"
    else:  # the body crowd has not landed in this simulator: a clear error, before anything runs
        with pytest.raises(ConfigError, match="crowd 'body' needs CrowdConfig.robot_interaction"):
            run(planner="goal", scenario="corridor", out=str(tmp_path / "b"), episodes=1, agents=2, time_limit=1.0,
                crowd="body")
        assert not (tmp_path / "b").exists()


def test_a_run_json_from_before_the_crowd_option_resumes(small_run, tmp_path):
    out = tmp_path / "old"
    shutil.copytree(small_run, out)
    config = json.loads((out / "run.json").read_text())
    del config["crowd"]
    (out / "run.json").write_text(json.dumps(config))
    assert run(out=str(out), **SMALL) == 0  # nothing to run: both episodes are there
    with pytest.raises(ConfigError, match="crowd"):
        run(out=str(out), crowd="body", **SMALL)


def test_a_world_with_sources_sinks_and_shops_runs_and_records_its_varying_crowd(tmp_path, capsys):
    out = tmp_path / "arcade"
    assert run(planner="orca", scenario="arcade", out=str(out), episodes=1, seed=0, time_limit=7.0) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["sources"] == [{"cluster": 0, "n": 2}, {"cluster": 1, "n": 2}] and results["spawn_period"] == 5.0
    assert results["sinks"] == ["east_out", "west_out"] and results["agents"] == 12
    assert (results["start_from"], results["goal_from"]) == ("file", "file")
    (episode,) = results["episodes"]
    trace = Trace.load(out / "traces" / "episode_0000.npz")
    assert episode["pedestrians"]["start"] == 12 and episode["outcome"] == outcome_from_trace(trace)
    if episode["time"] > 5.05:  # a spawn is due at 5 s: 2 more from each source
        assert episode["pedestrians"]["total"] == 16 and trace.peds.shape[1] == 16
    assert "pedestrians vary (sources every 5.0 s, sinks east_out, west_out): 12 at the start" in capsys.readouterr().out


def test_a_world_without_a_robot_picks_start_and_goal_from_the_seed_and_records_them(tmp_path, capsys):
    from crowdfm.cli import main

    first = tmp_path / "a"
    assert run(planner="orca", scenario="atrium", out=str(first), episodes=1, seed=5, time_limit=1.0) == 0
    results = json.loads((first / "results.json").read_text())
    assert (results["start_from"], results["goal_from"]) == ("auto", "auto")
    trace = Trace.load(first / "traces" / "episode_0000.npz")
    np.testing.assert_allclose(trace.robot[0, :2], results["start"])
    np.testing.assert_allclose(trace.goal, results["goal"])
    assert "(auto)" in capsys.readouterr().out
    # the same seed picks the same pair, through the command line as well; --start auto overrides a world's start
    again = tmp_path / "b"
    assert main(["run", "--planner", "orca", "--scenario", "atrium", "--out", str(again), "--episodes", "1",
                 "--seed", "5", "--time-limit", "1", "--start", "auto", "--goal", "auto"]) == 0
    assert json.loads((again / "results.json").read_text())["start"] == results["start"]
    plaza = tmp_path / "c"
    assert main(["run", "--planner", "orca", "--scenario", "plaza", "--out", str(plaza), "--episodes", "1",
                 "--time-limit", "1", "--start", "auto"]) == 0
    results = json.loads((plaza / "results.json").read_text())
    assert (results["start_from"], results["goal_from"]) == ("auto", "file") and results["goal"] == [18.5, 10.0]
    with pytest.raises(SystemExit) as bad:  # neither two numbers nor auto: tyro's usage error
        main(["run", "--planner", "orca", "--scenario", "plaza", "--out", str(tmp_path / "d"), "--start", "far"])
    assert bad.value.code == 2


@pytest.mark.parametrize("info, want", [
    ({}, ""), ({"tier": "free"}, "free"), ({"tier": "evade", "option": "escape"}, "evade-escape"),
    ({"tier": "evade"}, "evade"), ({"tier": "margin", "option": "candidate"}, "margin")])
def test_plan_log_records_the_deciding_tier(info, want):
    log = PlanLog()
    plan = Plan(coeffs=np.zeros((2, DEFAULT_BASIS.num_coeffs)), waypoints=np.zeros((DEFAULT_BASIS.num_samples, 2)),
                safe=True, info=info)
    log.add(0.0, np.zeros(3), plan, 1.0)
    assert log.arrays()["plan_tier"].tolist() == [want]
