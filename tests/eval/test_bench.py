"""`crowdfm bench`: suites and sweep files resolve to cells, tables come out right, runs resume, Ray == pool."""

import json
import os

import numpy as np
import pytest

from crowdfm.errors import ConfigError, CrowdFMError, DataError
from crowdfm.eval import bench as B
from crowdfm.eval.stats import mcnemar_exact, wilson_interval
from crowdfm.eval.trace import Trace
from crowdfm.planning.base import available_planners

TINY_SWEEP = {"episodes": 2, "time_limit": 3.0, "seed": 5,
              "tables": [{"name": "tiny", "planners": ["goal", "dwa"], "worlds": ["corridor"], "agents": [2],
                          "reference": "dwa"}]}


# ------------------------------------------------------------------------------------------------ resolving
def test_paper_suite_resolves_to_the_paper_tables():
    tables = {t.name: t for t in B.resolve(B.SUITES["paper"], "suite paper")}
    assert list(tables) == ["table1", "agents45", "cfm_vs_drlvo", "guidance", "selector"]
    registered = available_planners()
    runnable = {name for name in registered if not B.unavailable(name, {})}  # drl-vo needs a shipped policy
    t1 = tables["table1"]
    assert {c.planner for c in t1.cells} == runnable
    assert {c.world for c in t1.cells} == {"cumberland_35", "lobby_35", "freiburg_35"}
    assert all(c.episodes == 100 and c.seed == 1000 and c.agents is None and c.crowd == "pedsim" for c in t1.cells)
    assert {(c.world, c.agents) for c in tables["agents45"].cells} == {("cumberland_35", 45), ("freiburg_35", 45)}
    guidance = tables["guidance"]
    assert {c.label for c in guidance.cells} == {"cfm[steps=5]", "cfm-noguide[steps=5]"}
    assert {c.world for c in guidance.cells} == {"cumberland_25", "lobby_25", "freiburg_25"}
    assert all(c.config == {"steps": 5} for c in guidance.cells) and guidance.reference == "cfm[steps=5]"
    assert {c.planner for c in tables["selector"].cells} == {"crowdfm", "crowdfm-scorer"}
    drl = tables["cfm_vs_drlvo"]
    if "drl-vo" not in runnable:  # skipped with a note until the baseline (and its policy) lands
        assert {c.planner for c in drl.cells} == {"cfm"} and "drl-vo" in drl.notes[0] and "skipped" in drl.notes[0]
    else:
        assert {c.planner for c in drl.cells} == {"cfm", "drl-vo"}
    # the selector table's cells and cfm's are Table I's: run once
    cells = B.unique_cells(list(tables.values()))
    assert len(cells) == len(t1.cells) + len(tables["agents45"].cells) + len(guidance.cells)
    assert {"cells/crowdfm/lobby_35", "cells/goal/freiburg_35_a45", "cells/cfm_steps=5/freiburg_25"} <= set(cells)


def test_sweep_axes_cross_and_overrides_apply():
    sweep = {"episodes": 3, "planners": ["goal", {"planner": "cem", "label": "cem-fast", "config": {"config": "fast"}}],
             "worlds": ["corridor", "plaza"], "agents": [None, 4], "crowd": ["pedsim"],
             "settings": [{}, {"dt": 0.2}]}
    (table,) = B.resolve(sweep, "x")
    assert table.name == "sweep" and len(table.cells) == 2 * 2 * 2 * 2
    labels = {c.label for c in table.cells}
    assert labels == {"goal", "goal[dt=0.2]", "cem-fast", "cem-fast[dt=0.2]"}
    assert {c.folder for c in table.cells if c.label == "goal[dt=0.2]"} == {
        "cells/goal_dt=0.2/corridor", "cells/goal_dt=0.2/corridor_a4", "cells/goal_dt=0.2/plaza",
        "cells/goal_dt=0.2/plaza_a4"}
    (table,) = B.resolve(sweep, "x", episodes=7, seed=3, time_limit=2.5)
    assert {(c.episodes, c.seed, c.time_limit) for c in table.cells} == {(7, 3, 2.5)}
    assert table.cells[0].folder.endswith("_s3_t2.5")
    spec = table.cells[0].spec(None)
    assert (spec.planner, spec.scenario, spec.seed, spec.time_limit, spec.crowd) == ("goal", "corridor", 3, 2.5, "pedsim")


