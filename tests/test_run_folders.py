"""Run folders: never written outside the chosen folder, never over an earlier run or an input, a clear
error when unwritable, and whole files only (atomic rename, signals held back while publishing)."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest

from clitools import assert_no_traceback, cli, leftovers, strict_json, tree_digest
from corruptions import base4, case_dir  # noqa: F401 (fixtures)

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
        (["fit", data, "--out", fitted_run, "--set", "blackbox=false"], "--force"),
        (["fit", data, "--out", other, "--force", "--set", "blackbox=false"], "not a phvehicle run folder"),
        (["fit", data, "--out", other / "mine.txt", "--force", "--set", "blackbox=false"], "not a folder"),
        (["fit", data, "--out", data.parent, "--force", "--set", "blackbox=false"], "not a phvehicle run folder"),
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
    for argv in (["fit", data, "--out", blocker / "run", "--set", "blackbox=false"],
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
    o = cli(["fit", data, "--out", tmp_path / "ro" / "run", "--set", "blackbox=false"], capsys)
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
