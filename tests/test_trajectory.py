import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from crowdfm.errors import ConfigError
from crowdfm.trajectory import BernsteinBasis, bernstein_matrix

coeff_arrays = arrays(np.float64, (2, 11), elements=st.floats(-10, 10, allow_nan=False))


@pytest.mark.parametrize("order", [2, 5, 10])
def test_partition_of_unity_and_endpoints(order):
    b = BernsteinBasis(order=order, num_samples=37)
    np.testing.assert_allclose(b.P.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(b.Pdot.sum(axis=1), 0.0, atol=1e-10)
    np.testing.assert_allclose(b.Pddot.sum(axis=1), 0.0, atol=1e-9)
    assert b.P[0, 0] == 1.0 and b.P[-1, -1] == 1.0
    assert np.all(b.P >= 0)


def test_bernstein_against_closed_form_loop():
    tau = np.linspace(0, 1, 7)
    B = bernstein_matrix(4, tau)
    from math import comb

    for k, t in enumerate(tau):
        for i in range(5):
            assert B[k, i] == pytest.approx(comb(4, i) * t**i * (1 - t) ** (4 - i))


@given(coeff_arrays)
@settings(max_examples=30, deadline=None)
def test_derivatives_match_finite_differences(c):
    b = BernsteinBasis(horizon=4.0, num_samples=50)
    h = 1e-5
    tau = np.array([0.1, 0.37, 0.8])
    P0, Pd, Pdd = b.matrices_at(tau)
    Pp, Pm = b.matrices_at(tau + h)[0], b.matrices_at(tau - h)[0]
    # d/dt = d/dtau / T
    fd_vel = (Pp - Pm) @ c.T / (2 * h * b.horizon)
    fd_acc = (Pp - 2 * P0 + Pm) @ c.T / (h * b.horizon) ** 2
    np.testing.assert_allclose(Pd @ c.T, fd_vel, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(Pdd @ c.T, fd_acc, rtol=1e-3, atol=1e-3)


@given(coeff_arrays)
@settings(max_examples=30, deadline=None)
def test_fit_round_trip_is_near_identity(c):
    b = BernsteinBasis(smoothness=0.0)
    path = b.positions(c)
    c2 = b.fit(path)
    np.testing.assert_allclose(b.positions(c2), path, atol=1e-2 * (1 + np.abs(path).max()))


def test_fit_recovers_straight_line_exactly():
    b = BernsteinBasis()
    c = b.straight_line(np.array([1.0, -2.0]), np.array([0.5, 0.25]))
    pos = b.positions(c)
    np.testing.assert_allclose(pos, np.array([1.0, -2.0]) + np.outer(b.times, [0.5, 0.25]), atol=1e-12)
    np.testing.assert_allclose(b.velocities(c), np.tile([0.5, 0.25], (50, 1)), atol=1e-10)
    # a line has zero acceleration, so only the 1e-4 ridge term of the fit biases it (shrinks coefficients slightly)
    np.testing.assert_allclose(b.fit(pos), c, atol=2e-4)


def test_torch_matches_numpy():
    b = BernsteinBasis()
    c = np.random.default_rng(0).normal(size=(3, 2, 11))
    out = b.positions_torch(torch.tensor(c, dtype=torch.float64))
    np.testing.assert_allclose(out.numpy(), b.positions(c), atol=1e-12)


@pytest.mark.parametrize("kw", [{"order": 1}, {"horizon": 0.0}, {"horizon": float("nan")}, {"num_samples": 1}])
def test_bad_config_names_field(kw):
    with pytest.raises(ConfigError, match=next(iter(kw))):
        BernsteinBasis(**kw)


def test_fit_rejects_wrong_shape():
    with pytest.raises(ConfigError, match="path must have shape"):
        BernsteinBasis().fit(np.zeros((10, 2)))
