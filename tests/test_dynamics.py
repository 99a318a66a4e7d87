"""Discretisations against scipy, and the plant's piecewise integration against a fine ODE
solution (independent witnesses for SPEC §1)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.signal import cont2discrete

from coopcruise.plant.dynamics import (
    VehicleModel, integrate_period, make_uncertainty, trapezoid_step, tustin, zoh,
)

coef = st.floats(-3.0, 3.0, allow_nan=False)
gain = st.floats(0.2, 2.0) | st.floats(-2.0, -0.2)
period = st.floats(0.01, 0.5)


@pytest.mark.parametrize("method,ours", [("zoh", zoh), ("bilinear", tustin)])
@given(a1=coef, a2=coef, b1=gain, T=period)
def test_discretisation_matches_scipy(method, ours, a1, a2, b1, T):
    m = VehicleModel(a1, a2, b1)
    ad, bd, *_ = cont2discrete((m.A, m.b[:, None], np.eye(2), np.zeros((2, 1))), T, method=method)
    d = ours(m, T)
    assert np.allclose(d.Ad, ad, atol=1e-12, rtol=0)
    assert np.allclose(d.Bd, bd[:, 0], atol=1e-12, rtol=0)


@given(st.floats(0.01, 30.0))
def test_zoh_is_scipys_on_either_side_of_the_series_limit(T):
    """Up to TAYLOR_NORM the series, beyond it scipy's expm itself: the same to 1e-12."""
    m = VehicleModel(-1.5, -2.5, 1.0)
    ad, bd, *_ = cont2discrete((m.A, m.b[:, None], np.eye(2), np.zeros((2, 1))), T, method="zoh")
    d = zoh(m, T)
    assert np.allclose(d.Ad, ad, atol=1e-12, rtol=1e-12)
    assert np.allclose(d.Bd, bd[:, 0], atol=1e-12, rtol=1e-12)


def test_zoh_handles_singular_A():
    """a1 = 0 makes A singular: the paper's A^-1 formula fails, the augmented exponential
    gives the double-integrator-with-damping answer."""
    m = VehicleModel(0.0, 0.0, 1.0)
    d = zoh(m, 0.1)
    assert np.allclose(d.Ad, [[1, 0.1], [0, 1]])
    assert np.allclose(d.Bd, [0.005, 0.1])


@given(coef, coef, gain, st.floats(-5, 5), st.floats(-5, 5), st.floats(-10, 10))
def test_linear_trapezoid_step_is_tustin(a1, a2, b1, s, v, u):
    m = VehicleModel(a1, a2, b1)
    x = np.array([s, v])
    d = tustin(m, 0.1)
    assert np.allclose(trapezoid_step(m, x, u, 0.1), d.Ad @ x + d.Bd * u, atol=1e-12)


@pytest.mark.parametrize("kind,g", [("sin", 3.0), ("drag", 0.4)])
def test_implicit_trapezoid_solves_its_equation(kind, g):
    m = VehicleModel(-0.5, 1.0, 0.75)
    f = make_uncertainty(kind, g)
    x, u, h = np.array([1.3, -0.7]), 2.0, 0.1
    y = trapezoid_step(m, x, u, h, f)
    F = lambda z: m.A @ z + m.b * (u + f(z))  # noqa: E731
    assert np.allclose(y, x + h / 2 * (F(x) + F(y)), atol=1e-12)


def test_piecewise_period_tracks_the_ode():
    """An input that switches inside the period: the trapezoidal pieces agree with a fine
    ODE solution to second order in the step."""
    m = VehicleModel(-1.25, 1.0, 0.5)
    f = make_uncertainty("sin", 2.0)
    x0, T, theta, u0, u1 = np.array([1.0, 2.0]), 0.1, 0.37, -3.0, 5.0
    rhs = lambda t, z, u: m.A @ z + m.b * (u + f(z))  # noqa: E731
    a = solve_ivp(rhs, (0, theta * T), x0, args=(u0,), rtol=1e-12, atol=1e-12).y[:, -1]
    ref = solve_ivp(rhs, (theta * T, T), a, args=(u1,), rtol=1e-12, atol=1e-12).y[:, -1]
    got = integrate_period(m, x0, [(theta * T, u0), ((1 - theta) * T, u1)], f)
    assert np.max(np.abs(got - ref)) < 2e-4
    # the switch instant matters: applying u1 all period is clearly different
    whole = integrate_period(m, x0, [(T, u1)], f)
    assert np.max(np.abs(whole - ref)) > 10 * np.max(np.abs(got - ref))


def test_zero_length_piece_changes_nothing():
    m = VehicleModel(-0.25, -0.5, 1.0)
    x = np.array([0.4, -0.1])
    assert np.array_equal(integrate_period(m, x, [(0.0, 9.0), (0.1, 1.0)]), trapezoid_step(m, x, 1.0, 0.1))
