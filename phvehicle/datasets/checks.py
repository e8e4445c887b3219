"""Validate a file's values: NaN/inf, speed, gear, brake, magnitudes and the unit consistency of vel and acc.

Every refusal is a `DataError` naming the file, the column and the first offending CSV lines (`Rows`); what
is repaired (sensor noise clipped, a filter transient kept) becomes a note. The rules are in `docs/data.md`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .schema import (
    ALT_WINDOW_COLUMNS,
    DT,
    MAX_GEAR,
    MAX_SPEED_MPS,
    NEGATIVE_SPEED_NOISE,
    TRUTH_PREFIX,
    DataError,
    first_rows,
)

ACC_TRANSIENT = 15.0  # m/s^2; larger |acc| is kept but reported (the benchmark's filter start-up transient)
# Physically impossible magnitudes are refused (a corrupted field or a wrong unit), never fitted:
MAX_ACC_MPS2 = 100.0  # about 10 g, 2.5 x the largest filter transient of the real benchmark
MAX_ALTITUDE_M = 10_000.0  # |alt| of a road, in m (feet or a projected coordinate would exceed it)
MAX_ALT_WINDOW_M = 1_000.0  # |alt1..alt21|: a local window relative to the current point
MAX_ABS_VALUE = 1e12  # trq, brk (any unit) and true_* columns: beyond this a value is corrupted
# Unit consistency of vel and acc: the slope of dv/dt against acc over one-second windows of motion
UNIT_WINDOW = 20  # samples (1 s)
UNIT_MIN_WINDOWS = 200  # fewer moving windows: too little to judge
UNIT_MIN_CORRELATION = 0.9
UNIT_BANDS = (  # slope band -> column, diagnosis (a slope near 1 is consistent)
    (2.0, 2.5, "vel", "vel looks like mph; state the unit with --columns vel=<file column>:mph"),
    (3.0, 4.3, "vel", "vel looks like km/h (or ft/s); state the unit with --columns vel=<file column>:kmh"),
    (7.5, 12.5, "acc", "acc looks like it is in g; state the unit with --columns acc=<file column>:g"),
    (0.2, 0.75, "time", "the time column runs too fast for vel and acc: check its unit or clock (or is acc in ft/s^2?)"),
)
REVERSED_ACC = ("acc points backwards (an axis mounted reversed, or deceleration logged as positive); negate it with "
                "--columns acc=-<file column>")
GEAR_INTEGER_TOL = 1e-6
# A released brake's pressure transducer reads 0 within its zero error. Pressure instruments are specified
# by accuracy class in % of span (EN 837-1: 0.1-4; 1-2.5 for the common industrial and vehicle sensors),
# and a log's largest value is below the span, so 2 % of it is inside that band (assumed, not measured).
BRAKE_ZERO_NOISE = 0.02
# A released brake is the most common state of a drive, so the brake's low percentile is its released level
RELEASED_PERCENTILE = 5.0


@dataclass
class Rows:
    """Maps rows of the (possibly reduced) data back to CSV line numbers for messages."""

    source: str
    n_rows: int  # data rows read from the file
    offset: int  # CSV line number of data row 0
    kept: np.ndarray  # indices of the rows still present

    def lines(self, mask: np.ndarray) -> str:
        full = np.zeros(self.n_rows, dtype=bool)
        full[self.kept[np.asarray(mask, dtype=bool)]] = True
        return first_rows(full, offset=self.offset)


def handle_invalid(
    values: dict[str, np.ndarray], rows: Rows, drop_invalid: bool, notes: list[str]
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Reject NaN/inf, or drop those rows (docs/data.md rule 4).

    With a time column a dropped block is a time gap like a missing row: up to 3 missing samples are
    bridged by the resampler, a longer block starts a new segment (`clock.check_time`). Without one, the
    rows' spacing is all that dates them, so every dropped block starts a new segment. Dropping updates
    `rows.kept`, so that later messages still name the original CSV lines.
    """
    invalid = {k: ~np.isfinite(v) for k, v in values.items()}
    bad = np.logical_or.reduce(list(invalid.values()))
    n = bad.size
    if not bad.any():
        return values, np.zeros(n, dtype=np.int64)
    columns = sorted((k for k in values if invalid[k].any()), key=lambda k: int(np.argmax(invalid[k])))
    if not drop_invalid:
        first = columns[0]
        also = f" (also in {', '.join(columns[1:])})" if len(columns) > 1 else ""
        raise DataError(
            f"{rows.source}: column '{first}': NaN/inf or empty value in {rows.lines(invalid[first])}{also}; "
            f"fix the file or pass --drop-invalid (drop_invalid=True) to drop these rows"
        )
    kept = np.flatnonzero(~bad)
    timed = "time" in values
    after = ("a dropped block is a time gap (up to 3 missing samples bridged, a longer one starts a new segment)"
             if timed else "each dropped block starts a new segment")
    notes.append(
        f"{rows.source}: dropped {int(bad.sum())} rows with NaN/inf ({rows.lines(bad)}; "
        f"columns {', '.join(columns)}); {after}"
    )
    rows.kept = kept
    if timed:
        segment = np.zeros(kept.size, dtype=np.int64)
    else:
        segment = np.concatenate([[0], np.cumsum(np.diff(kept) > 1)]).astype(np.int64) if kept.size else kept
    return {k: v[kept] for k, v in values.items()}, segment


