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
    return load_drive(folder / "drive.csv", parse_column_map(EV_COLUMNS)), sim.truth


def test_regen_kernel_recovers_the_backward_efficiency_of_the_driveline(ev_drive):
    """Driving delivers eta i T / r, regeneration i T / (eta r): the two static gains differ by 1 / eta^2
    (1.063 for the simulated reducer, eta = 0.97). One kernel must average them; the regen kernel finds it."""
    from phvehicle.training import pipeline
    from phvehicle.training.config import TrainConfig

    drive, truth = ev_drive
    cfg = TrainConfig(bootstrap_replicates=0)
    s = pipeline._setup(drive, load_spec().with_mass(1440.0), cfg)
    assert s.spec.drive.regen and any("regeneration" in n for n in s.notes)
    values, _ = pipeline._stage1(s.spec, s.prep, s.ends.train, cfg, s.template, None)
    ratio = (values["wd_g1"].sum() + values["wr_g1"].sum()) / values["wd_g1"].sum()
    want = truth["effects"]["engine_braking_to_driving_gain_ratio"]
    assert want > 1.03 and abs(ratio / want - 1.0) < 0.02, (ratio, want)
    off = pipeline._setup(drive, spec_from_dict({"drive": {"regen": False}}).with_mass(1440.0), cfg)
    assert not off.spec.drive.regen and "wr_g1" not in off.template.params


def test_regen_auto_follows_the_command(ev_drive):
    drive, _ = ev_drive
    t = load_spec().drive
    on, why = regen_auto(drive, replace(t, gears=(1,)))
    assert on and "negative on" in why
    assert regen_auto(drive, replace(t, gears=(1, 2)))[0] is False  # a stepped gearbox: off unless stated
    frame = drive.frame.copy()
    frame["trq"] = np.clip(frame["trq"], -0.01 * frame["trq"].abs().max(), None)  # a throttle: ringing only
    assert regen_auto(replace(drive, frame=frame), replace(t, gears=(1,)))[0] is False
    explicit = resolve_spec(spec_from_dict({"drive": {"regen": False}}), drive).spec
    assert explicit.drive.regen is False
