"""`crowdfm archive`: a trace-free copy of a bench or run folder, small enough to commit, that resumes.

    crowdfm archive --source runs/record --out bench/record

copies, from a `crowdfm bench` folder, bench.json, tables/ and plots/ (those of earlier sweeps run into the same
folder too) and each cell's run.json and episodes/*.json, then rebuilds each cell's results.json and the recorded
sweep's tables (tables.md, tables/NAME.*, plots/NAME_*) from what the copy holds; from a `crowdfm run` folder, the
one cell. The traces (~2 MB an episode) stay behind: each cell's traces/archived.json lists the
episodes whose traces were left out, with the SHA-256 of the trace and of the results file
(crowdfm.eval.runner.ARCHIVED). The copy is an ordinary folder to resume: `crowdfm bench --out COPY` or
`crowdfm run --out CELL` count its archived episodes as done, run only the missing ones, and its tables come out
as the source's (they are made from the results files alone); what needs a trace says it was archived away.

Archiving again is idempotent, and into an existing copy it merges: new cells and new episodes are added, those
already there must be the same files (else DataError naming them), and a cell whose run.json differs is refused
(ConfigError naming the cell and the field). Every check is made before anything is written.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

from crowdfm.errors import ConfigError, DataError
from crowdfm.eval.runner import (ARCHIVED, archived_traces, check_archived, config_difference, read_episode,
                                 read_run_config, write_results)
from crowdfm.io import atomic_write, ensure_output_dir, file_sha256, write_json_atomic

_EPISODE = re.compile(r"^episode_(\d{4,})\.json$")


@dataclasses.dataclass
class CellCopy:
    """What archiving one run folder writes: the entries of its traces/archived.json (old and new), the results
    files to copy, and results.json's header and episode count."""

    source: Path
    dest: Path
    entries: dict[str, dict]
    copy: list[str]
    header: dict | None
    episodes: int
    trace_bytes: int


def _results(path: Path) -> tuple[dict | None, int]:
    """results.json's header (all but episodes and summary) and 1 + its last episode (None, 0 without one)."""
    if not path.exists():
        return None, 0
    try:
        results = json.loads(path.read_text())
        rows = results["episodes"]
        last = max((int(r["episode"]) for r in rows), default=-1)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise DataError(f"{path} is unreadable ({type(e).__name__}: {e})") from None
    return {k: v for k, v in results.items() if k not in ("episodes", "summary")}, last + 1


def plan_cell(source: Path, dest: Path) -> CellCopy:
    """Check one run folder against its copy (run.json, every episode already there) and list what to write."""
    config = read_run_config(source / "run.json")
    if (dest / "run.json").exists():
        old = read_run_config(dest / "run.json")
        key = config_difference(old, config)
        if key is not None:
            raise ConfigError(f"{dest / 'run.json'} was written for {key}={old.get(key)!r}, {source / 'run.json'} has "
                              f"{key}={config.get(key)!r}: different runs cannot share the cell; archive into another --out")
    had, into = archived_traces(source), archived_traces(dest)
    entries, copy, trace_bytes = dict(into), [], 0
    for path in sorted((source / "episodes").glob("episode_*.json")):
        match = _EPISODE.match(path.name)
        if match is None:
            continue
        index, name = int(match[1]), path.stem
        trace = source / "traces" / f"{name}.npz"
        if name in had:  # archived before: its files must still be the ones archived
            check_archived(source, index, had[name])
            entry = dict(had[name])
        elif trace.exists():
            entry = {"trace_sha256": file_sha256(trace), "trace_bytes": trace.stat().st_size}
        else:  # a results file without its trace: not a finished episode (the runner writes the trace first)
            continue
        read_episode(path, index)
        entry["json_sha256"] = file_sha256(path)
        if name in into or (dest / "episodes" / path.name).exists():
            there = dest / "episodes" / path.name
            if into.get(name) != entry or not there.exists() or file_sha256(there) != entry["json_sha256"]:
                raise DataError(f"episode {index} of {source} is not the one archived in {dest} ({there} or its "
                                f"entry in {dest / 'traces' / ARCHIVED} differs): two different runs of one episode; "
                                "archive into another --out")
            continue
        entries[name], trace_bytes = entry, trace_bytes + entry.get("trace_bytes", 0)
        copy.append(path.name)
    header, n_source = _results(source / "results.json")
    old_header, n_dest = _results(dest / "results.json")
    return CellCopy(source, dest, entries, copy, header or old_header, max(n_source, n_dest), trace_bytes)


