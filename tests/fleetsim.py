"""Simulated fleets for the fleet tests and benchmarks: one car per vehicle, one route per trip, a known
payload per trip (the fair-benchmark issue's fleet scenarios will replace this).

A payload adds to the car's mass and, through the rolling resistance, to its road load A = M g f_r + spin;
aerodynamic drag C does not change. Each trip is written as `<vehicle>/tripNN.csv` (the simulator's CSV).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from phvehicle.datasets import simulator as sim
from phvehicle.datasets.simulator import dynamics, parameters, route as routes, sensors, truth as truths

SPIN_LOSS_N = 10.0  # as in simulator.parameters.make_car


def simulate_trip(vehicle_seed: int, trip_seed: int, minutes: float, payload_kg: float,
                  base_mass_kg: float = 1500.0) -> sim.Simulation:
    """One trip of the car drawn with `vehicle_seed`, on the route and sensors drawn with `trip_seed`."""
    car = parameters.make_car(np.random.default_rng(vehicle_seed))
    mass = base_mass_kg + payload_kg
    car = dataclasses.replace(car, mass_kg=mass,
                              road_load_A_N=mass * parameters.G * car.rolling_coefficient + SPIN_LOSS_N)
    rng = np.random.default_rng(trip_seed)
    driver, sens = parameters.Driver(), parameters.make_sensors(rng)
    seconds = minutes * 60.0
    target_m = parameters.BENCHMARK_KM * 1000.0 * minutes / parameters.BENCHMARK_MIN
    route = routes.make_route(rng, 1.5 * target_m + 3000.0, driver)
    route.speed_factor = routes.calibrate_speed_factor(route, driver, seconds, target_m)
    plan = routes.speed_plan(route, driver, route.speed_factor)
    hist = dynamics.integrate(car, driver, route, plan, int(round(seconds * parameters.INTERNAL_RATE_HZ)),
                              dynamics._shift_durations(rng, 4096))
    frame, corr = sensors.build_frame(rng, car, route, hist, sens)
    truth = truths.make_truth(trip_seed, minutes, car, driver, route, sens, frame, corr)
    truth["payload_kg"] = payload_kg
    return sim.Simulation(frame=frame, truth=truth)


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
