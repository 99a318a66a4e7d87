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
band, when every pair's peak is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SIGNALS = ("spacing", "acceleration")


def phasor(t: np.ndarray, y: np.ndarray, freq_hz: float) -> complex:
    """The complex amplitude `P` of `y(t) ~ Re(P exp(j w t)) + c` by least squares."""
    w = 2 * np.pi * freq_hz
    design = np.stack([np.cos(w * t), np.sin(w * t), np.ones_like(t)], axis=1)
    (a, b, _), *_ = np.linalg.lstsq(design, y, rcond=None)
    return complex(a, -b)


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
    spacing: list[complex | None] = [None] + [phasor(t[win], (s[:, i - 1] - s[:, i])[win], freq_hz)
                                              for i in range(1, n)]
    acc = np.diff(v, axis=0) / dt
    ta, wa = t[:-1], win[:-1]
    acceleration: list[complex | None] = [phasor(ta[wa], acc[wa, i], freq_hz) for i in range(n)]
    return Response(freq_hz, {"spacing": spacing, "acceleration": acceleration})
