import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import CrowdFMError
from crowdfm.observation import Observation
from crowdfm.planning.base import Plan, make_planner
from crowdfm.errors import ConfigError
from crowdfm.planning.controller import Controller
from crowdfm.robot import RobotSpec
from crowdfm.sim.robot import Robot
from crowdfm.trajectory import DEFAULT_BASIS


def test_unicycle_arc_closed_form():
    r = Robot(RobotSpec(a_max=100, alpha_max=100))
    r.step(1.0, 0.5, 1.0)  # arc of radius 2 through angle 0.5
    np.testing.assert_allclose(r.pose, [2 * np.sin(0.5), 2 * (1 - np.cos(0.5)), 0.5], atol=1e-12)


@given(st.floats(-5, 5), st.floats(-5, 5))
@settings(max_examples=50, deadline=None)
def test_limits_respected(v, w):
    cfg = RobotSpec()
    r = Robot(cfg)
    r.step(v, w, 0.1)
    assert 0 <= r.v <= cfg.a_max * 0.1 + 1e-12
    assert abs(r.omega) <= cfg.alpha_max * 0.1 + 1e-12


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nonfinite_action_is_error(bad):
    with pytest.raises(CrowdFMError, match="action must be finite"):
        Robot().step(bad, 0.0, 0.1)


def _plan_line(vx, vy):
    c = DEFAULT_BASIS.straight_line(np.zeros(2), np.array([vx, vy]))
    return Plan(coeffs=c, waypoints=DEFAULT_BASIS.positions(c))


def test_controller_tracks_straight_and_turns():
    ctl = Controller()
    v, w = ctl.command(_plan_line(0.8, 0.0))
    assert v == pytest.approx(0.8, abs=1e-6) and w == pytest.approx(0.0, abs=1e-9)
    v, w = ctl.command(_plan_line(0.5, 0.5))
    assert w > 0.1  # target to the left
    v, w = ctl.command(_plan_line(-0.5, 0.1))
    assert v == 0.0 and w > 0  # behind: turn in place


def test_controller_brakes_on_unsafe_plan_and_applies_command():
    ctl = Controller()
    p = _plan_line(1.0, 0.0)
    p.safe = False
    assert ctl.command(p) == (0.0, 0.0)
    p.command = (1.0, 0.0)
    assert ctl.command(p) == (0.0, 0.0)  # unsafe brakes even when the plan carries a command
    p.safe, p.command = True, (5.0, -9.0)
    assert ctl.command(p) == (1.0, -1.5)


def test_unknown_planner_lists_known():
    with pytest.raises(ConfigError, match="unknown planner 'nope'"):
        make_planner("nope")


def test_observation_sanitized_masks_nonfinite_points_and_rejects_bad_state():
    obs = Observation.empty()
    obs.points[0] = [np.nan, 1.0]
    obs.points_mask[0] = True
    obs.points[1] = [1.0, 1.0]
    obs.points_mask[1] = True
    clean = obs.sanitized()
    assert not clean.points_mask[0] and clean.points_mask[1]
    obs.velocity[0] = np.inf
    with pytest.raises(CrowdFMError, match="velocity"):
        obs.sanitized()


NAN, INF = float("nan"), float("inf")


def _line_coeffs(vx, vy):
    return DEFAULT_BASIS.straight_line(np.zeros(2), np.array([vx, vy]))


@pytest.mark.parametrize("command, reason", [
    ((NAN, 0.0), "bad command"), ((0.5, NAN), "bad command"), ((INF, 0.0), "bad command"), ((0.5, -INF), "bad command"),
    ((0.5,), "bad command"), ((0.5, 0.0, 1.0), "bad command"), (0.5, "bad command"), ((), "bad command"),
    (("0.5", "0"), "bad command"), ((0.5, None), "bad command"), ([[0.5, 0.0]], "bad command"),
    ((0.5 + 1j, 0.0), "bad command"), ("ab", "bad command"), (((0.5, 1), 0.0), "bad command"),
    (np.array([0.5, 0.2], np.float32), "command"), ((1, 0), "command"), ((1e300, -1e300), "command"),
])
def test_controller_brakes_on_malformed_commands(command, reason):
    ctl = Controller()
    v, w = ctl.command(Plan(coeffs=_line_coeffs(1.0, 0.0), waypoints=np.zeros((50, 2)), command=command))
    assert ctl.last_reason == reason
    if reason == "command":
        want = np.clip(np.asarray(command, np.float64), [0.0, -1.5], [1.0, 1.5])
        assert (v, w) == (float(want[0]), float(want[1]))
    else:
        assert (v, w) == (0.0, 0.0)


