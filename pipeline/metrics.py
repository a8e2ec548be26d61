"""How closely the simulated character follows the capture: its end-point paths (dsmc.md 6.2), and its
whole upper body's posture (elbow swivel, hand orientation, landmarks, torso, head, self-penetration).

Arrays: times ``(N,)`` s on the capture's clock; points ``(N, 3)`` m in the character's world frame
(the torso-fixed frame for the posture). The captured path is compared at its own sample times, with
the simulated path (recorded at a fixed rate) interpolated linearly there; the posture likewise at the
capture's frames inside the simulated span (:func:`arm_posture_metrics`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from pipeline import anatomy
from pipeline.canonical.channels import ARM_LANDMARKS, ArmChannels, BodyChannels, FingerChannels
from pipeline.signal_filters import zero_phase_lowpass

DERIVATIVE_FILTER_ORDER = 4
"""Butterworth order of the zero-phase low-pass applied before a path is differentiated."""

LAG_MAX_S = 0.3
"""Largest timing shift searched by the lag-compensated RMSE, s (dsmc.md 6.2)."""

FRECHET_MAX_SAMPLES = 2000
"""Longer segments are thinned to at most this many samples for the discrete Fréchet distance."""


def _at(times: np.ndarray, points: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``points`` ``(S, 3)`` sampled at ``times`` ``(S,)``, linearly interpolated at ``t`` ``(N,)``."""
    return np.stack([np.interp(t, times, points[:, k]) for k in range(3)], axis=1)


def rmse(sim_t: np.ndarray, sim_p: np.ndarray, cap_t: np.ndarray, cap_p: np.ndarray, shift_s: float = 0.0) -> float:
    """Root mean square distance (m) between the capture ``cap_p`` ``(N, 3)`` at ``cap_t`` ``(N,)`` and
    the simulation ``sim_p`` ``(S, 3)`` at ``cap_t + shift_s``, over the capture samples whose shifted
    time lies within the simulation's span (NaN when none does)."""
    t = cap_t + shift_s
    inside = (t >= sim_t[0]) & (t <= sim_t[-1])
    if not inside.any():
        return math.nan
    d = _at(sim_t, sim_p, t[inside]) - cap_p[inside]
    return float(np.sqrt(np.mean(np.einsum("ij,ij->i", d, d))))


def lag_rmse(
    sim_t: np.ndarray, sim_p: np.ndarray, cap_t: np.ndarray, cap_p: np.ndarray, lag_max_s: float = LAG_MAX_S
) -> tuple[float, float]:
    """``(rmse_m, lag_s)``: the smallest RMSE over timing shifts ``|lag| <= lag_max_s`` (steps of 5 ms
    or one capture frame, whichever is finer) and the shift that gives it; a positive lag means the
    simulation runs behind the capture. Arrays as in :func:`rmse`."""
    dt = float(np.median(np.diff(cap_t))) if len(cap_t) > 1 else 0.005
    step = min(dt, 0.005)
    n = int(math.floor(lag_max_s / step))
    best = (math.inf, 0.0)
    for k in range(-n, n + 1):
        r = rmse(sim_t, sim_p, cap_t, cap_p, k * step)
        if r < best[0]:
            best = (r, k * step)
    return best


