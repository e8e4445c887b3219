"""`phvehicle simulate --vehicles K --trips N` feeds `phvehicle fleet` directly, and where the truth is known
the fleet's tables show it beside the estimates (a real LocalCluster, real files)."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from phvehicle.cli import main

FAST = ["--set", "epochs=6", "--set", "bootstrap=0", "--set", "blackbox=false", "--quiet"]


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    root = tmp_path_factory.mktemp("simfleet")
    assert main(["simulate", "--out", str(root / "sim"), "--vehicles", "2", "--trips", "2", "--minutes", "3",
                 "--seed", "5"]) == 0
    out = root / "fleet"
    assert main(["fleet", str(root / "sim"), "--out", str(out), "--workers", "2", *FAST]) == 0
    return root / "sim", out


def test_the_simulated_folder_is_a_fleet_with_the_truth_beside_the_estimates(simulated):
    sim, out = simulated
    fleet = json.loads((sim / "fleet.json").read_text())
    table = pd.read_csv(out / "fleet.csv")
    assert list(table["vehicle"]) == ["vehicle-00", "vehicle-01"] and set(table["status"]) == {"ok"}
    for row, veh in zip(table.to_dict("records"), fleet["vehicles"]):
        assert row["mass_kg"] == veh["car"]["nominal_mass_kg"]  # fitted at the nominal mass, payload per trip
        true_a = sum(t["road_load_A_N"] for t in veh["trips"]) / len(veh["trips"])
        assert row["A_N_true"] == pytest.approx(true_a)
    trips = pd.read_csv(out / "trips.csv")
    assert len(trips) == 4
    for t, truth in zip(trips.to_dict("records"), [t for v in fleet["vehicles"] for t in v["trips"]]):
        assert t["file"].endswith(truth["file"]) and t["payload_kg_true"] == pytest.approx(truth["payload_kg"])
    md = (out / "fleet.md").read_text()
    assert "| A true [N] |" in md and "| payload true [kg] |" in md and "vehicle-00/trip-001" not in md.split("## Payload")[0]


def test_fleet_json_reads_as_its_folder(simulated):
    """The same vehicles and trips from fleet.json: the fleet sees them complete and leaves their runs as they are."""
    sim, out = simulated
    runs = sorted((out / "vehicles").glob("*/metrics.json"))
    before = [p.stat().st_mtime_ns for p in runs]
    assert main(["fleet", str(sim / "fleet.json"), "--out", str(out), "--workers", "1", *FAST]) == 0
    assert len(runs) == 2 and [p.stat().st_mtime_ns for p in runs] == before


def test_a_broken_fleet_json_is_one_line(tmp_path, capsys):
    bad = tmp_path / "fleet.json"
    bad.write_text(json.dumps({"vehicles": [{"vehicle": 0, "trips": [{"file": "vehicle-00/trip-000/drive.csv"}]}]}))
    assert main(["fleet", str(bad), "--out", str(tmp_path / "out"), *FAST]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "fleet.json: 1 trip file(s) it lists are missing" in err
    assert not (tmp_path / "out").exists()
