"""Stage 3 sub-sampling: the SED bound, optimality against brute force, shapes it must keep, the filter."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal
from scipy import signal

from pipeline import subsample as subsample_module
from pipeline.config import IngestConfig, SubsampleConfig
from pipeline.errors import ConfigError
from pipeline.formats import read_capture
from pipeline.subsample import Targets, dppla, lowpass, reconstruct, subsample

SAMPLES = Path(__file__).resolve().parents[1] / "data" / "samples"
RATE = 120.0
SLACK = 1e-9  # relative: what the reconstruction by np.interp may differ from dppla's own arithmetic


def _sed(t: np.ndarray, y: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Per-sample SED to the piecewise-linear-in-time path through ``y[idx]``, written independently."""
    rec = np.stack([np.interp(t, t[idx], y[idx, k]) for k in range(3)], axis=1)
    return np.linalg.norm(y - rec, axis=1)


def _smooth_path(rng: np.random.Generator, n: int, rate: float = RATE) -> tuple[np.ndarray, np.ndarray]:
    """``(n,)`` s and ``(n, 3)`` m: a sum of a few slow sinusoids per axis, arm-sized."""
    t = np.arange(n) / rate
    f = rng.uniform(0.2, 2.0, size=(4, 3))
    amp = rng.uniform(0.02, 0.15, size=(4, 3))
    ph = rng.uniform(0, 2 * np.pi, size=(4, 3))
    y = (amp[None] * np.sin(2 * np.pi * f[None] * t[:, None, None] + ph[None])).sum(axis=1)
    return t, y + np.array([0.3, -0.2, 1.2])


def _check_breakpoints(idx: np.ndarray, t: np.ndarray, max_seg: float) -> None:
    assert idx.dtype == np.int64
    assert idx[0] == 0 and idx[-1] == t.shape[0] - 1
    assert (np.diff(idx) > 0).all()
    long = np.diff(t[idx]) > max_seg + 1e-9
    assert (np.diff(idx)[long] == 1).all(), "only a segment of two adjacent samples may exceed max_segment_s"


def _brute_force(t: np.ndarray, y: np.ndarray, tol: float, max_seg: float) -> tuple[int, float]:
    """(fewest segments, least total squared SED among those), over every subset of breakpoints."""
    n = t.shape[0]
    feasible: dict[tuple[int, int], float] = {}
    for a in range(n - 1):
        for b in range(a + 1, n):
            if b > a + 1 and t[b] - t[a] > max_seg + 1e-9:
                continue
            e = _sed(t[a : b + 1], y[a : b + 1], np.array([0, b - a]))
            if b == a + 1 or e.max() <= tol:
                feasible[(a, b)] = float((e**2).sum())
    for k in range(n - 1):  # k interior breakpoints
        best = math.inf
        for inner in itertools.combinations(range(1, n - 1), k):
            pts = (0, *inner, n - 1)
            pairs = list(zip(pts[:-1], pts[1:], strict=True))
            if all(p in feasible for p in pairs):
                best = min(best, sum(feasible[p] for p in pairs))
        if best < math.inf:
            return k + 1, best
    raise AssertionError("unreachable: adjacent segments are always feasible")


# ---------------------------------------------------------------------------------------------
# DPPLA: the bound, optimality, shapes
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("noise_m", [0.0, 0.002])
def test_max_sed_within_tolerance(seed: int, noise_m: float) -> None:
    rng = np.random.default_rng(seed)
    t, y = _smooth_path(rng, 900)
    y = y + noise_m * rng.standard_normal(y.shape)
    tol, max_seg = 0.005, 0.8
    idx = dppla(t, y, tol, max_seg)
    _check_breakpoints(idx, t, max_seg)
    assert _sed(t, y, idx).max() <= tol * (1 + SLACK)
    assert idx.shape[0] < 0.5 * t.shape[0]


@settings(max_examples=60, derandomize=True, deadline=None)
@given(
    n=st.integers(2, 80),
    seed=st.integers(0, 2**32 - 1),
    tol=st.floats(1e-4, 0.2),
    max_seg=st.floats(0.01, 2.0),
)
def test_tolerance_and_segment_bound_property(n: int, seed: int, tol: float, max_seg: float) -> None:
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.002, 0.05, n))
    y = np.cumsum(rng.normal(0.0, 0.02, (n, 3)), axis=0)
    idx = dppla(t, y, tol, max_seg)
    _check_breakpoints(idx, t, max_seg)
    assert _sed(t, y, idx).max() <= tol * (1 + SLACK)