@pytest.mark.parametrize("sweep, error", [
    ({"planners": ["goal"], "worlds": ["corridor"], "colour": 1}, "unknown key 'colour'"),
    ({"planners": ["goal"], "worlds": ["corridor"], "crowd": ["rvo"]}, "crowd must be among pedsim, body, got 'rvo'"),
    ({"planners": ["goal"], "worlds": ["corridor"], "episodes": 0}, "episodes must be an integer >= 1, got 0"),
    ({"planners": ["goal"], "worlds": "corridor"}, "worlds must be a non-empty list"),
    ({"planners": ["goal"], "worlds": ["corridor"], "agents": [-1]}, "agents must be integers >= 0"),
    ({"tables": [{"name": "a", "planners": ["goal"], "worlds": ["corridor"]},
                 {"name": "a", "planners": ["dwa"], "worlds": ["corridor"]}]}, "name 'a' is used by another table"),
    ({"tables": [{"name": "a", "planners": [{"planner": "goal", "label": "g", "config": {"dt": 0.2}}], "worlds": ["corridor"]},
                 {"name": "b", "planners": [{"planner": "goal", "label": "g"}], "worlds": ["corridor"]}]},
     "label 'g' names two different settings"),
])
def test_bad_sweeps_name_the_key(sweep, error):
    with pytest.raises(ConfigError, match=error.replace("[", r"\[").replace("(", r"\(")):
        B.resolve(sweep, "sweep file s.json")


def test_sweep_files_json_and_yaml(tmp_path):
    path = tmp_path / "s.json"
    path.write_text(json.dumps(TINY_SWEEP))
    assert B.load_sweep(str(path)) == TINY_SWEEP
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(DataError, match="bad.json: not valid JSON"):
        B.load_sweep(str(tmp_path / "bad.json"))
    with pytest.raises(DataError, match="missing.json: cannot read"):
        B.load_sweep(str(tmp_path / "missing.json"))
    (tmp_path / "list.json").write_text("[1]")
    with pytest.raises(DataError, match="list.json must hold a mapping"):
        B.load_sweep(str(tmp_path / "list.json"))
    yaml_text = "episodes: 2\nplanners: [goal]\nworlds: [corridor]\nagents: [null, 3]\nsettings:\n  - {}\n  - {dt: 0.2}\n"
    (tmp_path / "s.yaml").write_text(yaml_text)
    try:
        import yaml  # noqa: F401
    except ImportError:
        with pytest.raises(ConfigError, match="s.yaml: YAML needs PyYAML"):
            B.load_sweep(str(tmp_path / "s.yaml"))
    else:
        assert B.load_sweep(str(tmp_path / "s.yaml")) == {"episodes": 2, "planners": ["goal"], "worlds": ["corridor"],
                                                          "agents": [None, 3], "settings": [{}, {"dt": 0.2}]}


# ------------------------------------------------------------------------------------------------ numbers
def _fake_cell(out, cell, outcomes, times=None, plan_ms=None, tiers=None):
    """A cell folder with results.json rows for `outcomes` (one per seed from cell.seed); `plan_ms`: per episode,
    the (median, p99) of its planning times (default 5, 9 ms)."""
    folder = out / cell.folder
    rows = []
    for i, outcome in enumerate(outcomes):
        contact = None if outcome != "collision_pedestrian" else {
            "kind": "pedestrian", "robot_speed": 0.05, "robot_share": 0.0, "ped_share": 1.0, "standing_robot": True}
        rows.append({"episode": i, "seed": cell.seed + i, "outcome": outcome, "time": (times or [10.0] * 99)[i],
                     "path_length": 8.0, "mean_speed": 0.8, "min_ped_distance": 1.0 + i, "personal_space_violation": 0.1,
                     "stalled_time": 0.0, "jerk": 2.0, "spl": 0.9 if outcome == "success" else 0.0,
                     "plan_ms_median": (plan_ms or [(5.0, 9.0)] * 99)[i][0],
                     "plan_ms_p99": (plan_ms or [(5.0, 9.0)] * 99)[i][1], "contact": contact,
                     **({} if tiers is None else {"tiers": tiers[i]})})
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "results.json").write_text(json.dumps({"agents": 2, "episodes": rows}))


