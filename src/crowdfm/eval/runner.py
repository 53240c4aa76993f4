"""`crowdfm run`: closed-loop episodes of one planner in one world, in parallel and resumable.

One control step (0.1 s) is one planning cycle: observation -> planner.plan -> controller -> world.step.
Episode i runs with seed S + i, so every planner meets the same crowd. The output folder:

    DIR/run.json                     the run's configuration; resuming with a different one is refused
    DIR/traces/episode_XXXX.npz      per episode, every substep (crowdfm.eval.trace)
    DIR/episodes/episode_XXXX.json   per episode, its results; written after the trace, both atomically
    DIR/results.json                 all finished episodes and the summary, rebuilt after each episode
    DIR/renders/episode_XXXX.gif     with --render, and DIR/paths.png (all episodes' robot paths)
    DIR/traces/archived.json         only in a copy made by `crowdfm archive` (crowdfm.eval.archive): the
                                     episodes whose traces it left out, with the SHA-256 of trace and results file

An episode whose results file parses and whose trace loads is not run again, so a killed run loses at most the
episodes in progress; a damaged one is run again after a one-line warning, and temporary files of killed
writers are deleted when the run resumes. An archived episode (listed in traces/archived.json, its trace gone)
is done too, once its results file is the one archived (its SHA-256; else a DataError, nothing is deleted);
what needs its trace (--render) says that it was archived away. Each planning process runs torch at `torch_threads` threads
(crowdfm.threads).

The loop is `prepare_run` (check, create or resume a folder, list its episodes to do) and `execute` (run the
episodes of one or more folders on a `crowdfm.parallel.Executor`: this process, a process pool or Ray); the
episode job itself (`run_episode`) writes the files, so every executor leaves the same files. `crowdfm bench`
(crowdfm.eval.bench) runs many folders through one `execute`.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import sys
import time
import types
import typing
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from crowdfm.errors import CheckpointError, ConfigError, DataError
from crowdfm.eval.metrics import episode_metrics, summarize
from crowdfm.eval.trace import Trace
from crowdfm.io import ensure_output_dir, file_sha256, remove_stale_temporaries, write_json_atomic
from crowdfm.parallel import Executor, make_executor
from crowdfm.planning.base import Plan, Planner, make_planner, planner_factory
from crowdfm.planning.controller import Controller
from crowdfm.sim.scenario import SINK
from crowdfm.threads import DEFAULT_TORCH_THREADS, check_threads
from crowdfm.trajectory import DEFAULT_BASIS, BernsteinBasis

MAX_CANDIDATES = 16
"""candidate trajectories kept per planning cycle in the trace (evenly spaced over the planner's order)"""
CROWD_MODELS = ("pedsim", "body")
"""how pedestrians react to the robot (CrowdConfig.robot_interaction): "pedsim", PEDSIM's social-force neighbour
(the paper's track), or "body", a crowd that sees the robot as a body (a separate benchmark track)"""
PRELOAD = ("crowdfm.eval.runner", "crowdfm.sim.world")
"""modules the process pool's forkserver imports once, before it forks the workers"""


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """Everything a worker process needs to build its own world and planner (picklable)."""

    planner: str
    """registered planner name"""
    planner_config: dict
    """keyword overrides for make_planner"""
    scenario: str
    """world name or scenario XML path"""
    scenario_dir: str | None
    """folder searched for named worlds (None: the default search path)"""
    agents: int | None
    """number of pedestrians at the start (None: the scenario's own); sources add more during an episode"""
    start: tuple[float, float] | Literal["auto"] | None
    """robot start override, world frame, or "auto" (picked from `seed`; None: the world's, else auto)"""
    goal: tuple[float, float] | Literal["auto"] | None
    """robot goal override, world frame, or "auto" (as `start`)"""
    time_limit: float | None
    """episode time limit, s (None: WorldConfig's default)"""
    seed: int
    """seed of episode 0; episode i uses seed + i"""
    crowd: str = "pedsim"
    """crowd model, one of CROWD_MODELS (CrowdConfig.robot_interaction)"""
    spawn_period: float | None = None
    """seconds between two spawns of the world's sources (None: the scenario's, 5 s unless its file says)"""

    def __post_init__(self):
        if self.crowd not in CROWD_MODELS:
            raise ConfigError(f"crowd must be one of {', '.join(CROWD_MODELS)}, got {self.crowd!r}")

    def world_config(self):
        """The WorldConfig of this run: the time limit and the crowd model (passed to CrowdConfig only when it is
        not the default "pedsim", so that this works with a simulator that has only the PEDSIM crowd), and the
        control period of a planner that has its own (a float class attribute `control_dt`; the simulation step
        stays WorldConfig's)."""
        from crowdfm.sim.crowd import CrowdConfig
        from crowdfm.sim.world import WorldConfig

        kwargs = {} if self.time_limit is None else {"time_limit": self.time_limit}
        period = getattr(planner_factory(self.planner), "control_dt", None)  # a planner's own rate (drl-vo: 20 Hz)
        if isinstance(period, float):
            base = WorldConfig()
            kwargs.update(control_dt=period, substeps=max(1, round(period / base.dt)))
        if self.crowd != "pedsim":
            if "robot_interaction" not in {f.name for f in dataclasses.fields(CrowdConfig)}:
                raise ConfigError(f"crowd {self.crowd!r} needs CrowdConfig.robot_interaction, which this simulator "
                                  "does not have yet (only the PEDSIM crowd, --crowd pedsim, is available)")
            kwargs["crowd"] = CrowdConfig(robot_interaction=self.crowd)
        return WorldConfig(**kwargs)

    def build_world(self):
        from crowdfm.sim.scenario import load_scenario
        from crowdfm.sim.world import World

        scenario = load_scenario(self.scenario, scenario_dir=self.scenario_dir, agents=self.agents,
                                 start=self.start, goal=self.goal, seed=self.seed, spawn_period=self.spawn_period)
        return World(scenario, self.world_config())

    def build_planner(self) -> Planner:
        return build_planner(self.planner, self.planner_config)


def build_planner(name: str, overrides: dict) -> Planner:
    """make_planner(name, ...) with `overrides`: a key the planner's constructor takes goes to it as is
    (config="fast"); any other key is a field of the planner's `config` dataclass, dotted for nested ones
    (steer.turn_time=0.3), replaced before the planner is built again. Every value is checked against the
    constructor parameter's or the field's type annotation first (`check_type`): ConfigError naming the key."""
    factory = planner_factory(name)  # the class, or the function make_planner calls (crowdfm's variants)
    try:
        planner = make_planner(name)
    except CheckpointError:  # not buildable with its defaults (a learned planner whose package ships no weights)
        if not overrides or not hasattr(factory, "config_type"):
            raise
        planner = None
    takes = {k for k, p in inspect.signature(factory).parameters.items()
             if p.kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)}
    direct = {k: v for k, v in overrides.items() if k in takes}
    fields_ = {k: v for k, v in overrides.items() if k not in takes}
    hints = _hints(factory.__init__ if isinstance(factory, type) else factory)
    for key, value in direct.items():
        # an unannotated parameter (SteeringPlanner's config=None, basis=None): the type of what the planner
        # built by default holds under that name, or None
        held = getattr(planner, key, None)
        tp = hints.get(key, Any if held is None else typing.Optional[type(held)])
        check_type(value, tp, f"planner_config {key}",
                   " (set the fields of the planner's config as FIELD=VALUE)" if key == "config" else "")
    if direct:
        planner = make_planner(name, **direct)
    if not fields_:
        return planner
    config = factory.config_type() if planner is None else getattr(planner, "config", None)
    return make_planner(name, **{**direct, "config": _replace_fields(config, fields_)})


