"""The simulator seeds on which defaults may be chosen (DEV) and the disjoint ones that are reported (REPORT).

A default, a threshold or an option may be chosen, tuned or compared only on DEV drives. docs/ and the
closing notes of issues report REPORT drives, which nothing has been chosen on. A REPORT seed that was once
used to choose something moves to DEV for good and is replaced by a fresh one; it never moves back.

DEV is every seed the project's history has used before issue 31 (seeds 0-23; among them the embedded
default drive, sedan seed 7, on which most defaults were chosen, and the seeds 1-20 of
benchmarks/uncertainty_coverage.py). REPORT seeds start at 101, never used before.

Fleets (`simulate_fleet`) draw from the seed sequences [seed, k] and [seed, k, j + 1], streams distinct from
`simulate(seed)`'s `default_rng(seed)`; the same split applies to their first element.

    python benchmarks/seeds.py            # prints both sets per scenario
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from phvehicle.datasets.simulator import SCENARIOS  # noqa: E402

_DEV: tuple[int, ...] = tuple(range(0, 24))
_REPORT: tuple[int, ...] = (101, 102, 103)

DEV: dict[str, tuple[int, ...]] = {scenario: _DEV for scenario in SCENARIOS}
REPORT: dict[str, tuple[int, ...]] = {scenario: _REPORT for scenario in SCENARIOS}
# 2026-12-24: issue 28 compared coast-down variants on sedan seeds 101-103 (none adopted); a comparison is a
# choice, so they are development seeds from now on, and the sedan reports on fresh seeds
DEV["sedan"] = _DEV + (101, 102, 103)
REPORT["sedan"] = (201, 202, 203)
DEFAULT_DRIVE: tuple[str, int] = ("sedan", 7)  # the embedded default drive: development by history


def role(scenario: str, seed: int) -> str:
    """'dev', 'report' or 'unassigned' for one simulated drive."""
    if seed in DEV[scenario]:
        return "dev"
    if seed in REPORT[scenario]:
        return "report"
    return "unassigned"


def check() -> None:
    """The two sets are disjoint per scenario, and the default drive is a development drive."""
    for scenario in SCENARIOS:
        common = set(DEV[scenario]) & set(REPORT[scenario])
        if common:
            raise ValueError(f"{scenario}: seeds {sorted(common)} are both DEV and REPORT")
    if role(*DEFAULT_DRIVE) != "dev":
        raise ValueError("the embedded default drive must be a DEV drive: defaults were chosen on it")


check()


def _ranges(seeds: tuple[int, ...]) -> str:
    """`0-23, 101-103` for a sorted set of seeds."""
    out, start = [], None
    for i, s in enumerate(sorted(seeds)):
        start = s if start is None else start
        nxt = sorted(seeds)[i + 1] if i + 1 < len(seeds) else None
        if nxt != s + 1:
            out.append(f"{start}-{s}" if s != start else str(s))
            start = None
    return ", ".join(out)


def main() -> int:
    for scenario in SCENARIOS:
        print(f"{scenario}: DEV {_ranges(DEV[scenario])}, REPORT {_ranges(REPORT[scenario])}")
    print(f"default drive: {DEFAULT_DRIVE[0]} seed {DEFAULT_DRIVE[1]} ({role(*DEFAULT_DRIVE)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