def arm_metrics(
    sim_t: np.ndarray,
    sim_p: np.ndarray,
    captured: Sequence[tuple[np.ndarray, np.ndarray]],
    targets: Sequence[dict[str, Any]],
    arm_length_m: float,
    reached_rel: float = 0.02,
    tau: np.ndarray | None = None,
    torque_limits: Sequence[float] | None = None,
) -> dict[str, Any]:
    """One arm, one method: path errors against every captured segment ``(times (N,), points (N, 3))``
    together, and the via-point scores of the tracker's ``targets`` records.

    Returns a JSON-ready dict: ``rmse_m`` (synchronous), ``rmse_lag_m`` and ``lag_s`` (lag-compensated),
    ``rmse_lag_rel`` (over the arm length), ``max_error_m``, ``samples``, ``targets``, ``targets_reached``
    (closest approach while active within ``reached_rel`` of the arm length), ``targets_reached_frac``,
    ``via_error_mean_m``, ``via_error_max_m`` and ``via_timing_error_mean_s`` (closest approach time
    minus target time; and its largest absolute value, ``via_timing_error_max_s``), ``targets_within_1pct``;
    the shape metrics of :func:`shape_metrics` (``dtw_m``, ``frechet_m``, ``speed_corr``,
    ``peak_speed_ratio``), the simulated path's movement metrics as ``sim_<name>`` (see
    :func:`movement_metrics`), and with ``tau`` (``(S, n_arm)`` N·m, the arm's joint torques)
    ``torque_rms_nm``, ``torque_rms_per_joint_nm`` and, with ``torque_limits``, ``torque_saturation_frac``.
    """
    cap_t = np.concatenate([s[0] for s in captured]) if captured else np.empty(0)
    cap_p = np.concatenate([s[1] for s in captured]) if captured else np.empty((0, 3))
    out: dict[str, Any] = {"samples": int(len(cap_t))}
    if len(cap_t) and len(sim_t) > 1:
        out["rmse_m"] = rmse(sim_t, sim_p, cap_t, cap_p)
        r_lag, lag = lag_rmse(sim_t, sim_p, cap_t, cap_p)
        out["rmse_lag_m"], out["lag_s"] = r_lag, lag
        out["rmse_lag_rel"] = r_lag / arm_length_m
        d = _at(sim_t, sim_p, np.clip(cap_t, sim_t[0], sim_t[-1])) - cap_p
        out["max_error_m"] = float(np.sqrt(np.einsum("ij,ij->i", d, d)).max())
    else:
        out.update(rmse_m=math.nan, rmse_lag_m=math.nan, lag_s=math.nan, rmse_lag_rel=math.nan, max_error_m=math.nan)
    dist = np.array([t["min_distance_m"] for t in targets], dtype=float)
    hit = dist <= reached_rel * arm_length_m
    out["targets"] = len(targets)
    out["targets_reached"] = int(hit.sum())
    out["targets_reached_frac"] = float(hit.mean()) if len(targets) else math.nan
    out["via_error_mean_m"] = float(dist.mean()) if len(targets) else math.nan
    out["via_error_max_m"] = float(dist.max()) if len(targets) else math.nan
    timing = [t["closest_time_s"] - t["time"] for t in targets if t.get("closest_time_s") is not None]
    out["via_timing_error_mean_s"] = float(np.mean(timing)) if timing else math.nan
    out["via_timing_error_max_s"] = float(np.max(np.abs(timing))) if timing else math.nan
    out["targets_within_1pct"] = int(np.sum(dist <= 0.01 * arm_length_m))
    if len(cap_t) and len(sim_t) > 1:
        out.update(shape_metrics(sim_t, sim_p, captured))
        sim_segments = [(t, _at(sim_t, sim_p, np.clip(t, sim_t[0], sim_t[-1]))) for t, _ in captured]
        out.update({f"sim_{k}": v for k, v in path_movement(sim_segments).items()})
    if tau is not None and len(tau):
        out["torque_rms_nm"] = float(np.sqrt(np.mean(tau * tau)))
        out["torque_rms_per_joint_nm"] = np.sqrt(np.mean(tau * tau, axis=0)).tolist()
        if torque_limits is not None:
            out["torque_saturation_frac"] = float(np.mean(np.abs(tau) >= 0.999 * np.asarray(torque_limits)))
    return out


