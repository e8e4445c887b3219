"""A file's clock: text time stamps read as seconds, strictly increasing time, its rate, gaps that start segments,
and the move onto the 20 Hz grid.

The rules are in `docs/data.md`, "Rates" and "File format"; resampling is `resample.resample_segment`.
"""

from __future__ import annotations

import re
import warnings

import numpy as np
import pandas as pd
from pandas.tseries.api import guess_datetime_format

from .checks import Rows
from .gears import RATIO_COLUMN, held_ratio, native_ratio
from .resample import resample_segment
from .schema import DT, MAX_RATE_HZ, MIN_RATE_HZ, RATE_TOLERANCE, SAMPLE_RATE_HZ, DataError, first_rows

GAP_FACTOR = 1.5  # a time step longer than GAP_FACTOR x the median step misses samples (bridged by interpolation)
SEGMENT_GAP_FACTOR = 4.0  # a step longer than this x the median step (more than 3 missing samples) starts a segment
JITTER_TOLERANCE = 0.1  # a 20 Hz log whose steps all lie within dt (1 +- this) is used as is
EPOCH_S = 1e8  # a time column starting beyond this many seconds (about 3 years) is absolute epoch time
DAY_S = 86400.0
# text time stamps (a ',' decimal mark is read as '.' first; ISO 8601 allows both); written with [0-9] and a
# literal space, not \d and \s, so that pandas runs them in pyarrow's RE2 instead of row by row in Python
_ZONE = r"(?:Z|[+-][0-9]{2}(?::?[0-9]{2})?)"
ISO_STAMP = re.compile(rf"[0-9]{{4}}-[0-9]{{2}}-[0-9]{{2}}[T ][0-9]{{2}}:[0-9]{{2}}"
                       rf"(?::[0-9]{{2}}(?:\.[0-9]+)?)? ?{_ZONE}?")
ISO_ZONE = re.compile(rf"[0-9] ?{_ZONE}$")  # an ISO stamp that ends in a UTC offset or Z
TIME_OF_DAY = re.compile(r"[0-9]{1,2}:[0-9]{2}:[0-9]{2}(?:\.[0-9]+)?")
ACCEPTED_STAMPS = ("ISO 8601 ('2023-08-15T14:32:01.123Z', '2023-08-15 14:32:01.123+02:00', '2023-08-15 14:32:01.123'), "
                   "time of day ('14:32:01.123') or a date-time whose format pandas infers unambiguously "
                   "('15-Aug-2023 14:32:01.123')")


def stamp_format(value: str) -> str | None:
    """The kind of a text time stamp: 'iso', 'time of day', an inferred strptime format, or None (not a stamp)."""
    value = value.strip().replace(",", ".")
    if ISO_STAMP.fullmatch(value):
        return "iso"
    if TIME_OF_DAY.fullmatch(value):
        return "time of day"
    try:
        float(value)
        return None
    except ValueError:
        pass
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fmt, dayfirst = guess_datetime_format(value), guess_datetime_format(value, dayfirst=True)
    if fmt is None or "%H" not in fmt:
        return None
    if fmt != dayfirst:
        raise _Ambiguous(fmt, dayfirst)
    return fmt


class _Ambiguous(ValueError):
    pass


