"""The fleet's figures: road load against the typical coast-down ranges, payload per trip."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from phvehicle.atomic import atomic_open  # noqa: E402
from phvehicle.report.markdown import COASTDOWN_A, COASTDOWN_C  # noqa: E402

DPI = 110


def _save(fig: Any, path: Path) -> Path:
    try:
        with atomic_open(path, "wb") as fh:
            fig.savefig(fh, format="png", dpi=DPI, metadata={"Software": None})
    finally:
        plt.close(fig)
    return path


def road_load_figure(rows: list[dict[str, Any]], outliers: dict[str, list[str]], path: Path) -> Path | None:
    ok = [r for r in rows if r.get("status") == "ok" and r.get("A_N") is not None and r.get("C_N_per_mps2") is not None]
    if not ok:
        return None
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    ax.add_patch(plt.Rectangle((COASTDOWN_A[0], COASTDOWN_C[0]), COASTDOWN_A[1] - COASTDOWN_A[0],
                               COASTDOWN_C[1] - COASTDOWN_C[0], color="tab:green", alpha=0.15,
                               label="typical coast-down range (compact car)"))
    for r in ok:
        flagged = bool(outliers.get(r["vehicle"]))
        ax.plot(r["A_N"], r["C_N_per_mps2"], "o", color="tab:red" if flagged else "tab:blue", ms=7)
        ax.annotate(r["vehicle"], (r["A_N"], r["C_N_per_mps2"]), textcoords="offset points", xytext=(5, 4), fontsize=8)
    A = [r["A_N"] for r in ok] + list(COASTDOWN_A)
    C = [r["C_N_per_mps2"] for r in ok] + list(COASTDOWN_C)
    ax.set_xlim(min(0.0, min(A)), max(A) * 1.15 + 1)
    ax.set_ylim(min(0.0, min(C)), max(C) * 1.15 + 0.01)
    ax.plot([], [], "o", color="tab:red", label="flagged (see the outlier table)")
    ax.set_xlabel("A [N]")
    ax.set_ylabel("C [N/(m/s)$^2$]")
    ax.set_title("Road load F = A + C v$^2$ per vehicle")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def payload_figure(trips: list[dict[str, Any]], path: Path) -> Path | None:
    pts = [t for t in trips if t.get("payload_kg") is not None and np.isfinite(t["payload_kg"])]
    if not pts:
        return None
    fig, ax = plt.subplots(figsize=(max(6.4, 0.35 * len(pts) + 2), 4.2))
    vehicles = list(dict.fromkeys(t["vehicle"] for t in pts))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    x = np.arange(len(pts))
    for i, t in enumerate(pts):
        c = colours[vehicles.index(t["vehicle"]) % len(colours)]
        ax.errorbar(i, t["payload_kg"], yerr=t.get("payload_sd_kg") or 0.0, fmt="s" if t.get("reference") else "o",
                    color=c, capsize=3)
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xticks(x, [f"{t['vehicle']}\n{Path(t['file']).stem}" for t in pts], rotation=60, fontsize=7, ha="right")
    ax.set_ylabel("payload $\\Delta m$ [kg] (± 1 sd)")
    ax.set_title("Payload per trip from the drive gain (squares: reference trips)")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return _save(fig, path)
