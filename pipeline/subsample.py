"""Stage 3, subsample: each path segment as a few via-point targets (dsmc.md §5.2, DPPLA-style).

A segment's path is low-passed (zero-phase Butterworth), then approximated by the fewest straight
pieces whose vertices are samples of the path and whose error is bounded: between breakpoints ``a < b``
the reconstruction interpolates linearly in *time*,

    ŷ_i = y_a + (t_i - t_a) / (t_b - t_a) · (y_b - y_a),

so the error ``‖y_i - ŷ_i‖`` is the synchronous Euclidean distance (SED), which keeps the timing of the
gesture and not only its shape. This is the min-# form of dsmc.md §5.2 ("error-bounded", option 1):
the fewest segments with every sample's SED within the tolerance and no segment longer than
``max_segment_s``; among those, the least total squared error (the DPPLA L2 objective). The dynamic
programme runs over breakpoints; the segment-length bound keeps each sample's candidate segments in a
window of ``W`` samples, so the cost is linear in the path's length (at most ``O(N W²)``, usually far
less, see :func:`dppla`).

Arrays: times ``(N,)`` float64 seconds, strictly increasing; points ``(N, 3)`` float64 metres (the
retargeted path in the character's world frame, see ``pipeline.retarget``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.config import SubsampleConfig
from pipeline.signal_filters import zero_phase_lowpass

TIME_SLACK_S = 1e-9
"""s: rounding slack of the ``max_segment_s`` bound, so that 120 steps of 1/120 s still fit in 1 s."""

# Starts per block of dppla's segment table (which is (block, W)), and its columns per chunk: the
# chunk's temporaries are (block, _CHUNK, 3), 400 kB each (a little faster than larger blocks).
_BLOCK = 1024
_CHUNK = 16
# Relative slack of the bounding-box pruning test. It only has to cover rounding, and erring towards
# "may be feasible" costs an exact check, never a different answer.
_BOX_SLACK = 1e-9
_EPS = float(np.finfo(np.float64).eps)


@dataclass(frozen=True)
class Targets:
    """Via-point targets of one path segment.

    Attributes:
        times: ``(K+1,)`` float64 s, increasing; the first and last are the segment's first and last
            sample times.
        points: ``(K+1, 3)`` float64 m, the (filtered) path at those times.
        index: ``(K+1,)`` int64 indices of the breakpoints into the segment's samples.
        stats: JSON-ready: ``samples`` (N), ``targets`` (K+1), ``compression_ratio`` (1 - (K+1)/N),
            ``max_error_m`` and ``rms_error_m`` (SED of the reconstruction over all samples of the
            filtered path), ``tolerance_m``, ``filter_rms_m`` (RMS distance between the filtered and raw
            paths), ``lowpass_hz`` (the cutoff applied, or 0) and ``seconds`` (wall time).
    """

    times: np.ndarray
    points: np.ndarray
    index: np.ndarray
    stats: dict[str, Any]


# ---------------------------------------------------------------------------------------------
# Checks
# ---------------------------------------------------------------------------------------------


def _check_path(times: Any, points: Any) -> tuple[np.ndarray, np.ndarray]:
    """Validated float64 copies of a path; ValueError (one line) for anything no stage can use.

    Args:
        times: ``(N,)`` s, finite, strictly increasing, ``N >= 2``.
        points: ``(N, 3)`` m, finite.

    Returns:
        ``(t, y)``: C-contiguous float64 ``(N,)`` and ``(N, 3)``.
    """
    try:
        t = np.array(times, dtype=np.float64)
        y = np.array(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"times and points must be numeric arrays: {exc}") from None
    if t.ndim != 1:
        raise ValueError(f"times must be (N,), got shape {t.shape}")
    if y.shape != (t.shape[0], 3):
        raise ValueError(
            f"points must be (N, 3) with N = {t.shape[0]} (the length of times), got shape {y.shape}"
        )
    if t.shape[0] < 2:
        raise ValueError(f"a path needs at least 2 samples, got {t.shape[0]}")
    if not np.isfinite(t).all():
        raise ValueError(f"times must be finite ({int((~np.isfinite(t)).sum())} are not)")
    if not np.isfinite(y).all():
        raise ValueError(
            f"points must be finite ({int((~np.isfinite(y).all(axis=1)).sum())} samples are not)"
        )
    steps = np.diff(t)
    if not (steps > 0).all():
        i = int(np.flatnonzero(steps <= 0)[0])
        raise ValueError(
            f"times must be strictly increasing: times[{i + 1}] = {t[i + 1]!r} <= times[{i}] = {t[i]!r}"
        )
    return t, y


def _check_positive(name: str, value: Any) -> float:
    """``value`` as a float, or ValueError unless it is finite and > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return v


