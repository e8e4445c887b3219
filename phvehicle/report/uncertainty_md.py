"""report.md section: bootstrap intervals, 'not identified' flags and the drive's excitation (issue 13)."""

from __future__ import annotations

from typing import Any, Mapping

NAMES = {
    "road_load_A_N": "road load A = M c0",
    "road_load_B_N_per_mps": "road load B = M c1 / v_scale",
    "road_load_C_N_per_mps2": "road load C = M c2 / v_scale^2",
    "c0": "c0", "c1": "c1", "c2": "c2",
    "brake_gain": "brake gain (sum of w_b)",
    "b_star": "target bias b* (eq. 35)",
}


def _name(key: str) -> str:
    if key.startswith("b_star["):
        return f"target bias b* of trip {key[7:-1]} (eq. 35)"
    if key.startswith("drive_gain_g"):
        return f"gear {key.removeprefix('drive_gain_g')} static drive gain (kernel sum)"
    return NAMES.get(key, key)


def uncertainty_section(m: Mapping[str, Any]) -> list[str]:
    """Markdown lines of the uncertainty section ([] when the run has no intervals)."""
    u = m.get("uncertainty") or {}
    if not u.get("intervals"):
        note = u.get("note")
        return ["", "## Uncertainty", "", note, ""] if note else []
    meth, flags = u["method"], u.get("not_identified") or {}
    lines = [
        "", "## Uncertainty (95 % block-bootstrap intervals)", "",
        f"{meth['replicates']} replicates of stage 1, resampling circular blocks of {meth['block_m'] / 1000:.2f} km "
        f"of road ({meth['cells']} cells of {meth['cell_m']:.0f} m), seed {meth['seed']}; b* re-estimated per replicate. "
        "Percentile intervals; SE = standard deviation over the replicates. "
        "The stage-2 residual has no interval: it is a bounded correction, not a physical parameter.",
        "", "| quantity | value | SE | 95 % interval | unit | identified |", "|---|---|---|---|---|---|",
    ]
    # the road load first: A and C are what a coast-down test compares
    for key, iv in sorted(u["intervals"].items(), key=lambda kv: not kv[0].startswith("road_load")):
        ok = "**no**" if key in flags else ("not flagged" if key.startswith("b_star") else "yes")
        lines.append(f"| {_name(key)} | {iv['value']:.4g} | {iv['se']:.2g} | {iv['lo']:.4g} to {iv['hi']:.4g} | "
                     f"{iv['unit']} | {ok} |")
    lines += road_load_lines(u)
    lines += between_trips_lines(u)
    lines += ["", f"Not identified: a 95 % interval wider than {u['width_fraction']:.0%} of the value, or reaching "
              "the parameter's bound, or (A and c0) movable by an offset of the command (docs/uncertainty.md in the phvehicle sources)."]
    reasons = list(dict.fromkeys(flags.values()))  # A and c0 share the command-offset sentence: listed once
    lines += [""] + ([f"- {r}" for r in reasons] if reasons else ["- every parameter above is identified"])
    lines += excitation_lines(u.get("excitation") or {})
    return lines


