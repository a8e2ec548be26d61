"""The path follower's arithmetic at the physics rate, compiled (numba): the one module that imports numba.

Why compiled: after each of DART's steps the CPU's caches hold DART's code and data, and every numpy call on
the follower's ~20-vectors then costs 2-3 us instead of its 0.5-1 us in a warm loop. The follower made about
thirty of them a step (the state check, the errors, the integral and its bound, the acceleration, the
torques' scatter and their limits' check): some 40 us of a ~150 us step, where DART's step is ~75 us and its
recursive Newton-Euler pass ~25 us. Here they are two calls, with the same floating-point operations in the
same order as numpy's, so the tracks are the same bit for bit (``tests/test_kernels.py`` checks both kernels
against the numpy expressions they replace).

Arrays: ``(n_dofs,)`` in DART's DoF order, or ``(m,)`` over the follower's driven DoFs (``dofs``, indices
into the former); rad, rad/s, rad/s^2, N·m as named. Everything is float64 (int64 for ``dofs``), C-contiguous.
The compiled code is cached beside this file (numba's ``cache=True``, keyed on this file's source), so a
process loads it instead of compiling it again.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["driven_torques", "follower_accelerations"]


@njit(cache=True, nogil=True)
def follower_accelerations(k, q_all, qd_all, watched, max_speed2, q_d, qd_d, qdd_d, dofs, integral, i_lower, i_upper,
                           kp, kd, ki, dt, acc, e):  # pragma: no cover - compiled; tests/test_kernels.py runs it
    """The computed-torque law's accelerations at step ``k``; False where the state fails its check.

    Args:
        k: the step, a row of ``q_d``, ``qd_d``, ``qdd_d`` ``(n_steps + 1, m)``: the desired positions (rad),
            velocities (rad/s) and accelerations (rad/s^2) of the driven DoFs.
        q_all, qd_all: ``(n_dofs,)`` the state, rad and rad/s.
        watched: ``(n_dofs,)`` 1.0 where a DoF's speed counts (``Character.speed_watched``), else 0.0.
        max_speed2: the square of the speed (rad/s) past which the simulation counts as diverged.
        dofs: ``(m,)`` int64, the driven DoFs.
        integral: ``(m,)`` rad·s, the PID's integral, advanced by ``e dt`` and bounded to
            ``[i_lower, i_upper]`` ``(m,)`` in place.
        kp, kd, ki, dt: ``(m,)`` the gains per unit inertia (1/s^2, 1/s, 1/s^3) and the time step (s).
        acc: ``(n_dofs,)`` rad/s^2, written at ``dofs``: ``qdd_d + kd ed + kp e + ki integral`` (the others
            are left as they are: zero in the follower).
        e: ``(m,)`` rad, written: the position errors ``q_d - q``.

    Returns False, with nothing written, where the state is not finite or ``|| watched * qd || ^ 2`` exceeds
    ``max_speed2`` (the caller then names the culprit: :func:`pipeline.sim.fast.check_state`).
    """
    speed2 = 0.0
    total = 0.0
    for i in range(q_all.size):
        v = qd_all[i] * watched[i]
        speed2 += v * v
        total += q_all[i]
    if not (speed2 <= max_speed2 and math.isfinite(total)):
        return False
    for j in range(dofs.size):
        d = dofs[j]
        ej = q_d[k, j] - q_all[d]
        edj = qd_d[k, j] - qd_all[d]
        ij = min(max(integral[j] + ej * dt[j], i_lower[j]), i_upper[j])
        integral[j] = ij
        e[j] = ej
        acc[d] = qdd_d[k, j] + kd[j] * edj + kp[j] * ej + ki[j] * ij
    return True


@njit(cache=True, nogil=True)
def driven_torques(forces, dofs, tau_max):  # pragma: no cover - compiled; tests/test_kernels.py runs it
    """``(tau (n_dofs,), saturated)``: ``forces`` ``(n_dofs,)`` N·m kept at the driven ``dofs`` ``(m,)`` and zero
    elsewhere, and whether any of them exceeds its limit ``tau_max`` ``(m,)`` N·m in magnitude."""
    tau = np.zeros(forces.size)
    saturated = False
    for j in range(dofs.size):
        d = dofs[j]
        f = forces[d]
        tau[d] = f
        if abs(f) > tau_max[j]:
            saturated = True
    return tau, saturated


def _warm() -> None:
    """Call both kernels once on the follower's argument types, so that numba's first-call set-up (its runtime,
    then the cached code: about 0.4 s) is paid where this module is imported, not inside the first track."""
    n, m = 2, 1
    f64, i64 = np.zeros(n), np.zeros(m, dtype=np.int64)
    follower_accelerations(0, f64, f64, np.ones(n), 1.0, np.zeros((1, m)), np.zeros((1, m)), np.zeros((1, m)), i64,
                           np.zeros(m), -np.ones(m), np.ones(m), np.ones(m), np.ones(m), np.ones(m), np.ones(m),
                           np.zeros(n), np.zeros(m))
    driven_torques(f64, i64, np.ones(m))


_warm()