def test_table_numbers_wilson_mcnemar_and_plan_times(tmp_path):
    (table,) = B.resolve({"episodes": 6, "planners": ["goal", "dwa"], "worlds": ["corridor"], "reference": "dwa"}, "t")
    goal, dwa = table.cells
    S, C = "success", "collision_pedestrian"
    # paired by seed: goal alone succeeds on seeds 0, 1, 2; dwa alone on seed 5 -> 3:1
    _fake_cell(tmp_path, goal, [S, S, S, S, C, C], times=[10, 12, 14, 16, 1, 1],
               plan_ms=[(1.0, 2.0), (1.5, 2.0), (3.0, 4.0), (8.0, 40.0), (2.0, 3.0), (None, None)])
    _fake_cell(tmp_path, dwa, [C, C, C, S, C, S])
    numbers = B.table_numbers(tmp_path, table, B.unique_cells([table]))
    g, d = numbers["rows"]
    assert g["label"] == "goal" and g["episodes"] == 6 and g["successes"] == 4
    assert g["success_ci95"] == list(wilson_interval(4, 6)) and g["collision_rate"] == pytest.approx(2 / 6)
    assert g["time"] == 13.0 and g["times_to_goal"] == [10, 12, 14, 16]
    assert g["min_ped_distance"] == pytest.approx(3.5) and g["spl"] == pytest.approx(0.6)
    # the median over the episodes of each one's median and p99 (an episode without planning cycles left out)
    assert g["plan_ms_median"] == 2.0 and g["plan_ms_p99"] == 3.0
    assert g["mcnemar_vs_reference"] == {"pairs": 6, "only_a": 3, "only_b": 1, "p": mcnemar_exact(3, 1)}
    assert d["mcnemar_vs_reference"] is None  # the reference itself
    assert d["plan_ms_median"] == 5.0 and d["plan_ms_p99"] == 9.0
    assert g["collisions"]["pedestrian"] == 2 and g["collisions"]["standing_robot"] == 2
    md = B.markdown(numbers, "provenance line")
    line = next(row for row in md.splitlines() if row.startswith("| corridor | goal |"))
    assert "0.67 [0.30, 0.90]" in line and "3:1, p=0.62" in line
    tex = B.latex(numbers, "provenance line")
    assert r"\toprule" in tex and r"\bottomrule" in tex and r"\textbf{0.67}" in tex and "corridor" in tex
    assert tex.count(r"\begin{tabular}") == 2
    assert "selection tier" not in md  # no cell recorded tiers


def test_tier_shares_are_summed_over_episodes_and_tabled(tmp_path):
    (table,) = B.resolve({"episodes": 2, "planners": ["goal", "dwa"], "worlds": ["corridor"], "reference": "dwa"}, "t")
    goal, dwa = table.cells
    _fake_cell(tmp_path, goal, ["success", "success"],
               tiers=[{"free": 6, "evade-escape": 2}, {"margin": 1, "free": 1}])
    _fake_cell(tmp_path, dwa, ["success", "success"])
    numbers = B.table_numbers(tmp_path, table, B.unique_cells([table]))
    g, d = numbers["rows"]
    assert g["tiers"] == {"free": 7, "evade-escape": 2, "margin": 1} and d["tiers"] is None
    md = B.markdown(numbers, "provenance line")
    assert "| world | planner | margin % | free % | evade-escape % |" in md
    assert "| corridor | goal | 10.0 | 70.0 | 20.0 |" in md and "| corridor | dwa |" not in md.split("selection tier")[1]


def test_reference_from_another_table_pairs_on_the_same_world(tmp_path):
    sweep = {"episodes": 2, "tables": [
        {"name": "a", "planners": ["goal", "dwa"], "worlds": ["corridor"], "reference": "dwa"},
        {"name": "b", "planners": ["goal"], "worlds": ["corridor"], "reference": "dwa"}]}
    tables = B.resolve(sweep, "s")
    cells = B.unique_cells(tables)
    assert len(cells) == 2
    _fake_cell(tmp_path, tables[0].cells[0], ["success", "success"])
    _fake_cell(tmp_path, tables[0].cells[1], ["timeout", "timeout"])
    (row,) = B.table_numbers(tmp_path, tables[1], cells)["rows"]
    assert row["mcnemar_vs_reference"] == {"pairs": 2, "only_a": 2, "only_b": 0, "p": 0.5}


# ------------------------------------------------------------------------------------------------ real runs
def _episode_files(root):
    """{relative path: (episode row without wall times, trace arrays without plan_ms)} under root/cells."""
    out = {}
    for path in sorted(root.glob("cells/*/*/episodes/*.json")):
        row = json.loads(path.read_text())
        row.pop("plan_ms_median"), row.pop("plan_ms_p99")
        trace = Trace.load(path.parent.parent / "traces" / f"{path.stem}.npz")
        out[str(path.relative_to(root))] = (row, {k: v for k, v in vars(trace).items() if k != "plan_ms"})
    return out


def _same(a, b):
    assert a.keys() == b.keys() and a
    for key in a:
        assert a[key][0] == b[key][0], key
        for name, value in a[key][1].items():
            np.testing.assert_array_equal(b[key][1][name], value, err_msg=f"{key} {name}")


