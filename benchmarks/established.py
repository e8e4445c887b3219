"""The established nnodely structure for longitudinal vehicle dynamics, trained the way its public
example does it (tonegas/nnodely-applications, vehicle/model_longit_vehicle_dynamics), on the same
data, targets and windows as `phvehicle fit`.

The example's graph, on nnodely 1.5.4 (its older keyword names updated):

    a = Linear(b=True)(v^2)                                           air drag (+ bias)
      - Relu(Fir(init_negexp)(brk.sw(25)))                            brake
      + Linear(W_init=0, dropout=0.1, W='gravity')(altitude)          grade
      + LocalModel(Fir(init_negexp))(trq.sw(25), Fuzzify(gear, Rectangular))   per-gear engine

loss RMSE(acc, a); Adam, 150 epochs, batch 128, lr 3e-5, weight decay 1e-5 (0.1 on 'gravity');
samples with v < 1 m/s filtered from training; seed 2.

Adaptations, each the closest equivalent on this data:
- altitude: the example feeds the benchmark's 21-sample local altitude window; the generic default
  drive has absolute altitude only, so the grade Linear reads the reconstructed profile slope
  h'(s) of `phvehicle.datasets.preprocessing` (the same signal our grade channel uses).
- gear: the example's Fuzzify(6, range=[2, 7]) covers its data's gear codes; here the centers are
  neutral plus the spec's gears, [0, 1..6] (Rectangular, an exact one-hot), as in our model.
- data: the inputs are the raw signals of `Prepared.series()` and the target the bias-corrected
  a_bar, loaded per contiguous run of our protocol's moving training windows (0-36 km), so its
  windows are exactly ours; the v >= 1 m/s filter is that of `protocol_ends`.
- model selection: the example selects the epoch with the best validation loss (select_best_model
  on its validation set). That uses the evaluation data for selection, so the headline number here
  is the final (150th) epoch; the best-validation epoch is reported alongside, marked optimistic.
"""

from __future__ import annotations

from typing import Any

import numpy as np

N_H = 25
EPOCHS, BATCH, LR, WEIGHT_DECAY, GRAVITY_DECAY, SEED = 150, 128, 3e-5, 1e-5, 0.1, 2


def build(centers: list[int]) -> Any:
    """Declare and neuralize the example's graph; returns the Modely."""
    from phvehicle.models.nnadapter import nn

    nn.clearNames()
    negexp = {"size_index": 0, "first_value": 0.002, "lambda": 3}
    vel, brk, gear, trq = nn.Input("vel"), nn.Input("brk"), nn.Input("gear"), nn.Input("trq")
    grade, acc = nn.Input("grade"), nn.Input("acc")
    air_drag = nn.Linear(b=True)(vel.last() ** 2)
    braking = -nn.Relu(nn.Fir(W_init=nn.init_negexp, W_init_params=negexp)(brk.sw(N_H)))
    gravity = nn.Linear(W_init=nn.init_constant, W_init_params={"value": 0}, dropout=0.1, W="gravity")(grade.last())
    fuzzy_gear = nn.Fuzzify(centers=list(centers), functions="Rectangular")(gear.last())
    local = nn.LocalModel(input_function=lambda: nn.Fir(W_init=nn.init_negexp, W_init_params=negexp))
    engine = local(trq.sw(N_H), fuzzy_gear)
    out = nn.Output("acc_hat", air_drag + braking + gravity + engine)
    m = nn.Modely(visualizer=None, seed=SEED)
    m.addModel("acc", [out])
    m.addMinimize("acc_error", acc.last(), out, loss_function="rmse")
    m.neuralizeModel(0.05)
    return m


def predict(m: Any, series: dict[str, np.ndarray], ends: np.ndarray) -> np.ndarray:
    """acc_hat at the window ends (eval mode: no dropout), batched through the torch module."""
    import torch

    from phvehicle.datasets.windows import make_windows
    from phvehicle.models import nnadapter

    sizes = nnadapter.input_windows(m)
    nnadapter.torch_module(m).eval()
    out = []
    with torch.no_grad():
        for lo in range(0, len(ends), 16384):
            w = make_windows(series, sizes, ends[lo:lo + 16384])
            x = {k: torch.tensor(v, dtype=torch.float32) for k, v in w.items()}
            out.append(nnadapter.forward(m, x)["acc_hat"].reshape(-1).double().numpy())
    return np.concatenate(out) if out else np.zeros(0)
