"""fleet.md: the fleet table, outliers with reasons, payload per trip, figures."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def _f(x: Any, fmt: str) -> str:
    return "n/a" if x is None or x != x else format(x, fmt)


def _iv(row: dict[str, Any], key: str, interval: str, fmt: str) -> str:
    """The value with its 95 % interval where the run has one."""
    lo, hi = row.get(f"{interval}_lo"), row.get(f"{interval}_hi")
    text = _f(row.get(key), fmt)
    return text if lo is None or hi is None else f"{text} [{format(lo, fmt)}, {format(hi, fmt)}]"


def render_fleet(rows: list[dict[str, Any]], trips: list[dict[str, Any]], outliers: dict[str, list[str]],
                 figures: dict[str, str], info: dict[str, Any]) -> str:
    ok = sum(r["status"] == "ok" for r in rows)
    truth = any(r.get("A_N_true") is not None for r in rows)  # simulated vehicles: the truth beside the estimate
    lines = [f"# Fleet: {len(rows)} vehicles, {ok} identified", "",
             f"Input `{info['source']}`; engine {info['engine']}; {info['seconds']:.0f} s wall. "
             "Each vehicle's run folder is `vehicles/<vehicle>/` (the same as `phvehicle fit` writes); "
             "columns are explained in docs/fleet.md.", "",
             "| vehicle | trips | km | status | A [N] (95 % interval) |" + (" A true [N] |" if truth else "")
             + " C [N/(m/s)^2] |" + (" C true |" if truth else "") + " RMSE proposed | structured FIR | black box |",
             "|---|---|---|---|---|" + ("---|" if truth else "") + "---|" + ("---|" if truth else "") + "---|---|---|"]
    for r in rows:
        if r["status"] != "ok":
            lines.append(f"| {r['vehicle']} | {r['trips']} | | **{r['status']}**: {r['error']} | | | | | |"
                         + (" | |" if truth else ""))
            continue
        lines.append(f"| {r['vehicle']} | {r['trips']} | {r['km']:.1f} | ok | {_iv(r, 'A_N', 'road_load_A_N', '.0f')} | "
                     + (f"{_f(r.get('A_N_true'), '.0f')} | " if truth else "")
                     + f"{_iv(r, 'C_N_per_mps2', 'road_load_C_N_per_mps2', '.3f')} | "
                     + (f"{_f(r.get('C_N_per_mps2_true'), '.3f')} | " if truth else "")
                     + f"{_f(r.get('rmse_proposed'), '.4f')} | "
                     f"{_f(r.get('rmse_structured_fir'), '.4f')} | {_f(r.get('rmse_blackbox'), '.4f')} |")
    if "road_load" in figures:
        lines += ["", "## Road load against the typical coast-down ranges", "",
                  f"![road load]({figures['road_load']})"]
    lines += ["", "## Outliers", ""]
    flagged = {v: rs for v, rs in outliers.items() if rs}
    if flagged:
        lines += ["| vehicle | reason |", "|---|---|"]
        lines += [f"| {v} | {reason} |" for v, rs in flagged.items() for reason in rs]
    else:
        lines.append("No vehicle stands out (road load within 30 % of the fleet median and within the typical "
                     "ranges, RMSE below 1.5x the median)." if ok >= 3 else
                     "Fewer than 3 identified vehicles: only the typical ranges are checked, and no vehicle is outside them.")
    lines += ["", "## Payload per trip", ""]
    if "payload" in figures:
        lines += [f"![payload]({figures['payload']})", ""]
    if trips:
        refs = sorted({t["payload_reference"] for t in trips if t.get("payload_reference")})
        known = any(t.get("payload_kg_true") is not None for t in trips)
        lines += [f"Reference: {'; '.join(refs)}.", "",
                  "| vehicle | trip | km | b* [m/s^2] | payload [kg] (95 % interval) |" + (" payload true [kg] |" if known else "")
                  + " RMSE val | outside training range |",
                  "|---|---|---|---|---|" + ("---|" if known else "") + "---|---|"]
        for t in trips:
            name = Path(t["file"]).name if Path(t["file"]).name != "drive.csv" else "/".join(Path(t["file"]).parts[-2:])
            lines.append(f"| {t['vehicle']} | {name}{' (ref)' if t.get('reference') else ''} | "
                         f"{t['km']:.1f} | {_f(t.get('b_star'), '.4f')} | {_f(t.get('payload_kg'), '.0f')} "
                         f"[{_f(t.get('payload_lo_kg'), '.0f')}, {_f(t.get('payload_hi_kg'), '.0f')}] | "
                         + (f"{_f(t.get('payload_kg_true'), '.0f')} | " if known else "")
                         + f"{_f(t.get('rmse_val'), '.4f')} | "
                         f"{_f(t.get('outside_training_range'), '.1%')} |")
    return "\n".join(lines) + "\n"