def _hints(obj) -> dict:
    """The resolved type annotations of a function or class (empty when they cannot be resolved)."""
    try:
        return typing.get_type_hints(obj)
    except Exception:  # an annotation naming something the module does not import: leave it unchecked
        return {}


def _type_name(tp) -> str:
    """int, float, DWAConfig or None, one of 'cost', 'scorer', tuple[float, float], ..."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in args)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if tp is type(None) or tp is None:
        return "None"
    if origin is not None:
        return f"{getattr(origin, '__name__', origin)}[{', '.join('...' if a is Ellipsis else _type_name(a) for a in args)}]"
    return getattr(tp, "__name__", str(tp))


def check_type(value, tp, where: str, hint: str = "") -> None:
    """ConfigError naming `where`, the value and the expected type unless `value` fits the annotation `tp`
    (`hint` is appended to the message).

    Handled: int, float, bool, str, None, Optional/unions, Literal, tuple[...] and list[...], dataclasses and
    other classes (isinstance). A bool is not an int (True is not K = 1); an int is fine for a float."""
    if not _fits(value, tp):
        raise ConfigError(f"{where} must be {_type_name(tp)}, got {value!r} ({type(value).__name__}){hint}")


def _fits(value, tp) -> bool:
    if tp is Any or tp is inspect.Parameter.empty or isinstance(tp, (str, typing.TypeVar)):
        return True
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, a) for a in args)
    if origin is typing.Literal:
        return any(type(value) is type(a) and value == a for a in args)
    if tp is type(None) or tp is None:
        return value is None
    if tp is bool:
        return isinstance(value, (bool, np.bool_))
    if tp is int:
        return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if tp is float:
        return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    if origin in (tuple, list):
        if not isinstance(value, (tuple, list)):
            return False
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            return len(value) == len(args) and all(_fits(v, a) for v, a in zip(value, args))
        return all(_fits(v, args[0]) for v in value) if args else True
    if origin is not None:  # dict[...], Callable[...], ...: the container type only
        return isinstance(value, origin) if isinstance(origin, type) else True
    if isinstance(tp, type):
        return isinstance(value, tp)
    return True


def _replace_fields(config, overrides: dict, prefix: str = ""):
    """A copy of the dataclass `config` with overrides {"field": v, "nested.field": v} applied; `prefix` is the
    dotted path to `config` for error messages. Each value is checked against the field's type first."""
    if not dataclasses.is_dataclass(config):
        raise ConfigError(f"planner_config {sorted(overrides)} needs a planner config dataclass, got {config!r}")
    names = [f.name for f in dataclasses.fields(config)]
    hints = _hints(type(config))
    changes, nested = {}, {}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if head not in names:
            raise ConfigError(f"planner_config key {prefix + key!r}: {type(config).__name__} has no field {head!r} "
                              f"(fields: {', '.join(names)})")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            tp = hints.get(head, Any)
            nested_config = dataclasses.is_dataclass(tp) and not dataclasses.is_dataclass(value)
            check_type(value, tp, f"planner_config {prefix}{head}",
                       f" (set its fields as {prefix}{head}.FIELD=VALUE)" if nested_config else "")
            changes[head] = value
    for head, sub in nested.items():
        if head in changes:
            raise ConfigError(f"planner_config sets both {prefix}{head} and fields of it ({sorted(sub)})")
        changes[head] = _replace_fields(getattr(config, head), sub, f"{prefix}{head}.")
    return dataclasses.replace(config, **changes)