# ---------------------------------------------------------------------------------------------
# Low-pass filter
# ---------------------------------------------------------------------------------------------


def _lowpass(t: np.ndarray, y: np.ndarray, cutoff_hz: float, order: int) -> tuple[np.ndarray, bool]:
    """:func:`lowpass` on validated arrays; also says whether the filter was applied."""
    return zero_phase_lowpass(y, 1.0 / float(np.median(np.diff(t))), cutoff_hz, order)


def lowpass(times: np.ndarray, points: np.ndarray, cutoff_hz: float, order: int) -> np.ndarray:
    """Zero-phase Butterworth low-pass of a path (dsmc.md §5.2: 4th order at 6-10 Hz).

    The filter (:func:`pipeline.signal_filters.zero_phase_lowpass`) is designed for the rate given by the
    median time step and run forwards and backwards (``scipy.signal.sosfiltfilt`` with odd padding), so it
    shifts nothing in time and its response is of twice ``order``. Its rules:

    * ``cutoff_hz <= 0``, or a cutoff at or above ``NYQUIST_FRACTION`` (0.95) of the Nyquist frequency,
      or fewer than ``MIN_FILTER_SAMPLES`` (3) samples: a copy of the path, unfiltered;
    * a segment too short for sosfiltfilt's default padding (``3 * (2 * sections + 1)`` samples, 15 for
      order 4) is padded by ``N - 1`` samples instead, so short segments are filtered, never refused.

    Args:
        times: ``(N,)`` float64 s, strictly increasing.
        points: ``(N, 3)`` float64 m.
        cutoff_hz: -3 dB frequency of each pass, Hz.
        order: Butterworth order (>= 1; only checked when the filter is applied).

    Returns:
        ``(N, 3)`` float64 m, a new array.
    """
    t, y = _check_path(times, points)
    return _lowpass(t, y, float(cutoff_hz), order)[0]


# ---------------------------------------------------------------------------------------------
# DPPLA
# ---------------------------------------------------------------------------------------------


