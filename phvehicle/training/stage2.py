"""Stage 2: the bounded residual trained with nnodely's loop while the backbone is frozen (eq. 43-46).

L_res = mean(((a_FIR + Delta a_res - a_bar) / s_a)^2) + lambda_Delta mean((Delta a_res / s_a)^2)
        + lambda_res ||theta_res||^2,
with Adam (lr 2e-4, coupled weight decay lambda_res = 1e-5), batch 4096, gradient-norm clipping at 5
and seed 7 (section 4). The backbone is frozen, so it is evaluated once per window (float32, as the full graph computes it)
and training runs on the graph of `models.frozen` over z_k and a_FIR; the trained values are those
of the full vehicle graph's residual (tests/test_training.py checks the two graphs agree).
lambda_res is passed, as the paper states it, as Adam's weight-decay coefficient (coupled L2), which is
the gradient of (lambda_res / 2) ||theta_res||^2.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from phvehicle.models.evaluate import graph_windows, run_graph
from phvehicle.models.features import FEATURE_INPUT, split_first_layer, stack_first_layer
from phvehicle.models.channels import balance_factors_at
from phvehicle.models.frozen import BACKBONE_INPUT, INVERSE_MASS_INPUT, build_frozen
from phvehicle.models.projected import ProjectedAdam
from phvehicle.models.vehicle import TARGET, VehicleModel
from phvehicle.training.config import TrainConfig
from phvehicle.training.nnfit import History, Progress, load_table, train


@dataclass
class ResidualSet:
    """One protocol set as stage 2 reads it, per window: z_k, the frozen a_FIR, the target a_bar and, with a
    mass factor, 1 / gamma_m(G_k) (eq. 18)."""

    z: np.ndarray
    a_fir: np.ndarray
    target: np.ndarray
    inverse_mass_factor: np.ndarray | None = None

    def columns(self) -> dict[str, np.ndarray]:
        out = {FEATURE_INPUT: self.z, BACKBONE_INPUT: self.a_fir, TARGET: self.target}
        if self.inverse_mass_factor is not None:
            out[INVERSE_MASS_INPUT] = self.inverse_mass_factor
        return out


def residual_set(vm: VehicleModel, z: np.ndarray, series: Mapping[str, np.ndarray], ends: np.ndarray) -> ResidualSet:
    """The set at `ends`: `z` holds z_k at those ends; a_FIR comes from `vm`'s backbone."""
    a_fir = run_graph(vm, graph_windows(vm, series, ends))["a_fir"]
    r, inv = balance_factors_at(vm.spec, series, ends)
    factor = inv if r is None else (r if inv is None else r * inv)  # the residual is a force (at_trip_mass)
    return ResidualSet(z, a_fir, np.asarray(series[TARGET])[ends], factor)


def first_layer_layout(vm: VehicleModel) -> dict[str, int]:
    """Rows of z per feature group of the residual's first layer, in z order."""
    n = len("res_W1_")
    return {k[n:]: info.shape[0] for k, info in vm.params.items() if k.startswith("res_W1_")}