def parse_overrides(items: tuple[str, ...]) -> dict:
    """KEY=VALUE strings -> {KEY: value}; values are Python literals (64, 0.5, True, 'x'), the shell's spellings
    true / false / null / none in any case (bool, None), or else plain strings."""
    words = {"true": True, "false": False, "null": None, "none": None}
    out = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not all(part.isidentifier() for part in key.split(".")):
            raise ConfigError(f"planner_config entries must be KEY=VALUE, got {item!r}")
        word = text.strip().lower()
        if word in words:
            out[key] = words[word]
            continue
        try:
            out[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            out[key] = text
    return out


# one episode ------------------------------------------------------------------------------------------
@lru_cache(maxsize=8)
def _basis(order: int, num_samples: int) -> BernsteinBasis:
    return BernsteinBasis(order=order, horizon=DEFAULT_BASIS.horizon, num_samples=num_samples)


def _to_world(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Ego-frame points (..., 2) -> world frame, for the robot pose (3,)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return points @ np.array([[c, s], [-s, c]]) + pose[:2]


def plan_tier(plan: Plan) -> str:
    """The trace's record of which selection rule chose `plan` (`Trace.plan_tier`): info["tier"], "evade" with the
    option it took; "" when the planner reports no tier."""
    info = plan.info if isinstance(getattr(plan, "info", None), dict) else {}
    tier = str(info.get("tier", ""))
    return f"{tier}-{info['option']}" if tier == "evade" and "option" in info else tier


class PlanLog:
    """Per control step: time, chosen waypoints and up to MAX_CANDIDATES candidates (world frame), safe, ms."""

    def __init__(self):
        self.rows: list[tuple[float, np.ndarray, np.ndarray, bool, float, str]] = []

    def add(self, t: float, pose: np.ndarray, plan: Plan, ms: float) -> None:
        waypoints = np.asarray(plan.waypoints, np.float64)  # (N, 2) ego
        cands = np.zeros((0, len(waypoints), 2))
        if plan.candidates is not None and len(plan.candidates):
            coeffs = np.asarray(plan.candidates, np.float64)  # (K, 2, n+1)
            if len(coeffs) > MAX_CANDIDATES:
                coeffs = coeffs[np.linspace(0, len(coeffs) - 1, MAX_CANDIDATES).round().astype(int)]
            cands = _basis(coeffs.shape[-1] - 1, len(waypoints)).positions(coeffs)  # (K', N, 2)
        self.rows.append((t, _to_world(pose, waypoints), _to_world(pose, cands), bool(plan.safe), ms, plan_tier(plan)))

    def arrays(self) -> dict[str, np.ndarray]:
        """The plan_* fields of a Trace; candidates padded to the most any cycle had, with a mask."""
        n = len(self.rows[0][1]) if self.rows else 0
        k = max((len(r[2]) for r in self.rows), default=0)
        cands = np.zeros((len(self.rows), k, n, 2))  # (C, K, N, 2)
        mask = np.zeros((len(self.rows), k), bool)  # (C, K)
        for i, row in enumerate(self.rows):
            cands[i, : len(row[2])] = row[2]
            mask[i, : len(row[2])] = True
        return {
            "plan_t": np.array([r[0] for r in self.rows]),
            "plan_waypoints": np.array([r[1] for r in self.rows]).reshape(len(self.rows), n, 2),
            "plan_candidates": cands,
            "plan_candidates_mask": mask,
            "plan_safe": np.array([r[3] for r in self.rows], bool),
            "plan_ms": np.array([r[4] for r in self.rows]),
            "plan_tier": np.array([r[5] for r in self.rows], np.str_),
        }


def simulate_episode(world, planner: Planner, seed: int) -> Trace:
    """Run one closed-loop episode from world.reset(seed) to its outcome; the trace of it."""
    robot = world.config.robot
    controller = Controller(robot=robot)
    obs = world.reset(seed)
    planner.reset()
    global_path = np.array(world.global_path, np.float64)  # (L, 2) at t = 0; the world may re-plan later
    log = PlanLog()
    outcome = None
    sense = getattr(planner, "sense", None)  # a planner that reads the raw sensors (crowdfm.sensors)
    while outcome is None:
        pose, t = world.robot.pose.copy(), world.time
        t0 = time.perf_counter()
        if sense is not None:
            sense(world.raw_sensors())
        plan = planner.plan(obs)
        log.add(t, pose, plan, (time.perf_counter() - t0) * 1e3)
        obs, outcome = world.step(*controller.command(plan))
    return Trace.from_frames(
        world.frames,
        walls=world.scenario.walls,
        goal=world.scenario.goal,
        robot_radius=robot.radius,
        ped_collision_distance=world.config.ped_collision_distance,
        goal_radius=world.config.goal_radius,
        time_limit=world.config.time_limit,
        outcome=outcome,
        shortest_path_length=float(np.sum(np.linalg.norm(np.diff(global_path, axis=0), axis=1))),
        global_path=global_path,
        **log.arrays(),
    )


# files -------------------------------------------------------------------------------------------------
def _name(index: int) -> str:
    return f"episode_{index:04d}"


def _write_json(path: Path, obj) -> None:
    """Write JSON atomically (crowdfm.io.write_json_atomic)."""
    write_json_atomic(path, obj, indent=1)


ARCHIVED = "archived.json"
"""DIR/traces/ARCHIVED: {"episodes": {"episode_XXXX": {"trace_sha256", "trace_bytes", "json_sha256"}}}, the
episodes whose traces `crowdfm archive` left out (written only by crowdfm.eval.archive)"""


def archived_traces(out: Path) -> dict[str, dict]:
    """The entries of DIR/traces/archived.json by episode name ({} in a folder that was not archived)."""
    path = out / "traces" / ARCHIVED
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"{path} is unreadable ({e}); it lists the episodes whose traces were archived away, "
                        "restore it from where the folder came from (e.g. git checkout)") from None
    episodes = data.get("episodes") if isinstance(data, dict) else None
    if not (isinstance(episodes, dict) and all(isinstance(e, dict) and {"trace_sha256", "json_sha256"} <= set(e)
                                               for e in episodes.values())):
        raise DataError(f"{path} must hold {{\"episodes\": {{NAME: {{\"trace_sha256\": ..., \"json_sha256\": ...}}}}}}")
    return episodes


def _is_done(out: Path, index: int, archived: dict[str, dict]) -> bool:
    """The episode's results file exists, and its trace or its entry in `archived` (`archived_traces`);
    `_check_episode` has verified them when the run started."""
    return (out / "episodes" / f"{_name(index)}.json").exists() and (
        (out / "traces" / f"{_name(index)}.npz").exists() or _name(index) in archived)


def read_episode(json_path: Path, index: int) -> dict:
    """The results row of episode `index` from its file; DataError naming the file when it is not one."""
    try:
        row = json.loads(json_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"{json_path} is unreadable ({e})") from None
    if not (isinstance(row, dict) and row.get("episode") == index and isinstance(row.get("outcome"), str)):
        raise DataError(f"{json_path} does not hold the results of episode {index}")
    return row


def check_archived(out: Path, index: int, entry: dict) -> None:
    """DataError unless episode `index`'s results file, and its trace where there is one, are the files whose
    SHA-256 its archive entry (`archived_traces`) holds. Nothing is deleted: without the trace the episode cannot
    be checked otherwise, and running it again in place would silently replace the archived result."""
    manifest = out / "traces" / ARCHIVED
    for path, key in ((out / "episodes" / f"{_name(index)}.json", "json_sha256"),
                      (out / "traces" / f"{_name(index)}.npz", "trace_sha256")):
        if key == "trace_sha256" and not path.exists():
            continue
        digest = file_sha256(path)
        if digest != entry[key]:
            raise DataError(f"{path} is not the file that was archived (sha256 {digest[:12]}..., {manifest} has "
                            f"{key} {str(entry[key])[:12]}... for {_name(index)}): restore it (e.g. git checkout), "
                            f"or delete {out / 'episodes' / (_name(index) + '.json')} and the {_name(index)} entry of "
                            f"{manifest} to run episode {index} again")


def load_trace(out: Path, index: int) -> Trace:
    """The trace of episode `index` of run folder `out`; DataError saying so when it was archived away."""
    path = out / "traces" / f"{_name(index)}.npz"
    if not path.exists() and _name(index) in archived_traces(out):
        raise DataError(f"the trace of episode {index} ({path}) was archived away (listed in "
                        f"{out / 'traces' / ARCHIVED}); its results are kept, but what needs the trace (rendering, "
                        "recomputing metrics) needs the run folder the archive was made from")
    return Trace.load(path)


def _check_episode(out: Path, index: int, archived: dict[str, dict]) -> bool:
    """Whether episode `index` is finished and intact: its results file parses as this episode's and its trace
    loads, or it is archived (`archived`: `archived_traces`) and its files are those archived (`check_archived`).
    A damaged episode (killed mid-write by something other than this runner's atomic writes, a disk error, an
    edit) gets one warning line and both its files are deleted, so that it runs again."""
    trace_path, json_path = out / "traces" / f"{_name(index)}.npz", out / "episodes" / f"{_name(index)}.json"
    if not _is_done(out, index, archived):
        return False
    if _name(index) in archived:
        check_archived(out, index, archived[_name(index)])
        if not trace_path.exists():
            return True
    try:
        read_episode(json_path, index)
        Trace.load(trace_path)
    except DataError as e:
        print(f"crowdfm run: warning: {str(e).splitlines()[0]}; running episode {index} again", file=sys.stderr)
        trace_path.unlink(missing_ok=True)
        json_path.unlink(missing_ok=True)
        return False
    return True


def run_episode(spec: RunSpec, out: str, index: int, render: bool) -> None:
    """The worker job: run episode `index` unless it is done (writing trace, then results), render if asked."""
    out = Path(out)
    trace_path = out / "traces" / f"{_name(index)}.npz"
    if _is_done(out, index, archived_traces(out)):  # only its render is missing
        trace = load_trace(out, index)
    else:
        trace = simulate_episode(spec.build_world(), spec.build_planner(), spec.seed + index)
        trace.save(trace_path)
        _write_json(out / "episodes" / f"{_name(index)}.json",
                    {"episode": index, "seed": spec.seed + index, **episode_metrics(trace)})
    if render:
        from crowdfm.viz.episode import render_episode

        render_episode(trace, out / "renders" / f"{_name(index)}.gif")


def write_results(out: Path, header: dict, episodes: int) -> dict:
    """Rebuild DIR/results.json from the finished (or archived) episodes among 0 .. episodes-1."""
    archived = archived_traces(out)
    rows = [json.loads((out / "episodes" / f"{_name(i)}.json").read_text()) for i in range(episodes)
            if _is_done(out, i, archived)]
    results = {**header, "episodes": rows, "summary": summarize(rows)}
    _write_json(out / "results.json", results)
    return results


def read_run_config(path: Path) -> dict:
    """A run.json; DataError naming it when it is unreadable or not a JSON object."""
    try:
        old = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"{path} is unreadable ({e}), so this run cannot be checked against it; delete it "
                        "to resume with this configuration, or use another --out") from None
    if not isinstance(old, dict):
        raise DataError(f"{path} must hold a JSON object, got {type(old).__name__}; delete it or use another --out")
    return old


