"""Issue 10's road-load traits, one at a time, over several simulated drives: A and C of the fit's stage 1
against the truth with the brake logged or not and with a compensated or a specific-force accelerometer.

Each trait is measured on two backgrounds of the fair simulator (docs/simulator.md), with the effects at
their documented sizes and nothing tuned:
- `none`: every named effect off (`simulate(off=EFFECTS)`: the nominal mass is the true one, no accessory
  load, no GNSS altitude error, white sensor noise only). What is left is the trait itself, so the row
  says what the trait costs the identification;
- `all`: every effect on, as the fair benchmark has it: the trait among every other unobservable disturbance.

Traits of the sedan: `logged` (the reference: the brake pressure is a channel, the logger removes gravity),
`unlogged brake` (`--columns brk=none`), `specific force` (the accelerometer senses g x the true grade,
`--acc-frame auto` decides the frame; roadload_attribution.sense_gravity), and both. The ev's logger has
both itself (EV_TRAIT). `--static-mass` attributes what remains to the rotating inertia (static_mass);
`--without EFFECT ...` switches effects off on the `all` background, one attribution row per call.
`--mass-factor truth` fits eq. (18) with the simulated car's own gamma_m(G) = M_eff(G) / M per gear (what a
user who knows the rotating inertias states with `fit --mass-factor`); the default is the paper's static mass.

    PHVEHICLE_THREADS=1 OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/trait_scenarios.py   # 8 drives, 50 min
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import tempfile
from pathlib import Path
from typing import Iterator

TRAITS: dict[str, tuple[bool, float]] = {  # sedan: name -> (brake unlogged, gravity sensitivity added)
    "logged": (False, 0.0),
    "unlogged brake": (True, 0.0),
    "specific force": (False, 1.0),
    "unlogged brake + specific force": (True, 1.0),
}
# The ev's logger has both traits itself (no brake channel, a specific-force accelerometer; docs/simulator.md),
# so its one row is the file as written, read with the i3 mapping of docs/data.md.
EV_TRAIT = "unlogged brake + specific force (its logger)"
EV_COLUMNS = {"time": "Time [s]", "vel": "Velocity [km/h]", "trq": "Motor Torque [Nm]", "alt": "Elevation [m]",
              "acc": "Longitudinal Acceleration [m/s^2]", "brk": "none", "gear": "none"}


@contextlib.contextmanager
def static_mass() -> Iterator[None]:
    """The counterfactual of `--static-mass`: the simulator's rotating inertia left out of the equation of
    motion, M_eff(G) = M (parameters.Car.effective_mass), so the simulated car obeys eq. (18)'s static mass.
    Not a scenario: it attributes the bias of the `none` background to the mass factor."""
    from phvehicle.datasets.simulator.parameters import Car

    physical = Car.effective_mass
    Car.effective_mass = lambda self: [self.mass_kg] * (len(self.gear_ratios) + 1)  # type: ignore[method-assign]
    try:
        yield
    finally:
        Car.effective_mass = physical  # type: ignore[method-assign]


def true_mass_factor(truth: dict, single_speed: bool) -> str:
    """The simulated car's gamma_m = M_eff(G) / M as `--mass-factor` takes it: per gear from neutral up, or
    gear 1's for a drive read without its gear column (single speed)."""
    m_eff, mass = truth["effective_mass_per_gear"], truth["mass_kg"]
    gammas = [m_eff[str(g)] / mass for g in range(len(m_eff))]
    return f"{gammas[1]:.6f}" if single_speed else ",".join(f"{x:.6f}" for x in gammas)


def road_load(folder: Path, columns: dict[str, str] | None, solver: str = "tukey",
              mass_factor: str | None = None) -> tuple[float, float, str]:
    """A [N] and C [N/(m/s)^2] of the fit's final stage 1 (default protocol) and the frame it decided."""
    from benchmarks.roadload_attribution import final_stage1
    from phvehicle.models.spec import load_spec
    from phvehicle.report.evaluation import road_load_coefficients
    from phvehicle.training.config import TrainConfig

    spec = load_spec(None) if mass_factor is None else load_spec(None).with_mass_factor(mass_factor)
    s, values, _ = final_stage1(folder, columns, TrainConfig(bootstrap_replicates=0, stage1=solver), spec)
    A, C = road_load_coefficients(values, s.prep.scales, s.spec.mass)
    f = s.prep.acc_frame
    return A, C, f"{f.decision} ({f.kappa_hat:.2f})"


