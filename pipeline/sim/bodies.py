"""The character's moving bodies as a tree, and their world poses for a batch of postures (for the exporters).

Arrays: transforms ``(..., 4, 4)`` world frame (Z up, metres); postures ``(F, n_dofs)`` in DART's DoF
order (rad; m for a free root's translation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_AXES_TOL = 1e-9  # how far a joint axis may be from a world axis and still be it


@dataclass(frozen=True)
class BodyTree:
    """The bodies that move (the root, and every body whose joint to its parent has DoFs), parents first.

    A body welded to its parent moves with it: it is left out, and its children hang from the nearest
    kept ancestor.

    Attributes:
        names: the ``K`` body names.
        parents: ``(K,)`` index of each body's kept parent, -1 for the root.
        bodies: ``(K,)`` index of each into the character's ``body_names``.
        joints: the name of each body's joint to its parent; joint_types: its DART type.
        dofs: per body, the DoF indices (into the character's DoFs) of that joint.
        axes: per body, ``(n, 3)`` the world direction at rest (all DoFs zero) of each rotation axis of
            a 1- or 2-DoF joint (Revolute, Universal) and of an Euler joint's three, else ``(0, 3)``.
        rest: ``(K, 4, 4)`` each body's world transform at rest.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    bodies: np.ndarray
    joints: tuple[str, ...]
    joint_types: tuple[str, ...]
    dofs: tuple[tuple[int, ...], ...]
    axes: tuple[np.ndarray, ...]
    rest: np.ndarray


def body_tree(character) -> BodyTree:
    """The character's :class:`BodyTree` (its state is left as it was)."""
    skel = character.skeleton
    saved = np.asarray(skel.getPositions()).copy()
    nodes = [skel.getBodyNode(i) for i in range(skel.getNumBodyNodes())]
    index = {id(b): i for i, b in enumerate(nodes)}
    parent = [-1 if b.getParentBodyNode() is None else index[id(b.getParentBodyNode())] for b in nodes]
    keep = [i for i, b in enumerate(nodes) if parent[i] == -1 or b.getParentJoint().getNumDofs() > 0]
    kept = {b: k for k, b in enumerate(keep)}

    def kept_parent(i: int) -> int:
        p = parent[i]
        while p != -1 and p not in kept:
            p = parent[p]
        return -1 if p == -1 else kept[p]

    try:
        skel.setPositions(np.zeros(skel.getNumDofs()))
        rest = np.stack([nodes[i].getWorldTransform().matrix() for i in keep])
        axes = []
        for k, i in enumerate(keep):
            axes.append(_rest_axes(nodes[i].getParentJoint(), rest[k]))
    finally:
        skel.setPositions(saved)
    joints = [nodes[i].getParentJoint() for i in keep]
    return BodyTree(
        names=tuple(nodes[i].getName() for i in keep),
        parents=np.array([kept_parent(i) for i in keep], dtype=np.int64),
        bodies=np.array(keep, dtype=np.int64),
        joints=tuple(j.getName() for j in joints),
        joint_types=tuple(j.getType() for j in joints),
        dofs=tuple(tuple(int(j.getIndexInSkeleton(d)) for d in range(j.getNumDofs())) for j in joints),
        axes=tuple(axes),
        rest=rest,
    )


def euler_order(joint) -> str:
    """An EulerJoint's axis order, ``"XYZ"`` (``Rx Ry Rz``) or ``"ZYX"``: dartpy cannot return DART's
    AxisOrder enum, so the joint's rotation of a generic angle triple tells them apart."""
    from scipy.spatial.transform import Rotation

    q = np.array([0.3, -0.5, 0.7])
    R = np.asarray(joint.convertToRotation(q))
    for order in ("XYZ", "ZYX"):
        if np.allclose(R, Rotation.from_euler(order, q).as_matrix(), atol=1e-12):
            return order
    raise ValueError(f"{joint.getName()}: an EulerJoint of neither XYZ nor ZYX order")


def _rest_axes(joint, child_rest: np.ndarray) -> np.ndarray:
    """World directions at rest of the joint's rotation axes (see :attr:`BodyTree.axes`)."""
    kind = joint.getType()
    if kind == "RevoluteJoint":
        local = [np.asarray(joint.getAxis())]
    elif kind == "UniversalJoint":
        local = [np.asarray(joint.getAxis1()), np.asarray(joint.getAxis2())]
    elif kind == "EulerJoint":
        local = [np.eye(3)["XYZ".index(a)] for a in euler_order(joint)]
    else:
        return np.zeros((0, 3))
    # The axes are in the joint frame, which the child's frame sees through the child-to-joint transform;
    # at rest the joint's own rotation is the identity.
    child_to_joint = np.linalg.inv(joint.getTransformFromChildBodyNode().matrix())[:3, :3]
    return np.stack([child_rest[:3, :3] @ child_to_joint @ a for a in local])


def posed(character, tree: BodyTree, Q: np.ndarray) -> np.ndarray:
    """``(F, K, 4, 4)`` world transforms of the tree's bodies at each posture of ``Q`` ``(F, n_dofs)``
    (the character's state is left as it was)."""
    skel = character.skeleton
    saved = np.asarray(skel.getPositions()).copy()
    nodes = [skel.getBodyNode(int(i)) for i in tree.bodies]
    out = np.empty((len(Q), len(nodes), 4, 4))
    try:
        for f, q in enumerate(np.asarray(Q, dtype=np.float64)):
            skel.setPositions(q)
            for k, b in enumerate(nodes):
                out[f, k] = b.getWorldTransform().matrix()
    finally:
        skel.setPositions(saved)
    return out


def principal_axis(axis: np.ndarray) -> tuple[int, float] | None:
    """``(k, sign)`` where ``axis`` ``(3,)`` is ``sign`` times world axis ``k``; None where it is oblique."""
    a = np.asarray(axis, dtype=np.float64)
    k = int(np.argmax(np.abs(a)))
    rest = np.delete(a, k)
    if np.abs(rest).max() > _AXES_TOL * max(1.0, abs(a[k])):
        return None
    return k, float(np.sign(a[k]))
