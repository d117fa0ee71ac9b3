"""Accelerometer logs of a tapping experiment: find the taps, measure Gamma.

The paper defines the tap intensity as ``Gamma = gamma_max / g`` with
``g = 9.81 m/s^2`` and ``gamma_max`` "the maximum of the acceleration monitored
by the accelerometer when the plate goes down"; only taps above the lift-off
threshold (``Gamma > 1``) are used.  This module

* reads a trace (:func:`read_taplog`, CSV of time and acceleration with units
  in the header, a ``# units:`` comment line or arguments), or takes arrays in
  SI units (:func:`find_taps`);
* finds every tap (one excursion of the signal, hysteresis thresholds and a
  dead time, see :class:`TapDetection`) and measures its Gamma;
* flags taps with ``Gamma <= 1`` (``lift_off`` is False), never drops them;
* reports taps the accelerometer missed (gaps longer than ``gap_factor`` tap
  periods) and aligns the log with the tap numbers of an image sequence
  (:func:`align_taps`).

Sign convention
---------------
With the accelerometer axis pointing up (``polarity="up"``, the default), the
plate's acceleration is ``a(t) - baseline``, where the baseline is the resting
reading (0 for an AC-coupled sensor, +1 g for a DC one; it is estimated, so
both work).  Beads leave the floor when the plate accelerates *downwards*
faster than gravity, i.e. when ``a - baseline < -g``.  We therefore take

    ``gamma_max = max over the tap of -(a(t) - baseline)``

the peak downward acceleration (peak deceleration of the upward stroke) of the
tap pulse, so that ``Gamma > 1`` is exactly the lift-off condition.  The upward
push lobe of the tap is not used.  An accelerometer mounted upside down gives
the opposite sign: pass ``TapDetection(polarity="down")``.

Units: ``g`` as a *unit* of an accelerometer trace is standard gravity,
9.80665 m/s^2; Gamma divides by the paper's ``g = 9.81 m/s^2``.  The two differ
by 0.035 %, well below an accelerometer's calibration uncertainty.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd

from tapjump.errors import ParameterError, SequenceError

__all__ = ["TapDetection", "TapLog", "read_taplog", "find_taps", "align_taps", "G", "G_N"]

G = 9.81
"""Gravitational acceleration used in the paper's ``Gamma = gamma_max / g``, m/s^2."""
G_N = 9.80665
"""Standard gravity, the value of the unit ``g`` of accelerometer traces, m/s^2."""

# Unit tables, keyed by the normalised spelling (see _norm_unit): factor to SI.
_TIME_UNITS = {
    "s": ("s", 1.0), "sec": ("s", 1.0), "second": ("s", 1.0), "seconds": ("s", 1.0),
    "ms": ("ms", 1e-3), "msec": ("ms", 1e-3), "millisecond": ("ms", 1e-3),
    "milliseconds": ("ms", 1e-3),
    "us": ("us", 1e-6), "usec": ("us", 1e-6), "microsecond": ("us", 1e-6),
    "microseconds": ("us", 1e-6),
}
_ACCEL_UNITS = {
    **{k: ("m/s^2", 1.0) for k in ("m/s2", "ms-2", "ms2", "mps2", "m/s/s")},
    **{k: ("g", G_N) for k in ("g", "g0", "gn")},
    **{k: ("mm/s^2", 1e-3) for k in ("mm/s2", "mms-2", "mms2", "mm/s/s")},
}
_NOT_ACCEL = {"v", "mv", "uv", "volt", "volts", "count", "counts", "adc", "lsb", "bit", "bits"}
_TIME_STEMS = {"t", "time", "times", "timestamp"}
_ACCEL_STEMS = {"a", "az", "acc", "accz", "accel", "accelz", "acceleration", "accelerometer"}


def _norm_unit(unit: str) -> str:
    u = unit.strip().lower()
    for old, new in (("²", "2"), ("⁻", "-"), ("**", "^"), ("µ", "u"), ("μ", "u")):
        u = u.replace(old, new)
    return re.sub(r"[\s.·*^_]", "", u)


