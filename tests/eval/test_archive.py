"""`crowdfm archive`: a trace-free copy of a bench folder resumes without running an archived episode again, gives
the same results and tables, merges, and refuses a different run or a tampered file by name."""

import json
import shutil

import pytest

from crowdfm.errors import ConfigError, DataError
from crowdfm.eval import bench as B
from crowdfm.eval import runner as R
from crowdfm.eval.archive import archive
from crowdfm.io import file_sha256

SWEEP = {"episodes": 2, "time_limit": 2.0, "seed": 5,
         "tables": [{"name": "tiny", "planners": ["goal"], "worlds": ["corridor"], "agents": [2, 3],
                     "reference": "goal"}]}
CELLS = ("cells/goal/corridor_a2_s5_t2", "cells/goal/corridor_a3_s5_t2")


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A finished two-cell bench folder, with its traces (never modified by a test)."""
    pytest.importorskip("crowdfm.sim.world")
    root = tmp_path_factory.mktemp("archive")
    (root / "sweep.json").write_text(json.dumps(SWEEP))
    assert B.bench(out=str(root / "src"), sweep=str(root / "sweep.json")) == 0
    return root / "src"


@pytest.fixture
def simulated(monkeypatch):
    """The seeds of the episodes this process simulates from now on."""
    seeds = []
    real = R.simulate_episode

    def recording(world, planner, seed):
        seeds.append(seed)
        return real(world, planner, seed)

    monkeypatch.setattr(R, "simulate_episode", recording)
    return seeds


def _files(root):
    """{relative path: bytes} of every file under root."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _rows(folder):
    return json.loads((folder / "tables" / "tiny.json").read_text())["rows"]


def test_the_copy_has_no_traces_lists_them_with_their_sha256_and_gives_the_same_results_and_tables(source, tmp_path):
    dest = tmp_path / "copy"
    assert archive(source=str(source), out=str(dest)) == 0
    files = _files(dest)
    assert not [p for p in files if p.endswith(".npz")]
    for cell in CELLS:
        entries = json.loads((dest / cell / "traces" / R.ARCHIVED).read_text())["episodes"]
        assert sorted(entries) == ["episode_0000", "episode_0001"]
        for name, entry in entries.items():
            trace = source / cell / "traces" / f"{name}.npz"
            assert entry == {"trace_sha256": file_sha256(trace), "trace_bytes": trace.stat().st_size,
                             "json_sha256": file_sha256(source / cell / "episodes" / f"{name}.json")}
        for name in ("run.json", "results.json", "episodes/episode_0000.json", "episodes/episode_0001.json"):
            assert files[f"{cell}/{name}"] == (source / cell / name).read_bytes(), name
    for name in ("bench.json", "tables.md", "tables/tiny.md", "tables/tiny.tex", "tables/tiny.json",
                 "plots/tiny_success.png", "plots/tiny_time.png"):
        assert files[name] == (source / name).read_bytes(), name
    assert archive(source=str(source), out=str(dest)) == 0  # idempotent
    assert _files(dest) == files


def test_resuming_the_copy_runs_no_archived_episode_and_gives_the_same_numbers(source, tmp_path, simulated):
    dest = tmp_path / "copy"
    archive(source=str(source), out=str(dest))
    assert B.bench(out=str(dest)) == 0  # the recorded sweep
    assert R.run(planner="goal", scenario="corridor", agents=3, seed=5, time_limit=2.0, episodes=2,
                 out=str(dest / CELLS[1])) == 0
    assert simulated == []
    for cell in CELLS:
        assert (dest / cell / "results.json").read_bytes() == (source / cell / "results.json").read_bytes()
    assert _rows(dest) == _rows(source)
    assert not list(dest.rglob("*.npz"))


def test_more_episodes_run_only_the_new_ones_and_archive_back_into_the_copy(source, tmp_path, simulated):
    first, work = tmp_path / "first", tmp_path / "work"
    archive(source=str(source), out=str(first))
    shutil.copytree(first, work)  # the next session: resume from a copy of the archive
    assert B.bench(out=str(work), sweep=str(source.parent / "sweep.json"), episodes=3) == 0
    assert simulated == [7, 7]  # episode 2 of each cell, nothing else
    for cell in CELLS:
        rows = json.loads((work / cell / "results.json").read_text())["episodes"]
        old = json.loads((source / cell / "results.json").read_text())["episodes"]
        assert [r["seed"] for r in rows] == [5, 6, 7] and rows[:2] == old
    assert archive(source=str(work), out=str(first)) == 0  # merge the new episodes into the first archive
    assert not list(first.rglob("*.npz"))
    for cell in CELLS:
        entries = json.loads((first / cell / "traces" / R.ARCHIVED).read_text())["episodes"]
        assert sorted(entries) == ["episode_0000", "episode_0001", "episode_0002"]
        assert entries["episode_0002"]["trace_sha256"] == file_sha256(work / cell / "traces" / "episode_0002.npz")
        assert (first / cell / "results.json").read_bytes() == (work / cell / "results.json").read_bytes()
    assert _rows(first) == _rows(work) and [r["episodes"] for r in _rows(first)] == [3, 3]
    record = json.loads((first / "bench.json").read_text())
    assert [i["command"] for i in record["invocations"]] == [
        i["command"] for i in json.loads((work / "bench.json").read_text())["invocations"]]
    assert len(record["invocations"]) == 2


