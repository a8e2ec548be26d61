"""Comparison metrics against oracles: brute-force DTW and Fréchet, known smoothness and power-law values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline import metrics


def _dtw_brute(x, c, w):
    n, m = len(x), len(c)
    D = np.full((n + 1, m + 1), np.inf)
    D[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            if abs(i - j) <= w:
                D[i, j] = np.linalg.norm(x[i - 1] - c[j - 1]) + min(D[i - 1, j - 1], D[i - 1, j], D[i, j - 1])
    return D[n, m]


def _frechet_brute(x, c):
    n, m = len(x), len(c)
    F = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            d = np.linalg.norm(x[i] - c[j])
            if i == 0 and j == 0:
                F[i, j] = d
            elif i == 0:
                F[i, j] = max(d, F[i, j - 1])
            elif j == 0:
                F[i, j] = max(d, F[i - 1, j])
            else:
                F[i, j] = max(d, min(F[i - 1, j], F[i - 1, j - 1], F[i, j - 1]))
    return F[-1, -1]


@pytest.mark.parametrize("seed", range(12))
def test_dtw_and_frechet_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    n, m = (int(v) for v in rng.integers(1, 22, 2))
    x, c = rng.normal(size=(n, 3)), rng.normal(size=(m, 3))
    band = float(rng.choice([0.1, 0.3, 1.0]))
    w = max(math.ceil(band * max(n, m)), abs(n - m), 1)
    mean_err, path = metrics.dtw(x, c, band)
    total = sum(np.linalg.norm(x[i] - c[j]) for i, j in path)
    assert total == pytest.approx(_dtw_brute(x, c, w), abs=1e-9)
    assert mean_err == pytest.approx(total / len(path))
    assert tuple(path[0]) == (0, 0) and tuple(path[-1]) == (n - 1, m - 1)
    steps = np.diff(path, axis=0)
    assert np.all((steps >= 0) & (steps <= 1)) and np.all(steps.sum(axis=1) >= 1)
    assert metrics.frechet(x, c) == pytest.approx(_frechet_brute(x, c), abs=1e-12)


def test_dtw_forgives_timing_that_rmse_does_not():
    t = np.linspace(0, 2, 241)
    c = np.stack([np.sin(3 * t), np.cos(2 * t), t], axis=1)
    late = np.stack([np.sin(3 * (t - 0.1)), np.cos(2 * (t - 0.1)), t - 0.1], axis=1)
    d_same, _ = metrics.dtw(c, c)
    d_late, _ = metrics.dtw(late, c)
    sync = np.sqrt(np.mean(np.sum((late - c) ** 2, axis=1)))
    assert d_same == 0.0 and d_late < 0.25 * sync
    # A constant offset: Fréchet sees it in full (the end points are always coupled, and the identity
    # coupling costs no more); DTW may pair shifted samples, which can only lower the mean.
    off = c + np.array([0.03, 0.0, 0.04])
    assert metrics.frechet(off, c) == pytest.approx(0.05)
    assert 0.0 < metrics.dtw(off, c)[0] <= 0.05 + 1e-12


def _min_jerk(t, T):
    s = np.clip(t / T, 0, 1)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def test_smoothness_prefers_a_minimum_jerk_reach():
    rate = 200.0
    t = np.arange(0, 1.0 + 1e-9, 1 / rate)
    one = np.outer(_min_jerk(t, 1.0), [0.3, 0.0, 0.0])
    # The same distance in four sub-movements: a jerkier, less smooth reach.
    sub = sum(np.outer(_min_jerk(np.clip(t - k * 0.25, 0, None), 0.25), [0.075, 0.0, 0.0]) for k in range(4))
    m1 = metrics.movement_metrics(t, one)
    m4 = metrics.movement_metrics(t, sub)
    assert -1.8 < m1["sparc"] < -1.4  # the published value for a minimum-jerk profile is about -1.6
    assert m4["sparc"] < m1["sparc"] and m4["ldj"] < m1["ldj"]
    assert m1["peak_speed_mps"] == pytest.approx(1.875 * 0.3, rel=0.02)  # 15/8 D/T


def test_two_thirds_power_law_of_an_ellipse():
    # Harmonic motion on an ellipse obeys the law exactly: v = k * curvature^(-1/3).
    t = np.arange(0, 4, 1 / 120)
    p = np.stack([0.2 * np.cos(2 * np.pi * t), 0.08 * np.sin(2 * np.pi * t), np.zeros_like(t)], axis=1)
    m = metrics.movement_metrics(t, p)
    assert m["power_law_beta"] == pytest.approx(1 / 3, abs=0.02) and m["power_law_r2"] > 0.95
    # A constant-speed ellipse breaks it (beta near 0).
    theta = np.linspace(0, 8 * np.pi, len(t))
    q = np.stack([0.2 * np.cos(theta), 0.2 * np.sin(theta), np.zeros_like(t)], axis=1)
    assert abs(metrics.movement_metrics(t, q)["power_law_beta"]) < 0.05 or math.isnan(
        metrics.movement_metrics(t, q)["power_law_beta"])


def test_arm_metrics_report_shape_smoothness_and_effort():
    t = np.arange(0, 2, 1 / 120)
    c = np.stack([0.3 + 0.1 * np.cos(np.pi * t), 0.1 * np.sin(np.pi * t), 1.2 + 0 * t], axis=1)
    ts = np.arange(0, 2.01, 1 / 200)
    x = np.stack([0.3 + 0.1 * np.cos(np.pi * ts), 0.1 * np.sin(np.pi * ts), 1.2 + 0.005 + 0 * ts], axis=1)
    targets = [{"time": 1.0, "min_distance_m": 0.005, "closest_time_s": 1.02},
               {"time": 2.0, "min_distance_m": 0.02, "closest_time_s": 1.95}]
    tau = np.tile([10.0, -20.0], (len(ts), 1))
    m = metrics.arm_metrics(ts, x, [(t, c)], targets, 0.64, tau=tau, torque_limits=[80.0, 20.0])
    assert m["rmse_m"] == pytest.approx(0.005, abs=1e-4) and m["frechet_m"] == pytest.approx(0.005, abs=1e-4)
    assert m["targets_reached"] == 1 and m["targets_within_1pct"] == 1
    assert m["via_timing_error_max_s"] == pytest.approx(0.05)
    assert m["speed_corr"] > 0.99 and m["peak_speed_ratio"] == pytest.approx(1.0, abs=0.02)
    assert m["torque_rms_nm"] == pytest.approx(math.sqrt((100 + 400) / 2))
    assert m["torque_saturation_frac"] == pytest.approx(0.5)
