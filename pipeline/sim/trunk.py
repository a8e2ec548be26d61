"""The trunk's joints (a waist, a neck) and their joint targets from the retargeted torso and head channels.

The waist turns the torso in the pelvis and the neck the head in the torso. A captured relative rotation (a
:class:`~pipeline.canonical.BodyChannels` row, in the anatomical frames of :mod:`pipeline.anatomy`) is taken as
the child body's rotation in its parent relative to the zero posture, in the character's world frame there:
the anatomical frames of a character standing at its zero posture, facing +X with its left on +Y, Z up, are
parallel to the world. A joint's DoFs turn the child about their axes in that frame, pelvis side first, so
the rotation at coordinates ``q`` is the product of exponentials ``exp(a_1 q_1) ... exp(a_k q_k)``:

* the built-in character's waist and neck (pipeline/sim/builder.py): one EulerJoint each, its three axes the
  frame :data:`pipeline.sim.builder.TRUNK_AXES` (every body frame of the built-in character is parallel to the
  world at the zero posture), decomposed by the joint's own intrinsic XYZ Euler angles;
* a model file's ``waist:`` / ``neck:`` (:func:`model_trunk`): 1-3 of the robot's revolute joints, their
  axes read from the model (DART) at the zero posture, decomposed by :func:`joint_angles` (exact for three
  joints where the rotation is within their reach; for fewer, the closest rotation they can make).

Arrays: rotations ``(T, 3, 3)``; joint coordinates ``(T, k)`` rad in the joint's DoF order (the built-in's:
flexion, lateral bending, axial rotation); times s on the capture's clock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.canonical import BodyChannels, readonly
from pipeline.errors import ConfigError
from pipeline.signal_filters import zero_phase_lowpass

BODY_FILTER_ORDER = 2
"""Butterworth order of the trunk targets' zero-phase low-pass (as the planned joint paths')."""

CHANNELS = {"waist": "torso", "neck": "head"}
"""Which retargeted channel (:class:`~pipeline.canonical.BodyChannels` field) each trunk joint follows."""

MAX_JOINTS = 3
"""A model's waist or neck is 1 to this many revolute joints (three make any rotation)."""

_PARALLEL_COS = 1.0 - 1e-9
"""Successive axes this close to parallel turn about one line: the chain would have a DoF too few."""


