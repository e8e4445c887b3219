"""One row per vehicle for fleet.csv / fleet.parquet, read off the run's metrics.json."""

from __future__ import annotations

from typing import Any

import numpy as np

DIAGNOSTICS = ("dissipativity_violations", "power_identity_rms_error_W", "residual_power_rms_W",
               "storage_rate_vs_port_power_corr", "max_clamp")


def vehicle_row(name: str, trips: list[dict[str, Any]], metrics: dict[str, Any]) -> dict[str, Any]:
    """vehicle, trips, km, status, A, C, per-gear static gains, RMSEs, diagnostics, uncertainties."""
    p, r, d = metrics["parameters"], metrics["rmse_val"], metrics["diagnostics"]
    scales = p["normalisation"]
    row: dict[str, Any] = {
        "vehicle": name, "trips": len(trips), "km": metrics["data"]["distance_km"], "status": "ok", "error": "",
        "mass_kg": metrics["data"]["mass_kg"],
        "A_N": p.get("road_load_A_N"), "C_N_per_mps2": p.get("road_load_C_N_per_mps2"),
        "B_N_per_mps": p.get("road_load_B_N_per_mps"),
    }
    drive = p.get("drive_kernels", {})
    for gear, kernel in drive.items():
        # static gain of the gear's FIR in (m/s^2) per command unit: taps sum / trq_scale
        row[f"drive_gain_g{gear}"] = float(np.sum(kernel)) / scales["trq_scale"]
    for gear, kernel in (p.get("regen_kernels") or {}).items():  # on a negative command: sum w_d + sum w_r
        row[f"regen_gain_g{gear}"] = float(np.sum(drive[gear]) + np.sum(kernel)) / scales["trq_scale"]
    if p.get("engine_inertia"):  # eq. (29b), a vehicle whose log has the engine speed
        row["engine_inertia_share_g1"] = p["engine_inertia"]["share_g1"]
        row["engine_inertia_J_e_kgm2"] = p["engine_inertia"]["J_e_kgm2_if_rpm_in_rev_per_min"]
    row.update({"rmse_proposed": r.get("proposed"), "rmse_structured_fir": r.get("structured_fir"),
                "rmse_blackbox": r.get("blackbox")})
    row["b_star"] = metrics["bias"]["b_star"]
    row["selected_epoch"] = metrics["selected_epoch"]
    for key in DIAGNOSTICS:
        row[key] = d.get(key)
    row["free_run_vel_rmse_10s_mps"] = metrics["free_run"].get("vel_rmse_horizon_mps")
    s1 = metrics.get("stage1") or {}
    row["stage1_condition_number"] = s1.get("condition_number")
    row["unidentified_gears"] = " ".join(str(g) for g in s1.get("unidentified_gears", []))
    row.update(_uncertainties(metrics))
    payload = [t["payload_kg"] for t in trips if t.get("payload_kg") is not None and np.isfinite(t["payload_kg"])]
    row["payload_spread_kg"] = float(np.std(payload)) if len(payload) > 1 else None
    for key in ("A_N_true", "C_N_per_mps2_true"):  # simulated trips: the truth, averaged over the vehicle's trips
        known = [t[key] for t in trips if t.get(key) is not None]
        if known:
            row[key] = float(np.mean(known))
    row["warnings"] = len(metrics.get("warnings", []))
    row["first_warning"] = (metrics.get("warnings") or [""])[0]
    row["fit_seconds"] = metrics["timings_s"]["total"]
    return row


def _uncertainties(metrics: dict[str, Any]) -> dict[str, Any]:
    """`<name>_se`, `<name>_lo`, `<name>_hi` of every 95 % interval of metrics.json's "uncertainty"
    block (docs/uncertainty.md), `<name>_between_*` of its between-trip intervals, and the names flagged
    "not identified"; nothing where the run has none."""
    block = metrics.get("uncertainty") or {}
    out: dict[str, Any] = {}
    for name, iv in (block.get("intervals") or {}).items():
        if name.startswith("b_star["):  # per trip: in trips.csv
            continue
        out.update({f"{name}_se": iv.get("se"), f"{name}_lo": iv.get("lo"), f"{name}_hi": iv.get("hi")})
    for name, iv in (block.get("between_trips") or {}).items():  # 10 or more training trips: whole trips resampled
        out.update({f"{name}_between_se": iv.get("se"), f"{name}_between_lo": iv.get("lo"),
                    f"{name}_between_hi": iv.get("hi")})
    flagged = set(block.get("not_identified") or {})
    if "intervals" in block or flagged:
        out["not_identified"] = " ".join(sorted(flagged))
    return out


def error_row(name: str, trips: int, reason: str, status: str = "error") -> dict[str, Any]:
    return {"vehicle": name, "trips": trips, "km": None, "status": status, "error": reason}
