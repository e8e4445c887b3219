"""The black-box baseline as the run keeps it: the same MLP on windows of the raw signals, like the vehicle.

Trained over the feature matrix Z (`training/baselines.py`, one input `z`), it is rebuilt here on the feature
streams themselves (`channels.residual_features`, as `features.FeatureMap` declares them), with the first layer
split per feature group (`features.split_first_layer`): the same function of the same windows, so `evaluate`,
`predict`, the free run and the torch / ONNX exports take the inputs the vehicle takes. Output `a_bb`.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from phvehicle.models import channels as ch
from phvehicle.models import nnadapter
from phvehicle.models.features import feature_context, split_first_layer
from phvehicle.models.nnadapter import nn
from phvehicle.models.spec import ModelSpec
from phvehicle.models.vehicle import VehicleModel

OUTPUT = "a_bb"
PREFIX = "bb"


@nnadapter.quietly
def blackbox_inference(spec: ModelSpec, scales: Mapping[str, float], values: Mapping[str, np.ndarray],
                       layout: Mapping[str, int], *, workspace: str | None = None) -> VehicleModel:
    """a_bb = MLP(z_k) on raw windows; `values` are the trained parameters over z (`bb_W1_z` stacked)."""
    nn.clearNames()
    feats = ch.residual_features(feature_context(spec, scales))
    if {f: feat.rows for f, feat in feats.items()} != dict(layout):
        raise ValueError(f"black box: the spec's feature groups {list(feats)} do not match the trained layout {dict(layout)}")
    init = {k: np.asarray(v, dtype=np.float64).tolist() for k, v in split_first_layer(values, layout, PREFIX).items()}
    out, params = ch.mlp(feats, spec.residual.hidden, PREFIX, np.random.default_rng(0), zero_last=False,
                         owner="blackbox", init=init)
    m = nn.Modely(visualizer=None, seed=0, workspace=workspace)
    m.addModel("blackbox", [nn.Output(OUTPUT, out)])
    m.neuralizeModel(spec.vehicle.sample_time_s)
    channel = ch.Channel("blackbox", out, params, tuple(dict.fromkeys(f.source for f in feats.values())))
    return VehicleModel(spec, dict(scales), m, {"blackbox": channel}, nnadapter.input_windows(m), with_losses=False)