@dataclass(frozen=True, eq=False)
class TrunkJoint:
    """One trunk joint (a waist or a neck: the built-in EulerJoint or a model's 1-3 revolute joints) as the
    controllers see it. Angles in radians.

    Attributes:
        name: ``"waist"`` or ``"neck"``.
        dofs: ``(k,)`` int64 indices into the skeleton's coordinates, pelvis (torso) side first.
        dof_names: its ``k`` DoF names.
        lower, upper, neutral, torque_limits: ``(k,)`` float64, rad and N·m (the model's own limits).
        axes: ``(3, k)`` column ``i`` the axis of DoF ``i`` in the world at the zero posture (the child's
            rotation in its parent is ``exp(axes[:, 0] q_0) ... exp(axes[:, k-1] q_{k-1})``). For the built-in
            EulerJoint the joint's frame in its parent (``axes @ R_xyz(q) @ axes.T``), the same product.
        parent, child: the bodies it turns the child in (the pelvis and the torso for a waist, the torso and
            the head for a neck).
        euler: the built-in EulerJoint: its three orthonormal axes are decomposed by their intrinsic XYZ
            Euler angles (scipy), the others by :func:`joint_angles`.
    """

    name: str
    dofs: np.ndarray
    dof_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    neutral: np.ndarray
    torque_limits: np.ndarray
    axes: np.ndarray
    parent: str = ""
    child: str = ""
    euler: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "dofs", readonly(self.dofs, np.int64))
        for key in ("lower", "upper", "neutral", "torque_limits", "axes"):
            object.__setattr__(self, key, readonly(getattr(self, key), np.float64))
        k = len(self.dofs)
        if self.axes.shape != (3, k) or any(getattr(self, a).shape != (k,) for a in ("lower", "upper", "neutral", "torque_limits")):
            raise ValueError(f"trunk joint {self.name}: axes must be (3, {k}) and the per-DoF arrays ({k},)")
        if self.euler and k != 3:
            raise ValueError(f"trunk joint {self.name}: an EulerJoint has 3 DoFs, got {k}")

    def coordinates(self, R: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
        """``(T, k)`` rad: the joint's coordinates for child-in-parent rotations ``R`` ``(T, 3, 3)``,
        clipped to the limits; the neutral posture where ``valid`` ``(T,)`` is False or ``R`` not finite."""
        R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
        ok = np.isfinite(R).all(axis=(1, 2))
        if valid is not None:
            ok &= np.asarray(valid, dtype=bool)
        q = np.broadcast_to(self.neutral, (len(R), len(self.dofs))).copy()
        if ok.any():
            if self.euler:
                local = self.axes.T @ R[ok] @ self.axes
                q[ok] = Rotation.from_matrix(local).as_euler("XYZ")  # intrinsic X, Y, Z: EulerJoint's XYZ order
            else:
                q[ok] = joint_angles(self.axes, R[ok], self.lower, self.upper)
        return np.clip(q, self.lower, self.upper)

    def rotation(self, q: np.ndarray) -> np.ndarray:
        """``(T, 3, 3)``: the child's rotation in its parent at coordinates ``q`` ``(T, k)`` rad."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, len(self.dofs))
        if self.euler:
            return self.axes @ Rotation.from_euler("XYZ", q).as_matrix() @ self.axes.T
        return chain_rotation(self.axes, q)


# ---------------------------------------------------------------------------------------------
# Rotations -> the coordinates of 1-3 revolute joints with arbitrary axes
# ---------------------------------------------------------------------------------------------


def chain_rotation(axes: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``(T, 3, 3)`` = ``exp(a_0 q_0) ... exp(a_{k-1} q_{k-1})`` for unit axes ``axes`` ``(3, k)`` and ``q`` ``(T, k)`` rad."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, axes.shape[1])
    R = np.broadcast_to(np.eye(3), (len(q), 3, 3)).copy()
    for i in range(axes.shape[1]):
        R = R @ Rotation.from_rotvec(q[:, i:i + 1] * axes[:, i]).as_matrix()
    return R


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _twist(axis: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``(T,)`` rad: the twist of ``R`` ``(T, 3, 3)`` about the unit ``axis`` (swing-twist): the rotation about
    ``axis`` nearest to ``R`` (the largest ``|<quat(R), quat(twist)>|``, so the smallest geodesic angle)."""
    x = Rotation.from_matrix(R).as_quat()  # x, y, z, w
    return _wrap(2.0 * np.arctan2(x[:, :3] @ axis, x[:, 3]))


def _plane_angle(axis: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``(T,)`` rad: the turn about the unit ``axis`` that brings ``u`` ``(T, 3)`` nearest to ``v`` ``(T, 3)``
    (Paden-Kahan subproblem 1: their projections on the plane normal to ``axis``; 0 where one is on the axis)."""
    up = u - (u @ axis)[:, None] * axis
    vp = v - (v @ axis)[:, None] * axis
    return np.arctan2(np.cross(up, vp) @ axis, np.einsum("ti,ti->t", up, vp))


def _two_axes(a1: np.ndarray, a2: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``(T, 2)`` rad: ``exp(a1 q1) exp(a2 q2)`` nearest to ``R`` ``(T, 3, 3)``. With ``c = cos(q/2)``, ``s = sin(q/2)``
    the product's quaternion is bilinear in ``(c1, s1)`` and ``(c2, s2)``, so its inner product with ``R``'s is
    ``x1^T M x2`` for a 2x2 ``M``: the largest singular value's vectors maximise it (exact where reachable)."""
    x = Rotation.from_matrix(R).as_quat()
    w, v = x[:, 3], x[:, :3]
    M = np.empty((len(R), 2, 2))
    M[:, 0, 0] = w
    M[:, 0, 1] = v @ a2
    M[:, 1, 0] = v @ a1
    M[:, 1, 1] = -w * float(a1 @ a2) + v @ np.cross(a1, a2)
    U, _, Vt = np.linalg.svd(M)
    x1, x2 = U[:, :, 0], Vt[:, 0, :]
    return np.column_stack([_wrap(2.0 * np.arctan2(x1[:, 1], x1[:, 0])), _wrap(2.0 * np.arctan2(x2[:, 1], x2[:, 0]))])


def _three_axes(axes: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two decompositions ``(T, 3)`` rad each of ``R`` ``(T, 3, 3)`` = ``exp(a1 q1) exp(a2 q2) exp(a3 q3)``.

    ``exp(-a1 q1) R a3 = exp(a2 q2) a3 =: z`` (Paden-Kahan subproblem 2): ``z`` has ``a1 . z = a1 . R a3`` and
    ``a2 . z = a2 . a3``, so ``z = alpha a1 + beta a2 +- gamma (a1 x a2)``; then ``q2`` turns ``a3`` onto ``z``,
    ``q1`` turns ``z`` onto ``R a3`` and ``q3`` is the rest's twist about ``a3``. Exact where ``gamma^2 >= 0`` (always
    where ``a2`` is perpendicular to ``a1`` and ``a3``); beyond the joints' reach ``gamma`` is taken as 0."""
    a1, a2, a3 = axes.T
    vt = R @ a3
    c12 = float(a1 @ a2)
    n = np.cross(a1, a2)
    nn = float(n @ n)
    p, r = vt @ a1, float(a2 @ a3)
    alpha = (p - c12 * r) / nn
    beta = (r - c12 * p) / nn
    gamma = np.sqrt(np.maximum(1.0 - alpha**2 - beta**2 - 2.0 * alpha * beta * c12, 0.0) / nn)
    out = []
    u = np.broadcast_to(a3, vt.shape)
    for sign in (1.0, -1.0):
        z = alpha[:, None] * a1 + beta[:, None] * a2 + sign * gamma[:, None] * n
        q2 = _plane_angle(a2, u, z)
        q1 = _plane_angle(a1, z, vt)
        first = chain_rotation(axes[:, :2], np.column_stack([q1, q2]))
        q3 = _twist(a3, np.swapaxes(first, 1, 2) @ R)
        out.append(np.column_stack([q1, q2, q3]))
    return out[0], out[1]


def _into_limits(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """``q`` ``(T, k)`` rad, each angle moved by a turn where that brings it within ``[lower, upper]``, then clipped."""
    for turn in (2.0 * math.pi, -2.0 * math.pi):
        alt = q + turn
        q = np.where(((q < lower) | (q > upper)) & (alt >= lower) & (alt <= upper), alt, q)
    return np.clip(q, lower, upper)


def joint_angles(axes: np.ndarray, R: np.ndarray, lower: np.ndarray | None = None,
                 upper: np.ndarray | None = None) -> np.ndarray:
    """``(T, k)`` rad: the coordinates of 1-3 revolute joints turning about unit ``axes`` ``(3, k)`` (pelvis side
    first, successive axes not parallel) whose rotation ``exp(a_1 q_1) ... exp(a_k q_k)`` is ``R`` ``(T, 3, 3)``,
    within ``[lower, upper]`` ``(k,)`` rad (default: one turn about 0).

    One joint: the twist of ``R`` about its axis (the swing-twist decomposition: the nearest rotation it can make).
    Two: the nearest rotation the pair can make (the largest singular value of a 2x2 matrix per frame). Three:
    exact where ``R`` is within their reach (every rotation for the usual yaw-roll-pitch waist, successive axes
    perpendicular); of the decomposition's two solutions the one nearer ``R`` once clipped to the limits, the
    smaller coordinates where both are as near. Angles a turn outside the limits are brought in, then clipped.
    """
    axes = np.asarray(axes, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    k = axes.shape[1]
    lower = np.full(k, -math.pi) if lower is None else np.asarray(lower, dtype=np.float64)
    upper = np.full(k, math.pi) if upper is None else np.asarray(upper, dtype=np.float64)
    if k == 1:
        return _into_limits(_twist(axes[:, 0], R)[:, None], lower, upper)
    if k == 2:
        return _into_limits(_two_axes(axes[:, 0], axes[:, 1], R), lower, upper)
    if k != 3:
        raise ValueError(f"joint_angles: 1 to 3 axes, got {k}")
    cands = [_into_limits(c, lower, upper) for c in _three_axes(axes, R)]
    err = [np.einsum("tij,tij->t", chain_rotation(axes, c), R) for c in cands]  # trace(A^T R): larger is nearer
    size = [np.abs(c).sum(axis=1) for c in cands]
    second = (err[1] > err[0] + 1e-12) | ((np.abs(err[1] - err[0]) <= 1e-12) & (size[1] < size[0]))
    return np.where(second[:, None], cands[1], cands[0])


# ---------------------------------------------------------------------------------------------
# A model file's waist and neck
# ---------------------------------------------------------------------------------------------


def _hangs_from(body: Any, ancestor: Any) -> bool:
    """Whether DART body node ``body`` is ``ancestor`` or hangs below it."""
    while body is not None:
        if body.getName() == ancestor.getName():
            return True
        body = body.getParentBodyNode()
    return False


def model_trunk(skel: Any, spec: Any, neutral: np.ndarray, taken: set[str], carried: Sequence[str],
                where: str) -> dict[str, TrunkJoint]:
    """A model file's ``waist`` and ``neck`` (:class:`~pipeline.sim.spec.CharacterSpec`) as :class:`TrunkJoint`.

    Each is 1-3 single-DoF revolute joints of the model, pelvis (torso) side first along one chain, not in an arm
    (``taken``: the arms' joint names) nor in the other; the waist must carry ``carried`` (the arms' shoulder bodies).
    The axes are read at the zero posture of the joint's DoFs, the rest of the body at ``neutral`` ``(n_dofs,)``
    rad (the arms' neutral; the held DoFs, set after this, at the model's zero: a joint held away from 0 between
    two of the listed ones would tilt the later axes, and is not supported); their neutral is 0 clipped into the model's limits, written into ``neutral``; the model's position
    limits are enforced (``spec.enforce_limits``). A bad entry is a ConfigError naming ``where`` (the YAML).
    """
    out: dict[str, TrunkJoint] = {}
    saved = np.asarray(skel.getPositions()).copy()
    used = set(taken)
    try:
        for name in CHANNELS:
            names = list(getattr(spec, name))
            if not names:
                continue
            if len(names) > MAX_JOINTS or len(set(names)) != len(names):
                raise ConfigError(where, f"{name}: 1 to {MAX_JOINTS} distinct joints, got {names}")
            joints = []
            for jn in names:
                j = skel.getJoint(jn)
                if j is None:
                    every = ", ".join(skel.getJoint(i).getName() for i in range(skel.getNumJoints()))
                    raise ConfigError(where, f"{name}: no joint {jn!r}; the model has {every}")
                if j.getType() != "RevoluteJoint":
                    raise ConfigError(where, f"{name}: {jn!r} is a {j.getType()}; a {name} is 1-{MAX_JOINTS} revolute joints")
                if jn in used:
                    raise ConfigError(where, f"{name}: {jn!r} is already an arm's or the other trunk joint's")
                joints.append(j)
            used |= set(names)
            for up, down in zip(joints, joints[1:], strict=False):
                if not _hangs_from(down.getParentBodyNode(), up.getChildBodyNode()):
                    raise ConfigError(where, f"{name}: list the joints {'pelvis' if name == 'waist' else 'torso'} side first "
                                             f"along one chain: {down.getName()!r} does not hang from {up.getName()!r}")
            last = joints[-1].getChildBodyNode()
            if name == "waist":
                for body in carried:
                    if not _hangs_from(skel.getBodyNode(body), last):
                        raise ConfigError(where, f"waist: it must carry the arms, but their {body!r} does not hang from {joints[-1].getName()!r}")
            dofs = np.array([j.getIndexInSkeleton(0) for j in joints])
            lower = np.array([j.getPositionLowerLimit(0) for j in joints])
            upper = np.array([j.getPositionUpperLimit(0) for j in joints])
            q = np.array(neutral, dtype=np.float64)
            q[dofs] = 0.0
            skel.setPositions(q)
            axes = np.column_stack([j.getParentBodyNode().getWorldTransform().rotation()
                                    @ j.getTransformFromParentBodyNode().rotation() @ np.asarray(j.getAxis(), float)
                                    for j in joints])
            axes /= np.linalg.norm(axes, axis=0)
            for i in range(len(joints) - 1):
                if abs(float(axes[:, i] @ axes[:, i + 1])) > _PARALLEL_COS:
                    raise ConfigError(where, f"{name}: {names[i]!r} and {names[i + 1]!r} turn about parallel axes")
            neutral[dofs] = np.clip(0.0, lower, upper)
            for j in joints:
                j.setLimitEnforcement(spec.enforce_limits)
            out[name] = TrunkJoint(
                name=name, dofs=dofs, dof_names=tuple(skel.getDof(int(i)).getName() for i in dofs), lower=lower,
                upper=upper, neutral=neutral[dofs], torque_limits=np.array([j.getForceUpperLimit(0) for j in joints]),
                axes=axes, parent=joints[0].getParentBodyNode().getName(), child=last.getName(), euler=False)
    finally:
        skel.setPositions(saved)
    return out


def builtin_trunk(skel: Any, joints: dict[str, np.ndarray] | None, neutral: np.ndarray) -> dict[str, TrunkJoint]:
    """The built-in character's ``waist`` and ``neck`` EulerJoints (pipeline/sim/builder.py ``Built.trunk``: joint
    name -> its ``(3, 3)`` frame in the parent) as :class:`TrunkJoint`, at ``neutral`` ``(n_dofs,)`` rad."""
    out: dict[str, TrunkJoint] = {}
    for jn, axes in (joints or {}).items():
        j = skel.getJoint(jn)
        d = np.array([j.getIndexInSkeleton(i) for i in range(3)])
        out[jn] = TrunkJoint(
            name=jn, dofs=d, dof_names=tuple(skel.getDof(int(i)).getName() for i in d),
            lower=np.array([j.getPositionLowerLimit(i) for i in range(3)]),
            upper=np.array([j.getPositionUpperLimit(i) for i in range(3)]),
            neutral=neutral[d], torque_limits=np.array([j.getForceUpperLimit(i) for i in range(3)]), axes=axes,
            parent=j.getParentBodyNode().getName(), child=j.getChildBodyNode().getName())
    return out


def body_targets(joints: dict[str, TrunkJoint], body: BodyChannels | None, times: np.ndarray,
                 cutoff_hz: float, held: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The body's desired positions, velocities and accelerations at ``times`` ``(S,)`` s: the trunk joints',
    then the held DoFs' (``held`` ``(k,)`` rad, ``Character.neutral[Character.held_dofs]``: a robot's legs, and
    its waist where its file names none, held still), in ``Character.body_dofs`` order.

    Each ``(S, m + k)``, ``m`` the trunk joints' DoFs in the order of ``joints`` (waist then neck). The waist follows
    ``body.torso``, the neck ``body.head`` (:data:`CHANNELS`); where a row is invalid (or ``body`` is None) the joint's
    target is its neutral posture. The coordinates are low-passed (zero phase, ``cutoff_hz`` at the
    capture's rate) and clipped to the limits, then sampled by a cubic spline; before the first and
    after the last frame the target holds at rest.
    """
    times = np.asarray(times, dtype=np.float64)
    parts = []
    for name, joint in joints.items():
        if body is None or len(body.time) == 0:
            q = np.broadcast_to(joint.neutral, (len(times), len(joint.dofs))).copy()
            parts.append((q, np.zeros_like(q), np.zeros_like(q)))
            continue
        channel = CHANNELS[name]
        R, valid = getattr(body, channel), getattr(body, f"{channel}_valid")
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