def parse_stamps(text: pd.Series, present: np.ndarray, where: str, offset: int, notes: list[str]) -> np.ndarray:
    """Text time stamps -> seconds from the first sample (NaN where `present` is False).

    The format is inferred once from the first stamp and then applied to every row with `pandas.to_datetime`
    (`format="ISO8601"` or the inferred strptime format), so a row in another format is an error, never a
    silent guess. ISO stamps with a UTC offset are converted to UTC; a column mixing stamps with and without
    an offset is refused. A time of day that steps back by more than 12 h has passed midnight: a day is added.
    `offset` is the CSV line of row 0.
    """
    text = text.str.replace(",", ".", regex=False)
    first_row = int(np.argmax(present))
    first = str(text.iloc[first_row])
    try:
        kind = stamp_format(first)
    except _Ambiguous as exc:
        raise DataError(
            f"{where}: text time stamp {first!r} at line {first_row + offset} is ambiguous (day-first "
            f"{exc.args[1]} or month-first {exc.args[0]}); write ISO 8601 stamps, e.g. '2023-08-15T14:32:01.123'"
        ) from None
    if kind is None:
        raise DataError(f"{where}: text time stamp {first!r} at line {first_row + offset} is in no recognised "
                        f"format; accepted: numbers (seconds, or a stated unit), {ACCEPTED_STAMPS}")
    valid = np.zeros(present.size, dtype=bool)
    if kind == "iso":
        valid[present] = text[present].str.fullmatch(ISO_STAMP.pattern).to_numpy(dtype=bool)
        zoned = np.zeros(present.size, dtype=bool)
        zoned[present] = text[present].str.contains(ISO_ZONE.pattern, regex=True).to_numpy(dtype=bool)
        mixed = present & valid & (zoned != zoned[first_row])
        if mixed.any():
            with_zone = "with" if zoned[first_row] else "without"
            raise DataError(
                f"{where}: ISO 8601 time stamps {with_zone} a UTC offset from line {first_row + offset}, but "
                f"{first_rows(mixed, offset=offset)} {'lack' if zoned[first_row] else 'have'} one; first such "
                f"value {str(text[mixed].iloc[0])!r}; write every stamp in one time zone"
            )
        stamps = pd.to_datetime(text.where(present & valid), format="ISO8601", utc=True, errors="coerce")
        what = ("ISO 8601 date-times with UTC offsets, converted to UTC" if zoned[first_row]
                else "ISO 8601 date-times without a time zone (a daylight-saving change would show as a 1 h step)")
    elif kind == "time of day":
        valid[present] = text[present].str.fullmatch(TIME_OF_DAY.pattern).to_numpy(dtype=bool)
        stamps = pd.to_datetime("1970-01-01 " + text.where(present & valid), format="ISO8601", errors="coerce")
        what = "time of day (hh:mm:ss)"
    else:
        valid[:] = present
        stamps = pd.to_datetime(text.where(present), format=kind, errors="coerce")
        what = f"date-times in the inferred format {kind}"
    parsed = ~stamps.isna().to_numpy(dtype=bool)
    bad = present & ~(valid & parsed)
    if bad.any():
        raise DataError(
            f"{where}: text time stamps: {first_rows(bad, offset=offset)} do not match the first stamp's format "
            f"({what}, first {first!r}); first bad value {str(text[bad].iloc[0])!r}"
        )
    seconds = (stamps - stamps.iloc[first_row]).dt.total_seconds().to_numpy(dtype=np.float64, na_value=np.nan)
    wrapped = ""
    if kind == "time of day":
        seconds, wraps = _unwrap_midnight(seconds, present)
        if wraps.any():
            wrapped = f", passing midnight at {first_rows(wraps, offset=offset)} (a day added each time)"
    notes.append(f"{where}: text time stamps read as {what}, from {first!r}; seconds from the first sample "
                 f"(span {np.nanmax(seconds):.6g} s){wrapped}")
    return seconds