def config_difference(old: dict, new: dict) -> str | None:
    """The first RunSpec field on which two run.json configurations differ, or None; a field that one lacks
    counts as its default (runs made before the field existed resume)."""
    defaults = {f.name: f.default for f in dataclasses.fields(RunSpec) if f.default is not dataclasses.MISSING}
    for f in dataclasses.fields(RunSpec):
        if old.get(f.name, defaults.get(f.name)) != new.get(f.name, defaults.get(f.name)):
            return f.name
    return None


def _check_resume(out: Path, spec: RunSpec) -> None:
    """Write DIR/run.json for a new run; for an existing one, refuse a different configuration
    (`config_difference`)."""
    config = json.loads(json.dumps(dataclasses.asdict(spec)))
    path = out / "run.json"
    if path.exists():
        old = read_run_config(path)
        key = config_difference(old, config)
        if key is not None:
            raise ConfigError(f"{path} was written for {key}={old.get(key)!r}, this run has {key}={config[key]!r}; "
                              "use another --out to start a new run")
    else:
        _write_json(path, config)


def _summary_line(results: dict) -> str:
    s = results["summary"]

    def fmt(v, spec):
        return "-" if v is None else format(v, spec)

    head = f"{'planner':<14}{'scenario':<18}{'agents':>7}{'episodes':>9}{'success':>9}{'ci95':>15}" \
           f"{'collision':>10}{'timeout':>8}{'path_m':>8}{'time_s':>8}{'speed':>7}"
    ci = f"[{s['success_ci95'][0]:.2f}, {s['success_ci95'][1]:.2f}]"
    row = f"{results['planner']:<14}{results['scenario']:<18}{results['agents']!s:>7}{s['episodes']:>9}" \
          f"{fmt(s['success_rate'], '.2f'):>9}{ci:>15}{fmt(s['collision_rate'], '.2f'):>10}" \
          f"{fmt(s['timeout_rate'], '.2f'):>8}{fmt(s['path_length'], '.1f'):>8}{fmt(s['time'], '.1f'):>8}" \
          f"{fmt(s['mean_speed'], '.2f'):>7}"
    lines = [head, row]
    if "spawn_period" in results or "sinks" in results:  # the number of pedestrians varied
        counts = [e["pedestrians"] for e in results["episodes"] if "pedestrians" in e]
        if counts:
            lines.append(f"pedestrians vary (sources every {results.get('spawn_period', '-')} s, sinks "
                         f"{', '.join(results.get('sinks', [])) or 'none'}): {min(c['start'] for c in counts)} at the "
                         f"start, up to {max(c['max'] for c in counts)} at once, {max(c['total'] for c in counts)} "
                         "in one episode")
    if results.get("start_from") == "auto" or results.get("goal_from") == "auto":
        lines.append(f"start {_xy(results['start'])} ({results['start_from']}), goal {_xy(results['goal'])} "
                     f"({results['goal_from']})")
    return "\n".join(lines)


