"""PEDSIM scenario files and named worlds (ARCHITECTURE.md "Simulator").

A scenario is static: walls as segments, waypoints and queues, attractions, agent clusters (and sources, clusters
that keep adding pedestrians) with their routes, the robot's start and goal, and the map bounds. `crowd.py` turns
the clusters into moving pedestrians.

    scenario = load_scenario("cumberland_35")              # a named world on the scenario path
    scenario = load_scenario("my_world.xml", agents=45)    # a file, cluster counts rescaled to 45 pedestrians

The XML format is pedsim_ros's (its ``pedsim_simulator/src/scenarioreader.cpp``; ../shared/data/README.md): the
root ``<scenario>`` or ``<welcome>``; ``<obstacle x1 y1 x2 y2/>``; ``<waypoint id x y r b/>`` (behaviour b: 0
simple, 1 source, 2 sink: an agent heading for a sink is removed once inside its radius); ``<queue id x y
direction/>``; ``<attraction id x y width height strength/>`` (a shopping area, see `crowd.py`); ``<agent x y n dx
dy type>`` and ``<source x y n dx dy type>`` (an agent cluster that also adds n new pedestrians every
`Scenario.spawn_period` seconds) with ``<addwaypoint id/>`` / ``<addqueue id/>`` children. Agent type 2 is the
robot (not a pedestrian); its cluster is dropped and its position is the robot's start when the file has no
``robot_start`` waypoint. The root may carry ``spawn_period="S"`` (crowdfm's; pedsim_ros takes it from the ROS
parameter of that name, 5 s by default). Any other element is ignored with a warning naming it and its line, as
pedsim_ros ignores it (its children are read as if it were not there); a known element with a bad attribute or
in the wrong place is an error naming the line. The file is read with expat (the parser under ``xml.etree``) so
that every message can name its line.

Start and goal, in this order: the caller's (x, y), the file's ``robot_start`` / ``robot_goal`` waypoints, the
paper's defaults (`DEFAULT_START_GOAL`), for the start the robot agent's position, and otherwise (or when the caller
says "auto") a pair far apart along the global path picked from the seed (`crowdfm.sim.endpoints`).
`Scenario.start_from` / `goal_from` say which.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from xml.parsers import expat

import numpy as np

from crowdfm.errors import ScenarioError, ScenarioWarning
from crowdfm.paths import WORLDS_DIR, shared_subdir

ROBOT_TYPE = 2
AGENT_TYPES = {0: "adult", 1: "child", 2: "robot", 3: "elder"}
WAYPOINT_BEHAVIOURS = {0: "simple", 1: "source", 2: "sink"}
"""pedsim's Twaypoint::Behavior, the ``b`` attribute of <waypoint> (absent: 0); only a sink changes anything"""
SINK = 2
DEFAULT_SPAWN_PERIOD = 5.0
"""seconds between two spawns of every <source> (pedsim_ros's spawn_period parameter's default)"""
AUTO = "auto"
"""start or goal picked far apart on the map from the seed (`crowdfm.sim.endpoints`)"""
DEFAULT_WAYPOINT_RADIUS = 1.0
"""arrival radius of a waypoint that has no ``r`` (PEDSIM reads a missing r as 0, which no agent can reach)"""
ROBOT_RADIUS = 0.3
"""start and goal must keep this far from every wall (RobotSpec.radius)"""
MAP_MARGIN = 1.0
"""start and goal may lie this far outside the bounds of the walls and waypoints"""

# Size limits, checked while a file is read (and again by `check_size` for scenarios built in code), so that a
# world too big to simulate is refused with a one-line error before anything large is allocated. Each is far
# above every real world: the paper's PEDSIM files are ~30 x 30 m with <= 79 walls, <= 8 clusters, <= 60
# pedestrians and routes of <= 6 entries; BARN worlds have <= ~250 walls.
MAX_AGENTS = 10_000
"""pedestrians per scenario (the social force pairs every agent with its neighbours within 10 m)"""
MAX_CLUSTERS = 1_000
"""<agent> clusters per scenario"""
MAX_ROUTE = 1_000
"""route entries per cluster"""
MAX_WAYPOINTS = 10_000
"""waypoints and queues per scenario"""
MAX_ATTRACTIONS = 1_000
"""attractions per scenario (every agent looks for the closest one at every step)"""
MAX_UNKNOWN_WARNINGS = 20
"""unknown elements warned about one by one; the rest are counted in one more warning"""
MIN_SPAWN_PERIOD = 0.1
"""shortest spawn_period, s (one control step)"""
MAX_WALLS = 20_000
"""wall segments per scenario (the LiDAR and the crowd test every wall at every step)"""
MAX_COORDINATE = 1e6
"""largest magnitude of any number in a scenario file, m (or degrees for a queue direction)"""
MAX_GRID_CELLS = 4_000_000
"""cells of one grid over the map (the global path's occupancy grid, the walkable area): 200 m x 200 m at
0.1 m, where the largest real world (~32 x 28 m) has ~90k; the planner's graph and its cached cost-to-go
fields take ~100 bytes per cell"""
GRID_RESOLUTION = 0.1
"""cell side of the grids over the map (WorldConfig.grid_resolution's default, the walkable area), m"""

