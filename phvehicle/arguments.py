"""The `phvehicle` command line's grammar: every subcommand, its arguments, their types and help.

`cli.py` runs the commands; this module only declares them (`build_parser`) and turns the training options
into the spec and protocol a fit runs (`resolved_options`). Nothing here imports numpy: `cli.main` pins the BLAS threads first.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def data_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--columns", metavar="MAP", help=(
        "map contract names to your columns, with an optional unit: vel=Speed:kmh,acc=AccX,rpm=Engine Speed,brk=none "
        "(units in header names such as 'Velocity [km/h]' are recognised)"))
    p.add_argument("--drop-invalid", action="store_true", help="drop rows with NaN/inf (reported) instead of failing")


def protocol_options(p: argparse.ArgumentParser) -> None:
    from phvehicle.datasets.splits import SPLIT_HELP

    p.add_argument("--split", metavar="RULE", default="auto", help=f"training/validation split: {SPLIT_HELP}")
    p.add_argument("--acc-frame", choices=["auto", "kinematic", "specific"], default="auto", help=(
        "gravity in the acceleration channel: kinematic (compensated, the paper), specific (a raw accelerometer: "
        "a = dv/dt + g h'), auto (default: estimated from the data, see docs/data.md); needs an altitude column"))


# options folded into the presets and the spec's [protocol] (docs/cli.md): the one-line way to say each now
FOLDED = {"--stage1": "--set stage1=VALUE", "--acc-lag": "--set acc_lag=VALUE", "--brake-mask": "--set brake_mask=VALUE",
          "--residual-lr": "--set residual_lr=VALUE", "--epochs": "--set epochs=VALUE",
          "--bootstrap": "--set bootstrap=VALUE", "--block-km": "--set block_km=VALUE",
          "--no-blackbox": "--set blackbox=false", "--residual-bound": "--set residual.bound_mps2=VALUE",
          "--mass-factor": "--set vehicle.mass_factor=VALUE", "--split": "--set split=VALUE",
          "--acc-frame": "--set acc_frame=VALUE", "--resample": "nothing (logs are always resampled onto 20 Hz)"}


def identification_options(p: argparse.ArgumentParser, fleet: bool) -> None:
    """The options `fit` and `fleet` share: the preset, the model, the mass, `--set` for any protocol or model
    key, the seed, reruns, progress and how to read the data; `fleet` applies them to every vehicle (a
    manifest's mass_kg and model win)."""
    from phvehicle.training.presets import DEFAULT_PRESET, PRESETS, PROTOCOL_KEYS

    p.add_argument("--preset", choices=list(PRESETS), default=DEFAULT_PRESET, help=(
        f"a whole configuration: best (default: the best measured one) or paper (the paper's model and protocol "
        "exactly); docs/cli.md"))
    p.add_argument("--model", type=Path, help="model TOML for vehicles without their own (over the preset)"
                   if fleet else "model TOML over the preset, e.g. a run's model/resolved.toml to refit it exactly")
    p.add_argument("--mass", type=float, help="mass in kg for vehicles without a manifest mass_kg"
                   if fleet else "vehicle mass in kg (overrides [vehicle] mass_kg)")
    p.add_argument("--set", dest="settings", action="append", metavar="KEY=VALUE", help=(
        f"set one protocol key ({', '.join(PROTOCOL_KEYS)}) or model key (TABLE.KEY, e.g. residual.bound_mps2=auto); "
        "repeatable; docs/cli.md lists them"))
    p.add_argument("--seed", type=int, help="random seed (default 7, as in the paper)")
    p.add_argument("--quiet", action="store_true", help="no progress bar" if fleet else "no progress output")
    p.add_argument("--force", action="store_true", help="refit vehicles whose run folder is complete"
                   if fleet else "replace an existing run folder")
    data_options(p)


def folded_option(argv: list[str]) -> str | None:
    """The message for a `fit`/`fleet` option that the presets and `--set` replaced, else None."""
    if not argv or argv[0] not in ("fit", "fleet"):
        return None
    for arg in argv[1:]:
        flag = arg.split("=", 1)[0]
        if flag in FOLDED:
            return f"{flag} is now {FOLDED[flag]} (the options were folded into --preset and --set; docs/cli.md)"
    return None


def resolved_options(args: argparse.Namespace) -> Any:
    """The spec and protocol `fit` runs (training.presets.resolve) from --preset, --model, --mass, --seed, --set."""
    from phvehicle.training.presets import parse_settings, resolve

    return resolve(args.preset, args.model, mass_kg=args.mass, seed=args.seed, settings=parse_settings(args.settings))


def run_parser(sub: Any, name: str, summary: str, description: str, data: bool) -> argparse.ArgumentParser:
    """A command that reads a run folder written by `fit` (and, with `data`, a drive log with the data options)."""
    p = sub.add_parser(name, help=summary, description=description)
    p.add_argument("run", type=Path, help="run folder written by fit")
    if data:
        p.add_argument("data", type=Path, help="drive log")
        data_options(p)
    return p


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
