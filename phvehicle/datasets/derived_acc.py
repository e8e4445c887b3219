"""The acceleration target derived from the speed, for logs without an accelerometer (docs/data.md).

Without an `acc` column the target a_k of eq. (28) is dv/dt of the logged speed: a centred Savitzky-Golay
derivative (`alignment.speed_derivative`) within each segment of the 20 Hz grid, so it never reaches across
a file boundary, a gap or dropped rows. The window follows from the loader's rate contract, not from any
model score: logs at 5-200 Hz are accepted and anti-aliased onto 20 Hz by a filter flat to 0.8 of the
lower Nyquist frequency (`resample.py`), so the slowest accepted log (5 Hz) holds speed information up to
0.8 x 2.5 Hz = 2 Hz. A local cubic over 13 samples (0.65 s) has its -3 dB point there (1.96 Hz, within 1 %
of the ideal differentiator up to 0.76 Hz), so the derived target has one band whatever rate the logger
wrote, and a fleet of mixed loggers compares like with like. A cubic rather than the quadratic of the acc-lag
estimate: at one -3 dB point (1.69 Hz: 15 against 7 samples) its noise gain is 20 % lower (3.0 against 3.8 m/s^2
per m/s of white speed noise) and its stopband leaks 18 % of the ideal derivative instead of 43 %.

What follows from the target being dv/dt: the accelerometer bias b* of eq. (35) is 0 by construction (the
integral of a derivative of v returns v), the frame is kinematic (the speed senses no gravity), and there is
no accelerometer delay to align.
"""

from __future__ import annotations

import numpy as np

from .alignment import derivative_window, speed_derivative

WINDOW_S = 0.65  # 13 samples at 20 Hz: -3 dB at 1.96 Hz, the band of a 5 Hz log (module docstring)
POLYORDER = 3
BASIS = "none: acc derived from the speed (b* = 0 by construction)"  # TripBias.basis of a derived target


def derive_acc(v: np.ndarray, segment: np.ndarray, dt: float) -> np.ndarray:
    """dv/dt within each segment: the centred Savitzky-Golay derivative of WINDOW_S, POLYORDER."""
    return speed_derivative(v, segment, dt, WINDOW_S, POLYORDER)


def noise_gain(dt: float) -> float:
    """RMS of the derived target per m/s of white speed noise at the grid rate: sqrt(sum c_j^2)."""
    from scipy.signal import savgol_coeffs

    return float(np.sqrt(np.sum(savgol_coeffs(derivative_window(WINDOW_S, dt, POLYORDER), POLYORDER, deriv=1,
                                              delta=dt) ** 2)))


def describe(dt: float) -> str:
    """The note that says how the target was made and what it implies."""
    n = derivative_window(WINDOW_S, dt, POLYORDER)
    return (f"the target acceleration is dv/dt from the speed: a centred Savitzky-Golay derivative (cubic, {n} "
            f"samples = {n * dt:.2f} s, -3 dB at about 2 Hz, {noise_gain(dt):.2f} m/s^2 of noise per m/s of white "
            "speed noise) within each segment; so the accelerometer bias b* is 0 by construction, the frame is "
            "kinematic (no gravity sensitivity) and there is no acc delay to align")