def road_load_lines(u: Mapping[str, Any]) -> list[str]:
    """The road load twice: effective in gear (for prediction, with its model-bias interval) and coast-down
    equivalent (for a comparison with a test), or why the second is not computed."""
    cd, mb, iv = u.get("coastdown") or {}, u.get("model_bias") or {}, u.get("intervals") or {}
    if not cd and not mb:
        return []
    flags = u.get("not_identified") or {}
    lines = ["", "**Road load: effective in gear and coast-down equivalent** (docs/uncertainty.md, "
             "\"Coast-down-equivalent road load\")", "",
             "| quantity | effective in gear (prediction) | with model bias | coast-down equivalent | identified as coast-down |",
             "|---|---|---|---|---|"]
    cdi = cd.get("intervals") or {}
    for key in ("road_load_A_N", "road_load_C_N_per_mps2"):
        if key not in iv:
            continue
        e, wb, c = iv[key], (mb.get("with_bias") or {}).get(key), cdi.get(key)
        bias = f"{wb[0]:.4g} to {wb[1]:.4g}" if wb else ""
        coast = f"{c['value']:.4g} ({c['lo']:.4g} to {c['hi']:.4g})" if c else "not computed"
        ok = "**no**" if f"coastdown_{key}" in (cd.get("flags") or {}) or not c else "yes"
        lines.append(f"| {_name(key)} | {e['value']:.4g} ({e['lo']:.4g} to {e['hi']:.4g}) | {bias} | {coast} | "
                     f"{ok if key not in flags or ok == '**no**' else '**no**'} |")
    if cd.get("computed"):
        losses = cd.get("drive_side_losses") or {}
        text = ", ".join(f"{k.removesuffix('_W').removesuffix('_N').replace('_', ' ')} {x['value']:.4g} {x['unit']}"
                         for k, x in losses.items() if x)
        lines += ["", f"Drive-side losses in gear: {text}. Open-driveline windows: {cd['open_driveline_windows']}."]
    elif cd.get("reason"):
        lines += ["", f"Coast-down equivalent not computed: {cd['reason']}."]
    if mb:
        lines += ["", f"Model bias: stage 1 below and above {mb['split_mps']:.1f} m/s; the interval with model bias widens "
                  "the bootstrap's by half their difference."]
    return lines


def between_trips_lines(u: Mapping[str, Any]) -> list[str]:
    """The intervals from resampling whole trips, beside the block bootstrap's (or why there are none)."""
    between, note = u.get("between_trips") or {}, u["method"].get("between_trips")
    if not between:
        return ["", f"Between trips: {note}."] if note else []
    lines = ["", f"**Between trips** ({note}): how far another set of this vehicle's trips could move each quantity "
             "(payload, wind, tyres and routes differ from trip to trip; the block bootstrap above resamples within "
             "each trip and does not see it).", "",
             "| quantity | value | SE between trips | 95 % interval between trips | SE in blocks |", "|---|---|---|---|---|"]
    for key, iv in sorted(between.items(), key=lambda kv: not kv[0].startswith("road_load")):
        block = (u.get("intervals") or {}).get(key)
        block_se = f"{block['se']:.2g}" if block else ""
        lines.append(f"| {_name(key)} | {iv['value']:.4g} | {iv['se']:.2g} | {iv['lo']:.4g} to {iv['hi']:.4g} | {block_se} |")
    return lines


def excitation_lines(e: Mapping[str, Any]) -> list[str]:
    """The drive's excitation: speed histogram, braking share, command range per gear."""
    if not e:
        return []
    edges = e["speed_edges_mps"]
    labels = [f"{a:g}-{b:g}" for a, b in zip(edges, edges[1:])] + [f">{edges[-1]:g}"]
    lines = ["", f"### Excitation of the training segment ({e['training_km']:.1f} km)", "",
             "| speed [m/s] | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels),
             "| share of distance | " + " | ".join(f"{x:.0%}" for x in e["speed_distance_share"]) + " |",
             "| share of time | " + " | ".join(f"{x:.0%}" for x in e["speed_time_share"]) + " |", ""]
    text = f"Maximum speed {e['max_speed_mps']:.1f} m/s; {e['distance_share_above_20mps']:.0%} of the distance above 20 m/s."
    if "braking_time_share" in e:
        text += f" Braking in {e['braking_time_share']:.1%} of the moving time."
    lines.append(text)
    per = e.get("command_per_gear") or {}
    if per:
        lines += ["", "| gear | training windows | command 5 % | command 95 % | min | max |", "|---|---|---|---|---|---|"]
        for g, c in per.items():
            if c.get("windows"):
                lines.append(f"| {g} | {c['windows']} | {c['trq_p5']:.3g} | {c['trq_p95']:.3g} | {c['trq_min']:.3g} | {c['trq_max']:.3g} |")
            else:
                lines.append(f"| {g} | 0 | | | | |")
    return lines
