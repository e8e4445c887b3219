"""The column contract of a drive log, the `Drive` container and the data error type.

A drive is the measured set D = {v_k, T_k, b_k, G_k, h_k, a_k} of the paper's eq. (28), sampled at
a fixed rate (20 Hz by default). This module knows columns and units and nothing about nnodely.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

SAMPLE_RATE_HZ = 20.0
DT = 1.0 / SAMPLE_RATE_HZ
RATE_TOLERANCE = 0.02  # relative deviation of the median sample rate from 20 Hz that is accepted
MAX_SPEED_MPS = 100.0  # above this a speed column is taken to be in km/h
NEGATIVE_SPEED_NOISE = 0.5  # m/s of negative speed accepted as sensor noise
MAX_GEAR = 12
N_ALT_WINDOW = 21  # alt1..alt21 of the benchmark format, alt11 = 0 is the current point
ALT_WINDOW_COLUMNS = tuple(f"alt{i}" for i in range(1, N_ALT_WINDOW + 1))

MIN_RATE_HZ, MAX_RATE_HZ = 5.0, 200.0  # logs at these rates are resampled onto the model grid
# Generic CSV contract: canonical name -> (unit, required, may be declared absent with `name=none`).
# An optional column the file lacks is absent: its channel follows the data (docs/data.md).
GENERIC_COLUMNS: dict[str, tuple[str, bool, bool]] = {
    "time": ("s", False, True),
    "vel": ("m/s", True, False),
    "trq": ("driveline command, any unit", True, False),
    "brk": ("brake command, >= 0", False, True),
    "gear": ("integer, 0 = neutral", False, True),
    "alt": ("m", False, True),
    "acc": ("m/s^2", False, True),  # without it the target is dv/dt of the speed (derived_acc.py)
    "rpm": ("engine speed, any unit", False, True),
    "mass": ("kg, the trip's total mass, constant within a trip", False, True),  # tripmass.py
}
# What an absent optional column means for the model (the note the loader adds).
ABSENT_MEANING = {
    "brk": "no brake column: the brake channel is off",
    "gear": "no gear column: one drive kernel (single speed)",
    "alt": "no altitude column: a flat road is assumed (no grade force)",
    "acc": "no acceleration column",
}
ACC_SOURCES = ("logged", "speed")  # Drive.acc_source: the file's accelerometer, or dv/dt derived from vel
BENCHMARK_COLUMNS: tuple[str, ...] = ("vel", "trq", "brk", "gear", *ALT_WINDOW_COLUMNS, "acc")
TRUTH_PREFIX = "true_"
# ground-truth columns of the synthetic benchmark; matched case-insensitively, stored in this case
TRUTH_COLUMNS = ("true_vel", "true_acc", "true_F_drive", "true_F_road", "true_F_brake", "true_F_grade",
                 "true_grade", "true_alt", "true_s")


class DataError(ValueError):
    """Bad input data. The message is one line naming the file, the column and the first rows."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


def first_rows(mask: np.ndarray, limit: int = 5, offset: int = 2) -> str:
    """Describe the first offending rows of a boolean mask as file line numbers.

    `offset` = 2 converts a 0-based data index into the 1-based line number of a CSV with one
    header line, so that users can open the file at that line.
    """
    idx = np.flatnonzero(np.asarray(mask))
    shown = ", ".join(str(int(i) + offset) for i in idx[:limit])
    more = f" (+{idx.size - limit} more)" if idx.size > limit else ""
    return f"{idx.size} row(s), first at line(s) {shown}{more}"


@dataclass(frozen=True)
class Trip:
    """One file of a drive: samples start..stop-1 (a trip has one or more segments)."""

    source: str
    start: int
    stop: int

    @property
    def name(self) -> str:
        return Path(self.source).name


