"""Training / validation splits of a drive (`--split`, docs/data.md "Splits"): the paper's distance split,
a distance fraction, or whole files held out.

The paper (section 4) trains on the first 36.0 km of its 55.7 km benchmark and validates on the rest;
stage 1 and the epoch selection fit on 0-30 km and monitor on 30-36 km. Every rule here keeps that inner
30/36 proportion of the training part.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .schema import DataError, Trip

OFFICIAL_TRAIN_KM, FIT_KM, BENCHMARK_KM = 36.0, 30.0, 55.7
SHORT_DRIVE_KM = 50.0  # below this the paper's split points scale with the distance
PAPER_FRACTION = OFFICIAL_TRAIN_KM / BENCHMARK_KM  # 0.646: the paper's training share of the distance
SPLIT_HELP = ("auto (default: the paper's split up to 55.7 km, its proportion fraction:0.646 beyond), "
              "paper (0-36 km trains, scaled for drives < 50 km), fraction:F (the first F of the distance "
              "trains), files:N (the last N files validate)")


@dataclass(frozen=True)
class Splits:
    """Boolean masks over samples: fit (0-30 km), monitor (30-36 km), train (0-36 km), validation."""

    fit: np.ndarray
    monitor: np.ndarray
    train: np.ndarray
    val: np.ndarray
    fit_end_km: float
    train_end_km: float
    total_km: float
    rule: str = "paper"  # the rule that made it, as `--split` spells it


@dataclass(frozen=True)
class SplitRule:
    """A parsed `--split` value."""

    kind: str  # "auto" | "paper" | "fraction" | "files"
    value: float = 0.0

    def __str__(self) -> str:
        if self.kind == "fraction":
            return f"fraction:{self.value:g}"
        if self.kind == "files":
            return f"files:{int(self.value)}"
        return self.kind


def parse_split(text: str | SplitRule | None) -> SplitRule:
    """'paper' | 'auto' | 'fraction:0.7' | 'files:2' -> SplitRule; raises DataError on anything else."""
    if isinstance(text, SplitRule):
        return text
    raw = (text or "auto").strip().lower()
    kind, sep, arg = raw.partition(":")
    if kind in ("auto", "paper") and not sep:
        return SplitRule(kind)
    if kind == "fraction" and sep:
        try:
            f = float(arg)
        except ValueError:
            f = float("nan")
        if not 0.0 < f < 1.0:
            raise DataError(f"--split {text!r}: the fraction must be a number between 0 and 1 (exclusive), e.g. fraction:0.65")
        return SplitRule("fraction", f)
    if kind == "files" and sep:
        if not arg.isdigit() or int(arg) < 1:
            raise DataError(f"--split {text!r}: the number of held-out files must be an integer >= 1, e.g. files:1")
        return SplitRule("files", float(int(arg)))
    raise DataError(f"--split {text!r}: unknown split; use {SPLIT_HELP}")


def _by_distance(s: np.ndarray, train: np.ndarray, train_end_km: float, total_km: float, rule: str) -> Splits:
    fit_end = train_end_km * FIT_KM / OFFICIAL_TRAIN_KM
    if train.any():  # 30/36 of the training distance, from where training starts
        start_km = float(s[np.flatnonzero(train)[0]]) / 1000.0
        fit_end = start_km + (train_end_km - start_km) * FIT_KM / OFFICIAL_TRAIN_KM
    fit = train & (s / 1000.0 < fit_end)
    return Splits(fit, train & ~fit, train, ~train, fit_end, train_end_km, total_km, rule)


def distance_splits(s: np.ndarray, official_split: int | None = None, rule: str | SplitRule | None = None,
                    trips: list[Trip] | None = None, source: str = "") -> Splits:
    """Split by the rule (default `auto`).

    `paper`: official training is the first 36.0 km (scaled by distance/55.7 for drives shorter than
    50 km), or the source's own official split (the benchmark folder). `auto`: `paper` up to 55.7 km and
    beyond it the paper's proportion (`fraction:0.646`), so a long log is not validated on ever more
    distance. `fraction:F`: the first F of the distance trains. `files:N`: the last N files validate.
    """
    r = parse_split(rule)
    total_km = float(s[-1]) / 1000.0 if s.size else 0.0
    if r.kind == "files":
        trips = trips or []
        n = int(r.value)
        if n >= len(trips):
            raise DataError(f"{source}: --split files:{n} holds out {n} file(s), but the drive has only "
                            f"{len(trips)} file(s) ({', '.join(t.name for t in trips) or 'one file'}); at least one "
                            "must stay for training (use fraction:F for a single file)")
        first_val = trips[len(trips) - n].start
        train = np.arange(s.size) < first_val
        train_end = float(s[first_val - 1]) / 1000.0
        return _by_distance(s, train, train_end, total_km, str(r))
    if r.kind == "fraction":
        train_end = r.value * total_km
        return _by_distance(s, s / 1000.0 < train_end, train_end, total_km, str(r))
    if official_split is not None:
        train = np.arange(s.size) < official_split
        train_end = float(s[official_split - 1]) / 1000.0 if official_split > 0 else 0.0
        return _by_distance(s, train, train_end, total_km, "paper (official split of the source)")
    if r.kind == "auto" and total_km > BENCHMARK_KM:
        train_end = PAPER_FRACTION * total_km
        return _by_distance(s, s / 1000.0 < train_end, train_end, total_km, f"auto: fraction:{PAPER_FRACTION:.3f}")
    train_end = OFFICIAL_TRAIN_KM if total_km >= SHORT_DRIVE_KM else total_km * OFFICIAL_TRAIN_KM / BENCHMARK_KM
    return _by_distance(s, s / 1000.0 < train_end, train_end, total_km, "paper" if r.kind == "paper" else "auto: paper")


def trip_groups(trips: list[Trip], ends: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """(file name, positions into `ends`) of every trip that has windows in `ends`, in file order.

    The per-file bookkeeping of the validation set: report.md's "validation RMSE per file" reads it.
    """
    ends = np.asarray(ends)
    out = []
    for trip in trips:
        pos = np.flatnonzero((ends >= trip.start) & (ends < trip.stop))
        if pos.size:
            out.append((trip.name, pos))
    return out