def test_optimal_against_brute_force() -> None:
    rng = np.random.default_rng(2007)
    cases = [(int(rng.integers(3, 15)), "small") for _ in range(40)] + [
        (int(rng.integers(20, 26)), "few") for _ in range(6)
    ]
    for n, kind in cases:
        t = np.cumsum(rng.uniform(0.005, 0.02, n))  # irregular steps: the error is in time, not by index
        y = np.cumsum(rng.normal(0.0, 0.01, (n, 3)), axis=0)
        if kind == "small":
            tol = float(rng.uniform(0.002, 0.03))
            max_seg = float(rng.uniform(0.02, 0.2))  # often binding
        else:  # larger inputs with few segments, so the subsets stay countable
            y = np.cumsum(rng.normal(0.0, 0.002, (n, 3)), axis=0) + np.linspace(0, 0.2, n)[:, None]
            tol, max_seg = 0.008, 1.0
        idx = dppla(t, y, tol, max_seg)
        segments, sse = _brute_force(t, y, tol, max_seg)
        assert idx.shape[0] - 1 == segments, (n, kind)
        assert_allclose((_sed(t, y, idx) ** 2).sum(), sse, rtol=1e-9, atol=1e-18)


def _reference_dppla(t: np.ndarray, y: np.ndarray, tol: float, max_seg: float) -> tuple[int, float]:
    """(segments, squared error) of the plain O(N W²) dynamic programme, every segment checked directly."""
    n = t.shape[0]
    best = [(0, 0.0)] + [(n, math.inf)] * (n - 1)
    for b in range(1, n):
        for a in range(b - 1, -1, -1):
            if b > a + 1 and t[b] - t[a] > max_seg + 1e-9:
                break
            e = _sed(t[a : b + 1], y[a : b + 1], np.array([0, b - a]))
            if b == a + 1 or e.max() <= tol:
                best[b] = min(best[b], (best[a][0] + 1, best[a][1] + float((e**2).sum())))
    return best[-1]


def test_blocks_and_chunks_do_not_change_the_answer(monkeypatch: pytest.MonkeyPatch) -> None:
    # The table is built per block of starts and per chunk of segment lengths: tiny ones cross every
    # boundary, and the answer must be the plain dynamic programme's.
    rng = np.random.default_rng(11)
    t, y = _smooth_path(rng, 360)
    y = y + 0.001 * rng.standard_normal(y.shape)
    tol, max_seg = 0.003, 0.25
    idx = dppla(t, y, tol, max_seg)
    segments, sse = _reference_dppla(t, y, tol, max_seg)
    assert idx.shape[0] - 1 == segments
    assert_allclose((_sed(t, y, idx) ** 2).sum(), sse, rtol=1e-9)
    monkeypatch.setattr(subsample_module, "_BLOCK", 7)
    monkeypatch.setattr(subsample_module, "_CHUNK", 3)
    assert_array_equal(dppla(t, y, tol, max_seg), idx)


def test_straight_line_at_constant_speed_is_two_targets() -> None:
    t = np.arange(300) / RATE
    y = np.array([0.1, 0.2, 1.0]) + t[:, None] * np.array([0.3, -0.1, 0.05])
    assert_array_equal(dppla(t, y, 1e-4, 5.0), [0, 299])
    cfg = SubsampleConfig(lowpass_hz=0.0, max_segment_s=5.0)
    tg = subsample(t, y, cfg, arm_length_m=0.7)
    assert_array_equal(tg.index, [0, 299])
    assert tg.stats["max_error_m"] < 1e-12


def test_corner_sample_is_kept() -> None:
    leg = np.linspace(0.0, 0.3, 61)
    y = np.concatenate(
        [np.stack([leg, 0 * leg, 0 * leg], 1), np.stack([0 * leg[1:] + 0.3, leg[1:], 0 * leg[1:]], 1)]
    )
    t = np.arange(y.shape[0]) / RATE
    idx = dppla(t, y, 0.003, 5.0)
    assert 60 in idx
    assert_array_equal(idx, [0, 60, 120])


