"""The arrays the figures draw, gathered once from a fitted run (validation segment unless noted)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class PlotData:
    """Everything `figures.make_figures` needs; arrays are per validation sample unless noted.

    - `t` [s], `v` [m/s]: time and measured speed at the validation window ends (contiguous run).
    - `a_meas`: corrected measured acceleration a_bar [m/s^2]; `a_hat`: proposed model; `a_fir`:
      structured FIR baseline; `a_bb`: black-box baseline (or None).
    - `forces`: channel forces [N] keyed by channel kind (`models.registry`: grade, drive, road, brake,
      residual, ...), as the channel streams give them (magnitudes of road and brake; the figure applies
      each kind's sign in eq. 18).
    - `K`, `U`, `H`: measured storage [J] (U and H are None without an altitude profile).
    - `kernels`: gear -> driveline FIR kernel (n_h,), index 0 = oldest tap; `brake_kernel` (n_h,) or None.
      Kernels are in acceleration units per unit normalised command [m/s^2].
    - `history`: stage -> {"train": [...], "monitor": [...]} normalised losses per epoch
      (stages "select", "final", "blackbox"); `selected_epoch`.
    - `v_int_hat`, `v_int_meas`: speed from integrating predicted and measured acceleration from the
      measured initial speed [m/s]; `v_free`: closed-loop free-run speed (or None).
    - `noise_std`: accelerometer noise std [m/s^2] when known (the simulator's truth), else None;
      `dt` [s]; `mass` [kg]; `min_speed` [m/s], the run's `min_speed_mps` (moving samples).
    """

    t: np.ndarray
    v: np.ndarray
    a_meas: np.ndarray
    a_hat: np.ndarray
    a_fir: np.ndarray
    a_bb: np.ndarray | None
    forces: dict[str, np.ndarray]
    K: np.ndarray
    U: np.ndarray | None
    H: np.ndarray | None
    kernels: dict[int, np.ndarray]
    brake_kernel: np.ndarray | None
    history: dict[str, dict[str, list[float]]]
    selected_epoch: int
    v_int_hat: np.ndarray
    v_int_meas: np.ndarray
    v_free: np.ndarray | None
    noise_std: float | None
    dt: float = 0.05
    mass: float = 1500.0
    min_speed: float = 1.0  # m/s: the protocol's moving samples (RMSE labels, transient window)
    fit_end_km: float | None = None  # the run's split distances (training-curve titles)
    train_end_km: float | None = None
    extra: dict[str, object] = field(default_factory=dict)
