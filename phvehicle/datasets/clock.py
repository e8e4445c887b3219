"""A file's clock: strictly increasing time, its rate, gaps that start segments, and the move onto the 20 Hz grid.

The rules are in `docs/data.md`, "Rates"; resampling is `resample.resample_segment`.
"""

from __future__ import annotations

import numpy as np

from .checks import Rows
from .resample import resample_segment
from .schema import DT, MAX_RATE_HZ, MIN_RATE_HZ, RATE_TOLERANCE, SAMPLE_RATE_HZ, DataError

GAP_FACTOR = 1.5  # a time step longer than GAP_FACTOR x the median step misses samples (bridged by interpolation)
SEGMENT_GAP_FACTOR = 4.0  # a step longer than this x the median step (3 or more missing samples) starts a segment
JITTER_TOLERANCE = 0.1  # a 20 Hz log whose steps all lie within dt (1 +- this) is used as is
EPOCH_S = 1e8  # a time column starting beyond this many seconds (about 3 years) is absolute epoch time


def check_time(values: dict[str, np.ndarray], segment: np.ndarray, rows: Rows,
                notes: list[str]) -> tuple[np.ndarray, bool]:
    """Check a timed file's clock (docs/data.md, "Rates"); return its segments and whether it needs `regrid`.

    Time must increase strictly. The median step gives the file's rate, which must lie in 5-200 Hz. A step
    longer than SEGMENT_GAP_FACTOR median steps starts a new segment. A 20 Hz file with regular steps is
    used as is; any other is brought onto the grid.
    """
    if "time" not in values or values["time"].size < 2:
        return segment, False
    t = values["time"]
    step = np.diff(t)
    backwards = np.concatenate([[False], step <= 0])
    if backwards.any():
        raise DataError(
            f"{rows.source}: column 'time': not strictly increasing (duplicate or unsorted time) in "
            f"{rows.lines(backwards)}; sort the file and remove duplicate rows"
        )
    if t[0] > EPOCH_S:
        notes.append(f"{rows.source}: column 'time': absolute time (starts at {t[0]:.6g} s, epoch seconds); "
                     "the time origin is dropped")
    inner = segment[1:] == segment[:-1]
    if not inner.any():
        return segment, False
    median = float(np.median(step[inner]))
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
    starts = np.flatnonzero(np.concatenate([[True], segment[1:] != segment[:-1]]))
    ends = np.concatenate([starts[1:], [t.size]])
    parts: dict[str, list[np.ndarray]] = {k: [] for k in values}
    segs: list[np.ndarray] = []
    for a, b in zip(starts, ends):
        ts = t[a:b]
        n, out = resample_segment(ts, {k: v[a:b] for k, v in values.items() if k != "time"}, DT)
        out["time"] = ts[0] + DT * np.arange(n)
        for k in values:
            parts[k].append(out[k])
        segs.append(np.full(n, segment[a], dtype=np.int64))
    res = {k: np.concatenate(v) for k, v in parts.items()}
    for name in ("vel", "brk"):  # the filter's ringing must not create reverse speed or negative braking
        if name in res:
            res[name] = np.maximum(res[name], 0.0)
    return res, np.concatenate(segs)
