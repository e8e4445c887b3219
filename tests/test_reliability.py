"""Reliability: corrupted input files, degenerate data, model spec errors, interruption, reproducibility.

Every bad-input case runs through `inspect`, `fit` and `predict` (in-process, `phvehicle.cli.main`) and
must either succeed as documented in docs/reliability.md or exit with code 2 and one line naming the
file, the column and the rows. No case may leave a traceback, a partial run folder, a numpy warning
(overflow, invalid value) or a NaN/inf in a written file. `python tests/test_reliability.py` prints
the case table of docs/reliability.md from the registry below (a test checks the page matches).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd
import pytest

from phvehicle.cli import main

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "reliability.md"
CONTRACT = ["time", "vel", "trq", "brk", "gear", "alt", "acc"]
# the CLI pins OMP/OpenBLAS/MKL threads to PHVEHICLE_THREADS itself; the tests rely on that
ENV = {k: v for k, v in os.environ.items()
       if k not in ("PHVEHICLE_DEBUG", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
ENV["PHVEHICLE_THREADS"] = "1"
SEED, MINUTES = 3, 4.0  # a 4-minute, 4.2 km simulated drive


# --------------------------------------------------------------------------------------------------
# running the CLI


@dataclass
class Outcome:
    rc: int
    out: str
    err: str
    numpy_warnings: list[str]


def cli(argv: list[str], capsys) -> Outcome:
    """`phvehicle ARGV` in-process; numpy RuntimeWarnings (overflow, invalid value) are collected."""
    capsys.readouterr()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        try:
            rc = main([str(a) for a in argv])
        except SystemExit as exc:  # argparse
            rc = int(exc.code)
    out, err = capsys.readouterr()
    numeric = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    return Outcome(rc, out, err, numeric)


def run_subprocess(argv: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "phvehicle.cli", *map(str, argv)], capture_output=True, text=True,
                          env=ENV, timeout=timeout, cwd=REPO)


def assert_no_traceback(o: Outcome | subprocess.CompletedProcess) -> None:
    err = o.err if isinstance(o, Outcome) else o.stderr
    assert "Traceback" not in err and "internal error" not in err, err
    if isinstance(o, Outcome):
        assert not o.numpy_warnings, o.numpy_warnings


def assert_bad_input(o: Outcome, path: Path, column: str | None, line: int | None, pattern: str = "") -> str:
    """Exit 2 with one line on stderr naming the file, the column and the first offending line."""
    assert_no_traceback(o)
    assert o.rc == 2, (o.rc, o.err)
    lines = o.err.strip().splitlines()
    assert len(lines) == 1, o.err
    msg = lines[0]
    assert msg.startswith("phvehicle: error: "), msg
    assert str(path) in msg, msg
    if column is not None:
        assert f"'{column}'" in msg, msg
    if line is not None:
        assert re.search(rf"(line\(s\) |rows \[|line ){line}\b", msg), msg
    if pattern:
        assert re.search(pattern, msg), (pattern, msg)
    return msg


def strict_json(text: str):
    """json.loads that refuses NaN/Infinity (they are not JSON)."""
    def refuse(token):
        raise AssertionError(f"non-finite number {token} in JSON output")
    return json.loads(text, parse_constant=refuse)


def leftovers(folder: Path) -> list[str]:
    """Hidden staging / replaced / temporary files that a finished command must not leave."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") or p.name.endswith(".tmp"))


def tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------------------------------
# the drives


def simulated(seed: int = SEED, minutes: float = MINUTES) -> pd.DataFrame:
    from phvehicle.datasets.simulator import simulate

    return simulate(seed, minutes).frame


def contract_frame(frame: pd.DataFrame) -> pd.DataFrame:
    return frame[CONTRACT].copy()


def csv_text(df: pd.DataFrame, **kwargs) -> str:
    return df.to_csv(index=False, lineterminator="\n", **kwargs)


# --------------------------------------------------------------------------------------------------
# the registry of named corruption cases (docs/reliability.md's table is printed from it)


@dataclass(frozen=True)
class Accept:
    """Succeeds. `same`: loads to exactly the clean file's frame (and predicts the same CSV)."""

    same: bool = False
    note: str = ""  # a substring of one of the notes `inspect` prints

    def describe(self, command: str) -> str:
        if command == "fit":
            return "trains"
        text = "ok" + (", = clean" if self.same else "")
        return text + (f" (note: {self.note})" if self.note and command == "inspect" else "")


@dataclass(frozen=True)
class Reject:
    """Exit 2, one line naming the file, `column` and first `line` (None where not applicable)."""

    column: str | None
    line: int | None
    pattern: str = ""

    def describe(self, command: str = "") -> str:
        where = " ".join(x for x in (f"'{self.column}'" if self.column else "",
                                     f"line {self.line}" if self.line else "") if x)
        return "exit 2" + (f": {where}" if where else "")


@dataclass(frozen=True)
class Case:
    name: str
    group: str
    build: Callable[[pd.DataFrame], tuple[str | bytes, list[str]]]
    inspect: Accept | Reject
    fit: Accept | Reject | None = None  # None: as inspect
    predict: Accept | Reject | None = None
    known_issue: dict[str, str] = field(default_factory=dict)  # command -> why it fails today (xfail)

    def expect(self, command: str) -> Accept | Reject:
        return getattr(self, command) or self.inspect


def _set(df: pd.DataFrame, rows, column: str, value) -> pd.DataFrame:
    out = df.astype({column: object}) if isinstance(value, str) else df.copy()
    if isinstance(value, float) and out[column].dtype.kind == "i":
        out = out.astype({column: float})
    out.loc[rows, column] = value
    return out


def _plain(df: pd.DataFrame, args: list[str] | None = None) -> tuple[str, list[str]]:
    return csv_text(df), args or []


def _header(df: pd.DataFrame, names: list[str], **kwargs) -> str:
    text = csv_text(df, **kwargs)
    return kwargs.get("sep", ",").join(names) + "\n" + text.split("\n", 1)[1]


def _everything(df: pd.DataFrame) -> tuple[bytes, list[str]]:
    """`;` and decimal comma, BOM, odd and unicode header names, CRLF, extra columns, blank lines."""
    extra = df.assign(comment="ok", Breite=45.0)
    names = ['"Time"', " VEL ", "Trq", "Bremse_ß", "GEAR", "alt", "acc", "comment", "Breite"]
    cols = [*df.columns]
    order = [*cols, "comment", "Breite"]
    if len(order) != len(names):  # true_* columns of the simulator file are kept with their names
        names = names[:7] + cols[7:] + names[7:]
    text = "\n\n" + _header(extra[order], names, sep=";", decimal=",") + "\n\n\n"
    return "\ufeff".encode() + text.replace("\n", "\r\n").encode(), ["--columns", "brk=bremse_ß"]


def _blank_line_inside(df: pd.DataFrame) -> tuple[str, list[str]]:
    lines = csv_text(df).split("\n")
    lines.insert(1001, "")  # after data row 999 (line 1001): the blank line is line 1002
    return "\n".join(lines), []