@dataclass(frozen=True)
class TapDetection:
    """How taps are found in an accelerometer trace.

    Thresholds apply to the downward acceleration ``s = -(a - baseline)``
    (sign flipped for ``polarity="down"``), expressed in units of g (i.e. in
    Gamma units).  A tap starts when ``s`` exceeds ``high`` and its excursion
    ends when ``s`` falls back below ``low``; excursions that start less than
    ``dead_time_s`` after the start of a tap (ringing of the plate) belong to
    that tap.

    Parameters
    ----------
    polarity : {"up", "down"}
        Direction of the accelerometer's positive axis.
    high, low : float or None, units of g
        Hysteresis thresholds on the downward acceleration.  Default: ``high_sigma``
        and ``low_sigma`` times the noise standard deviation, but at least 1 %
        (resp. 0.5 %) of the largest excursion of the trace.
    high_sigma, low_sigma : float
        Thresholds in units of the noise standard deviation (robust MAD estimate
        on the resting signal), used where ``high``/``low`` are None.
    period_s : float or None, s
        Tap period.  Default: estimated from the trace (median interval between
        excursions, after separating ringing from taps).
    dead_time_s : float or None, s
        Minimum spacing of two taps.  Default: ``dead_time_fraction * period_s``.
    dead_time_fraction : float
        Dead time in units of the tap period when ``dead_time_s`` is None.
    gap_factor : float
        An interval between detected taps longer than ``gap_factor`` tap periods
        means ``round(interval / period) - 1`` taps were missed.
    peak : {"fit", "sample"}
        ``"fit"``: gamma_max is the vertex of a least-squares parabola fitted to
        the top of the pulse (unbiased by noise, gives ``gamma_err``);
        ``"sample"``: the largest sample, as an oscilloscope reads it (biased
        upwards by about two noise standard deviations).
    fit_fraction : float
        Half-width of the fit window, as a fraction of the pulse duration above
        ``low``.  0.15 keeps the parabola's error on a half-sine below 0.2 %.
    """

    polarity: Literal["up", "down"] = "up"
    high: float | None = None
    low: float | None = None
    high_sigma: float = 6.0
    low_sigma: float = 2.0
    period_s: float | None = None
    dead_time_s: float | None = None
    dead_time_fraction: float = 0.5
    gap_factor: float = 1.5
    peak: Literal["fit", "sample"] = "fit"
    fit_fraction: float = 0.15

    def __post_init__(self):
        def bad(name, why):
            raise ParameterError(f"TapDetection({name}={getattr(self, name)!r}): {why}")

        if self.polarity not in ("up", "down"):
            bad("polarity", "must be 'up' or 'down'")
        if self.peak not in ("fit", "sample"):
            bad("peak", "must be 'fit' or 'sample'")
        for name in ("high", "low", "period_s", "dead_time_s"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                bad(name, "must be a positive number or None")
        if self.high is not None and self.low is not None and self.low > self.high:
            bad("low", f"must not exceed high={self.high}")
        for name in ("high_sigma", "low_sigma", "dead_time_fraction", "fit_fraction"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                bad(name, "must be a positive number")
        if self.low_sigma > self.high_sigma:
            bad("low_sigma", f"must not exceed high_sigma={self.high_sigma}")
        if not self.gap_factor > 1:
            bad("gap_factor", "must be larger than 1")


@dataclass(frozen=True, eq=False)
class TapLog:
    """Taps found in one accelerometer trace.

    Attributes
    ----------
    table : pandas.DataFrame
        One row per detected tap, in time order: ``tap`` (0-based index in the
        log), ``slot`` (0-based position in the tap train, counting taps the log
        missed), ``t_s`` (time of gamma_max, s), ``t_err_s`` (its standard
        error, s), ``gamma`` (gamma_max / g), ``gamma_err`` (standard error from
        the noise), ``lift_off`` (``gamma > 1``), ``truncated`` (the pulse
        touches the start or end of the trace: gamma may be underestimated).
    gaps : pandas.DataFrame
        One row per gap: ``after_tap`` (log index before the gap), ``dt_s``,
        ``n_missing``.
    period_s : float
        Tap period, s (median interval between consecutive detected taps).
    baseline_ms2, noise_ms2 : float
        Resting reading removed from the trace and noise standard deviation, m/s^2.
    high, low : float
        Thresholds used, units of g.
    dead_time_s : float
        Dead time used, s.
    detection : TapDetection
        The configuration.
    path : str or None
        The file read, if any.
    units : dict
        ``{"time": (unit, source), "accel": (unit, source)}`` with source one of
        "argument", "header", "units line", "SI arrays".
    """

    table: pd.DataFrame
    gaps: pd.DataFrame
    period_s: float
    baseline_ms2: float
    noise_ms2: float
    high: float
    low: float
    dead_time_s: float
    detection: TapDetection
    path: str | None = None
    units: Mapping = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.table)

    @property
    def gamma(self) -> np.ndarray:
        """Gamma of each detected tap (dimensionless)."""
        return self.table["gamma"].to_numpy()

    @property
    def lift_off(self) -> np.ndarray:
        """Whether each tap is above the lift-off threshold (Gamma > 1)."""
        return self.table["lift_off"].to_numpy()

    @property
    def n_missing(self) -> int:
        """Number of taps inferred missing from gaps in the tap times."""
        return int(self.gaps["n_missing"].sum())

    def __repr__(self) -> str:
        where = f" {self.path!r}" if self.path else ""
        n_lo = int((~self.table["lift_off"]).sum())
        return (f"<TapLog{where}: {len(self)} taps, {n_lo} under lift-off, "
                f"{self.n_missing} missing, period {self.period_s:.4g} s>")


# --------------------------------------------------------------------------- reading


def read_taplog(path, *, time_unit: str | None = None, accel_unit: str | None = None,
                time_col: str | int | None = None, accel_col: str | int | None = None,
                sep: str | None = None, detection: TapDetection | None = None) -> TapLog:
    """Read an accelerometer trace from a CSV file and find its taps.

    Parameters
    ----------
    path : str or os.PathLike
        CSV (or other delimited text) file, one sample per row.  Lines starting
        with ``#`` are comments; a comment ``# units: time=ms, accel=g`` (or
        positional, ``# units: ms, g``) states the units.
    time_unit : {"s", "ms", "us"}, optional
        Unit of the time column; overrides the file.  Needed when the file does
        not state it (e.g. header ``time_s`` or ``t [ms]``).
    accel_unit : {"m/s^2", "g", "mm/s^2"}, optional
        Unit of the acceleration column; overrides the file (e.g. header
        ``accel_g`` or ``a (m/s^2)``).
    time_col, accel_col : str or int, optional
        Column name or 0-based position.  Default: with two columns, time then
        acceleration; otherwise the columns named like ``t``/``time`` and
        ``a``/``acc``/``accel``.
    sep : str, optional
        Delimiter; default sniffed from the first data line (``,``, ``;``, tab
        or whitespace).
    detection : TapDetection, optional
        Detection settings.

    Returns
    -------
    TapLog

    Raises
    ------
    SequenceError
        Missing or empty file, unreadable or non-numeric columns, NaN or inf,
        time not increasing, missing, unknown or conflicting units, no tap.
    """
    p = Path(path)
    if not p.is_file():
        raise SequenceError(p, "accelerometer log not found (or not a file)",
                            "check the path of the log")
    comments, n_skip, first = _leading_lines(p)
    if first is None:
        raise SequenceError(p, "the accelerometer log is empty (no header, no samples)",
                            "give a CSV with a time and an acceleration column")
    if sep is None:
        sep = next((c for c in (",", ";", "\t") if c in first), r"\s+")
    fields = [f.strip() for f in (re.split(sep, first.strip()) if sep == r"\s+"
                                  else first.split(sep))]
    has_header = not all(_is_number(f) for f in fields)
    try:
        df = pd.read_csv(p, sep=sep, skiprows=n_skip, header=0 if has_header else None,
                         comment="#", skipinitialspace=True,
                         engine="c" if len(sep) == 1 else "python")
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, ValueError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise SequenceError(p, f"cannot parse the log as delimited text ({msg})",
                            "give one sample per row: time and acceleration separated by "
                            "commas, or pass sep=") from None
    if len(df) == 0:
        raise SequenceError(p, "the accelerometer log has a header but no samples",
                            "check that the acquisition wrote its data")
    names = [str(c) for c in df.columns]
    if len(names) < 2:
        raise SequenceError(p, f"found {len(names)} column ({names[0]!r}), need time and "
                            "acceleration", "separate the columns with commas or pass sep=")
    it = _pick_column(p, names, time_col, "time_col", _TIME_STEMS, 0)
    ia = _pick_column(p, names, accel_col, "accel_col", _ACCEL_STEMS, 1)
    if it == ia:
        raise SequenceError(p, f"time and acceleration are the same column {names[it]!r}",
                            "pass distinct time_col= and accel_col=")
    line_units = _units_line(p, comments, names, it, ia)
    tu = _resolve_unit(p, "time", names[it] if has_header else None, line_units.get("time"),
                       time_unit, "time_unit", _TIME_UNITS, "s, ms, us")
    au = _resolve_unit(p, "accel", names[ia] if has_header else None, line_units.get("accel"),
                       accel_unit, "accel_unit", _ACCEL_UNITS, "m/s^2, g, mm/s^2")
    t = _numeric(p, df.iloc[:, it], names[it]) * tu[1]
    a = _numeric(p, df.iloc[:, ia], names[ia]) * au[1]
    units = {"time": (tu[0], tu[2]), "accel": (au[0], au[2])}
    return _find(t, a, detection or TapDetection(), p, units)


def _leading_lines(p: Path):
    """Comment lines before the first data line, their count and that line."""
    comments, n = [], 0
    try:
        with open(p, encoding="utf-8-sig") as fh:
            for line in fh:
                s = line.strip()
                if not s or s.startswith("#"):
                    comments.append(s)
                    n += 1
                    continue
                return comments, n, s
    except UnicodeDecodeError:
        raise SequenceError(p, "the accelerometer log is not a text file",
                            "export the trace as CSV (UTF-8 text)") from None
    return comments, n, None


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _split_name(name: str):
    """(stem, unit text or None) of a column name like ``t [ms]`` or ``accel_g``."""
    m = re.match(r"^\s*(.*?)\s*[\[(]\s*(.*?)\s*[\])]\s*$", name)
    if m:
        return m[1].lower(), m[2]
    tokens = [tok for tok in re.split(r"[_\s]+", name.strip()) if tok]
    for k in (2, 1):
        if len(tokens) > k:
            cand = "".join(tokens[-k:])
            u = _norm_unit(cand)
            if u in _TIME_UNITS or u in _ACCEL_UNITS or u in _NOT_ACCEL:
                return "".join(tokens[:-k]).lower(), cand
    return "".join(tokens).lower(), None


def _pick_column(p, names, given, arg, stems, default):
    if given is not None:
        if isinstance(given, (int, np.integer)) and not isinstance(given, bool):
            if 0 <= given < len(names):
                return int(given)
        elif given in names:
            return names.index(given)
        raise SequenceError(p, f"{arg}={given!r} is not a column of the log (columns: {names})",
                            f"pass {arg}= as one of the column names or a 0-based position")
    if len(names) == 2:
        return default
    hits = [i for i, n in enumerate(names) if _split_name(n)[0] in stems]
    if len(hits) != 1:
        what = "no" if not hits else "several"
        raise SequenceError(p, f"{what} column looks like the {arg[:-4]} among {names}",
                            f"pass {arg}= (name or 0-based position)")
    return hits[0]


def _units_line(p, comments, names, it, ia) -> dict:
    """Units stated by a ``# units: ...`` comment, as {"time": str, "accel": str}."""
    out: dict = {}
    for c in comments:
        m = re.match(r"^#\s*units?\s*[:=]\s*(.*)$", c, flags=re.IGNORECASE)
        if not m:
            continue
        items = [x.strip() for x in re.split(r"[,;]", m[1]) if x.strip()]
        keyed = [re.split(r"\s*[=:]\s*", x, maxsplit=1) for x in items]
        if all(len(k) == 1 for k in keyed):
            if len(items) == len(names):
                out.update(time=items[it], accel=items[ia])
            elif len(items) == 2:
                out.update(time=items[0], accel=items[1])
            else:
                raise SequenceError(p, f"the line {c!r} lists {len(items)} units for "
                                    f"{len(names)} columns", "write '# units: time=s, accel=g'"
                                    " or pass time_unit= and accel_unit=")
            continue
        for kv in keyed:
            if len(kv) != 2:
                continue
            key = kv[0].strip()
            if key == names[it] or key.lower() in _TIME_STEMS:
                out["time"] = kv[1]
            elif key == names[ia] or key.lower().replace("_", "") in _ACCEL_STEMS:
                out["accel"] = kv[1]
    return out


def _resolve_unit(p, role, name, line_unit, arg_unit, arg, table, supported):
    """(canonical unit, factor to SI, source) with argument > file; file sources must agree."""
    what = "time" if role == "time" else "acceleration"

    def lookup(text, source):
        u = _norm_unit(text)
        if u in table:
            return table[u]
        if role == "accel" and u in _NOT_ACCEL:
            raise SequenceError(p, f"the acceleration is in {text!r} ({source}), not in an "
                                "acceleration unit", "convert the trace with the sensor's "
                                f"sensitivity, then pass {arg}= (one of {supported})")
        raise SequenceError(p, f"unknown {what} unit {text!r} ({source}); supported: "
                            f"{supported}", f"pass {arg}= with one of {supported}")

    if arg_unit is not None:
        if not isinstance(arg_unit, str):
            raise SequenceError(p, f"{arg}={arg_unit!r} is not a unit name",
                                f"pass {arg}= as one of {supported}")
        return (*lookup(arg_unit, f"{arg}="), "argument")
    found = []
    if name is not None:
        unit_text = _split_name(name)[1]
        if unit_text is not None:
            found.append((lookup(unit_text, f"column {name!r}"), "header", unit_text))
    if line_unit is not None:
        found.append((lookup(line_unit, "'# units:' line"), "units line", line_unit))
    if not found:
        col = f"column {name!r}" if name is not None else f"the {what} column (no header)"
        raise SequenceError(p, f"no unit for {col}", f"pass {arg}= (one of {supported}), or "
                            f"name the column with its unit, e.g. "
                            f"{'time_s' if role == 'time' else 'accel_g'}")
    if len({f[0][0] for f in found}) > 1:
        raise SequenceError(p, f"ambiguous {what} unit: the header says {found[0][2]!r}, "
                            f"the '# units:' line says {found[1][2]!r}",
                            f"correct the file or pass {arg}= to choose")
    return (*found[0][0], found[0][1])


def _numeric(p, col: pd.Series, name: str) -> np.ndarray:
    values = pd.to_numeric(col, errors="coerce")
    bad = values.isna().to_numpy()
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raw = col.iloc[i]
        if pd.isna(raw):
            raise SequenceError(p, f"column {name!r} has a missing value (NaN or empty) at "
                                f"data row {i + 1}", "remove or repair incomplete rows")
        raise SequenceError(p, f"column {name!r} is not numeric: {raw!r} at data row {i + 1}",
                            "remove text rows from the data (comments start with '#')")
    return values.to_numpy(dtype=float)


# --------------------------------------------------------------------------- detection


def find_taps(t_s, a_ms2, *, detection: TapDetection | None = None) -> TapLog:
    """Find the taps of an accelerometer trace given as arrays in SI units.

    Parameters
    ----------
    t_s : array_like, shape (n,), s
        Sample times, strictly increasing (regular sampling is not required).
    a_ms2 : array_like, shape (n,), m/s^2
        Accelerometer reading, any constant offset (resting baseline).
    detection : TapDetection, optional
        Detection settings.

    Returns
    -------
    TapLog

    Notes
    -----
    1. The resting baseline is the median of the trace, iteratively clipped at
       5 noise standard deviations (sigma = 1.4826 MAD), so that the pulses,
       which occupy a small fraction of the time, do not bias it.
    2. Excursions: runs where ``s = -(a - baseline)/g`` (polarity "up") stays
       above ``low`` and reaches ``high``.
    3. The tap period is the median interval between excursion starts; when the
       sorted intervals split into two clusters (a ratio over 4 between
       neighbours: ringing inside taps, then taps), the upper cluster's median.
    4. Excursions starting within the dead time of a tap's start are merged
       into that tap (twice: the period is re-estimated from the merged tap
       starts); gamma_max is taken on its largest excursion.
    5. ``gamma_max`` is the vertex of a least-squares parabola fitted within
       ``fit_fraction`` of the pulse duration around the peak (refitted once,
       centred on the vertex); ``gamma_err`` and ``t_err_s`` propagate the fit
       covariance with the noise sigma.  For a half-sine pulse the parabola's
       model error is below 0.2 % of Gamma.
    """
    try:
        t = np.asarray(t_s, dtype=float)
        a = np.asarray(a_ms2, dtype=float)
    except (TypeError, ValueError):
        raise SequenceError(None, "t_s and a_ms2 must be numeric arrays",
                            "pass 1-D float arrays (time in s, acceleration in m/s^2)") from None
    return _find(t, a, detection or TapDetection(), None,
                 {"time": ("s", "SI arrays"), "accel": ("m/s^2", "SI arrays")})


def _find(t, a, det: TapDetection, path, units) -> TapLog:
    where = path
    if t.ndim != 1 or a.shape != t.shape:
        raise SequenceError(where, f"time and acceleration have shapes {t.shape} and {a.shape}",
                            "pass two 1-D arrays of the same length")
    if t.size < 3:
        raise SequenceError(where, f"the trace has {t.size} samples, too few to find taps",
                            "give the whole recording")
    for name, x in (("time", t), ("acceleration", a)):
        bad = ~np.isfinite(x)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise SequenceError(where, f"{name} has a non-finite value ({float(x[i])}) at "
                                f"{_at(i, path)}",
                                "remove or repair the bad samples")
    dt = np.diff(t)
    if (dt <= 0).any():
        i = int(np.flatnonzero(dt <= 0)[0])
        raise SequenceError(where, f"time is not strictly increasing at {_at(i + 1, path)} "
                            f"(t = {float(t[i + 1])!r} s after {float(t[i])!r} s)",
                            "sort the samples by time and remove repeated rows, or check "
                            "which column is time")
    sign = -1.0 if det.polarity == "up" else 1.0
    base, sigma = _baseline(a)
    s = sign * (a - base) / G                       # downward acceleration, units of g
    smax = float(s.max())
    sig_g = sigma / G
    high = det.high if det.high is not None else max(det.high_sigma * sig_g, 0.01 * smax, 1e-9)
    low = det.low if det.low is not None else max(det.low_sigma * sig_g, 0.005 * smax, 5e-10)
    low = min(low, high)
    starts, ends = _excursions(s, high, low)
    if starts.size == 0:
        up = float(-s.min())
        flip = "polarity='down'" if det.polarity == "up" else "polarity='up'"
        fix = (f"the largest upward excursion is {up:.3g} g: if the sensor is mounted the other "
               f"way up, pass TapDetection({flip})" if up > high else
               "check accel_unit and the polarity, or lower TapDetection(high=...)")
        raise SequenceError(where, f"no tap found: the largest downward excursion is "
                            f"{max(smax, 0.0):.3g} g, under the detection threshold {high:.3g} g "
                            f"(noise {sig_g:.3g} g)", fix)
    t0 = t[starts]
    period = det.period_s if det.period_s is not None else _period(t0)
    dead = det.dead_time_s if det.dead_time_s is not None else (
        det.dead_time_fraction * period if math.isfinite(period) else 0.0)
    group = _group(t0, dead)
    if det.period_s is None and det.dead_time_s is None and group[-1] >= 2:
        # second pass: the period between tap starts, no longer blurred by ringing
        first = np.flatnonzero(np.diff(group, prepend=-1))
        period = float(np.median(np.diff(t0[first])))
        dead = det.dead_time_fraction * period
        group = _group(t0, dead)
    g = int(group[-1])
    rows = []
    for gi in range(g + 1):
        ks = np.flatnonzero(group == gi)
        peaks = [s[starts[k]:ends[k]].max() for k in ks]
        k = ks[int(np.argmax(peaks))]
        i0, i1 = int(starts[k]), int(ends[k])
        tv, gv, tv_err, gv_err = _peak(t, s, i0, i1, det, sig_g)
        trunc = bool(starts[ks[0]] == 0 or ends[ks[-1]] == t.size)
        rows.append((tv, tv_err, gv, gv_err, trunc))
    tt = np.array([r[0] for r in rows])
    if det.period_s is None and tt.size >= 2:
        period = float(np.median(np.diff(tt)))
    slot = np.zeros(tt.size, dtype=np.int64)
    gaps = []
    if tt.size >= 2 and math.isfinite(period):
        steps = np.diff(tt) / period
        inc = np.where(steps > det.gap_factor, np.maximum(np.rint(steps), 2), 1).astype(np.int64)
        slot[1:] = np.cumsum(inc)
        gaps = [(int(i), float(tt[i + 1] - tt[i]), int(inc[i] - 1))
                for i in np.flatnonzero(inc > 1)]
    gamma = np.array([r[2] for r in rows])
    table = pd.DataFrame({
        "tap": np.arange(tt.size, dtype=np.int64), "slot": slot, "t_s": tt,
        "t_err_s": [r[1] for r in rows], "gamma": gamma,
        "gamma_err": [r[3] for r in rows], "lift_off": gamma > 1.0,
        "truncated": np.array([r[4] for r in rows], dtype=bool),
    })
    gaps_df = pd.DataFrame(gaps, columns=["after_tap", "dt_s", "n_missing"]).astype(
        {"after_tap": "int64", "dt_s": "float64", "n_missing": "int64"})
    return TapLog(table=table, gaps=gaps_df, period_s=float(period), baseline_ms2=float(base),
                  noise_ms2=float(sigma), high=float(high), low=float(low),
                  dead_time_s=float(dead), detection=det,
                  path=None if path is None else os.fspath(path), units=dict(units))


def _at(i: int, path) -> str:
    """Where sample ``i`` is: a data row (from 1) of a file, or a 0-based array index."""
    return f"data row {i + 1}" if path is not None else f"sample {i}"


def _group(t0: np.ndarray, dead: float) -> np.ndarray:
    """Tap index of each excursion: those starting within ``dead`` of a tap's start merge."""
    group = np.empty(t0.size, dtype=np.int64)
    g, tap_start = 0, t0[0]
    for k in range(t0.size):
        if k and t0[k] - tap_start >= dead:
            g += 1
            tap_start = t0[k]
        group[k] = g
    return group


def _baseline(a: np.ndarray):
    """Sigma-clipped median and robust noise standard deviation, same units as ``a``."""
    keep = a
    base, sigma = float(np.median(a)), 0.0
    for _ in range(5):
        base = float(np.median(keep))
        sigma = 1.4826 * float(np.median(np.abs(keep - base)))
        if sigma == 0:
            break
        new = a[np.abs(a - base) < 5 * sigma]
        if new.size == keep.size or new.size < 3:
            break
        keep = new
    return base, sigma


def _excursions(s, high, low):
    """[start, end) sample ranges where s > low that reach s > high."""
    above = s > low
    edges = np.diff(above.astype(np.int8), prepend=0, append=0)
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)
    if starts.size == 0:
        return starts, ends
    peak = np.maximum.reduceat(s, starts)
    # reduceat runs to the next start; the run ends earlier but s <= low in between
    ok = peak > high
    return starts[ok], ends[ok]