# Named worlds that are not file stems. Every file stem on the scenario path is a name as well.
ALIASES: dict[str, str] = {
    "lobby_5": "eng_hall_5",
    "lobby_15": "eng_hall_15",
    "lobby_25": "eng_hall_25",
    "lobby_35": "eng_hall_35_new",
    "lobby_45": "eng_hall_45",
    "lobby_55": "eng_hall_55_new",
}

# Robot start -> goal of the paper's worlds (DRL-VO launch files), by file-stem prefix; used when a file has
# no robot_start / robot_goal waypoints.
DEFAULT_START_GOAL: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "cumberland": ((3.0, 7.0), (27.0, 23.0)),
    "eng_hall": ((1.0, 1.0), (26.0, 23.0)),
    "freiburg": ((15.0, 5.0), (14.0, 24.0)),
}

# The Lobby files' robot_goal (26, 23) (also DRL-VO's launch-file goal) lies outside the building outline that
# eng_hall_*.xml draw (the north wall runs at y = 21-22 there), so no path reaches it. We move it inside the
# hall's north-east corner, keeping the route's direction: by file-stem prefix, (file goal, goal used).
GOAL_CORRECTIONS: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "eng_hall": ((26.0, 23.0), (24.0, 19.0)),
}


@dataclass(frozen=True)
class Waypoint:
    id: str
    """name that routes refer to"""
    x: float
    """centre x, m"""
    y: float
    """centre y, m"""
    r: float
    """arrival radius, m: an agent closer than this moves on to its next route entry"""
    behaviour: int = 0
    """one of WAYPOINT_BEHAVIOURS: 2 (SINK) removes an agent heading for it once inside its radius"""


@dataclass(frozen=True)
class Attraction:
    id: str
    """name (pedsim_ros keeps the last of equal names; here a duplicate is an error)"""
    x: float
    """centre x, m"""
    y: float
    """centre y, m"""
    width: float
    """extent along x, m (a shopping agent walks to points inside the rectangle)"""
    height: float
    """extent along y, m"""
    strength: float
    """attraction strength: the chance to start shopping per second is 0.02 x strength x (1 - d / 7 m)"""
    line: int = 0
    """line of its element in the scenario file (0: not read from a file)"""


@dataclass(frozen=True)
class Queue:
    id: str
    """name that routes refer to"""
    x: float
    """head of the line (where the agent being served stands), m"""
    y: float
    """head of the line, m"""
    direction: float
    """the way the waiting agents face, degrees; the line grows behind them"""


@dataclass
class AgentCluster:
    x: float
    """centre of the spawn box, m"""
    y: float
    """centre of the spawn box, m"""
    n: int
    """number of pedestrians"""
    dx: float
    """spawn box width, m"""
    dy: float
    """spawn box height, m"""
    type: int
    """0 adult, 1 child, 3 elder (2, the robot, never appears here)"""
    route: list[tuple[str, str]] = field(default_factory=list)
    """route entries ("waypoint", id) or ("queue", id), cycled through in order"""
    line: int = 0
    """line of its <agent> element in the scenario file (0: not read from a file)"""
    spawning: bool = False
    """a <source>: besides its n pedestrians at the start it adds n more (adults, as pedsim_ros) every
    `Scenario.spawn_period` seconds, in the same box, with the same route"""