def _unwrap_midnight(seconds: np.ndarray, present: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Add a day after every backward step of more than half a day (a clock of day passing midnight)."""
    idx = np.flatnonzero(present)
    step = np.diff(seconds[idx])
    wrap = step < -DAY_S / 2
    out = seconds.copy()
    out[idx[1:]] += DAY_S * np.cumsum(wrap)
    wraps = np.zeros(seconds.size, dtype=bool)
    wraps[idx[1:][wrap]] = True
    return out, wraps


COARSE_SHARE = 0.5  # at least this share of steps 0: the clock ticks slower than the rows are written


def spread_coarse_stamps(values: dict[str, np.ndarray], rows: Rows, notes: list[str]) -> dict[str, np.ndarray]:
    """A clock coarser than the rows (a logger stamping 10 rows a second with whole seconds): when at least
    COARSE_SHARE of the steps are 0, the time never steps back and the median rows per tick n gives a rate in
    5-200 Hz, the rows of each tick are spread evenly over it, q / n apart (q the median tick). A partial
    first tick ends at the next stamp; a tick with more rows than n is spread over its own count, one with
    fewer leaves a short gap. Anything else is left to `check_time` (a repeated stamp stays an error)."""
    t = values.get("time")
    if t is None or t.size < 3 or not np.all(np.isfinite(t)):
        return values
    step = np.diff(t)
    if np.mean(step == 0) < COARSE_SHARE or np.any(step < 0):
        return values
    ticks = np.flatnonzero(np.concatenate([[True], step != 0]))
    runs = np.diff(np.append(ticks, t.size))
    if ticks.size < 3:
        return values
    quantum = float(np.median(np.diff(t[ticks])))
    n = int(np.median(runs[1:-1])) if runs.size > 2 else int(runs.max())
    if n < 2 or not MIN_RATE_HZ <= n / quantum <= MAX_RATE_HZ:
        return values
    j = np.arange(t.size) - np.repeat(ticks, runs)
    per = np.repeat(np.maximum(runs, n), runs)
    j[: runs[0]] += max(n - int(runs[0]), 0)  # the first tick is partial: its rows are the tick's last ones
    out = dict(values)
    out["time"] = t + j * quantum / per
    notes.append(f"{rows.source}: column 'time': the clock ticks every {quantum:g} s, slower than the rows "
                 f"({np.mean(step == 0):.0%} of the steps are 0, median {n} rows per tick): each tick's rows are "
                 f"spread evenly over it, {quantum / n:.4g} s apart ({n / quantum:.4g} Hz)")
    return out


def check_time(values: dict[str, np.ndarray], segment: np.ndarray, rows: Rows,
                notes: list[str]) -> tuple[np.ndarray, bool]:
    """Check a timed file's clock (docs/data.md, "Rates"); return its segments and whether it needs `regrid`.

    Time must increase strictly, except where the clock is set back by more than SEGMENT_GAP_FACTOR median
    steps (a new segment). The median step gives the file's rate, which must lie in 5-200 Hz. A step
    longer than SEGMENT_GAP_FACTOR median steps starts a new segment. A 20 Hz file with regular steps is
    used as is; any other is brought onto the grid.
    """
    if "time" not in values or values["time"].size < 2:
        return segment, False
    t = values["time"]
    step = np.diff(t)
    inner = segment[1:] == segment[:-1]
    forward = inner & (step > 0)
    median = float(np.median(step[forward])) if forward.any() else 0.0
    # a clock set back (an RTC corrected by GNSS, a logger restart) jumps back by more than a gap would
    # skip forward; a shorter step back is an unsorted or duplicated row
    reset = (step < 0) & (-step > SEGMENT_GAP_FACTOR * median) if median > 0 else np.zeros_like(step, dtype=bool)
    backwards = np.concatenate([[False], (step <= 0) & ~reset])
    if backwards.any():
        raise DataError(
            f"{rows.source}: column 'time': not strictly increasing (duplicate or unsorted time) in "
            f"{rows.lines(backwards)}; sort the file and remove duplicate rows"
        )
    if reset.any():
        cut = np.concatenate([[False], reset])
        notes.append(f"{rows.source}: column 'time': clock set back in {rows.lines(cut)} (the rows after each "
                     f"reset), by up to {-step[reset].min():.4g} s; each reset starts a new segment")
        segment = segment + np.cumsum(cut)
        inner = segment[1:] == segment[:-1]
    if t[0] > EPOCH_S:
        notes.append(f"{rows.source}: column 'time': absolute time (starts at {t[0]:.6g} s, epoch seconds); "
                     "the time origin is dropped")
    if not inner.any():
        return segment, False
    _check_rate(median, step, inner, rows)
    cut = np.concatenate([[False], inner & (step > SEGMENT_GAP_FACTOR * median)])
    if cut.any():
        notes.append(
            f"{rows.source}: column 'time': gap(s) longer than {SEGMENT_GAP_FACTOR:g} sample steps "
            f"({SEGMENT_GAP_FACTOR * median:.4g} s) in {rows.lines(cut)} (the rows after each gap), longest "
            f"{step[cut[1:]].max():.4g} s; each starts a new segment"
        )
        segment = segment + np.cumsum(cut)
        inner = segment[1:] == segment[:-1]
    on_rate = abs(median / DT - 1.0) <= RATE_TOLERANCE
    regular = bool(np.all(np.abs(step[inner] / DT - 1.0) <= JITTER_TOLERANCE))
    return segment, not (on_rate and regular)


def regrid(values: dict[str, np.ndarray], segment: np.ndarray, rows: Rows,
            notes: list[str]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Resample every segment onto the 20 Hz grid (anti-aliased when the rate differs), with a note."""
    t = values["time"]
    step = np.diff(t)
    inner = segment[1:] == segment[:-1]
    median = float(np.median(step[inner])) if inner.any() else DT
    on_rate = abs(median / DT - 1.0) <= RATE_TOLERANCE
    bridged = inner & (step > GAP_FACTOR * median)
    out, out_segment = _resample(values, segment)
    what = "resampled (anti-aliased polyphase FIR)" if not on_rate else "interpolated"
    extra = f", bridged {int(bridged.sum())} short gap(s) up to {step[bridged].max():.4g} s" if bridged.any() else ""
    jitter = float(np.max(np.abs(step[inner] / median - 1.0))) if inner.any() else 0.0
    notes.append(
        f"{rows.source}: column 'time': {what} {t.size} rows at {1.0 / median:.4g} Hz (median step {median:.4g} s, "
        f"steps within +-{jitter:.0%}) onto the {SAMPLE_RATE_HZ:g} Hz grid -> {out_segment.size} rows{extra}"
    )
    return out, out_segment


def _check_rate(median: float, step: np.ndarray, inner: np.ndarray, rows: Rows) -> None:
    rate = 1.0 / median
    if MIN_RATE_HZ * (1.0 - RATE_TOLERANCE) <= rate <= MAX_RATE_HZ * (1.0 + RATE_TOLERANCE):
        return
    hint = ""
    for unit, factor in (("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9)):
        if MIN_RATE_HZ <= 1.0 / (median * factor) <= MAX_RATE_HZ:
            hint = (f"; median step {median:.4g} looks like {'milliseconds' if unit == 'ms' else unit}: state the unit "
                    f"with --columns time=<file column>:{unit}")
            break
    off = np.concatenate([[False], inner & ((step > 1.0 / MIN_RATE_HZ) | (step < 1.0 / MAX_RATE_HZ))])
    raise DataError(
        f"{rows.source}: column 'time': sample rate {rate:.4g} Hz (median step {median:.4g} s) is outside the "
        f"accepted {MIN_RATE_HZ:g}-{MAX_RATE_HZ:g} Hz, steps in {rows.lines(off)}{hint}"
    )


def _resample(values: dict[str, np.ndarray], segment: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Each segment onto t0 + k*DT (`resample.resample_segment`); brake and speed stay >= 0."""
    t = values["time"]
    derive = "rpm" in values and "vel" in values and "gear" not in values  # gears will come from rpm / v
    if derive:
        values = {**values, RATIO_COLUMN: native_ratio(values["vel"], values["rpm"])}
    starts = np.flatnonzero(np.concatenate([[True], segment[1:] != segment[:-1]]))
    ends = np.concatenate([starts[1:], [t.size]])
    parts: dict[str, list[np.ndarray]] = {k: [] for k in values}
    segs: list[np.ndarray] = []
    for a, b in zip(starts, ends):
        ts = t[a:b]
        n, out = resample_segment(ts, {k: v[a:b] for k, v in values.items() if k != "time"}, DT,
                                  hold=frozenset({"gear", RATIO_COLUMN}))
        out["time"] = ts[0] + DT * np.arange(n)
        for k in values:
            parts[k].append(out[k])
        segs.append(np.full(n, segment[a], dtype=np.int64))
    res = {k: np.concatenate(v) for k, v in parts.items()}
    for name in ("vel", "brk"):  # the filter's ringing must not create reverse speed or negative braking
        if name in res:
            res[name] = np.maximum(res[name], 0.0)
    if derive:
        res["rpm"] = held_ratio(res["vel"], res["rpm"], res.pop(RATIO_COLUMN))
    return res, np.concatenate(segs)
