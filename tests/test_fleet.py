"""The fleet job on a real LocalCluster (2 process workers), real files, no mocks.

Three simulated vehicles x two 3-minute trips with known payload, plus one vehicle with a broken file.
Training is shortened with `--set epochs=12`; everything else is the default preset.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pandas as pd
import psutil
import pytest

from conftest import REPO
from fleetsim import write_fleet
from phvehicle.datasets.io import load_drive
from phvehicle.fleet.run import run_fleet
from phvehicle.api import VehicleModel

PAYLOADS = {"car_a": [0.0, 150.0], "car_b": [0.0, 80.0], "car_c": [120.0, 0.0]}
SETTINGS = {"epochs": 12, "bootstrap": 20, "residual_lr": "paper"}  # a short stage 2 at the paper's rate, as before the `best` preset
PAYLOAD_TOLERANCE_KG = 50.0  # the target on a ~1500 kg car


@pytest.fixture(scope="module")
def fleet_dir(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("fleet_data")
    truth = write_fleet(root / "folder", PAYLOADS, minutes=3.0)
    return root, truth


@pytest.fixture(scope="module")
def folder_run(fleet_dir, tmp_path_factory):
    root, _ = fleet_dir
    out = tmp_path_factory.mktemp("fleet_out") / "f"
    summary = run_fleet(root / "folder", out, workers=2, settings=SETTINGS, quiet=True)
    return out, summary


def _comparable(run: Path) -> dict:
    m = json.loads((run / "metrics.json").read_text())
    m.pop("timings_s")
    return m


def test_every_vehicle_identified_and_tables_written(folder_run):
    out, summary = folder_run
    fleet = pd.read_csv(out / "fleet.csv")
    assert list(fleet["vehicle"]) == list(PAYLOADS) and set(fleet["status"]) == {"ok"}
    assert (fleet["trips"] == 2).all() and (fleet["km"] > 5).all()
    assert fleet["A_N"].between(50, 400).all() and fleet["C_N_per_mps2"].between(0.1, 0.8).all()
    assert {f"drive_gain_g{g}" for g in range(1, 7)} <= set(fleet.columns)
    parquet = pd.read_parquet(out / "fleet.parquet")
    assert list(parquet["vehicle"]) == list(fleet["vehicle"])
    assert parquet["A_N"].tolist() == pytest.approx(fleet["A_N"].tolist(), rel=1e-5)
    trips = pd.read_csv(out / "trips.csv")
    assert len(trips) == 6 and trips["b_star"].notna().all() and trips["payload_kg"].notna().all()
    assert trips["outside_training_range"].between(0, 1).all()
    for v, rows in trips.groupby("vehicle"):  # each trip's b* is the one its fit used, with its interval
        per_trip = json.loads((out / "vehicles" / v / "metrics.json").read_text())["bias"]["per_trip"]
        assert rows["b_star"].tolist() == pytest.approx([t["b_star"] for t in per_trip], rel=1e-9)
        assert (rows["b_star_lo"] <= rows["b_star"]).all() and (rows["b_star"] <= rows["b_star_hi"]).all()
    md = (out / "fleet.md").read_text()
    assert "figures/road_load.png" in md and "figures/payload.png" in md
    assert (out / "figures" / "road_load.png").stat().st_size > 10_000
    for v in PAYLOADS:
        assert (out / "vehicles" / v / "metrics.json").is_file()
    assert not [p for p in (out / "vehicles").iterdir() if p.name.startswith(".")]


def test_results_identical_to_sequential_fit(folder_run, fleet_dir, tmp_path):
    """Each vehicle's run folder equals `VehicleModel().fit(FOLDER/<vehicle>)`'s (the API the CLI runs,
    with its in-fit child processes), timings aside."""
    out, _ = folder_run
    root, _ = fleet_dir
    for v in PAYLOADS:
        seq = tmp_path / v
        VehicleModel(settings=SETTINGS).fit(load_drive(root / "folder" / v)).save(seq)
        fleet_run = out / "vehicles" / v
        assert _comparable(fleet_run) == _comparable(seq)
        for rel in ("model/state.json", "training_history.csv"):  # every parameter, every epoch's losses
            assert (fleet_run / rel).read_bytes() == (seq / rel).read_bytes(), rel
        assert sorted(p.name for p in (fleet_run / "figures").iterdir()) == sorted(p.name for p in (seq / "figures").iterdir())


def test_rerun_skips_complete_vehicles(folder_run, fleet_dir):
    out, first = folder_run
    root, _ = fleet_dir
    before = {v: (out / "vehicles" / v / "metrics.json").stat().st_mtime_ns for v in PAYLOADS}
    again = run_fleet(root / "folder", out, workers=2, settings=SETTINGS, quiet=True)
    assert again.skipped == sorted(PAYLOADS)
    assert {v: (out / "vehicles" / v / "metrics.json").stat().st_mtime_ns for v in PAYLOADS} == before
    assert pd.read_csv(out / "fleet.csv")["A_N"].tolist() == pytest.approx([r["A_N"] for r in first.rows], rel=1e-9)
    trip = root / "folder" / "car_b" / "trip02.csv"  # changed inputs: never overwritten without --force
    st = trip.stat()
    os.utime(trip, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    try:
        changed = run_fleet(root / "folder", out, workers=2, settings=SETTINGS, quiet=True)
    finally:
        os.utime(trip, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert [r["status"] for r in changed.rows] == ["ok", "error", "ok"] and "--force" in changed.rows[1]["error"]
    assert (out / "vehicles" / "car_b" / "metrics.json").stat().st_mtime_ns == before["car_b"]


def _broken_copy(src: Path, dst: Path) -> None:
    lines = src.read_text().splitlines()
    fields = lines[300].split(",")
    fields[1] = "fast"  # text in vel, line 301
    lines[300] = ",".join(fields)
    dst.write_text("\n".join(lines) + "\n")


def test_manifest_payload_broken_file_and_killed_worker(fleet_dir, folder_run, tmp_path):
    """A manifest run with reference trips: a worker SIGKILLed in the middle of a vehicle is retried and
    the vehicle's result is the one of the undisturbed run; the broken vehicle gets one error row; the
    payload per trip is within +-50 kg of the truth."""
    root, truth = fleet_dir
    folder_out, _ = folder_run
    bad = root / "bad"
    bad.mkdir(exist_ok=True)
    _broken_copy(root / "folder" / "car_a" / "trip01.csv", bad / "trip01.csv")
    lines = ["vehicle,path,mass_kg,reference,notes"]
    for v, loads in PAYLOADS.items():
        for k, load in enumerate(loads):
            lines.append(f"{v},folder/{v}/trip{k + 1:02d}.csv,1500,{int(load == 0)},payload {load:g} kg")
    lines.append("car_bad,bad/trip01.csv,1500,1,")
    manifest = root / "manifest.csv"
    manifest.write_text("\n".join(lines) + "\n")
    out = tmp_path / "m"
    killed: list[tuple[str, int]] = []

    def kill_one() -> None:  # the staging folder's name carries the pid of the worker writing it
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and not killed:
            for p in (out / "vehicles").glob(".*.staging-*") if (out / "vehicles").is_dir() else []:
                name, pid = p.name[1:].split(".staging-")[0], int(p.name.split(".staging-")[1].split("-")[0])
                time.sleep(1.0)  # well inside the fit
                os.kill(pid, signal.SIGKILL)
                killed.append((name, pid))
                return
            time.sleep(0.1)

    killer = threading.Thread(target=kill_one, daemon=True)
    killer.start()
    summary = run_fleet(manifest, out, workers=2, settings=SETTINGS, quiet=True)
    killer.join(1)
    assert killed, "no vehicle was seen in the middle of its fit"
    rows = {r["vehicle"]: r for r in summary.rows}
    assert [r["status"] for r in summary.rows] == ["ok", "ok", "ok", "error"]
    err = rows["car_bad"]["error"]
    assert "trip01.csv" in err and "'vel'" in err and "line(s) 301" in err and "\n" not in err
    victim, pid = killed[0]
    assert rows[victim]["status"] == "ok" and not rows[victim]["worker"].endswith(f":{pid}")
    for v in PAYLOADS:  # the retried vehicle (and every other) equals the undisturbed FOLDER run
        a, b = _comparable(out / "vehicles" / v), _comparable(folder_out / "vehicles" / v)
        a["data"].pop("file"), b["data"].pop("file")
        assert a == b, v
    assert not [p for p in (out / "vehicles").iterdir() if p.name.startswith(".")]
    assert not (out / "vehicles" / "car_bad").exists()
    trips = pd.read_csv(out / "trips.csv")
    assert len(trips) == 6
    for _, t in trips.iterrows():
        true = truth[t["vehicle"]]["trips"][Path(t["file"]).name]
        assert abs(t["payload_kg"] - true) <= PAYLOAD_TOLERANCE_KG, (t["vehicle"], t["file"], t["payload_kg"], true)
        assert t["payload_hi_kg"] - t["payload_lo_kg"] < 2 * PAYLOAD_TOLERANCE_KG or t["reference"]


def test_sigint_stops_the_fleet_cleanly(fleet_dir, tmp_path):
    """SIGINT in the middle: exit 130, no staging folder, no half-written vehicle, no worker left."""
    root, _ = fleet_dir
    out = tmp_path / "i"
    env = dict(os.environ, PYTHONPATH=str(REPO), PHVEHICLE_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "phvehicle.cli", "fleet", str(root / "folder"), "--out", str(out),
                             "--workers", "2", "--quiet"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    workers: set[int] = set()
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and not list((out / "vehicles").glob(".*.staging-*")):
        time.sleep(0.2)
    time.sleep(1.0)
    workers = {p.pid for p in psutil.Process(proc.pid).children(recursive=True)}
    assert workers
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err.strip().splitlines()[-1]
    time.sleep(1.0)
    assert not [pid for pid in workers if psutil.pid_exists(pid) and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE]
    left = list((out / "vehicles").iterdir())
    assert all(not p.name.startswith(".") and (p / "metrics.json").is_file() for p in left)


def test_external_cluster_by_address(fleet_dir, folder_run, tmp_path):
    """`--scheduler` against `dask scheduler` + `dask worker` processes (loopback): the worker imports
    phvehicle like a user's install, and the result equals the LocalCluster's."""
    root, _ = fleet_dir
    folder_out, _ = folder_run
    manifest = tmp_path / "one.csv"
    manifest.write_text("vehicle,path\n" + "".join(f"car_a,{root}/folder/car_a/trip{k:02d}.csv\n" for k in (1, 2)))
    dask = Path(sys.executable).with_name("dask")
    env = dict(os.environ, PYTHONPATH=str(REPO), PHVEHICLE_THREADS="1", OMP_NUM_THREADS="1")
    port = 18786 + os.getpid() % 1000
    procs = [subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        procs.append(subprocess.Popen([str(dask), "worker", f"tcp://127.0.0.1:{port}", "--nworkers", "1",
                                       "--nthreads", "1", "--no-dashboard", "--host", "127.0.0.1"], env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(f"tcp://127.0.0.1:{port}", timeout="60s") as c:
            c.wait_for_workers(1, timeout=120)
        s = run_fleet(manifest, tmp_path / "ext", scheduler=f"tcp://127.0.0.1:{port}", settings=SETTINGS, quiet=True)
        with Client(f"tcp://127.0.0.1:{port}", timeout="60s") as c:  # the task stopped the worker's profiler
            profiling = c.run(lambda dask_worker: dask_worker.periodic_callbacks["profile"].is_running())
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGINT)
        for p in reversed(procs):
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
    row = s.rows[0]
    assert row["status"] == "ok" and row["in_fit_children"] is False, row.get("error")  # dask worker processes are daemonic
    assert profiling and not any(profiling.values())
    assert int(row["worker"].rsplit(":", 1)[1]) != os.getpid()
    a, b = _comparable(tmp_path / "ext" / "vehicles" / "car_a"), _comparable(folder_out / "vehicles" / "car_a")
    a["data"].pop("file"), b["data"].pop("file")
    assert a == b


@pytest.mark.parametrize("text, message", [
    ("vehicle,path,mass\ncar,a.csv,1500\n", "manifest line 1: unknown column(s) mass"),
    ("vehicle\ncar\n", "manifest line 1: missing column(s) path"),
    ("vehicle,path\n\ncar/1,a.csv\n", "manifest line 3, column 'vehicle': vehicle name 'car/1'"),
    ("vehicle,path,mass_kg\ncar,a.csv,1500\ncar,b.csv,1600\n", "manifest line 3, column 'mass_kg': '1600' differs from '1500' on line 2"),
    ("vehicle,path,mass_kg\ncar,a.csv,-3\n", "manifest line 2, column 'mass_kg': '-3' is not a mass"),
    ("vehicle,path,reference\ncar,a.csv,maybe\n", "manifest line 2, column 'reference': 'maybe'"),
    ("vehicle,path\ncar,\n", "manifest line 2, column 'path': empty"),
    ("vehicle,path\n", "manifest has a header but no trip rows"),
])
def test_bad_manifest_is_one_line_exit_2(tmp_path, capsys, text, message):
    from phvehicle.cli import main

    manifest = tmp_path / "m.csv"
    manifest.write_text(text)
    assert main(["fleet", str(manifest), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(manifest) in err and message in err, err
    assert not (tmp_path / "out").exists()


def test_manifest_paths_are_relative_to_the_manifest(tmp_path):
    from phvehicle.fleet.inputs import read_inputs

    (tmp_path / "m.csv").write_text('vehicle,path,columns,reference\nvan,trips/t1.csv,"vel=Speed,brk=none",1\n'
                                    "van,/abs/t2.csv,,0\ncar,c.csv,,\n")
    van, car = read_inputs(tmp_path / "m.csv")
    assert [t.path for t in van.trips] == [tmp_path / "trips/t1.csv", Path("/abs/t2.csv")]
    assert [t.reference for t in van.trips] == [True, False] and van.columns == "vel=Speed,brk=none"
    assert car.name == "car" and car.mass_kg is None



def test_bad_split_is_one_line_exit_2(tmp_path, capsys):
    """The fit's protocol options reach the fleet, and are checked before any cluster starts."""
    from phvehicle.cli import main

    (tmp_path / "m.csv").write_text("vehicle,path\ncar,a.csv\n")
    assert main(["fleet", str(tmp_path / "m.csv"), "--out", str(tmp_path / "out"), "--quiet",
                 "--set", "split=fraction:2"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "fraction:2" in err, err
    assert not (tmp_path / "out").exists()


def test_trip_rows_follow_the_rows_the_preprocessing_drops(fleet_dir, tmp_path):
    """A lagged accelerometer: the alignment drops rows at each trip's end, and the per-trip rows
    (distance, b*, payload) use the fitted drive's trip spans, not the files' (in-process task)."""
    from phvehicle.fleet.inputs import read_inputs
    from phvehicle.fleet.task import VehicleJob, fingerprint, job_options, run_vehicle

    root, _ = fleet_dir
    lag = 12  # samples at 20 Hz: 0.6 s, as a CAN accelerometer behind the wheel speed
    folder = tmp_path / "lagged" / "car_a"
    folder.mkdir(parents=True)
    raw_rows = 0
    for k in (1, 2):
        f = pd.read_csv(root / "folder" / "car_a" / f"trip{k:02d}.csv")
        f["acc"] = f["acc"].shift(lag).bfill()
        f.to_csv(folder / f"trip{k:02d}.csv", index=False)
        raw_rows += len(f)
    (vehicle,) = read_inputs(tmp_path / "lagged")
    options = {"columns": None, "model": None, "mass_kg": None, "preset": "best",
               "settings": {**SETTINGS, "blackbox": "false"}, "seed": None, "drop_invalid": False}
    job = VehicleJob(vehicle=vehicle, out=str(tmp_path / "out"), force=False, threads=1, children=False,
                     fingerprint=fingerprint(job_options(options), vehicle), **options)
    got = run_vehicle(job)
    assert got["row"]["status"] == "ok", got["row"].get("error")
    metrics = json.loads((tmp_path / "out" / "vehicles" / "car_a" / "metrics.json").read_text())
    assert metrics["acc_alignment"]["samples"] == lag and metrics["acc_alignment"]["applied"]
    dropped = raw_rows - sum(t["samples"] for t in got["trips"])
    assert dropped >= 2 * lag and dropped % lag == 0  # each segment of each trip loses the lag's rows at its end
    assert all(t["km"] > 2.0 and t["payload_kg"] is not None for t in got["trips"])
    before = (tmp_path / "out" / "vehicles" / "car_a" / "metrics.json").stat().st_mtime_ns
    again = run_vehicle(replace(job, force=True))  # --force refits a complete vehicle of the same inputs
    assert "task_seconds" in again["row"]
    assert (tmp_path / "out" / "vehicles" / "car_a" / "metrics.json").stat().st_mtime_ns != before


def test_between_trip_intervals_reach_the_fleet_row():
    """A vehicle's between-trip intervals (10+ training trips) become <name>_between_* columns beside the block
    bootstrap's; a vehicle without them gets none."""
    from phvehicle.fleet.rows import _uncertainties

    iv = {"value": 0.3, "se": 0.01, "lo": 0.28, "hi": 0.32, "unit": "N/(m/s)^2", "bound": 0.0}
    wide = {**iv, "se": 0.02, "lo": 0.26, "hi": 0.34}
    metrics = {"parameters": {}, "uncertainty": {"intervals": {"road_load_C_N_per_mps2": iv},
                                                 "between_trips": {"road_load_C_N_per_mps2": wide}}}
    out = _uncertainties(metrics)
    assert (out["road_load_C_N_per_mps2_hi"], out["road_load_C_N_per_mps2_between_hi"]) == (0.32, 0.34)
    assert out["road_load_C_N_per_mps2_between_se"] == 0.02
    metrics["uncertainty"]["between_trips"] = {}
    assert not any("between" in k for k in _uncertainties(metrics))


def test_residual_bound_reaches_every_vehicle_and_its_fingerprint(fleet_dir, tmp_path, capsys):
    """`fleet --set residual.bound_mps2=B` overrides each vehicle's bound_mps2 (the run's resolved.toml holds it), changes
    the fingerprint (a fleet of another bound is refitted, never reused), and a bad B is one line, exit 2,
    before anything is written (in-process task, as above)."""
    from phvehicle.cli import main
    from phvehicle.fleet.inputs import read_inputs
    from phvehicle.fleet.task import VehicleJob, fingerprint, job_options, run_vehicle

    root, _ = fleet_dir
    vehicle = next(v for v in read_inputs(root / "folder") if v.name == "car_a")
    options = {"columns": None, "model": None, "mass_kg": None, "preset": "best",
               "settings": {**SETTINGS, "blackbox": "false", "residual.bound_mps2": "3.4"}, "seed": None,
               "drop_invalid": False}
    fp = fingerprint(job_options(options), vehicle)
    assert fp != fingerprint(job_options({**options, "settings": {**SETTINGS, "blackbox": "false"}}), vehicle)
    job = VehicleJob(vehicle=vehicle, out=str(tmp_path / "out"), force=False, threads=1, children=False,
                     fingerprint=fp, **options)
    got = run_vehicle(job)
    assert got["row"]["status"] == "ok", got["row"].get("error")
    spec_text = (tmp_path / "out" / "vehicles" / "car_a" / "model" / "resolved.toml").read_text()
    assert "bound_mps2 = 3.4" in spec_text
    out = tmp_path / "bad"
    assert main(["fleet", str(root / "folder"), "--out", str(out), "--set", "residual.bound_mps2=-1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "[residual] bound_mps2" in err[0]
    assert not out.exists()