def train_residual(vm: VehicleModel, train_set: ResidualSet, val_set: ResidualSet | None, epochs: int,
                   cfg: TrainConfig, stage: str, progress: Progress | None = None,
                   until: Callable[[bool], int | None] | None = None) -> tuple[History, dict[str, np.ndarray]]:
    """Train `vm`'s residual (from its current values) for `epochs`, with patience when a monitor set
    is given; returns the history and the trained residual values (the full graph's names).

    With `until`, the number of epochs is learnt while training: `until(False)` returns None until it
    is known, then n <= `epochs` (`until(True)` waits for it). Every epoch's values are kept, training
    stops once n epochs are done, and the values and history after epoch n are returned: exactly
    those of a run of n epochs."""
    layout = first_layer_layout(vm)
    if sum(layout.values()) != train_set.z.shape[1]:
        raise ValueError(f"stage 2: z has {train_set.z.shape[1]} columns, the residual reads {sum(layout.values())}")
    start = stack_first_layer(residual_values(vm), layout, "res")
    tr = build_frozen(vm.spec, vm.scales, start, train_set.z.shape[1], cfg.seed)
    train_names = load_table(tr.modely, f"{stage}_train", train_set.columns())
    val_names = load_table(tr.modely, f"{stage}_monitor", val_set.columns()) if val_set is not None else None
    opt = ProjectedAdam(tr.params, clip_norm=cfg.clip_norm)
    snapshots: list[dict[str, np.ndarray]] = [tr.parameter_values()]  # [n] = the values after epoch n

    def after_epoch(done: int) -> bool:
        snapshots.append(tr.parameter_values())
        n = until(False)
        return n is not None and done >= n

    hist = train(
        tr.modely, models="residual", train_names=train_names, val_names=val_names, epochs=epochs,
        gains={"fit": 1.0, "pen": cfg.lambda_delta}, optimizer=opt, lr=cfg.lr,
        weight_decay=cfg.weight_decay, batch=cfg.batch, watch="fit", stage=stage,
        patience=cfg.patience if val_names else None, progress=progress,
        after_epoch=after_epoch if until is not None else None,
    )
    values = tr.parameter_values()
    if until is not None:
        n = until(True)
        if n > hist.epochs_run or n < 0:
            raise RuntimeError(f"stage 2 ({stage}): {n} epochs requested, {hist.epochs_run} trained")
        values = snapshots[n]
        hist = History({k: v[:n] for k, v in hist.train.items()}, {k: v[:n] for k, v in hist.monitor.items()}, n)
    return hist, split_first_layer(values, layout, "res")


def final_residual_job(vm_args: tuple, train_set: ResidualSet, epochs: int, cfg: TrainConfig, *, inbox: Any) -> tuple:
    """The final residual as a `parallel.ChildJob`, started before the epoch selection ends: it trains
    up to `epochs` and stops at the epoch count the parent posts as 'selected' (see `train_residual`)."""
    import time

    from phvehicle.models.vehicle import build_vehicle

    t0 = time.perf_counter()
    spec, scales, values, seed = vm_args
    vm = build_vehicle(spec, scales, values, seed=seed)
    hist, trained = train_residual(vm, train_set, None, epochs, cfg, "final", until=lambda block: inbox.wait("selected") if block else inbox.read("selected"))
    return hist, trained, time.perf_counter() - t0


def backbone_loss(data: ResidualSet, s_a: float) -> float:
    """The monitor value of 'fit' at epoch 0: the zero-initialised residual (eq. 45) is the backbone alone,
    so the loss is mean(((a_FIR - a_bar) / s_a)^2), in float32 as nnodely computes it."""
    e = (data.a_fir.astype(np.float32) - data.target.astype(np.float32)) / np.float32(s_a)
    return float(np.mean(e * e, dtype=np.float64))


def monitor_losses(history: History) -> list[float]:
    """The monitor loss of the acceleration term per epoch (the training loss when nothing was monitored)."""
    return history.monitor.get("fit") or history.train.get("fit")


def selected_loss(history: History, selected: int, epoch0: float) -> float:
    """The monitor loss at `selected` (`select_epoch`'s result; 0 = the backbone alone, `epoch0`)."""
    return epoch0 if selected == 0 else float(monitor_losses(history)[selected - 1])


def select_epoch(history: History, epoch0: float | None = None) -> int:
    """The epoch with the lowest monitor loss of the acceleration term (section 4), 1-based; with the
    backbone's own loss `epoch0` as a candidate, 0 when no epoch beats it: the residual is rejected."""
    val = monitor_losses(history)
    best = int(np.argmin(val))
    if epoch0 is not None and epoch0 <= val[best]:
        return 0
    return best + 1


def residual_values(vm: VehicleModel) -> dict[str, Any]:
    """The residual network's current parameter values."""
    return {n: v for n, v in vm.parameter_values().items() if vm.params[n].channel == "residual"}
