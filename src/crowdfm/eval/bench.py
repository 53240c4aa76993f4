"""`crowdfm bench`: the benchmark of record. A named suite or a sweep file -> one folder with every run and the tables.

A sweep is a list of tables; each table is planners x worlds x pedestrian counts x crowd models x planner settings,
every cell `episodes` episodes on the seeds seed, seed + 1, ... (the same seeds for every planner). The sweep file
(JSON, or YAML with PyYAML installed) holds either one table's keys at the top or a list of tables, whose missing
keys come from the top:

    episodes: 100            # per cell (default 100)
    seed: 1000               # first episode seed (default 1000)
    time_limit: null         # s, null: the world's (150 s)
    tables:
      - name: k_ablation     # file names of the table: tables/NAME.md, .tex, .json, plots/NAME_*.png
        title: Number of samples
        planners: [crowdfm, {planner: cem, label: cem-fast, config: {config: fast}}]   # or "all": every registered
        worlds: [cumberland_35, lobby_35]
        agents: [null, 45]   # pedestrian counts (null: the scenario's own)
        crowd: [pedsim]      # crowd models: pedsim, body (crowdfm.eval.runner.CROWD_MODELS)
        settings: [{}, {num_samples: 32}]   # planner settings (planner_config), crossed with every planner
        reference: crowdfm   # the planner (label) every other is tested against (paired exact McNemar)

A planner that is not registered is skipped with a note in its table (baselines join as they land). Each cell is
an ordinary `crowdfm run` folder, so a killed bench loses only the episodes in progress and running the same
command again resumes; cells shared by several tables (same planner, settings, world, agents, crowd, seeds) are
run once. The folder:

    OUT/bench.json                         the sweep as resolved (every cell); the command and machine of the last
                                           run (the tables quote them) and every invocation
    OUT/cells/LABEL/WORLD[_aN][_CROWD]/    one run folder per cell (run.json, results.json, episodes/, traces/)
    OUT/tables.md                          every table in Markdown, with the command and the machine
    OUT/tables/NAME.md|.tex|.json          each table: Markdown, LaTeX (booktabs) and the numbers
    OUT/plots/NAME_success.png             success with Wilson 95 % interval bars, per world
    OUT/plots/NAME_time.png                time-to-goal distributions of the successful episodes, per world

Per cell: success with its Wilson 95 % interval; collision and timeout rates; path length, time, speed and jerk
averaged over the successful episodes; minimum distance to a pedestrian, personal-space intrusion (fraction of
the time) and SPL averaged over all episodes; planning time: the median over the cell's episodes of each episode's
median and 99th percentile (from the results files, so that an archived cell, crowdfm.eval.archive, gives the same
tables); collisions by cause (crowdfm.eval.metrics.collision_causes); and the exact McNemar test of success against
the table's reference planner in the same world on the same seeds.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import re
import shlex
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from crowdfm.errors import ConfigError, DataError
from crowdfm.eval.runner import CROWD_MODELS, PRELOAD, RunSpec, check_ray_option, execute, prepare_run
from crowdfm.eval.stats import mean_or_none, paired_mcnemar
from crowdfm.io import ensure_output_dir, write_json_atomic
from crowdfm.parallel import make_executor
from crowdfm.provenance import load_average, machine
from crowdfm.threads import DEFAULT_TORCH_THREADS, check_threads

DEFAULT_EPISODES = 100
DEFAULT_SEED = 1000
PAPER_WORLDS = ["cumberland_35", "lobby_35", "freiburg_35"]

SUITES: dict[str, dict] = {
    "table1": {"tables": [{
        "name": "table1", "title": "Table I: every planner in the paper's worlds (35 pedestrians)",
        "planners": "all", "worlds": PAPER_WORLDS, "reference": "crowdfm"}]},
    "agents45": {"tables": [{
        "name": "agents45", "title": "45 pedestrians",
        "planners": "all", "worlds": ["cumberland_35", "freiburg_35"], "agents": [45], "reference": "crowdfm"}]},
    "drl-vo": {"tables": [{
        "name": "cfm_vs_drlvo", "title": "Vanilla CFM against DRL-VO",
        "planners": ["cfm", "drl-vo"], "worlds": PAPER_WORLDS, "reference": "cfm"}]},
    "guidance": {"tables": [{
        "name": "guidance", "title": "Guidance against no guidance (25 pedestrians, 5 integration steps)",
        "planners": ["cfm", "cfm-noguide"], "worlds": ["cumberland_25", "lobby_25", "freiburg_25"],
        "settings": [{"steps": 5}], "reference": "cfm[steps=5]"}]},
    "selector": {"tables": [{
        "name": "selector", "title": "Learned scorer against the cost function",
        "planners": ["crowdfm", "crowdfm-scorer"], "worlds": PAPER_WORLDS, "reference": "crowdfm"}]},
    # small ones, for tests and a first look: seconds, not hours
    "smoke": {"episodes": 2, "time_limit": 4.0, "tables": [{
        "name": "smoke", "title": "Smoke test", "planners": ["goal", "dwa"], "worlds": ["corridor", "plaza"],
        "agents": [4], "reference": "dwa"}]},
    "smoke-one": {"episodes": 1, "time_limit": 2.0, "tables": [{
        "name": "smoke_one", "title": "One cell", "planners": ["goal"], "worlds": ["corridor"], "agents": [2],
        "reference": "goal"}]},
}
SUITES = {"paper": {"tables": [t for name in ("table1", "agents45", "drl-vo", "guidance", "selector")
                               for t in SUITES[name]["tables"]]}, **SUITES}
"""named suites; "paper" is every table of the paper (its cells shared between tables run once)"""

_TABLE_KEYS = ("name", "title", "planners", "worlds", "agents", "crowd", "settings", "reference", "episodes", "seed",
               "time_limit")
_TOP_KEYS = ("tables",) + _TABLE_KEYS


# ------------------------------------------------------------------------------------------------ the sweep
@dataclasses.dataclass(frozen=True)
class Cell:
    """One (planner, settings, world, agents, crowd) run of a table."""

    label: str
    """the planner as the tables name it: its name, with its settings in brackets"""
    planner: str
    config: dict
    world: str
    agents: int | None
    crowd: str
    episodes: int
    seed: int
    time_limit: float | None

    @property
    def folder(self) -> str:
        """cells/LABEL/WORLD[_aN][_CROWD][_sSEED][_tLIMIT] (the parts at their defaults are left out)."""
        name = self.world
        name += "" if self.agents is None else f"_a{self.agents}"
        name += "" if self.crowd == "pedsim" else f"_{self.crowd}"
        name += "" if self.seed == DEFAULT_SEED else f"_s{self.seed}"
        name += "" if self.time_limit is None else f"_t{self.time_limit:g}"
        return f"cells/{_slug(self.label)}/{_slug(name)}"

    def spec(self, scenario_dir: str | None) -> RunSpec:
        return RunSpec(planner=self.planner, planner_config=dict(self.config), scenario=self.world,
                       scenario_dir=scenario_dir, agents=self.agents, start=None, goal=None,
                       time_limit=self.time_limit, seed=self.seed, crowd=self.crowd)

    @property
    def row_key(self) -> tuple:
        """The table row group: world, agents and crowd (the McNemar pairs within it)."""
        return self.world, self.agents, self.crowd


@dataclasses.dataclass
class Table:
    name: str
    title: str
    reference: str
    cells: list[Cell]
    notes: list[str]


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=,+-]+", "_", text).strip("_") or "_"


def _frozen(value):
    """JSON/YAML values as planner_config takes them: lists become tuples (tuple fields), recursively."""
    if isinstance(value, list):
        return tuple(_frozen(v) for v in value)
    if isinstance(value, dict):
        return {k: _frozen(v) for k, v in value.items()}
    return value


def _label(planner: str, config: dict) -> str:
    if not config:
        return planner
    return f"{planner}[{','.join(f'{k}={v}' for k, v in config.items())}]"


def load_sweep(path: str) -> dict:
    """The sweep file `path` (.json, or .yaml/.yml with PyYAML) as a dict; DataError naming the file otherwise."""
    file = Path(path)
    try:
        text = file.read_text()
    except OSError as e:
        raise DataError(f"sweep file {path}: cannot read it ({e.strerror or e})") from None
    if file.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise ConfigError(f"sweep file {path}: YAML needs PyYAML (pip install pyyaml; it comes with "
                              "'crowdfm[ray]'), or write the sweep as JSON") from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise DataError(f"sweep file {path}: not valid YAML ({str(e).splitlines()[0]})") from None
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise DataError(f"sweep file {path}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise DataError(f"sweep file {path} must hold a mapping (keys {', '.join(_TOP_KEYS)}), got {type(data).__name__}")
    return data


def unavailable(planner: str, config: dict) -> str | None:
    """Why `planner` cannot run with these config overrides (a planner class's `unavailable()`, e.g. drl-vo
    before the package ships a policy, unless the overrides name a `checkpoint`), or None."""
    from crowdfm.planning.base import planner_factory

    check = getattr(planner_factory(planner), "unavailable", None)
    return None if check is None or "checkpoint" in config else check()


def resolve(sweep: dict, where: str = "sweep", episodes: int | None = None, seed: int | None = None,
            time_limit: float | None = None) -> list[Table]:
    """The tables of a sweep dict (a suite's or a file's), every cell spelled out; ConfigError naming the key.
    `episodes`, `seed`, `time_limit`: overrides of every table's (None: the sweep's)."""
    from crowdfm.planning.base import available_planners

    unknown = sorted(set(sweep) - set(_TOP_KEYS))
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r} (keys: {', '.join(_TOP_KEYS)})")
    tables_in = sweep.get("tables", [{k: v for k, v in sweep.items()}])
    if not isinstance(tables_in, list) or not tables_in:
        raise ConfigError(f"{where}: tables must be a non-empty list, got {tables_in!r}")
    top = {k: v for k, v in sweep.items() if k != "tables"}
    registered = available_planners()
    tables, names = [], set()
    for n, raw in enumerate(tables_in):
        at = f"{where}: tables[{n}]"
        if not isinstance(raw, dict):
            raise ConfigError(f"{at} must be a mapping, got {raw!r}")
        bad = sorted(set(raw) - set(_TABLE_KEYS))
        if bad:
            raise ConfigError(f"{at}: unknown key {bad[0]!r} (keys: {', '.join(_TABLE_KEYS)})")
        t = {**top, **raw}
        name = t.get("name", "sweep" if len(tables_in) == 1 else f"table{n}")
        if not (isinstance(name, str) and re.fullmatch(r"[A-Za-z0-9._-]+", name)):
            raise ConfigError(f"{at}: name must be letters, digits, '.', '_' or '-', got {name!r}")
        if name in names:
            raise ConfigError(f"{at}: name {name!r} is used by another table")
        names.add(name)
        n_episodes = episodes if episodes is not None else t.get("episodes", DEFAULT_EPISODES)
        first_seed = seed if seed is not None else t.get("seed", DEFAULT_SEED)
        limit = time_limit if time_limit is not None else t.get("time_limit")
        for key, value, ok in (("episodes", n_episodes, isinstance(n_episodes, int) and not isinstance(n_episodes, bool) and n_episodes >= 1),
                               ("seed", first_seed, isinstance(first_seed, int) and not isinstance(first_seed, bool) and first_seed >= 0),
                               ("time_limit", limit, limit is None or (isinstance(limit, (int, float)) and not isinstance(limit, bool) and limit > 0))):
            if not ok:
                raise ConfigError(f"{at}: {key} must be {'a positive number or null' if key == 'time_limit' else 'an integer >= ' + ('1' if key == 'episodes' else '0')}, got {value!r}")
        worlds = _list(t.get("worlds"), f"{at}: worlds", str)
        agents = _list(t.get("agents", [None]), f"{at}: agents", (int, type(None)))
        if any(a is not None and (isinstance(a, bool) or a < 0) for a in agents):
            raise ConfigError(f"{at}: agents must be integers >= 0 or null, got {agents!r}")
        crowds = _list(t.get("crowd", ["pedsim"]), f"{at}: crowd", str)
        for c in crowds:
            if c not in CROWD_MODELS:
                raise ConfigError(f"{at}: crowd must be among {', '.join(CROWD_MODELS)}, got {c!r}")
        settings = _list(t.get("settings", [{}]), f"{at}: settings", dict)
        notes: list[str] = []
        planners = t.get("planners")
        if planners == "all":
            planners = list(registered)
        entries = _list(planners, f"{at}: planners", (str, dict))
        rows = []
        for entry in entries:
            if isinstance(entry, str):
                entry = {"planner": entry}
            extra = sorted(set(entry) - {"planner", "label", "config"})
            if extra or not isinstance(entry.get("planner"), str):
                raise ConfigError(f"{at}: a planner entry is a name or {{planner, label, config}}, got {entry!r}")
            if entry["planner"] not in registered:
                notes.append(f"{entry['planner']}: not a registered planner in this crowdfm; skipped "
                             f"(registered: {', '.join(registered)})")
                continue
            reason = unavailable(entry["planner"], entry.get("config") or {})
            if reason:
                notes.append(f"{entry['planner']}: {reason}; skipped")
                continue
            for s in settings:
                config = {**_frozen(entry.get("config") or {}), **_frozen(s)}
                label = entry.get("label") or _label(entry["planner"], config)
                if entry.get("label") and len(settings) > 1:
                    label = _label(entry["label"], _frozen(s))
                rows.append((label, entry["planner"], config))
        cells = [Cell(label, planner, config, w, a, c, n_episodes, first_seed, limit)
                 for w in worlds for a in agents for c in crowds for label, planner, config in rows]
        reference = t.get("reference", "crowdfm")
        if not isinstance(reference, str):
            raise ConfigError(f"{at}: reference must be a planner label, got {reference!r}")
        title = t.get("title", name)
        tables.append(Table(name, str(title), reference, cells, notes))
    _check_folders(tables, where)
    return tables


def _list(value, where: str, types) -> list:
    if not isinstance(value, list) or not value or not all(isinstance(v, types) for v in value):
        kinds = " or ".join(t.__name__ for t in (types if isinstance(types, tuple) else (types,)))
        raise ConfigError(f"{where} must be a non-empty list of {kinds}, got {value!r}")
    return value


def _check_folders(tables: list[Table], where: str) -> None:
    """Two cells in one folder must be the same run (a label reused for other settings is refused)."""
    seen: dict[str, Cell] = {}
    for table in tables:
        for cell in table.cells:
            other = seen.setdefault(cell.folder, cell)
            if dataclasses.replace(other, episodes=cell.episodes) != cell:
                raise ConfigError(f"{where}: table {table.name!r}: label {cell.label!r} names two different "
                                  f"settings ({other.config} and {cell.config}); give them different labels")


def unique_cells(tables: list[Table]) -> dict[str, Cell]:
    """folder -> cell, each folder once, with the most episodes any table asks of it."""
    cells: dict[str, Cell] = {}
    for table in tables:
        for cell in table.cells:
            if cell.folder not in cells or cells[cell.folder].episodes < cell.episodes:
                cells[cell.folder] = cell
    return cells


# ------------------------------------------------------------------------------------------------ numbers
def _cell_stats(out: Path, cell: Cell) -> dict:
    """The table entries of one cell from its results.json (first cell.episodes episodes) alone, so that a cell
    whose traces were archived away (crowdfm.eval.archive) gives the same numbers. Planning time: the median over
    the episodes of each episode's median and of each episode's 99th percentile."""
    path = out / cell.folder / "results.json"
    if not path.exists():
        return {"episodes": 0}
    results = json.loads(path.read_text())
    rows = [e for e in results["episodes"] if e["episode"] < cell.episodes]
    from crowdfm.eval.metrics import summarize

    s = summarize(rows)
    wins = [e for e in rows if e["outcome"] == "success"]
    med = [e["plan_ms_median"] for e in rows if e.get("plan_ms_median") is not None]
    p99 = [e["plan_ms_p99"] for e in rows if e.get("plan_ms_p99") is not None]
    ms_median = float(np.median(med)) if med else None
    ms_p99 = float(np.median(p99)) if p99 else None
    return {
        **{k: s[k] for k in ("episodes", "success_rate", "success_ci95", "collision_rate", "timeout_rate",
                             "path_length", "time", "mean_speed")},
        "successes": len(wins),
        "jerk": mean_or_none(e["jerk"] for e in wins),
        "min_ped_distance": mean_or_none(e["min_ped_distance"] for e in rows),
        "personal_space": mean_or_none(e["personal_space_violation"] for e in rows),
        "spl": mean_or_none(e["spl"] for e in rows),
        "plan_ms_median": ms_median,
        "plan_ms_p99": ms_p99,
        "collisions": s["collisions"],
        "success_by_seed": {int(e["seed"]): e["outcome"] == "success" for e in rows},
        "times_to_goal": [e["time"] for e in wins],
        "agents_placed": results.get("agents"),
        "tiers": _tier_totals(rows),
    }


def _tier_totals(rows: list[dict]) -> dict | None:
    """{tier: planning cycles it decided} summed over the episodes (their "tiers"); None when none has any."""
    total: dict[str, int] = {}
    for e in rows:
        for tier, n in (e.get("tiers") or {}).items():
            total[tier] = total.get(tier, 0) + int(n)
    return total or None


def table_numbers(out: Path, table: Table, all_cells: dict[str, Cell]) -> dict:
    """The rows of a table (one per cell, in world-group order) with McNemar against the reference."""
    stats = {cell.folder: _cell_stats(out, cell) for cell in table.cells}
    rows = []
    for cell in table.cells:
        st = stats[cell.folder]
        ref = next((c for c in table.cells if c.label == table.reference and c.row_key == cell.row_key), None)
        if ref is None:  # the reference may be in another table of the bench
            ref = next((c for c in all_cells.values() if c.label == table.reference and c.row_key == cell.row_key
                        and c.seed == cell.seed and c.time_limit == cell.time_limit), None)
        mcnemar = None
        if ref is not None and ref.folder != cell.folder and st["episodes"]:
            ref_stats = stats.get(ref.folder) or _cell_stats(out, ref)
            if ref_stats["episodes"]:
                mcnemar = paired_mcnemar(st["success_by_seed"], ref_stats["success_by_seed"])
        rows.append({"label": cell.label, "planner": cell.planner, "config": cell.config, "world": cell.world,
                     "agents": cell.agents, "crowd": cell.crowd, "folder": cell.folder, **st,
                     "mcnemar_vs_reference": mcnemar})
    for r in rows:
        r.pop("success_by_seed", None)
    return {"name": table.name, "title": table.title, "reference": table.reference, "notes": table.notes,
            "rows": rows}


# ------------------------------------------------------------------------------------------------ writing
def _f(x, spec=".2f") -> str:
    return "-" if x is None else format(x, spec)


def _group(row: dict) -> str:
    name = row["world"]
    if row["agents"] is not None:
        name += f" ({row['agents']} ped.)"
    if row["crowd"] != "pedsim":
        name += f" [{row['crowd']} crowd]"
    return name


def _p(m: dict | None) -> str:
    if m is None:
        return "-"
    return f"{m['only_a']}:{m['only_b']}, p={m['p']:.2g}"


MAIN_COLUMNS = ["world", "planner", "n", "success [95% CI]", "coll.", "timeout", "path m", "time s", "speed m/s",
                "min dist m", "PSI %", "jerk m/s3", "SPL", "plan ms med/p99"]
CAUSE_COLUMNS = ["world", "planner", "ped. coll.", "wall coll.", "ped. into standing robot", "ped.-dominated",
                 "robot-dominated", "robot speed at contact m/s (median)", "robot share (mean)"]


TIER_ORDER = ["margin", "free", "evade-candidate", "evade-escape", "evade-stop", "evade", "rank"]
"""the order of the selection tiers' columns (`CostFunction.select`; others follow in name order)"""