def _period(t0: np.ndarray) -> float:
    """Tap period from excursion start times, separating ringing from taps."""
    d = np.sort(np.diff(t0))
    if d.size == 0:
        return math.nan
    if d.size >= 3:
        ratio = d[1:] / d[:-1]
        k = int(np.argmax(ratio))
        if ratio[k] > 4:
            return float(np.median(d[k + 1:]))
    return float(np.median(d))


def _peak(t, s, i0, i1, det, sig_g):
    """(t_peak, gamma, t_err, gamma_err) of the excursion s[i0:i1]."""
    seg_t, seg_s = t[i0:i1], s[i0:i1]
    j = int(np.argmax(seg_s))
    if det.peak == "sample" or seg_t.size < 3:
        return float(seg_t[j]), float(seg_s[j]), math.nan, float(sig_g)
    dur = (seg_t[-1] - seg_t[0]) if seg_t.size > 1 else 0.0
    h = det.fit_fraction * dur
    tc = float(seg_t[j])
    result = None
    for _ in range(2):
        lo = int(np.searchsorted(seg_t, tc - h, side="left"))
        hi = int(np.searchsorted(seg_t, tc + h, side="right"))
        if hi - lo < 3:
            c = int(np.clip(np.searchsorted(seg_t, tc), 1, seg_t.size - 2))
            lo, hi = c - 1, c + 2
        x_t, y = seg_t[lo:hi], seg_s[lo:hi]
        scale = max(float(np.max(np.abs(x_t - tc))), 1e-300)
        x = (x_t - tc) / scale
        X = np.column_stack([np.ones_like(x), x, x * x])
        coef, *_ = np.linalg.lstsq(X, y, rcond=None)
        c0, c1, c2 = coef
        if not c2 < 0:
            break
        xv = -c1 / (2 * c2)
        if abs(xv) > 1:
            break
        gv = c0 - c1 * c1 / (4 * c2)
        cov = sig_g ** 2 * np.linalg.inv(X.T @ X)
        grad_g = np.array([1.0, -c1 / (2 * c2), c1 * c1 / (4 * c2 * c2)])
        grad_t = np.array([0.0, -1 / (2 * c2), c1 / (2 * c2 * c2)]) * scale
        result = (tc + xv * scale, float(gv), float(np.sqrt(grad_t @ cov @ grad_t)),
                  float(np.sqrt(grad_g @ cov @ grad_g)))
        tc = result[0]
    if result is None:  # not a peaked top (flat or clipped): fall back to the sample maximum
        return float(seg_t[j]), float(seg_s[j]), math.nan, float(sig_g)
    return result