def _segment_table(
    t: np.ndarray, y: np.ndarray, a0: int, a1: int, span: np.ndarray, w: int, tol: float
) -> tuple[np.ndarray, np.ndarray]:
    """Which segments starting at samples ``a0..a1-1`` meet the tolerance, and their squared errors.

    Column ``j`` is the segment ``(a, a + j + 1)``, with ``j`` interior samples. Each candidate is settled
    by the cheapest test that can:

    1. the time bound (``span``);
    2. velocity-space boxes. The segment ``(a, b)`` meets the tolerance iff its velocity
       ``c_b = (y_b - y_a) / τ_b`` lies in every ball of centre ``c_i = (y_i - y_a) / τ_i`` and radius
       ``tol / τ_i``, ``a < i < b`` (τ = t - t_a). Those balls only accumulate as ``b`` grows, so running
       per-axis max/min give the bounding box of their intersection (outside it: infeasible; once it is
       empty, no later end can work from this start, and the start is dropped) and the box common to
       the cubes inscribed in them (inside it: feasible);
    3. bounds from the segment's sum ``S`` of squared errors over its ``m`` interior samples, from running
       sums in ``O(1)``: ``max² <= S`` (feasible when ``S <= tol²``) and ``max² >= S / m``;
    4. the rest, near the boundary, get the exact max over their interior samples.

    Every test errs towards "undecided" by more than its rounding, so only step 4 decides close calls.
    Columns are processed in chunks of ``_CHUNK``, on the starts still alive, so a moving path costs
    about ``O(reach)`` per start, not ``O(W)``.

    Args:
        t: ``(N,)`` float64 s; y: ``(N, 3)`` float64 m (validated).
        a0, a1: the starts, ``0 <= a0 < a1 <= N - 1``.
        span: ``(a1 - a0,)`` int, the most samples each start's segment may span (``>= 1``).
        w: ``span.max()`` over the whole path: the table's width.
        tol: the SED tolerance, m.

    Returns:
        ``(ok, sse)``: ``(a1 - a0, w)`` bool, and float64 m² (the segment's sum of squared SED where ok).
    """
    n = t.shape[0]
    nb = a1 - a0
    tol2 = tol * tol
    ok = np.zeros((nb, w), dtype=bool)
    sse = np.zeros((nb, w))
    rows = np.arange(nb)
    # Per live start, over the samples before the next column: the outer and inner boxes, and the
    # running sums of |z|², τ z and τ² (z = y - y_a, relative to the start: small numbers, little
    # cancellation).
    out_lo = np.full((nb, 3), -np.inf)
    out_hi = np.full((nb, 3), np.inf)
    in_lo = np.full((nb, 3), -np.inf)
    in_hi = np.full((nb, 3), np.inf)
    s_zz = np.zeros(nb)
    s_tz = np.zeros((nb, 3))
    s_tt = np.zeros(nb)
    for j0 in range(0, w, _CHUNK):
        if rows.size == 0:
            break
        j1 = min(j0 + _CHUNK, w)
        a = a0 + rows
        off = np.arange(j0 + 1, j1 + 1)
        idx = np.minimum(a[:, None] + off, n - 1)
        inside = off <= span[rows, None]
        z = y[idx] - y[a, None, :]
        tau = t[idx] - t[a, None]  # > 0: idx >= a + 1
        c = z / tau[..., None]
        slack = 16.0 * _EPS * np.abs(c).max(axis=-1)
        r = tol / tau
        r_out = (r * (1.0 + _BOX_SLACK) + slack)[..., None]
        r_in = (r * ((1.0 - _BOX_SLACK) / math.sqrt(3.0)) - slack)[..., None]

        def before(state: np.ndarray, x: np.ndarray, acc: np.ufunc) -> np.ndarray:
            """Running ``acc`` of the state and each column's predecessors: ``(rows, chunk, ...)``."""
            return acc.accumulate(np.concatenate([state[:, None], x[:, :-1]], axis=1), axis=1)

        s = slack[..., None]
        lo_o, hi_o = before(out_lo, c - r_out, np.maximum), before(out_hi, c + r_out, np.minimum)
        lo_i, hi_i = before(in_lo, c - r_in, np.maximum), before(in_hi, c + r_in, np.minimum)
        in_box = ((c >= lo_o - s) & (c <= hi_o + s)).all(axis=-1)
        in_cube = ((c >= lo_i + s) & (c <= hi_i - s)).all(axis=-1)

        # S = Σ|z_i|² - 2 c_b·Σ τ_i z_i + |c_b|² Σ τ_i² over the interior; `mag` bounds its terms, so the
        # rounding of S is within `margin`.
        zz = np.einsum("rjk,rjk->rj", z, z)
        ex_zz = before(s_zz, zz, np.add)
        ex_tz = before(s_tz, tau[..., None] * z, np.add)
        ex_tt = before(s_tt, tau * tau, np.add)
        cc = np.einsum("rjk,rjk->rj", c, c)
        cross = np.einsum("rjk,rjk->rj", ex_tz, c)
        sse_c = np.maximum(ex_zz - 2.0 * cross + cc * ex_tt, 0.0)
        margin = (w + 16) * _EPS * (ex_zz + 2.0 * np.abs(cross) + cc * ex_tt)
        interior = np.arange(j0, j1, dtype=np.float64)
        cand = inside & in_box & (sse_c - margin <= interior * tol2)
        ok_c = cand & ((sse_c + margin <= tol2) | in_cube)

        unsure = cand & ~ok_c
        for jj in np.flatnonzero(unsure.any(axis=0)):
            u = np.flatnonzero(unsure[:, jj])
            j = j0 + jj
            au = a[u]
            ii = au[:, None] + np.arange(1, j + 1)
            e2 = _sed2(y[ii] - y[au, None, :], t[ii] - t[au, None], z[u, jj], tau[u, jj])
            ok_c[u, jj] = e2.max(axis=1) <= tol2
            sse_c[u, jj] = e2.sum(axis=1)
        ok[rows, j0:j1] = ok_c
        sse[rows, j0:j1] = sse_c

        out_lo = np.maximum(lo_o[:, -1], c[:, -1] - r_out[:, -1])
        out_hi = np.minimum(hi_o[:, -1], c[:, -1] + r_out[:, -1])
        in_lo = np.maximum(lo_i[:, -1], c[:, -1] - r_in[:, -1])
        in_hi = np.minimum(hi_i[:, -1], c[:, -1] + r_in[:, -1])
        s_zz = ex_zz[:, -1] + zz[:, -1]
        s_tz = ex_tz[:, -1] + tau[:, -1, None] * z[:, -1]
        s_tt = ex_tt[:, -1] + tau[:, -1] * tau[:, -1]
        live = (out_lo <= out_hi).all(axis=-1) & (span[rows] > j1)
        rows = rows[live]
        out_lo, out_hi, in_lo, in_hi = out_lo[live], out_hi[live], in_lo[live], in_hi[live]
        s_zz, s_tz, s_tt = s_zz[live], s_tz[live], s_tt[live]
    ok[:, 0] = True  # two adjacent samples: no interior sample, always allowed
    return ok, sse


