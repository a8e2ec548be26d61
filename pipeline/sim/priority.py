"""Task-priority damped least squares: the hand orientation and the elbow swivel in the null space of the hand position.

Both methods rank the arm's tasks the same way (hand position, then hand orientation, then elbow swivel)
and share this algebra; they differ in where the Jacobians come from: DART's analytic ones for the
baseline (:class:`pipeline.sim.control.JacobianDirection`), a local regression on what the character
sensed while exploring its own arm for the DSMC (:class:`pipeline.sim.dsmc.DSMCDirection`).

The recursion (Siciliano & Slotine 1991; Baerlocher & Boulic 2004): with ``P_0 = I - J_1^+ J_1`` the
projector onto the primary task's null space and ``dq_1`` the primary's step (whatever chose it),
each lower task i adds ``(J_i P_(i-1))^#_lambda (w_i - J_i dq_(i-1))`` and narrows the projector,
``P_i = P_(i-1) - (J_i P_(i-1))^+ (J_i P_(i-1))``: exact pseudo-inverses for the projectors (so they
stay projectors), damped ones (``^#_lambda``) for the steps (so they stay bounded near singularities),
both from one SVD of ``J_i P_(i-1)``.

Arrays: Jacobians ``(m, n)`` per arm coordinate; steps ``(n,)`` rad; task errors ``(m,)`` in the
task's units (rad for orientation and swivel).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

RCOND = 1e-3
"""Singular values below this fraction of the largest are left out of the projectors' pseudo-inverses."""


class PriorityStep:
    """The lower tasks' step for fixed Jacobians (one planned sample's): the SVDs are taken once, each
    iteration's step is then a few matrix-vector products.

    Args:
        J1: ``(3, n)`` the primary (hand position) task's Jacobian.
        tasks: in priority order, each task's Jacobian ``(m, n)``.
        lam: the damping of the steps' pseudo-inverses (in the tasks' units, rad).
    """

    def __init__(self, J1: np.ndarray, tasks: Sequence[np.ndarray], lam: float):
        n = J1.shape[1]
        P = np.eye(n) - _pinv_projection(J1)
        self.J = [np.asarray(J, dtype=np.float64) for J in tasks]
        self.inverses = []
        for J in self.J:
            JP = J @ P
            U, sv, Vt = np.linalg.svd(JP, full_matrices=False)
            self.inverses.append((Vt.T * (sv / (sv * sv + lam * lam))) @ U.T)
            keep = sv > RCOND * max(float(sv[0]), 1e-300)
            P = P - Vt[keep].T @ Vt[keep]

    def step(self, dq1: np.ndarray, w: Sequence[np.ndarray], max_step: float) -> np.ndarray:
        """The lower tasks' joint step ``(n,)`` rad, to add to the primary's ``dq1`` ``(n,)``: ``w`` per task
        ``(m,)``, the change it asks for this step (its error times its gain; zero holds it where it is);
        the step is scaled down to at most ``max_step`` rad."""
        dq = dq1
        for J, Jp, wi in zip(self.J, self.inverses, w, strict=True):
            dq = dq + Jp @ (wi - J @ dq)
        step = dq - dq1
        norm = math.sqrt(float(step @ step))
        return step * (max_step / norm) if norm > max_step else step


def _pinv_projection(J: np.ndarray) -> np.ndarray:
    """``(n, n)``: ``J^+ J``, the projector onto the row space of ``J`` ``(m, n)`` (tiny singular values left out)."""
    _, sv, Vt = np.linalg.svd(J, full_matrices=False)
    keep = sv > RCOND * max(float(sv[0]), 1e-300)
    return Vt[keep].T @ Vt[keep]


def rotation_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``(3,)`` rad: ``log(R_target R^T)``, the rotation vector (world frame) taking ``R`` to ``R_target``."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = (R_target @ R.T).tolist()
    c = max(-1.0, min(1.0, 0.5 * (a00 + a11 + a22 - 1.0)))
    th = math.acos(c)
    v = np.array([a21 - a12, a02 - a20, a10 - a01])
    sn = math.sin(th)
    if sn > 1e-6:
        return v * (th / (2.0 * sn))
    if th < 1.0:
        return 0.5 * v
    # Near a half turn: the axis from the symmetric part (the antisymmetric one vanishes).
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R_target @ R.T).as_rotvec()


def wrap(a: float) -> float:
    """An angle (rad) wrapped to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))