@dataclass
class Scenario:
    name: str
    """world name (file stem, alias or generated name)"""
    walls: np.ndarray
    """(W, 4) float64 wall segments [x1, y1, x2, y2]"""
    waypoints: dict[str, Waypoint]
    """waypoints by id"""
    queues: dict[str, Queue]
    """waiting queues by id"""
    agents: list[AgentCluster]
    """pedestrian clusters (the robot's cluster is not among them)"""
    start: np.ndarray | None
    """(2,) robot start, world frame"""
    goal: np.ndarray | None
    """(2,) robot goal, world frame"""
    bounds: tuple[float, float, float, float]
    """(xmin, ymin, xmax, ymax) of the walls and waypoints"""
    source: str
    """where it came from: a file path or a generator description"""
    attractions: dict[str, Attraction] = field(default_factory=dict)
    """shopping areas by id"""
    spawn_period: float = DEFAULT_SPAWN_PERIOD
    """seconds between two spawns of every spawning cluster (<source>)"""
    robot_agent: tuple[float, float] | None = None
    """position of the file's robot <agent> (type 2), if it has one"""
    start_from: str = ""
    """where the start came from: "given", "file", "paper default", "robot agent" or "auto" (set by
    `finish_scenario`)"""
    goal_from: str = ""
    """where the goal came from, as `start_from`"""
    warnings: list[str] = field(default_factory=list)
    """what reading the file warned about (unknown elements)"""

    @property
    def num_pedestrians(self) -> int:
        """pedestrians at the start (sources add more later)"""
        return sum(c.n for c in self.agents)

    @property
    def varying(self) -> bool:
        """whether the number of pedestrians changes during an episode (a source with n > 0, or a sink)"""
        return any(c.spawning and c.n for c in self.agents) or any(w.behaviour == SINK for w in self.waypoints.values())


# ---------------------------------------------------------------------------------------------------- parsing
_ROOTS = ("scenario", "welcome")
_TOP = {"obstacle", "waypoint", "queue", "attraction", "agent", "source"}
_ROUTE = {"addwaypoint", "addqueue"}
_CHILDREN = {"scenario": _TOP, "welcome": _TOP, "agent": _ROUTE, "source": _ROUTE}
_KNOWN = {*_ROOTS, *_TOP, *_ROUTE}


@dataclass
class _Element:
    tag: str
    attrs: dict[str, str]
    line: int


_LIMITS = {  # counted element -> (limit, what it counts)
    "obstacle": (MAX_WALLS, "wall segments"),
    "waypoint": (MAX_WAYPOINTS, "waypoints and queues"),
    "attraction": (MAX_ATTRACTIONS, "attractions"),
    "agent": (MAX_CLUSTERS, "agent clusters"),  # <agent> and <source>
    "route": (MAX_ROUTE, "route entries in one cluster"),
}


def _count_element(path: Path, el: _Element, count: dict[str, int]) -> None:
    """Count `el` in `count` and raise ScenarioError at the first element over its limit (`_LIMITS`)."""
    key = {"queue": "waypoint", "source": "agent", "addwaypoint": "route", "addqueue": "route"}.get(el.tag, el.tag)
    if key == "agent":
        count["route"] = 0
    count[key] += 1
    limit, what = _LIMITS[key]
    if count[key] > limit:
        raise ScenarioError(f"{path}:{el.line}: <{el.tag}> is one too many: more than {limit} {what} per scenario")


def _read_elements(path: Path) -> tuple[list[_Element], list[str]]:
    """The known elements of the file in document order, nesting checked against `_CHILDREN` and counts against
    the size limits (`_LIMITS`) as they are read; and a warning per unknown element (the first
    MAX_UNKNOWN_WARNINGS, then one line counting the rest). An unknown element is skipped, and its children are
    read as children of its nearest known ancestor (a document whose root is unknown reads as a <scenario>)."""
    out: list[_Element] = []
    notes: list[str] = []
    unknown = 0
    stack: list[str | None] = []  # tags of the open elements, None for an unknown one
    count = dict.fromkeys(_LIMITS, 0)
    parser = expat.ParserCreate()

    def start(tag, attrs):
        nonlocal unknown
        line = parser.CurrentLineNumber
        known = [t for t in stack if t is not None]
        parent = known[-1] if known else ("scenario" if stack else None)
        if tag not in _KNOWN:
            unknown += 1
            if unknown <= MAX_UNKNOWN_WARNINGS:
                where = f"inside <{parent}>" if parent else "as the root (read as a <scenario>)"
                notes.append(f"{path}:{line}: unknown element <{tag}> {where} ignored, as pedsim_ros does "
                             f"(known: {', '.join(sorted(_KNOWN))})")
            stack.append(None)
            return
        allowed = set(_ROOTS) if parent is None else _CHILDREN.get(parent, set())
        if tag not in allowed:
            where = f"inside <{parent}>" if parent else "as the root"
            raise ScenarioError(
                f"{path}:{line}: <{tag}> is not allowed {where} (allowed there: {', '.join(sorted(allowed)) or 'none'})"
            )
        el = _Element(tag, dict(attrs), line)
        if tag not in _ROOTS:
            _count_element(path, el, count)
        out.append(el)
        stack.append(tag)

    def end(tag):
        stack.pop()

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ScenarioError(f"cannot read scenario file {path}: {e.strerror}") from e
    try:
        parser.Parse(data, True)
    except expat.ExpatError as e:
        raise ScenarioError(f"{path}:{e.lineno}: malformed XML: {expat.ErrorString(e.code)} (column {e.offset})") from e
    if unknown > MAX_UNKNOWN_WARNINGS:
        notes.append(f"{path}: {unknown - MAX_UNKNOWN_WARNINGS} more unknown elements ignored")
    return out, notes