def _main_cells(r: dict) -> list[str]:
    ci = r.get("success_ci95") or [0.0, 1.0]
    return [_group(r), r["label"], str(r["episodes"]),
            f"{_f(r.get('success_rate'))} [{ci[0]:.2f}, {ci[1]:.2f}]", _f(r.get("collision_rate")),
            _f(r.get("timeout_rate")), _f(r.get("path_length"), ".1f"), _f(r.get("time"), ".1f"),
            _f(r.get("mean_speed")), _f(r.get("min_ped_distance")),
            _f(None if r.get("personal_space") is None else 100 * r["personal_space"], ".1f"),
            _f(r.get("jerk"), ".2f"), _f(r.get("spl")),
            f"{_f(r.get('plan_ms_median'), '.1f')} / {_f(r.get('plan_ms_p99'), '.1f')}"]


def _cause_cells(r: dict) -> list[str]:
    c = r.get("collisions") or {}
    return [_group(r), r["label"], str(c.get("pedestrian", "-")), str(c.get("wall", "-")),
            str(c.get("standing_robot", "-")), str(c.get("ped_dominated", "-")), str(c.get("robot_dominated", "-")),
            _f(c.get("robot_speed_median")), _f(c.get("robot_share_mean"))]


def markdown(numbers: dict, provenance: str) -> str:
    ref = numbers["reference"]
    head = MAIN_COLUMNS + [f"vs {ref} (only:only, McNemar p)"]
    lines = [f"### {numbers['title']}", "", provenance, "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in numbers["rows"]:
        lines.append("| " + " | ".join(_main_cells(r) + [_p(r["mcnemar_vs_reference"])]) + " |")
    lines += ["", "Collisions by cause (pedestrian contacts: a party dominates with >= 70 % of the closing speed; "
              "standing: robot < 0.1 m/s):", "", "| " + " | ".join(CAUSE_COLUMNS) + " |", "|" + "---|" * len(CAUSE_COLUMNS)]
    for r in numbers["rows"]:
        lines.append("| " + " | ".join(_cause_cells(r)) + " |")
    tiered = [r for r in numbers["rows"] if r.get("tiers")]
    if tiered:
        names = sorted({t for r in tiered for t in r["tiers"]}, key=lambda t: (TIER_ORDER + [t]).index(t))
        head = ["world", "planner"] + [f"{t} %" for t in names]
        lines += ["", "Which selection tier decided the planning cycles (share of all cycles; evade split by the option "
                  "taken):", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in tiered:
            n = sum(r["tiers"].values())
            lines.append("| " + " | ".join([_group(r), r["label"]] + [
                _f(100 * r["tiers"].get(t, 0) / n, ".1f") for t in names]) + " |")
    for note in numbers["notes"]:
        lines += ["", f"Note: {note}"]
    return "\n".join(lines) + "\n"


def _tex(text: str) -> str:
    return (str(text).replace("\\", r"\textbackslash{}").replace("_", r"\_").replace("%", r"\%")
            .replace("&", r"\&").replace("#", r"\#"))


def latex(numbers: dict, provenance: str) -> str:
    """Two booktabs tables (the paper's layout: a header row per world, planners below, the best success in
    bold), for \\usepackage{booktabs}."""
    rows = numbers["rows"]
    ref = numbers["reference"]
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(_group(r), []).append(r)
    out = [f"% {provenance}", r"\begin{table*}[t]", r"\centering", r"\small",
           rf"\caption{{{_tex(numbers['title'])}. Success with Wilson 95\% interval; path, time, speed and jerk over "
           rf"successful episodes; McNemar: exact two-sided test against {_tex(ref)} on the same seeds.}}",
           rf"\label{{tab:{numbers['name']}}}",
           r"\begin{tabular}{lrrrrrrrrrrrl}", r"\toprule",
           r"Method & Success $\uparrow$ & 95\% CI & Coll. $\downarrow$ & Timeout $\downarrow$ & Path (m) & "
           r"Time (s) & Speed (m/s) & Min. dist. (m) & PSI (\%) & Jerk & SPL $\uparrow$ & Plan (ms) med/p99 \\"]
    for name, members in groups.items():
        best = max((m.get("success_rate") or 0.0) for m in members)
        out += [r"\midrule", rf"\multicolumn{{13}}{{l}}{{\textit{{{_tex(name)}}}}} \\"]
        for r in members:
            c = _main_cells(r)
            success = c[3].split(" ")[0]
            if r.get("success_rate") is not None and r["success_rate"] == best > 0:
                success = rf"\textbf{{{success}}}"
            ci = c[3][len(c[3].split(" ")[0]) + 1:]
            p = r["mcnemar_vs_reference"]
            method = _tex(r["label"]) + (rf"$^{{p={p['p']:.2g}}}$" if p else "")
            out.append(" & ".join([method, success, ci] + c[4:13] + [c[13].replace(" / ", "/")]) + r" \\")
    out += [r"\bottomrule", r"\end{tabular}", r"\end{table*}", "",
            r"\begin{table}[t]", r"\centering", r"\small",
            rf"\caption{{{_tex(numbers['title'])}: collisions by cause.}}", rf"\label{{tab:{numbers['name']}_causes}}",
            r"\begin{tabular}{lrrrrrrr}", r"\toprule",
            r"Method & Ped. & Wall & Standing robot & Ped.-dom. & Robot-dom. & $v_\mathrm{robot}$ (m/s) & Robot share \\"]
    for name, members in groups.items():
        out += [r"\midrule", rf"\multicolumn{{8}}{{l}}{{\textit{{{_tex(name)}}}}} \\"]
        for r in members:
            out.append(" & ".join([_tex(r["label"])] + _cause_cells(r)[2:]) + r" \\")
    out += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(out) + "\n"


def plots(numbers: dict, folder: Path) -> list[Path]:
    """NAME_success.png (bars with Wilson intervals) and NAME_time.png (time-to-goal box plots), per world."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = numbers["rows"]
    groups = list(dict.fromkeys(_group(r) for r in rows))
    labels = list(dict.fromkeys(r["label"] for r in rows))
    by = {(_group(r), r["label"]): r for r in rows}
    folder.mkdir(parents=True, exist_ok=True)
    width = 0.8 / max(1, len(labels))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(groups) * max(1, len(labels)) * 0.5), 4.0))
    for j, label in enumerate(labels):
        xs, ys, lo, hi = [], [], [], []
        for g, group in enumerate(groups):
            r = by.get((group, label))
            if r is None or not r["episodes"]:
                continue
            xs.append(g + (j - (len(labels) - 1) / 2) * width)
            ys.append(r["success_rate"])
            lo.append(r["success_rate"] - r["success_ci95"][0])
            hi.append(r["success_ci95"][1] - r["success_rate"])
        ax.bar(xs, ys, width, yerr=[lo, hi], capsize=2, label=label)
    ax.set_xticks(range(len(groups)), groups)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success (Wilson 95 % interval)")
    ax.set_title(numbers["title"], fontsize=9)
    ax.legend(fontsize=7, ncol=min(len(labels), 5))
    fig.tight_layout()
    success = folder / f"{numbers['name']}_success.png"
    fig.savefig(success, dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, len(groups), figsize=(max(4.0, 3.5 * len(groups)), 3.6), squeeze=False)
    for ax, group in zip(axes[0], groups):
        data = [by[(group, label)].get("times_to_goal", []) if (group, label) in by else [] for label in labels]
        ax.boxplot([d if d else [np.nan] for d in data], showfliers=True)
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=60, fontsize=7)
        ax.set_title(group, fontsize=9)
        ax.set_ylabel("time to goal, s (successes)")
    fig.tight_layout()
    times = folder / f"{numbers['name']}_time.png"
    fig.savefig(times, dpi=120)
    plt.close(fig)
    return [success, times]


# ------------------------------------------------------------------------------------------------ provenance
def _provenance_line(command: str, m: dict) -> str:
    load = " ".join(str(x) for x in m["load_average"]) if m.get("load_average") else "-"
    cpu = f" ({m['cpu_model']})" if m.get("cpu_model") else ""
    return (f"Made by `{command}` on {m['platform']}, Python {m['python']}, {m['cpu_count']} CPUs{cpu}, load average "
            f"{load} at the start (crowdfm {m.get('crowdfm_commit') or 'unknown commit'}, {m['time']}).")


def recorded_tables(record: dict, where: str) -> list[Table]:
    """The tables of a bench.json (`record`) as its run resolved them ("resolved": every cell spelled out, with
    the command line's overrides); DataError naming `where` when it has none."""
    try:
        return [Table(t["name"], t["title"], t["reference"],
                      [Cell(**{**{k: v for k, v in c.items() if k != "folder"}, "config": _frozen(c["config"])})
                       for c in t["cells"]], list(t["notes"]))
                for t in record["resolved"]["tables"]]
    except (KeyError, TypeError) as e:
        raise DataError(f"{where} holds no resolved tables ({type(e).__name__}: {e})") from None


def write_tables(out: Path, tables: list[Table], command: str, m: dict) -> str:
    """tables.md, tables/NAME.{md,tex,json} and plots/; returns the Markdown of all tables."""
    provenance = _provenance_line(command, m)
    cells = unique_cells(tables)
    parts = []
    for table in tables:
        numbers = table_numbers(out, table, cells)
        numbers["command"], numbers["machine"] = command, m
        md = markdown(numbers, provenance)
        parts.append(md)
        write_json_atomic(out / "tables" / f"{table.name}.json", numbers, indent=1)
        (out / "tables" / f"{table.name}.md").write_text(md)
        (out / "tables" / f"{table.name}.tex").write_text(latex(numbers, provenance))
        plots(numbers, out / "plots")
    text = "\n".join(parts)
    (out / "tables.md").write_text(text)
    return text


# ------------------------------------------------------------------------------------------------ the command
def _command(suite, sweep, out, episodes, seed, time_limit, scenario_dir, workers, ray, torch_threads, tables_only) -> str:
    args = ["crowdfm", "bench"]
    args += ["--suite", suite] if suite else []
    args += ["--sweep", sweep] if sweep else []
    args += ["--out", out]
    for flag, value, default in (("--episodes", episodes, None), ("--seed", seed, None), ("--time-limit", time_limit, None),
                                 ("--scenario-dir", scenario_dir, None), ("--workers", workers, 1), ("--ray", ray, None),
                                 ("--torch-threads", torch_threads, DEFAULT_TORCH_THREADS)):
        if value != default:
            args += [flag, str(value)]
    if tables_only:
        args.append("--tables-only")
    return shlex.join(args)


def bench(
    *,
    out: str,
    suite: str | None = None,
    sweep: str | None = None,
    episodes: int | None = None,
    seed: int | None = None,
    time_limit: float | None = None,
    scenario_dir: str | None = None,
    workers: int = 1,
    ray: str | None = None,
    torch_threads: int = DEFAULT_TORCH_THREADS,
    tables_only: bool = False,
) -> int:
    """Run a benchmark suite or sweep (resumable) and write its tables (Markdown, LaTeX, JSON) and plots.

    Args:
        out: output folder: every run under OUT/cells, the tables in OUT/tables.md and OUT/tables/, plots in
            OUT/plots, the command and machine in OUT/bench.json. Run again to resume.
        suite: a named suite: paper (all of the paper's tables), table1, agents45, drl-vo, guidance, selector;
            smoke and smoke-one are seconds-long checks.
        sweep: a sweep file instead (JSON, or YAML with PyYAML): planners x worlds x agents x crowd x settings
            (see crowdfm.eval.bench). Without --suite and --sweep, OUT's recorded sweep is resumed.
        episodes: episodes per cell (default: the sweep's, 100).
        seed: first episode seed of every cell (default: the sweep's, 1000); every planner runs the same seeds.
        time_limit: episode time limit in seconds (default: the sweep's, else the world's 150 s).
        scenario_dir: folder searched for named worlds (default: the package's and the shared scenarios).
        workers: parallel worker processes; with --ray local, the CPUs of the local Ray instance (all when 1).
        ray: run the episodes as Ray tasks: "local" or a Ray cluster address (needs 'crowdfm[ray]').
        torch_threads: torch threads of each planning process.
        tables_only: do not run anything: write the tables from the episodes there are.
    """
    if suite is not None and sweep is not None:
        raise ConfigError(f"give --suite or --sweep, not both (got suite={suite!r}, sweep={sweep!r})")
    if not (isinstance(workers, int) and workers >= 1):
        raise ConfigError(f"workers must be >= 1, got {workers}")
    check_threads(torch_threads)
    check_ray_option(ray)
    out_dir = Path(out)
    record_path = out_dir / "bench.json"
    record = {}
    if record_path.exists():
        try:
            record = json.loads(record_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DataError(f"{record_path} is unreadable ({e}); delete it or use another --out") from None
    if suite is not None:
        if suite not in SUITES:
            raise ConfigError(f"unknown suite {suite!r}; suites: {', '.join(SUITES)}")
        definition, where = SUITES[suite], f"suite {suite}"
    elif sweep is not None:
        definition, where = load_sweep(sweep), f"sweep file {sweep}"
    elif "sweep" in record:
        definition, where = record["sweep"], f"{record_path}"
    else:
        raise ConfigError(f"give --suite (one of {', '.join(SUITES)}) or --sweep FILE; {out} holds no bench.json to resume")
    tables = resolve(definition, where, episodes=episodes, seed=seed, time_limit=time_limit)
    cells = unique_cells(tables)
    command = _command(suite, sweep, out, episodes, seed, time_limit, scenario_dir, workers, ray, torch_threads,
                       tables_only)
    m = machine()
    out_dir = ensure_output_dir(out, "out")
    for table in tables:
        for note in table.notes:
            print(f"crowdfm bench: {table.name}: {note}", file=sys.stderr)
    resolved = {"tables": [{"name": t.name, "title": t.title, "reference": t.reference, "notes": t.notes,
                            "cells": [dataclasses.asdict(c) | {"folder": c.folder} for c in t.cells]} for t in tables]}
    invocation = {"command": command, "argv": sys.argv, "machine": m, "tables_only": tables_only}
    previous = [i for i in record.get("invocations", []) if not i.get("tables_only")]
    if tables_only and previous:  # the tables say the command that ran the episodes, and where
        command, m = previous[-1]["command"], previous[-1]["machine"]
    record = {"sweep": definition if "tables" in definition else {"tables": [definition]}, "resolved": resolved,
              "command": command, "machine": m, "invocations": record.get("invocations", []) + [invocation]}
    write_json_atomic(record_path, json.loads(json.dumps(record, default=list)), indent=1)
    if not tables_only:
        folders = [prepare_run(c.spec(scenario_dir), str(out_dir / c.folder), c.episodes) for c in cells.values()]
        total = sum(f.episodes for f in folders)
        todo = sum(len(f.todo) for f in folders)
        with tqdm(total=total, initial=total - todo, desc=f"bench {len(folders)} cells", unit="ep") as bar:
            with make_executor(workers, ray, torch_threads, jobs=todo, preload=PRELOAD) as executor:
                execute(folders, executor, bar)
        invocation["finished"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        invocation["load_average_end"] = load_average()
        write_json_atomic(record_path, json.loads(json.dumps(record, default=list)), indent=1)
    print(write_tables(out_dir, tables, command, m))
    return 0
