"""The one zero-phase low-pass (pipeline/signal_filters.py): its guard policy, shared by every user."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from pipeline.metrics import derivatives
from pipeline.signal_filters import zero_phase_lowpass
from pipeline.subsample import lowpass

RATE = 120.0


def _walk(n: int, seed: int = 0) -> np.ndarray:
    return np.cumsum(np.random.default_rng(seed).normal(0.0, 0.01, (n, 3)), axis=0)


def test_guard_policy() -> None:
    y = _walk(60)
    # Off, or at and above 0.95 of the Nyquist frequency: a copy, not applied.
    for cutoff in (0.0, -1.0, 0.95 * RATE / 2, 100.0):
        out, applied = zero_phase_lowpass(y, RATE, cutoff, 4)
        assert not applied and out is not y and np.array_equal(out, y)
    # Too short to smooth: a copy, not applied.
    for n in (1, 2):
        out, applied = zero_phase_lowpass(y[:n], RATE, 8.0, 4)
        assert not applied and np.array_equal(out, y[:n])
    # Shorter than the default padding needs (16 samples for order 4): filtered with a shorter padding.
    for n in (3, 10, 15):
        out, applied = zero_phase_lowpass(y[:n], RATE, 8.0, 4)
        assert applied and out.shape == (n, 3) and np.isfinite(out).all()
    # Long enough: exactly sosfiltfilt with its own defaults.
    sos = signal.butter(4, 8.0, fs=RATE, output="sos")
    assert np.array_equal(zero_phase_lowpass(y, RATE, 8.0, 4)[0], signal.sosfiltfilt(sos, y, axis=0))
    # Bad arguments: a non-finite cutoff always, a bad order only where the filter is on.
    with pytest.raises(ValueError, match="cutoff_hz"):
        zero_phase_lowpass(y, RATE, float("nan"), 4)
    with pytest.raises(ValueError, match="order"):
        zero_phase_lowpass(y, RATE, 8.0, 0)
    assert not zero_phase_lowpass(y, RATE, 0.0, 0)[1]


def test_the_users_share_it() -> None:
    rate = 128.0  # a power of two: the time steps are exact, so the resampling in derivatives() is the identity
    t = np.arange(60) / rate
    y = _walk(60, seed=1)
    assert np.array_equal(lowpass(t, y, 8.0, 4), zero_phase_lowpass(y, rate, 8.0, 4)[0])
    # metrics.derivatives low-passes at 10 Hz (4th order) before differentiating.
    v = derivatives(t, y)[0]
    assert np.array_equal(v, np.gradient(zero_phase_lowpass(y, rate, 10.0, 4)[0], 1.0 / rate, axis=0))
