"""Task-priority damped least squares: the hand orientation and the elbow swivel in the null space of the hand position.

Both methods rank the arm's tasks the same way (hand position, then hand orientation, then elbow swivel)
and share this algebra; they differ in where the Jacobians come from: DART's analytic ones for the
baseline (:class:`pipeline.sim.control.JacobianDirection`), a local regression on what the character
sensed while exploring its own arm for the DSMC (:class:`pipeline.sim.dsmc.DSMCDirection`).

The recursion (Siciliano & Slotine 1991; Baerlocher & Boulic 2004): with ``P_0 = I - J_1^+ J_1`` the
projector onto the primary task's null space and ``dq_1`` the primary's step (whatever chose it),
each lower task i adds ``(J_i P_(i-1))^#_lambda (w_i - J_i dq_(i-1))`` and narrows the projector,
``P_i = P_(i-1) - (J_i P_(i-1))^+ (J_i P_(i-1))``: exact pseudo-inverses for the projectors (so they
stay projectors), damped ones (``^#_lambda``) for the steps (so they stay bounded near singularities).

Arrays: Jacobians ``(m, n)`` per arm coordinate; steps ``(n,)`` rad; task errors ``(m,)`` in the
task's units (rad for orientation and swivel).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

RCOND = 1e-3
"""Singular values below this fraction of the largest are left out of the projectors' pseudo-inverses."""


def damped_pinv(J: np.ndarray, lam: float) -> np.ndarray:
    """``J^T (J J^T + lam^2 I)^-1``, ``(n, m)`` for ``J`` ``(m, n)``."""
    a = J @ J.T
    a.flat[:: a.shape[0] + 1] += lam * lam
    return J.T @ np.linalg.inv(a)


def null_projector(J: np.ndarray) -> np.ndarray:
    """``(n, n)``: ``I - J^+ J``, the projector onto the null space of ``J`` ``(m, n)``."""
    return np.eye(J.shape[1]) - np.linalg.pinv(J, rcond=RCOND) @ J


def secondary_step(
    J1: np.ndarray, dq1: np.ndarray, tasks: Sequence[tuple[np.ndarray, np.ndarray]], lam: float, max_step: float
) -> np.ndarray:
    """The lower-priority tasks' joint step ``(n,)`` rad, added to the primary's ``dq1`` ``(n,)``.

    Args:
        J1: ``(3, n)`` the primary (hand position) task's Jacobian.
        dq1: ``(n,)`` rad, the primary's step this iteration (zero when it is done).
        tasks: in priority order, ``(J (m, n), w (m,))``: each task's Jacobian and the change it asks for
            this step (its error times its gain).
        lam: the damping of the steps' pseudo-inverses (in the tasks' units, rad).
        max_step: rad: the step is scaled down to at most this norm.
    """
    P = null_projector(J1)
    dq = np.array(dq1, dtype=np.float64)
    for J, w in tasks:
        JP = J @ P
        dq = dq + damped_pinv(JP, lam) @ (w - J @ dq)
        P = P - np.linalg.pinv(JP, rcond=RCOND) @ JP
    step = dq - dq1
    norm = math.sqrt(float(step @ step))
    return step * (max_step / norm) if norm > max_step else step


def rotation_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``(3,)`` rad: ``log(R_target R^T)``, the rotation vector (world frame) taking ``R`` to ``R_target``."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R_target @ R.T).as_rotvec()


def wrap(a: float) -> float:
    """An angle (rad) wrapped to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))
