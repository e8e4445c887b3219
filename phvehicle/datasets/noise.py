"""An estimate of the accelerometer's noise level from the high-frequency plateau of its spectrum.

On real logs the truth floor is unknown. The models reach the dynamics below a few hertz; above that the
measured acceleration's power spectral density flattens onto the sensor's white noise. For white noise of
std sigma sampled at f_s, the one-sided PSD is 2 sigma^2 / f_s, so

    sigma_hat = sqrt(median PSD over the band * f_s / 2).

It is an estimate: it misses coloured noise and bias drift below the band, and counts any dynamics that
reach into the band (driveline shuffle, vibration). The simulator, where the truth is known, checks it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

BAND = (0.6, 0.9)  # fraction of the Nyquist frequency: above the models' band, below the sensors' roll-off
SEGMENT_S = 12.8  # Welch segment length


def spectral_noise(acc: np.ndarray, dt: float, moving: np.ndarray | None = None) -> dict[str, Any]:
    """sigma_hat of the noise of `acc` (sampled every dt seconds), from moving stretches if given."""
    from scipy.signal import welch

    x = np.asarray(acc, dtype=np.float64)
    fs = 1.0 / dt
    nper = max(16, int(round(SEGMENT_S * fs)))
    pieces = [x]
    if moving is not None:  # contiguous moving stretches of at least one segment
        edges = np.flatnonzero(np.diff(np.concatenate(([0], moving.astype(np.int8), [0]))))
        pieces = [x[a:b] for a, b in zip(edges[::2], edges[1::2]) if b - a >= nper]
    psd, weight = None, 0
    for p in pieces:
        if p.size < nper:
            continue
        f, pxx = welch(p - p.mean(), fs=fs, nperseg=nper, detrend="linear")
        n = p.size // nper
        psd = pxx * n if psd is None else psd + pxx * n
        weight += n
    if psd is None:
        return {"noise_std_mps2": None, "band_hz": None, "method": "too little data for a spectrum"}
    psd = psd / weight
    nyq = 0.5 * fs
    band = (f >= BAND[0] * nyq) & (f <= BAND[1] * nyq)
    sigma = float(np.sqrt(np.median(psd[band]) * fs / 2.0))
    return {"noise_std_mps2": sigma, "band_hz": [float(BAND[0] * nyq), float(BAND[1] * nyq)],
            "method": "estimate: median Welch PSD of acc over the band, sigma = sqrt(PSD fs / 2)"}