def _attr(path: Path, el: _Element, key: str, kind=float, default=None):
    """Attribute `key` of `el` converted by `kind` (float: finite; int: integral), or `default` when absent."""
    where = f"{path}:{el.line}: <{el.tag}{' id=' + repr(el.attrs['id']) if 'id' in el.attrs else ''}>"
    if key not in el.attrs:
        if default is not None:
            return default
        raise ScenarioError(f"{where} is missing attribute {key!r}")
    raw = el.attrs[key]
    if kind is str:
        if not raw.strip():
            raise ScenarioError(f"{where} attribute {key!r} is empty")
        return raw
    try:
        value = float(raw)
    except ValueError:
        raise ScenarioError(f"{where} attribute {key}={raw!r} is not a number") from None
    if not math.isfinite(value):
        raise ScenarioError(f"{where} attribute {key}={raw!r} must be finite")
    if kind is float and abs(value) > MAX_COORDINATE:
        raise ScenarioError(f"{where} attribute {key}={raw!r} exceeds the limit |{key}| <= {MAX_COORDINATE:g}")
    if kind is int:
        if value != int(value):
            raise ScenarioError(f"{where} attribute {key}={raw!r} must be an integer")
        return int(value)
    return value


def parse_scenario_file(path: str | Path, name: str | None = None) -> Scenario:
    """Read a PEDSIM scenario XML into a Scenario (start/goal from robot_start/robot_goal waypoints if any).
    Unknown elements are warned about (ScenarioWarning, also kept in `Scenario.warnings`)."""
    path = Path(path)
    walls: list[list[float]] = []
    waypoints: dict[str, Waypoint] = {}
    queues: dict[str, Queue] = {}
    attractions: dict[str, Attraction] = {}
    clusters: list[AgentCluster] = []
    route_refs: list[tuple[AgentCluster, _Element]] = []
    robot_agent = None
    spawn_period = DEFAULT_SPAWN_PERIOD
    pedestrians = 0
    elements, notes = _read_elements(path)
    for el in elements:
        a = lambda key, kind=float, default=None: _attr(path, el, key, kind, default)  # noqa: E731
        if el.tag in _ROOTS:
            if "spawn_period" in el.attrs:
                spawn_period = check_spawn_period(a("spawn_period"), f"{path}:{el.line}: <{el.tag}> spawn_period")
            continue
        if el.tag == "obstacle":
            walls.append([a("x1"), a("y1"), a("x2"), a("y2")])
        elif el.tag in ("waypoint", "queue"):
            wid = a("id", str)
            if wid in waypoints or wid in queues:
                raise ScenarioError(f"{path}:{el.line}: duplicate waypoint/queue id {wid!r}")
            if el.tag == "waypoint":
                r = a("r", default=DEFAULT_WAYPOINT_RADIUS)
                if r < 0:
                    raise ScenarioError(f"{path}:{el.line}: <waypoint id={wid!r}> radius r={r} must be >= 0")
                b = a("b", int, default=0)
                if b not in WAYPOINT_BEHAVIOURS:
                    raise ScenarioError(f"{path}:{el.line}: <waypoint id={wid!r}> behaviour b={b} is unknown "
                                        f"(known: {WAYPOINT_BEHAVIOURS})")
                waypoints[wid] = Waypoint(wid, a("x"), a("y"), r, b)
            else:
                queues[wid] = Queue(wid, a("x"), a("y"), a("direction", default=0.0))
        elif el.tag == "attraction":
            aid = a("id", str)
            if aid in attractions:
                raise ScenarioError(f"{path}:{el.line}: duplicate attraction id {aid!r} (first on line "
                                    f"{attractions[aid].line})")
            width, height, strength = a("width"), a("height"), a("strength")
            if width < 0 or height < 0 or strength < 0:
                raise ScenarioError(f"{path}:{el.line}: <attraction id={aid!r}> width={width}, height={height}, "
                                    f"strength={strength} must be >= 0")
            attractions[aid] = Attraction(aid, a("x"), a("y"), width, height, strength, line=el.line)
        elif el.tag in ("agent", "source"):
            n, agent_type, dx, dy = a("n", int), a("type", int), a("dx"), a("dy")
            if n < 0 or dx < 0 or dy < 0:
                raise ScenarioError(f"{path}:{el.line}: <{el.tag}> n={n}, dx={dx}, dy={dy} must be >= 0")
            if agent_type not in AGENT_TYPES:
                raise ScenarioError(
                    f"{path}:{el.line}: <{el.tag}> type={agent_type} is unknown (known: {AGENT_TYPES})"
                )
            if el.tag == "source" and agent_type == ROBOT_TYPE:
                raise ScenarioError(f"{path}:{el.line}: <source> type={ROBOT_TYPE} (the robot) cannot spawn: "
                                    "a <source> spawns pedestrians")
            if agent_type != ROBOT_TYPE:
                pedestrians += n
                if pedestrians > MAX_AGENTS:
                    raise ScenarioError(f"{path}:{el.line}: <{el.tag}> n={n} brings the pedestrians to "
                                        f"{pedestrians}, over the limit of {MAX_AGENTS} per scenario")
            elif robot_agent is None:
                robot_agent = (a("x"), a("y"))
            clusters.append(AgentCluster(a("x"), a("y"), n, dx, dy, agent_type, line=el.line,
                                         spawning=el.tag == "source"))
        else:  # addwaypoint / addqueue: nested in an <agent> or <source> (checked), so the last cluster is theirs
            a("id", str)
            route_refs.append((clusters[-1], el))
    for cluster, el in route_refs:
        ref = el.attrs["id"]
        # PEDSIM files also send agents to a queue with <addwaypoint> (freiburg's standing persons).
        if el.tag == "addqueue" and ref in queues or el.tag == "addwaypoint" and ref not in waypoints and ref in queues:
            cluster.route.append(("queue", ref))
        elif el.tag == "addwaypoint" and ref in waypoints:
            cluster.route.append(("waypoint", ref))
        else:
            known = sorted(queues if el.tag == "addqueue" else waypoints)
            raise ScenarioError(f"{path}:{el.line}: <{el.tag} id={ref!r}> names no known id (known: {known})")
    for note in notes:
        warnings.warn(note, ScenarioWarning, stacklevel=2)
    wall_array = np.asarray(walls, dtype=np.float64).reshape(-1, 4)  # (W, 4)
    wp_start, wp_goal = waypoints.get("robot_start"), waypoints.get("robot_goal")
    return Scenario(
        name=name or path.stem,
        walls=wall_array,
        waypoints=waypoints,
        queues=queues,
        agents=[c for c in clusters if c.type != ROBOT_TYPE],
        start=None if wp_start is None else np.array([wp_start.x, wp_start.y]),
        goal=None if wp_goal is None else np.array([wp_goal.x, wp_goal.y]),
        bounds=compute_bounds(wall_array, [(w.x, w.y) for w in waypoints.values()]),
        source=str(path),
        attractions=attractions,
        spawn_period=spawn_period,
        robot_agent=robot_agent,
        warnings=notes,
    )


