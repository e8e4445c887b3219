"""Logger fills: stretches that a logger held or interpolated instead of measuring (docs/data.md rule 11).

A logger that loses its bus holds the last values (a frozen record), and a data publisher may close a gap by
linear interpolation. Either writes rows that look complete but measure nothing. An accelerometer never
does this by itself while the car moves: its noise and the road's vibration take it off a straight line
within a fraction of a second. A stretch of FILL_MIN_S while moving is a fill when `acc` is a line in time
to within its resolution (a constant included) and either it is a noisy signal elsewhere (its noise well above
its resolution) or the line does not follow the speed; or when every channel repeats one record. Without an
accelerometer only every channel on a line for the longer FILL_MIN_S_NO_ACC counts (a launch at a saturated
torque is a line in a coarse speed for seconds). The rows are dropped and each dropped stretch starts a new
segment. A smooth acc (filtered, or simulated without noise) that follows its speed is not a fill.
"""

from __future__ import annotations

import numpy as np

from .checks import Rows, drop_blocks, moving_share
from .schema import DT, DataError

FILL_MIN_S = 5.0  # a real accelerometer leaves a straight line within a second; 5 s is >= 25 samples at 5 Hz
FILL_MIN_S_NO_ACC = 30.0  # without acc: every channel linear this long while moving
FILL_MOVING_MPS = 1.0  # mean speed of the stretch: a parked car's constant readings are not a fill
# RMS (about its mean) of dv/dt - acc over the stretch beyond which acc does not follow the speed. A working
# sensor differs from dv/dt by its bias (the mean), the grade of a specific-force sensor (0.5 m/s^2 is a 5 %
# change of grade within the stretch) and the speed's quantisation (integer km/h over 2 s: <= 0.14 m/s^2).
FILL_MISMATCH_MPS2 = 0.5
MIN_STEPPING = 0.1  # a measured channel changes in more than this share of its samples (noise, motion)
NOISE_STEPS = 2.0  # a noisy channel: its median |second difference| exceeds this many resolution steps
RESOLUTION_TOL = 1.5  # a line rounded to resolution q has second differences in {-q, 0, q}
DERIVATIVE_HALF_S = 1.0  # dv/dt as a centred difference over +-1 s
MAX_DEAD_SHARE = 0.5  # acc not following the speed in more of the moving rows than this: no accelerometer
CHANNELS = ("vel", "acc", "trq", "brk", "alt", "rpm")


def _rounding(x: np.ndarray) -> float:
    """Differences below this are float rounding, not steps of the signal."""
    return 1e-9 * max(float(np.max(np.abs(x))), 1.0)


def _resolution(x: np.ndarray) -> float:
    """The smallest step between samples above float rounding: the logger's resolution. A signal that steps in
    fewer than MIN_STEPPING of its samples is piecewise constant (a synthetic or a state signal), whose smallest
    step is a jump, not a resolution: 0 then, so that only exact lines count."""
    steps = np.abs(np.diff(x))
    steps = steps[steps > _rounding(x)]
    return float(steps.min()) if steps.size >= MIN_STEPPING * max(x.size - 1, 1) else 0.0


def _linear(x: np.ndarray, t: np.ndarray, q: float) -> np.ndarray:
    """linear[k]: samples k-1, k, k+1 lie on a line to within the resolution q (divided differences, any spacing)."""
    dt = np.diff(t)
    slope = np.diff(x) / dt
    tol = RESOLUTION_TOL * q + _rounding(x)
    inner = np.abs(np.diff(slope)) * 0.5 * (dt[1:] + dt[:-1]) <= tol
    return np.concatenate([[False], inner, [False]])


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of the runs of True."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def _noisy(x: np.ndarray, q: float, moving: np.ndarray) -> bool:
    """A measured signal: its noise is well above its resolution q (median |second difference| while moving
    above NOISE_STEPS steps). A smooth or heavily filtered one is not, and may be a line for seconds."""
    d2 = np.abs(np.diff(x, 2))[moving[1:-1]]
    return bool(q > 0 and d2.size and np.median(d2) > NOISE_STEPS * q)


def _constant(x: np.ndarray) -> np.ndarray:
    """constant[k]: samples k-1, k, k+1 are equal (to float rounding): a record repeated."""
    same = np.abs(np.diff(x)) <= _rounding(x)
    return np.concatenate([[False], same[1:] & same[:-1], [False]])


