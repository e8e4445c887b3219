"""Channels logged at a lower rate than the file's rows: fill them between their own samples (docs/data.md).

A logger that writes one row per message of its fastest channel leaves the slower channels' cells empty
between their updates (a 10 Hz GNSS speed in a 100 Hz IMU file). Such a column is not a dropout: its values
come at regular intervals. A column is *multi-rate* when it is empty in at least MIN_SPARSE_SHARE of the rows
between its first and last value, and the row spacing of its values is regular: at least 2 rows, and no
spacing longer than SEGMENT_GAP_FACTOR times the median (the rule that makes a time gap a new segment).
It is interpolated linearly in time between its samples (the gear, a discrete signal, is held); rows before
its first or after its last value hold no value of it and are dropped at the file's edges. Anything else
that is empty stays a NaN for `checks.handle_invalid` (an error, or `--drop-invalid`).
"""

from __future__ import annotations

import numpy as np

from .checks import Rows
from .clock import SEGMENT_GAP_FACTOR

MIN_SPARSE_SHARE = 0.5
HELD = frozenset({"gear"})  # discrete signals: the last value holds until the next


def fill_multirate(values: dict[str, np.ndarray], rows: Rows, notes: list[str]) -> dict[str, np.ndarray]:
    """Fill every multi-rate column (module docstring) in place of its empty cells; trim the edge rows."""
    n = len(next(iter(values.values()))) if values else 0
    if n < 3:
        return values
    t = values.get("time", np.arange(n, dtype=np.float64))
    if not np.all(np.isfinite(t)):
        return values
    lo, hi, filled = 0, n, {}
    for name, v in values.items():
        if name == "time":
            continue
        idx = np.flatnonzero(~np.isnan(v))
        if idx.size < 3 or np.isinf(v).any():  # an inf is a corrupt value, not a slower channel
            continue
        spacing = np.diff(idx)
        span = idx[-1] - idx[0] + 1
        median = float(np.median(spacing))
        if (span - idx.size) < MIN_SPARSE_SHARE * span or median < 2 or spacing.max() > SEGMENT_GAP_FACTOR * median:
            continue
        if name in HELD:
            out = v[idx][np.clip(np.searchsorted(idx, np.arange(n), side="right") - 1, 0, None)]
        else:
            out = np.interp(t, t[idx], v[idx])
        filled[name] = (out, idx, median)
        lo, hi = max(lo, int(idx[0])), min(hi, int(idx[-1]) + 1)
    if not filled:
        return values
    out = dict(values)
    for name, (v, idx, median) in filled.items():
        out[name] = v
        how = "held" if name in HELD else "interpolated linearly in time"
        notes.append(f"{rows.source}: column '{name}': a value every {median:g} rows (a channel logged at about "
                     f"1/{median:g} of the file's row rate), {how} between its {idx.size} samples")
    if lo > 0 or hi < n:
        edge = np.ones(n, dtype=bool)
        edge[lo:hi] = False
        notes.append(f"{rows.source}: dropped {int(edge.sum())} edge row(s) before the first or after the last "
                     f"value of the multi-rate column(s) {', '.join(filled)} ({rows.lines(edge)})")
        rows.kept = rows.kept[lo:hi]
        out = {k: v[lo:hi] for k, v in out.items()}
    return out
