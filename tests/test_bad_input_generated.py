"""Randomly generated corruptions (hypothesis, fixed seed) through the loader and `inspect`
(docs/reliability.md, "Generated corruptions")."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from clitools import CONTRACT, assert_bad_input, assert_no_traceback, cli, csv_text, strict_json
from corruptions import Accept, Reject, base4, set_value, with_header  # noqa: F401 (fixture)

N_ROWS = 1200  # one minute: the loader and `inspect` only
HYPOTHESIS_EXAMPLES = 400
HYPOTHESIS_SEED = 20261213
LEDGER: dict[str, dict[str, set[str]]] = {}


@dataclass
class Variant:
    kind: str
    df: pd.DataFrame | None = None
    text: str | bytes | None = None
    args: list[str] = field(default_factory=list)
    expect: Accept | Reject = field(default_factory=Accept)
    segments: int | None = None


def _is_number(text: str) -> bool:
    from phvehicle.datasets.csvfile import NAN_TOKENS

    t = text.strip()
    if t.lower() in NAN_TOKENS:
        return True
    try:
        float(t)
        return True
    except ValueError:
        pass
    return bool(pd.to_numeric(pd.Series([t, t.replace(",", ".")]), errors="coerce").notna().any())


TEXT = st.text(st.characters(blacklist_categories=("Cc", "Cs", "Zl", "Zp"), blacklist_characters=",;\t\"'"),
               min_size=1, max_size=8).filter(lambda t: t.strip() != "" and not _is_number(t))


@st.composite
def variants(draw, base: pd.DataFrame) -> Variant:
    from phvehicle.datasets.checks import GEAR_INTEGER_TOL, MAX_ABS_VALUE, MAX_ACC_MPS2, MAX_ALTITUDE_M, REVERSE_GEAR
    from phvehicle.datasets.schema import MAX_GEAR, MAX_SPEED_MPS, NEGATIVE_SPEED_NOISE

    n = len(base)
    kind = draw(st.sampled_from(["text", "nan_inf", "time_order", "time_gap", "rate", "gear", "speed", "huge",
                                 "truncate", "columns", "format", "constant"]))
    df = base.copy()
    if kind == "text":
        col, row, txt = draw(st.sampled_from(CONTRACT)), draw(st.integers(0, n - 1)), draw(TEXT)
        return Variant(kind, set_value(df, row, col, txt), expect=Reject(col, row + 2))
    if kind == "nan_inf":
        col = draw(st.sampled_from(CONTRACT))
        start, length = draw(st.integers(0, n - 60)), draw(st.integers(1, 50))
        token = draw(st.sampled_from(["nan", "NaN", "inf", "-inf", "", "NA", "null", "-nan"]))
        df = set_value(df, slice(start, start + length - 1), col, token)
        if draw(st.booleans()):
            inner = 0 < start and start + length < n  # a timed file: up to 3 missing samples are bridged
            return Variant(kind, df, args=["--drop-invalid"], expect=Accept(note=f"dropped {length} rows"),
                           segments=2 if inner and length > 3 else 1)
        return Variant(kind, df, expect=Reject(col, start + 2, "NaN/inf"))
    if kind == "time_order":
        row = draw(st.integers(1, n - 1))
        t = df["time"].to_numpy().copy()
        if draw(st.booleans()):
            t[row] = t[row - 1]
        else:
            t[row - 1], t[row] = t[row], t[row - 1]
        return Variant(kind, df.assign(time=t), expect=Reject("time", row + 2, "not strictly increasing"))
    if kind == "time_gap":  # up to 3 missing samples are bridged, a longer gap starts a segment
        row, extra = draw(st.integers(1, n - 1)), draw(st.one_of(st.floats(0.03, 0.14), st.floats(0.16, 30.0)))
        df = df.assign(time=df["time"] + extra * (df.index >= row))
        if extra < 0.15:
            return Variant(kind, df, expect=Accept(note="bridged 1 short gap(s)"))
        return Variant(kind, df, expect=Accept(note="each starts a new segment"), segments=2)
    if kind == "rate":
        if draw(st.booleans()):  # logged at a lower rate: every m-th sample, true time stamps
            m = draw(st.integers(2, 5))
            df = df.iloc[::m]
            if m <= 4:  # 10, 6.7, 5 Hz are resampled
                return Variant(kind, df, expect=Accept(note="resampled (anti-aliased polyphase FIR)"))
        else:  # time stamps scaled (a wrong clock) to a rate outside 5-200 Hz
            df = df.assign(time=df["time"] * draw(st.one_of(st.floats(0.05, 0.095), st.floats(4.2, 8.0))))
        return Variant(kind, df, expect=Reject("time", 3, "sample rate"))
    if kind == "gear":
        value = draw(st.one_of(st.sampled_from([0, 7, 2.5, -1, 12, 13, 1e9, -0.5]), st.floats(-20, 20)))
        start, length = draw(st.integers(0, n - 60)), draw(st.integers(1, 50))
        df = set_value(df, slice(start, start + length - 1), "gear", float(value))
        if abs(value - round(value)) > GEAR_INTEGER_TOL:
            return Variant(kind, df, expect=Reject("gear", start + 2, "non-integer"))
        if value == REVERSE_GEAR:  # reverse: the rows are dropped, a note says so
            return Variant(kind, df, expect=Accept(note="reversing"))
        if not 0 <= value <= MAX_GEAR:
            return Variant(kind, df, expect=Reject("gear", start + 2, "outside"))
        return Variant(kind, df)
    if kind == "speed":
        value = draw(st.one_of(st.sampled_from([-5.0, -0.2, 150.0, 500.0, 1e6, 99.0]), st.floats(-1000, 1000)))
        start, length = draw(st.integers(0, n - 60)), draw(st.integers(1, 50))
        df = set_value(df, slice(start, start + length - 1), "vel", float(value))
        if value > MAX_SPEED_MPS:
            return Variant(kind, df, expect=Reject("vel", start + 2, "above 100 m/s"))
        if value < -NEGATIVE_SPEED_NOISE:  # reversing: the rows are dropped, a note says so
            return Variant(kind, df, expect=Accept(note="reversing"))
        return Variant(kind, df, expect=Accept(note="clipped small negative speed" if value < 0 else ""))
    if kind == "huge":
        col = draw(st.sampled_from(["trq", "brk", "acc", "alt"]))
        value = draw(st.sampled_from([1.0, -1.0])) * 10.0 ** draw(st.floats(0, 307.5))
        start, length = draw(st.integers(1, n - 60)), draw(st.integers(1, 50))
        df = set_value(df, slice(start, start + length - 1), col, value)
        if col == "brk" and value < 0:
            return Variant(kind, df, expect=Reject("brk", start + 2, "negative brake"))
        limit = {"trq": MAX_ABS_VALUE, "brk": MAX_ABS_VALUE, "acc": MAX_ACC_MPS2, "alt": MAX_ALTITUDE_M}[col]
        if abs(value) > limit:
            return Variant(kind, df, expect=Reject(col, start + 2, r"\|value\| above"))
        return Variant(kind, df)
    if kind == "truncate":
        k = draw(st.integers(0, 60))
        df = df.iloc[:k]
        if k == 0:
            return Variant(kind, df, expect=Reject(None, None, "header only"))
        if k < 25:
            return Variant(kind, df, expect=Reject(None, None, "fewer than min_samples"))
        if not (df["vel"] > 0).any():
            return Variant(kind, df, expect=Reject("vel", None, "never moves"))
        return Variant(kind, df)
    if kind == "columns":
        required = ["vel", "trq"]  # without acc the target is dv/dt of the speed (test_noacc.py)
        drop = draw(st.lists(st.sampled_from(["vel", "trq", "brk", "gear", "alt", "acc"]), unique=True, max_size=3))
        extra = draw(st.lists(st.text("abcdefghijklmnopqrstuvwxyzÄÖÜßé_", min_size=1, max_size=6), unique=True,
                              max_size=3))
        for j, name in enumerate(extra):
            df[f"x_{name}"] = draw(st.sampled_from(["text", 1.5, np.nan, "1,2"]))
        df = df.drop(columns=drop)
        if set(drop) & set(required):
            first = next(c for c in required if c in drop)
            return Variant(kind, df, expect=Reject(first, None, "missing required"))
        if drop:  # an optional channel the file lacks is absent, with a note
            return Variant(kind, df, expect=Accept(note=f"({sorted(drop)[0]} not in the file)"))
        return Variant(kind, df, expect=Accept(same=True))
    if kind == "format":
        sep = draw(st.sampled_from([",", ";", "\t"]))
        decimal = draw(st.sampled_from([".", ","])) if sep != "," else "."
        names = [draw(st.sampled_from([c, c.upper(), c.title(), f" {c} ", f'"{c}"'])) for c in CONTRACT]
        text = with_header(df, names, sep=sep, decimal=decimal)
        text = "\n" * draw(st.integers(0, 2)) + text + "\n" * draw(st.integers(0, 3))
        if draw(st.booleans()):
            text = text.replace("\n", "\r\n")
        raw = ("\ufeff" if draw(st.booleans()) else "") + text
        return Variant(kind, text=raw, expect=Accept(same=True))
    # constant columns
    cols = draw(st.lists(st.sampled_from(CONTRACT[1:]), unique=True, min_size=1))
    for c in cols:
        df[c] = df[c].iloc[draw(st.integers(0, n - 1))]
    if not (df["vel"] > 0).any():
        return Variant(kind, df, expect=Reject("vel", None, "never moves"))
    if "acc" in cols and _varies_unlike(df):  # a constant acc while the speed changes: no accelerometer (rule 11)
        return Variant(kind, df, expect=Reject("acc", None, "no accelerometer reading"))
    return Variant(kind, df)


def _varies_unlike(df: pd.DataFrame) -> bool:
    """dv/dt (centred over +-1 s) minus acc varies by more than FILL_MISMATCH_MPS2 RMS over the drive, and most
    rows move: rule 11's refusal of an acc that is a line (here a constant) not following the speed."""
    from phvehicle.datasets.fills import FILL_MISMATCH_MPS2, FILL_MOVING_MPS

    t, v, a = (df[c].to_numpy(dtype=float) for c in ("time", "vel", "acc"))
    if v.mean() < FILL_MOVING_MPS:
        return False
    k = 20  # 1 s at 20 Hz
    d = (v[2 * k:] - v[:-2 * k]) / (t[2 * k:] - t[:-2 * k]) - a[k:-k]
    return bool(np.sqrt(np.mean((d - d.mean()) ** 2)) > FILL_MISMATCH_MPS2)


