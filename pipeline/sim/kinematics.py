"""Batched forward kinematics in numpy (``Character.fk_many``) and the SO(3) right Jacobian (``Character.jacobian``).

The chain of joints from an arm's shoulder body to its end point is read from DART once (joint frames
and axes); postures are then evaluated in batches without touching the skeleton's state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

_X, _Y, _Z = np.eye(3)


def _about(axis: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotations by ``theta`` ``(N,)`` rad about the unit ``axis`` ``(3,)``.

    Through rotation vectors and matrices, whose conversions scipy vectorises; its Euler-sequence
    constructor and its composition of Rotations cost 1-3 us per rotation (scipy 1.17), far more than
    numpy's batched matrix products.
    """
    return Rotation.from_rotvec(theta[:, None] * axis).as_matrix()


def _skew(a: np.ndarray) -> np.ndarray:
    """``(3, 3)`` cross-product matrix of ``a`` ``(3,)``: ``_skew(a) @ b == cross(a, b)``."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def right_jacobian(r: np.ndarray) -> np.ndarray:
    """``(3, 3)`` right Jacobian of SO(3) at rotation vector ``r``: w_body = J_r(r) r'."""
    th2 = float(r @ r)
    K = _skew(r)
    if th2 < 1e-12:
        return np.eye(3) - 0.5 * K + K @ K / 6.0
    th = math.sqrt(th2)
    return np.eye(3) - (1.0 - math.cos(th)) / th2 * K + (th - math.sin(th)) / (th2 * th) * (K @ K)


@dataclass
class _Step:
    pre_R: np.ndarray
    pre_t: np.ndarray
    kind: str  # revolute | prismatic | universal | euler_xyz | euler_zyx | ball
    cols: np.ndarray  # columns of the arm's q this joint reads
    axes: tuple[np.ndarray, ...]
    post_R: np.ndarray  # inverse of the joint's child-body-to-joint transform
    post_t: np.ndarray


class Chain:
    """The kinematic chain from an arm's shoulder body to its end point, for batched FK in numpy.

    Non-arm joints on the path are frozen at their values when the chain is built (refresh() on a
    state change); the shoulder body's world pose is read from DART at call time.
    """

    def __init__(self, skel: Any, base: Any, path: list[Any], arm_dofs: list[int], end_offset: np.ndarray):
        self.skel, self.base = skel, base
        self.path, self.arm_dofs, self.end_offset = path, arm_dofs, end_offset
        #: None, or ``() -> (4, 4)`` world -> the frame the end points are returned in (the torso-fixed frame)
        self.frame: Any = None
        self.supported = all(j.getType() in _FAST_JOINTS or j.getNumDofs() == 0 or not self._is_arm(j) for j in path)
        self.refresh()

    def _is_arm(self, joint: Any) -> bool:
        return any(joint.getIndexInSkeleton(i) in self.arm_dofs for i in range(joint.getNumDofs()))

    def refresh(self) -> None:
        col = {d: i for i, d in enumerate(self.arm_dofs)}
        steps: list[_Step] = []
        acc = np.eye(4)  # fixed transform accumulated since the last arm joint
        for j in self.path:
            if not self._is_arm(j):
                acc = acc @ j.getRelativeTransform().matrix()
                continue
            cols = np.array([col[j.getIndexInSkeleton(i)] for i in range(j.getNumDofs())])
            steps.append(_joint_step(j, cols, acc))
            acc = np.eye(4)
        self.steps = steps
        self.tail = acc  # fixed transform from the last arm joint's child body to the end body

    def __call__(self, Q: np.ndarray) -> np.ndarray:
        """End points ``(N, 3)`` (world, or :attr:`frame`'s, m) for arm postures ``Q`` ``(N, n_arm)`` (rad)."""
        n = Q.shape[0]
        Tb = self.base.getWorldTransform().matrix()
        if self.frame is not None:
            Tb = self.frame() @ Tb
        R = np.broadcast_to(Tb[:3, :3], (n, 3, 3))
        t = np.broadcast_to(Tb[:3, 3], (n, 3))
        for st in self.steps:
            R, t = _advance(st, R, t, Q[:, st.cols])
        p = self.tail[:3, :3] @ self.end_offset + self.tail[:3, 3]
        return t + R @ p


_FAST_JOINTS = ("RevoluteJoint", "PrismaticJoint", "UniversalJoint", "EulerJoint", "BallJoint")


def _joint_step(j: Any, cols: np.ndarray, before: np.ndarray) -> _Step:
    """One joint of a batched FK: ``before`` (4, 4) is the fixed transform from the parent body's frame
    (or the previous step's child frame) to the joint's parent body; ``cols`` the posture columns it reads."""
    Tp = before @ j.getTransformFromParentBodyNode().matrix()
    Tc = np.linalg.inv(j.getTransformFromChildBodyNode().matrix())
    jt = j.getType()
    axes: tuple[np.ndarray, ...] = ()
    if jt in ("RevoluteJoint", "PrismaticJoint"):
        axes = (np.asarray(j.getAxis(), float),)
        kind = "revolute" if jt == "RevoluteJoint" else "prismatic"
    elif jt == "UniversalJoint":
        axes = (np.asarray(j.getAxis1(), float), np.asarray(j.getAxis2(), float))
        kind = "universal"
    elif jt == "EulerJoint":
        kind = _euler_order(j)
    elif jt == "BallJoint":
        kind = "ball"
    elif jt == "FreeJoint":
        kind = "free"
    elif j.getNumDofs() == 0:
        kind = "fixed"
    else:
        kind = "unsupported"
    return _Step(Tp[:3, :3].copy(), Tp[:3, 3].copy(), kind, cols, axes, Tc[:3, :3].copy(), Tc[:3, 3].copy())


