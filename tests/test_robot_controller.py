import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crowdfm.errors import CrowdFMError
from crowdfm.observation import Observation
from crowdfm.planning.base import Plan, make_planner
from crowdfm.errors import ConfigError
from crowdfm.planning.controller import Controller
from crowdfm.sim.robot import Robot, RobotConfig
from crowdfm.trajectory import DEFAULT_BASIS


def test_unicycle_arc_closed_form():
    r = Robot(RobotConfig(a_max=100, alpha_max=100))
    r.step(1.0, 0.5, 1.0)  # arc of radius 2 through angle 0.5
    np.testing.assert_allclose(r.pose, [2 * np.sin(0.5), 2 * (1 - np.cos(0.5)), 0.5], atol=1e-12)


@given(st.floats(-5, 5), st.floats(-5, 5))
@settings(max_examples=50, deadline=None)
def test_limits_respected(v, w):
    cfg = RobotConfig()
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