def _xy(point) -> str:
    return f"({point[0]:.2f}, {point[1]:.2f})"


# the execution loop ------------------------------------------------------------------------------------
@dataclasses.dataclass
class RunFolder:
    """One run folder ready to execute: its spec, its header (results.json's top entries), the episodes still to
    do (`todo`) out of `episodes`, and whether to render."""

    spec: RunSpec
    out: Path
    header: dict
    episodes: int
    todo: list[int]
    render: bool = False


def prepare_run(spec: RunSpec, out: str, episodes: int, render: bool = False) -> RunFolder:
    """Check the spec in this process (world, start/goal, planner), create or resume the folder (run.json must
    match), delete temporaries of killed writers and list the episodes to run; nothing is run yet."""
    if episodes < 1:
        raise ConfigError(f"episodes must be >= 1, got {episodes}")
    if spec.seed < 0:
        raise ConfigError(f"seed must be >= 0, got {spec.seed}")
    world = spec.build_world()  # fails early, in this process, on an unknown world or a bad start/goal
    world.reset(spec.seed)
    spec.build_planner()
    out_dir = ensure_output_dir(out, "out")
    _check_resume(out_dir, spec)
    for folder in (out_dir, out_dir / "traces", out_dir / "episodes", out_dir / "renders"):
        remove_stale_temporaries(folder)  # left by writers that were killed mid-write
    spawn = world.crowd.spawn_report  # episode 0's crowd: how many of the requested pedestrians were placed
    sc = world.scenario
    header = {"planner": spec.planner, "scenario": sc.name, "agents": spawn.spawned,
              "agents_requested": spawn.requested, "spawn_warnings": list(spawn.warnings), "seed": spec.seed,
              "crowd": spec.crowd, "start": sc.start.tolist(), "goal": sc.goal.tolist(), "start_from": sc.start_from,
              "goal_from": sc.goal_from, "scenario_warnings": list(sc.warnings)}
    if sc.varying:  # sources and sinks: "agents" counts those at the start, each episode row its "pedestrians"
        header["sources"] = [{"cluster": i, "n": c.n} for i, c in enumerate(sc.agents) if c.spawning]
        header["spawn_period"] = sc.spawn_period
        header["sinks"] = sorted(w.id for w in sc.waypoints.values() if w.behaviour == SINK)
    archived = archived_traces(out_dir)
    gone = [i for i in range(episodes) if _name(i) in archived and not (out_dir / "traces" / f"{_name(i)}.npz").exists()]
    if render and gone:
        raise DataError(f"--render needs every episode's trace, and those of episode{'s' * (len(gone) > 1)} "
                        f"{', '.join(map(str, gone))} of {out_dir} were archived away (listed in traces/{ARCHIVED}); "
                        "render in the run folder the archive was made from, or run without --render")
    todo = [i for i in range(episodes) if not _check_episode(out_dir, i, archived)
            or (render and not (out_dir / "renders" / f"{_name(i)}.gif").exists())]
    return RunFolder(spec, out_dir, header, episodes, todo, render)