def test_a_cell_missing_from_the_copy_is_added(source, tmp_path):
    dest = tmp_path / "copy"
    archive(source=str(source), out=str(dest))
    files = _files(dest)
    shutil.rmtree(dest / CELLS[1])
    assert archive(source=str(source), out=str(dest)) == 0
    assert _files(dest) == files


def test_a_cell_without_a_finished_episode_yet_is_archived_and_tabled(source, tmp_path):
    partial, dest = tmp_path / "partial", tmp_path / "copy"
    shutil.copytree(source, partial)
    (partial / CELLS[1] / "results.json").unlink()  # as a bench killed before this cell's first episode
    shutil.rmtree(partial / CELLS[1] / "episodes")
    shutil.rmtree(partial / CELLS[1] / "traces")
    (partial / "tables" / "older.md").write_text("a table of an earlier sweep run into this folder\n")
    assert archive(source=str(partial), out=str(dest)) == 0
    assert (dest / "tables" / "older.md").read_text() == (partial / "tables" / "older.md").read_text()
    assert [r["episodes"] for r in _rows(dest)] == [2, 0]
    assert sorted(p.name for p in (dest / CELLS[1]).iterdir()) == ["run.json"]


def test_a_different_run_json_is_refused_naming_the_cell_and_field_before_anything_is_written(source, tmp_path):
    dest = tmp_path / "copy"
    archive(source=str(source), out=str(dest))
    run_json = dest / CELLS[1] / "run.json"
    run_json.write_text(json.dumps({**json.loads(run_json.read_text()), "time_limit": 9.0}))
    shutil.rmtree(dest / CELLS[0])
    before = _files(dest)
    with pytest.raises(ConfigError, match=rf"{CELLS[1]}/run.json was written for time_limit=9.0, .* has time_limit=2.0"):
        archive(source=str(source), out=str(dest))
    assert _files(dest) == before  # the first cell was not written either


def test_a_tampered_copy_is_a_named_error_and_nothing_is_deleted(source, tmp_path, simulated):
    dest = tmp_path / "copy"
    archive(source=str(source), out=str(dest))
    episode = dest / CELLS[0] / "episodes" / "episode_0001.json"
    row = json.loads(episode.read_text())
    episode.write_text(json.dumps({**row, "outcome": "success" if row["outcome"] != "success" else "timeout"}, indent=1))
    with pytest.raises(DataError, match=r"episode_0001.json is not the file that was archived .* git checkout"):
        B.bench(out=str(dest))
    with pytest.raises(DataError, match=r"episode_0001.json is not the file that was archived"):
        archive(source=str(dest), out=str(tmp_path / "again"))
    assert episode.exists() and simulated == []
    # a copy whose episode differs from the source's is not overwritten
    with pytest.raises(DataError, match=rf"episode 1 of {source / CELLS[0]} is not the one archived in"):
        archive(source=str(source), out=str(dest))
    (dest / CELLS[0] / "traces" / R.ARCHIVED).write_text("{")
    with pytest.raises(DataError, match="archived.json is unreadable"):
        B.bench(out=str(dest))


def test_what_needs_an_archived_trace_says_so(source, tmp_path, simulated):
    dest = tmp_path / "copy"
    archive(source=str(source), out=str(dest))
    with pytest.raises(DataError, match=r"--render needs every episode's trace, and those of episodes 0, 1 of .* "
                                        r"were archived away"):
        R.run(planner="goal", scenario="corridor", agents=2, seed=5, time_limit=2.0, episodes=2,
              out=str(dest / CELLS[0]), render=True)
    with pytest.raises(DataError, match=r"the trace of episode 1 .* was archived away"):
        R.load_trace(dest / CELLS[0], 1)
    assert R.load_trace(source / CELLS[0], 1).outcome == json.loads(
        (source / CELLS[0] / "episodes" / "episode_0001.json").read_text())["outcome"]
    assert simulated == []


def test_the_cli_archives_and_names_a_bad_source(source, tmp_path, capsys):
    from crowdfm.cli import main

    assert main(["archive", "--source", str(source), "--out", str(tmp_path / "copy")]) == 0
    assert "2 cells, 4 new episodes" in capsys.readouterr().out
    assert main(["archive", "--source", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    assert "holds neither bench.json" in capsys.readouterr().err
    assert main(["archive", "--source", str(source), "--out", str(source)]) == 2
    assert "the same folder" in capsys.readouterr().err
