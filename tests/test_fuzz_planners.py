"""Fuzz every registered planner and the controller with odd but valid observations, and with invalid ones.

Valid (every planner must return a finite plan and the controller a finite, limited command): empty sets (0 points,
0 pedestrians), all-masked sets, NaN/inf entries in points and tracks (masked by `Observation.sanitized`), huge
coordinates (1e6), duplicate points, points and pedestrians on the robot, float32/float64/int dtypes, a zero
heading, a subgoal or goal at the robot, over-speed velocity, huge acceleration.
Invalid (a `CrowdFMError` naming the field, nothing else): a non-finite robot state, a field that is not an array
of real numbers.

Each planner is built once (the flow planners load their weights). Examples are derandomised (the same on every
run) and bounded: the whole file takes ~30 s of CPU, under a minute on two shared, loaded cores. Torch runs on one
thread here only for speed: nothing asserted depends on the thread count or on float rounding.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from crowdfm.errors import CrowdFMError
from crowdfm.models.crowdsurfer.model import CrowdSurferModel
from crowdfm.observation import NUM_PEDS, Observation
from crowdfm.planning.base import Plan, available_planners, make_planner
from crowdfm.planning.controller import Controller
from crowdfm.planning.crowdsurfer_planner import SHIPPED_CROWDSURFER, CrowdSurferPlanner
from crowdfm.trajectory import DEFAULT_BASIS

PLANNERS = available_planners()
FLOW = {"cfm", "cfm-noguide", "crowdfm", "crowdfm-scorer", "crowdfm-fast"}
SLOW = FLOW | {"cem", "crowdsurfer"}  # ~40 ms (flow) to ~100 ms (cem, crowdsurfer) a plan on an idle core, several
# times that on a loaded one
SCALE = float(os.environ.get("CROWDFM_FUZZ_SCALE", "1"))
"""CROWDFM_FUZZ_SCALE=20 runs 20 times as many examples (a deeper search by hand; the suite runs 1)"""
EXAMPLES = {name: max(1, round(SCALE * (6 if name in SLOW else 40))) for name in PLANNERS}
"""hypothesis examples per planner and test"""
ROBOT_STATE = ("heading", "subgoal", "goal", "velocity", "acceleration")

_CACHE: dict[str, object] = {}
CONTROLLER = Controller()


def planner(name: str):
    """The planner `name`, built once per test session. crowdsurfer without shipped weights runs an untrained model
    of the default size, seeded (the fuzz checks the pipeline's robustness, not its quality)."""
    if name not in _CACHE:
        if name == "crowdsurfer" and not (SHIPPED_CROWDSURFER / "model.safetensors").exists():
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(0)
                _CACHE[name] = CrowdSurferPlanner(model=CrowdSurferModel())
        else:
            _CACHE[name] = make_planner(name, **_untrained_policy(name))
    return _CACHE[name]


def _untrained_policy(name: str) -> dict:
    """drl-vo while the package ships no trained policy: an untrained one (the protocol is fuzzed, not the skill)."""
    if name != "drl-vo":
        return {}
    import tempfile

    from crowdfm.models.drl_vo import DrlVoActor, save_actor
    from crowdfm.planning.drl_vo import DrlVoConfig, shipped_weights

    if (shipped_weights() / "model.safetensors").is_file():
        return {}
    torch.manual_seed(0)
    return {"config": DrlVoConfig(checkpoint=str(save_actor(DrlVoActor().eval(), tempfile.mkdtemp(prefix="drl_vo_"))))}


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Speed only: two threads on two shared cores are several times slower; restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def fuzz_settings(name: str):
    return settings(max_examples=EXAMPLES[name], deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


# ---------------------------------------------------------------------------------------------- observations
NONFINITE = (np.nan, np.inf, -np.inf)


def _scene_rows(draw, rng: np.random.Generator, count: int, width: int, speed: bool) -> tuple[np.ndarray, np.ndarray]:
    """`count` rows (points (.., 2) or tracks (.., 4)) and their mask, with the odd cases drawn."""
    scale = draw(st.sampled_from([0.0, 0.05, 1.0, 4.0, 1e6]))
    rows = rng.normal(size=(count, width)) * scale
    if speed:
        rows[:, 2:] = rng.normal(size=(count, 2)) * draw(st.sampled_from([0.0, 1.0, 3.0, 1e6]))
    mask = rng.random(count) < draw(st.sampled_from([0.0, 0.3, 1.0]))  # none, some or all real
    if count and draw(st.booleans()):  # duplicates / overlapping entries
        rows[rng.integers(count, size=count // 2 + 1)] = rows[0]
    if count and draw(st.booleans()):  # on the robot
        rows[rng.integers(count), :2] = 0.0
    if count and draw(st.booleans()):  # NaN / inf entries, in real or padded slots
        k = int(rng.integers(1, count + 1))
        rows[rng.integers(count, size=k), rng.integers(width, size=k)] = rng.choice(NONFINITE, size=k)
    return rows, mask


@st.composite
def observation_fields(draw, max_peds: int = NUM_PEDS) -> dict:
    """The fields of a valid observation (a non-finite robot state is invalid; NaN points and tracks are not)."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    points, points_mask = _scene_rows(draw, rng, draw(st.sampled_from([0, 1, 3, 40, 100])), 2, speed=False)
    peds, peds_mask = _scene_rows(draw, rng, draw(st.integers(0, max_peds)), 4, speed=True)
    angle = rng.uniform(-np.pi, np.pi)
    heading = draw(st.sampled_from(["unit", "zero", "long"]))
    heading = {"unit": 1.0, "zero": 0.0, "long": 1e6}[heading] * np.array([np.cos(angle), np.sin(angle)])
    goal = rng.normal(size=2) * draw(st.sampled_from([0.0, 0.5, 5.0, 1e6]))  # 0: the goal at the robot
    subgoal = draw(st.sampled_from(["robot", "goal", "ahead"]))
    subgoal = {"robot": np.zeros(2), "goal": goal, "ahead": 3.0 * heading / max(np.linalg.norm(heading), 1.0)}[subgoal]
    speed = draw(st.sampled_from([0.0, 0.5, 1.0, 2.5, 40.0]))  # > v_max: over-speed
    velocity = np.array([speed, draw(st.sampled_from([0.0, 0.3]))])
    acceleration = rng.normal(size=2) * draw(st.sampled_from([0.0, 1.0, 1e6]))
    fields = dict(points=points, points_mask=points_mask, peds=peds, peds_mask=peds_mask, heading=heading,
                  subgoal=subgoal, goal=goal, velocity=velocity, acceleration=acceleration)
    dtype = draw(st.sampled_from(["float32", "float64", "int"]))
    if dtype == "int":  # integer arrays (NaN has no integer: those entries become 0 and a huge value stays)
        fields = {k: (np.nan_to_num(v, nan=0.0, posinf=1e6, neginf=-1e6).round().astype(np.int64)
                      if not k.endswith("_mask") else v.astype(np.int64)) for k, v in fields.items()}
    else:
        fields = {k: v if k.endswith("_mask") else v.astype(dtype) for k, v in fields.items()}
    return fields


def named_observation(case: str) -> Observation:
    """The odd cases every planner always sees, besides what hypothesis draws (empty and all-masked sets: the
    zero-size tests below)."""
    obs = Observation.empty(velocity=(0.5, 0.0))
    if case == "nan points and tracks":
        obs.points[:5] = [[np.nan, 1.0], [np.inf, 0.0], [1.0, -np.inf], [2.0, 0.1], [np.nan, np.nan]]
        obs.points_mask[:5] = True
        obs.peds[:3] = [[np.nan, 0, 0, 0], [2.0, 0.0, np.inf, 0.0], [3.0, 1.0, -0.5, 0.0]]
        obs.peds_mask[:3] = True
    elif case == "huge coordinates":
        obs.points[:3] = [[1e6, 0.0], [-1e6, 1e6], [2.0, 1e6]]
        obs.points_mask[:3] = True
        obs.peds[:2] = [[1e6, 1e6, -1e6, 0.0], [1.5, 0.0, 1e6, 1e6]]
        obs.peds_mask[:2] = True
        obs.goal[:] = obs.subgoal[:] = [1e6, -1e6]
    elif case == "duplicates on the robot":
        obs.points[:] = 0.0
        obs.points_mask[:] = True
        obs.peds[:] = [0.0, 0.0, 0.5, 0.0]
        obs.peds_mask[:] = True
    elif case == "wall touching ahead":
        obs.points[:21] = np.stack([np.full(21, 0.2), np.linspace(-1, 1, 21)], axis=1)
        obs.points_mask[:21] = True
    elif case == "zero heading, subgoal and goal at the robot":
        obs.heading[:] = obs.subgoal[:] = obs.goal[:] = 0.0
    elif case == "over-speed":
        obs.velocity[:] = [25.0, 3.0]
        obs.acceleration[:] = [1e6, -1e6]
    else:
        raise KeyError(case)
    return obs


CASES = ["nan points and tracks", "huge coordinates", "duplicates on the robot", "wall touching ahead",
         "zero heading, subgoal and goal at the robot", "over-speed"]


# ---------------------------------------------------------------------------------------------- checks
def check_plan(plan: Plan, where: str) -> None:
    """A plan the controller can follow: finite coefficients, waypoints, candidates and command; a bool flag."""
    assert isinstance(plan, Plan), where
    assert isinstance(plan.safe, (bool, np.bool_)), f"{where}: safe={plan.safe!r}"
    coeffs, waypoints = np.asarray(plan.coeffs), np.asarray(plan.waypoints)
    assert coeffs.shape == (2, DEFAULT_BASIS.num_coeffs) and np.isfinite(coeffs).all(), f"{where}: coeffs {coeffs}"
    assert waypoints.ndim == 2 and waypoints.shape[1] == 2 and np.isfinite(waypoints).all(), f"{where}: waypoints"
    if plan.candidates is not None:
        assert np.isfinite(plan.candidates).all(), f"{where}: candidates"
    if plan.command is not None:
        assert len(plan.command) == 2 and np.isfinite(plan.command).all(), f"{where}: command {plan.command}"
    v, w = CONTROLLER.command(plan)
    robot = CONTROLLER.robot
    assert 0.0 <= v <= robot.v_max and abs(w) <= robot.omega_max, f"{where}: command ({v}, {w})"
    assert not CONTROLLER.last_reason.startswith(("bad", "non-finite")), f"{where}: {CONTROLLER.last_reason}"
    if not plan.safe and not plan.evasive:  # an unsafe plan brakes, unless it is a deliberate evasion
        assert (v, w) == (0.0, 0.0)


def run_planner(name: str, obs: Observation, where: str) -> Plan:
    p = planner(name)
    p.reset()
    plan = p.plan(obs)
    check_plan(plan, where)
    if name not in FLOW:  # the second cycle uses the state of the first (cem's warm start, the last turn rate)
        check_plan(p.plan(obs), where + " (second cycle)")
    return plan


# ---------------------------------------------------------------------------------------------- tests
@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("name", PLANNERS)
def test_named_odd_observations_give_finite_plans(name, case):
    run_planner(name, named_observation(case), f"{name} on {case}")


@pytest.mark.parametrize("name", PLANNERS)
def test_fuzzed_valid_observations_give_finite_plans(name):
    @fuzz_settings(name)
    @given(observation_fields())
    def check(fields):
        run_planner(name, Observation(**fields), name)

    check()


@pytest.mark.parametrize("name", PLANNERS)
def test_fuzzed_nonfinite_robot_state_is_a_clean_error(name):
    @fuzz_settings(name)
    @given(observation_fields(), st.sampled_from(ROBOT_STATE), st.integers(0, 1), st.sampled_from(NONFINITE))
    def check(fields, field, index, bad):
        fields = {k: np.asarray(v, np.float64) for k, v in fields.items()}
        fields[field][index] = bad
        obs = Observation(**fields)  # a well-formed observation, ...
        with pytest.raises(CrowdFMError, match=field):  # ... which no planner can plan from
            planner(name).plan(obs)

    check()


def zero_size(obs: Observation, sets: tuple[str, ...]) -> Observation:
    """`obs` with each of `sets` ("points", "peds") replaced by a set with zero slots."""
    fields = obs.as_dict()
    for key in sets:
        fields.update({key: np.zeros((0, fields[key].shape[1])), f"{key}_mask": np.zeros(0, bool)})
    return Observation(**fields)


def plan_fresh(name: str, obs: Observation) -> Plan:
    p = planner(name)
    p.reset()
    return p.plan(obs)


@pytest.mark.parametrize("sets", [("points",), ("peds",), ("points", "peds")], ids="+".join)
@pytest.mark.parametrize("name", PLANNERS)
def test_zero_size_sets_plan_exactly_like_fully_masked_ones_in_free_space(name, sets):
    """No obstacle at all, given as zero-size sets or as fully masked ones: the same plan, bit for bit (every
    obstacle term is then an exact zero or +inf, whatever the number of slots)."""
    a = plan_fresh(name, Observation.empty(velocity=(0.5, 0.0)))
    b = plan_fresh(name, zero_size(Observation.empty(velocity=(0.5, 0.0)), sets))
    check_plan(a, f"{name}, all masked")
    check_plan(b, f"{name}, zero-size {sets}")
    assert a.safe == b.safe and a.command == b.command and a.chosen == b.chosen
    np.testing.assert_array_equal(b.coeffs, a.coeffs)


@pytest.mark.parametrize("zero", ["points", "peds"])
@pytest.mark.parametrize("name", [n for n in PLANNERS if n != "cem"])
def test_zero_size_set_plans_like_a_fully_masked_one_beside_real_obstacles(name, zero):
    """One set zero-size, the other real: the same plan as with that set fully masked, to rounding. The flow planners
    draw the same candidates (the encoder, the guidance and the projection see the same obstacles); the costs may
    differ in the last bit (sums over more slots), so the chosen candidate need only be one of the cheapest. (cem is
    left out: its elite selection feeds each iteration, so a last-bit tie could change its whole search.)"""
    masked = named_observation("nan points and tracks")
    (masked.points_mask if zero == "points" else masked.peds_mask)[:] = False
    a, b = plan_fresh(name, masked), plan_fresh(name, zero_size(masked, (zero,)))
    check_plan(b, f"{name}, zero-size {zero}")
    if a.command is not None or b.command is not None:
        np.testing.assert_allclose(b.command, a.command, atol=1e-5)
    if a.candidates is not None:
        np.testing.assert_allclose(b.candidates, a.candidates, atol=1e-5)
        np.testing.assert_allclose(b.costs, a.costs, rtol=1e-5, atol=1e-5)
        assert a.costs[b.chosen] <= a.costs[a.chosen] + 1e-5 * (1 + abs(a.costs[a.chosen]))
    else:
        np.testing.assert_allclose(b.coeffs, a.coeffs, atol=1e-4)


@pytest.mark.parametrize("name", PLANNERS)
def test_more_track_slots_than_the_flow_encoder_has_are_valid(name):
    """An observation may carry any number of track slots; with more than the encoder's 10, still a finite plan."""
    obs = Observation.empty(num_peds=NUM_PEDS + 5, velocity=(0.5, 0.0))
    obs.peds[:] = np.stack([np.linspace(2.0, 9.0, NUM_PEDS + 5), np.linspace(-3.0, 3.0, NUM_PEDS + 5),
                            np.zeros(NUM_PEDS + 5), np.full(NUM_PEDS + 5, -0.3)], axis=1)
    obs.peds_mask[:] = True
    run_planner(name, obs, f"{name} with {NUM_PEDS + 5} tracks")


BAD_FIELDS = [
    ("velocity", np.array(["a", "b"])), ("velocity", [[1.0, 2.0], [3.0]]), ("goal", [1 + 2j, 0]), ("goal", None),
    ("heading", object()), ("points", np.full((3, 2), "x")), ("points_mask", np.full(100, 0.5)),
    ("peds_mask", np.full(10, np.nan)), ("acceleration", {"x": 1}),
    ("points", np.zeros((3, 3))), ("points_mask", np.zeros(7, bool)), ("peds", np.zeros(4)), ("velocity", np.zeros(3)),
]


@pytest.mark.parametrize("field, value", BAD_FIELDS, ids=[f"{f}-{i}" for i, (f, _) in enumerate(BAD_FIELDS)])
def test_bad_observation_fields_are_one_line_errors_naming_the_field(field, value):
    fields = Observation.empty().as_dict()
    fields[field] = value
    with pytest.raises(CrowdFMError, match=field) as err:
        Observation(**fields)
    assert "\n" not in str(err.value)


def test_masks_accept_integers_and_floats_of_zero_and_one():
    obs = Observation.empty()
    obs.points[:2] = [[1.0, 0.0], [2.0, 0.0]]
    fields = obs.as_dict()
    fields["points_mask"] = np.r_[1, 1, np.zeros(98, int)]
    fields["peds_mask"] = np.zeros(10)
    out = Observation(**fields)
    assert out.points_mask.dtype == bool and out.points_mask.sum() == 2 and not out.peds_mask.any()
