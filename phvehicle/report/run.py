"""The run folder: where every artefact of `fit` lives, staged and published atomically.

A run is built in a hidden sibling folder and renamed into place only when complete, so a failed or
interrupted `fit` leaves no `metrics.json` and never touches an earlier run (replaced only with
`--force`). Every path is derived here, in one place.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
import shutil
import signal
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

import phvehicle
from phvehicle.atomic import write_text_atomic


class RunError(ValueError):
    """A run folder that cannot be written or read; one line naming the folder."""


@dataclass(frozen=True)
class RunPaths:
    """Every artefact path of a run, derived from its root."""

    root: Path

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.json"

    @property
    def report(self) -> Path:
        return self.root / "report.md"

    @property
    def figures(self) -> Path:
        return self.root / "figures"

    @property
    def model(self) -> Path:
        return self.root / "model"

    @property
    def state(self) -> Path:
        return self.model / "state.json"

    @property
    def spec(self) -> Path:
        return self.model / "resolved.toml"

    @property
    def export(self) -> Path:
        return self.root / "export"

    @property
    def history(self) -> Path:
        return self.root / "training_history.csv"


def check_out_dir(out: Path) -> Path:
    """Refuse output folders inside the installed package (writes outside the chosen folder)."""
    out = Path(out).expanduser().resolve()
    package = Path(phvehicle.__file__).resolve().parent
    if out == package or package in out.parents:
        raise RunError(f"{out}: refusing to write a run inside the phvehicle package folder; choose another --out")
    return out


@contextlib.contextmanager
def staged_run(out: Path, force: bool = False) -> Iterator[RunPaths]:
    """Yield the paths of a hidden staging folder; on success publish it as `out`.

    Without `force` an existing `out` is refused before any work; with `force` only an earlier run
    folder (or an empty folder) is replaced, never another folder or a file. On any exception
    (including KeyboardInterrupt and the CLI's SIGINT/SIGTERM) the staging folder is removed and
    `out` is left as it was.
    """
    out = check_out_dir(out)
    if out.exists() and not force:
        raise RunError(f"{out}: run folder already exists; use --force to replace it")
    if out.exists() or out.is_symlink():
        check_replaceable(out)
    stage = out.parent / f".{out.name}.staging-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            stage.mkdir(mode=0o777)
        except OSError as exc:
            raise RunError(f"{out}: cannot create the run folder ({exc.strerror or exc})") from None
        yield RunPaths(stage)
        _publish(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def is_run_folder(path: Path) -> bool:
    """A folder written by `fit` (it holds metrics.json or model/state.json)."""
    return path.is_dir() and (RunPaths(path).metrics.is_file() or RunPaths(path).state.is_file())


def check_replaceable(out: Path) -> None:
    """`--force` may replace an earlier run folder or an empty folder, nothing else."""
    if out.is_symlink() or not out.is_dir():
        raise RunError(f"{out}: exists and is not a folder; refusing to replace it with a run folder")
    if not is_run_folder(out) and any(out.iterdir()):
        raise RunError(f"{out}: exists and is not a phvehicle run folder (no metrics.json); "
                       "refusing to replace it even with --force; choose another --out")


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold SIGINT/SIGTERM back until the block is done, then act on the first one as before.

    A recording handler rather than a blocked signal mask: torch's worker threads would still take a
    process-directed signal. Python runs signal handlers in the main thread only.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    sigs = (signal.SIGINT, signal.SIGTERM)
    old = {s: signal.signal(s, lambda signum, frame: pending.append(signum)) for s in sigs}
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
        if pending:
            handler = old[pending[0]]
            if callable(handler):
                handler(pending[0], None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(pending[0])


def _publish(stage: Path, out: Path) -> None:
    """Rename the staging folder to `out`; an earlier run at `out` is set aside first and removed
    only once the new run is in place (restored if the rename fails). Signals wait until done."""
    with _signals_deferred():
        old = None
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.replaced-", dir=out.parent))
            os.replace(out, old)  # a folder may replace an empty folder
        try:
            os.replace(stage, out)
        except BaseException:
            if old is not None:
                os.replace(old, out)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def clean(obj: Any) -> Any:
    """JSON-safe copy: numpy scalars/arrays to Python, NaN/inf to None (metrics never hold NaN)."""
    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return clean(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        x = float(obj)
        return x if math.isfinite(x) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


def write_text(path: Path, text: str) -> Path:
    """Write through a temporary file in the same folder, then rename; a refusal is one RunError line."""
    path = Path(path)
    if path.is_dir():
        raise RunError(f"{path}: is a folder; expected a file path")
    try:
        return write_text_atomic(path, text)
    except OSError as exc:
        raise RunError(f"{path}: cannot write ({exc.strerror or exc})") from None


def write_json(path: Path, obj: Any) -> Path:
    return write_text(path, json.dumps(clean(obj), indent=2, sort_keys=False, allow_nan=False) + "\n")


def read_json(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RunError(f"{path}: not found; is this a phvehicle run folder?") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise RunError(f"{path}: cannot read ({exc})") from None
