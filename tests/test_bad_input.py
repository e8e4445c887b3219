"""Every named corrupted file through `inspect`, `fit` and `predict`: accepted as documented, or exit 2 with
one line naming the file, the column and the rows; never a traceback, a numpy warning, a partial run folder
or a NaN/inf in a written file (docs/reliability.md, section 1)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from clitools import ENV, REPO, assert_bad_input, assert_no_traceback, cli, leftovers, strict_json, tree_digest
from corruptions import CASES, DOC, Reject, base4, case_dir, case_table  # noqa: F401 (fixtures)
from phvehicle.cli import main

def test_case_names_are_unique():
    assert len({c.name for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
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


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_corrupted_file_through_fit(case, case_dir, tmp_path, capsys, monkeypatch):
    """Invalid files fail before training; accepted ones reach training (stubbed here: one real fit of
    the accepted format corruptions is in `test_processes.py`)."""
    import phvehicle.training.pipeline as pipeline

    reached = []

    def stub(spec, cfg, setup, *args, **kwargs):  # the real setup ran (spec check, preprocessing, windows)
        reached.append(setup.prep.drive)
        raise _TrainingReached

    monkeypatch.setattr(pipeline, "_identify", stub)
    path, args = case_dir[case.name]
    out = tmp_path / "runs" / "r"
    expect = case.expect("fit")
    if isinstance(expect, Reject):
        o = cli(["fit", path, "--out", out, "--quiet", "--set", "blackbox=false", *args], capsys)
        assert_bad_input(o, path, expect.column, expect.line, expect.pattern)
        assert not reached
    else:
        with pytest.raises(_TrainingReached):
            main(["fit", str(path), "--out", str(out), "--quiet", "--set", "blackbox=false", *args])
        assert len(reached) == 1 and reached[0].n >= 25
        assert np.isfinite(reached[0].frame.drop(columns="segment").to_numpy(dtype=float)).all()
    assert not out.exists()  # no partial run folder, and nothing staged left behind
    assert not (out.parent.exists() and leftovers(out.parent))


@pytest.fixture(scope="module")
def clean_prediction(fitted_run, case_dir, tmp_path_factory) -> bytes:
    out = tmp_path_factory.mktemp("pred") / "clean.csv"
    assert main(["predict", str(fitted_run), str(case_dir["clean"][0]), "--out", str(out)]) == 0
    return out.read_bytes()


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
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
    assert case_table() in text, "docs/reliability.md: regenerate the table with `python tests/corruptions.py`"
    rejects = sum(isinstance(c.expect(k), Reject) for c in CASES for k in ("inspect", "fit", "predict"))
    assert f"{len(CASES)} named cases" in text and f"{3 * len(CASES)} command runs" in text
    assert f"{rejects} end in exit 2" in text and f"{3 * len(CASES) - rejects} succeed" in text

# --------------------------------------------------------------------------------------------------
# real subprocesses: no traceback reaches the terminal


def test_subprocess_bad_input_prints_one_line(case_dir, fitted_run, tmp_path):
    """The real command line (three processes at once): exit 2, one line, no traceback, nothing written."""
    runs = {"text in vel": "fit", "gear 7 (not in the model spec)": "predict", "binary garbage": "inspect"}
    procs = {}
    for i, (name, command) in enumerate(runs.items()):
        path, args = case_dir[name]
        argv = {"fit": ["fit", path, "--out", tmp_path / f"r{i}", "--set", "blackbox=false"],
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