def execute(folders: list[RunFolder], executor: Executor, bar=None) -> list[dict]:
    """Run every folder's remaining episodes on `executor` (all folders' episodes in one queue), rebuilding a
    folder's results.json each time one of its episodes finishes; the final results of each folder."""
    jobs = {}
    for folder in folders:
        for i in folder.todo:
            jobs[executor.submit(run_episode, folder.spec, str(folder.out), i, folder.render)] = folder
    for job in executor.as_completed(list(jobs)):
        job.result()
        folder = jobs[job]
        write_results(folder.out, folder.header, folder.episodes)
        if bar is not None:
            bar.update()
    return [write_results(f.out, f.header, f.episodes) for f in folders]


def check_ray_option(ray: str | None) -> None:
    if ray is not None and not ray.strip():
        raise ConfigError("ray must be 'local' or a Ray cluster address, got ''")


# the command -------------------------------------------------------------------------------------------
def run(
    *,
    planner: str,
    scenario: str,
    out: str,
    episodes: int = 10,
    seed: int = 0,
    agents: int | None = None,
    start: tuple[float, float] | Literal["auto"] | None = None,
    goal: tuple[float, float] | Literal["auto"] | None = None,
    scenario_dir: str | None = None,
    time_limit: float | None = None,
    spawn_period: float | None = None,
    planner_config: tuple[str, ...] = (),
    crowd: Literal["pedsim", "body"] = "pedsim",
    workers: int = 1,
    ray: str | None = None,
    torch_threads: int = DEFAULT_TORCH_THREADS,
    render: bool = False,
) -> int:
    """Run closed-loop episodes of one planner in one world and write results.json, traces and renders.

    Args:
        planner: registered planner name (see `crowdfm planners`).
        scenario: world name (see `crowdfm worlds`) or path to a PEDSIM scenario XML.
        out: output folder; an existing run there is resumed (finished episodes are skipped).
        episodes: number of episodes; episode i is seeded seed + i.
        seed: seed of the first episode.
        agents: number of pedestrians at the start (default: the scenario's own): the n of every <agent> and
            <source> cluster rescaled to sum to it. In a world with sources and sinks the count then changes: each
            source adds its (rescaled) n every spawn period and sinks remove those who reach them; results.json's
            "agents" counts those placed at the start and each episode's "pedestrians" the start, most at once
            and total.
        start: robot start X Y in the world frame, or auto: picked far apart from the goal along the global path,
            from --seed (the same for every episode; recorded in results.json). Default: the world's
            (robot_start waypoint, paper default or robot agent), else auto.
        goal: robot goal X Y in the world frame, or auto (as --start). Default: the world's, else auto.
        scenario_dir: folder searched for named worlds (default: the package's and the shared scenarios).
        time_limit: episode time limit in seconds (default: the world's, 150 s).
        spawn_period: seconds between two spawns of every <source> (default: the scenario's: its root's
            spawn_period attribute, else pedsim_ros's 5 s).
        planner_config: planner overrides KEY=VALUE: a constructor keyword (config=fast) or a field of the
            planner's config, dotted for nested ones (steer.turn_time=0.3); values are Python literals or strings.
        crowd: how pedestrians react to the robot: pedsim (PEDSIM's social force, the paper's track) or body
            (they see the robot as a body; a separate benchmark track). Recorded in results.json.
        workers: parallel worker processes (each builds its own planner and world); with --ray local, the CPUs
            of the local Ray instance (all cores when 1).
        ray: run the episodes as Ray tasks: "local" (a Ray instance on this machine) or a Ray cluster address
            (its nodes need crowdfm installed and OUT on a shared filesystem). Needs `pip install 'crowdfm[ray]'`.
        torch_threads: torch threads of each planning process (this one with --workers 1, else each worker).
        render: also write a GIF per episode and a PNG of all the run's paths.
    """
    for name, value, low in (("episodes", episodes, 1), ("workers", workers, 1), ("seed", seed, 0)):
        if value < low:
            raise ConfigError(f"{name} must be >= {low}, got {value}")
    check_threads(torch_threads)
    check_ray_option(ray)
    spec = RunSpec(planner=planner, planner_config=parse_overrides(planner_config), scenario=scenario,
                   scenario_dir=scenario_dir, agents=agents, start=start, goal=goal, time_limit=time_limit, seed=seed,
                   crowd=crowd, spawn_period=spawn_period)
    folder = prepare_run(spec, out, episodes, render)
    with tqdm(total=episodes, initial=episodes - len(folder.todo), desc=f"{planner} {folder.header['scenario']}",
              unit="ep") as bar:
        with make_executor(workers, ray, torch_threads, jobs=len(folder.todo), preload=PRELOAD) as executor:
            (results,) = execute([folder], executor, bar)
    if render:
        from crowdfm.viz.run_plot import plot_run

        plot_run([load_trace(folder.out, i) for i in range(episodes)],
                 folder.out / "paths.png")
    print(_summary_line(results))
    return 0