def _unsorted(df: pd.DataFrame) -> pd.DataFrame:
    out = df.copy()
    out.loc[200:209, "time"] = out.loc[200:209, "time"].to_numpy()[::-1]
    return out


def _constant(df: pd.DataFrame) -> pd.DataFrame:
    return df.assign(vel=10.0, trq=50.0, brk=0.0, gear=3, alt=300.0, acc=0.0)


def _latin1(df: pd.DataFrame) -> tuple[bytes, list[str]]:
    return _header(df, ["time", "Geschw_ü", *CONTRACT[2:]]).encode("latin-1"), ["--columns", "vel=geschw_ü"]


def _unicode_mapped(df: pd.DataFrame) -> tuple[str, list[str]]:
    names = ["Zeit_秒", "Geschwindigkeit_Ü", "Moment", "Bremse", "Gang", "Höhe", "Beschleunigung_ẍ"]
    cmap = "time=zeit_秒,vel=geschwindigkeit_ü,trq=moment,brk=bremse,gear=gang,alt=höhe,acc=beschleunigung_ẍ"
    return _header(df, names), ["--columns", cmap]


def _unit_mps(df: pd.DataFrame, column: str, factor: float) -> pd.DataFrame:
    return df.assign(**{column: df[column] * factor})


def _jitter(df: pd.DataFrame) -> pd.DataFrame:
    return df.assign(time=df["time"] + np.random.default_rng(0).uniform(-5e-4, 5e-4, len(df)))


BRK_REQUIRED = Reject("brk", None, "brake channel")
# phvehicle/datasets/preprocessing.py normalisation() takes np.std over an empty training mask when a run
# is applied to a drive that never moves: three numpy RuntimeWarnings reach stderr (the output is right).
STANDSTILL_STD: dict[str, str] = {}  # fixed: normalisation skips an empty training segment
GEAR7 = Reject("gear", 3002, r"\[7\]")
SHORT = Reject("vel", None, r"covers \d+\.\d+ km")

