"""benchmarks/generalization.py: the trips it simulates are one vehicle's, at the loads it says, and its manifests
are DATA arguments (the declared one with each trip's true mass)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from conftest import REPO

sys.path.insert(0, str(REPO / "benchmarks"))


def test_simulated_trips_share_one_vehicle_and_the_payload_trips_carry_the_payload(tmp_path):
    from generalization import simulate_trips

    from phvehicle.fleet.manifest_data import is_manifest, load_manifest_drive

    sims = simulate_trips(tmp_path, seed=3, minutes=1.5, n_train=1, n_held=1, payload=375.0)
    m, nominal = sims["manifests"], sims["nominal_kg"]
    assert set(m) == {"train", "control", "payload", "payload_declared"} and all(is_manifest(p) for p in m.values())
    assert sims["true_mass_kg"] == {"train": [nominal], "control": [nominal], "payload": [nominal + 375.0]}
    declared = load_manifest_drive(m["payload_declared"], None)
    assert np.all(declared.column("mass") == pytest.approx(nominal + 375.0))
    assert not load_manifest_drive(m["payload"], None).has("mass")
    truths = [load_manifest_drive(m[g], None).truth for g in ("train", "payload")]
    same = ("tyre_radius_m", "frontal_area_m2", "drag_coefficient")
    assert all(truths[0]["car"][k] == truths[1]["car"][k] for k in same if k in truths[0]["car"])