@dataclass
class Drive:
    """A validated drive log on a uniform time grid.

    `frame` holds the columns `time`, `vel`, `trq`, `brk`, `gear`, `acc`, `segment` and, when present,
    `alt` (absolute altitude, generic format) or `alt1..alt21` (local window, benchmark format), plus
    any `true_*` ground-truth columns. `segment` numbers contiguous pieces: a window of samples may
    only be built inside one segment (a file boundary or dropped rows start a new one).
    `absent` lists the contract columns the user declared missing (`--columns brk=none`).
    `official_split` is the index of the first validation sample when the source defines the
    official train/validation split itself (the benchmark folder), otherwise None.
    `present` lists the channels the data holds (absent optional columns switch their channel off),
    `trips` the files (per-trip bias, `--split files:N`), `conversions` how each column's unit was read,
    `gear_source` whether gears were logged or derived from an engine-speed column, `acc_source` whether
    `acc` is the file's accelerometer ("logged") or dv/dt derived from the speed ("speed", derived_acc.py).
    """

    frame: pd.DataFrame
    source: str
    format: str  # "generic" | "benchmark"
    dt: float = DT
    absent: frozenset[str] = field(default_factory=frozenset)
    official_split: int | None = None
    truth: dict[str, Any] | None = None
    notes: list[str] = field(default_factory=list)

    conversions: list[Any] = field(default_factory=list)  # units.Conversion of every file column read
    trips: list["Trip"] = field(default_factory=list)  # the files in order; empty = one trip, the whole drive
    gear_source: str | None = None  # "column", "rpm" (derived, see gears.py) or None (no gear)
    gear_ratios: dict[int, float] = field(default_factory=dict)  # derived gears: rpm per m/s of each gear
    acc_source: str = "logged"  # "logged" | "speed" (no accelerometer: acc is dv/dt, b* = 0, kinematic)

    @property
    def n(self) -> int:
        return len(self.frame)

    @property
    def present(self) -> frozenset[str]:
        """The contract columns this drive holds ('alt1..alt21' stands for the benchmark's altitude window)."""
        have = {c for c in GENERIC_COLUMNS if c != "time" and self.has(c)}
        if self.acc_derived:  # a derivative of vel, not a channel of its own
            have.discard("acc")
        if self.has_alt_window:
            have.add("alt1..alt21")
        return frozenset(have)

    @property
    def acc_derived(self) -> bool:
        """True when the log has no accelerometer and `acc` is dv/dt of the speed."""
        return self.acc_source == "speed"

    def gears(self) -> tuple[int, ...]:
        """The engaged gears (> 0) that occur in the data; () without a gear column."""
        if not self.has("gear"):
            return ()
        return tuple(sorted(int(g) for g in np.unique(self.frame["gear"].to_numpy()) if g > 0))

    def trip_index(self) -> np.ndarray:
        """Per sample: the index of the trip (file) it belongs to."""
        out = np.zeros(self.n, dtype=np.int64)
        for i, trip in enumerate(self.trips):
            out[trip.start:trip.stop] = i
        return out

    def trip_list(self) -> list["Trip"]:
        """The trips, or the whole drive as one trip when none were recorded."""
        return self.trips or [Trip(self.source, 0, self.n)]

    def has(self, column: str) -> bool:
        """True when the column exists and was not declared absent."""
        return column in self.frame.columns and column not in self.absent

    @property
    def has_alt_window(self) -> bool:
        return all(c in self.frame.columns for c in ALT_WINDOW_COLUMNS)

    @property
    def has_truth(self) -> bool:
        return any(c.startswith(TRUTH_PREFIX) for c in self.frame.columns)

    def column(self, name: str) -> np.ndarray:
        """The named column as a float64 array (raises DataError when missing)."""
        if not self.has(name):
            raise DataError(f"{self.source}: column '{name}' is not available in this drive")
        return self.frame[name].to_numpy(dtype=np.float64)

    def alt_window(self) -> np.ndarray:
        """The benchmark's local altitude window, shape (n, 21)."""
        if not self.has_alt_window:
            raise DataError(f"{self.source}: columns alt1..alt21 are not available in this drive")
        return self.frame[list(ALT_WINDOW_COLUMNS)].to_numpy(dtype=np.float64)
