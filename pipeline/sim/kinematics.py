"""Batched forward kinematics in numpy (``Character.fk_many``), the SO(3) right Jacobian (``Character.jacobian``) and an arm's own senses (:class:`ArmSensors`: its points, hand frame and swivel).

The chain of joints from an arm's shoulder body to its end point is read from DART once (joint frames
and axes); postures are then evaluated in batches without touching the skeleton's state.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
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
        return self.walk(Q)[0]

    def walk(self, Q: np.ndarray, centres: Sequence[int] = ()) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
        """For arm postures ``Q`` ``(N, n_arm)`` rad: the end points ``(N, 3)`` m and the end body's
        rotations ``(N, 3, 3)`` (world, or :attr:`frame`'s), and the centres ``(N, 3)`` m of the arm joints
        numbered in ``centres`` (chain order, shoulder 0), in that order."""
        n = Q.shape[0]
        Tb = self.base.getWorldTransform().matrix()
        if self.frame is not None:
            Tb = self.frame() @ Tb
        R = np.broadcast_to(Tb[:3, :3], (n, 3, 3))
        t = np.broadcast_to(Tb[:3, 3], (n, 3))
        at: dict[int, np.ndarray] = {}
        for k, st in enumerate(self.steps):
            at[k] = t + R @ st.pre_t  # the joint's centre
            R, t = _advance(st, R, t, Q[:, st.cols])
        p = self.tail[:3, :3] @ self.end_offset + self.tail[:3, 3]
        return t + R @ p, R @ self.tail[:3, :3], [at[k] for k in centres]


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


# ---------------------------------------------------------------------------------------------
# What an arm senses of its posture: the points and frames of pipeline/anatomy.py on the character
# ---------------------------------------------------------------------------------------------

HAND_RADIAL_AXIS = np.array([1.0, 0.0, 0.0])
"""The built-in hands' radial (thumb-side) direction in the frame of an arm's end body (the palm's x, both
sides; a model's is its ``Arm.radial_axis``): the character's hand frame is :func:`pipeline.anatomy.hand_frame`
of its wrist joint centre, its end point and this direction, the recipe the capture's hand frame follows."""


def _iso(t: np.ndarray) -> Any:
    import dartpy as dart

    T = dart.math.Isometry3()
    T.set_identity()
    T.set_translation(np.asarray(t, float))
    return T


def _unit3(v: list[float]) -> tuple[list[float], float]:
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    return ([v[0] / n, v[1] / n, v[2] / n] if n > 1e-9 else [0.0, 0.0, 0.0]), n


def _cross3(a: list[float], b: list[float]) -> list[float]:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _dot3(a: list[float], b: list[float]) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _hand_frame3(wrist: list[float], end: list[float], radial: list[float]) -> np.ndarray:
    """:func:`pipeline.anatomy.hand_frame` of three ``(3,)`` lists, as a ``(3, 3)`` array (identity if invalid)."""
    x, nx = _unit3([end[0] - wrist[0], end[1] - wrist[1], end[2] - wrist[2]])
    d = _dot3(radial, x)
    y, ny = _unit3([radial[0] - d * x[0], radial[1] - d * x[1], radial[2] - d * x[2]])
    if nx <= 1e-9 or ny <= 1e-9:
        return np.eye(3)
    z = _cross3(x, y)
    return np.array([[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]])


def _swivel3(shoulder: list[float], elbow: list[float], wrist: list[float]) -> float:
    """:func:`pipeline.anatomy.swivel` of three ``(3,)`` lists (NaN where undefined)."""
    from pipeline.anatomy import SWIVEL_MIN_OFFSET_M, SWIVEL_REFERENCE

    n, nn = _unit3([wrist[0] - shoulder[0], wrist[1] - shoulder[1], wrist[2] - shoulder[2]])
    e = [elbow[0] - shoulder[0], elbow[1] - shoulder[1], elbow[2] - shoulder[2]]
    d = _dot3(e, n)
    e = [e[0] - d * n[0], e[1] - d * n[1], e[2] - d * n[2]]
    ref = SWIVEL_REFERENCE.tolist()
    d = _dot3(ref, n)
    r, nr = _unit3([ref[0] - d * n[0], ref[1] - d * n[1], ref[2] - d * n[2]])
    if nn <= 1e-9 or nr <= 1e-9 or math.sqrt(_dot3(e, e)) <= SWIVEL_MIN_OFFSET_M:
        return math.nan
    return math.atan2(_dot3(n, _cross3(r, e)), _dot3(r, e))


def _swivel_gradient3(shoulder: list[float], wrist: list[float], elbow: list[float]) -> tuple[list[float], list[float]]:
    """:func:`pipeline.anatomy.swivel_gradient`'s elbow and wrist parts (NaN where undefined)."""
    from pipeline.anatomy import SWIVEL_REFERENCE

    if math.isnan(_swivel3(shoulder, elbow, wrist)):
        return [math.nan] * 3, [math.nan] * 3
    a = [elbow[i] - shoulder[i] for i in range(3)]
    n, nb = _unit3([wrist[i] - shoulder[i] for i in range(3)])
    an = _dot3(a, n)
    e = [a[i] - an * n[i] for i in range(3)]
    ref = SWIVEL_REFERENCE.tolist()
    rn = _dot3(ref, n)
    r, nu = _unit3([ref[i] - rn * n[i] for i in range(3)])
    c = _cross3(n, r)
    ee = _dot3(e, e)
    ne = [x / ee for x in _cross3(n, e)]
    return ne, [(rn / nu * c[i] - an * ne[i]) / nb for i in range(3)]


def _centre(joint: Any) -> tuple[Any, np.ndarray]:
    """A joint's centre as a point fixed on its parent body: ``(parent body, offset (3,) m in its frame)``."""
    return joint.getParentBodyNode(), np.asarray(joint.getTransformFromParentBodyNode().translation(), float)


class ArmSensors:
    """One arm's own sensing of its posture (the character's side of pipeline/anatomy.py), from DART.

    The points: the shoulder joint centre (the first arm joint's), the elbow (``Arm.elbow``'s centre), the
    wrist (the last arm joint's centre) and the end point; the hand frame :func:`pipeline.anatomy.hand_frame`
    (wrist, end point, the end body's ``Arm.radial_axis``); the swivel :func:`pipeline.anatomy.swivel` (shoulder, elbow, wrist). All in the
    torso-fixed frame (``frame``: ``() -> (4, 4)`` world -> that frame, :meth:`Character.torso_fixed`), or in
    the world frame where the torso cannot move (``frame`` None): the frame the swivel's reference and
    the targets are defined in.

    :meth:`sense` reads DART's current state (the planner's 1 kHz-cheap path); :meth:`sense_many` is
    the batched numpy version for the explorer; :meth:`jacobians` gives their analytic Jacobians, which
    only the baseline may use.
    """

    def __init__(self, skeleton: Any, arm: Any, end_body: Any, world_frame: Any, chain: Chain | None = None,
                 frame: Any = None):
        self.arm = arm
        self._frame = frame
        joints = [skeleton.getJoint(n) for n in arm.joint_names]
        self._end = end_body
        self._world = world_frame
        self._offset = np.asarray(arm.end_offset, float)
        self._shoulder = _centre(joints[0])
        self._wrist = _centre(joints[-1])
        # The elbow: the joint whose axis misses the shoulder's (Arm.elbow, pipeline/sim/arm_geometry.py).
        self._elbow_index = int(arm.elbow) if 0 < int(arm.elbow) < len(joints) - 1 else -1
        self._elbow = None if self._elbow_index < 0 else _centre(joints[self._elbow_index])
        self._radial = np.asarray(arm.radial_axis, float)
        dofs = [int(d) for d in arm.dofs]
        self._cols = {}
        for body in {id(b): b for b in (end_body, self._wrist[0], *(() if self._elbow is None else (self._elbow[0],)))}.values():
            dep = [body.getDependentGenCoordIndex(i) for i in range(body.getNumDependentGenCoords())]
            self._cols[id(body)] = (np.array([dep.index(d) for d in dofs if d in dep], dtype=np.int64),
                                    np.array([k for k, d in enumerate(dofs) if d in dep], dtype=np.int64))
        self._skeleton = skeleton
        self._chain = chain
        import dartpy as dart

        # Frames at the shoulder, wrist (and elbow) centres: DART keeps their world transforms current.
        self._frames = [dart.dynamics.SimpleFrame(c[0], f"{arm.side}_{name}_centre", _iso(c[1]))
                        for name, c in (("shoulder", self._shoulder), ("wrist", self._wrist), ("elbow", self._elbow))
                        if c is not None]
        self._end_frame = dart.dynamics.SimpleFrame(end_body, f"{arm.side}_sensed_end_point", _iso(self._offset))
        # The chain's steps are the arm's joints in order: sense_many's shoulder, wrist and elbow centres.
        self._steps = [0, len(joints) - 1] + ([] if self._elbow is None else [self._elbow_index])

    @property
    def has_elbow(self) -> bool:
        """Whether the arm has an elbow point (and so a swivel)."""
        return self._elbow is not None

    @staticmethod
    def _point(c: tuple[Any, np.ndarray]) -> np.ndarray:
        T = c[0].getWorldTransform().matrix()
        return T[:3, :3] @ c[1] + T[:3, 3]

    def points(self) -> dict[str, np.ndarray]:
        """``shoulder``, ``elbow`` (absent without one), ``wrist``, ``hand`` (the end point): ``(3,)`` m, world."""
        T = self._end.getWorldTransform().matrix()
        out = {"shoulder": self._point(self._shoulder), "wrist": self._point(self._wrist),
               "hand": T[:3, :3] @ self._offset + T[:3, 3]}
        if self._elbow is not None:
            out["elbow"] = self._point(self._elbow)
        return out

    @contextmanager
    def torso_still(self) -> Iterator[None]:
        """Within it, the torso does not move (only this arm does, as in the planner), so the torso-fixed
        frame is read once instead of at every :meth:`sense`."""
        frame = self._frame
        if frame is None:
            yield
            return
        M = frame()
        self._frame = lambda: M
        try:
            yield
        finally:
            self._frame = frame

    def sense(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The current ``(end point (3,) m, hand frame (3, 3), swivel rad or NaN)`` in the world frame.

        :func:`pipeline.anatomy.hand_frame` and :func:`pipeline.anatomy.swivel` in scalar arithmetic (their
        general array code costs about 100 us a call on three points; the planner senses at every step).
        """
        T = self._end_frame.getWorldTransform()
        end = T.translation()
        R_end = T.rotation()
        wrist = self._frames[1].getWorldTransform().translation()
        M = None if self._frame is None else self._frame()
        if M is not None:
            end, R_end, wrist = M[:3, :3] @ end + M[:3, 3], M[:3, :3] @ R_end, M[:3, :3] @ wrist + M[:3, 3]
        R = _hand_frame3(wrist.tolist(), end.tolist(), (R_end @ self._radial).tolist())
        sw = math.nan
        if self._elbow is not None:
            sh, el = (self._frames[k].getWorldTransform().translation() for k in (0, 2))
            if M is not None:
                sh, el = M[:3, :3] @ sh + M[:3, 3], M[:3, :3] @ el + M[:3, 3]
            sw = _swivel3(sh.tolist(), el.tolist(), wrist.tolist())
        return end, R, sw

    def sense_many(self, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Batched :meth:`sense` for postures ``Q`` ``(N, n_arm)`` rad (the state is untouched): end points
        ``(N, 3)`` m, hand frames ``(N, 3, 3)``, swivels ``(N,)`` rad (NaN where undefined)."""
        from pipeline.anatomy import hand_frame, swivel

        if self._chain is None or not self._chain.supported:
            raise RuntimeError("no batched kinematics for this arm's joints")
        self._chain.refresh()
        end, R_end, centres = self._chain.walk(Q, self._steps)
        R, _ = hand_frame(centres[1], end, R_end @ self._radial)
        sw = swivel(centres[0], centres[2], centres[1])[0] if self._elbow is not None else np.full(len(Q), np.nan)
        return end, R, sw

    def _linear(self, body: Any, offset: np.ndarray) -> np.ndarray:
        J = np.zeros((3, self.arm.n))
        src, dst = self._cols[id(body)]
        J[:, dst] = np.asarray(body.getLinearJacobian(offset, self._world), float)[:, src]
        return self._ball(J)

    def _ball(self, J: np.ndarray) -> np.ndarray:
        # DART's BallJoint columns are w.r.t. the child's angular velocity, not the rotation vector's rate.
        arm = self.arm
        for k in range(0, arm.ball_dofs.size, 3):
            cols = arm.ball_dofs[k : k + 3]
            r = np.asarray(self._skeleton.getPositions(arm.dofs[cols].tolist()))
            J[:, cols] = J[:, cols] @ right_jacobian(r)
        return J

    def jacobians(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Analytic Jacobians at the current state, per arm coordinate (the baseline's, never the DSMC's):
        the end point's ``(3, n)`` m/rad, the hand frame's angular ``(3, n)`` rad/rad (world angular
        velocity: ``dR = [J dq]x R``) and the swivel's ``(1, n)`` rad/rad (None without an elbow), the
        last by the chain rule through :func:`pipeline.anatomy.swivel_gradient`."""
        M = np.eye(4) if self._frame is None else self._frame()
        Rm = M[:3, :3]  # the arm's joints turn nothing above them: the frame's rotation carries the Jacobians
        J_end = Rm @ self._linear(self._end, self._offset)
        Jw = np.zeros((3, self.arm.n))
        src, dst = self._cols[id(self._end)]
        Jw[:, dst] = np.asarray(self._end.getAngularJacobian(self._world), float)[:, src]
        Jw = Rm @ self._ball(Jw)
        if self._elbow is None:
            return J_end, Jw, None
        pts = [(Rm @ f.getWorldTransform().translation() + M[:3, 3]).tolist() for f in self._frames]
        g_e, g_w = _swivel_gradient3(*pts)
        J_sw = np.asarray(g_e) @ (Rm @ self._linear(*self._elbow)) + np.asarray(g_w) @ (Rm @ self._linear(*self._wrist))
        return J_end, Jw, J_sw[None, :]


_SENSORS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def arm_sensors(character: Any, side: str) -> ArmSensors:
    """The :class:`ArmSensors` of ``character``'s ``side`` arm, made once per character object."""
    per = _SENSORS.setdefault(character, {})
    if side not in per:
        import dartpy as dart

        skel = character.skeleton
        arm = character.arm(side)
        end = skel.getBodyNode(arm.end_body)
        path, bn = [], end
        while bn is not None and bn.getName() != arm.shoulder_body:
            path.append(bn.getParentJoint())
            bn = bn.getParentBodyNode()
        path.reverse()
        base = skel.getBodyNode(arm.shoulder_body)
        chain = Chain(skel, base, path, [int(d) for d in arm.dofs], np.asarray(arm.end_offset, float))
        frame = character.fixed_from_world if character.torso_moves else None
        chain.frame = frame
        per[side] = ArmSensors(skel, arm, end, dart.dynamics.Frame.World(), chain, frame)
    return per[side]