def test_speed_change_on_a_line_keeps_a_breakpoint() -> None:
    # One straight line, slow then fast: a purely geometric error would need no breakpoint, SED does.
    t = np.arange(241) / RATE
    change = 120
    s = np.where(t <= t[change], 0.1 * t, 0.1 * t[change] + 0.8 * (t - t[change]))
    y = np.array([0.2, 0.0, 1.0]) + s[:, None] * np.array([1.0, 2.0, -0.5]) / np.sqrt(5.25)
    idx = dppla(t, y, 0.002, 5.0)
    assert_array_equal(idx, [0, change, 240])
    # ...and after filtering, which rounds the kink, a breakpoint stays near it.
    tg = subsample(t, y, SubsampleConfig(max_segment_s=5.0), arm_length_m=0.2)
    assert tg.index.shape[0] >= 3
    assert np.abs(tg.index[1:-1] - change).min() <= 6


def test_max_segment_s_is_respected() -> None:
    t = np.arange(1000) / 100.0  # 9.99 s standing still
    y = np.tile([0.3, 0.1, 1.1], (1000, 1))
    idx = dppla(t, y, 0.01, 1.0)
    assert (np.diff(t[idx]) <= 1.0 + 1e-9).all()
    assert idx.shape[0] - 1 == 10  # the fewest segments of at most 1 s
    # A gap longer than the bound: the two samples around it still make a segment.
    tg = np.concatenate([np.arange(50) / 100.0, 3.0 + np.arange(50) / 100.0])
    yg = np.tile([0.0, 0.0, 1.0], (100, 1))
    idx = dppla(tg, yg, 0.01, 1.0)
    _check_breakpoints(idx, tg, 1.0)
    assert_array_equal(idx, [0, 49, 50, 99])


def test_two_samples_and_a_stationary_path() -> None:
    t2, y2 = np.array([0.0, 0.5]), np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]])
    assert_array_equal(dppla(t2, y2, 1e-3, 1.0), [0, 1])
    tg = subsample(t2, y2, SubsampleConfig(), arm_length_m=0.7)
    assert_array_equal(tg.index, [0, 1])
    assert_allclose(tg.points, y2)
    assert tg.stats["compression_ratio"] == 0.0 and tg.stats["lowpass_hz"] == 0.0

    t = np.arange(100) / RATE
    y = np.tile([0.3, -0.2, 1.4], (100, 1))
    tg = subsample(t, y, SubsampleConfig(), arm_length_m=0.7)
    assert_array_equal(tg.index, [0, 99])
    assert_allclose(tg.points, y[[0, 99]], atol=1e-12)
    assert tg.stats["max_error_m"] < 1e-12


# ---------------------------------------------------------------------------------------------
# Low-pass filter
# ---------------------------------------------------------------------------------------------


def _two_tones(n: int = 1200) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(n) / RATE
    low = 0.05 * np.sin(2 * np.pi * 0.5 * t)
    high = 0.01 * np.sin(2 * np.pi * 30.0 * t)
    y = np.stack([low + high, 0.5 * low, high], axis=1)
    return t, y, np.stack([low, 0.5 * low, 0 * low], axis=1)


def test_lowpass_removes_high_and_keeps_low_frequency() -> None:
    t, y, low = _two_tones()
    f = lowpass(t, y, 8.0, 4)
    assert f.shape == y.shape
    # Away from the ends (where the odd padding keeps the end values, tone included), the 30 Hz tone of
    # 1 cm is gone and the 0.5 Hz one is kept.
    inner = slice(30, -30)
    assert np.abs(f[inner] - low[inner]).max() < 2e-4
    assert np.abs(f[inner, 2]).max() < 1e-4


def test_lowpass_is_zero_phase() -> None:
    t = np.arange(720) / RATE
    bump = np.exp(-0.5 * ((t - 2.7) / 0.15) ** 2)
    y = np.stack([bump, np.sin(2 * np.pi * 0.4 * t), 0 * t], axis=1)
    f = lowpass(t, y + 0.002 * np.random.default_rng(3).standard_normal(y.shape), 6.0, 4)
    assert abs(int(np.argmax(f[:, 0])) - int(np.argmax(bump))) <= 1
    first = t < 1.5  # the sine's first crest only (its later crests tie with it)
    assert abs(int(np.argmax(f[first, 1])) - int(np.argmax(y[first, 1]))) <= 1
    # A causal filter of the same order lags by several samples: the test can tell.
    causal = signal.sosfilt(signal.butter(4, 6.0, fs=RATE, output="sos"), y[:, 0])
    assert int(np.argmax(causal)) - int(np.argmax(bump)) >= 4


