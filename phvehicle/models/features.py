"""The residual's causal features z_k of eq. (43)-(44), evaluated once by an nnodely graph.

z_k depends on the data and the normalisation constants only, not on any parameter, so stage 2
and the black-box baseline evaluate it once per window and train over the matrix Z [N, D]. The
graph below declares the very feature streams the residual channel reads (`channels.residual_features`),
so Z holds exactly the float32 values the full vehicle graph computes. Columns follow the feature
groups in spec order (`FeatureMap.layout`), each window oldest sample first, as the groups' Fir rows.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from phvehicle.datasets.windows import make_windows
from phvehicle.models import channels as ch
from phvehicle.models import nnadapter
from phvehicle.models.nnadapter import nn
from phvehicle.models.spec import ModelSpec

FEATURE_INPUT = "z"  # the input that carries z_k in the graphs trained over Z


def feature_context(spec: ModelSpec, scales: Mapping[str, float]) -> ch.GraphInputs:
    """Graph inputs and normalisation constants for the residual's features only."""
    scale = {k: nn.Constant(k, values=[float(v)]) for k, v in scales.items()}
    profile = spec.grade.mode == "profile"
    uses = set(spec.residual.features)
    return ch.GraphInputs(
        spec=spec, vel=nn.Input("vel"),
        drive=nn.Input(spec.drive.input) if uses & {"drive_history", "drive_increments"} else None,
        gear=nn.Input("gear") if "gear_onehot" in uses else None,
        brake=nn.Input(spec.brake.input) if "brake_history" in uses else None,
        grade=nn.Input("grade") if profile and "altitude" in uses else None,
        alt=nn.Input("alt", dimensions=ch.N_ALT_WINDOW) if not profile and "altitude" in uses else None,
        scale=scale, init={},
    )


def feature_input(dim: int) -> dict[str, ch.Feature]:
    """z_k as one feature group read from the input `z` (graphs trained over Z)."""
    return {FEATURE_INPUT: ch.Feature(nn.Input(FEATURE_INPUT, dimensions=dim).last(), dim, False, FEATURE_INPUT)}


class FeatureMap:
    """The nnodely graph whose outputs are the feature groups of z_k."""

    @nnadapter.quietly
    def __init__(self, spec: ModelSpec, scales: Mapping[str, float]) -> None:
        nn.clearNames()
        feats = ch.residual_features(feature_context(spec, scales))
        self.layout: dict[str, int] = {f: feat.rows for f, feat in feats.items()}
        self.modely: Any = nn.Modely(visualizer=None, seed=0)
        self.modely.addModel("features", [nn.Output(f"z_{f}", feat.stream) for f, feat in feats.items()])
        self.modely.neuralizeModel(spec.vehicle.sample_time_s)
        self.windows = nnadapter.input_windows(self.modely)

    @property
    def dim(self) -> int:
        return sum(self.layout.values())

    def __call__(self, series: Mapping[str, np.ndarray], ends: np.ndarray, batch: int = 16384) -> np.ndarray:
        """Z [len(ends), D] (float32) for the windows ending at `ends`."""
        import torch

        out = np.zeros((len(ends), self.dim), dtype=np.float32)
        nnadapter.torch_module(self.modely).eval()
        with torch.no_grad():
            for lo in range(0, len(ends), batch):
                chunk = ends[lo:lo + batch]
                w = make_windows(series, self.windows, chunk)
                y = nnadapter.forward(self.modely, {k: torch.tensor(v, dtype=torch.float32) for k, v in w.items()})
                out[lo:lo + len(chunk)] = np.concatenate(
                    [y[f"z_{f}"].reshape(len(chunk), -1).numpy() for f in self.layout], axis=1)
        return out


def stack_first_layer(values: Mapping[str, np.ndarray], layout: Mapping[str, int], prefix: str) -> dict[str, np.ndarray]:
    """Per-group first-layer weights `{prefix}_W1_{group}` stacked into one `{prefix}_W1_z` over z."""
    out = {k: v for k, v in values.items() if not k.startswith(f"{prefix}_W1_")}
    out[f"{prefix}_W1_{FEATURE_INPUT}"] = np.concatenate([np.asarray(values[f"{prefix}_W1_{f}"]) for f in layout], axis=0)
    return out


def split_first_layer(values: Mapping[str, np.ndarray], layout: Mapping[str, int], prefix: str) -> dict[str, np.ndarray]:
    """The inverse of `stack_first_layer`."""
    key = f"{prefix}_W1_{FEATURE_INPUT}"
    out = {k: v for k, v in values.items() if k != key}
    lo = 0
    for f, rows in layout.items():
        out[f"{prefix}_W1_{f}"] = np.asarray(values[key])[lo:lo + rows].copy()
        lo += rows
    return out