def _copy(path: Path, to: Path) -> None:
    atomic_write(to, lambda tmp: shutil.copyfile(path, tmp))


def write_cell(cell: CellCopy) -> None:
    """Write the checked copy of one run folder: run.json, the new results files, the list of archived traces
    and results.json rebuilt from every episode the copy holds."""
    if not (cell.dest / "run.json").exists():
        _copy(cell.source / "run.json", cell.dest / "run.json")
    for name in cell.copy:
        _copy(cell.source / "episodes" / name, cell.dest / "episodes" / name)
    if cell.entries:
        write_json_atomic(cell.dest / "traces" / ARCHIVED, {
            "about": "episodes whose traces `crowdfm archive` left out: they count as done (crowdfm.eval.archive)",
            "episodes": dict(sorted(cell.entries.items()))})
    if cell.header is not None:
        write_results(cell.dest, cell.header, cell.episodes)


def _read_record(path: Path) -> dict:
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"{path} is unreadable ({e})") from None
    if not (isinstance(record, dict) and {"command", "machine"} <= set(record)):
        raise DataError(f"{path} must hold a crowdfm bench record (a JSON object with command, machine, resolved)")
    return record


def archive(*, source: str, out: str) -> int:
    """Copy a bench or run folder without its traces (each cell's traces/archived.json lists them, with their
    SHA-256), merging into an existing copy; then rebuild the copy's results and tables.

    Args:
        source: a `crowdfm bench` folder (bench.json, cells/) or a `crowdfm run` folder (run.json).
        out: the copy; an existing one is merged into (new cells and episodes added; a cell there must have the
            same run.json and the same files for the episodes it already holds).
    """
    src, dest = Path(source), Path(out)
    if not src.is_dir():
        raise ConfigError(f"source {source!r} is not a folder")
    if dest.exists() and dest.resolve() == src.resolve():
        raise ConfigError(f"source and out are the same folder ({source!r}); archive into another one")
    bench_record = src / "bench.json"
    if (src / "run.json").exists():
        cells, record = [Path()], None
    elif bench_record.exists():
        cells, record = sorted(p.parent.relative_to(src) for p in src.glob("cells/*/*/run.json")), _read_record(bench_record)
    else:
        raise ConfigError(f"source {source!r} holds neither bench.json (a crowdfm bench folder) nor run.json "
                          "(a crowdfm run folder)")
    copies = [plan_cell(src / c, dest / c) for c in cells]  # every check before anything is written
    if record is not None:
        from crowdfm.eval.bench import recorded_tables

        tables = recorded_tables(record, str(bench_record))
        if (dest / "bench.json").exists():  # keep the copy's history: its invocations first, then the new ones
            before = _read_record(dest / "bench.json").get("invocations", [])
            record["invocations"] = before + [i for i in record.get("invocations", []) if i not in before]
    ensure_output_dir(out, "out")
    for cell in copies:
        write_cell(cell)
    if record is not None:
        from crowdfm.eval.bench import write_tables

        write_json_atomic(dest / "bench.json", record)
        for path in sorted([*src.glob("tables/*"), *src.glob("plots/*")]):  # then the recorded sweep's, rebuilt
            if path.is_file() and not path.name.startswith("."):
                _copy(path, dest / path.relative_to(src))
        write_tables(dest, tables, record["command"], record["machine"])
    added = sum(len(c.copy) for c in copies)
    held = sum(len(c.entries) for c in copies)
    print(f"crowdfm archive: {dest}: {len(copies)} cell{'s' * (len(copies) != 1)}, {added} new episode"
          f"{'s' * (added != 1)} ({held} archived in all); {sum(c.trace_bytes for c in copies) / 1e6:.1f} MB of new "
          "traces left out")
    return 0
