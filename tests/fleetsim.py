"""Simulated fleets for the fleet tests and benchmarks: one car per vehicle, one route per trip, a known
payload per trip.

This is the fleet machinery's own fixture, not the fair benchmark: the sedan scenario with the unobservable
and unlogged effects switched off (docs/simulator.md, `off=`), leaving the car of the earlier benchmark
(turbo lag, rate limiter, asymmetric efficiency, brake fade) plus the known payload, so that pooling and payload
recovery are tested on data where they are identifiable. The fair scenarios' fleets come from
`phvehicle simulate --vehicles K --trips N`.

A payload adds to the car's mass and, through the rolling resistance, to its road load A = M g f_r + spin;
aerodynamic drag C does not change. Each trip is written as `<vehicle>/tripNN.csv` (the simulator's CSV).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from phvehicle.datasets import simulator as sim

KEPT = ("payload", "turbo", "rate_limit", "efficiency_asymmetry", "brake_fade")
FIXTURE_OFF = tuple(e for e in sim.EFFECTS if e not in KEPT)


def simulate_trip(vehicle_seed: int, trip_seed: int, minutes: float, payload_kg: float) -> sim.Simulation:
    """One trip of the car drawn with `vehicle_seed`, on the route and sensors drawn with `trip_seed`."""
    vehicle = sim.draw_vehicle("sedan", np.random.default_rng(vehicle_seed), FIXTURE_OFF)
    return sim.simulate_trip(vehicle, np.random.default_rng(trip_seed), minutes, FIXTURE_OFF,
                             {"seed": trip_seed}, payload_kg=payload_kg)


def write_fleet(root: Path, payloads: dict[str, list[float]], minutes: float = 3.0, seed: int = 100) -> dict:
    """Write root/<vehicle>/tripNN.csv for every vehicle and its trips' payloads; returns the truth
    {vehicle: {"A": ..., "C": ..., "trips": {file: payload_kg}}}."""
    truth: dict = {}
    for i, (vehicle, loads) in enumerate(payloads.items()):
        folder = Path(root) / vehicle
        folder.mkdir(parents=True, exist_ok=True)
        truth[vehicle] = {"trips": {}}
        for k, payload in enumerate(loads):
            s = simulate_trip(seed + 17 * i, seed + 1000 * i + k + 1, minutes, payload)
            name = f"trip{k + 1:02d}.csv"
            sim.write_simulation(s, folder)
            (folder / "drive.csv").rename(folder / name)
            (folder / "truth.json").unlink()
            truth[vehicle]["trips"][name] = payload
            truth[vehicle]["C"] = s.truth["road_load_C_N_per_mps2"]
    return truth