def test_lowpass_pass_through_cases_return_a_copy() -> None:
    t, y, _ = _two_tones(200)
    for cutoff in (0.0, -1.0, 0.96 * RATE / 2, 100.0):  # off; at and above 0.95 Nyquist
        f = lowpass(t, y, cutoff, 4)
        assert f is not y
        assert_array_equal(f, y)
    const = np.tile([0.1, 0.2, 0.3], (200, 1))
    assert_allclose(lowpass(t, const, 8.0, 4), const, atol=1e-12)


@pytest.mark.parametrize("n", [2, 3, 5, 10, 15, 16, 40])
def test_lowpass_short_segments_do_not_fail(n: int) -> None:
    rng = np.random.default_rng(n)
    t = np.arange(n) / RATE
    y = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)
    f = lowpass(t, y, 8.0, 4)
    assert f.shape == (n, 3) and np.isfinite(f).all()
    assert np.abs(f - y).max() < 0.1


# ---------------------------------------------------------------------------------------------
# The stage on a real capture; reconstruct; bad inputs
# ---------------------------------------------------------------------------------------------


def test_real_capture_right_hand() -> None:
    cap = read_capture(SAMPLES / "cmu_13_26_direct_traffic_wave.bvh", IngestConfig())
    assert "RightHand" in cap.point_names
    k = cap.point_names.index("RightHand")
    p = np.asarray(cap.points[:, k], dtype=np.float64)
    assert np.isfinite(p).all()
    cfg = SubsampleConfig()
    tg = subsample(cap.time, p, cfg, arm_length_m=0.7)
    n = cap.time.shape[0]
    tol = 0.01 * 0.7
    assert isinstance(tg, Targets)
    assert tg.index.shape[0] < 0.25 * n
    assert tg.stats["max_error_m"] <= tol
    assert tg.stats["tolerance_m"] == pytest.approx(tol)
    assert tg.stats["samples"] == n and tg.stats["targets"] == tg.index.shape[0]
    assert tg.stats["lowpass_hz"] == cfg.lowpass_hz
    assert 0 < tg.stats["filter_rms_m"] < 0.01
    assert 0 < tg.stats["rms_error_m"] <= tg.stats["max_error_m"]
    json.dumps(tg.stats)
    _check_breakpoints(tg.index, cap.time, cfg.max_segment_s)
    assert_array_equal(tg.times, cap.time[tg.index])
    # The targets lie on the filtered path, and its reconstruction stays within the tolerance of it.
    filtered = lowpass(cap.time, p, cfg.lowpass_hz, cfg.lowpass_order)
    assert_allclose(tg.points, filtered[tg.index], atol=1e-12)
    rec = reconstruct(tg, cap.time)
    assert np.linalg.norm(rec - filtered, axis=1).max() <= tol * (1 + SLACK)
    with pytest.raises(ValueError):
        tg.points[0, 0] = 1.0  # read-only


def test_reconstruct_interpolates_between_targets() -> None:
    tg = Targets(
        times=np.array([0.0, 1.0, 3.0]),
        points=np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 0.0], [1.0, 2.0, 4.0]]),
        index=np.array([0, 10, 30]),
        stats={},
    )
    rec = reconstruct(tg, np.array([-1.0, 0.0, 0.5, 1.0, 2.0, 3.0, 5.0]))
    expected = [[0, 0, 0], [0, 0, 0], [0.5, 1, 0], [1, 2, 0], [1, 2, 2], [1, 2, 4], [1, 2, 4]]
    assert_allclose(rec, expected)
    with pytest.raises(ValueError):
        reconstruct(tg, np.zeros((2, 2)))


