"""Run `phvehicle` in-process as a user would, and check what a bad input must produce.

Shared by the reliability tests (bad input, spec errors, run folders, degenerate data, processes): the
`cli` runner collects numpy RuntimeWarnings, `assert_bad_input` checks the one-line exit-2 message
(docs/reliability.md), and the 4-minute simulated drive all of them corrupt.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from phvehicle.cli import main

REPO = Path(__file__).resolve().parents[1]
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
