"""The `phvehicle` command line's grammar: every subcommand, its arguments, their types and help.

`cli.py` runs the commands; this module only declares them (`build_parser`) and turns the training options
into a `TrainConfig` (`train_config`). Nothing here imports numpy: `cli.main` pins the BLAS threads first.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def replicates(text: str) -> int:
    n = int(text)
    if n != 0 and n < 20:
        raise argparse.ArgumentTypeError(f"must be 0 (off) or >= 20 replicates, got {text}")
    return n


def positive_number(text: str) -> float:
    x = float(text)
    if not (x > 0 and x < float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return x


def epoch_budget(text: str) -> int:
    """`--epochs N`, checked after parsing so that a bad value is one line (exit 2) like every bad input."""
    from phvehicle.training.config import TrainConfig

    try:
        n = int(str(text).strip())
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"--epochs {text!r}: expected a whole number of epochs >= 1 (the paper's budget is {TrainConfig.max_epochs})")
    return n


def data_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--columns", metavar="MAP", help=(
        "map contract names to your columns, with an optional unit: vel=Speed:kmh,acc=AccX,rpm=Engine Speed,brk=none "
        "(units in header names such as 'Velocity [km/h]' are recognised)"))
    p.add_argument("--drop-invalid", action="store_true", help="drop rows with NaN/inf (reported) instead of failing")
    p.add_argument("--resample", action="store_true",
                   help="accepted for compatibility: logs at 5-200 Hz are always resampled (anti-aliased) onto 20 Hz")


def protocol_options(p: argparse.ArgumentParser) -> None:
    from phvehicle.datasets.splits import SPLIT_HELP

    p.add_argument("--split", metavar="RULE", default="auto", help=f"training/validation split: {SPLIT_HELP}")
    p.add_argument("--acc-frame", choices=["auto", "kinematic", "specific"], default="auto", help=(
        "gravity in the acceleration channel: kinematic (compensated, the paper), specific (a raw accelerometer: "
        "a = dv/dt + g h'), auto (default: estimated from the data, see docs/data.md); needs an altitude column"))


def identification_options(p: argparse.ArgumentParser, fleet: bool) -> None:
    """The options `fit` and `fleet` share: the model, the mass, the training protocol (TrainConfig fields),
    reruns, progress, how to read the data and the split; `fleet` applies the first two to vehicles without
    their own."""
    from phvehicle.training.config import STAGE1_SOLVERS, TrainConfig

    p.add_argument("--model", type=Path, help="model TOML for vehicles without their own (default: default.toml)"
                   if fleet else "model TOML (default: the packaged default.toml)")
    p.add_argument("--mass", type=float, help="mass in kg for vehicles without a manifest mass_kg"
                   if fleet else "vehicle mass in kg (overrides [vehicle] mass_kg)")
    p.add_argument("--mass-factor", metavar="GAMMA[,GAMMA...]", help=(
        "mass factor gamma_m = M_eff / M of the rotating parts (overrides [vehicle] mass_factor"
        + (" of every vehicle's model" if fleet else "") + "): one number, or one per gear from neutral (0) up, comma-separated; "
        "1 is the paper's static mass (docs/model.md)"))
    p.add_argument("--seed", type=int, default=7, help="random seed (default 7, as in the paper)")
    p.add_argument("--acc-lag", default=TrainConfig.acc_lag, metavar="auto|off|SECONDS",
                   help="delay of the acceleration behind dv/dt: estimated and removed when >= 2 samples (auto, "
                        "default), kept (off), or given in seconds; evaluate and predict reuse the run's")
    p.add_argument("--stage1", choices=list(STAGE1_SOLVERS), default=TrainConfig.stage1,
                   help="backbone solver: bounded least squares (lsq, the paper's), the same iteratively reweighted "
                        "with Huber or Tukey weights (robust to decelerations the channels cannot explain), or "
                        f"nnodely projected gradient (default {TrainConfig.stage1})")
    p.add_argument("--residual-bound", metavar="auto|B", help=(
        "residual bound B in m/s^2 (overrides [residual] bound_mps2" + (" of every vehicle's model" if fleet else "")
        + "); auto: the paper's 0.45 or a bound scaled with the backbone's error, whichever wins on the monitor "
        "segment (docs/model.md)"))
    p.add_argument("--residual-lr", default=TrainConfig.residual_lr, metavar="paper|auto|LR",
                   help="stage-2 learning rate: the paper's 2e-4 (paper, default), chosen on the monitor segment "
                        "between it and Adam's default 1e-3 (auto: one more epoch selection), or a number")
    p.add_argument("--epochs", default=str(TrainConfig.max_epochs), metavar="N",
                   help="stage-2 epoch budget: of the residual's epoch selection and, the same, of the black box, so "
                        f"the comparison stays fair (default {TrainConfig.max_epochs}, the paper's; the run warns when "
                        "the selection ends in its last 5 %%)")
    p.add_argument("--brake-mask", choices=["auto", "on", "off"], default=TrainConfig.brake_mask,
                   help="without a brake channel, the robust stage 1 leaves out the windows whose drive command is at "
                        "its floor (accelerator released: where an unlogged friction brake can act): auto (default) "
                        "when the data show braking there, on always, off never")
    p.add_argument("--no-blackbox", action="store_true", help="skip the unstructured baseline")
    p.add_argument("--bootstrap", type=replicates, default=200, metavar="N",
                   help="stage-1 block-bootstrap replicates for the intervals (default 200; 0 = off)")
    p.add_argument("--block-km", type=positive_number, default=1.0, metavar="KM",
                   help="bootstrap block length in km of road (default 1.0, see docs/uncertainty.md)")
    p.add_argument("--quiet", action="store_true", help="no progress bar" if fleet else "no progress output")
    p.add_argument("--force", action="store_true", help="refit vehicles whose run folder is complete"
                   if fleet else "replace an existing run folder")
    data_options(p)
    protocol_options(p)


def run_parser(sub: Any, name: str, summary: str, description: str, data: bool) -> argparse.ArgumentParser:
    """A command that reads a run folder written by `fit` (and, with `data`, a drive log with the data options)."""
    p = sub.add_parser(name, help=summary, description=description)
    p.add_argument("run", type=Path, help="run folder written by fit")
    if data:
        p.add_argument("data", type=Path, help="drive log")
        data_options(p)
    return p


def train_config(args: argparse.Namespace) -> Any:
    from phvehicle.training.config import TrainConfig

    epochs = epoch_budget(args.epochs)
    return TrainConfig(seed=args.seed, stage1=args.stage1, bootstrap_replicates=args.bootstrap,
                       brake_mask=getattr(args, "brake_mask", "auto"), residual_lr=getattr(args, "residual_lr", "paper"),
                       bootstrap_block_m=1000.0 * args.block_km, acc_lag=args.acc_lag, split=getattr(args, "split", "auto"),
                       acc_frame=getattr(args, "acc_frame", "auto"), max_epochs=epochs,
                       blackbox_epochs=epochs)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="phvehicle", description=(
        "Port-Hamiltonian-inspired identification of longitudinal vehicle dynamics from drive logs."))
    parser.add_argument("--version", action="version", version=f"phvehicle {version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("simulate", help="write the synthetic benchmark drive (drive.csv + truth.json)",
                       description="Simulate the built-in synthetic benchmark with ground-truth forces. With "
                                   "--vehicles/--trips: a fleet, one folder per trip and fleet.json.")
    p.add_argument("--out", type=Path, default=Path("synthetic_drive"), help="output folder (default: synthetic_drive)")
    p.add_argument("--scenario", choices=["sedan", "ev", "track"], default="sedan",
                   help="sedan (default: the benchmark car, 20 Hz), ev (single-speed EV, i3-like 10 Hz logger), "
                        "track (race car, AV-21-like 25 Hz logger)")
    p.add_argument("--seed", type=int, default=7, help="random seed (default 7, the embedded default drive)")
    p.add_argument("--minutes", type=float, default=50.0, help="drive (trip) duration in minutes (default 50)")
    p.add_argument("--log-rpm", action="store_true",
                   help="the logger also records engine (motor) speed, as an OBD-II logger does (the track logs it anyway)")
    p.add_argument("--vehicles", type=int, help="fleet: number of vehicles K (varied parameters)")
    p.add_argument("--trips", type=int, help="fleet: trips per vehicle N (varying payload and weather)")
    p.add_argument("--force", action="store_true", help="overwrite an existing drive.csv / truth.json / fleet")

    p = sub.add_parser("inspect", help="summarise a drive log (format, splits, bias b*, grade)",
                       description="Validate and summarise a data file or folder.")
    p.add_argument("data", type=Path, help="CSV file, or a folder (benchmark trainingset/validationset or CSVs)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--model", type=Path, help="model TOML (for its grade smoothing length)")
    data_options(p)
    protocol_options(p)

    p = sub.add_parser("model", help="show the model a spec declares", description="Model description commands.")
    msub = p.add_subparsers(dest="model_command", metavar="ACTION", required=True)
    ps = msub.add_parser("show", help="print channels, parameters, constraints and the momentum balance",
                         description="Print what a model TOML declares.")
    ps.add_argument("--model", type=Path, help="model TOML (default: the packaged default.toml)")
    ps.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("fit", help="identify a vehicle with the two-stage protocol (the main job)",
                       description="Identify a drive (default: the embedded synthetic benchmark) into a run folder.")
    p.add_argument("data", type=Path, nargs="?", help="drive log (default: the embedded synthetic drive)")
    p.add_argument("--out", type=Path, help="run folder (default: runs/<timestamp>)")
    identification_options(p, fleet=False)

    p = sub.add_parser("fleet", help="identify many vehicles (one Dask task each) with payload per trip",
                       description="Identify every vehicle of a manifest or folder on Dask distributed: a "
                                   "LocalCluster by default, or an existing cluster with --scheduler. "
                                   "See docs/fleet.md.")
    p.add_argument("source", type=Path, metavar="MANIFEST|FOLDER",
                   help="manifest CSV (vehicle,path[,mass_kg,columns,model,notes,reference]) or a folder "
                        "with one sub-folder of trip CSVs per vehicle")
    p.add_argument("--out", type=Path, required=True, help="fleet folder (tables, fleet.md, vehicles/<vehicle>/)")
    p.add_argument("--workers", type=int, help="LocalCluster worker processes (default: what the machine holds)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on an existing Dask cluster")
    identification_options(p, fleet=True)

    p = run_parser(sub, "evaluate", "metrics and diagnostics of a trained run on new data",
                    "Evaluate a run folder on a drive log (all moving samples).", data=True)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    _adapt_mass_option(p)
    p.add_argument("--mass-figure", type=Path, metavar="FILE.png", help="with --adapt-mass: write the mass trace")

    p = run_parser(sub, "predict", "per-sample acceleration and channel forces of a run on data",
                    "Write a CSV with a_hat and every channel force [N] per sample.", data=True)
    p.add_argument("--out", type=Path, required=True, help="output CSV file")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    _adapt_mass_option(p)

    p = run_parser(sub, "export", "export a run's model to standalone torch, ONNX or nnodely JSON",
                    "Export the inference model of a run folder.", data=False)
    p.add_argument("--format", choices=["torch", "onnx", "json", "fused"], required=True,
                   help="export format (fused: the folded TorchScript evaluator for MPC and large batches)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    return parser


def version() -> str:
    from phvehicle import __version__

    return __version__


def _adapt_mass_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--adapt-mass", action="store_true",
                   help="estimate each trip's mass online (recursive least squares with forgetting, from the samples "
                        "before each one) and report the adapted predictions beside the nominal-mass ones")
