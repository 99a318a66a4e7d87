"""String stability over frequency, from a run's log (Ploeg, van de Wouw and Nijmeijer,
"Lp string stability of cascaded systems", IEEE TCST 2014): with the leader's speed a sine
of a known frequency, every signal of a linear platoon settles to a sine of that frequency,
and the ratio of two vehicles' complex amplitudes is the transfer function between them
there, `Gamma_i(jw)`.

The amplitude of a signal is fitted by least squares on `cos(w t)`, `sin(w t)` and a
constant over the window after the transient (the last whole periods of the run). Signals:

* `spacing`: the spacing error `e_i = s_{i-1} - s_i` (m), vehicles 1..N-1; the pairs i-1 -> i
  for i >= 2 (the first follower's error is the response to the leader, as in that work).
* `acceleration`: `(v(k+1) - v(k)) / dt`, the acceleration over a period (for a double
  integrator, `b1 u`: the input), vehicles 0..N-1; the pairs i-1 -> i for i >= 1.

The platoon is string stable at a frequency when every pair's gain is at most 1; over a
band, when every pair's peak is. How well a sine explains a signal (R^2 of the fit) tells a
linear response (1 to round-off) from a nonlinear one, such as a controller that switches
between solutions: there the gain is the first harmonic's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SIGNALS = ("spacing", "acceleration")


def phasor(t: np.ndarray, y: np.ndarray, freq_hz: float) -> complex:
    """The complex amplitude `P` of `y(t) ~ Re(P exp(j w t)) + c` by least squares."""
    return fit(t, y, freq_hz)[0]


def fit(t: np.ndarray, y: np.ndarray, freq_hz: float) -> tuple[complex, float]:
    """`phasor`, and the share of y's variance the sine explains (R^2: 1 for a response
    that is a sine of that frequency, less for a nonlinear one; 1 for a y that is constant)."""
    w = 2 * np.pi * freq_hz
    design = np.stack([np.cos(w * t), np.sin(w * t), np.ones_like(t)], axis=1)
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    total = float(np.sum((y - y.mean()) ** 2))
    left = float(np.sum((y - design @ coef) ** 2))
    return complex(coef[0], -coef[1]), 1.0 if total == 0 else max(0.0, 1.0 - left / total)


def fit_window(t: np.ndarray, freq_hz: float, transient_s: float) -> np.ndarray:
    """The samples to fit: after `transient_s`, the last whole periods of the run (at
    least one)."""
    span = t[-1] - transient_s
    periods = max(1, int(np.floor(span * freq_hz + 1e-9)))
    return t >= t[-1] - periods / freq_hz - 1e-9


@dataclass(frozen=True)
class Response:
    """One run's fitted amplitudes: per signal, one complex amplitude per vehicle (None where
    the signal has none: the leader's spacing error)."""

    freq_hz: float
    amplitudes: dict[str, list[complex | None]]
    fits: dict[str, list[float | None]]  # per signal and vehicle: R^2 of the sine (`fit`)

    def pair_fit(self, signal: str, i: int) -> float | None:
        """How sine-like the pair i-1 -> i is: the lower R^2 of the two vehicles."""
        both = [f for f in self.fits[signal][i - 1:i + 1] if f is not None]
        return min(both) if both else None

    def gains(self, signal: str) -> list[tuple[int, float | None]]:
        """`(i, |Gamma_i|)` for each pair i-1 -> i of the signal; None where the
        predecessor's amplitude is zero."""
        amp = self.amplitudes[signal]
        first = 2 if signal == "spacing" else 1
        out = []
        for i in range(first, len(amp)):
            prev, cur = amp[i - 1], amp[i]
            out.append((i, None if prev is None or cur is None or abs(prev) == 0 else abs(cur) / abs(prev)))
        return out


def response(t: np.ndarray, x: np.ndarray, freq_hz: float, transient_s: float) -> Response:
    """The fitted amplitudes of a run: times `t` (T,) and states `x` (T, N, 2)."""
    ok = np.all(np.isfinite(x.reshape(len(t), -1)), axis=1)
    t, x = t[ok], x[ok]
    dt = float(np.median(np.diff(t)))
    win = fit_window(t, freq_hz, transient_s)
    s, v = x[:, :, 0], x[:, :, 1]
    n = x.shape[1]
    spacing = [None] + [fit(t[win], (s[:, i - 1] - s[:, i])[win], freq_hz) for i in range(1, n)]
    acc = np.diff(v, axis=0) / dt
    ta, wa = t[:-1], win[:-1]
    acceleration = [fit(ta[wa], acc[wa, i], freq_hz) for i in range(n)]
    fitted = {"spacing": spacing, "acceleration": acceleration}
    return Response(freq_hz, {k: [None if f is None else f[0] for f in v] for k, v in fitted.items()},
                    {k: [None if f is None else f[1] for f in v] for k, v in fitted.items()})