def _stretches(linear: np.ndarray, segment: np.ndarray) -> list[tuple[int, int]]:
    """[lo, hi) sample ranges on one line: runs of `linear` widened by the end samples, within one segment."""
    out = []
    for s, e in _runs(linear):
        lo, hi = s - 1, e + 1
        for part in np.split(np.arange(lo, hi), np.flatnonzero(np.diff(segment[lo:hi])) + 1):
            if part.size >= 3:
                out.append((int(part[0]), int(part[-1]) + 1))
    return out


def _mismatch(vel: np.ndarray, acc: np.ndarray, t: np.ndarray, lo: int, hi: int) -> float:
    """RMS about its mean of dv/dt - acc over [lo, hi), dv/dt as a centred difference over +-1 s."""
    k = max(1, int(round(DERIVATIVE_HALF_S / float(np.median(np.diff(t[lo:hi]))))))
    i = np.arange(lo + k, hi - k)
    if i.size < 3:
        return 0.0
    d = (vel[i + k] - vel[i - k]) / (t[i + k] - t[i - k]) - acc[i]
    return float(np.sqrt(np.mean((d - d.mean()) ** 2)))


def _long_moving(key: np.ndarray, segment: np.ndarray, t: np.ndarray, vel: np.ndarray,
                 min_s: float) -> list[tuple[int, int]]:
    return [(lo, hi) for lo, hi in _stretches(key, segment)
            if t[hi - 1] - t[lo] >= min_s and vel[lo:hi].mean() >= FILL_MOVING_MPS]


def drop_fills(values: dict[str, np.ndarray], segment: np.ndarray, rows: Rows,
               notes: list[str]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Drop the held or interpolated stretches (module docstring); refuse an acc that never follows the speed."""
    n = values["vel"].size
    if n < 3:
        return values, segment
    t = values["time"] if "time" in values else np.arange(n) * DT
    vel = values["vel"]
    logged_acc = "acc" in values
    present = [c for c in CHANNELS if c in values]
    dead = np.zeros(n, dtype=bool)  # acc on a line that does not follow the speed
    noiseless = np.zeros(n, dtype=bool)  # a measured acc (noise elsewhere) on a line
    worst = 0.0
    if logged_acc:
        q = _resolution(values["acc"])
        measured = _noisy(values["acc"], q, vel >= FILL_MOVING_MPS)
        for lo, hi in _long_moving(_linear(values["acc"], t, q), segment, t, vel, FILL_MIN_S):
            rms = _mismatch(vel, values["acc"], t, lo, hi)
            if rms > FILL_MISMATCH_MPS2:
                dead[lo:hi] = True
                worst = max(worst, rms)
            elif measured:
                noiseless[lo:hi] = True
    held = np.zeros(n, dtype=bool)  # with acc: every channel repeated; without: every channel on a line
    every = np.logical_and.reduce([_constant(values[c]) if logged_acc else _linear(values[c], t, _resolution(values[c]))
                                   for c in present])
    for lo, hi in _long_moving(every, segment, t, vel, FILL_MIN_S if logged_acc else FILL_MIN_S_NO_ACC):
        if not (lo == 0 and hi == n):  # a file constant throughout is rule 10's, not a fill of anything
            held[lo:hi] = True
    fill = dead | noiseless | held
    if not fill.any():
        return values, segment
    share = moving_share(dead, vel > FILL_MOVING_MPS)
    if share > MAX_DEAD_SHARE:
        raise DataError(
            f"{rows.source}: column 'acc': linear in time (or constant) and not following the speed in {share:.0%} "
            f"of the moving rows ({rows.lines(dead)}; dv/dt - acc varies by {worst:.2f} m/s^2 RMS): this is no "
            f"accelerometer reading; map the right column, or declare acc=none to use dv/dt of the speed"
        )
    spans = [t[e - 1] - t[s] for s, e in _runs(fill)]
    why = [text for mask, text in (
        (dead, f"acc on a line that does not follow the speed (dv/dt - acc up to {worst:.2f} m/s^2 RMS)"),
        (noiseless, "acc on a line, without the noise it has elsewhere"),
        (held, "every channel repeated" if logged_acc else "every channel on a line")) if mask.any()]
    notes.append(
        f"{rows.source}: {rows.lines(fill)} held or interpolated by the logger while moving ({'; '.join(why)}; "
        f"up to {max(spans):.0f} s): dropped, each dropped stretch starts a new segment"
    )
    return drop_blocks(values, segment, rows, fill)
