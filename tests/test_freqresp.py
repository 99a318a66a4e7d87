"""String stability over frequency: `coopcruise string-stability` against the closed form of
the linear consensus law on double integrators, and the fit against known sines."""

import csv

import numpy as np
import pytest

from coopcruise.tools.cli import main
from coopcruise.tools.freqresp import phasor


T, KP, KD = 0.1, 1.0, 2.0


def gamma(f_hz: float) -> complex:
    """Vehicle to vehicle transfer function of the sampled consensus law at frequency f.

    With a1 = a2 = 0 the plant's Tustin step is the exact double integrator,
    `x+ = F x + g a` (F = [[1, T], [0, 1]], g = [T^2/2, T], a = b1 u), and the law, with the
    predecessor's plan exact on an ideal network, is `a_i = K (x_{i-1} - x_i)`, K = [kp, kd].
    So `x_i = (zI - F + gK)^-1 g K x_{i-1}`: every vehicle's `K x` (and so its position,
    spacing error and acceleration) is the predecessor's times `K (zI - F + gK)^-1 g` at
    z = exp(j w T). The 2 x 2 inverse is written out."""
    z = np.exp(2j * np.pi * f_hz * T)
    m11, m12 = z - 1 + T * T / 2 * KP, -T + T * T / 2 * KD
    m21, m22 = T * KP, z - 1 + T * KD
    det = m11 * m22 - m12 * m21
    g1, g2 = T * T / 2, T
    w1 = (m22 * g1 - m12 * g2) / det
    w2 = (-m21 * g1 + m11 * g2) / det
    return KP * w1 + KD * w2


def _scenario(tmp_path, b1s=(1.0, 0.5, 2.0, 1.0, 1.5)):
    path = tmp_path / "consensus.toml"
    path.write_text('name = "consensus"\ndt = 0.1\n[controller]\nkind = "linear-consensus"\n[graph]\ntopology = "pf"\n'
                    + "".join(f"[[vehicles]]\na1 = 0\na2 = 0\nb1 = {b}\nx0 = [0, 0]\n" for b in b1s))
    return path


def _gains(out) -> list[dict]:
    with (out / "gains.csv").open() as f:
        return list(csv.DictReader(f))


@pytest.mark.procs
def test_string_stability_of_the_linear_law_is_its_closed_form_within_1_percent(tmp_path, capsys):
    out = tmp_path / "ss"
    assert main(["string-stability", str(_scenario(tmp_path)), "--freqs", "0.1:0.7:0.3", "--out", str(out),
                 "--quiet"]) == 0
    rows = _gains(out)
    assert {(r["signal"], r["pair"]) for r in rows} == {("spacing", "1->2"), ("spacing", "2->3"), ("spacing", "3->4"),
                                                        ("acceleration", "0->1"), ("acceleration", "1->2"),
                                                        ("acceleration", "2->3"), ("acceleration", "3->4")}
    assert sorted({float(r["freq_hz"]) for r in rows}) == pytest.approx([0.1, 0.4, 0.7])
    for r in rows:
        assert float(r["gain"]) == pytest.approx(abs(gamma(float(r["freq_hz"]))), rel=0.01), r
        assert float(r["fit_r2"]) > 0.999  # a linear law: every response a sine
    # the closed form peaks above 1 at 0.1 Hz (1.16): not string stable, and the report says so
    assert abs(gamma(0.1)) > 1
    said = capsys.readouterr().out
    assert "not string stable" in said
    report = (out / "report.md").read_text()
    assert "not string stable" in report and "![magnitude](magnitude.png)" in report
    assert (out / "magnitude.png").stat().st_size > 10_000 and (out / "runs" / "metrics.csv").exists()
    with (out / "peaks.csv").open() as f:
        peaks = list(csv.DictReader(f))
    assert all(float(p["at_hz"]) == pytest.approx(0.1) for p in peaks)


@pytest.mark.procs
def test_above_its_peak_the_linear_law_is_string_stable(tmp_path, capsys):
    assert all(abs(gamma(f)) < 1 for f in (0.5, 0.8))
    out = tmp_path / "ss"
    assert main(["string-stability", str(_scenario(tmp_path, (1.0, 1.0, 1.0))), "--freqs", "0.5,0.8", "--transient",
                 "15", "--out", str(out), "--quiet"]) == 0
    assert "string-stability: string stable over the band" in capsys.readouterr().out
    assert all(float(r["gain"]) == pytest.approx(abs(gamma(float(r["freq_hz"]))), rel=0.01) for r in _gains(out))


@pytest.mark.parametrize("freqs", ["0:1:0.5", "a,b", "-0.2"])
def test_bad_frequencies_are_one_line_exit_2(tmp_path, capsys, freqs):
    assert main(["string-stability", "leader-brake", "--freqs", freqs, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--freqs" in err and err.count("\n") == 1 and not (tmp_path / "o").exists()


def test_the_fit_recovers_a_sine_of_known_frequency_from_its_samples():
    rng = np.random.default_rng(5)
    for _ in range(50):
        f = rng.uniform(0.05, 2.0)
        amp, phase, offset = rng.uniform(0.1, 5), rng.uniform(-np.pi, np.pi), rng.uniform(-3, 3)
        t = np.arange(0, 40, 0.1)
        y = amp * np.cos(2 * np.pi * f * t + phase) + offset
        p = phasor(t, y, f)
        assert abs(p) == pytest.approx(amp, rel=1e-9) and np.angle(p) == pytest.approx(phase, abs=1e-9)


@pytest.mark.procs
def test_the_python_api_gives_the_gains_as_a_table_with_the_peaks_and_verdict(tmp_path):
    import coopcruise as cc

    sc = cc.scenario(str(_scenario(tmp_path, (1.0, 2.0, 1.0))))
    table = cc.string_stability(sc, [0.3, 0.6], transient_s=15, jobs=1, progress=False)
    assert set(table["pair"]) == {"1->2", "0->1"} and len(table) == 2 * 3
    for _, r in table.iterrows():
        assert r["gain"] == pytest.approx(abs(gamma(r["freq_hz"])), rel=0.01)
    assert table.attrs["stable"] is bool(max(abs(gamma(0.3)), abs(gamma(0.6))) <= 1)
    assert table.attrs["folder"] is None  # a temporary folder, gone


def test_the_fit_says_how_much_of_a_signal_a_sine_explains():
    from coopcruise.tools.freqresp import fit

    t = np.arange(0, 40, 0.1)
    w = 2 * np.pi * 0.25
    assert fit(t, 3 * np.sin(w * t) + 1, 0.25)[1] == pytest.approx(1.0, abs=1e-12)
    square = np.sign(np.sin(w * t))  # its first harmonic holds 8 / pi^2 of its power
    assert fit(t, square, 0.25)[1] == pytest.approx(8 / np.pi**2, abs=0.02)


@pytest.mark.procs
@pytest.mark.slow
def test_string_stability_in_lockstep_emulation_is_the_closed_form_too(tmp_path):
    """`--engine emulate --clock lockstep`: every node its own process, the same gains."""
    out = tmp_path / "ss"
    assert main(["string-stability", str(_scenario(tmp_path, (1.0, 1.0, 2.0))), "--freqs", "0.5,1",
                 "--transient", "12", "--cycles", "2", "--engine", "emulate", "--clock", "lockstep", "--jobs", "1",
                 "--out", str(out), "--quiet"]) == 0
    rows = _gains(out)
    assert len(rows) == 2 * 3
    assert all(float(r["gain"]) == pytest.approx(abs(gamma(float(r["freq_hz"]))), rel=0.01) for r in rows)
