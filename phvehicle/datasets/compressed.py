"""Log files as published: a compressed CSV (gzip, bzip2, xz, a one-file zip) reads as the CSV it holds.

The compression is recognised by the file's first bytes, not by its name, and a folder's trips are the files
whose names end in one of LOG_SUFFIXES, in any letter case (a Windows logger writes `TRIP01.CSV`).
"""

from __future__ import annotations

import bz2
import gzip
import io
import lzma
import zipfile
import zlib
from pathlib import Path
from typing import TextIO

from .schema import DataError

MAGIC = ((b"\x1f\x8b", "gzip"), (b"BZh", "bzip2"), (b"\xfd7zXZ\x00", "xz"), (b"PK\x03\x04", "zip"))
LOG_SUFFIXES = (".csv", ".csv.gz", ".csv.bz2", ".csv.xz", ".csv.zip")
# what a damaged archive raises while it is read
DECOMPRESSION_ERRORS: tuple[type[BaseException], ...] = (EOFError, OSError, zlib.error, lzma.LZMAError, zipfile.BadZipFile)


def compression(path: Path) -> str | None:
    """gzip | bzip2 | xz | zip from the file's magic number, None for a plain file."""
    with open(path, "rb") as fh:
        start = fh.read(6)
    return next((kind for magic, kind in MAGIC if start.startswith(magic)), None)


def open_text(path: Path, encoding: str) -> TextIO:
    """The file as text, decompressed on the fly; a zip archive must hold exactly one file."""
    kind = compression(path)
    if kind is None:
        return open(path, encoding=encoding, newline="")
    if kind == "gzip":
        return gzip.open(path, "rt", encoding=encoding, newline="")
    if kind == "bzip2":
        return bz2.open(path, "rt", encoding=encoding, newline="")
    if kind == "xz":
        return lzma.open(path, "rt", encoding=encoding, newline="")
    archive = zipfile.ZipFile(path)
    members = [m for m in archive.infolist() if not m.is_dir()]
    if len(members) != 1:
        archive.close()
        raise DataError(f"{path}: zip archive holds {len(members)} files ({', '.join(m.filename for m in members[:5])}"
                        f"{', ...' if len(members) > 5 else ''}); a log file is one CSV: unzip it and give the "
                        "folder instead")
    member = archive.open(members[0])
    archive.close()  # the open member keeps the file until it is closed itself
    return io.TextIOWrapper(member, encoding=encoding, newline="")


def is_log(path: Path) -> bool:
    """A trip file of a folder: a CSV, compressed or not, by its name's ending in any letter case; not a hidden
    file (`._TripA01.csv`, the metadata a Mac leaves on a USB stick)."""
    return path.is_file() and not path.name.startswith(".") and path.name.lower().endswith(LOG_SUFFIXES)


def log_files(folder: Path) -> list[Path]:
    """The trip files of a folder, sorted by name."""
    return sorted(p for p in folder.iterdir() if is_log(p))