@pytest.fixture(scope="module")
def base1(base4) -> pd.DataFrame:
    return base4.iloc[:N_ROWS].reset_index(drop=True)


def test_hypothesis_corruptions_through_inspect(base1, tmp_path, capsys):
    """Random corruptions of a valid drive: each one is accepted as documented or refused with exit 2
    and one line naming file, column and first line; never a traceback or a numpy warning."""
    from phvehicle.datasets.io import load_drive

    clean_path = tmp_path / "clean.csv"
    clean_path.write_text(csv_text(base1))
    clean = load_drive(clean_path).frame
    counter = iter(range(10**9))

    @seed(HYPOTHESIS_SEED)  # the same files on every run (docs/reliability.md quotes their counts)
    @settings(max_examples=HYPOTHESIS_EXAMPLES, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(v=variants(base1))
    def check(v: Variant) -> None:
        content = v.text if v.text is not None else csv_text(v.df)
        data = content if isinstance(content, bytes) else content.encode("utf-8")
        path = tmp_path / f"v{next(counter)}" / "drive.csv"
        path.parent.mkdir()
        path.write_bytes(data)
        key = hashlib.sha256(data + repr(v.args).encode()).hexdigest()
        o = cli(["inspect", path, "--json", *v.args], capsys)
        if isinstance(v.expect, Reject):
            assert_bad_input(o, path, v.expect.column, v.expect.line, v.expect.pattern)
        else:
            assert_no_traceback(o)
            assert o.rc == 0, (v.kind, o.err)
            info = strict_json(o.out)
            assert isinstance(info["bias_b_star"], float) and isinstance(info["distance_km"], float)
            if v.expect.note:
                assert any(v.expect.note in n for n in info["notes"]), (v.expect.note, info["notes"])
            if v.segments is not None:
                assert info["segments"] == v.segments
            if v.expect.same:
                pd.testing.assert_frame_equal(load_drive(path).frame, clean, check_exact=True)
        outcome = "exit 2" if isinstance(v.expect, Reject) else "accepted"
        LEDGER.setdefault(v.kind, {}).setdefault(outcome, set()).add(key)
        shutil.rmtree(path.parent)

    check()
    distinct = {k for kinds in LEDGER.values() for keys in kinds.values() for k in keys}
    summary = {kind: {o: len(keys) for o, keys in outcomes.items()} for kind, outcomes in sorted(LEDGER.items())}
    print(f"\nhypothesis: {len(distinct)} distinct corrupted files, all handled as documented: {summary}")
    if os.environ.get("PHVEHICLE_RELIABILITY_LEDGER"):
        Path(os.environ["PHVEHICLE_RELIABILITY_LEDGER"]).write_text(json.dumps(summary, indent=1))
    assert len(distinct) >= 0.9 * HYPOTHESIS_EXAMPLES
    assert len(LEDGER) == 12  # every corruption kind was generated