CASES: list[Case] = [
    # columns
    Case("missing column acc", "columns", lambda d: _plain(d.drop(columns="acc")), Reject("acc", None, "missing required")),
    Case("missing columns vel and trq", "columns", lambda d: _plain(d.drop(columns=["vel", "trq"])),
         Reject("vel", None, r"missing required column\(s\) 'vel'.*'trq'")),
    Case("missing column brk", "columns", lambda d: _plain(d.drop(columns="brk")),
         Accept(note="the brake channel is off"), Accept(), BRK_REQUIRED),
    Case("brk declared absent (--columns brk=none)", "columns",
         lambda d: _plain(d.drop(columns="brk"), ["--columns", "brk=none"]), Accept(), Accept(), BRK_REQUIRED),
    Case("missing time column", "columns", lambda d: _plain(d.drop(columns="time")),
         Accept(same=True, note="no time column, 20 Hz assumed")),
    Case("extra columns (text and numbers)", "columns",
         lambda d: _plain(d.assign(comment="x;y", lat=45.1, Unnamed=np.arange(len(d)))), Accept(same=True)),
    Case("duplicated column name", "columns", lambda d: (_header(d, ["time", "vel", "vel", *CONTRACT[3:]]), []),
         Reject("vel", None, "appears 2 times")),
    # text in numeric columns
    Case("text in vel", "text", lambda d: _plain(_set(d, 100, "vel", "abc")), Reject("vel", 102, "non-numeric")),
    Case("text in gear", "text", lambda d: _plain(_set(d, 3000, "gear", "N")), Reject("gear", 3002, "non-numeric")),
    Case("clock time in time", "text", lambda d: _plain(_set(d, 10, "time", "00:00:10")), Reject("time", 12)),
    Case("number with unit in acc", "text", lambda d: _plain(_set(d, 50, "acc", "0.3 m/s2")), Reject("acc", 52)),
    # NaN and inf
    Case("NaN block in acc", "nan/inf", lambda d: _plain(_set(d, slice(100, 150), "acc", np.nan)),
         Reject("acc", 102, "NaN/inf")),
    Case("inf block in trq", "nan/inf", lambda d: _plain(_set(d, slice(2000, 2010), "trq", np.inf)),
         Reject("trq", 2002, "NaN/inf")),
    Case("-inf in alt", "nan/inf", lambda d: _plain(_set(d, 4000, "alt", -np.inf)), Reject("alt", 4002)),
    Case("empty fields in brk", "nan/inf", lambda d: _plain(_set(d, slice(500, 505), "brk", "")), Reject("brk", 502)),
    Case("blank line inside the data", "nan/inf", _blank_line_inside, Reject(None, 1002, "NaN/inf")),
    Case("NaN block with --drop-invalid", "nan/inf",
         lambda d: _plain(_set(d, slice(2000, 2050), "acc", np.nan), ["--drop-invalid"]),
         Accept(note="dropped 51 rows with NaN/inf")),
    # time
    Case("duplicated time", "time", lambda d: _plain(_set(d, 101, "time", float(d.time[100]))),
         Reject("time", 103, "not strictly increasing")),
    Case("unsorted time", "time", lambda d: _plain(_unsorted(d)), Reject("time", 203, "not strictly increasing")),
    Case("gap in time (2 s)", "time", lambda d: _plain(d.assign(time=d.time + 2.0 * (d.index >= 1000))),
         Accept(note="each starts a new segment")),
    Case("short gap in time (0.1 s)", "time", lambda d: _plain(d.assign(time=d.time + 0.1 * (d.index >= 1000))),
         Accept(note="bridged 1 short gap(s)")),
    Case("10 Hz log", "time", lambda d: _plain(d.iloc[::2]), Accept(note="resampled (anti-aliased polyphase FIR) 2400 rows at 10 Hz")),
    Case("10 Hz log with --resample (no effect)", "time", lambda d: _plain(d.iloc[::2], ["--resample"]),
         Accept(note="resampled (anti-aliased polyphase FIR) 2400 rows at 10 Hz")),
    Case("4 Hz log", "time", lambda d: _plain(d.iloc[::5]), Reject("time", 3, "sample rate 4 Hz")),
    Case("time scaled by 2 (inconsistent with vel and acc)", "time", lambda d: _plain(d.assign(time=d.time * 2)),
         Reject("time", None, "runs too fast for vel and acc")),
    Case("time in milliseconds", "time", lambda d: _plain(d.assign(time=d.time * 1000)),
         Reject("time", None, "milliseconds")),
    Case("time jitter below 2 %", "time", lambda d: _plain(_jitter(d)), Accept(same=True)),
    # gear
    Case("gear 0 (neutral) while driving", "gear", lambda d: _plain(_set(d, slice(3000, 3100), "gear", 0)), Accept()),
    Case("gear 7 (not in the model spec)", "gear", lambda d: _plain(_set(d, slice(3000, 3100), "gear", 7)),
         Accept(), Accept(), GEAR7),  # fit: `gears = "auto"` learns a 7th kernel (flagged as weak)
    Case("gear 2.5", "gear", lambda d: _plain(_set(d, slice(3000, 3100), "gear", 2.5)),
         Reject("gear", 3002, "non-integer")),
    Case("gear -1", "gear", lambda d: _plain(_set(d, slice(3000, 3100), "gear", -1)), Reject("gear", 3002, "outside 0..12")),
    Case("gear 13", "gear", lambda d: _plain(_set(d, slice(3000, 3100), "gear", 13)), Reject("gear", 3002, "outside 0..12")),
    # speed
    Case("negative speed (-5 m/s)", "speed", lambda d: _plain(_set(d, slice(300, 310), "vel", -5.0)),
         Reject("vel", 302, "negative speed")),
    Case("negative speed noise (-0.2 m/s at standstill)", "speed",
         lambda d: _plain(_set(d, slice(0, 20), "vel", -0.2)), Accept(same=True, note="clipped small negative speed")),
    Case("absurd speed (500 m/s)", "speed", lambda d: _plain(_set(d, slice(300, 310), "vel", 500.0)),
         Reject("vel", 302, "above 100 m/s")),
    Case("speed in km/h (max 79)", "speed", lambda d: _plain(_unit_mps(d, "vel", 3.6)), Reject("vel", None, "km/h")),
    Case("speed in mph", "speed", lambda d: _plain(_unit_mps(d, "vel", 2.23694)), Reject("vel", None, "mph")),
    Case("acceleration in g", "speed", lambda d: _plain(_unit_mps(d, "acc", 1 / 9.81)), Reject("acc", None, "in g")),
    # constant signals
    Case("constant signals (10 m/s, one gear)", "constant", lambda d: _plain(_constant(d)), Accept(),
         Reject("vel", None, "constant signals"), Accept()),
    Case("vehicle never moves", "constant", lambda d: _plain(d.assign(vel=0.0, acc=0.02)),
         Reject("vel", None, "never moves"), SHORT, Accept(), STANDSTILL_STD),
    Case("no braking (brk all 0)", "constant", lambda d: _plain(d.assign(brk=0.0)), Accept()),
    # size
    Case("empty file", "size", lambda d: ("", []), Reject(None, None, "empty file")),
    Case("blank lines only", "size", lambda d: ("\n\n \n", []), Reject(None, None, "empty file")),
    Case("header only", "size", lambda d: (",".join(CONTRACT) + "\n", []), Reject(None, None, "header only")),
    Case("single row", "size", lambda d: _plain(d.iloc[:1]), Reject(None, None, r"1 data row\(s\)")),
    Case("24 rows", "size", lambda d: _plain(d.iloc[:24]), Reject(None, None, "fewer than min_samples=25")),
    Case("25 rows, standing", "size", lambda d: _plain(d.iloc[:25]), Reject("vel", None, "never moves"), SHORT,
         Reject(None, None, "history window of 26 samples")),
    Case("1.3 km drive", "size", lambda d: _plain(d.iloc[:1500]), Accept(), SHORT, Accept()),
    # huge values
    Case("huge trq (1e300)", "huge", lambda d: _plain(_set(d, slice(200, 210), "trq", 1e300)),
         Reject("trq", 202, r"above 1e\+12")),
    Case("huge acc (1e6 m/s^2)", "huge", lambda d: _plain(_set(d, slice(200, 210), "acc", 1e6)),
         Reject("acc", 202, "above 100 m/s")),
    Case("huge alt (1e7 m)", "huge", lambda d: _plain(_set(d, slice(200, 210), "alt", 1e7)),
         Reject("alt", 202, "above 10000 m")),
    Case("1e999 (overflows to inf) in brk", "huge", lambda d: _plain(_set(d, 200, "brk", "1e999")),
         Reject("brk", 202, "NaN/inf")),
    Case("large but plausible (acc transient 40, trq in N mm)", "huge",
         lambda d: _plain(_set(_unit_mps(d, "trq", 1000.0), [0, 1, 2], "acc", 40.0)), Accept(note="transient")),
    # delimiters, encodings, header names
    Case("semicolon delimiter, decimal comma", "format", lambda d: (csv_text(d, sep=";", decimal=","), []), Accept(same=True)),
    Case("semicolon delimiter, decimal point", "format", lambda d: (csv_text(d, sep=";"), []), Accept(same=True)),
    Case("tab delimiter", "format", lambda d: (csv_text(d, sep="\t"), []), Accept(same=True)),
    Case("UTF-8 BOM", "format", lambda d: ("\ufeff".encode() + csv_text(d).encode(), []), Accept(same=True)),
    Case("odd header names (quotes, case, spaces)", "format",
         lambda d: (_header(d, ['"Time"', " VEL ", "Trq ", "'BRK'", "  Gear", "ALT", '"acc"']), []), Accept(same=True)),
    Case("unicode header names, mapped with --columns", "format", _unicode_mapped, Accept(same=True)),
    Case("unicode header name, not mapped", "format",
         lambda d: (_header(d, ["time", "Geschwindigkeit_Ü", *CONTRACT[2:]]), []), Reject("vel", None, "missing required")),
    Case("Latin-1 file, mapped header", "format", _latin1, Accept(same=True, note="Latin-1")),
    Case("trailing blank lines", "format", lambda d: (csv_text(d) + "\n\n   \n\n", []), Accept(same=True)),
    Case("trailing empty rows (,,,)", "format", lambda d: (csv_text(d) + ",,,,,,\n" * 3, []), Accept(same=True)),
    Case("leading blank lines", "format", lambda d: ("\n\n" + csv_text(d), []), Accept(same=True)),
    Case("CRLF line ends", "format", lambda d: (csv_text(d).replace("\n", "\r\n"), []), Accept(same=True)),
    Case("all of the above at once", "format", _everything, Accept(same=True)),
    Case("unbalanced quote", "format", lambda d: (csv_text(d).replace("\n0.1", '\n"0.1', 1), []),
         Reject(None, None, "malformed CSV")),
    Case("binary garbage", "format", lambda d: (bytes(range(256)) * 40, []), Reject(None, None, "missing required")),
]