def _advance(st: _Step, R: np.ndarray, t: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The child body's world rotations ``(N, 3, 3)`` and origins ``(N, 3)`` from its parent's ``R``, ``t``
    through joint ``st`` at its coordinates ``q`` ``(N, dofs)`` (rad; m for translations)."""
    t = t + R @ st.pre_t
    R = R @ st.pre_R
    if st.kind == "revolute":
        R = R @ _about(st.axes[0], q[:, 0])
    elif st.kind == "prismatic":
        t = t + np.einsum("nij,nj->ni", R, q[:, :1] * st.axes[0])
    elif st.kind == "universal":
        R = R @ _about(st.axes[0], q[:, 0]) @ _about(st.axes[1], q[:, 1])
    elif st.kind == "euler_xyz":
        R = R @ _about(_X, q[:, 0]) @ _about(_Y, q[:, 1]) @ _about(_Z, q[:, 2])
    elif st.kind == "euler_zyx":
        R = R @ _about(_Z, q[:, 0]) @ _about(_Y, q[:, 1]) @ _about(_X, q[:, 2])
    elif st.kind == "ball":
        R = R @ Rotation.from_rotvec(q).as_matrix()
    elif st.kind == "free":
        # DART's FreeJoint: the translation in the parent's joint frame, then the rotation vector.
        t = t + np.einsum("nij,nj->ni", R, q[:, 3:6])
        R = R @ Rotation.from_rotvec(q[:, :3]).as_matrix()
    elif st.kind != "fixed":  # pragma: no cover - guarded by the callers' ``supported``
        raise RuntimeError(f"no batched FK for joint kind {st.kind}")
    return R @ st.post_R, t + R @ st.post_t


def euler_order(joint: Any) -> str | None:
    """An EulerJoint's axis order, ``"XYZ"`` (``Rx Ry Rz``) or ``"ZYX"``, None for another.

    dartpy cannot return EulerJoint::AxisOrder (an unregistered enum), so the joint's rotation of a
    generic angle triple is compared with both products."""
    q = np.array([0.3, -0.5, 0.7])
    R = np.asarray(joint.convertToRotation(q))
    for order in ("XYZ", "ZYX"):  # intrinsic: "XYZ" is Rx Ry Rz
        if np.allclose(R, Rotation.from_euler(order, q).as_matrix(), atol=1e-12):
            return order
    return None


def _euler_order(joint: Any) -> str:
    order = euler_order(joint)
    return "unsupported" if order is None else f"euler_{order.lower()}"


class BodyFK:
    """Batched forward kinematics of every body of a skeleton, in numpy, for whole postures.

    The joints' fixed frames and axes are read from DART once; :meth:`__call__` then evaluates any
    number of postures without touching the skeleton's state. ``supported`` is False where a joint has
    no batched form (the caller falls back to DART, one posture at a time).
    """

    def __init__(self, skel: Any, bodies: list[int]):
        nodes = [skel.getBodyNode(i) for i in range(skel.getNumBodyNodes())]
        self.parents = [-1 if b.getParentBodyNode() is None else b.getParentBodyNode().getIndexInSkeleton() for b in nodes]
        self.steps = []
        for b in nodes:
            j = b.getParentJoint()
            cols = np.array([j.getIndexInSkeleton(i) for i in range(j.getNumDofs())], dtype=np.int64)
            self.steps.append(_joint_step(j, cols, np.eye(4)))
        self.bodies = list(bodies)
        self.supported = all(st.kind != "unsupported" for st in self.steps)

    def __call__(self, Q: np.ndarray) -> np.ndarray:
        """``(F, K, 4, 4)`` world transforms of ``bodies`` at postures ``Q`` ``(F, n_dofs)`` (rad; m for
        a free root's translation)."""
        n = Q.shape[0]
        Rs: list[np.ndarray] = []
        ts: list[np.ndarray] = []
        for st, p in zip(self.steps, self.parents, strict=True):  # DART lists parents before children
            R0 = np.broadcast_to(np.eye(3), (n, 3, 3)) if p < 0 else Rs[p]
            t0 = np.zeros((n, 3)) if p < 0 else ts[p]
            R, t = _advance(st, R0, t0, Q[:, st.cols])
            Rs.append(R)
            ts.append(t)
        out = np.zeros((n, len(self.bodies), 4, 4))
        for k, b in enumerate(self.bodies):
            out[:, k, :3, :3] = Rs[b]
            out[:, k, :3, 3] = ts[b]
        out[:, :, 3, 3] = 1.0
        return out
