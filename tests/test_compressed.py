"""Logs as published (datasets/compressed.py): gzip, bzip2, xz and one-file zip archives, upper-case names."""

from __future__ import annotations

import bz2
import gzip
import lzma
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from clitools import assert_bad_input, cli, csv_text
from phvehicle.datasets.io import load_drive
from phvehicle.datasets.schema import DataError
from phvehicle.fleet.inputs import read_inputs


def drive_text(n: int = 1200, seed: int = 0) -> str:
    """A minute of a 20 Hz drive in the generic layout, written the way the Latin-1 i3 logs are (`;`, `°`)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.05
    vel = 10.0 + 2.0 * np.sin(2 * np.pi * t / 20.0)
    df = pd.DataFrame({"time": t, "vel": vel, "trq": 50 + 10 * rng.standard_normal(n), "brk": 0.0, "gear": 3,
                       "alt": 100 + 0.01 * np.cumsum(vel) * 0.05,
                       "acc": 0.2 * np.pi * np.cos(2 * np.pi * t / 20.0) + rng.normal(0, 0.05, n),
                       "Temperatur [°C]": 21.5})
    return csv_text(df, sep=";")


def write_zip(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


@pytest.mark.parametrize("kind, suffix, pack", [
    ("gzip", ".csv.gz", gzip.compress), ("bzip2", ".csv.bz2", bz2.compress), ("xz", ".csv.xz", lzma.compress),
    ("zip", ".csv.zip", None)])
def test_a_compressed_log_loads_as_the_csv_it_holds(tmp_path: Path, kind: str, suffix: str, pack) -> None:
    """Each format, in Latin-1 (the fallback decoding must re-read the archive), gives the plain file's frame."""
    data = drive_text().encode("latin-1")
    plain = tmp_path / "trip.csv"
    plain.write_bytes(data)
    packed = tmp_path / f"trip{suffix}"
    if pack is None:
        write_zip(packed, {"trip.csv": data})
    else:
        packed.write_bytes(pack(data))
    drive, ref = load_drive(packed), load_drive(plain)
    pd.testing.assert_frame_equal(drive.frame, ref.frame, check_exact=True)
    assert any(f"{kind}-compressed, read as the CSV it holds" in n for n in drive.notes)
    assert any("decoded as Latin-1" in n for n in drive.notes)


def test_the_magic_number_not_the_name_decides(tmp_path: Path) -> None:
    """A gzip file named .csv (a download the browser renamed) is read; a plain file named .gz is too."""
    data = drive_text().encode()
    (tmp_path / "a.csv").write_bytes(gzip.compress(data))
    (tmp_path / "b.csv.gz").write_bytes(data)
    ref = load_drive(_plain(tmp_path, data)).frame
    for name in ("a.csv", "b.csv.gz"):
        pd.testing.assert_frame_equal(load_drive(tmp_path / name).frame, ref, check_exact=True)


def _plain(tmp_path: Path, data: bytes) -> Path:
    path = tmp_path / "ref" / "plain.csv"
    path.parent.mkdir()
    path.write_bytes(data)
    return path


def test_a_folder_takes_every_log_in_any_case_and_skips_the_rest(tmp_path: Path) -> None:
    """TRIP1.CSV, trip2.csv.gz and trip3.Csv.Zip are three trips; a README, a Mac's ._ file and a sub-folder are
    not trips."""
    folder = tmp_path / "logs"
    folder.mkdir()
    texts = [drive_text(seed=s).encode() for s in (1, 2, 3)]
    (folder / "TRIP1.CSV").write_bytes(texts[0])
    (folder / "trip2.csv.gz").write_bytes(gzip.compress(texts[1]))
    write_zip(folder / "trip3.Csv.Zip", {"inner/trip3.csv": texts[2]})
    (folder / "._TRIP1.CSV").write_bytes(b"\x00\x05\x16\x07 Mac OS X")
    (folder / "README.txt").write_text("three trips")
    (folder / "old").mkdir()
    drive = load_drive(folder)
    assert [Path(t.source).name for t in drive.trip_list()] == ["TRIP1.CSV", "trip2.csv.gz", "trip3.Csv.Zip"]
    assert drive.n == 3 * load_drive(_plain(tmp_path, texts[0])).n


def test_a_fleet_vehicle_folder_of_compressed_trips(tmp_path: Path) -> None:
    car = tmp_path / "fleet" / "car-01"
    car.mkdir(parents=True)
    (car / "t1.csv.gz").write_bytes(gzip.compress(drive_text().encode()))
    (car / "T2.CSV").write_text(drive_text(seed=4))
    (vehicle,) = read_inputs(tmp_path / "fleet")
    assert [p.path.name for p in vehicle.trips] == ["T2.CSV", "t1.csv.gz"]


def test_a_zip_of_several_files_is_one_line_with_the_way_out(tmp_path: Path, capsys) -> None:
    path = write_zip(tmp_path / "trips.zip", {"a.csv": drive_text().encode(), "b.csv": drive_text(seed=5).encode()})
    o = cli(["inspect", path], capsys)
    assert_bad_input(o, path, None, None, r"zip archive holds 2 files \(a.csv, b.csv\); a log file is one CSV: "
                                          r"unzip it and give the folder instead")


def test_a_damaged_archive_is_one_line(tmp_path: Path, capsys) -> None:
    """A download cut short: a truncated gzip stream is exit 2 naming the file, nothing written."""
    path = tmp_path / "cut.csv.gz"
    path.write_bytes(gzip.compress(drive_text().encode())[:2000])
    with pytest.raises(DataError, match=r"cut.csv.gz: damaged gzip file"):
        load_drive(path)
    out = tmp_path / "run"
    o = cli(["fit", path, "--out", out], capsys)
    assert_bad_input(o, path, None, None, "damaged gzip file")
    assert not out.exists()