def _sed2(z: np.ndarray, tau: np.ndarray, z_end: np.ndarray, tau_end: np.ndarray) -> np.ndarray:
    """Squared SED of samples against the straight piece from the start to the end, in time.

    The one formula both :func:`dppla` and the stats of :func:`subsample` use, so that they agree on
    the last bit.

    Args:
        z: ``(..., M, 3)`` m, samples relative to the piece's start; tau: ``(..., M)`` s, their times
            from the start's.
        z_end: ``(..., 3)`` m, the piece's end relative to its start; tau_end: ``(...)`` s, > 0.

    Returns:
        ``(..., M)`` m².
    """
    e = z - (tau / tau_end[..., None])[..., None] * z_end[..., None, :]
    return e[..., 0] * e[..., 0] + e[..., 1] * e[..., 1] + e[..., 2] * e[..., 2]


def dppla(times: np.ndarray, points: np.ndarray, tolerance_m: float, max_segment_s: float) -> np.ndarray:
    """Breakpoints of the error-bounded piecewise-linear approximation of a path in time (dsmc.md §5.2).

    Finds the fewest segments whose breakpoints are samples (the first and last included) such that
    every sample's SED to the reconstruction is at most ``tolerance_m`` and no segment lasts more than
    ``max_segment_s`` (up to ``TIME_SLACK_S``); a segment of two adjacent samples is always allowed,
    however long, so there is always a solution. Among the solutions with the fewest segments it returns
    one with the least total squared SED (exact ties: each breakpoint's earliest best predecessor).

    A dynamic programme over breakpoints, ordered by (segments, squared error): each sample's best
    predecessor among the samples at most ``max_segment_s`` before it. With ``W`` the most samples in
    ``max_segment_s``, deciding which of a start's ``W`` segments meet the tolerance costs up to ``O(W²)``,
    but running bounding boxes and bounds from running sums (see ``_segment_table``) settle nearly all
    of them in ``O(1)``, and a start is dropped once no longer segment can work. Measured at 72,000
    samples (10 min at 120 Hz, W = 120, tolerance 7 mm): about 1 s for a real, filtered arm gesture and
    3 s for a path that stands still (all ``N W`` segments feasible). Memory is ``O(W)`` per start of a
    block of ``_BLOCK`` starts, plus ``O(N)``.

    Args:
        times: ``(N,)`` float64 s, strictly increasing, ``N >= 2``.
        points: ``(N, 3)`` float64 m.
        tolerance_m: largest SED allowed, m, > 0.
        max_segment_s: longest segment, s, > 0.

    Returns:
        ``(K+1,)`` int64 breakpoint indices, increasing, from 0 to ``N - 1``.
    """
    t, y = _check_path(times, points)
    tol = _check_positive("tolerance_m", tolerance_m)
    max_seg = _check_positive("max_segment_s", max_segment_s)
    n = t.shape[0]
    if n == 2:
        return np.array([0, 1], dtype=np.int64)

    starts = np.arange(n - 1)
    last = np.searchsorted(t, t[:-1] + (max_seg + TIME_SLACK_S), side="right") - 1
    span = np.maximum(np.minimum(last, n - 1) - starts, 1)
    w = int(span.max())

    # (segments, squared error) of the best approximation of samples 0..b, and b's breakpoint before it.
    count = np.full(n, n, dtype=np.int64)
    err = np.full(n, np.inf)
    prev = np.full(n, -1, dtype=np.int64)
    count[0] = 0
    err[0] = 0.0
    for a0 in range(0, n - 1, _BLOCK):
        a1 = min(a0 + _BLOCK, n - 1)
        ok, sse = _segment_table(t, y, a0, a1, span[a0:a1], w, tol)
        k_of, j_of = np.nonzero(ok)  # row-major: each start's segments together, shortest first
        ends = a0 + 1 + k_of + j_of
        cost = sse[k_of, j_of]
        ptr = np.searchsorted(k_of, np.arange(a1 - a0 + 1)).tolist()
        # Starts in increasing order: every segment into `a` comes from an earlier start, so `a` is final.
        for k in range(a1 - a0):
            a = a0 + k
            b = ends[ptr[k] : ptr[k + 1]]
            new_count = count[a] + 1
            new_err = err[a] + cost[ptr[k] : ptr[k + 1]]
            old_count = count[b]
            better = (old_count > new_count) | ((old_count == new_count) & (new_err < err[b]))
            b = b[better]
            count[b] = new_count
            err[b] = new_err[better]
            prev[b] = a

    path = [n - 1]
    while path[-1] != 0:
        path.append(int(prev[path[-1]]))
    return np.array(path[::-1], dtype=np.int64)


