"""A model arm's anatomy read from its joints: shoulder centre, elbow, reach, radial axis, and the two arms' mirror.

A robot's arm is a chain of revolute joints whose axes need not meet: the H1-2's shoulder pitch, roll and
yaw axes pass within a few centimetres of one point, and its elbow cannot straighten. What the pipeline
assumes of a human arm is measured on the model instead:

* the **shoulder centre**: the point nearest (least squares) to the axes of the joints before the elbow
  (a multi-DoF joint counts as its centre), fixed on the shoulder body;
* the **elbow**: the first joint whose axis does not pass near the shoulder joints' common point (the
  least-squares residual of the joints so far exceeds :data:`ELBOW_RESIDUAL` of the chain's length);
* the **reach** (the arm length the paths are scaled to and the metrics are relative to): the farthest the
  end point gets from the shoulder centre within the joint limits (sampled, then climbed);
* the **radial axis** of the hand, where the file does not give one (:func:`radial_axis`);
* the **mirror**: per DoF the sign ``S`` for which the left arm at ``S q`` is the mirror image of the right
  arm at ``q`` about the sagittal plane (:func:`mirror_signs`), so one learned map serves both.

Points ``(3,)`` m and axes in the world frame (the torso-fixed frame at the neutral posture).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

ELBOW_RESIDUAL = 0.1
"""Share of the arm's chain length by which a joint's axis must miss the shoulder joints' common point to be the elbow."""

MIRROR_TOLERANCE_M = 2e-3
"""The left arm's end point at ``S q`` must be within this of the right arm's mirrored, over random postures
(a URDF's rounded origins and axes, ``0.2618`` against ``-0.26180``, leave the arms mirror images to a few
hundredths of a millimetre; a map's own error is centimetres)."""

MIRROR_AXIS_TOLERANCE = 1e-3
"""The components of a left DoF's axis must match its mirrored right one's within this."""

REACH_SAMPLES = 4096
"""Random postures sampled for the reach, before the best few climb to the farthest point."""