def drop_repeated(
    values: dict[str, np.ndarray], segment: np.ndarray, rows: Rows, notes: list[str]
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Drop a row that repeats the previous one exactly, time included (a logger writing a record twice): it
    carries no sample. A repeated time with other values stays an error (`clock.check_time`)."""
    if "time" not in values or values["time"].size < 2:
        return values, segment
    same = np.logical_and.reduce([(v[1:] == v[:-1]) | (np.isnan(v[1:]) & np.isnan(v[:-1])) for v in values.values()])
    repeat = np.concatenate([[False], same])
    if not repeat.any():
        return values, segment
    notes.append(f"{rows.source}: dropped {int(repeat.sum())} row(s) that repeat the previous row exactly "
                 f"(time and every column read; {rows.lines(repeat)})")
    keep = np.flatnonzero(~repeat)
    rows.kept = rows.kept[keep]
    return {k: v[keep] for k, v in values.items()}, segment[keep]


REVERSE_GEAR = -1  # the gear code of reverse in CAN gear signals; any other negative gear is refused
MAX_REVERSE_SHARE = 0.5  # reversing in more of the moving rows than this: the speed's sign convention is flipped


def drop_reverse(
    values: dict[str, np.ndarray], segment: np.ndarray, rows: Rows, notes: list[str]
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Drop the rows where the car reverses (speed below -NEGATIVE_SPEED_NOISE, or gear REVERSE_GEAR): the
    model is one of forward motion (eq. 18 with v >= 0), and a parking manoeuvre does not make a log bad.
    Each dropped block starts a new segment, as with --drop-invalid. Refused when most moving rows reverse.
    """
    vel = values["vel"]
    reverse = vel < -NEGATIVE_SPEED_NOISE
    why = [f"speed below -{NEGATIVE_SPEED_NOISE:g} m/s"] if reverse.any() else []
    if "gear" in values and np.any(values["gear"] == REVERSE_GEAR):
        reverse |= values["gear"] == REVERSE_GEAR
        why.append(f"gear {REVERSE_GEAR}")
    if not reverse.any():
        return values, segment
    share = moving_share(reverse, np.abs(vel) > NEGATIVE_SPEED_NOISE)
    if share > MAX_REVERSE_SHARE:
        raise DataError(
            f"{rows.source}: column 'vel': reversing ({' or '.join(why)}) in {share:.0%} of the moving rows, "
            f"{rows.lines(reverse)}, min speed {vel.min():.4g}; is the speed's sign convention flipped? "
            f"The model needs forward speed >= 0"
        )
    notes.append(
        f"{rows.source}: column 'vel': reversing ({' or '.join(why)}) in {rows.lines(reverse)}; dropped (the "
        f"model is one of forward motion), each dropped block starts a new segment"
    )
    return drop_blocks(values, segment, rows, reverse)


def moving_share(mask: np.ndarray, moving: np.ndarray) -> float:
    """The share of the moving rows in `mask` (0 when nothing moves)."""
    return float(np.sum(mask & moving)) / max(int(np.sum(moving)), 1)


def drop_blocks(values: dict[str, np.ndarray], segment: np.ndarray, rows: Rows,
                drop: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Drop the rows of `drop`; each dropped block starts a new segment. Updates `rows.kept`."""
    keep = np.flatnonzero(~drop)
    rows.kept = rows.kept[keep]
    breaks = np.concatenate([[0], np.cumsum((np.diff(keep) > 1) | (np.diff(segment[keep]) != 0))]) if keep.size else keep
    return {k: v[keep] for k, v in values.items()}, breaks.astype(np.int64)


def check_values(values: dict[str, np.ndarray], rows: Rows, notes: list[str]) -> None:
    """Units and ranges of vel, gear, brk and acc (clips sensor noise in place)."""
    if values["vel"].size == 0:
        return
    _check_speed(values, rows, notes)
    if "gear" in values:
        _check_gear(values["gear"], rows)
    if "brk" in values:
        _check_brake(values, rows, notes)
    _check_magnitudes(values, rows)
    big = np.abs(values["acc"]) > ACC_TRANSIENT if "acc" in values else np.zeros(0, dtype=bool)
    if big.any():
        notes.append(
            f"{rows.source}: column 'acc': |acc| > {ACC_TRANSIENT:g} m/s^2 in {rows.lines(big)}, "
            f"max {np.abs(values['acc']).max():.4g} m/s^2; kept as is (a filter start-up transient looks like this)"
        )


def _check_magnitudes(values: dict[str, np.ndarray], rows: Rows) -> None:
    """Refuse values no drive log can hold (they would dominate every statistic and the fit)."""
    for name, v in values.items():
        if name == "acc":
            limit, why = MAX_ACC_MPS2, "m/s^2 (about 10 g, no road vehicle accelerates like that: check the unit)"
        elif name == "alt":
            limit, why = MAX_ALTITUDE_M, "m (not a road altitude in m: feet? a projected coordinate?)"
        elif name in ALT_WINDOW_COLUMNS:
            limit, why = MAX_ALT_WINDOW_M, "m (not a local altitude window relative to the current point)"
        elif name in ("trq", "brk") or name.startswith(TRUTH_PREFIX):
            limit, why = MAX_ABS_VALUE, "(any unit: an implausibly large value, most likely a corrupted field)"
        else:  # time, vel and gear have their own rules
            continue
        huge = np.abs(v) > limit
        if huge.any():
            worst = float(v[huge][np.argmax(np.abs(v[huge]))])
            raise DataError(
                f"{rows.source}: column '{name}': |value| above {limit:g} {why} in {rows.lines(huge)}, "
                f"largest {worst:.4g}; fix or remove these rows"
            )


def _check_speed(values: dict[str, np.ndarray], rows: Rows, notes: list[str]) -> None:
    vel = values["vel"]
    fast = vel > MAX_SPEED_MPS
    if fast.any():
        raise DataError(
            f"{rows.source}: column 'vel': speed above {MAX_SPEED_MPS:g} m/s in {rows.lines(fast)}, "
            f"max {vel.max():.4g}: looks like km/h; state the unit with --columns vel=<file column>:kmh"
        )
    noise = vel < 0
    if noise.any():
        notes.append(
            f"{rows.source}: column 'vel': clipped small negative speed (>= -{NEGATIVE_SPEED_NOISE:g} m/s, "
            f"sensor noise) to 0 in {rows.lines(noise)}"
        )
        values["vel"] = np.maximum(vel, 0.0)


def _check_gear(gear: np.ndarray, rows: Rows) -> None:
    fractional = np.abs(gear - np.round(gear)) > GEAR_INTEGER_TOL
    if fractional.any():
        raise DataError(
            f"{rows.source}: column 'gear': non-integer gear in {rows.lines(fractional)}, "
            f"first value {gear[fractional][0]:g}; gear must be an integer (0 = neutral)"
        )
    outside = (gear < 0) | (gear > MAX_GEAR)
    if outside.any():
        raise DataError(
            f"{rows.source}: column 'gear': gear outside 0..{MAX_GEAR} in {rows.lines(outside)}, "
            f"first value {int(gear[outside][0])}"
        )


def _check_brake(values: dict[str, np.ndarray], rows: Rows, notes: list[str]) -> None:
    """A released brake reads 0 up to the sensor's zero error: small negative values are that noise and are
    clipped to 0 (noted beyond float rounding); below -BRAKE_ZERO_NOISE x the largest brake value they are refused."""
    brk = values["brk"]
    top = float(brk.max()) + 0.0 if brk.size else 0.0  # + 0.0: no "-0" in messages
    rounding = max(1e-6 * float(np.abs(brk).max()), 1e-9)
    tol = max(BRAKE_ZERO_NOISE * top, rounding)
    negative = brk < -tol
    if negative.any():
        sign = ("; it is never positive: if the logger writes braking as negative, negate it with "
                "--columns brk=-<file column>") if top <= rounding else ""
        raise DataError(
            f"{rows.source}: column 'brk': negative brake command in {rows.lines(negative)}, "
            f"min {brk.min():.4g}, beyond the zero noise band -{tol:.4g} ({BRAKE_ZERO_NOISE:.0%} of the largest "
            f"value {top:.4g}); the brake signal must be >= 0{sign}"
        )
    noise = brk < -rounding
    if noise.any():
        notes.append(
            f"{rows.source}: column 'brk': clipped small negative brake (>= -{tol:.4g}, "
            f"{BRAKE_ZERO_NOISE:.0%} of the largest value: the sensor's zero error) to 0 in {rows.lines(noise)}"
        )
    values["brk"] = np.maximum(brk, 0.0)
    floor = float(np.percentile(values["brk"], RELEASED_PERCENTILE)) if brk.size else 0.0
    if floor > tol:
        notes.append(
            f"{rows.source}: column 'brk': the brake never reads 0: {RELEASED_PERCENTILE:g} % of the rows are at or "
            f"below {floor:.4g} ({floor / top:.0%} of the largest value), beyond the sensor's zero noise; the brake "
            "channel reads a constant level as a constant braking force, which moves the road load A: if the "
            "sensor has a zero offset, subtract it from the column"
        )


def check_units(values: dict[str, np.ndarray], segment: np.ndarray, rows: Rows) -> None:
    """Refuse a speed (or acceleration) column whose unit disagrees with the other one.

    Over one-second windows of motion the speed change must match the mean acceleration: a slope of
    dv/dt against acc near 3.6 means vel is in km/h, near 9.81 that acc is in g (a correlation above
    0.9 is required, so noisy or unrelated signals are left alone); a correlation of -0.9 or below means acc
    points backwards. Without acc there is nothing to compare.
    """
    if "acc" not in values:
        return
    v, a = values["vel"], values["acc"]
    t = values["time"] if "time" in values and v.size > 1 else np.arange(v.size) * DT
    step = np.diff(t, append=t[-1] + DT) if v.size else np.zeros(0)
    n = max(int(round(UNIT_WINDOW * DT / float(np.median(step)))), 1) if v.size else UNIT_WINDOW
    if v.size <= n + UNIT_MIN_WINDOWS or segment.size != v.size:
        return
    k = np.arange(v.size - n)
    ok = (segment[k] == segment[k + n]) & (v[k] > 1.0) & (v[k + n] > 1.0)
    if int(ok.sum()) < UNIT_MIN_WINDOWS:
        return
    csum = np.concatenate(([0.0], np.cumsum(a * step)))  # the left Riemann integral of acc, in the file's time
    span = t[k + n] - t[k]
    x = ((csum[k + n] - csum[k]) / span)[ok]
    y = ((v[k + n] - v[k]) / span)[ok]
    x, y = x - x.mean(), y - y.mean()
    sxx, syy = float(x @ x), float(y @ y)
    if not (sxx > 0.0 and syy > 0.0):
        return
    slope, corr = float(x @ y) / sxx, float(x @ y) / np.sqrt(sxx * syy)
    if corr <= -UNIT_MIN_CORRELATION:  # the speed falls where acc says it rises
        column, diagnosis = "acc", REVERSED_ACC
    elif corr >= UNIT_MIN_CORRELATION:
        column, diagnosis = next(((c, d) for lo, hi, c, d in UNIT_BANDS if lo <= slope <= hi), (None, None))
    else:
        return
    if diagnosis is None:
        return
    used = np.zeros(v.size, dtype=bool)
    used[k[ok]] = True
    raise DataError(
        f"{rows.source}: column '{column}': the speed changes {slope:.3g} x as fast as the integral of "
        f"'acc' (correlation {corr:.2f}, one-second windows of motion in {rows.lines(used)}); {diagnosis}"
    )
