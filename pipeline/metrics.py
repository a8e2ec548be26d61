"""How closely a simulated end-point path follows the captured one (dsmc.md 6.2).

Arrays: times ``(N,)`` s on the capture's clock; points ``(N, 3)`` m in the character's world frame.
The captured path is compared at its own sample times, with the simulated path (recorded at a fixed
rate) interpolated linearly there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

LAG_MAX_S = 0.3
"""Largest timing shift searched by the lag-compensated RMSE, s (dsmc.md 6.2)."""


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
) -> dict[str, Any]:
    """One arm, one method: path errors against every captured segment ``(times (N,), points (N, 3))``
    together, and the via-point scores of the tracker's ``targets`` records.

    Returns a JSON-ready dict: ``rmse_m`` (synchronous), ``rmse_lag_m`` and ``lag_s`` (lag-compensated),
    ``rmse_lag_rel`` (over the arm length), ``max_error_m``, ``samples``, ``targets``, ``targets_reached``
    (closest approach while active within ``reached_rel`` of the arm length), ``targets_reached_frac``,
    ``via_error_mean_m``, ``via_error_max_m`` and ``via_timing_error_mean_s`` (closest approach time
    minus target time).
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
    return out