# ---------------------------------------------------------------------------------------------
# The stage
# ---------------------------------------------------------------------------------------------


def _path_sed(t: np.ndarray, y: np.ndarray, index: np.ndarray) -> np.ndarray:
    """SED of every sample to the piecewise-linear reconstruction through ``y[index]``.

    Args:
        t: ``(N,)`` s; y: ``(N, 3)`` m; index: ``(K+1,)`` breakpoints from 0 to ``N - 1``, ``K >= 1``.

    Returns:
        ``(N,)`` m (0 at the breakpoints).
    """
    seg = np.clip(np.searchsorted(index, np.arange(t.shape[0]), side="right") - 1, 0, index.shape[0] - 2)
    a, b = index[seg], index[seg + 1]
    e2 = _sed2((y - y[a])[:, None, :], (t - t[a])[:, None], y[b] - y[a], t[b] - t[a])[:, 0]
    return np.sqrt(e2)


def _frozen(a: np.ndarray) -> np.ndarray:
    """A read-only copy of an array of any shape (the Targets are frozen, their arrays too)."""
    a = np.array(a)
    a.setflags(write=False)
    return a


def subsample(times: np.ndarray, points: np.ndarray, cfg: SubsampleConfig, arm_length_m: float) -> Targets:
    """Stage 3 on one path segment: low-pass it, then reduce it to DPPLA via-point targets.

    The tolerance is ``cfg.tolerance_rel * arm_length_m`` (dsmc.md §5.2: 0.01 L, the reaching
    tolerance); the errors in ``stats`` are measured against the filtered path, which the targets lie on.

    Args:
        times: ``(N,)`` float64 s, finite, strictly increasing, ``N >= 2``.
        points: ``(N, 3)`` float64 m, finite.
        cfg: filter and tolerance settings.
        arm_length_m: the character's arm length, m, > 0.

    Returns:
        the targets, their arrays read-only.

    Raises:
        ValueError: (one line) bad shapes, non-finite values, times not strictly increasing, fewer than
            2 samples, or a non-positive arm length (``cfg`` was checked when it was made).
    """
    start = time.perf_counter()
    t, raw = _check_path(times, points)
    arm = _check_positive("arm_length_m", arm_length_m)
    tol = cfg.tolerance_rel * arm
    filtered, applied = _lowpass(t, raw, float(cfg.lowpass_hz), cfg.lowpass_order)
    index = dppla(t, filtered, tol, cfg.max_segment_s)

    sed = _path_sed(t, filtered, index)
    n, k1 = t.shape[0], index.shape[0]
    stats: dict[str, Any] = {
        "samples": int(n),
        "targets": int(k1),
        "compression_ratio": float(1.0 - k1 / n),
        "max_error_m": float(sed.max()),
        "rms_error_m": float(np.sqrt(np.mean(sed * sed))),
        "tolerance_m": float(tol),
        "filter_rms_m": float(np.sqrt(np.mean(np.sum((filtered - raw) ** 2, axis=1)))),
        "lowpass_hz": float(cfg.lowpass_hz) if applied else 0.0,
        "seconds": float(time.perf_counter() - start),
    }
    return Targets(
        times=_frozen(t[index]), points=_frozen(filtered[index]), index=_frozen(index), stats=stats
    )


