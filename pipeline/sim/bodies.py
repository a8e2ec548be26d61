"""The character's moving bodies as a tree (:class:`pipeline.canonical.BodyTree`), and their world poses for
a batch of postures (for the exporters and the figure).

Arrays: transforms ``(..., 4, 4)`` world frame (Z up, metres); postures ``(F, n_dofs)`` in DART's DoF
order (rad; m for a free root's translation).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pipeline.canonical import BodyTree
from pipeline.sim.kinematics import BodyFK, euler_order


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
        dof_names=tuple(skel.getDof(i).getName() for i in range(skel.getNumDofs())),
        names=tuple(nodes[i].getName() for i in keep),
        parents=np.array([kept_parent(i) for i in keep], dtype=np.int64),
        bodies=np.array(keep, dtype=np.int64),
        joints=tuple(j.getName() for j in joints),
        joint_types=tuple(j.getType() for j in joints),
        dofs=tuple(tuple(int(j.getIndexInSkeleton(d)) for d in range(j.getNumDofs())) for j in joints),
        axes=tuple(axes),
        rest=rest,
        # DART: child = parent * T_parent_to_joint * J(q) * inv(T_child_to_joint), so the joint's origin in the
        # child's frame is T_child_to_joint's translation.
        centres=np.array([np.asarray(j.getTransformFromChildBodyNode().translation()) for j in joints]).reshape(-1, 3),
    )


def _rest_axes(joint, child_rest: np.ndarray) -> np.ndarray:
    """World directions at rest of the joint's rotation axes (see :attr:`BodyTree.axes`)."""
    kind = joint.getType()
    if kind == "RevoluteJoint":
        local = [np.asarray(joint.getAxis())]
    elif kind == "UniversalJoint":
        local = [np.asarray(joint.getAxis1()), np.asarray(joint.getAxis2())]
    elif kind == "EulerJoint" and euler_order(joint) is not None:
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
    return world_transforms(character, tree.bodies, Q)


def world_transforms(character, bodies: Sequence[int], Q: np.ndarray) -> np.ndarray:
    """``(F, K, 4, 4)`` world transforms of the bodies of index ``bodies`` (DART's) at each posture of ``Q``
    ``(F, n_dofs)`` (rad; m for a free root's translation); the character's state is left as it was.

    Batched in numpy (:class:`pipeline.sim.kinematics.BodyFK`); a skeleton with a joint that has no batched
    form is posed through DART, one posture at a time."""
    skel = character.skeleton
    Q = np.asarray(Q, dtype=np.float64)
    fk = BodyFK(skel, [int(i) for i in bodies])
    if fk.supported:
        return fk(Q)
    saved = np.asarray(skel.getPositions()).copy()
    nodes = [skel.getBodyNode(int(i)) for i in bodies]
    out = np.empty((len(Q), len(nodes), 4, 4))
    try:
        for f, q in enumerate(Q):
            skel.setPositions(q)
            for k, b in enumerate(nodes):
                out[f, k] = b.getWorldTransform().matrix()
    finally:
        skel.setPositions(saved)
    return out
