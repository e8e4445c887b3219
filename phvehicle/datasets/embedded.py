"""The embedded default drive: the synthetic benchmark at a fixed seed, generated once and cached.

No download ever: the first use simulates 50 minutes (a few seconds) and caches drive.csv and
truth.json under $PHVEHICLE_CACHE (default ~/.cache/phvehicle); later uses read the cache.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from phvehicle.datasets.io import load_drive
from phvehicle.datasets.schema import Drive

DEFAULT_SEED = 7
DEFAULT_MINUTES = 50.0


def simulator_digest() -> str:
    """The cache key follows the simulator package's source (every module, by name), so a changed
    simulator never serves a stale drive."""
    h = hashlib.sha256()
    for path in sorted(Path(__file__).with_name("simulator").glob("*.py")):
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:12]


def cache_dir() -> Path:
    root = Path(os.environ.get("PHVEHICLE_CACHE", Path.home() / ".cache" / "phvehicle"))
    return root / f"default-drive-seed{DEFAULT_SEED}-{simulator_digest()}"


def default_drive_path() -> Path:
    """The cached default drive.csv, simulating it on first use."""
    folder = cache_dir()
    path = folder / "drive.csv"
    if not (path.exists() and (folder / "truth.json").exists()):
        from phvehicle.datasets.simulator import simulate, write_simulation

        folder.mkdir(parents=True, exist_ok=True)
        write_simulation(simulate(DEFAULT_SEED, DEFAULT_MINUTES), folder)
    return path


def default_drive() -> Drive:
    """The embedded default drive, loaded through the same validating loader as user data."""
    return load_drive(default_drive_path())