def reconstruct(targets: Targets, times: np.ndarray) -> np.ndarray:
    """The targets' piecewise-linear path at the given times (``np.interp`` per axis).

    Times before the first target or after the last get that target's point (the path holds still).

    Args:
        targets: from :func:`subsample`.
        times: ``(M,)`` float64 s, finite (any order).

    Returns:
        ``(M, 3)`` float64 m.
    """
    tq = np.asarray(times, dtype=np.float64)
    if tq.ndim != 1:
        raise ValueError(f"times must be (M,), got shape {tq.shape}")
    if not np.isfinite(tq).all():
        raise ValueError("times must be finite")
    tt, pp = targets.times, targets.points
    return np.stack([np.interp(tq, tt, pp[:, k]) for k in range(3)], axis=1)


# ---------------------------------------------------------------------------------------------
# The channels beyond the hand path: keyframes at the hand targets' times
# ---------------------------------------------------------------------------------------------


def _brackets(time: np.ndarray, valid: np.ndarray, tq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per query time the frames ``a, a + 1`` around it, the weight of ``a + 1`` and whether the frames it
    needs are valid (one where it falls on a frame, both between two); outside ``time``'s span, invalid."""
    t = np.asarray(time, dtype=np.float64)
    tq = np.asarray(tq, dtype=np.float64)
    n = t.shape[0]
    if n < 2:
        a = np.zeros(tq.shape, dtype=np.int64)
        ok = (n == 1) & (np.abs(tq - (t[0] if n else 0.0)) <= TIME_SLACK_S) & bool(valid[0] if n else False)
        return a, a, np.zeros(tq.shape), np.asarray(ok, bool)
    a = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, n - 2)
    b = a + 1
    w = np.clip((tq - t[a]) / (t[b] - t[a]), 0.0, 1.0)
    on_a = np.abs(tq - t[a]) <= TIME_SLACK_S
    on_b = np.abs(tq - t[b]) <= TIME_SLACK_S
    inside = (tq >= t[0] - TIME_SLACK_S) & (tq <= t[-1] + TIME_SLACK_S)
    ok = inside & np.where(on_a, valid[a], np.where(on_b, valid[b], valid[a] & valid[b]))
    w = np.where(on_a, 0.0, np.where(on_b, 1.0, w))
    return a, b, w, ok


def sample_angle(time: np.ndarray, angle: np.ndarray, valid: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """An angle channel at the query times: unwrapped over its valid frames, interpolated linearly.

    Args:
        time: ``(T,)`` s, increasing (the capture's clock); angle ``(T,)`` rad; valid ``(T,)`` bool.
        tq: ``(K,)`` s, the times wanted (the hand targets').

    Returns:
        ``(K,)`` rad in (-pi, pi], NaN where a frame it needs is invalid (or outside the clock).
    """
    angle = np.asarray(angle, dtype=np.float64)
    valid = np.asarray(valid, bool) & np.isfinite(angle)
    u = np.where(valid, angle, 0.0)
    if valid.any():
        u[valid] = np.unwrap(angle[valid])
    a, b, w, ok = _brackets(time, valid, tq)
    x = u[a] + w * (u[b] - u[a]) if len(u) > 1 else u[a]
    x = np.angle(np.exp(1j * x))
    return np.where(ok, x, np.nan)


def sample_rotations(time: np.ndarray, R: np.ndarray, valid: np.ndarray, tq: np.ndarray) -> np.ndarray:
    """A rotation channel at the query times, by spherical linear interpolation (slerp) between frames.

    Args:
        time: ``(T,)`` s, increasing; R ``(T, 3, 3)`` rotations (any frame); valid ``(T,)`` bool.
        tq: ``(K,)`` s.

    Returns:
        ``(K, 3, 3)``, NaN rows where a frame it needs is invalid (or outside the clock).
    """
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    valid = np.asarray(valid, bool) & np.isfinite(R).all(axis=(1, 2))
    safe = np.where(valid[:, None, None], R, np.eye(3))
    a, b, w, ok = _brackets(time, valid, tq)
    out = np.full((len(np.atleast_1d(tq)), 3, 3), np.nan)
    if not ok.any():
        return out
    ra = Rotation.from_matrix(safe[a[ok]])
    rb = Rotation.from_matrix(safe[b[ok]])
    step = (ra.inv() * rb).as_rotvec()
    out[ok] = (ra * Rotation.from_rotvec(w[ok, None] * step)).as_matrix()
    return out