def measure(scenario: str, seed: int, minutes: float, background: str, solver: str = "tukey",
            static: bool = False, without: tuple[str, ...] = (), mass_factor: str = "none") -> list[dict]:
    """Every trait on one simulated drive; one row per trait with the errors against the truth. `without`
    switches these effects off on the `all` background (attribution)."""
    from benchmarks.roadload_attribution import sense_gravity
    from phvehicle.datasets.simulator import EFFECTS, simulate, write_simulation

    with static_mass() if static else contextlib.nullcontext():
        sim = simulate(seed, minutes, scenario, off=EFFECTS if background == "none" else without)
    traits = {EV_TRAIT: (EV_COLUMNS, 0.0)} if scenario == "ev" else \
        {t: ({"brk": "none"} if unlogged else None, kappa) for t, (unlogged, kappa) in TRAITS.items()}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for trait, (columns, kappa) in traits.items():
            folder = Path(tmp) / str(len(rows))
            write_simulation(sim, folder)
            if kappa:
                sense_gravity(folder, kappa)
            truth = json.loads((folder / "truth.json").read_text())
            gamma = true_mass_factor(truth, (columns or {}).get("gear") == "none") if mass_factor == "truth" else None
            A, C, frame = road_load(folder, columns, solver, gamma)
            A0, C0 = truth["road_load_A_N"], truth["road_load_C_N_per_mps2"]
            rows.append({"scenario": scenario, "seed": seed, "background": background, "trait": trait,
                         "A": A, "C": C, "A_true": A0, "C_true": C0, "A_err": 100 * (A / A0 - 1),
                         "C_err": 100 * (C / C0 - 1), "frame": frame})
    return rows


def summary(rows: list[dict]) -> list[str]:
    """Per scenario, background and trait: the mean error over the seeds, its range, and how many seeds
    have both A and C within 10 % of the truth (issue 10's target)."""
    out = ["| scenario | background | trait | A error: mean (range) | C error: mean (range) | A and C within 10 % |",
           "|---|---|---|---|---|---|"]
    keys = dict.fromkeys((r["scenario"], r["background"], r["trait"]) for r in rows)
    for key in keys:
        rs = [r for r in rows if (r["scenario"], r["background"], r["trait"]) == key]
        a, c = [r["A_err"] for r in rs], [r["C_err"] for r in rs]
        hits = sum(abs(x) <= 10 and abs(y) <= 10 for x, y in zip(a, c))
        out.append(f"| {key[0]} | {key[1]} | {key[2]} | {statistics.mean(a):+.1f} % ({min(a):+.0f} to {max(a):+.0f}) "
                   f"| {statistics.mean(c):+.1f} % ({min(c):+.0f} to {max(c):+.0f}) | {hits} of {len(rs)} |")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["sedan", "ev"], choices=["sedan", "ev"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[3, 5, 7, 11, 13, 17, 19, 23])
    ap.add_argument("--minutes", type=float, default=50.0)
    ap.add_argument("--backgrounds", nargs="+", default=["none", "all"], choices=["none", "all"])
    ap.add_argument("--stage1", default="tukey", help="stage 1's solver (TrainConfig.stage1; default: the fit's)")
    ap.add_argument("--static-mass", action="store_true",
                    help="simulate without rotating inertia, M_eff(G) = M (a counterfactual; see static_mass)")
    ap.add_argument("--without", nargs="+", default=(), metavar="EFFECT",
                    help="on the `all` background, switch these effects off (simulator EFFECTS)")
    ap.add_argument("--mass-factor", choices=["none", "truth"], default="none",
                    help="eq. (18)'s gamma_m: the paper's static mass (none) or the simulated car's M_eff(G) / M (truth)")
    ap.add_argument("--json", type=Path, help="also write every row here")
    args = ap.parse_args()
    rows: list[dict] = []
    print("| scenario | seed | background | trait | A [N] (truth) | C [N/(m/s)²] (truth) | frame |\n|---|---|---|---|---|---|---|")
    for scenario in args.scenarios:
        for background in args.backgrounds:
            for seed in args.seeds:
                for r in measure(scenario, seed, args.minutes, background, args.stage1, args.static_mass, tuple(args.without),
                                 args.mass_factor):
                    rows.append(r)
                    print(f"| {scenario} | {seed} | {background} | {r['trait']} | {r['A']:.0f} ({r['A_true']:.0f}; "
                          f"{r['A_err']:+.0f} %) | {r['C']:.3f} ({r['C_true']:.3f}; {r['C_err']:+.0f} %) | {r['frame']} |",
                          flush=True)
    print()
    print("\n".join(summary(rows)))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
