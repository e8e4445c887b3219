"""A trip's declared total mass m [kg]: a constant `mass` column of a log (`--columns mass=...`) or a
manifest's `trip_mass_kg` (docs/data.md, "Declared mass per trip").

The balance of eq. (18) then runs at the trip's mass (docs/equations.md, "A declared trip mass"). A declared
mass is one positive number per trip, so it is checked where it enters: positive and finite, constant within
the file, and declared for every trip of a drive or for none.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .schema import DataError

MASS = "mass"  # the canonical column, and the graph input read by the balance
MAX_TRIP_MASS_KG = 1e6  # as [vehicle] mass_kg's limit (spec.MAX_MASS_KG)


def check_mass_column(values: dict[str, np.ndarray], rows) -> float | None:
    """The file's one declared mass, or None without a `mass` column; DataError naming the rows when a value
    is not a positive mass or when the mass changes within the file (a trip has one mass)."""
    if MASS not in values or values[MASS].size == 0:
        return None
    m = values[MASS]
    bad = ~(m > 0) | (m > MAX_TRIP_MASS_KG)
    if bad.any():
        raise DataError(f"{rows.source}: column '{MASS}': {float(m[bad][0]):.6g} is not a mass in "
                        f"(0, {MAX_TRIP_MASS_KG:g}] kg in {rows.lines(bad)}; a declared trip mass is the total mass in kg")
    changed = m != m[0]
    if changed.any():
        raise DataError(f"{rows.source}: column '{MASS}': the declared mass changes within the trip "
                        f"({float(m[0]):.6g} kg, then {float(m[changed][0]):.6g} kg in {rows.lines(changed)}); "
                        "a trip has one mass: split the file where the load changes")
    return float(m[0])


def check_declared_everywhere(sources: Sequence[str], declared: Sequence[bool]) -> None:
    """A mass declared for some trips and not for others: DataError naming one of each."""
    if any(declared) and not all(declared):
        with_m = next(s for s, d in zip(sources, declared) if d)
        without = [s for s, d in zip(sources, declared) if not d]
        more = f" (+{len(without) - 1} more)" if len(without) > 1 else ""
        raise DataError(f"{without[0]}{more}: column '{MASS}': no declared trip mass, but {with_m} declares one; "
                        "declare the mass of every trip or of none")


def mass_ratio(nominal_kg: float, mass: np.ndarray) -> np.ndarray:
    """r = M / m per sample: the factor on the mass-independent forces in acceleration units (eq. 18 at m)."""
    return float(nominal_kg) / np.asarray(mass, dtype=np.float64)