def check_spawn_period(value, where: str = "spawn_period") -> float:
    """`value` as a spawn period in seconds: a finite number >= MIN_SPAWN_PERIOD (ScenarioError naming `where`)."""
    ok = not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating))
    if not (ok and math.isfinite(value) and value >= MIN_SPAWN_PERIOD):
        raise ScenarioError(f"{where} must be a finite number of seconds >= {MIN_SPAWN_PERIOD:g}, got {value!r}")
    return float(value)


def check_size(scenario: Scenario) -> None:
    """Raise ScenarioError when `scenario` exceeds a size limit (MAX_AGENTS, MAX_WALLS, ...): for scenarios
    built in code or rescaled; files are checked element by element while they are read."""
    sizes = [
        (scenario.num_pedestrians, MAX_AGENTS, "pedestrians"),
        (len(scenario.walls), MAX_WALLS, "wall segments"),
        (len(scenario.waypoints) + len(scenario.queues), MAX_WAYPOINTS, "waypoints and queues"),
        (len(scenario.attractions), MAX_ATTRACTIONS, "attractions"),
        (len(scenario.agents), MAX_CLUSTERS, "agent clusters"),
        (max([len(c.route) for c in scenario.agents], default=0), MAX_ROUTE, "route entries in one cluster"),
    ]
    for value, limit, what in sizes:
        if value > limit:
            raise ScenarioError(f"scenario {scenario.name} ({scenario.source}) has {value} {what}, "
                                f"over the limit of {limit}")
    check_spawn_period(scenario.spawn_period, f"scenario {scenario.name} ({scenario.source}) spawn_period")
    xmin, ymin, xmax, ymax = scenario.bounds
    size = np.ceil(np.array([xmax - xmin, ymax - ymin]) / GRID_RESOLUTION + 2 * MAP_MARGIN / GRID_RESOLUTION)
    if not size.prod() <= MAX_GRID_CELLS:
        raise ScenarioError(
            f"scenario {scenario.name} ({scenario.source}) spans {xmax - xmin:.3g} m x {ymax - ymin:.3g} m: a "
            f"{GRID_RESOLUTION:g} m grid over it (with a {MAP_MARGIN:g} m margin) has {size.prod():.3g} cells, "
            f"over the limit of {MAX_GRID_CELLS}"
        )