def path_movement(segments: Sequence[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    """:func:`movement_metrics` over segments ``(times (N,), points (N, 3))``: the peak speed's maximum,
    the others' sample-weighted means (segments too short to differentiate are skipped)."""
    rows = [(len(t), movement_metrics(t, p)) for t, p in segments if len(t) >= 16]
    if not rows:
        return movement_metrics(np.empty(0), np.empty((0, 3)))
    out = {}
    for k in rows[0][1]:
        vals = [(n, m[k]) for n, m in rows if math.isfinite(m[k])]
        if not vals:
            out[k] = math.nan
        elif k == "peak_speed_mps":
            out[k] = max(v for _, v in vals)
        else:
            out[k] = sum(n * v for n, v in vals) / sum(n for n, _ in vals)
    return out


# ---------------------------------------------------------------------------------------------
# Shape and timing: DTW and discrete Fréchet, on anti-diagonals
# ---------------------------------------------------------------------------------------------


def _take(arr: np.ndarray, lo: int, idx: np.ndarray) -> np.ndarray:
    """Entries ``idx`` of a diagonal stored from index ``lo``; infinity outside it."""
    out = np.full(idx.shape, math.inf)
    ok = (idx >= lo) & (idx < lo + len(arr))
    out[ok] = arr[idx[ok] - lo]
    return out


def _pairwise(a: np.ndarray, b: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    d = a[i] - b[j]
    return np.sqrt(np.einsum("ij,ij->i", d, d))


def dtw(x: np.ndarray, c: np.ndarray, band_frac: float = 0.1) -> tuple[float, np.ndarray]:
    """Dynamic time warping of ``x`` ``(N, 3)`` against ``c`` ``(M, 3)`` (m), local cost the Euclidean
    distance, within a Sakoe–Chiba band of ``band_frac`` of the longer length (at least the length
    difference, so the corner is reachable).

    Returns ``(mean aligned error m, path)``: D(N, M) divided by the warping path's length, and the
    path ``(L, 2)`` int64 of ``(i, j)`` index pairs. Cells on one anti-diagonal depend only on the two
    before it, so each diagonal is one vectorised step: O((N + M) · band) work, O(N · band) memory.
    """
    n, m = len(x), len(c)
    if n == 0 or m == 0:
        return math.nan, np.empty((0, 2), dtype=np.int64)
    w = max(int(math.ceil(band_frac * max(n, m))), abs(n - m), 1)
    # D is stored per anti-diagonal k = i + j, indexed by i - lo; prev2 = diagonal k-2, prev = k-1.
    moves = []  # per diagonal: (lo, argmin move code) for the backtrack
    lo_prev = lo_prev2 = 0
    prev = prev2 = np.empty(0)
    for k in range(n + m - 1):
        lo = max(0, k - (m - 1), int(math.ceil((k - w) / 2)))
        hi = min(n - 1, k, int(math.floor((k + w) / 2)))
        # Band |i - j| <= w with j = k - i: (k - w)/2 <= i <= (k + w)/2.
        if lo > hi:
            prev2, lo_prev2 = prev, lo_prev
            prev, lo_prev = np.empty(0), lo
            moves.append((lo, np.empty(0, dtype=np.int8)))
            continue
        i = np.arange(lo, hi + 1)
        j = k - i
        cost = _pairwise(x, c, i, j)
        if k == 0:
            cur = cost
            code = np.zeros(1, dtype=np.int8)
        else:
            up = _take(prev, lo_prev, i - 1)  # (i-1, j): diagonal k-1
            left = _take(prev, lo_prev, i)  # (i, j-1): diagonal k-1
            diag = _take(prev2, lo_prev2, i - 1)  # (i-1, j-1): diagonal k-2
            stack = np.stack((diag, up, left))
            code = np.argmin(stack, axis=0).astype(np.int8)
            cur = cost + stack[code, np.arange(len(i))]
        moves.append((lo, code))
        prev2, lo_prev2 = prev, lo_prev
        prev, lo_prev = cur, lo
    total = float(prev[(n - 1) - lo_prev])
    path = [(n - 1, m - 1)]
    i, j = n - 1, m - 1
    while i > 0 or j > 0:
        lo, code = moves[i + j]
        c_ = code[i - lo]
        if c_ == 0:
            i, j = i - 1, j - 1
        elif c_ == 1:
            i -= 1
        else:
            j -= 1
        path.append((i, j))
    path_arr = np.array(path[::-1], dtype=np.int64)
    return total / len(path_arr), path_arr


def frechet(x: np.ndarray, c: np.ndarray) -> float:
    """Discrete Fréchet distance (Eiter & Mannila 1994) between ``x`` ``(N, 3)`` and ``c`` ``(M, 3)``, m:
    the shape distance regardless of timing. Computed on anti-diagonals (O(N·M) work, vectorised)."""
    n, m = len(x), len(c)
    if n == 0 or m == 0:
        return math.nan
    prev = prev2 = np.empty(0)
    lo_prev = lo_prev2 = 0
    for k in range(n + m - 1):
        lo, hi = max(0, k - (m - 1)), min(n - 1, k)
        i = np.arange(lo, hi + 1)
        d = _pairwise(x, c, i, k - i)
        if k == 0:
            cur = d
        else:
            # (i-1, j) and (i, j-1) lie on diagonal k-1, (i-1, j-1) on k-2.
            best = np.minimum(np.minimum(_take(prev, lo_prev, i - 1), _take(prev, lo_prev, i)),
                              _take(prev2, lo_prev2, i - 1))
            cur = np.maximum(d, best)
        prev2, lo_prev2 = prev, lo_prev
        prev, lo_prev = cur, lo
    return float(prev[-1])


# ---------------------------------------------------------------------------------------------
# Speed, smoothness and the two-thirds power law
# ---------------------------------------------------------------------------------------------


def derivatives(
    t: np.ndarray, p: np.ndarray, cutoff_hz: float = 10.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Velocity, acceleration and jerk ``(N, 3)`` (m/s, m/s², m/s³) of a path ``p`` ``(N, 3)`` sampled at
    ``t`` ``(N,)``: resampled uniformly, low-passed (zero-phase Butterworth, 4th order, ``cutoff_hz``),
    differentiated by central differences, and returned at the uniform times ``(N,)`` as the 4th value
    (the filter's guards: :func:`pipeline.signal_filters.zero_phase_lowpass`)."""
    n = len(t)
    dt = float(np.median(np.diff(t)))
    tu = t[0] + dt * np.arange(n)
    pu = np.stack([np.interp(tu, t, p[:, k]) for k in range(3)], axis=1)
    pu = zero_phase_lowpass(pu, 1.0 / dt, cutoff_hz, DERIVATIVE_FILTER_ORDER)[0]
    v = np.gradient(pu, dt, axis=0)
    a = np.gradient(v, dt, axis=0)
    j = np.gradient(a, dt, axis=0)
    return v, a, j, tu


def sparc(speed: np.ndarray, rate_hz: float, fc_hz: float = 10.0, amp_th: float = 0.05) -> float:
    """Spectral arc length of a speed profile (Balasubramanian et al. 2015): closer to 0 is smoother
    (a minimum-jerk reach gives about -1.6). Zero-padded FFT, spectrum normalised to its DC value, cut
    at the last frequency above ``amp_th`` within ``fc_hz``."""
    s = np.asarray(speed, float)
    if len(s) < 4 or not np.any(s > 0):
        return math.nan
    nfft = int(2 ** (math.ceil(math.log2(len(s))) + 4))
    f = np.arange(nfft) * rate_hz / nfft
    mag = np.abs(np.fft.fft(s, nfft))
    mag = mag / mag[0]
    sel = f <= fc_hz
    f, mag = f[sel], mag[sel]
    above = np.flatnonzero(mag >= amp_th)
    f, mag = f[: above[-1] + 1], mag[: above[-1] + 1]
    if len(f) < 2:
        return 0.0
    df = np.diff(f) / (f[-1] - f[0])
    dm = np.diff(mag)
    return float(-np.sum(np.sqrt(df * df + dm * dm)))


def log_dimensionless_jerk(speed: np.ndarray, jerk: np.ndarray, dt: float) -> float:
    """-ln(T³ / v_peak² · ∫ |jerk|² dt) (Hogan & Sternad 2009, the speed-normalised form): less negative
    is smoother. ``speed`` ``(N,)`` m/s and ``jerk`` ``(N, 3)`` m/s³ at a uniform step ``dt`` s."""
    T = dt * (len(speed) - 1)
    vpk = float(np.max(speed)) if len(speed) else 0.0
    if T <= 0 or vpk <= 0:
        return math.nan
    integral = float(np.sum(np.einsum("ij,ij->i", jerk, jerk)) * dt)
    return float(-math.log(T**3 / vpk**2 * integral)) if integral > 0 else math.nan


def power_law_exponent(v: np.ndarray, a: np.ndarray, min_speed: float = 0.05) -> tuple[float, float]:
    """The speed-curvature power law v = k κ^-β (Lacquaniti et al. 1983; β ≈ 1/3 for drawing and many
    arm movements): ``(β, r²)`` of the least-squares fit of log v against log κ, over the samples faster
    than ``min_speed`` m/s with finite curvature. ``v``, ``a`` ``(N, 3)`` m/s and m/s²."""
    speed = np.linalg.norm(v, axis=1)
    cross = np.linalg.norm(np.cross(v, a), axis=1)
    ok = speed > min_speed
    kappa = np.full(len(speed), np.nan)
    kappa[ok] = cross[ok] / speed[ok] ** 3
    ok &= np.isfinite(kappa) & (kappa > 1e-3) & (kappa < 1e3)
    if ok.sum() < 10:
        return math.nan, math.nan
    lx, ly = np.log(kappa[ok]), np.log(speed[ok])
    slope, intercept = np.polyfit(lx, ly, 1)
    resid = ly - (slope * lx + intercept)
    r2 = 1.0 - float(resid @ resid) / float(((ly - ly.mean()) ** 2).sum()) if ly.std() > 0 else math.nan
    return float(-slope), r2


def movement_metrics(t: np.ndarray, p: np.ndarray) -> dict[str, float]:
    """Smoothness and the power law of one path (captured or simulated): ``peak_speed_mps``,
    ``mean_speed_mps``, ``sparc``, ``ldj``, ``power_law_beta``, ``power_law_r2``. ``t`` ``(N,)`` s,
    ``p`` ``(N, 3)`` m."""
    if len(t) < 16:
        return {k: math.nan for k in ("peak_speed_mps", "mean_speed_mps", "sparc", "ldj", "power_law_beta",
                                      "power_law_r2")}
    v, a, j, tu = derivatives(t, p)
    dt = float(tu[1] - tu[0])
    speed = np.linalg.norm(v, axis=1)
    beta, r2 = power_law_exponent(v, a)
    return {
        "peak_speed_mps": float(speed.max()),
        "mean_speed_mps": float(speed.mean()),
        "sparc": sparc(speed, 1.0 / dt),
        "ldj": log_dimensionless_jerk(speed, j, dt),
        "power_law_beta": beta,
        "power_law_r2": r2,
    }


def shape_metrics(
    sim_t: np.ndarray, sim_p: np.ndarray, captured: Sequence[tuple[np.ndarray, np.ndarray]], band_frac: float = 0.1
) -> dict[str, float]:
    """DTW (mean aligned error, Sakoe–Chiba band), discrete Fréchet distance (on at most
    ``FRECHET_MAX_SAMPLES`` samples per segment), the speed profiles' correlation after DTW alignment and
    the peak-speed ratio (simulated over captured), over every captured segment ``(times (N,), points
    (N, 3))`` with the simulation resampled at its times; the distances are the worst segment's (m), the
    correlation the sample-weighted mean, the ratio the median over segments."""
    dtws, frs, corr_num, corr_den, peaks = [], [], 0.0, 0, []
    for t, c in captured:
        if len(t) < 2:
            continue
        x = _at(sim_t, sim_p, np.clip(t, sim_t[0], sim_t[-1]))
        d, path = dtw(x, c, band_frac)
        dtws.append(d)
        # Fréchet has no band, so its cost is N·M: on long segments it is taken on every k-th sample
        # (at most FRECHET_MAX_SAMPLES), which changes it by at most about half the thinned spacing.
        k = max(1, int(math.ceil(len(t) / FRECHET_MAX_SAMPLES)))
        frs.append(frechet(x[::k], c[::k]))
        if len(t) >= 16:
            vx = np.linalg.norm(derivatives(t, x)[0], axis=1)
            vc = np.linalg.norm(derivatives(t, c)[0], axis=1)
            a_, b_ = vx[path[:, 0]], vc[path[:, 1]]
            if a_.std() > 0 and b_.std() > 0:
                corr_num += float(np.corrcoef(a_, b_)[0, 1]) * len(t)
                corr_den += len(t)
            if vc.max() > 0:
                peaks.append(vx.max() / vc.max())
    return {
        "dtw_m": max(dtws) if dtws else math.nan,
        "frechet_m": max(frs) if frs else math.nan,
        "speed_corr": corr_num / corr_den if corr_den else math.nan,
        "peak_speed_ratio": float(np.median(peaks)) if peaks else math.nan,
    }


# ---------------------------------------------------------------------------------------------
# The upper body's posture: swivel, hand orientation, landmarks, torso, head, penetration
# ---------------------------------------------------------------------------------------------

PENETRATION_LIMIT_M = 0.005
"""A recorded frame counts as penetrating where two bodies overlap deeper than this, m."""

BODY = "body"
"""The key of the whole-body metrics beside the arms in ``results.<method>``."""


def in_span(ch: ArmChannels | BodyChannels, t0: float, t1: float) -> ArmChannels | BodyChannels:
    """The frames of ``ch`` whose capture time lies in ``[t0, t1]`` s (the simulated span)."""
    keep = (ch.time >= t0) & (ch.time <= t1)
    if isinstance(ch, ArmChannels):
        return replace(ch, time=ch.time[keep], landmarks=ch.landmarks[keep], landmarks_valid=ch.landmarks_valid[keep],
                       swivel=ch.swivel[keep], swivel_valid=ch.swivel_valid[keep],
                       hand_rotation=ch.hand_rotation[keep], hand_rotation_valid=ch.hand_rotation_valid[keep],
                       own_landmarks=None if ch.own_landmarks is None else ch.own_landmarks[keep])
    return replace(ch, time=ch.time[keep], torso=ch.torso[keep], torso_valid=ch.torso_valid[keep],
                   head=ch.head[keep], head_valid=ch.head_valid[keep])


def _same_clock(cap: ArmChannels | BodyChannels, sim: ArmChannels | BodyChannels) -> None:
    if cap.time.shape != sim.time.shape or not np.allclose(cap.time, sim.time, rtol=0.0, atol=1e-9):
        raise ValueError(f"the simulated figure ({len(sim.time)} frames) is not on the capture's clock "
                         f"({len(cap.time)} frames): take the capture's frames in the span first (in_span)")


def _median(x: np.ndarray) -> float | None:
    return float(np.median(x)) if len(x) else None


def _rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(x * x))) if len(x) else None


def arm_posture_metrics(cap: ArmChannels | None, sim: ArmChannels | None) -> dict[str, Any]:
    """One arm's posture against the capture's channels, frame by frame on the capture's clock.

    Args:
        cap: the capture's retargeted channels (:class:`ArmChannels`, torso-fixed frame), only the frames
            inside the simulated span (:func:`in_span`); None where the capture lacks the arm.
        sim: the character's own, at the same times (:func:`pipeline.sim.figure.figure_at`).

    Returns a JSON-ready dict: ``swivel_deg_median``, ``swivel_deg_rms`` (the elbow's swivel error,
    wrapped to [0, 180] deg, over the frames where both swivels are defined); ``hand_orientation_deg_median``,
    ``hand_orientation_deg_rms`` (the geodesic angle between the hand frames, deg, where both are valid);
    ``landmark_error_mm``: per landmark (:data:`ARM_LANDMARKS`) the median distance, mm;
    ``landmark_error_capture_mm``: the same at the capture's own size, the character's landmarks taken
    relative to its shoulder and divided by ``cap.scale`` against the capture's own (``cap.own_landmarks``):
    the error a capture's user reads in their subject's units. The simulation is compared synchronously (no
    time shift). A metric with no frame to compare (the capture lacks its channel) is None, never 0.
    """
    out: dict[str, Any] = {"swivel_deg_median": None, "swivel_deg_rms": None, "hand_orientation_deg_median": None,
                           "hand_orientation_deg_rms": None, "landmark_error_mm": {k: None for k in ARM_LANDMARKS},
                           "landmark_error_capture_mm": {k: None for k in ARM_LANDMARKS}}
    if cap is None or sim is None:
        return out
    _same_clock(cap, sim)
    ok = cap.swivel_valid & sim.swivel_valid
    sw = anatomy.wrapped_deg(sim.swivel[ok], cap.swivel[ok])
    out["swivel_deg_median"], out["swivel_deg_rms"] = _median(sw), _rms(sw)
    ok = cap.hand_rotation_valid & sim.hand_rotation_valid
    ang = anatomy.geodesic_deg(sim.hand_rotation[ok], cap.hand_rotation[ok])
    out["hand_orientation_deg_median"], out["hand_orientation_deg_rms"] = _median(ang), _rms(ang)
    for key, capture_scale in (("landmark_error_mm", False), ("landmark_error_capture_mm", True)):
        if capture_scale and cap.own_landmarks is None:
            continue
        err = _landmark_errors(cap, sim, capture_scale)
        for k, name in enumerate(ARM_LANDMARKS):
            e = err[:, k]
            med = _median(e[np.isfinite(e)])
            out[key][name] = None if med is None else 1000.0 * med
    return out


def _landmark_errors(cap: ArmChannels, sim: ArmChannels, capture_scale: bool = False) -> np.ndarray:
    """``(T, 4)`` m, the distance of each landmark, NaN where either side lacks it; with ``capture_scale``,
    at the capture's size (see :func:`arm_posture_metrics`)."""
    ok = cap.landmarks_valid & sim.landmarks_valid
    if capture_scale:
        diff = (sim.landmarks - sim.landmarks[:, :1]) / cap.scale - cap.own_landmarks
    else:
        diff = sim.landmarks - cap.landmarks
    d = np.linalg.norm(np.where(ok[..., None], diff, np.nan), axis=-1)
    return np.where(ok, d, np.nan)


def body_metrics(
    cap_arms: dict[str, ArmChannels], sim_arms: dict[str, ArmChannels],
    cap_body: BodyChannels | None, sim_body: BodyChannels | None, penetration_m: np.ndarray | None,
) -> dict[str, Any]:
    """The whole upper body against the capture, on the capture's clock (the frames in the simulated span).

    Args:
        cap_arms, sim_arms: side -> :class:`ArmChannels`, as for :func:`arm_posture_metrics` (every arm
            of the capture with landmarks counts, on the same clock).
        cap_body, sim_body: the torso relative to the pelvis and the head relative to the torso
            (:class:`BodyChannels`); None where the capture has neither.
        penetration_m: ``(S,)`` m, per recorded simulation frame the deepest body-body penetration
            (0 where none), or None where the simulation did not measure it.

    Returns a JSON-ready dict: ``mpjpe_mm`` (per frame the mean distance over the arms' valid landmarks,
    shoulder, elbow, wrist and hand, on the character's bone lengths in the torso-fixed frame; its mean
    over the frames with any, mm); ``mpjpe_capture_mm`` (the same at the capture's own size, see
    :func:`arm_posture_metrics`); ``torso_deg_median`` and ``head_deg_median`` (geodesic angles, deg,
    over the valid frames); ``penetration_frames_frac`` (the share of recorded frames penetrating deeper
    than :data:`PENETRATION_LIMIT_M`) and ``penetration_max_mm``. What cannot be compared is None, never 0.
    """
    out: dict[str, Any] = {"mpjpe_mm": None, "mpjpe_capture_mm": None, "torso_deg_median": None,
                           "head_deg_median": None, "penetration_frames_frac": None, "penetration_max_mm": None}
    for key, capture_scale in (("mpjpe_mm", False), ("mpjpe_capture_mm", True)):
        times, errs = [], []
        for side, cap in cap_arms.items():
            if side in sim_arms and not (capture_scale and cap.own_landmarks is None):
                _same_clock(cap, sim_arms[side])
                times.append(np.repeat(cap.time, 4))
                errs.append(_landmark_errors(cap, sim_arms[side], capture_scale).ravel())
        if errs:
            # Frames are matched by their time, so arms on clocks of their own still pool per frame.
            t, e = np.concatenate(times), np.concatenate(errs)
            ok = np.isfinite(e)
            frames, inverse = np.unique(t[ok], return_inverse=True)
            if len(frames):
                total = np.bincount(inverse, weights=e[ok], minlength=len(frames))
                count = np.bincount(inverse, minlength=len(frames))
                out[key] = 1000.0 * float(np.mean(total / count))
    if cap_body is not None and sim_body is not None:
        _same_clock(cap_body, sim_body)
        for key in ("torso", "head"):
            ok = getattr(cap_body, f"{key}_valid") & getattr(sim_body, f"{key}_valid")
            out[f"{key}_deg_median"] = _median(anatomy.geodesic_deg(getattr(sim_body, key)[ok], getattr(cap_body, key)[ok]))
    out.update(penetration_metrics(penetration_m))
    return out


def finger_metrics(cap: FingerChannels | None, sim_t: np.ndarray, sim_q: np.ndarray | None) -> dict[str, Any]:
    """``finger_deg_median``: per captured frame inside the simulated span, the mean absolute error (degrees)
    over the finger angles the capture has on that frame, then the median over those frames; ``null``
    (None) where the capture has no fingers.

    Args:
        cap: the captured finger angles (``(T, 5, 4)`` rad, :class:`FingerChannels`), or None.
        sim_t: ``(S,)`` s, the simulation's recorded times (the capture's clock).
        sim_q: ``(S, 20)`` rad, the hand's finger DoFs at those times, in the channels' order (per finger its
            :data:`pipeline.canonical.FINGER_JOINTS`); None (a character without fingers) gives ``null``.
    """
    if cap is None or sim_q is None or len(sim_t) < 2:
        return {"finger_deg_median": None}
    t = np.asarray(cap.time, dtype=np.float64)
    inside = (t >= sim_t[0]) & (t <= sim_t[-1])
    q = np.stack([np.interp(t[inside], sim_t, sim_q[:, j]) for j in range(sim_q.shape[1])], axis=1)
    valid = cap.valid[inside].reshape(int(inside.sum()), -1)
    err = np.abs(q - np.nan_to_num(cap.angles[inside].reshape(valid.shape)))
    n = valid.sum(axis=1)
    per_frame = np.where(n > 0, (err * valid).sum(axis=1) / np.maximum(n, 1), np.nan)
    return {"finger_deg_median": _median(np.degrees(per_frame[n > 0]))}


def penetration_metrics(penetration_m: np.ndarray | None) -> dict[str, float | None]:
    """``penetration_frames_frac`` and ``penetration_max_mm`` of ``(S,)`` per-frame penetration depths, m
    (NaN where self-collision is off: not measured); both None where no frame was measured."""
    p = np.asarray([] if penetration_m is None else penetration_m, dtype=np.float64)
    p = p[np.isfinite(p)]
    if len(p) == 0:
        return {"penetration_frames_frac": None, "penetration_max_mm": None}
    return {"penetration_frames_frac": float(np.mean(p > PENETRATION_LIMIT_M)),
            "penetration_max_mm": 1000.0 * float(np.max(p))}
