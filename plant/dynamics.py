"""Vehicle dynamics and their discretisations (SPEC §1).

State `x = [s, v]` (m, m/s): deviation from the vehicle's slot in the formation moving at
the cruise speed. Continuous model `dx/dt = A x + b (u + f(x))` with
`A = [[0, 1], [a1, a2]]`, `b = [0, b1]`, `u` in m/s^2 (per unit of b1).

Two discretisations at the period T:

* `zoh`: what the controllers predict with, from the matrix exponential of the augmented
  matrix `[[A, b], [0, 0]] T` (no inverse of A needed; the paper's `A^-1 (A_k - I) b`
  fails for singular A).
* `trapezoid_step`: what the plant integrates, the trapezoidal rule, implicit where `f != 0`.

Pure functions over numpy arrays: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

Uncertainty = Callable[[np.ndarray], float]


@dataclass(frozen=True)
class VehicleModel:
    """Linear part of one vehicle's longitudinal model, `A = [[0, 1], [a1, a2]]`, `b = [0, b1]`."""

    a1: float
    a2: float
    b1: float

    @property
    def A(self) -> np.ndarray:
        return np.array([[0.0, 1.0], [self.a1, self.a2]])

    @property
    def b(self) -> np.ndarray:
        return np.array([0.0, self.b1])


@dataclass(frozen=True)
class Discrete:
    """`x+ = Ad x + Bd u` (Bd has shape (2,): one scalar input)."""

    Ad: np.ndarray
    Bd: np.ndarray


def zoh(model: VehicleModel, T: float) -> Discrete:
    """Zero-order-hold discretisation: `expm([[A, b], [0, 0]] T) = [[Ad, Bd], [0, 1]]`."""
    M = np.zeros((3, 3))
    M[:2, :2] = model.A
    M[:2, 2] = model.b
    E = _expm(M * T)
    return Discrete(Ad=E[:2, :2], Bd=E[:2, 2].copy())


TAYLOR_NORM = 4.0  # above this 1-norm, scipy's expm: that many squarings would cost accuracy


def _expm(M: np.ndarray) -> np.ndarray:
    """`e^M` for a discretisation's small matrix (3 x 3, 1-norm about 0.1-1 at T = 0.1 s):
    the Taylor series to degree 18 of `M / 2^s`, scaled to a 1-norm at most 1/2 (the
    truncation below 1e-22), squared s times. scipy.linalg.expm (Pade) beyond
    TAYLOR_NORM; here it would cost every run's start a quarter of a second for its
    import. The tests hold it against scipy's discretisation."""
    norm = float(np.abs(M).sum(axis=0).max())
    if norm > TAYLOR_NORM:
        from scipy.linalg import expm

        return expm(M)
    s = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    A = M / 2.0**s
    E = term = np.eye(M.shape[0])
    for k in range(1, 19):
        term = term @ A / k
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


def tustin(model: VehicleModel, T: float) -> Discrete:
    """Trapezoidal (bilinear) state update for an input held over the period:
    `x+ = (I - AT/2)^-1 ((I + AT/2) x + b T u)`."""
    I = np.eye(2)
    left = np.linalg.inv(I - model.A * T / 2.0)
    return Discrete(Ad=left @ (I + model.A * T / 2.0), Bd=left @ model.b * T)


def trapezoid_step(
    model: VehicleModel,
    x: np.ndarray,
    u: float,
    h: float,
    f: Uncertainty | None = None,
    tol: float = 1e-12,
    max_iter: int = 50,
) -> np.ndarray:
    """One trapezoidal step of length h with input u held: solves
    `x+ = x + h/2 (F(x) + F(x+))`, `F(x) = A x + b (u + f(x))`.

    Closed form for f = None; Newton's method on the 2x2 residual otherwise (finite-
    difference Jacobian of f, exact for the linear part). Raises `ArithmeticError` when
    Newton does not converge (a diverging run, reported by the caller).
    """
    if f is None:
        # the 2x2 system `(I - A h/2) x+ = (I + A h/2) x + b h u` solved in closed form
        a1, a2, k = model.a1, model.a2, h / 2.0
        s, v = float(x[0]), float(x[1])
        r1 = s + k * v
        r2 = v + k * (a1 * s + a2 * v) + model.b1 * h * u
        det = (1.0 - k * a2) - k * k * a1
        return np.array([((1.0 - k * a2) * r1 + k * r2) / det, (r2 + k * a1 * r1) / det])
    A, b = model.A, model.b
    I = np.eye(2)
    Fx = A @ x + b * (u + f(x))
    y = x + h * Fx  # explicit Euler as the first guess
    for _ in range(max_iter):
        Fy = A @ y + b * (u + f(y))
        res = y - x - h / 2.0 * (Fx + Fy)
        J = I - h / 2.0 * (A + np.outer(b, _grad(f, y)))
        dy = np.linalg.solve(J, res)
        y = y - dy
        if np.max(np.abs(dy)) <= tol * (1.0 + np.max(np.abs(y))):
            return y
    raise ArithmeticError("implicit trapezoidal step did not converge")


def _grad(f: Uncertainty, x: np.ndarray) -> np.ndarray:
    eps = 1e-7 * (1.0 + np.abs(x))
    g = np.empty(2)
    for k in range(2):
        e = np.zeros(2)
        e[k] = eps[k]
        g[k] = (f(x + e) - f(x - e)) / (2.0 * eps[k])
    return g


def integrate_period(
    model: VehicleModel,
    x: np.ndarray,
    pieces: list[tuple[float, float]],
    f: Uncertainty | None = None,
) -> np.ndarray:
    """Integrate one sampling period made of consecutive pieces `(duration, u)`.

    A command that arrives inside the period splits it: the old input up to the arrival
    instant, the new one after it (SPEC §1). Pieces of zero length are skipped.
    """
    for h, u in pieces:
        if h > 0.0:
            x = trapezoid_step(model, x, u, h, f)
    return x


def make_uncertainty(kind: str, gain: float) -> Uncertainty | None:
    """Matched uncertainty `f(x)` by name: `none`, `sin` (`gain sin(s)`) or `drag`
    (`gain v |v|`)."""
    if kind == "none" or gain == 0.0:
        return None
    if kind == "sin":
        return lambda x: gain * float(np.sin(x[0]))
    if kind == "drag":
        return lambda x: gain * float(x[1] * abs(x[1]))
    raise ValueError(f"unknown uncertainty kind {kind!r}")