def joint_axis(joint: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """A joint's centre ``(3,)`` m and, for a revolute joint, its unit axis ``(3,)`` (world, current posture);
    None for a joint of several DoFs (it pins a point: its centre)."""
    child = joint.getChildBodyNode()
    T = child.getWorldTransform().matrix() @ joint.getTransformFromChildBodyNode().matrix()
    centre = T[:3, 3].copy()
    if joint.getType() == "RevoluteJoint":
        a = T[:3, :3] @ np.asarray(joint.getAxis(), float)
        return centre, a / np.linalg.norm(a)
    return centre, None


def nearest_point(items: Sequence[tuple[np.ndarray, np.ndarray | None]], anchor: np.ndarray) -> tuple[np.ndarray, float]:
    """The point nearest (least squares) to the lines ``(point, axis)`` and points ``(point, None)`` of ``items``,
    pulled weakly towards ``anchor`` where they leave it undetermined (parallel or single axes); and the
    largest distance from it to one of them, m."""
    A = 1e-6 * np.eye(3)
    b = 1e-6 * np.asarray(anchor, float)
    for c, a in items:
        P = np.eye(3) if a is None else np.eye(3) - np.outer(a, a)
        A += P
        b += P @ c
    p = np.linalg.solve(A, b)
    far = 0.0
    for c, a in items:
        d = p - c
        if a is not None:
            d = d - (d @ a) * a
        far = max(far, float(np.linalg.norm(d)))
    return p, far


def elbow_index(joints: Sequence[Any], chain_length: float) -> int:
    """The index in ``joints`` (the arm's, shoulder first, at the current posture) of its elbow joint: the
    first whose axis misses the earlier joints' common point; -1 where none does (a 1- or 2-joint arm)."""
    items = [joint_axis(j) for j in joints]
    for k in range(1, len(items) - 1 if len(items) > 2 else len(items)):
        _, far = nearest_point(items[: k + 1], items[0][0])
        if far > ELBOW_RESIDUAL * chain_length:
            return k
    return -1


def shoulder_centre(joints: Sequence[Any], elbow: int) -> np.ndarray:
    """``(3,)`` m, world: the point nearest the axes of the joints before the elbow (the first joint's
    centre where it alone is before it, or where it has several DoFs)."""
    items = [joint_axis(j) for j in joints[: max(elbow, 1)]]
    return nearest_point(items, items[0][0])[0]


def reach(fk_many: Callable[[np.ndarray], np.ndarray], centre: np.ndarray, lower: np.ndarray, upper: np.ndarray,
          seed: int = 0) -> float:
    """m: the farthest the end point (``fk_many``: ``(N, n)`` rad -> ``(N, 3)`` m) gets from ``centre`` within
    ``[lower, upper]``: the best of :data:`REACH_SAMPLES` seeded random postures, each of the best 8 then
    climbing by finite-difference gradient steps (halved when they stop gaining). Deterministic."""
    rng = np.random.default_rng(seed)
    n = len(lower)
    Q = rng.uniform(lower, upper, size=(REACH_SAMPLES, n))
    Q[0] = np.clip(0.0, lower, upper)

    def dist(X: np.ndarray) -> np.ndarray:
        return np.linalg.norm(fk_many(X) - centre, axis=1)

    d = dist(Q)
    best = np.argsort(d)[-8:]
    q, dq = Q[best], d[best]
    step = np.full(len(q), 0.2)
    h = 1e-5
    for _ in range(60):
        probe = np.repeat(q, n, axis=0) + h * np.tile(np.eye(n), (len(q), 1))
        grad = ((dist(np.clip(probe, lower, upper)) - np.repeat(dq, n)) / h).reshape(len(q), n)
        norm = np.linalg.norm(grad, axis=1, keepdims=True)
        cand = np.clip(q + step[:, None] * grad / np.maximum(norm, 1e-12), lower, upper)
        dc = dist(cand)
        up = dc > dq
        q[up], dq[up] = cand[up], dc[up]
        step[~up] *= 0.5
        if step.max() < 1e-4:
            break
    return float(max(dq.max(), d.max()))


def radial_axis(end_R: np.ndarray, wrist: np.ndarray, end: np.ndarray, elbow: np.ndarray) -> np.ndarray:
    """``(3,)`` unit, in the end body's frame (its world rotation ``end_R`` ``(3, 3)``): the hand's radial direction
    at the arm's zero posture, a quarter turn from the forearm (wrist -> end point, or elbow -> end point
    where those coincide) towards the front and up in the sagittal x-z plane, made orthogonal to it: a
    hanging forearm has its thumb forward, one held forward its thumb up (the built-in hand's convention)."""
    f = end - wrist
    if np.linalg.norm(f) < 1e-3:
        f = end - elbow
    f = f / max(np.linalg.norm(f), 1e-12)
    r = np.array([-f[2], 0.0, f[0]])
    if np.linalg.norm(r) < 1e-6:  # a forearm along the side axis: forward
        r = np.array([1.0, 0.0, 0.0])
    r = r - (r @ f) * f
    r /= np.linalg.norm(r)
    return end_R.T @ r


def mirror_signs(axes_left: Sequence[np.ndarray | None], axes_right: Sequence[np.ndarray | None],
                 check: Callable[[np.ndarray], float]) -> np.ndarray | None:
    """``(n,)`` of +-1: the left arm at ``S q`` mirrors the right at ``q`` (about the sagittal x-z plane), from
    the DoFs' axes at the zero posture (per DoF, world; None for a DoF of a multi-DoF joint, whose
    coordinates mirror unchanged, as the built-in's). A rotation about ``a`` mirrors to one about
    ``-M a`` (M = diag(1, -1, 1)): the sign is +1 where the left axis is ``-M a_right``, -1 where it is
    ``M a_right``. ``check(S)`` -> the largest end-point mismatch, m, over postures; None where the axes
    match neither way or the mismatch exceeds :data:`MIRROR_TOLERANCE_M` (the arms are no mirror images)."""
    if len(axes_left) != len(axes_right):
        return None
    M = np.array([1.0, -1.0, 1.0])
    signs = np.ones(len(axes_left))
    for k, (a, b) in enumerate(zip(axes_left, axes_right, strict=True)):
        if (a is None) != (b is None):
            return None
        if a is None:
            continue
        if np.allclose(a, -M * b, atol=MIRROR_AXIS_TOLERANCE):
            signs[k] = 1.0
        elif np.allclose(a, M * b, atol=MIRROR_AXIS_TOLERANCE):
            signs[k] = -1.0
        else:
            return None
    err = check(signs)
    return signs if math.isfinite(err) and err <= MIRROR_TOLERANCE_M else None