def compute_bounds(walls: np.ndarray, points) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) over the wall end points (W, 4) and extra (x, y) points."""
    xy = np.concatenate([walls.reshape(-1, 2), np.asarray(list(points), dtype=np.float64).reshape(-1, 2)])
    if len(xy) == 0:
        raise ScenarioError("scenario has no walls and no waypoints: cannot tell its bounds")
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


# ------------------------------------------------------------------------------------------- named worlds
def scenario_search_path(scenario_dir: str | Path | None = None) -> list[Path]:
    """Folders searched for named worlds: `scenario_dir`, else $CROWDFM_SCENARIO_PATH, else the shared
    scenarios; the package's own worlds always last."""
    if scenario_dir is not None:
        dirs = [Path(scenario_dir)]
    elif os.environ.get("CROWDFM_SCENARIO_PATH"):
        dirs = [Path(p) for p in os.environ["CROWDFM_SCENARIO_PATH"].split(os.pathsep) if p]
    else:
        shared = shared_subdir("scenarios")
        dirs = [] if shared is None else [shared]
    return [d.expanduser() for d in dirs] + [WORLDS_DIR]


def list_worlds(scenario_dir: str | Path | None = None) -> dict[str, Path]:
    """{name: file} of every world on the search path (first folder wins), aliases included."""
    worlds: dict[str, Path] = {}
    for d in scenario_search_path(scenario_dir):
        if d.is_dir():
            for f in sorted(d.glob("*.xml")):
                worlds.setdefault(f.stem, f)
    for alias, stem in ALIASES.items():
        if stem in worlds:
            worlds.setdefault(alias, worlds[stem])
    return dict(sorted(worlds.items()))


def _resolve(name_or_path: str | Path, scenario_dir) -> tuple[Path, str]:
    p = Path(name_or_path).expanduser()
    if p.suffix == ".xml" or p.is_file():
        if not p.is_file():
            raise ScenarioError(f"scenario file {p} does not exist")
        return p, p.stem
    worlds = list_worlds(scenario_dir)
    name = str(name_or_path)
    if name not in worlds:
        dirs = ", ".join(str(d) for d in scenario_search_path(scenario_dir))
        raise ScenarioError(f"unknown world {name!r}; known worlds: {', '.join(worlds) or 'none'} (searched {dirs})")
    return worlds[name], name


def rescale_counts(counts: list[int], total: int) -> list[int]:
    """Counts proportional to `counts` summing exactly to `total` (largest-remainder rounding, ties to the
    earlier cluster)."""
    if total < 0:
        raise ScenarioError(f"agents must be >= 0, got {total}")
    counts_arr = np.asarray(counts, dtype=np.int64)
    old = int(counts_arr.sum())
    if old == 0:
        if total == 0:
            return [0] * len(counts)
        raise ScenarioError(f"cannot rescale to agents={total}: the scenario has no pedestrian clusters")
    exact = counts_arr * total / old  # (K,)
    base = np.floor(exact).astype(np.int64)
    short = total - int(base.sum())
    order = np.argsort(-(exact - base), kind="stable")
    base[order[:short]] += 1
    return base.tolist()