@pytest.fixture(scope="module")
def tiny_bench(tmp_path_factory):
    pytest.importorskip("crowdfm.sim.world")
    root = tmp_path_factory.mktemp("bench")
    sweep = root / "tiny.json"
    sweep.write_text(json.dumps(TINY_SWEEP))
    out = root / "out"
    assert B.bench(out=str(out), sweep=str(sweep)) == 0
    return out, sweep


def test_bench_writes_runs_tables_plots_and_provenance(tiny_bench):
    out, sweep = tiny_bench
    for cell in ("cells/goal/corridor_a2_s5_t3", "cells/dwa/corridor_a2_s5_t3"):
        results = json.loads((out / cell / "results.json").read_text())
        assert [e["seed"] for e in results["episodes"]] == [5, 6] and results["crowd"] == "pedsim"
        assert "collisions" in results["summary"] and all("contact" in e for e in results["episodes"])
    record = json.loads((out / "bench.json").read_text())
    assert record["command"] == f"crowdfm bench --sweep {sweep} --out {out}"
    m = record["machine"]
    assert m["cpu_count"] == os.cpu_count() and len(m["load_average"]) == 3 and m["platform"]
    assert [c["folder"] for c in record["resolved"]["tables"][0]["cells"]] == [
        "cells/goal/corridor_a2_s5_t3", "cells/dwa/corridor_a2_s5_t3"]
    text = (out / "tables.md").read_text()
    assert f"`crowdfm bench --sweep {sweep} --out {out}`" in text and f"{os.cpu_count()} CPUs" in text
    assert text == (out / "tables" / "tiny.md").read_text()
    numbers = json.loads((out / "tables" / "tiny.json").read_text())
    assert [r["label"] for r in numbers["rows"]] == ["goal", "dwa"] and numbers["rows"][0]["episodes"] == 2
    assert r"\begin{tabular}" in (out / "tables" / "tiny.tex").read_text()
    for plot in ("tiny_success.png", "tiny_time.png"):
        assert (out / "plots" / plot).read_bytes()[:4] == b"\x89PNG"


def test_bench_resumes_losing_only_the_episodes_in_progress(tiny_bench, tmp_path):
    import shutil

    out, sweep = tiny_bench
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    kept = {p: p.stat().st_mtime_ns for p in copy.glob("cells/*/*/traces/*.npz")}
    victim = copy / "cells/dwa/corridor_a2_s5_t3/episodes/episode_0001.json"
    victim.unlink()  # as if killed while running this episode
    assert B.bench(out=str(copy)) == 0  # no --sweep: the recorded one
    rerun = [p for p, t in kept.items() if p.stat().st_mtime_ns != t]
    assert rerun == [copy / "cells/dwa/corridor_a2_s5_t3/traces/episode_0001.npz"]
    _same(_episode_files(out), _episode_files(copy))
    assert len(json.loads((copy / "bench.json").read_text())["invocations"]) == 2
    before = (copy / "tables" / "tiny.json").stat().st_mtime_ns
    assert B.bench(out=str(copy), tables_only=True) == 0
    assert (copy / "tables" / "tiny.json").stat().st_mtime_ns != before
    # the tables quote the command that ran the episodes (the resume's), not the --tables-only one
    assert f"Made by `crowdfm bench --out {copy}` on" in (copy / "tables.md").read_text()


def test_bench_errors_are_one_line_and_named(tmp_path):
    with pytest.raises(ConfigError, match="unknown suite 'nope'; suites: paper"):
        B.bench(out=str(tmp_path / "a"), suite="nope")
    with pytest.raises(ConfigError, match="holds no bench.json"):
        B.bench(out=str(tmp_path / "b"))
    with pytest.raises(ConfigError, match="not both"):
        B.bench(out=str(tmp_path / "c"), suite="smoke", sweep="x.json")
    with pytest.raises(CrowdFMError, match="no_such_world"):
        B.bench(out=str(tmp_path / "d"), sweep=_write(tmp_path / "w.json", {"planners": ["goal"],
                                                                             "worlds": ["no_such_world"]}))


def _write(path, obj):
    path.write_text(json.dumps(obj))
    return str(path)


def test_cli_runs_the_bench_command(tmp_path, capsys):
    pytest.importorskip("crowdfm.sim.world")
    from crowdfm.cli import main

    out = tmp_path / "cli"
    assert main(["bench", "--suite", "smoke-one", "--out", str(out)]) == 0
    assert "| corridor (2 ped.) | goal | 1 |" in capsys.readouterr().out
    assert json.loads((out / "bench.json").read_text())["command"] == f"crowdfm bench --suite smoke-one --out {out}"
    assert main(["bench", "--suite", "nope", "--out", str(out)]) == 2