# --------------------------------------------------------------------------- alignment


def align_taps(taplog: TapLog, sequence_taps, *, offset: int | None = None) -> pd.DataFrame:
    """Align the taps of an accelerometer log with the tap numbers of an image sequence.

    Image 0 is the packing before the first tap and image ``t`` the packing
    after tap ``t``; so tap ``t`` is "in the images" when an image ``t`` exists.
    Log taps are numbered ``slot + offset``, where ``slot`` counts taps the log
    missed (gaps in the tap times, see :class:`TapLog`).

    Parameters
    ----------
    taplog : TapLog
        Result of :func:`read_taplog` or :func:`find_taps`.
    sequence_taps : iterable of int, or an object with a ``taps`` attribute
        Tap numbers of the images (``seq.taps``); 0 (before the first tap) is
        allowed and is not a tap.
    offset : int, optional
        Tap number of the log's first slot.  Default: 1 (the log starts at the
        first tap) when the sequence starts at the beginning (has image 0 or 1);
        otherwise the offset (>= 1) that matches most log taps with images,
        the smallest among equally good ones.  Pass it when the log starts
        later than the sequence: images carry no timestamps, so a shorter
        record fits anywhere in a longer one.  ``attrs["offset_ambiguous"]`` is
        True when another offset matches as many or more taps.

    Returns
    -------
    pandas.DataFrame
        One row per tap number seen by either side or inside a log gap, sorted:
        ``tap``, ``log_tap`` (index in the log, nullable), ``t_s``, ``gamma``
        (NaN where not in the log), ``lift_off`` (nullable boolean),
        ``in_log``, ``in_images``.  ``attrs`` holds ``offset``,
        ``offset_ambiguous``, ``missing_in_log`` and ``missing_in_images``
        (lists of tap numbers).
    """
    raw = getattr(sequence_taps, "taps", sequence_taps)
    try:
        arr = np.asarray(list(raw) if isinstance(raw, Iterable) else raw, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"sequence_taps must be tap numbers (ints), got {raw!r:.60}") from None
    if arr.ndim != 1 or (arr.size and (not np.all(np.isfinite(arr)) or np.any(arr != np.rint(arr))
                                        or arr.min() < 0)):
        raise ParameterError("sequence_taps must be a 1-D list of non-negative integer tap numbers")
    img = arr.astype(np.int64)
    if np.unique(img).size != img.size:
        raise ParameterError("sequence_taps has repeated tap numbers: each image is one tap")
    img_taps = np.unique(img[img >= 1])
    slots = taplog.table["slot"].to_numpy(dtype=np.int64)
    ambiguous = False
    if offset is None:
        best, overlap = _best_offset(slots, img_taps)
        offset = 1 if img.size and img.min() <= 1 else best
        o = overlap[offset - 1] if offset - 1 < overlap.size else 0
        ambiguous = bool(o > 0 and np.count_nonzero(overlap >= o) > 1)
    elif int(offset) != offset or offset < 1:
        raise ParameterError(f"offset={offset!r}: the log's first tap number must be an int >= 1")
    offset = int(offset)
    log_taps = slots + offset
    n_slots = int(slots[-1]) + 1
    taps = np.union1d(np.arange(offset, offset + n_slots), img_taps)
    pos = {int(v): i for i, v in enumerate(log_taps)}
    idx = np.array([pos.get(int(v), -1) for v in taps])
    in_log = idx >= 0
    tab = taplog.table
    gamma = np.where(in_log, tab["gamma"].to_numpy()[np.maximum(idx, 0)], np.nan)
    t_s = np.where(in_log, tab["t_s"].to_numpy()[np.maximum(idx, 0)], np.nan)
    out = pd.DataFrame({
        "tap": taps.astype(np.int64),
        "log_tap": pd.array(np.where(in_log, idx, 0), dtype="Int64"),
        "t_s": t_s, "gamma": gamma,
        "lift_off": pd.array(gamma > 1.0, dtype="boolean"),
        "in_log": in_log, "in_images": np.isin(taps, img_taps),
    })
    out.loc[~in_log, "log_tap"] = pd.NA
    out.loc[~in_log, "lift_off"] = pd.NA
    out.attrs.update(offset=offset, offset_ambiguous=bool(ambiguous),
                     missing_in_log=[int(v) for v in taps[~in_log]],
                     missing_in_images=[int(v) for v in taps[~out["in_images"].to_numpy()]])
    return out


def _best_offset(slots: np.ndarray, img_taps: np.ndarray):
    """Offset >= 1 maximising the overlap of slots + offset with the image taps,
    and the overlap for offsets 1, 2, ..."""
    if img_taps.size == 0:
        return 1, np.zeros(0, dtype=np.int64)
    n = int(max(slots[-1], img_taps[-1])) + 2
    size = 1 << int(2 * n - 1).bit_length()
    L = np.zeros(n)
    L[slots] = 1
    I = np.zeros(n)
    I[img_taps] = 1
    # overlap(o) = sum_s L[s] I[s + o], a cross-correlation
    corr = np.fft.irfft(np.fft.rfft(I, size) * np.conj(np.fft.rfft(L, size)), size)[:n]
    overlap = np.rint(corr[1:]).astype(np.int64)   # offsets 1 .. n-1
    return int(np.argmax(overlap)) + 1, overlap