def validate_point(scenario: Scenario, which: str, point) -> np.ndarray:
    """`point` as a (2,) array, checked finite, on the map and clear of every wall by the robot radius."""
    arr = np.asarray(point, dtype=np.float64).reshape(-1)
    if arr.shape != (2,):
        raise ScenarioError(f"{which} must be two numbers (x, y), got {point!r}")
    if not np.all(np.isfinite(arr)):
        raise ScenarioError(f"{which} must be finite, got ({arr[0]}, {arr[1]})")
    xmin, ymin, xmax, ymax = scenario.bounds
    m = MAP_MARGIN
    if not (xmin - m <= arr[0] <= xmax + m and ymin - m <= arr[1] <= ymax + m):
        raise ScenarioError(
            f"{which} ({arr[0]:g}, {arr[1]:g}) is off the map of {scenario.name} "
            f"(x in [{xmin:g}, {xmax:g}], y in [{ymin:g}, {ymax:g}], margin {m:g} m)"
        )
    if len(scenario.walls):
        k, _, d = nearest_walls(arr[None], scenario.walls)
        k, d = int(k[0]), float(d[0])
        if d < ROBOT_RADIUS:
            raise ScenarioError(
                f"{which} ({arr[0]:g}, {arr[1]:g}) is {d:.2f} m from wall {k} {scenario.walls[k].tolist()} "
                f"of {scenario.name}; it must keep the robot radius {ROBOT_RADIUS} m clear"
            )
    return arr


