"""A protocol step run in a second process while the main protocol goes on (2 cores).

`spawn` gives the child a clean interpreter (no forked torch thread pools). The inputs go through a
file and the child's start-up message carries only its folder, so a signal that stops the parent
while the child starts cannot truncate what the child reads; the result comes back as a file.
The parent can post small JSON messages the child polls (`Inbox`). `close()` ends the child and
removes the folder.
"""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path
from typing import Any, Callable

from phvehicle.atomic import atomic_open


class Inbox:
    """The child's view of the messages its parent posted (`ChildJob.post`)."""

    def __init__(self, folder: str) -> None:
        self.folder = folder
        self._parent = os.getppid()

    def read(self, name: str) -> Any:
        """The message `name`, or None while the parent has not posted it."""
        try:
            with open(os.path.join(self.folder, f"{name}.json"), encoding="utf-8") as fh:
                return json.load(fh)
        except FileNotFoundError:
            return None

    def wait(self, name: str, poll_s: float = 0.02) -> Any:
        """The message `name`, waiting for it; raises if the parent process is gone."""
        import time

        while (value := self.read(name)) is None:
            if os.getppid() != self._parent or not os.path.isdir(self.folder):
                raise RuntimeError(f"parent gone while waiting for '{name}'")
            time.sleep(poll_s)
        return value


def _child(folder: str, threads: int) -> None:
    """Child process: read the job, run it, write the result; silent if the parent is gone."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles interruption and ends this process
    try:
        with open(os.path.join(folder, "inputs.pkl"), "rb") as fh:
            fn, args = pickle.load(fh)
    except OSError:  # the parent stopped and removed the folder before this process started
        return
    import torch

    torch.set_num_threads(threads)
    try:
        payload = ("ok", fn(*args, inbox=Inbox(folder)))
    except BaseException as exc:  # noqa: BLE001 (reported to the parent)
        payload = ("error", f"{type(exc).__name__}: {exc}")
    try:
        with atomic_open(os.path.join(folder, "result.pkl"), "wb") as fh:
            pickle.dump(payload, fh)
    except OSError:
        return


class ChildJob:
    """`fn(*args, inbox=...)` in a spawned process; `fn` must be a module-level function."""

    def __init__(self, name: str, fn: Callable[..., Any], args: tuple, threads: int = 1) -> None:
        import multiprocessing as mp
        import tempfile

        self.name = name
        self._dir = Path(tempfile.mkdtemp(prefix=f"phvehicle-{name}-"))
        self._out = self._dir / "result.pkl"
        self._proc = None
        try:
            with atomic_open(self._dir / "inputs.pkl", "wb") as fh:
                pickle.dump((fn, args), fh, protocol=pickle.HIGHEST_PROTOCOL)
            self._proc = mp.get_context("spawn").Process(target=_child, args=(str(self._dir), threads), daemon=True)
            self._proc.start()
        except BaseException:  # interrupted while the child was being spawned: do not leave it behind
            self.close()
            raise

    def post(self, message: str, value: Any) -> None:
        """Post a JSON message the child reads with `inbox.read(message)`."""
        with atomic_open(self._dir / f"{message}.json", "w") as fh:
            json.dump(value, fh)

    def result(self) -> Any:
        """Wait for the child and return what `fn` returned (its exception becomes a RuntimeError)."""
        self._proc.join()
        if not self._out.exists():
            raise RuntimeError(f"{self.name} process ended with code {self._proc.exitcode} and no result")
        with open(self._out, "rb") as fh:
            status, payload = pickle.load(fh)
        if status != "ok":
            raise RuntimeError(f"{self.name} failed: {payload}")
        return payload

    def close(self) -> None:
        import shutil

        proc = self._proc
        if proc is not None and getattr(proc, "_popen", None) is not None and proc.is_alive():
            proc.terminate()
            proc.join(5)
        shutil.rmtree(self._dir, ignore_errors=True)