@pytest.mark.parametrize("mutate", [
    lambda c: c.__setitem__((0, 3), NAN), lambda c: c.__setitem__((1, 0), INF), lambda c: c.fill(NAN),
])
def test_controller_brakes_on_nonfinite_coefficients(mutate):
    ctl = Controller()
    coeffs = _line_coeffs(1.0, 0.0)
    mutate(coeffs)
    assert ctl.command(Plan(coeffs=coeffs, waypoints=np.zeros((50, 2)))) == (0.0, 0.0)
    assert ctl.last_reason == "bad coeffs"


@pytest.mark.parametrize("coeffs", [
    np.zeros((2, 10)), np.zeros((11, 2)), np.zeros(22), np.zeros((1, 2, 11)), np.array("x"), None,
    np.full((2, 11), "1.0"), [[0.0] * 11, [0.0] * 10], np.zeros((2, 11), complex),
])
def test_controller_brakes_on_malformed_coefficients(coeffs):
    ctl = Controller()
    assert ctl.command(Plan(coeffs=coeffs, waypoints=np.zeros((50, 2)))) == (0.0, 0.0)
    assert ctl.last_reason == "bad coeffs"


def test_controller_brakes_on_overflowing_coefficients():
    """Finite coefficients whose pursuit target overflows float64 brake instead of returning inf or NaN."""
    ctl = Controller()
    coeffs = _line_coeffs(1.0, 0.0)
    coeffs[:, 1:] = 1e308
    assert ctl.command(Plan(coeffs=coeffs, waypoints=np.zeros((50, 2)))) == (0.0, 0.0)
    assert ctl.last_reason == "non-finite"


@pytest.mark.parametrize("safe", [np.array([True, True]), "yes", None, 1])
def test_controller_brakes_on_a_safe_flag_that_is_not_a_bool(safe):
    ctl = Controller()
    assert ctl.command(Plan(coeffs=_line_coeffs(1.0, 0.0), waypoints=np.zeros((50, 2)), safe=safe)) == (0.0, 0.0)
    assert ctl.last_reason == "bad safe"


def test_controller_brakes_on_something_that_is_not_a_plan():
    ctl = Controller()
    for junk in (None, 3, "plan", {"safe": True}):
        assert ctl.command(junk) == (0.0, 0.0) and ctl.last_reason == "bad plan"


def test_controller_reasons_on_ordinary_plans():
    ctl = Controller()
    ctl.command(_plan_line(0.8, 0.0))
    assert ctl.last_reason == "track"
    ctl.command(_plan_line(-0.5, 0.1))
    assert ctl.last_reason == "turn"
    assert ctl.command(_plan_line(0.0, 0.0)) == (0.0, 0.0) and ctl.last_reason == "arrived"
    p = _plan_line(1.0, 0.0)
    p.safe = np.bool_(False)
    assert ctl.command(p) == (0.0, 0.0) and ctl.last_reason == "unsafe"
    p.safe = np.bool_(True)
    ctl.command(p)
    assert ctl.last_reason == "track"


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=22, max_size=22),
    st.one_of(st.none(), st.tuples(st.floats(allow_nan=True, allow_infinity=True), st.floats(allow_nan=True, allow_infinity=True))),
    st.booleans(),
)
def test_controller_output_is_always_finite_and_limited(values, command, safe):
    ctl = Controller()
    plan = Plan(coeffs=np.array(values).reshape(2, 11), waypoints=np.zeros((50, 2)), safe=safe, command=command)
    v, w = ctl.command(plan)
    assert type(v) is float and type(w) is float
    assert 0.0 <= v <= ctl.robot.v_max and abs(w) <= ctl.robot.omega_max
    if not safe or ctl.last_reason.startswith(("bad", "non-finite")):
        assert (v, w) == (0.0, 0.0)


def test_an_unsafe_evasive_plan_is_followed_and_an_unsafe_plain_one_brakes():
    """`Plan.evasive` marks a deliberate escape chosen over stopping: the controller tracks it even though it is
    not contact-free over the first second; the same plan without the mark brakes."""
    from crowdfm.planning.base import Plan
    from crowdfm.planning.controller import Controller
    from crowdfm.trajectory import DEFAULT_BASIS

    coeffs = DEFAULT_BASIS.straight_line((0.0, 0.0), (0.6, 0.3))
    plan = Plan(coeffs=coeffs, waypoints=DEFAULT_BASIS.positions(coeffs), safe=False)
    ctl = Controller()
    assert ctl.command(plan) == (0.0, 0.0) and ctl.last_reason == "unsafe"
    plan.evasive = True
    v, w = ctl.command(plan)
    assert ctl.last_reason == "evade" and v > 0.3 and w > 0  # drives along it, turning left
    plan.evasive = "yes"  # not a bool: no escape hatch
    assert ctl.command(plan) == (0.0, 0.0)