def nearest_walls(points: np.ndarray, walls: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For points (P, 2) and segments walls (W >= 1, 4): the index (P,) of the nearest segment, the closest
    point on it (P, 2) and the distance (P,). Many points are taken in chunks of about 2^20 point-wall pairs,
    which bounds the memory and leaves every row's result unchanged."""
    chunk = max(1, (1 << 20) // max(len(walls), 1))
    if len(points) > chunk:
        parts = [nearest_walls(points[i:i + chunk], walls) for i in range(0, len(points), chunk)]
        return tuple(np.concatenate(arrays) for arrays in zip(*parts))
    ax, ay, bx, by = (walls[:, k] for k in range(4))  # (W,)
    abx, aby = bx - ax, by - ay
    inv_len2 = 1.0 / np.maximum(abx * abx + aby * aby, 1e-12)
    px, py = points[:, :1], points[:, 1:]  # (P, 1)
    t = np.clip(((px - ax) * abx + (py - ay) * aby) * inv_len2, 0.0, 1.0)  # (P, W)
    cx, cy = ax + t * abx, ay + t * aby
    d2 = (px - cx) ** 2 + (py - cy) ** 2
    k = np.argmin(d2, axis=1)
    rows = np.arange(len(points))
    closest = np.stack([cx[rows, k], cy[rows, k]], axis=1)
    return k, closest, np.sqrt(d2[rows, k])


def finish_scenario(scenario: Scenario, agents: int | None = None, start=None, goal=None, seed: int = 0,
                    spawn_period: float | None = None) -> Scenario:
    """Apply the pedestrian count and the spawn period, fill in start/goal (module docstring: caller, file, paper
    defaults, robot agent, else "auto" from `seed`) and validate them.

    agents: pedestrians at the start: the n of every cluster, <source>s included, rescaled to sum to it (a
    source then adds its rescaled n every spawn period); start, goal: (x, y), AUTO or None (the world's)."""
    if agents is not None:
        try:
            integral = not isinstance(agents, bool) and int(agents) == agents
        except (TypeError, ValueError, OverflowError):
            integral = False
        if not integral:
            raise ScenarioError(f"agents must be an integer, got {agents!r}")
        if agents > MAX_AGENTS:
            raise ScenarioError(f"agents={agents} is over the limit of {MAX_AGENTS} pedestrians per scenario")
        for cluster, n in zip(scenario.agents, rescale_counts([c.n for c in scenario.agents], int(agents))):
            cluster.n = n
    if spawn_period is not None:
        scenario.spawn_period = check_spawn_period(spawn_period)
    stem = Path(scenario.source).stem
    default = next((sg for prefix, sg in DEFAULT_START_GOAL.items() if stem.startswith(prefix)), (None, None))
    auto = []
    for which, given in (("start", start), ("goal", goal)):
        if isinstance(given, str):
            if given != AUTO:
                raise ScenarioError(f"{which} must be two numbers X Y or {AUTO!r}, got {given!r}")
            auto.append(which)
            continue
        value, origin = given, "given"
        if value is None:
            value, origin = getattr(scenario, which), "file"
        if value is None:
            value, origin = default[0 if which == "start" else 1], "paper default"
        if which == "goal" and given is None and value is not None:
            for prefix, (wrong, right) in GOAL_CORRECTIONS.items():
                if stem.startswith(prefix) and np.allclose(value, wrong):
                    value = right
        if value is None and which == "start" and scenario.robot_agent is not None:
            value, origin = scenario.robot_agent, "robot agent"
        if value is None:
            auto.append(which)
            continue
        setattr(scenario, which, validate_point(scenario, which, value))
        setattr(scenario, f"{which}_from", origin)
    if auto:
        # here, not at the top: endpoints imports the grid and the crowd, which import this module
        from crowdfm.sim.endpoints import auto_endpoints

        picked = auto_endpoints(scenario, seed, start=None if "start" in auto else scenario.start,
                                goal=None if "goal" in auto else scenario.goal)
        for which, value in zip(("start", "goal"), picked):
            if which in auto:
                setattr(scenario, which, validate_point(scenario, which, value))
                setattr(scenario, f"{which}_from", AUTO)
    check_size(scenario)
    return scenario


def load_scenario(
    name_or_path: str | Path,
    scenario_dir: str | Path | None = None,
    agents: int | None = None,
    start=None,
    goal=None,
    seed: int = 0,
    spawn_period: float | None = None,
) -> Scenario:
    """A named world (see `list_worlds`) or a scenario file, with `agents` pedestrians at the start if given
    (cluster counts rescaled), the robot's start/goal (caller, else the file, else the paper's, else the robot
    agent's start, else picked far apart from `seed`; "auto" asks for the pick) and the sources' spawn period."""
    path, name = _resolve(name_or_path, scenario_dir)
    return finish_scenario(parse_scenario_file(path, name), agents=agents, start=start, goal=goal, seed=seed,
                           spawn_period=spawn_period)


def describe(scenario: Scenario) -> str:
    """What besides walls, waypoints and clusters a scenario holds, for `crowdfm worlds`: its sources (and
    spawn period), sinks, attractions, queues, and "no robot start" / "no robot goal" when the pick is automatic."""
    sources = sum(c.spawning for c in scenario.agents)
    sinks = sum(w.behaviour == SINK for w in scenario.waypoints.values())
    parts = [f"{sources} source{'s' * (sources != 1)} (every {scenario.spawn_period:g} s)" if sources else "",
             f"{sinks} sink{'s' * (sinks != 1)}" if sinks else "",
             f"{len(scenario.attractions)} attraction{'s' * (len(scenario.attractions) != 1)}"
             if scenario.attractions else "",
             f"{len(scenario.queues)} queue{'s' * (len(scenario.queues) != 1)}" if scenario.queues else ""]
    stem = Path(scenario.source).stem
    paper = any(stem.startswith(prefix) for prefix in DEFAULT_START_GOAL)
    if scenario.start is None and scenario.robot_agent is None and not paper:
        parts.append("no robot start")
    if scenario.goal is None and not paper:
        parts.append("no robot goal")
    return ", ".join(p for p in parts if p)


def worlds_command(scenario_dir: str | None = None) -> int:
    """List the named worlds found on the scenario path with their pedestrian counts and special elements.

    A world with sources and sinks lists its pedestrians at the start; a world without a robot start or goal
    runs with both picked automatically (`crowdfm run --start auto --goal auto`, the default there).

    Args:
        scenario_dir: folder of PEDSIM scenario files searched first (default: $CROWDFM_SCENARIO_PATH, else
            the shared scenarios); the package's own worlds are always listed.
    """
    worlds = list_worlds(scenario_dir)
    print(f"{'world':<18} {'pedestrians':>11}  {'elements':<50}  file")
    for name, path in worlds.items():
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                scenario = parse_scenario_file(path)
            count, notes = str(scenario.num_pedestrians), describe(scenario)
            if caught:
                notes = ", ".join(p for p in (notes, f"{len(scenario.warnings)} warnings") if p)
        except ScenarioError as e:
            count, notes = "error", str(e)
        print(f"{name:<18} {count:>11}  {notes:<50}  {path}")
    return 0
