"""Batched forward kinematics in numpy (``Character.fk_many``) and the SO(3) right Jacobian (``Character.jacobian``).

The chain of joints from an arm's shoulder body to its end point is read from DART once (joint frames
and axes); postures are then evaluated in batches without touching the skeleton's state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _rot_batch(axis: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotations about the unit ``axis`` by ``theta`` (N,) rad (Rodrigues)."""
    K = _skew(axis)
    K2 = K @ K
    s, c = np.sin(theta), np.cos(theta)
    return np.eye(3) + s[:, None, None] * K + (1.0 - c)[:, None, None] * K2


def _exp_batch(r: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotations from rotation vectors ``r`` (N, 3) (BallJoint coordinates)."""
    th2 = np.einsum("ij,ij->i", r, r)
    th = np.sqrt(th2)
    small = th < 1e-8
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = np.zeros((r.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -r[:, 2], r[:, 1], -r[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = r[:, 2], -r[:, 1], r[:, 0]
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


_X, _Y, _Z = np.eye(3)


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
            Tp = acc @ j.getTransformFromParentBodyNode().matrix()
            Tc = np.linalg.inv(j.getTransformFromChildBodyNode().matrix())
            cols = np.array([col[j.getIndexInSkeleton(i)] for i in range(j.getNumDofs())])
            jt = j.getType()
            if jt in ("RevoluteJoint", "PrismaticJoint"):
                axes = (np.asarray(j.getAxis(), float),)
                kind = "revolute" if jt == "RevoluteJoint" else "prismatic"
            elif jt == "UniversalJoint":
                axes = (np.asarray(j.getAxis1(), float), np.asarray(j.getAxis2(), float))
                kind = "universal"
            elif jt == "EulerJoint":
                axes, kind = (), _euler_order(j)
            elif jt == "BallJoint":
                axes, kind = (), "ball"
            else:
                axes, kind = (), "unsupported"
            steps.append(_Step(Tp[:3, :3].copy(), Tp[:3, 3].copy(), kind, cols, axes, Tc[:3, :3].copy(), Tc[:3, 3].copy()))
            acc = np.eye(4)
        self.steps = steps
        self.tail = acc  # fixed transform from the last arm joint's child body to the end body

    def __call__(self, Q: np.ndarray) -> np.ndarray:
        """End points ``(N, 3)`` (world, m) for arm postures ``Q`` ``(N, n_arm)`` (rad)."""
        n = Q.shape[0]
        Tb = self.base.getWorldTransform().matrix()
        R = np.broadcast_to(Tb[:3, :3], (n, 3, 3))
        t = np.broadcast_to(Tb[:3, 3], (n, 3))
        for st in self.steps:
            t = t + R @ st.pre_t
            R = R @ st.pre_R
            q = Q[:, st.cols]
            if st.kind == "revolute":
                R = R @ _rot_batch(st.axes[0], q[:, 0])
            elif st.kind == "prismatic":
                t = t + np.einsum("nij,nj->ni", R, q[:, :1] * st.axes[0])
            elif st.kind == "universal":
                R = R @ _rot_batch(st.axes[0], q[:, 0]) @ _rot_batch(st.axes[1], q[:, 1])
            elif st.kind == "euler_xyz":
                R = R @ _rot_batch(_X, q[:, 0]) @ _rot_batch(_Y, q[:, 1]) @ _rot_batch(_Z, q[:, 2])
            elif st.kind == "euler_zyx":
                R = R @ _rot_batch(_Z, q[:, 0]) @ _rot_batch(_Y, q[:, 1]) @ _rot_batch(_X, q[:, 2])
            elif st.kind == "ball":
                R = R @ _exp_batch(q)
            else:  # pragma: no cover - guarded by self.supported
                raise RuntimeError(f"no batched FK for joint kind {st.kind}")
            t = t + R @ st.post_t
            R = R @ st.post_R
        p = self.tail[:3, :3] @ self.end_offset + self.tail[:3, 3]
        return t + R @ p


_FAST_JOINTS = ("RevoluteJoint", "PrismaticJoint", "UniversalJoint", "EulerJoint", "BallJoint")


def _euler_order(joint: Any) -> str:
    # dartpy cannot return EulerJoint::AxisOrder (an unregistered enum), so tell XYZ from ZYX by
    # comparing convertToRotation with both products for a generic angle triple.
    q = np.array([0.3, -0.5, 0.7])
    R = np.asarray(joint.convertToRotation(q))
    xyz = _rot_batch(_X, q[:1])[0] @ _rot_batch(_Y, q[1:2])[0] @ _rot_batch(_Z, q[2:])[0]
    if np.allclose(R, xyz, atol=1e-12):
        return "euler_xyz"
    zyx = _rot_batch(_Z, q[:1])[0] @ _rot_batch(_Y, q[1:2])[0] @ _rot_batch(_X, q[2:])[0]
    if np.allclose(R, zyx, atol=1e-12):
        return "euler_zyx"
    return "unsupported"