def case_table() -> str:
    rows = ["| # | group | case | inspect | fit | predict |", "|---|---|---|---|---|---|"]
    for i, c in enumerate(CASES, 1):
        cells = [c.expect(k).describe(k) + (" (+ numpy warnings: known issue)" if k in c.known_issue else "")
                 for k in ("inspect", "fit", "predict")]
        rows.append(f"| {i} | {c.group} | {c.name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def cases_for(command: str) -> list:
    return [pytest.param(c, id=c.name, marks=[pytest.mark.xfail(reason=c.known_issue[command], strict=False)]
                         if command in c.known_issue else []) for c in CASES]


@pytest.fixture(scope="module")
def base4() -> pd.DataFrame:
    return contract_frame(simulated())


@pytest.fixture(scope="module")
def case_dir(tmp_path_factory, base4) -> dict[str, tuple[Path, list[str]]]:
    """Every named case written to its own folder (so truth.json and neighbours never interfere)."""
    root = tmp_path_factory.mktemp("cases")
    files = {}
    for i, c in enumerate(CASES):
        content, args = c.build(base4)
        folder = root / f"c{i:02d}"
        folder.mkdir()
        path = folder / "drive.csv"
        path.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8"))
        files[c.name] = (path, args)
    clean = root / "clean"
    clean.mkdir()
    (clean / "drive.csv").write_text(csv_text(base4), encoding="utf-8")
    files["clean"] = (clean / "drive.csv", [])
    return files


def test_case_names_are_unique():
    assert len({c.name for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", cases_for("inspect"))
def test_corrupted_file_through_inspect(case, case_dir, capsys):
    from phvehicle.datasets.io import load_drive, parse_column_map

    path, args = case_dir[case.name]
    o = cli(["inspect", path, "--json", *args], capsys)
    expect = case.expect("inspect")
    if isinstance(expect, Reject):
        assert_bad_input(o, path, expect.column, expect.line, expect.pattern)
        return
    assert_no_traceback(o)
    assert o.rc == 0, o.err
    info = strict_json(o.out)
    for key in ("n_samples", "duration_s", "distance_km", "bias_b_star", "vel_rmse_raw", "vel_rmse_corrected"):
        assert isinstance(info[key], (int, float)), (key, info[key])  # never a NaN turned into null
    if expect.note:
        assert any(expect.note in n for n in info["notes"]), info["notes"]
    if expect.same:
        cmap = parse_column_map(args[args.index("--columns") + 1]) if "--columns" in args else None
        got = load_drive(path, cmap).frame
        pd.testing.assert_frame_equal(got, load_drive(case_dir["clean"][0]).frame, check_exact=True)


class _TrainingReached(BaseException):
    """Raised by the stubbed identification: the file passed every check `fit` makes before training."""


@pytest.mark.parametrize("case", cases_for("fit"))
def test_corrupted_file_through_fit(case, case_dir, tmp_path, capsys, monkeypatch):
    """Invalid files fail before training; accepted ones reach training (stubbed here: one real fit of
    the accepted format corruptions is `test_accepted_corruptions_fit_like_the_clean_file`)."""
    import phvehicle.training.pipeline as pipeline

    reached = []
    if hasattr(pipeline, "_identify"):  # the real setup runs (spec check, preprocessing, windows)
        def stub(spec, cfg, setup, *args, **kwargs):
            reached.append(setup.prep.drive)
            raise _TrainingReached

        monkeypatch.setattr(pipeline, "_identify", stub)
    else:  # pragma: no cover (older pipeline layout)
        real = pipeline.check_drive

        def stub(drive, spec, cfg, **kwargs):
            real(spec, drive)
            reached.append(drive)
            raise _TrainingReached

        monkeypatch.setattr(pipeline, "fit", stub)
    path, args = case_dir[case.name]
    out = tmp_path / "runs" / "r"
    expect = case.expect("fit")
    if isinstance(expect, Reject):
        o = cli(["fit", path, "--out", out, "--quiet", "--no-blackbox", *args], capsys)
        assert_bad_input(o, path, expect.column, expect.line, expect.pattern)
        assert not reached
    else:
        with pytest.raises(_TrainingReached):
            main(["fit", str(path), "--out", str(out), "--quiet", "--no-blackbox", *args])
        assert len(reached) == 1 and reached[0].n >= 25
        assert np.isfinite(reached[0].frame.drop(columns="segment").to_numpy(dtype=float)).all()
    assert not out.exists()  # no partial run folder, and nothing staged left behind
    assert not (out.parent.exists() and leftovers(out.parent))


@pytest.fixture(scope="module")
def clean_prediction(fitted_run, case_dir, tmp_path_factory) -> bytes:
    out = tmp_path_factory.mktemp("pred") / "clean.csv"
    assert main(["predict", str(fitted_run), str(case_dir["clean"][0]), "--out", str(out)]) == 0
    return out.read_bytes()


@pytest.mark.parametrize("case", cases_for("predict"))
def test_corrupted_file_through_predict(case, case_dir, fitted_run, clean_prediction, tmp_path, capsys):
    path, args = case_dir[case.name]
    out = tmp_path / "pred.csv"
    before = tree_digest(fitted_run)
    o = cli(["predict", fitted_run, path, "--out", out, *args], capsys)
    expect = case.expect("predict")
    if isinstance(expect, Reject):
        assert_bad_input(o, path, expect.column, expect.line, expect.pattern)
        assert not out.exists()
    else:
        assert_no_traceback(o)
        assert o.rc == 0, o.err
        table = pd.read_csv(out)
        assert len(table) > 0 and np.isfinite(table.to_numpy(dtype=float)).all()
        if expect.same:
            assert out.read_bytes() == clean_prediction
    assert leftovers(tmp_path) == []
    assert tree_digest(fitted_run) == before  # the run is only read


def test_docs_table_lists_every_case():
    text = DOC.read_text(encoding="utf-8")
    assert case_table() in text, "docs/reliability.md: regenerate the table with `python tests/test_reliability.py`"
    rejects = sum(isinstance(c.expect(k), Reject) for c in CASES for k in ("inspect", "fit", "predict"))
    assert f"{len(CASES)} named cases" in text and f"{3 * len(CASES)} command runs" in text
    assert f"{rejects} end in exit 2" in text and f"{3 * len(CASES) - rejects} succeed" in text


# --------------------------------------------------------------------------------------------------
# hypothesis: randomly generated corruptions through the loader and `inspect`

from hypothesis import HealthCheck, given, seed, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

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
    from phvehicle.datasets.io import _NAN_TOKENS

    t = text.strip()
    if t.lower() in _NAN_TOKENS:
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
    from phvehicle.datasets.io import GEAR_INTEGER_TOL, MAX_ABS_VALUE, MAX_ACC_MPS2, MAX_ALTITUDE_M
    from phvehicle.datasets.schema import MAX_GEAR, MAX_SPEED_MPS, NEGATIVE_SPEED_NOISE

    n = len(base)
    kind = draw(st.sampled_from(["text", "nan_inf", "time_order", "time_gap", "rate", "gear", "speed", "huge",
                                 "truncate", "columns", "format", "constant"]))
    df = base.copy()
    if kind == "text":
        col, row, txt = draw(st.sampled_from(CONTRACT)), draw(st.integers(0, n - 1)), draw(TEXT)
        return Variant(kind, _set(df, row, col, txt), expect=Reject(col, row + 2))
    if kind == "nan_inf":
        col = draw(st.sampled_from(CONTRACT))
        start, length = draw(st.integers(0, n - 60)), draw(st.integers(1, 50))
        token = draw(st.sampled_from(["nan", "NaN", "inf", "-inf", "", "NA", "null", "-nan"]))
        df = _set(df, slice(start, start + length - 1), col, token)
        if draw(st.booleans()):
            inner = 0 < start and start + length < n
            return Variant(kind, df, args=["--drop-invalid"], expect=Accept(note=f"dropped {length} rows"),
                           segments=2 if inner else 1)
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
        args = ["--resample"] if draw(st.booleans()) else []  # no effect any more
        if extra < 0.15:
            return Variant(kind, df, args=args, expect=Accept(note="bridged 1 short gap(s)"))
        return Variant(kind, df, args=args, expect=Accept(note="each starts a new segment"), segments=2)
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
        df = _set(df, slice(start, start + length - 1), "gear", float(value))
        if abs(value - round(value)) > GEAR_INTEGER_TOL:
            return Variant(kind, df, expect=Reject("gear", start + 2, "non-integer"))
        if not 0 <= value <= MAX_GEAR:
            return Variant(kind, df, expect=Reject("gear", start + 2, "outside"))
        return Variant(kind, df)
    if kind == "speed":
        value = draw(st.one_of(st.sampled_from([-5.0, -0.2, 150.0, 500.0, 1e6, 99.0]), st.floats(-1000, 1000)))
        start, length = draw(st.integers(0, n - 60)), draw(st.integers(1, 50))
        df = _set(df, slice(start, start + length - 1), "vel", float(value))
        if value > MAX_SPEED_MPS:
            return Variant(kind, df, expect=Reject("vel", start + 2, "above 100 m/s"))
        if value < -NEGATIVE_SPEED_NOISE:
            return Variant(kind, df, expect=Reject("vel", start + 2, "negative speed"))
        return Variant(kind, df, expect=Accept(note="clipped small negative speed" if value < 0 else ""))
    if kind == "huge":
        col = draw(st.sampled_from(["trq", "brk", "acc", "alt"]))
        value = draw(st.sampled_from([1.0, -1.0])) * 10.0 ** draw(st.floats(0, 307.5))
        start, length = draw(st.integers(1, n - 60)), draw(st.integers(1, 50))
        df = _set(df, slice(start, start + length - 1), col, value)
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
        required = ["vel", "trq", "acc"]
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
        text = _header(df, names, sep=sep, decimal=decimal)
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
    return Variant(kind, df)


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


# --------------------------------------------------------------------------------------------------
# real subprocesses: no traceback reaches the terminal


def test_subprocess_bad_input_prints_one_line(case_dir, fitted_run, tmp_path):
    """The real command line (three processes at once): exit 2, one line, no traceback, nothing written."""
    runs = {"text in vel": "fit", "gear 7 (not in the model spec)": "predict", "binary garbage": "inspect"}
    procs = {}
    for i, (name, command) in enumerate(runs.items()):
        path, args = case_dir[name]
        argv = {"fit": ["fit", path, "--out", tmp_path / f"r{i}", "--no-blackbox"],
                "predict": ["predict", fitted_run, path, "--out", tmp_path / f"p{i}.csv"],
                "inspect": ["inspect", path]}[command]
        procs[name] = (path, subprocess.Popen([sys.executable, "-m", "phvehicle.cli", *map(str, argv), *args],
                                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                                              cwd=REPO))
    for name, (path, proc) in procs.items():
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 2 and "Traceback" not in err, (name, err)
        assert len(err.strip().splitlines()) == 1 and str(path) in err, (name, err)
    assert sorted(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------------
# model spec errors name the key


SPEC_CASES = {
    "invalid TOML": ("[vehicle\nmass_kg = 1", "invalid TOML"),
    "unknown table": ("[engine]\npower = 1\n", r"unknown table \[engine\]"),
    "unknown key": ("[vehicle]\nmas_kg = 1500.0\n", r"\[vehicle\] mas_kg"),
    "unknown channel feature": ('[residual]\nfeatures = ["banana"]\n', r"\[residual\] features"),
    "unknown road term": ('[road]\nterms = ["c5"]\n', r"\[road\] terms"),
    "unknown grade mode": ('[grade]\nmode = "gps"\n', r"\[grade\] mode"),
    "table is a value": ("vehicle = 3\n", r"\[vehicle\] must be a table"),
    "wrong type: string for float": ('[vehicle]\nmass_kg = "heavy"\n', r"\[vehicle\] mass_kg"),
    "wrong type: int for bool": ("[drive]\nenabled = 1\n", r"\[drive\] enabled"),
    "wrong type: scalar for list": ("[drive]\ngears = 3\n", r"\[drive\] gears"),
    "wrong type: list item": ('[drive]\ngears = [1, "2"]\n', r"\[drive\] gears"),
    "negative mass": ("[vehicle]\nmass_kg = -5.0\n", r"\[vehicle\] mass_kg"),
    "infinite mass": ("[vehicle]\nmass_kg = inf\n", r"\[vehicle\] mass_kg"),
    "NaN mass": ("[vehicle]\nmass_kg = nan\n", r"\[vehicle\] mass_kg"),
    "absurd mass (1e300 kg)": ("[vehicle]\nmass_kg = 1e300\n", r"\[vehicle\] mass_kg"),
    "n_h = 0": ("[vehicle]\nn_h = 0\n", r"\[vehicle\] n_h"),
    "n_h = 10^8 (exhausts memory)": ("[vehicle]\nn_h = 100000000\n", r"\[vehicle\] n_h"),
    "sample time 0.1 s": ("[vehicle]\nsample_time_s = 0.1\n", r"\[vehicle\] sample_time_s"),
    "duplicate gears": ("[drive]\ngears = [1, 1]\n", r"\[drive\] gears"),
    "gear 99": ("[drive]\ngears = [1, 2, 99]\n", r"\[drive\] gears"),
    "drive input is the speed": ('[drive]\ninput = "vel"\n', r"\[drive\] input"),
    "brake input is the target": ('[brake]\ninput = "acc"\n', r"\[brake\] input"),
    "infinite smoothing": ("[grade]\nsmoothing_m = inf\n", r"\[grade\] smoothing_m"),
    "negative smoothing": ("[grade]\nsmoothing_m = -1.0\n", r"\[grade\] smoothing_m"),
    "infinite residual bound": ("[residual]\nbound_mps2 = inf\n", r"\[residual\] bound_mps2"),
    "hidden layer of 10^8 units": ("[residual]\nhidden = [100000000]\n", r"\[residual\] hidden"),
    "hidden layer of 0 units": ("[residual]\nhidden = [0]\n", r"\[residual\] hidden"),
    "velocity history 10^5": ("[residual]\nvelocity_history = 100000\n", r"\[residual\] velocity_history"),
    "activation relu": ('[residual]\nactivation = "relu"\n', r"\[residual\] activation"),
    "every channel disabled": ("[drive]\nenabled = false\n[road]\nenabled = false\n[brake]\nenabled = false\n"
                               "[grade]\nenabled = false\n", "every backbone channel"),
    "not UTF-8": (b"[vehicle]\nmass_kg = 1500.0 # \xff\n", "cannot read model file"),
}


@pytest.mark.parametrize("name", list(SPEC_CASES))
def test_model_spec_errors_name_the_key(name, case_dir, tmp_path, capsys):
    text, pattern = SPEC_CASES[name]
    spec = tmp_path / "model.toml"
    spec.write_bytes(text if isinstance(text, bytes) else text.encode())
    data = case_dir["clean"][0]
    for argv in (["model", "show", "--model", spec], ["inspect", data, "--model", spec],
                 ["fit", data, "--model", spec, "--out", tmp_path / "r", "--no-blackbox"]):
        o = cli(argv, capsys)
        msg = assert_bad_input(o, spec, None, None, pattern)
        assert len(msg) < 400
    assert not (tmp_path / "r").exists() and leftovers(tmp_path) == []


def test_mass_option_is_checked(case_dir, tmp_path, capsys):
    for mass in ("0", "-1", "nan", "inf", "1e300"):
        o = cli(["fit", case_dir["clean"][0], "--mass", mass, "--out", tmp_path / "r"], capsys)
        assert o.rc == 2 and "mass" in o.err and len(o.err.strip().splitlines()) == 1, o.err


# --------------------------------------------------------------------------------------------------
# files: never outside the chosen folder, never over an earlier run, clear errors when unwritable


def test_writes_into_the_package_are_refused(fitted_run, case_dir, tmp_path, capsys):
    import phvehicle

    package = Path(phvehicle.__file__).resolve().parent
    before = sorted(p.relative_to(package) for p in package.rglob("*") if "__pycache__" not in p.parts)
    data = case_dir["clean"][0]
    for argv in (["fit", data, "--out", package / "run"], ["fit", data, "--out", package, "--force"],
                 ["predict", fitted_run, data, "--out", package / "models" / "p.csv"],
                 ["export", fitted_run, "--format", "json", "--out", package / "x"],
                 ["simulate", "--out", package / "datasets", "--minutes", "1"]):
        o = cli(argv, capsys)
        assert o.rc == 2 and "inside the phvehicle package" in o.err, (argv, o.err)
    assert sorted(p.relative_to(package) for p in package.rglob("*") if "__pycache__" not in p.parts) == before


def test_earlier_runs_and_inputs_are_never_overwritten(fitted_run, case_dir, tmp_path, capsys):
    data = case_dir["clean"][0]
    before, data_bytes = tree_digest(fitted_run), data.read_bytes()
    other = tmp_path / "notes"
    other.mkdir()
    (other / "mine.txt").write_text("keep me")
    cases = [
        (["predict", fitted_run, data, "--out", fitted_run / "metrics.json", "--force"], "inside the run folder"),
        (["predict", fitted_run, data, "--out", fitted_run / "new.csv"], "inside the run folder"),
        (["predict", fitted_run, data, "--out", data, "--force"], "input data file"),
        (["predict", fitted_run, data, "--out", tmp_path], "is a folder"),
        (["export", fitted_run, "--format", "onnx", "--out", fitted_run / "export"], "inside the run folder"),
        (["fit", data, "--out", fitted_run, "--no-blackbox"], "--force"),
        (["fit", data, "--out", other, "--force", "--no-blackbox"], "not a phvehicle run folder"),
        (["fit", data, "--out", other / "mine.txt", "--force", "--no-blackbox"], "not a folder"),
        (["fit", data, "--out", data.parent, "--force", "--no-blackbox"], "not a phvehicle run folder"),
    ]
    for argv, pattern in cases:
        o = cli(argv, capsys)
        assert o.rc == 2 and pattern in o.err and len(o.err.strip().splitlines()) == 1, (argv, o.err)
    assert tree_digest(fitted_run) == before and data.read_bytes() == data_bytes
    assert (other / "mine.txt").read_text() == "keep me"


def test_unwritable_output_gives_a_clear_error(fitted_run, case_dir, tmp_path, capsys, monkeypatch):
    data = case_dir["clean"][0]
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    for argv in (["fit", data, "--out", blocker / "run", "--no-blackbox"],
                 ["predict", fitted_run, data, "--out", blocker / "p.csv"],
                 ["export", fitted_run, "--format", "json", "--out", blocker / "x"],
                 ["simulate", "--out", blocker / "sim", "--minutes", "1"]):
        o = cli(argv, capsys)
        assert_no_traceback(o)
        assert o.rc == 2 and str(blocker) in o.err and len(o.err.strip().splitlines()) == 1, (argv, o.err)
    # a read-only folder (simulated: tests may run as root, who may write anywhere)
    import phvehicle.report.run as run_module

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(run_module, "write_text_atomic", denied)
    o = cli(["predict", fitted_run, data, "--out", tmp_path / "ro" / "p.csv"], capsys)
    assert o.rc == 2 and "p.csv: cannot write (Permission denied)" in o.err, o.err
    monkeypatch.undo()
    monkeypatch.setattr(Path, "mkdir", denied)
    o = cli(["fit", data, "--out", tmp_path / "ro" / "run", "--no-blackbox"], capsys)
    assert o.rc == 2 and "cannot create the run folder (Permission denied)" in o.err, o.err


def test_publish_completes_when_a_signal_arrives_during_the_rename(tmp_path, monkeypatch):
    """SIGTERM between 'set the earlier run aside' and 'move the new one in' waits until both are done."""
    import phvehicle.report.run as run_module
    from phvehicle.cli import Interrupted, _on_signal

    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.json").write_text('{"old": true}')
    real_replace = os.replace
    calls = []

    def replace(src, dst):
        calls.append((Path(src).name, Path(dst).name))
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGTERM)  # held back by the publish step
        real_replace(src, dst)

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        monkeypatch.setattr(run_module.os, "replace", replace)
        with pytest.raises(Interrupted):
            with run_module.staged_run(out, force=True) as paths:
                paths.metrics.write_text('{"new": true}')
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    assert len(calls) == 2
    assert json.loads((out / "metrics.json").read_text()) == {"new": True}
    assert leftovers(tmp_path) == []


def test_written_files_are_whole_and_readable(fitted_run):
    """Every file of a run was written to a temporary name and renamed: no temporary file remains and
    the usual permissions apply (not mkstemp's 0600)."""
    assert not [p for p in fitted_run.rglob("*") if p.name.startswith(".") or p.name.endswith(".tmp")]
    assert (fitted_run / "metrics.json").stat().st_mode & 0o044 == 0o044 & ~_umask()
    strict_json((fitted_run / "metrics.json").read_text())


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# --------------------------------------------------------------------------------------------------
# fits: reproducibility, accepted corruptions, degenerate data, interruption


@pytest.fixture(scope="module")
def clean_drive(tmp_path_factory) -> Path:
    """The 4-minute simulated drive as the simulator writes it (drive.csv + truth.json)."""
    from phvehicle.datasets.simulator import simulate, write_simulation

    folder = tmp_path_factory.mktemp("clean4")
    write_simulation(simulate(SEED, MINUTES), folder)
    return folder / "drive.csv"


@pytest.fixture(scope="module")
def cli_runs(clean_drive, tmp_path_factory) -> dict[str, Path]:
    """Three `phvehicle fit --no-blackbox` processes, started together: the clean drive twice ("a", "b")
    and the combined format corruption of the same drive ("messy", with --columns)."""
    root = tmp_path_factory.mktemp("cli_runs")
    content, args = _everything(pd.read_csv(clean_drive))
    messy = root / "messy_data" / "drive.csv"
    messy.parent.mkdir()
    messy.write_bytes(content)
    shutil.copy(clean_drive.parent / "truth.json", messy.parent / "truth.json")
    jobs = {"a": [clean_drive], "b": [clean_drive], "messy": [messy, *args]}
    procs = {name: subprocess.Popen([sys.executable, "-m", "phvehicle.cli", "fit", *map(str, argv), "--out",
                                     str(root / name), "--no-blackbox", "--quiet"], stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True, env=ENV, cwd=REPO)
             for name, argv in jobs.items()}
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0 and "Traceback" not in err, (name, err)
        assert out.strip() == str(root / name)
    return {name: root / name for name in jobs}


def _comparable(metrics: dict) -> dict:
    m = dict(metrics)
    m.pop("timings_s")
    m["data"] = {k: v for k, v in m["data"].items() if k != "file"}
    return m


def _state(run: Path) -> dict:
    return json.loads((run / "model" / "state.json").read_text())


def test_two_runs_are_identical(cli_runs):
    """Same data, spec and seed in two processes: metrics.json (timings excluded) and every parameter
    of model/state.json are equal exactly, and so are the nnodely model and the exports."""
    a, b = (json.loads((cli_runs[r] / "metrics.json").read_text()) for r in ("a", "b"))
    a.pop("timings_s"), b.pop("timings_s")
    assert a == b
    sa, sb = _state(cli_runs["a"]), _state(cli_runs["b"])
    assert sa["parameters"].keys() == sb["parameters"].keys()
    for name in sa["parameters"]:
        assert sa["parameters"][name] == sb["parameters"][name], name  # exact, float by float
    assert sa == sb
    for f in ("model/vehicle.json", "export/vehicle.py", "training_history.csv"):
        assert (cli_runs["a"] / f).read_bytes() == (cli_runs["b"] / f).read_bytes(), f


def test_accepted_corruptions_fit_like_the_clean_file(cli_runs):
    """The combined format corruption (`;`, decimal comma, BOM, odd and unicode names, CRLF, extra
    columns, blank lines) identifies exactly the clean file's parameters and metrics."""
    a, c = (json.loads((cli_runs[r] / "metrics.json").read_text()) for r in ("a", "messy"))
    assert _comparable(a) == _comparable(c)
    assert _state(cli_runs["a"])["parameters"] == _state(cli_runs["messy"])["parameters"]


def _degenerate_drive() -> tuple[pd.DataFrame, pd.DataFrame]:
    """A flat route (simulated), no braking and no 6th gear in training, standing still 55 % of the time.

    Returns the degenerate drive and the same drive with its original gears and brake (for predict)."""
    from phvehicle.datasets import simulator as sm
    from phvehicle.datasets.simulator import route

    real = route._altitude

    def flat(rng, s, flat_at, *args, **kwargs):
        alt, grade = real(rng, s, flat_at, *args, **kwargs)
        return np.full_like(alt, 250.0), np.zeros_like(grade)

    route._altitude = flat
    try:
        # the idealised continuous altitude sensor: the realistic 1 Hz GNSS with its steps alone reads
        # about 0.25 % of grade on a flat road, next to the 0.3 % the flat-route check uses
        sim = sm.simulate(SEED, MINUTES, off=["gnss"])
    finally:
        route._altitude = real
    f = sim.frame.copy()
    s = np.concatenate(([0.0], np.cumsum(f["vel"].to_numpy()[:-1]) * 0.05))
    train = s / 1000 < s[-1] / 1000 * 36.0 / 55.7  # the scaled official training segment
    k = int(1.25 * len(f))
    pad = pd.DataFrame({c: np.repeat(f[c].iloc[:1].to_numpy(), k) for c in f.columns})
    pad["vel"], pad["brk"] = 0.0, 0.0
    pad["acc"] = sim.truth["accel_bias_mps2"] + np.random.default_rng(0).normal(0, 0.02, k)
    original = pd.concat([pad, f], ignore_index=True)
    original["time"] = np.arange(len(original)) * 0.05
    f.loc[train, "brk"] = 0.0
    f.loc[train & (f["gear"] == 6), "gear"] = 5
    degenerate = pd.concat([pad, f], ignore_index=True)
    degenerate["time"] = original["time"]
    return degenerate, original


def test_degenerate_drive_warns_for_each_case(tmp_path, capsys):
    """Each degenerate property is named in metrics.json "warnings" and on stderr; gear 6, never seen
    in training, is flagged per sample by predict and left out of evaluate's RMSE."""
    degenerate, original = _degenerate_drive()
    data, other = tmp_path / "degenerate.csv", tmp_path / "original.csv"
    degenerate.to_csv(data, index=False)
    original.to_csv(other, index=False)
    run = tmp_path / "run"
    o = cli(["fit", data, "--out", run, "--no-blackbox", "--quiet"], capsys)
    assert_no_traceback(o)
    assert o.rc == 0, o.err
    m = strict_json((run / "metrics.json").read_text())
    w = "\n".join(m["warnings"])
    print("\n" + w)
    for expected in (r"no braking in the training segment", r"gear\(s\) \[6\] have fewer than 100 training windows",
                     r"gear\(s\) \[6\] appear in validation", r"stands still \(v < 1 m/s\) in 5\d% of the samples",
                     r"flat route: the grade h'\(s\) has RMS 0\.\d\d%", r"stage 1 is ill-conditioned: condition number inf"):
        assert re.search(expected, w), (expected, m["warnings"])
        assert re.search(expected, o.err), expected
    assert m["stage1"]["unidentified_gears"] == [6]
    assert m["stage1"]["condition_number"] is None  # inf: reported in the warning, never written as inf
    assert 0 < m["stage1"]["condition_number_with_ridge"] < 1e6
    np.testing.assert_allclose(m["parameters"]["brake_kernel"], 0.0, atol=1e-9)  # set by the ridge: zero
    np.testing.assert_allclose(m["parameters"]["drive_kernels"]["6"], 0.0, atol=1e-9)

    pred = tmp_path / "pred.csv"
    o = cli(["predict", run, other, "--out", pred], capsys)
    assert o.rc == 0 and "gear(s) [6] were not identified" in o.err, o.err
    p = pd.read_csv(pred)
    gear = original["gear"].to_numpy()[np.rint(p["time"] / 0.05).astype(int)]
    assert (p["flag_unfitted_gear"] == (gear == 6)).all() and p["flag_unfitted_gear"].sum() > 100
    o = cli(["evaluate", run, other, "--json"], capsys)
    info = strict_json(o.out)
    assert o.rc == 0 and any("flagged" in x for x in info["warnings"])


@pytest.mark.parametrize("name, pattern", [("1.3 km drive", r"covers 1\.\d\d km"),
                                           ("constant signals (10 m/s, one gear)", "constant signals"),
                                           ("vehicle never moves", r"covers 0\.00 km")])
def test_unusable_drives_are_refused_before_training(name, pattern, case_dir, tmp_path, capsys, monkeypatch):
    path, args = case_dir[name]
    import phvehicle.training.pipeline as pipeline

    reached = []
    monkeypatch.setattr(pipeline, "_identify", lambda *a, **k: reached.append(1))  # training must not start
    o = cli(["fit", path, "--out", tmp_path / "r", "--no-blackbox"], capsys)
    assert_bad_input(o, path, "vel", None, pattern)
    assert not reached and not (tmp_path / "r").exists()


def test_brake_only_at_standstill_is_flagged(base4, tmp_path):
    """Braking only while standing (the hold at a stop) identifies no brake kernel: fit warns."""
    from phvehicle.training.checks import fit_data_checks
    from phvehicle.datasets.io import load_drive
    from phvehicle.models.spec import load_spec
    from phvehicle.training.config import TrainConfig

    d = base4.assign(brk=np.where(base4["vel"] < 0.5, 8.0, 0.0))
    path = tmp_path / "hold.csv"
    path.write_text(csv_text(d))
    (warning,) = fit_data_checks(load_drive(path), TrainConfig(), load_spec())
    assert "brake is applied only while standing" in warning
    d = base4.assign(brk=0.0)
    d.to_csv(path, index=False)
    assert fit_data_checks(load_drive(path), TrainConfig(), load_spec()) == []  # "no braking" is the pipeline's


def test_too_little_driving_is_refused(tmp_path, capsys):
    """Standing for 10 minutes, then 30 s at 90 m/s (2.7 km): too few moving training samples."""
    n_stand, n_move = 12000, 600
    vel = np.r_[np.zeros(n_stand), np.full(n_move, 90.0)]
    n = vel.size
    df = pd.DataFrame({"time": np.arange(n) * 0.05, "vel": vel, "trq": np.where(vel > 0, 80.0, 0.0), "brk": 0.0,
                       "gear": np.where(vel > 0, 6, 0), "alt": 200.0, "acc": 0.0})
    path = tmp_path / "standing.csv"
    path.write_text(csv_text(df))
    o = cli(["fit", path, "--out", tmp_path / "r", "--no-blackbox"], capsys)
    assert_bad_input(o, path, "vel", None, r"only \d+ samples with v >= 1 m/s in the training segment")


def test_ill_conditioned_stage1_is_reported_and_ridge_bounds_it():
    """Two nearly collinear regressors: the condition number is huge, the ridge term bounds it and
    splits the weight evenly instead of producing two large opposite values."""
    from phvehicle.models.channels import ParamInfo
    from phvehicle.training.regressors import Regression
    from phvehicle.training.stage1 import solve_lsq

    rng = np.random.default_rng(0)
    x = rng.normal(size=4000)
    phi = np.column_stack([x, x + 1e-7 * rng.normal(size=x.size)])
    reg = Regression(phi, np.zeros(x.size), {"w": slice(0, 2)})
    infos = {"w": ParamInfo((2, 1), "signed", "drive")}
    res = solve_lsq(reg, 2.0 * x, infos, 3e-5)
    assert res.cond > 1e6 and res.cond_ridge < 1e3
    np.testing.assert_allclose(res.values["w"].ravel(), [1.0, 1.0], atol=1e-3)

    from types import SimpleNamespace

    from phvehicle.training.checks import fit_result_warnings

    fake = SimpleNamespace(prep=SimpleNamespace(splits=SimpleNamespace(train=np.ones(3, bool)), grade=None,
                                                drive=SimpleNamespace(has_alt_window=False)),
                           spec=SimpleNamespace(grade=SimpleNamespace(enabled=False)),
                           stage1_final=res, config=SimpleNamespace(lambda_fir=3e-5))
    (warning,) = fit_result_warnings(fake)
    assert f"condition number {res.cond:.3g}" in warning and f"bounds it to {res.cond_ridge:.3g}" in warning


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(x) for x in text.split()]


def _alive(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "\nState:\tZ" not in status


def _interrupt_fit(data: Path, out: Path, sig: int, extra: list[str]) -> tuple[subprocess.CompletedProcess, float, list[int]]:
    """Start `fit` in a subprocess, wait for its staging folder, let it train a moment, send `sig`."""
    proc = subprocess.Popen([sys.executable, "-m", "phvehicle.cli", "fit", str(data), "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=REPO)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if any(p.name.startswith(f".{out.name}.staging-") for p in out.parent.iterdir()):
            break
        time.sleep(0.05)
    time.sleep(1.5)  # inside the identification
    assert proc.poll() is None, proc.communicate()
    children = _children(proc.pid)
    sent = time.monotonic()
    proc.send_signal(sig)
    try:
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    elapsed = time.monotonic() - sent
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr), elapsed, children


def test_sigint_mid_fit_leaves_no_partial_files(cli_runs, clean_drive, tmp_path):
    """SIGINT while `fit --force` would replace an earlier run: exit 130 within seconds, one line, the
    earlier run byte-for-byte intact, no staging folder, no metrics.json anywhere new."""
    earlier = tmp_path / "earlier"
    shutil.copytree(cli_runs["a"], earlier)
    sibling = tmp_path / "sibling"
    shutil.copytree(cli_runs["a"], sibling)
    before = tree_digest(earlier)
    p, elapsed, _ = _interrupt_fit(clean_drive, earlier, signal.SIGINT, ["--force", "--no-blackbox"])
    print(f"\nSIGINT: exit {p.returncode} {elapsed:.1f} s after the signal")
    assert p.returncode == 130, p.stderr
    assert "Traceback" not in p.stderr and p.stderr.strip().splitlines()[-1] == (
        "phvehicle: interrupted (SIGINT); nothing partial was left behind")
    assert tree_digest(earlier) == before and tree_digest(sibling) == before
    assert leftovers(tmp_path) == [] and sorted(x.name for x in tmp_path.iterdir()) == ["earlier", "sibling"]


def test_sigterm_mid_fit_with_the_parallel_baseline(clean_drive, tmp_path):
    """SIGTERM during the default fit (black box training in a second process): exit 130 promptly,
    no traceback from either process, no run folder, and the worker process is gone."""
    out = tmp_path / "run"
    p, elapsed, children = _interrupt_fit(clean_drive, out, signal.SIGTERM, [])
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(_alive(c) for c in children):
            time.sleep(0.1)
        orphans = [c for c in children if _alive(c)]
    finally:
        for c in children:  # processes this test started (via fit): never leave them running
            if _alive(c):
                os.kill(c, signal.SIGKILL)
    assert p.returncode == 130, p.stderr
    assert "Traceback" not in p.stderr, p.stderr
    assert not orphans
    assert not out.exists() and leftovers(tmp_path) == []


if __name__ == "__main__":  # print the case table of docs/reliability.md
    print(case_table())
