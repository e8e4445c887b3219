"""phvehicle: port-Hamiltonian-inspired identification of longitudinal vehicle dynamics.

    from phvehicle import VehicleModel, load_drive
    model = VehicleModel(mass_kg=1500).fit(load_drive("trip.csv"))

The public names load on first use, so `import phvehicle` stays cheap (docs/api.md).
"""

from typing import Any

__version__ = "0.2.0"

_PUBLIC = {
    "VehicleModel": ("phvehicle.api", "VehicleModel"),
    "NotFittedError": ("phvehicle.api", "NotFittedError"),
    "load_drive": ("phvehicle.datasets.io", "load_drive"),
    "inspect_drive": ("phvehicle.api", "inspect_drive"),
    "simulate": ("phvehicle.datasets.simulator", "simulate"),
    "DataError": ("phvehicle.datasets.schema", "DataError"),
    "SpecError": ("phvehicle.models.spec", "SpecError"),
    "PRESETS": ("phvehicle.training.presets", "PRESETS"),
}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str) -> Any:
    if name not in _PUBLIC:
        raise AttributeError(f"module 'phvehicle' has no attribute {name!r}")
    import importlib

    module, attr = _PUBLIC[name]
    return getattr(importlib.import_module(module), attr)
