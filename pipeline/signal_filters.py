"""Zero-phase low-pass filtering: one Butterworth filter run forwards and backwards, with one guard policy.

Its users: the captured path before DPPLA (pipeline/subsample.py), the planned loop's joint path
(pipeline/sim/plan.py) and the metrics' derivatives (pipeline/metrics.py). A base module: it imports
nothing of the pipeline, so every layer may use it.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

NYQUIST_FRACTION = 0.95
"""A cutoff at or above this fraction of the Nyquist frequency is not applied (the signal is returned as is)."""

MIN_FILTER_SAMPLES = 3
"""Shorter signals are returned unfiltered (there is nothing to smooth between two samples)."""


def zero_phase_lowpass(y: np.ndarray, rate_hz: float, cutoff_hz: float, order: int) -> tuple[np.ndarray, bool]:
    """Butterworth low-pass of ``y`` along its first axis, forwards and backwards (no phase shift).

    ``scipy.signal.sosfiltfilt`` with odd padding, so the response is of twice ``order`` and nothing
    moves in time. The one guard policy:

    * ``cutoff_hz`` must be finite (ValueError); ``cutoff_hz <= 0`` turns the filter off;
    * ``order`` must be an integer >= 1 (ValueError; only checked when the filter is on);
    * a cutoff at or above ``NYQUIST_FRACTION`` (0.95) of the Nyquist frequency, or fewer than
      ``MIN_FILTER_SAMPLES`` (3) samples: not applied;
    * the padding is sosfiltfilt's default (``3 * (2 * sections + 1)`` samples, 15 for order 4); a
      signal too short for it is padded by ``N - 1`` samples instead, so it is filtered, never refused.

    Args:
        y: ``(N, ...)`` float64 samples, uniformly spaced in time (any unit; the output has the same).
        rate_hz: samples per second, Hz.
        cutoff_hz: -3 dB frequency of each pass, Hz.
        order: Butterworth order of each pass.

    Returns:
        ``(filtered, applied)``: a new ``(N, ...)`` float64 array (a copy of ``y`` when not applied), and
        whether the filter was applied.
    """
    if not math.isfinite(cutoff_hz):
        raise ValueError(f"cutoff_hz must be finite, got {cutoff_hz!r}")
    if cutoff_hz <= 0.0:
        return np.array(y, dtype=np.float64), False
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1:
        raise ValueError(f"order must be an integer >= 1, got {order!r}")
    n = y.shape[0]
    if cutoff_hz >= NYQUIST_FRACTION * 0.5 * rate_hz or n < MIN_FILTER_SAMPLES:
        return np.array(y, dtype=np.float64), False
    sos = signal.butter(int(order), cutoff_hz, btype="low", output="sos", fs=rate_hz)
    # sosfiltfilt's own default padding (scipy.signal.sosfiltfilt), which needs more than that many
    # samples; shorter signals get the longest padding they allow instead of an error.
    ntaps = 2 * sos.shape[0] + 1 - min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    padlen = min(3 * ntaps, n - 1)
    return signal.sosfiltfilt(sos, y, axis=0, padtype="odd", padlen=padlen), True
