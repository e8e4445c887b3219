"""Figure: identified A and C with their 95 % intervals against the typical coast-down ranges (issue 13).

One point per vehicle, so a fleet passes a list. The shaded box is the passenger-car range of
`COASTDOWN_A` / `COASTDOWN_C` (sources in docs/uncertainty.md); the simulator's truth, when known,
is drawn as a cross.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import matplotlib.style
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from phvehicle.report.figures import _RC, _figure, _save
from phvehicle.report.markdown import COASTDOWN_A, COASTDOWN_C


@dataclass(frozen=True)
class RoadLoadPoint:
    """One vehicle's A [N] and C [N/(m/s)^2] with 95 % interval ends, and the truth when known."""

    label: str
    A: float
    A_lo: float
    A_hi: float
    C: float
    C_lo: float
    C_hi: float
    A_true: float | None = None
    C_true: float | None = None
    flagged: bool = False


def point_from_metrics(label: str, metrics: Mapping[str, Any]) -> RoadLoadPoint | None:
    """The point of one run's metrics.json (None without road-load intervals)."""
    iv = ((metrics.get("uncertainty") or {}).get("intervals") or {})
    a, c = iv.get("road_load_A_N"), iv.get("road_load_C_N_per_mps2")
    if not (a and c):
        return None
    truth = metrics.get("truth") or {}
    a_err, c_err = truth.get("road_load_A_rel_error"), truth.get("road_load_C_rel_error")
    flagged = bool({"road_load_A_N", "road_load_C_N_per_mps2"} & set(metrics["uncertainty"].get("not_identified") or {}))
    def true_value(value: float, err: float | None) -> float | None:  # a value at its bound 0 hides the truth
        return value / (1.0 + err) if err is not None and 1.0 + err != 0.0 else None

    return RoadLoadPoint(label, a["value"], a["lo"], a["hi"], c["value"], c["lo"], c["hi"],
                         true_value(a["value"], a_err), true_value(c["value"], c_err), flagged)


def fig_road_load(points: Sequence[RoadLoadPoint]) -> Figure:
    """A (x) against C (y), each with its 95 % interval, over the coast-down box."""
    fig = _figure(5.2, 4.0, left=0.8, bottom=0.55)
    ax = fig.add_subplot(1, 1, 1)
    ax.add_patch(Rectangle((COASTDOWN_A[0], COASTDOWN_C[0]), COASTDOWN_A[1] - COASTDOWN_A[0],
                                              COASTDOWN_C[1] - COASTDOWN_C[0], fc="0.9", ec="0.6",
                                              label="typical passenger car (coast-down)"))
    for i, p in enumerate(points):
        colour = "tab:orange" if p.flagged else "tab:red"
        # a percentile interval need not contain the estimate (a skewed bootstrap on a short drive):
        # the bars are drawn from end to end, not as +- errors around the point
        ax.plot([p.A_lo, p.A_hi], [p.C, p.C], "-", color=colour, lw=1)
        ax.plot([p.A, p.A], [p.C_lo, p.C_hi], "-", color=colour, lw=1)
        ax.plot([p.A], [p.C], "o", ms=4, color=colour,
                label=("identified, 95 % interval" if not p.flagged else "not identified") if i == 0 or
                p.flagged != points[0].flagged else None)
        if p.A_true is not None and p.C_true is not None:
            ax.plot([p.A_true], [p.C_true], "x", color="black", ms=6, label="truth" if i == 0 else None)
        if len(points) > 1:
            ax.annotate(p.label, (p.A, p.C), xytext=(4, 4), textcoords="offset points", fontsize=7)
    ax.set_xlabel("A [N]")
    ax.set_ylabel(r"C [N/(m/s)$^2$]")
    ax.set_title("Road load with 95 % block-bootstrap intervals")
    xs = [x for p in points for x in (p.A_lo, p.A_hi)] + list(COASTDOWN_A)
    ys = [y for p in points for y in (p.C_lo, p.C_hi)] + list(COASTDOWN_C)
    pad_x, pad_y = 0.08 * (max(xs) - min(xs)), 0.08 * (max(ys) - min(ys))
    ax.set_xlim(min(xs) - pad_x, max(xs) + pad_x)
    ax.set_ylim(min(ys) - pad_y, max(ys) + pad_y)
    ax.legend(loc="best")
    return fig


def write_road_load(points: Sequence[RoadLoadPoint], path: Path) -> Path:
    """Draw `points` (one per vehicle) and write the PNG atomically."""
    if not points:
        raise ValueError("no vehicle with road-load intervals to plot")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with matplotlib.style.context("default"), matplotlib.rc_context(_RC):
        return _save(fig_road_load(points), path)
