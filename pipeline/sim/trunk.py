"""The built-in trunk's joints (waist, neck) and their joint targets from the retargeted torso and head channels.

The waist turns the torso in the pelvis frame and the neck the head in the torso frame, each an
EulerJoint in the frame :data:`pipeline.sim.builder.TRUNK_AXES`; every body frame of the built-in
character is parallel to the world at the zero posture, as are the anatomical frames of
:mod:`pipeline.anatomy` on a character standing there, so a captured relative rotation (a
:class:`~pipeline.canonical.BodyChannels` row) is the joint's rotation itself.

Arrays: rotations ``(T, 3, 3)``; joint coordinates ``(T, 3)`` rad in the joint's DoF order (flexion,
lateral bending, axial rotation); times s on the capture's clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.canonical import BodyChannels, readonly
from pipeline.signal_filters import zero_phase_lowpass

BODY_FILTER_ORDER = 2
"""Butterworth order of the trunk targets' zero-phase low-pass (as the planned joint paths')."""


@dataclass(frozen=True, eq=False)
class TrunkJoint:
    """One trunk joint as the controllers see it. Angles in radians.

    Attributes:
        name: ``"waist"`` or ``"neck"``.
        dofs: ``(3,)`` int64 indices into the skeleton's coordinates.
        dof_names: its three DoF names.
        lower, upper, neutral, torque_limits: ``(3,)`` float64, rad and N·m.
        axes: ``(3, 3)`` the joint frame in the parent body's frame (the child's rotation in its parent
            is ``axes @ R_xyz(q) @ axes.T``).
    """

    name: str
    dofs: np.ndarray
    dof_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    neutral: np.ndarray
    torque_limits: np.ndarray
    axes: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "dofs", readonly(self.dofs, np.int64))
        for key in ("lower", "upper", "neutral", "torque_limits", "axes"):
            object.__setattr__(self, key, readonly(getattr(self, key), np.float64))

    def coordinates(self, R: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
        """``(T, 3)`` rad: the joint's coordinates for child-in-parent rotations ``R`` ``(T, 3, 3)``,
        clipped to the limits; the neutral posture where ``valid`` ``(T,)`` is False or ``R`` not finite."""
        R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
        ok = np.isfinite(R).all(axis=(1, 2))
        if valid is not None:
            ok &= np.asarray(valid, dtype=bool)
        q = np.broadcast_to(self.neutral, (len(R), 3)).copy()
        if ok.any():
            local = self.axes.T @ R[ok] @ self.axes
            q[ok] = Rotation.from_matrix(local).as_euler("XYZ")  # intrinsic X, Y, Z: EulerJoint's XYZ order
        return np.clip(q, self.lower, self.upper)

    def rotation(self, q: np.ndarray) -> np.ndarray:
        """``(T, 3, 3)``: the child's rotation in its parent at coordinates ``q`` ``(T, 3)`` rad."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, 3)
        return self.axes @ Rotation.from_euler("XYZ", q).as_matrix() @ self.axes.T


def body_targets(joints: dict[str, TrunkJoint], body: BodyChannels | None, times: np.ndarray,
                 cutoff_hz: float, held: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The body's desired positions, velocities and accelerations at ``times`` ``(S,)`` s: the trunk joints',
    then the held DoFs' (``held`` ``(k,)`` rad, ``Character.neutral[Character.held_dofs]``: a robot's legs and
    waist, held still), in ``Character.body_dofs`` order.

    Each ``(S, 3 * len(joints) + k)``, the trunk in the order of ``joints`` (waist then neck). The waist follows
    ``body.torso``, the neck ``body.head``; where a row is invalid (or ``body`` is None) the joint's
    target is its neutral posture. The coordinates are low-passed (zero phase, ``cutoff_hz`` at the
    capture's rate) and clipped to the limits, then sampled by a cubic spline; before the first and
    after the last frame the target holds at rest.
    """
    times = np.asarray(times, dtype=np.float64)
    parts = []
    for name, joint in joints.items():
        if body is None or len(body.time) == 0:
            q = np.broadcast_to(joint.neutral, (len(times), 3)).copy()
            parts.append((q, np.zeros_like(q), np.zeros_like(q)))
            continue
        R, valid = (body.torso, body.torso_valid) if name == "waist" else (body.head, body.head_valid)
        tb = np.asarray(body.time, dtype=np.float64)
        qb = joint.coordinates(R, valid)
        if len(tb) > 1:
            rate = 1.0 / float(np.median(np.diff(tb)))
            qb, smoothed = zero_phase_lowpass(qb, rate, cutoff_hz, BODY_FILTER_ORDER)
            if smoothed:
                qb = np.clip(qb, joint.lower, joint.upper)
        parts.append(sample_held(tb, qb, times))
    if held is not None and len(held):
        q = np.broadcast_to(np.asarray(held, dtype=np.float64), (len(times), len(held))).copy()
        parts.append((q, np.zeros_like(q), np.zeros_like(q)))
    if not parts:
        z = np.zeros((len(times), 0))
        return z, z, z
    return tuple(np.concatenate([p[j] for p in parts], axis=1) for j in range(3))  # type: ignore[return-value]


def sample_held(tb: np.ndarray, qb: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(q, qd, qdd)`` at ``t`` ``(S,)`` s of joint targets ``qb`` ``(T, k)`` rad at ``tb`` ``(T,)`` s: a clamped
    cubic spline, held at rest (the end values, zero rates) outside ``[tb[0], tb[-1]]``."""
    if len(tb) < 2:
        q = np.broadcast_to(qb[0], (len(t), qb.shape[1])).copy()
        return q, np.zeros_like(q), np.zeros_like(q)
    from scipy.interpolate import CubicSpline

    sp = CubicSpline(tb, qb, axis=0, bc_type="clamped")
    held = np.clip(t, tb[0], tb[-1])
    inside = ((t >= tb[0]) & (t <= tb[-1]))[:, None]
    return sp(held), np.where(inside, sp(held, 1), 0.0), np.where(inside, sp(held, 2), 0.0)
