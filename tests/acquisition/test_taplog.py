"""Tests of tapjump.acquisition.taplog on synthetic accelerometer traces with known taps.

Tolerances.  Each tap's gamma_max is the vertex of a parabola fitted to the top
of the pulse; with white noise of standard deviation sigma the fit's standard
error is about 1.5 sigma / sqrt(n) (n samples in the window) and the module
reports it as ``gamma_err`` / ``t_err_s``.  ``test_reported_errors_match_scatter``
checks those against the empirical scatter over 200 taps, and the other tests
then allow ``5 * err`` (a 5-sigma bound: a false failure about once in 10^6
taps) plus the model error of a parabola on a half-sine top (< 0.2 % of Gamma,
measured -0.02 % on a noiseless trace, bound 0.3 %) for Gamma, and half a
sample interval of slack for the time.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tapjump.errors import ParameterError, SequenceError
from tapjump.acquisition.taplog import G, G_N, TapDetection, align_taps, find_taps, read_taplog

FS = 10_000.0  # sampling rate, Hz
TAU = 5e-3  # pulse duration, s
PERIOD = 0.2  # tap period, s
NOISE_G = 0.02  # accelerometer noise, g
OFFSET_G = 1.0  # DC accelerometer at rest reads +1 g (baseline offset)


def make_trace(gammas, *, noise_g=NOISE_G, fs=FS, period=PERIOD, tau=TAU, drop=(),
               full_sine=False, seed=0):
    """Trace in m/s^2 with one downward half-sine pulse of amplitude Gamma*g per tap.

    Returns (t_s, a_ms2, true peak times of the kept taps, their Gamma).  With
    ``full_sine`` each tap is one period of a sine (upward push, then the
    deceleration lobe of the same amplitude) followed by decaying ringing.
    """
    rng = np.random.default_rng(seed)
    gammas = np.asarray(gammas, dtype=float)
    n = gammas.size
    t = np.arange(0.0, 0.1 + n * period + 0.1, 1 / fs)
    a = OFFSET_G * G_N + rng.normal(0.0, noise_g * G, t.size)
    t_on = 0.1 + np.arange(n) * period
    keep = np.ones(n, dtype=bool)
    keep[list(drop)] = False
    peaks = []
    for k in range(n):
        u = t - t_on[k]
        if full_sine:
            f = 1 / (2 * tau)
            m = (u >= 0) & (u < 1 / f)
            pulse = gammas[k] * G * np.sin(2 * np.pi * f * u[m])
            ring = (u >= 1 / f) & (u < 1 / f + 0.05)
            ringing = 0.3 * gammas[k] * G * np.exp(-(u[ring] - 1 / f) / 0.01) * np.sin(
                2 * np.pi * 300 * (u[ring] - 1 / f))
            peaks.append(t_on[k] + 0.75 / f)
        else:
            m = (u >= 0) & (u <= tau)
            pulse = -gammas[k] * G * np.sin(np.pi * u[m] / tau)
            peaks.append(t_on[k] + tau / 2)
        if keep[k]:
            a[m] += pulse
            if full_sine:
                a[ring] += ringing
    return t, a, np.array(peaks)[keep], gammas[keep]


def assert_taps(log, t_true, g_true):
    tab = log.table
    assert len(tab) == len(t_true)
    err_g = 5 * tab["gamma_err"].to_numpy() + 0.003 * g_true
    np.testing.assert_array_less(np.abs(tab["gamma"].to_numpy() - g_true), err_g)
    err_t = 5 * tab["t_err_s"].to_numpy() + 0.5 / FS
    np.testing.assert_array_less(np.abs(tab["t_s"].to_numpy() - t_true), err_t)
    np.testing.assert_array_equal(tab["lift_off"].to_numpy(), g_true > 1)


GAMMAS = np.random.default_rng(42).permutation(np.geomspace(0.5, 8.0, 20))


def test_known_taps_noise_and_offset():
    t, a, t_true, g_true = make_trace(GAMMAS)
    log = find_taps(t, a)
    assert list(log.table.columns[:3]) == ["tap", "slot", "t_s"]
    assert {"tap", "t_s", "gamma", "lift_off"} <= set(log.table.columns)
    np.testing.assert_array_equal(log.table["tap"], np.arange(20))
    assert_taps(log, t_true, g_true)
    # expected fit error: 1.5 sigma / sqrt(n), n ~ 2 * 0.15 * TAU * FS samples
    assert log.table["gamma_err"].max() < 1.5 * 1.5 * NOISE_G / np.sqrt(0.3 * TAU * FS)
    assert log.baseline_ms2 == pytest.approx(OFFSET_G * G_N, abs=3 * NOISE_G * G / 100)
    assert log.noise_ms2 == pytest.approx(NOISE_G * G, rel=0.05)
    assert log.period_s == pytest.approx(PERIOD, rel=1e-3)
    assert log.n_missing == 0 and len(log.gaps) == 0
    # sub-threshold taps are flagged, not dropped
    assert (~log.lift_off).sum() == (GAMMAS <= 1).sum() > 0
    assert "20 taps" in repr(log)


def test_reported_errors_match_scatter():
    """gamma_err and t_err_s agree with the scatter of 200 identical taps (within 20 %)."""
    t, a, t_true, g_true = make_trace(np.full(200, 2.0), period=0.02, noise_g=0.05, seed=3)
    log = find_taps(t, a)
    assert len(log) == 200
    dg = log.table["gamma"].to_numpy() - g_true
    dt = log.table["t_s"].to_numpy() - t_true
    assert np.std(dg) == pytest.approx(log.table["gamma_err"].mean(), rel=0.2)
    assert np.std(dt) == pytest.approx(log.table["t_err_s"].mean(), rel=0.2)
    assert abs(np.mean(dg)) < 4 * np.std(dg) / np.sqrt(200) + 0.003 * 2.0  # no bias


def test_noiseless_trace():
    t, a, t_true, g_true = make_trace(GAMMAS, noise_g=0.0)
    log = find_taps(t, a)
    assert_taps(log, t_true, g_true)
    np.testing.assert_allclose(log.gamma, g_true, rtol=2e-3)


def test_full_sine_taps_with_ringing_one_tap_each():
    """Push lobe, deceleration lobe and ringing above threshold make one tap each;
    Gamma is the deceleration lobe."""
    gam = np.random.default_rng(5).uniform(0.5, 8.0, 15)
    t, a, t_true, g_true = make_trace(gam, full_sine=True)
    log = find_taps(t, a)
    assert_taps(log, t_true, g_true)
    assert log.dead_time_s == pytest.approx(PERIOD / 2, rel=0.01)


def test_sample_peak_mode_is_biased_up():
    t, a, _, g_true = make_trace(np.full(20, 3.0), seed=7)
    fit = find_taps(t, a).gamma
    raw = find_taps(t, a, detection=TapDetection(peak="sample")).gamma
    assert np.mean(raw - g_true) > 1.0 * NOISE_G  # max of noisy samples: about +2 sigma
    assert abs(np.mean(fit - g_true)) < 0.005


def test_polarity_down():
    t, a, t_true, g_true = make_trace(GAMMAS[:8], seed=2)
    log = find_taps(t, 2 * OFFSET_G * G_N - a, detection=TapDetection(polarity="down"))
    assert_taps(log, t_true, g_true)


def test_missing_tap_is_reported_and_aligned():
    t, a, t_true, g_true = make_trace(GAMMAS, drop=[7])
    log = find_taps(t, a)
    assert len(log) == 19
    assert log.n_missing == 1
    gap = log.gaps.iloc[0]
    assert (gap["after_tap"], gap["n_missing"]) == (6, 1)
    assert gap["dt_s"] == pytest.approx(2 * PERIOD, rel=1e-3)
    np.testing.assert_array_equal(log.table["slot"], np.r_[0:7, 8:20])
    al = align_taps(log, list(range(21)))  # images 0..20: complete sequence
    assert list(al.columns[:1]) == ["tap"]
    assert {"tap", "gamma", "lift_off", "in_log", "in_images"} <= set(al.columns)
    assert al.attrs["offset"] == 1 and not al.attrs["offset_ambiguous"]
    np.testing.assert_array_equal(al["tap"], np.arange(1, 21))
    assert al.attrs["missing_in_log"] == [8]  # tap 8 = the 8th pulse (index 7)
    assert al.attrs["missing_in_images"] == []
    row = al.set_index("tap").loc[8]
    assert not row["in_log"] and row["in_images"] and np.isnan(row["gamma"])
    assert row["lift_off"] is pd.NA
    ok = al[al["in_log"]]
    np.testing.assert_allclose(ok["gamma"], g_true, atol=0.05)
    np.testing.assert_array_equal(ok["tap"], np.delete(np.arange(1, 21), 7))


def test_two_taps_missing_in_a_row():
    t, a, *_ = make_trace(np.full(12, 2.0), drop=[4, 5])
    log = find_taps(t, a)
    assert log.n_missing == 2 and log.table["slot"].iloc[-1] == 11


def test_missing_and_extra_image():
    t, a, _, g_true = make_trace(GAMMAS)
    log = find_taps(t, a)
    images = [i for i in range(22) if i != 5]  # image 5 lost, image 21 beyond the log
    al = align_taps(log, images)
    assert al.attrs["offset"] == 1
    assert al.attrs["missing_in_images"] == [5]
    assert al.attrs["missing_in_log"] == [21]
    r = al.set_index("tap")
    assert r.loc[5, "in_log"] and not r.loc[5, "in_images"]
    assert r.loc[5, "gamma"] == pytest.approx(g_true[4], abs=0.05)
    assert r.loc[21, "in_images"] and not r.loc[21, "in_log"]
    assert r["lift_off"].dtype == "boolean"


def test_offset_explicit_and_automatic():
    t, a, *_ = make_trace(np.full(10, 2.0), drop=[3])
    log = find_taps(t, a)
    # images of taps 100..110 with image 104 lost, where the log has its gap
    images = [i for i in range(100, 111) if i != 104]
    al = align_taps(log, images)
    assert al.attrs["offset"] == 101 and not al.attrs["offset_ambiguous"]
    # tap 100 happened (image 100 is after it) before the log started
    assert al.attrs["missing_in_images"] == [104] and al.attrs["missing_in_log"] == [100, 104]
    al2 = align_taps(log, images, offset=100)
    assert al2.attrs["offset"] == 100 and 110 in al2.attrs["missing_in_log"]
    # contiguous records: a shorter log fits anywhere -> 1 taken, flagged ambiguous
    log2 = find_taps(*make_trace(np.full(5, 2.0))[:2])
    al3 = align_taps(log2, range(0, 11))
    assert al3.attrs["offset"] == 1 and al3.attrs["offset_ambiguous"]


def test_missing_image_and_missing_log_tap_keep_offset_one():
    """The sequence starts at the beginning: offset 1, even though shifting the log
    by one would match one more tap (flagged)."""
    log = find_taps(*make_trace(np.full(6, 2.0), drop=[2])[:2])
    al = align_taps(log, [0, 1, 2, 3, 5, 6, 7])
    assert al.attrs["offset"] == 1 and al.attrs["offset_ambiguous"]
    assert al.attrs["missing_in_log"] == [3, 7] and al.attrs["missing_in_images"] == [4]


def test_align_accepts_sequence_object():
    class Seq:
        taps = np.arange(0, 6)

    log = find_taps(*make_trace(np.full(5, 2.0))[:2])
    al = align_taps(log, Seq())
    assert al["in_log"].all() and al["in_images"].all()


@pytest.mark.parametrize("bad, match", [
    ([0, 1, 1, 2], "repeated"), ([0, 1.5], "integer"), ([-1, 0, 1], "non-negative"),
    ("abc", "tap numbers"),
])
def test_align_bad_sequence_taps(bad, match):
    log = find_taps(*make_trace(np.full(3, 2.0))[:2])
    with pytest.raises(ParameterError, match=match):
        align_taps(log, bad)


def test_align_bad_offset():
    log = find_taps(*make_trace(np.full(3, 2.0))[:2])
    with pytest.raises(ParameterError, match="offset"):
        align_taps(log, [0, 1, 2, 3], offset=0)


# --------------------------------------------------------------------------- CSV and units

N_CSV = 6
CSV_GAMMAS = np.array([0.6, 1.5, 3.0, 0.8, 5.0, 2.0])


@pytest.fixture(scope="module")
def csv_trace():
    t, a, t_true, g_true = make_trace(CSV_GAMMAS, period=0.05, seed=11)
    return t, a, t_true, g_true


def write_csv(path, header, t, a, comments=(), sep=","):
    lines = list(comments)
    if header is not None:
        lines.append(sep.join(header))
    lines += [f"{x!r}{sep}{y!r}" for x, y in zip(t.tolist(), a.tolist())]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


@pytest.mark.parametrize("header, t_fac, a_fac, comments, kwargs", [
    (("time_s", "accel_g"), 1, 1 / G_N, (), {}),
    (("t [ms]", "a (m/s^2)"), 1e3, 1, (), {}),
    (("t (us)", "acc [mm/s^2]"), 1e6, 1e3, (), {}),
    (("t_ms", "a_ms2"), 1e3, 1, ("# accelerometer log",), {}),
    (("time", "accel"), 1e3, 1 / G_N, ("# units: time=ms, accel=g",), {}),
    (("time", "accel"), 1, 1, ("# units: s, m/s^2",), {}),
    (("time", "accel"), 1e-3 * 1e3, 1e3, (), {"time_unit": "s", "accel_unit": "mm/s^2"}),
    (None, 1e3, 1 / G_N, (), {"time_unit": "ms", "accel_unit": "g"}),
    (("time_ms", "accel_g"), 1, 1, (), {"time_unit": "s", "accel_unit": "m/s²"}),  # arg wins
])
def test_units_from_header_comment_or_argument(tmp_path, csv_trace, header, t_fac, a_fac,
                                               comments, kwargs):
    t, a, t_true, g_true = csv_trace
    path = write_csv(tmp_path / "log.csv", header, t * t_fac, a * a_fac, comments)
    log = read_taplog(path, **kwargs)
    assert log.path == str(path)
    assert_taps(log, t_true, g_true)
    if kwargs:
        assert log.units["time"][1] == "argument"
    elif comments and "units" in comments[0]:
        assert log.units["accel"][1] == "units line"
    else:
        assert log.units["time"][1] == "header"


def test_csv_more_columns_semicolon_and_column_choice(tmp_path, csv_trace):
    t, a, t_true, g_true = csv_trace
    rows = [f"{i};{x!r};{y / G_N!r};0" for i, (x, y) in enumerate(zip(t.tolist(), a.tolist()))]
    path = tmp_path / "log.txt"
    path.write_text("sample;time_s;accel_g;temp_C\n" + "\n".join(rows) + "\n", encoding="utf-8")
    assert_taps(read_taplog(path), t_true, g_true)
    assert_taps(read_taplog(path, time_col=1, accel_col="accel_g"), t_true, g_true)


# --------------------------------------------------------------------------- errors


def error_cases(tmp_path, t, a):
    def rows(tt, aa):
        return [f"{x!r},{y!r}" for x, y in zip(tt, aa)]

    good = rows(t.tolist(), a.tolist())
    nonnum = good.copy()
    nonnum[10] = f"{t.tolist()[10]!r},overflow"
    nan = good.copy()
    nan[20] = f"{t.tolist()[20]!r},nan"
    back = good.copy()
    back[30], back[31] = back[31], back[30]
    quiet = rows(t.tolist(), (G_N + 0.01 * np.random.default_rng(0).normal(size=t.size)).tolist())
    return {
        "empty": ("", {}, "empty"),
        "header only": ("time_s,accel_g\n", {}, "no samples"),
        "non-numeric": ("time_s,accel_ms2\n" + "\n".join(nonnum), {}, "not numeric.*'overflow'"),
        "nan": ("time_s,accel_ms2\n" + "\n".join(nan), {}, "missing value.*row 21"),
        "non-monotonic": ("time_s,accel_ms2\n" + "\n".join(back), {},
                          "not strictly increasing at data row 32"),  # rows 31, 32 swapped
        "no tap": ("time_s,accel_ms2\n" + "\n".join(quiet), {}, "no tap found"),
        "volts": ("time_s,accel [V]\n" + "\n".join(good), {}, "not in an acceleration unit"),
        "unknown unit": ("t [h],a_ms2\n" + "\n".join(good), {}, "unknown time unit 'h'"),
        "missing unit": ("time,accel_ms2\n" + "\n".join(good), {}, "no unit.*time_unit="),
        "missing accel unit": ("time_s,accel\n" + "\n".join(good), {}, "accel_unit="),
        "ambiguous": ("# units: time=ms, accel=g\ntime_s,accel_g\n" + "\n".join(good), {},
                      "ambiguous time unit.*time_unit="),
        "bad arg unit": ("time_s,accel_ms2\n" + "\n".join(good), {"accel_unit": "furlong"},
                         "unknown acceleration unit 'furlong'.*accel_unit="),
        "time unit as accel": ("time_s,accel_ms2\n" + "\n".join(good), {"time_unit": "g"},
                               "unknown time unit 'g'"),
        "one column": ("time_s\n1\n2\n3\n", {}, "need time and acceleration"),
        "bad column arg": ("time_s,accel_ms2\n" + "\n".join(good), {"accel_col": "z"},
                           "accel_col='z' is not a column"),
        "ragged": ("time_s,accel_ms2\n0,1\n1,2,3\n", {}, "cannot parse"),
    }


@pytest.fixture(scope="module")
def short_trace():
    t, a, *_ = make_trace([2.0, 3.0], period=0.05)
    return t[:800], a[:800]


@pytest.mark.parametrize("case", [
    "empty", "header only", "non-numeric", "nan", "non-monotonic", "no tap", "volts",
    "unknown unit", "missing unit", "missing accel unit", "ambiguous", "bad arg unit",
    "time unit as accel", "one column", "bad column arg", "ragged",
])
def test_read_errors(tmp_path, short_trace, case):
    text, kwargs, match = error_cases(tmp_path, *short_trace)[case]
    path = tmp_path / "bad.csv"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(SequenceError, match=match) as info:
        read_taplog(path, **kwargs)
    msg = str(info.value)
    assert msg.startswith(str(path)) and "Fix: " in msg
    assert info.value.__cause__ is None  # no library traceback chained


def test_missing_file_and_binary(tmp_path):
    with pytest.raises(SequenceError, match="not found"):
        read_taplog(tmp_path / "nope.csv")
    path = tmp_path / "bin.csv"
    path.write_bytes(b"\xff\xfe\x00\x81" * 50)
    with pytest.raises(SequenceError, match="not a text file|cannot parse"):
        read_taplog(path)


@pytest.mark.parametrize("t, a, match", [
    (np.arange(10.0), np.r_[np.zeros(5), np.nan, np.zeros(4)], "non-finite.*sample 5"),
    (np.arange(10.0), np.zeros(9), "shapes"),
    (np.arange(2.0), np.zeros(2), "too few"),
    (np.r_[0.0, 1, 1, 2], np.zeros(4), "not strictly increasing at sample 2 .t = 1.0 s after 1"),
    (["a", "b", "c"], [1, 2, 3], "numeric arrays"),
])
def test_array_errors(t, a, match):
    with pytest.raises(SequenceError, match=match):
        find_taps(t, a)


def test_no_tap_hints_polarity():
    t, a, *_ = make_trace(np.full(3, 2.0), period=0.05)
    with pytest.raises(SequenceError, match="polarity='down'"):
        find_taps(t, 2 * G_N - a)


@pytest.mark.parametrize("kwargs", [
    {"polarity": "sideways"}, {"high": -1.0}, {"high": 1.0, "low": 2.0}, {"gap_factor": 1.0},
    {"peak": "mean"}, {"low_sigma": 7.0}, {"dead_time_s": 0.0},
])
def test_detection_validation(kwargs):
    with pytest.raises(ParameterError, match="TapDetection"):
        TapDetection(**kwargs)


def test_explicit_thresholds_and_dead_time():
    t, a, t_true, g_true = make_trace(GAMMAS[:10])
    det = TapDetection(high=0.3, low=0.1, dead_time_s=0.05, period_s=PERIOD)
    log = find_taps(t, a, detection=det)
    keep = g_true > 0.3 + 0.1  # pulses clearly over the high threshold
    assert len(log) >= keep.sum()
    assert (log.high, log.low, log.dead_time_s, log.period_s) == (0.3, 0.1, 0.05, PERIOD)


# --------------------------------------------------------------------------- property


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.floats(0.5, 8.0), min_size=1, max_size=10), st.integers(0, 2**16))
def test_property_all_taps_found(gammas, seed):
    t, a, t_true, g_true = make_trace(gammas, period=0.03, fs=5000.0, tau=4e-3,
                                      noise_g=0.02, seed=seed)
    log = find_taps(t, a)
    assert len(log) == len(gammas)
    assert log.n_missing == 0
    np.testing.assert_array_less(np.abs(log.gamma - g_true),
                                 5 * log.table["gamma_err"].to_numpy() + 0.003 * g_true)
