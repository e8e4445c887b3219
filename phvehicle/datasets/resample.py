"""Anti-aliased resampling of one log segment onto the model's uniform grid (docs/data.md, "Rates").

A segment sampled at its own rate (5-200 Hz, possibly with jittered time stamps) is first interpolated
(cubic spline: exact for the regular samples, accurate between jittered ones) onto a uniform grid at (nearly) its own rate, then brought to the output rate by a polyphase FIR
(`scipy.signal.resample_poly`) whose Kaiser low-pass keeps the band below 0.8 x the lower Nyquist frequency
and suppresses everything above the lower Nyquist frequency by at least `STOPBAND_DB`. A 15 Hz vibration
in a 100 Hz log therefore does not reappear at 5 Hz in the 20 Hz data (tested). Integer signals (gear)
take the last sample at or before each output time instead.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np

PASSBAND = 0.8  # passband edge as a fraction of the lower Nyquist frequency
STOPBAND_DB = 60.0  # attenuation from the lower Nyquist frequency up
MAX_DENOMINATOR = 40  # up/down factors of the polyphase resampler are at most this


def rate_factors(rate_in: float, rate_out: float) -> tuple[int, int]:
    """Polyphase factors (up, down) with rate_in x up / down ~= rate_out."""
    frac = Fraction(rate_out / rate_in).limit_denominator(MAX_DENOMINATOR)
    return max(frac.numerator, 1), max(frac.denominator, 1)


def lowpass(up: int, down: int) -> np.ndarray:
    """Kaiser-window FIR at the upsampled rate; cutoff in the middle of [PASSBAND, 1] x the lower Nyquist."""
    from scipy.signal import firwin, kaiserord

    nyq = 1.0 / max(up, down)  # the lower Nyquist frequency, relative to the upsampled Nyquist
    width = (1.0 - PASSBAND) * nyq
    numtaps, beta = kaiserord(STOPBAND_DB, width)
    numtaps |= 1  # odd: a whole-sample group delay, which resample_poly compensates exactly
    return firwin(numtaps, (1.0 + PASSBAND) / 2.0 * nyq, window=("kaiser", beta))


def resample_segment(t: np.ndarray, columns: dict[str, np.ndarray], dt_out: float,
                     hold: frozenset[str] = frozenset({"gear"})) -> tuple[int, dict[str, np.ndarray]]:
    """Resample one segment (strictly increasing `t`) onto t[0] + k dt_out, k = 0..n-1.

    Returns n and the resampled columns. Columns in `hold` take the previous sample.
    """
    span = float(t[-1] - t[0])
    n_out = int(np.floor(span / dt_out + 1e-9)) + 1
    grid = t[0] + dt_out * np.arange(n_out)
    previous = np.clip(np.searchsorted(t, grid + 1e-9 * dt_out, side="right") - 1, 0, t.size - 1)
    rate_in = 1.0 / float(np.median(np.diff(t))) if t.size > 1 else 1.0 / dt_out
    up, down = rate_factors(rate_in, 1.0 / dt_out)
    out: dict[str, np.ndarray] = {}
    if (up, down) == (1, 1) or t.size < 2:
        for name, x in columns.items():
            out[name] = x[previous] if name in hold else np.interp(grid, t, x)
        return n_out, out
    from scipy.interpolate import CubicSpline
    from scipy.signal import resample_poly

    h_u = dt_out * up / down  # the uniform step at (nearly) the input rate
    n_u = int(np.floor(span / h_u + 1e-9)) + 1
    uniform = t[0] + h_u * np.arange(n_u)
    taps = lowpass(up, down)
    for name, x in columns.items():
        if name in hold:
            out[name] = x[previous]
            continue
        y = resample_poly(CubicSpline(t, x)(uniform), up, down, window=taps, padtype="line")
        if y.size < n_out:  # the last output time lies beyond the last uniform sample by < h_u
            y = np.concatenate([y, np.interp(grid[y.size:], t, x)])
        out[name] = y[:n_out]
    return n_out, out