def test_crowd_axis_reaches_the_runs(tmp_path):
    import dataclasses

    from crowdfm.sim.crowd import CrowdConfig

    sweep = {"episodes": 1, "time_limit": 1.0, "planners": ["goal"], "worlds": ["corridor"], "agents": [2],
             "crowd": ["pedsim", "body"]}
    (table,) = B.resolve(sweep, "s")
    assert [c.folder for c in table.cells] == ["cells/goal/corridor_a2_t1", "cells/goal/corridor_a2_body_t1"]
    assert [c.spec(None).crowd for c in table.cells] == ["pedsim", "body"]
    if "robot_interaction" not in {f.name for f in dataclasses.fields(CrowdConfig)}:
        with pytest.raises(ConfigError, match="crowd 'body' needs CrowdConfig.robot_interaction"):
            B.bench(out=str(tmp_path / "o"), sweep=_write(tmp_path / "s.json", sweep))
    sweep["crowd"] = ["pedsim"]
    assert B.bench(out=str(tmp_path / "p"), sweep=_write(tmp_path / "p.json", sweep)) == 0
    assert json.loads((tmp_path / "p" / "cells/goal/corridor_a2_t1/results.json").read_text())["crowd"] == "pedsim"


def test_the_process_pool_gives_identical_episode_files(tiny_bench, tmp_path):
    """Both cells' episodes on a pool of two processes: the in-process run's files (wall times aside)."""
    out, sweep = tiny_bench
    assert B.bench(out=str(tmp_path / "pool"), sweep=str(sweep), workers=2) == 0
    _same(_episode_files(out), _episode_files(tmp_path / "pool"))


@pytest.mark.slow
@pytest.mark.timeout(900)  # Ray's start: bounded, but slow on a loaded machine
def test_ray_gives_identical_episode_files(tiny_bench, tmp_path, ray_local):
    """The same sweep as Ray tasks on a local Ray instance of two CPUs: the in-process run's files, which the
    process pool gives too (above). Ray's start (about 17 s on two busy cores) is most of the Ray tests' time."""
    out, sweep = tiny_bench
    assert B.bench(out=str(tmp_path / "ray"), sweep=str(sweep), ray="local") == 0
    _same(_episode_files(out), _episode_files(tmp_path / "ray"))
    assert json.loads((tmp_path / "ray" / "bench.json").read_text())["command"].endswith("--ray local")


def test_ray_option_without_ray_installed_is_a_named_error(tmp_path, monkeypatch):
    import sys

    from crowdfm.parallel import make_executor

    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed: `import ray` raises ImportError
    with pytest.raises(ConfigError, match=r"ray: --ray needs the Ray package.*crowdfm\[ray\]"):
        make_executor(2, ray="local")
    with pytest.raises(ConfigError, match="ray must be 'local' or a Ray cluster address"):
        B.bench(out=str(tmp_path / "r"), suite="smoke-one", ray=" ")


@pytest.mark.parametrize("name,trains", [("drl-vo", "train-drl-vo"), ("crowdsurfer", "train-crowdsurfer")])
def test_a_planner_that_cannot_run_by_default_is_skipped_with_a_note_unless_its_config_names_a_checkpoint(name, trains):
    sweep = {"planners": ["goal", name, {"planner": name, "label": f"{name}-mine", "config": {"checkpoint": "p"}}],
             "worlds": ["corridor"], "reference": "goal"}
    (table,) = B.resolve(sweep, "x")
    labels = {c.label for c in table.cells}
    if B.unavailable(name, {}):
        assert labels == {"goal", f"{name}-mine"}
        assert any(name in n and trains in n and "skipped" in n for n in table.notes)
        (every,) = B.resolve({"planners": "all", "worlds": ["corridor"], "reference": "goal"}, "x")
        assert name not in {c.label for c in every.cells} and "crowdfm" in {c.label for c in every.cells}
    else:
        assert labels == {"goal", name, f"{name}-mine"}

def test_the_shipped_sweep_files_resolve():
    """Every sweep file in bench/sweeps loads and resolves (planners, settings and worlds exist), so the README's
    commands that name them run."""
    from pathlib import Path

    folder = Path(__file__).resolve().parents[2] / "bench" / "sweeps"
    files = sorted(folder.glob("*.json"))
    assert files
    for path in files:
        tables = B.resolve(B.load_sweep(str(path)), str(path))
        assert tables and all(t.cells for t in tables), path.name
