"""[drive] regen: a second drive kernel on min(T, 0), resolved from the data (eq. 29 extended)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from phvehicle.datasets.io import load_drive, parse_column_map
from phvehicle.models.resolve import regen_auto, resolve_spec
from phvehicle.models.spec import load_spec, spec_from_dict

EV_COLUMNS = ("time=Time [s],vel=Velocity [km/h],trq=Motor Torque [Nm],alt=Elevation [m],"
              "acc=Longitudinal Acceleration [m/s^2],brk=none,gear=none")


@pytest.fixture(scope="module")
def ev_drive(tmp_path_factory):
    """A 10-minute simulated single-speed EV (regeneration saturating, friction brake unlogged)."""
    from phvehicle.datasets.simulator import simulate, write_simulation

    folder = tmp_path_factory.mktemp("ev_regen")
    sim = simulate(3, 10.0, scenario="ev")
    write_simulation(sim, folder)
    return load_drive(folder / "drive.csv", parse_column_map(EV_COLUMNS)), sim.truth, sim.frame


def test_the_logged_torque_carries_the_backward_efficiency_the_regen_kernel_needs(ev_drive):
    """Driving delivers eta i T / r, regeneration i T / (eta r): on the simulated EV's own signals the wheel force
    per logged torque (least squares of true_F_drive on trq+ and trq-, with an offset for the reducer's drag and
    a speed term) differs between the two signs by 1 / eta^2 (1.063, eta = 0.97), up to the ECU map error, which
    can differ between the regen and the drive region by twice its RMS. With a stepped-free driveline the spec
    resolves the regen kernel. (How close the fitted kernels come is a model outcome:
    benchmarks/pinned_outcomes.py.)"""
    from phvehicle.training import pipeline
    from phvehicle.training.config import TrainConfig

    drive, truth, frame = ev_drive
    trq, force, v = (frame[c].to_numpy() for c in ("trq", "true_F_drive", "true_vel"))
    moving = v > 2.0
    x = np.column_stack([np.maximum(trq, 0.0), np.minimum(trq, 0.0), np.ones_like(trq), v])[moving]
    k = np.linalg.lstsq(x, force[moving], rcond=None)[0]
    want = truth["effects"]["engine_braking_to_driving_gain_ratio"]
    bound = 2.0 * truth["effects"]["torque_map_error_rms_over_map"]
    assert want == pytest.approx(1.0 / 0.97**2) and abs(k[1] / k[0] / want - 1.0) < bound, (k[1] / k[0], want, bound)
    cfg = TrainConfig(bootstrap_replicates=0)
    s = pipeline._setup(drive, load_spec().with_mass(1440.0), cfg)
    assert s.spec.drive.regen and any("regeneration" in n for n in s.notes) and "wr_g1" in s.template.params
    off = pipeline._setup(drive, spec_from_dict({"drive": {"regen": False}}).with_mass(1440.0), cfg)
    assert not off.spec.drive.regen and "wr_g1" not in off.template.params


def test_regen_auto_follows_the_command(ev_drive):
    drive = ev_drive[0]
    t = load_spec().drive
    on, why = regen_auto(drive, replace(t, gears=(1,)))
    assert on and "negative on" in why
    assert regen_auto(drive, replace(t, gears=(1, 2)))[0] is False  # a stepped gearbox: off unless stated
    frame = drive.frame.copy()
    frame["trq"] = np.clip(frame["trq"], -0.01 * frame["trq"].abs().max(), None)  # a throttle: ringing only
    assert regen_auto(replace(drive, frame=frame), replace(t, gears=(1,)))[0] is False
    explicit = resolve_spec(spec_from_dict({"drive": {"regen": False}}), drive).spec
    assert explicit.drive.regen is False