def _bad_inputs() -> list[tuple[str, object, object, dict]]:
    t = np.arange(10) / RATE
    y = np.zeros((10, 3))
    nan_y = y.copy()
    nan_y[4, 1] = np.nan
    back = t.copy()
    back[5] = back[4]
    inf_t = t.copy()
    inf_t[-1] = np.inf
    return [
        ("repeated time", back, y, {}),
        ("decreasing times", t[::-1].copy(), y, {}),
        ("infinite time", inf_t, y, {}),
        ("NaN point", t, nan_y, {}),
        ("points (N, 2)", t, y[:, :2], {}),
        ("times 2-D", t[:, None], y, {}),
        ("length mismatch", t[:9], y, {}),
        ("one sample", t[:1], y[:1], {}),
        ("text", "abc", y, {}),
        ("zero arm length", t, y, {"arm_length_m": 0.0}),
    ]


@pytest.mark.parametrize("bad", [{"tolerance_rel": -0.01}, {"max_segment_s": 0.0}, {"lowpass_hz": float("nan")}])
def test_bad_settings_cannot_reach_subsample(bad: dict) -> None:
    # A negative tolerance, a zero segment bound, a NaN cutoff: the config refuses them when it is made.
    with pytest.raises(ConfigError, match=f"subsample.{next(iter(bad))}"):
        SubsampleConfig(**bad)


@pytest.mark.parametrize(("why", "times", "points", "kw"), _bad_inputs(), ids=[b[0] for b in _bad_inputs()])
def test_bad_inputs_raise_value_error(why: str, times: object, points: object, kw: dict) -> None:
    args = {"cfg": SubsampleConfig(), "arm_length_m": 0.7, **kw}
    with pytest.raises(ValueError) as exc:
        subsample(times, points, **args)  # type: ignore[arg-type]
    assert "\n" not in str(exc.value) and str(exc.value)


def test_dppla_and_lowpass_validate_too() -> None:
    t = np.arange(10) / RATE
    y = np.zeros((10, 3))
    for tol in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="tolerance_m"):
            dppla(t, y, tol, 1.0)
    with pytest.raises(ValueError, match="max_segment_s"):
        dppla(t, y, 0.01, -1.0)
    with pytest.raises(ValueError, match="strictly increasing"):
        dppla(np.zeros(10), y, 0.01, 1.0)
    with pytest.raises(ValueError, match="order"):
        lowpass(t, y, 8.0, 0)
    with pytest.raises(ValueError, match="finite"):
        lowpass(t, np.full((10, 3), np.inf), 8.0, 4)


# ---------------------------------------------------------------------------------------------
# The orientation channels, keyframed at the hand targets' times
# ---------------------------------------------------------------------------------------------


def test_sample_angle_unwraps_interpolates_and_marks_gaps() -> None:
    from pipeline.subsample import sample_angle

    t = np.arange(11) * 0.1
    a = np.angle(np.exp(1j * np.linspace(2.5, 4.5, 11)))  # crosses +-pi
    valid = np.ones(11, bool)
    valid[6] = False
    tq = np.array([0.0, 0.05, 0.25, 0.3, 0.55, 0.6, 0.65, 1.0, 1.2])
    got = sample_angle(t, a, valid, tq)
    want = np.angle(np.exp(1j * (2.5 + 2.0 * tq)))
    ok = np.array([True, True, True, True, False, False, False, True, False])
    assert_array_equal(np.isfinite(got), ok)
    assert_allclose(got[ok], want[ok], atol=1e-12)


def test_sample_rotations_slerps_and_marks_gaps() -> None:
    from scipy.spatial.transform import Rotation

    from pipeline.anatomy import geodesic_deg
    from pipeline.subsample import sample_rotations

    t = np.arange(5) * 0.5
    angles = np.radians([0.0, 40.0, 80.0, 120.0, 160.0])
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    R = Rotation.from_rotvec(angles[:, None] * axis).as_matrix()
    valid = np.array([True, True, True, False, True])
    R[3] = np.nan
    tq = np.array([0.0, 0.25, 1.0, 1.25, 1.75, 2.0])
    got = sample_rotations(t, R, valid, tq)
    ok = np.array([True, True, True, False, False, True])
    assert_array_equal(np.isfinite(got).all(axis=(1, 2)), ok)
    assert np.isnan(got[~ok]).all()
    want = Rotation.from_rotvec(np.radians(80.0 * tq)[:, None] * axis).as_matrix()
    assert_allclose(got[ok], want[ok], atol=1e-12)
    assert np.max(geodesic_deg(got[ok], want[ok])) < 1e-5  # arccos near 1: 1e-6 degree noise
