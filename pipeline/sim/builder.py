"""Building the character's DART skeleton: the built-in character from its spec, or a model file; its shapes.

Every body frame of the built-in character is parallel to the world frame at the zero posture (see
:class:`Builder`); a model file is read with dartpy's parsers. Both end as a :class:`Built`: the
skeleton plus, per arm, the names the facade (pipeline/sim/character.py) turns into indices.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import dartpy as dart
import numpy as np

from pipeline.anatomy import THUMB_SPREAD_DEG
from pipeline.canonical import FINGERS, SIDES, readonly
from pipeline.sim.anthropometry import (
    ARM_LAYOUTS,
    DE_LEVA,
    FINGER_FACTOR,
    FINGER_LENGTHS,
    FINGER_RADIUS,
    HAND_BREADTH,
    MCP_ACROSS,
    METACARPAL_LENGTHS,
    SEGMENT_FACTOR,
    TISSUE_DENSITY,
    TRUNK_JOINTS,
    Segment,
)
from pipeline.sim.spec import CharacterSpec

# ---------------------------------------------------------------------------------------------
# Small geometry helpers
# ---------------------------------------------------------------------------------------------


def iso(R: np.ndarray | None = None, t: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0)) -> dart.math.Isometry3:
    """A DART transform from a ``(3, 3)`` rotation (None: identity) and a ``(3,)`` translation, m."""
    return dart.math.Isometry3(np.eye(3) if R is None else np.asarray(R, float), np.asarray(t, float))


def _align_z(u: np.ndarray) -> np.ndarray:
    """A rotation whose z column is the unit vector ``u`` (shapes are drawn along their local z)."""
    u = np.asarray(u, float) / np.linalg.norm(u)
    ref = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(ref, u)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(u, x), u])


def _cylinder_inertia(m: float, r: float, length: float) -> np.ndarray:
    """Solid cylinder along z about its CM, kg·m^2."""
    it = m * (3 * r * r + length * length) / 12.0
    return np.diag([it, it, 0.5 * m * r * r])


@dataclass(frozen=True, eq=False)
class Shape:
    """One drawable/collidable primitive attached to a body, as plain data (no DART needed to draw).

    Attributes:
        body: the body's name; its world pose comes from ``Character.body_transforms()``.
        kind: ``"capsule" | "cylinder" | "sphere" | "box" | "ellipsoid" | "mesh"``; capsules and
            cylinders lie along the local z axis.
        size: capsule/cylinder ``(radius, length of the cylindrical part)``, sphere ``(radius,)``,
            box and ellipsoid ``(x, y, z)`` full extents, mesh ``(sx, sy, sz)`` scale; metres.
        transform: ``(4, 4)`` float64, the shape's frame in the body's frame.
        rgba: colour, each in [0, 1].
        mesh: the mesh's URI for ``kind == "mesh"``, else ``""``.
    """

    body: str
    kind: str
    size: tuple[float, ...]
    transform: np.ndarray
    rgba: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)
    mesh: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "transform", readonly(self.transform, np.float64))
        object.__setattr__(self, "size", tuple(float(s) for s in self.size))


# ---------------------------------------------------------------------------------------------
# Building the built-in character
# ---------------------------------------------------------------------------------------------


@dataclass
class ArmDef:
    """What a builder tells the Character about one arm (names only; indices come later)."""

    joints: list[str]
    shoulder_body: str
    end_body: str
    end_offset: np.ndarray
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    neutral: np.ndarray | None = None
    torque_limits: np.ndarray | None = None


@dataclass
class Built:
    """A built or loaded skeleton (not yet in a world), its arms, finger DoF names and root joint name.

    ``trunk``: the built-in trunk's joints with DoFs (``waist``, ``neck``), each joint name -> its
    ``(3, 3)`` joint-frame rotation ``Rj`` (the child's rotation in its parent is ``Rj R_xyz(q) Rj^T``).
    ``warnings``: what loading a model file dropped or changed (pipeline/sim/models.py), one line each."""

    skeleton: Any
    arms: dict[str, ArmDef]
    finger_dofs: list[str]
    root_joint: str
    trunk: dict[str, np.ndarray] | None = None
    warnings: list[str] = field(default_factory=list)


TRUNK_AXES = np.column_stack([(0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)])
"""The trunk joints' frame in their parent's (body frames parallel to the world at the zero posture):
x along the body's +y (flexion, + forward), y along -x (lateral bending, + left), z up (axial rotation)."""


_COLOURS = {
    "torso": (0.55, 0.6, 0.7, 1.0),
    "pelvis": (0.5, 0.55, 0.65, 1.0),
    "head": (0.85, 0.75, 0.65, 1.0),
    "left": (0.35, 0.55, 0.85, 1.0),
    "right": (0.85, 0.45, 0.35, 1.0),
    "hand": (0.85, 0.75, 0.65, 1.0),
}


_ARM_COLLIDERS = ("upper_arm", "forearm", "hand")
# Not the pelvis: a hand swinging past the hips (walking) would strike it at speed, where a real hand
# passes beside the thigh; the character has no legs to collide with either.
_TRUNK_COLLIDERS = ("torso", "head")


def arm_collider(body: str) -> tuple[str, str] | None:
    """``self_collision: arms | hands``: ``(side, part)`` of a body that collides (``side`` ``""`` for the trunk and
    head), None for one that does not (fingers, the elbow links)."""
    if body in _TRUNK_COLLIDERS:
        return "", body
    side, _, part = body.partition("_")
    return (side, part) if side in SIDES and part in _ARM_COLLIDERS else None


def arm_collision_pair(a: str, b: str) -> bool:
    """Whether two bodies collide under ``self_collision: arms``: a hand or forearm with the trunk, the head
    or the other arm; the two upper arms with each other. Never two bodies of one arm."""
    ca, cb = arm_collider(a), arm_collider(b)
    if ca is None or cb is None or ca[0] == cb[0]:
        return False
    if "" in (ca[0], cb[0]):  # trunk/head with an arm: only its hand and forearm
        return (ca if ca[0] else cb)[1] in ("forearm", "hand")
    return True


class Builder:
    """Creates bodies, joints and shapes of the built-in character in one DART skeleton.

    Every body frame is parallel to the world frame at the zero posture (arms hanging straight down,
    palms facing the thighs, thumbs forward); offsets and axes are stated for the left side and
    mirrored for the right by ``M = diag(1, -1, 1)``: positions ``p -> M p`` and rotation axes
    ``a -> -M a``, so that a positive angle is the same anatomical motion on both sides.
    """

    def __init__(self, spec: CharacterSpec):
        self.spec = spec
        table = DE_LEVA[spec.sex]
        self.table = table
        self.s = spec.height_m / table["stature"]
        self.mass = spec.mass_kg if spec.mass_kg is not None else table["mass"] / table["stature"] ** 2 * spec.height_m**2
        self.skel = dart.dynamics.Skeleton("character")
        self.enforce = spec.enforce_limits
        self.shapes_self_collide = spec.self_collision

    # -- primitives ---------------------------------------------------------------------------
    def seg(self, key: str) -> tuple[Segment, float, float]:
        seg: Segment = self.table[key]
        return seg, seg.length * self.s, seg.mass * self.mass

    def body(self, bn: Any, name: str, mass: float, com: np.ndarray, inertia: np.ndarray) -> Any:
        bn.setName(name)
        bn.setInertia(dart.dynamics.Inertia(float(mass), np.asarray(com, float), np.asarray(inertia, float)))
        return bn

    def shape(self, bn: Any, shape: Any, R: np.ndarray, t: np.ndarray, rgba: tuple[float, ...] | None,
              collide: bool = True) -> None:
        """A shape node: drawn (``rgba``; None: collision only) and, where self-collision asks, collidable."""
        node = bn.createShapeNode(shape)
        node.setRelativeTransform(iso(R, t))
        if rgba is not None:
            node.createVisualAspect().setRGBA(np.asarray(rgba, float))
        mode = self.shapes_self_collide
        if collide and (mode is True or (mode in ("arms", "hands", "measure") and arm_collider(bn.getName()) is not None)):
            # Only worth its cost when something can collide: with self-collision off there is
            # nothing else in the world, and FCL would still run its broad phase every step.
            node.createCollisionAspect()
            # Frictionless: a contact's force then passes through a capsule's axis and cannot spin a limb
            # about it (the forearm's pronation has almost no inertia about that axis).
            node.createDynamicsAspect().setFrictionCoeff(0.0)

    def capsule(self, bn: Any, start: np.ndarray, end: np.ndarray, r: float, rgba: tuple[float, ...]) -> None:
        d = np.asarray(end, float) - np.asarray(start, float)
        length = float(np.linalg.norm(d))
        cyl = max(length - r, 1e-4)
        self.shape(bn, dart.dynamics.CapsuleShape(r, cyl), _align_z(d), (np.asarray(start) + np.asarray(end)) / 2, rgba)

    def set_dofs(self, joint: Any, names: Sequence[str], lower: Sequence[float], upper: Sequence[float]) -> None:
        for i, name in enumerate(names):
            joint.setDofName(i, name, True)
            joint.setPositionLowerLimit(i, float(lower[i]))
            joint.setPositionUpperLimit(i, float(upper[i]))
        joint.setLimitEnforcement(self.enforce)

    # -- the whole character ------------------------------------------------------------------
    def build(self) -> Built:
        spec, s = self.spec, self.s
        skel = self.skel
        head, l_head, m_head = self.seg("head")
        trunk, l_trunk, m_trunk = self.seg("trunk")
        # Vertical layout from de Leva's endpoints: VERT at the stature, CERV one head length
        # below, MIDH one CERV-MIDH length below that, MIDS (the shoulder centres) above MIDH.
        z_cerv = spec.height_m - l_head
        z_midh = z_cerv - self.table["trunk_cerv"] * s
        self.half_width = 0.5 * spec.arm.shoulder_width * spec.height_m

        waist, neck = spec.trunk.waist, spec.trunk.neck
        # With a waist the pelvis (de Leva's lower trunk, OMPH-MIDH) is the root and the torso hangs from it
        # at the navel (OMPH); the torso's frame stays at MIDH, so at the neutral posture every frame of the
        # torso and what hangs from it is where it is without a waist.
        l_lpt = self.seg("lower_trunk")[1] if waist else 0.0
        if spec.root == "free":
            props = dart.dynamics.FreeJointProperties()
            props.mName = "root"
            props.mT_ParentBodyToJoint = iso(t=(0.0, 0.0, z_midh))
            root_j, root_bn = skel.createFreeJointAndBodyNodePair(None, props)
            hold = spec.root_hold
            for i in range(6):
                k, c = (hold.angular_stiffness, hold.angular_damping) if i < 3 else (hold.linear_stiffness, hold.linear_damping)
                root_j.setSpringStiffness(i, k)
                root_j.setRestPosition(i, 0.0)
                root_j.setDampingCoefficient(i, c)
        else:
            root_j, root_bn = skel.createWeldJointAndBodyNodePair()
            root_j.setName("root")
            root_j.setTransformFromParentBodyNode(iso(t=(0.0, 0.0, z_midh)))
        width = max(2 * self.half_width - 2.4 * self._limb_radius("upper_arm"), 0.1 * s)
        trunk_joints: dict[str, np.ndarray] = {}
        if waist:
            pelvis = root_bn
            lpt = self.table["lower_trunk"]
            m_lpt = lpt.mass * self.mass
            I_lpt = m_lpt * np.diag([(lpt.r_sag * l_lpt) ** 2, (lpt.r_trans * l_lpt) ** 2, (lpt.r_long * l_lpt) ** 2])
            self.body(pelvis, "pelvis", m_lpt, (0.0, 0.0, l_lpt * (1.0 - lpt.com)), I_lpt)
            self.shape(pelvis, dart.dynamics.BoxShape(np.array([0.65 * width, width, l_lpt])), np.eye(3), np.array([0.0, 0.0, l_lpt / 2]), _COLOURS["pelvis"],
                       collide=spec.self_collision is True)
            torso = self.trunk_joint(pelvis, "waist", (0.0, 0.0, l_lpt), (0.0, 0.0, l_lpt))
            trunk_joints["waist"] = TRUNK_AXES
            m_torso, com, I_torso = self._upper_trunk_inertia(z_cerv - z_midh)
        else:
            torso = root_bn
            # Torso frame at MIDH; its CM is trunk.com of the way down from MIDS.
            m_torso = m_trunk
            com = np.array([0.0, 0.0, l_trunk * (1.0 - trunk.com)])
            I_torso = m_trunk * np.diag([(trunk.r_sag * l_trunk) ** 2, (trunk.r_trans * l_trunk) ** 2, (trunk.r_long * l_trunk) ** 2])
        self.body(torso, "torso", m_torso, com, I_torso)
        box = l_trunk - l_lpt
        self.shape(torso, dart.dynamics.BoxShape(np.array([0.65 * width, width, box])), np.eye(3), np.array([0.0, 0.0, l_lpt + box / 2]), _COLOURS["torso"],
                   collide=spec.self_collision is True)
        if spec.self_collision in ("arms", "hands", "measure"):
            self.trunk_collider(torso, 0.65 * width, width, l_lpt, l_trunk)
        self.capsule(torso, (0.0, -self.half_width, l_trunk), (0.0, self.half_width, l_trunk), 0.9 * self._limb_radius("upper_arm"), _COLOURS["torso"])
        self.capsule(torso, (0.0, 0.0, l_trunk), (0.0, 0.0, z_cerv - z_midh), 0.055 * s, _COLOURS["head"])

        if neck:
            head_bn = self.trunk_joint(torso, "neck", (0.0, 0.0, z_cerv - z_midh), (0.0, 0.0, 0.0))
            trunk_joints["neck"] = TRUNK_AXES
        else:
            neck_j, head_bn = skel.createWeldJointAndBodyNodePair(torso)
            neck_j.setName("neck")
            neck_j.setTransformFromParentBodyNode(iso(t=(0.0, 0.0, z_cerv - z_midh)))
        I_head = m_head * np.diag([(head.r_sag * l_head) ** 2, (head.r_trans * l_head) ** 2, (head.r_long * l_head) ** 2])
        head_com = np.array([0.0, 0.0, l_head * (1.0 - head.com)])
        self.body(head_bn, "head", m_head, head_com, I_head)
        self.shape(head_bn, dart.dynamics.SphereShape(0.09 * s), np.eye(3), head_com, _COLOURS["head"])

        arms: dict[str, ArmDef] = {}
        fingers: list[str] = []
        for side in SIDES:
            arms[side], f = self.arm(torso, side, l_trunk)
            fingers += f
        return Built(skeleton=skel, arms=arms, finger_dofs=fingers, root_joint="root", trunk=trunk_joints or None)

    def trunk_collider(self, bn: Any, depth: float, width: float, z0: float, z1: float) -> None:
        """``self_collision: arms | hands``: the trunk's collision shape (not drawn) for a box ``depth`` x ``width``
        from ``z0`` to ``z1`` (m, body frame): two upright capsules side by side, a rounded cross-section.
        A box's vertical edges would catch a forearm passing in front of the hips or chest that clears a
        real trunk (whose cross-section is rounded, and deeper than this box)."""
        r = 0.5 * depth
        off = max(0.5 * width - r, 0.0)
        for y in (-off, off):
            self.shape(bn, dart.dynamics.CapsuleShape(r, max(z1 - z0, 1e-3)), np.eye(3), np.array([0.0, y, 0.5 * (z0 + z1)]), None)

    def trunk_joint(self, parent: Any, name: str, at_parent: Sequence[float], at_child: Sequence[float]) -> Any:
        """A 3-DoF trunk joint (:data:`TRUNK_AXES`, the spec's limits, torque limits and damping) and its
        child body; ``at_parent``/``at_child``: the joint centre in each body's frame, m."""
        tr = self.spec.trunk
        props = dart.dynamics.EulerJointProperties()
        props.mName = name
        props.mT_ParentBodyToJoint = iso(TRUNK_AXES, at_parent)
        props.mT_ChildBodyToJoint = iso(TRUNK_AXES, at_child)
        j, child = self.skel.createEulerJointAndBodyNodePair(parent, props)
        dofs = TRUNK_JOINTS[name]
        lim = [np.radians(tr.limits_deg[d]) for d in dofs]
        self.set_dofs(j, list(dofs), [a[0] for a in lim], [a[1] for a in lim])
        for i, d in enumerate(dofs):
            j.setPosition(i, math.radians(tr.neutral_deg[d]))
            j.setForceLowerLimit(i, -float(tr.torque_limits[name]))
            j.setForceUpperLimit(i, float(tr.torque_limits[name]))
            j.setDampingCoefficient(i, tr.damping)
        return child

    def _upper_trunk_inertia(self, z_cerv: float) -> tuple[float, np.ndarray, np.ndarray]:
        """The torso above the waist (de Leva's upper + middle trunk, CERV-XYPH-OMPH): mass (kg), CM (m, in
        the torso frame at MIDH, CERV at ``z_cerv``) and inertia about the CM (kg·m^2, segment axes)."""
        parts = []
        top = z_cerv
        for key in ("upper_trunk", "mid_trunk"):
            seg, length, mass = self.seg(key)
            parts.append((mass, top - seg.com * length, mass * np.array([(seg.r_sag * length) ** 2, (seg.r_trans * length) ** 2, (seg.r_long * length) ** 2])))
            top -= length
        m = sum(p[0] for p in parts)
        zc = sum(p[0] * p[1] for p in parts) / m
        inertia = np.zeros(3)
        for mass, z, diag in parts:
            inertia += diag + mass * (z - zc) ** 2 * np.array([1.0, 1.0, 0.0])  # parallel axes, along z
        return m, np.array([0.0, 0.0, zc]), np.diag(inertia)

    def _limb_radius(self, key: str) -> float:
        _, length, mass = self.seg(key)
        return math.sqrt(mass / (TISSUE_DENSITY * math.pi * length))

    def arm(self, torso: Any, side: str, l_trunk: float) -> tuple[ArmDef, list[str]]:
        spec, skel = self.spec, self.skel
        sg = 1.0 if side == "left" else -1.0
        M = np.diag([1.0, sg, 1.0])

        def P(v: Sequence[float]) -> np.ndarray:  # mirror a position
            return M @ np.asarray(v, float)

        def A(v: Sequence[float]) -> np.ndarray:  # mirror a rotation axis (an axial vector)
            a = np.asarray(v, float)
            return sg * (M @ (a / np.linalg.norm(a)))

        arm = spec.arm
        layout = ARM_LAYOUTS[arm.layout]
        lim = {k: np.radians(v) for k, v in arm.limits_deg.items()}
        colour = _COLOURS[side]
        ua, l_ua, m_ua = self.seg("upper_arm")
        fa, l_fa, m_fa = self.seg("forearm")
        r_ua, r_fa = self._limb_radius("upper_arm"), self._limb_radius("forearm")

        # Shoulder: an EulerJoint (XYZ: R = Rx(q0) Ry(q1) Rz(q2)) in a joint frame whose axes are
        # e1 = the anterior-medial horizontal (elevation in the scapular plane, the plane normal to
        # e1), e2 = the posterior-medial horizontal (+ swings the arm out of that plane towards
        # anterior-medial), e3 = down the humerus (+ internal rotation). The middle angle is +-90
        # only with the humerus along +-e1, at the two ends of the human horizontal range.
        e1 = A((1.0, -1.0, 0.0))
        e2 = A((-1.0, -1.0, 0.0))
        e3 = np.cross(e1, e2)
        Rj = np.column_stack([e1, e2, e3])
        props = dart.dynamics.EulerJointProperties()
        props.mName = f"{side}_shoulder"
        props.mT_ParentBodyToJoint = iso(Rj, P((0.0, self.half_width, l_trunk)))
        props.mT_ChildBodyToJoint = iso(Rj)
        j, upper = skel.createEulerJointAndBodyNodePair(torso, props)
        self.set_dofs(j, [f"{side}_{d}" for d in layout[0][2]], [lim[d][0] for d in layout[0][2]], [lim[d][1] for d in layout[0][2]])
        I_ua = m_ua * np.diag([(ua.r_sag * l_ua) ** 2, (ua.r_trans * l_ua) ** 2, (ua.r_long * l_ua) ** 2])
        self.body(upper, f"{side}_upper_arm", m_ua, (0.0, 0.0, -ua.com * l_ua), I_ua)
        self.capsule(upper, (0.0, 0.0, 0.0), (0.0, 0.0, -l_ua), r_ua, colour)
        joints = [f"{side}_shoulder"]

        def revolute(parent: Any, name: str, dof: str, axis: np.ndarray, t: Sequence[float]) -> Any:
            p = dart.dynamics.RevoluteJointProperties()
            p.mName = name
            p.mAxis = axis
            p.mT_ParentBodyToJoint = iso(t=t)
            jj, bn = skel.createRevoluteJointAndBodyNodePair(parent, p)
            self.set_dofs(jj, [f"{side}_{dof}"], [lim[dof][0]], [lim[dof][1]])
            joints.append(name)
            return bn

        # Elbow flexion about the medio-lateral axis (+ brings the forearm forward).
        elbow_axis = A((0.0, -1.0, 0.0))
        # The forearm is turned to neutral (thumb forward) from de Leva's supinated anatomical
        # position, so its sagittal radius of gyration is about Y (the palm normal) here.
        I_fa = m_fa * np.diag([(fa.r_trans * l_fa) ** 2, (fa.r_sag * l_fa) ** 2, (fa.r_long * l_fa) ** 2])
        fa_com = (0.0, 0.0, -fa.com * l_fa)
        if arm.layout == "7dof":
            link = revolute(upper, f"{side}_elbow", "elbow_flexion", elbow_axis, (0.0, 0.0, -l_ua))
            # A near-massless link between the two elbow-centred joints; pronation turns the whole
            # forearm (the radius carries the hand), so the forearm's mass sits after it.
            self.body(link, f"{side}_elbow_link", 1e-4, (0.0, 0.0, 0.0), 1e-8 * np.eye(3))
            forearm = revolute(link, f"{side}_forearm", "forearm_pronation", A((0.0, 0.0, -1.0)), (0.0, 0.0, 0.0))
        else:
            forearm = revolute(upper, f"{side}_elbow", "elbow_flexion", elbow_axis, (0.0, 0.0, -l_ua))
        self.body(forearm, f"{side}_forearm", m_fa, fa_com, I_fa)
        self.capsule(forearm, (0.0, 0.0, 0.0), (0.0, 0.0, -l_fa), r_fa, colour)

        # Wrist: flexion (+ towards the palm) about the radio-ulnar axis, then deviation (+ radial).
        p = dart.dynamics.UniversalJointProperties()
        p.mName = f"{side}_wrist"
        p.mAxis = [A((-1.0, 0.0, 0.0)), A((0.0, -1.0, 0.0))]
        p.mT_ParentBodyToJoint = iso(t=(0.0, 0.0, -l_fa))
        jw, hand = skel.createUniversalJointAndBodyNodePair(forearm, p)
        wdofs = ("wrist_flexion", "wrist_deviation")
        self.set_dofs(jw, [f"{side}_{d}" for d in wdofs], [lim[d][0] for d in wdofs], [lim[d][1] for d in wdofs])
        joints.append(f"{side}_wrist")
        fingers = self.hand(hand, side, P, A)

        hd, l_wm, _ = self.seg("hand")
        end = l_wm if arm.end_point == "met3" else 0.5 * l_wm
        adef = ArmDef(joints=joints, shoulder_body="torso", end_body=f"{side}_hand", end_offset=np.array([0.0, 0.0, -end]))
        dofs = [d for _, _, names in layout for d in names]
        adef.lower = np.array([lim[d][0] for d in dofs])
        adef.upper = np.array([lim[d][1] for d in dofs])
        adef.neutral = np.radians([arm.neutral_deg[d] for d in dofs])
        adef.torque_limits = np.array([arm.torque_limits[jn] for jn, _, names in layout for _ in names])
        for jn in joints:
            jj = skel.getJoint(jn)
            for i in range(jj.getNumDofs()):
                jj.setDampingCoefficient(i, spec.arm.damping)
        return adef, fingers

    def hand(self, hand: Any, side: str, P: Any, A: Any) -> list[str]:
        """The palm (de Leva's hand minus the fingers) and five 4-DoF fingers; returns finger DoF names."""
        spec, skel = self.spec, self.skel
        hd, l_wm, m_hand = self.seg("hand")
        hl = self.table["hand_length"] * self.s
        breadth = HAND_BREADTH * hl
        hspec = spec.hand
        lim = {k: np.radians(v) for k, v in hspec.limits_deg.items()}
        neutral = {k: math.radians(v) for k, v in hspec.neutral_deg.items()}
        colour = _COLOURS["hand"]
        finger_dofs: list[str] = []
        # Palm frame (left): x radial (thumb side), y dorsal, z proximal; the palm faces -y.
        parts: list[tuple[float, np.ndarray]] = []  # (mass, CM in the palm frame) of each phalanx
        thumb_dir = np.array([math.sin(math.radians(THUMB_SPREAD_DEG)), 0.0, -math.cos(math.radians(THUMB_SPREAD_DEG))])
        flex = (-1.0, 0.0, 0.0)  # finger flexion: towards the palm
        if hspec.fingers:
            for finger in FINGERS:
                lengths = [f * hl for f in FINGER_LENGTHS[finger]]
                radii = [FINGER_RADIUS * hl * FINGER_FACTOR[finger] * k for k in SEGMENT_FACTOR]
                if finger == "thumb":
                    base = np.array([0.25 * breadth, -0.12 * breadth, -0.11 * hl])
                    direction = thumb_dir
                    # CMC: flexion across the palm (about the palm normal), then palmar abduction.
                    axes_first = [(0.0, 1.0, 0.0), tuple(np.cross((0.0, 1.0, 0.0), thumb_dir))]
                    hinge = (0.0, 1.0, 0.0)
                    names = ("cmc", "mcp", "ip")
                    keys = (("thumb_cmc_flexion", "thumb_cmc_abduction"), ("thumb_mcp",), ("thumb_ip",))
                    segs = ("metacarpal", "proximal", "distal")
                else:
                    z = -(l_wm - (METACARPAL_LENGTHS["middle"] - METACARPAL_LENGTHS[finger]) * hl)
                    base = np.array([MCP_ACROSS[finger] * breadth, 0.0, z])
                    direction = np.array([0.0, 0.0, -1.0])
                    toward = 1.0 if finger in ("index", "middle") else -1.0  # abduction: away from the middle finger
                    axes_first = [flex, (0.0, -toward, 0.0)]
                    hinge = flex
                    names = ("mcp", "pip", "dip")
                    keys = (("mcp_flexion", "mcp_abduction"), ("pip",), ("dip",))
                    segs = ("proximal", "middle", "distal")
                parent, offset = hand, P(base)
                origin = base.copy()
                for k in range(3):
                    jname = f"{side}_{finger}_{names[k]}"
                    dnames = [f"{side}_{finger}_{key.removeprefix('thumb_')}" for key in keys[k]]
                    if k == 0:
                        p = dart.dynamics.UniversalJointProperties()
                        p.mAxis = [A(axes_first[0]), A(axes_first[1])]
                        p.mName = jname
                        p.mT_ParentBodyToJoint = iso(t=offset)
                        jj, bn = skel.createUniversalJointAndBodyNodePair(parent, p)
                    else:
                        p = dart.dynamics.RevoluteJointProperties()
                        p.mAxis = A(hinge)
                        p.mName = jname
                        p.mT_ParentBodyToJoint = iso(t=offset)
                        jj, bn = skel.createRevoluteJointAndBodyNodePair(parent, p)
                    self.set_dofs(jj, dnames, [lim[key][0] for key in keys[k]], [lim[key][1] for key in keys[k]])
                    for i, key in enumerate(keys[k]):
                        # DART adds dt*d + dt^2*k to the joint's articulated inertia (implicit
                        # spring-damper), so tiny phalanges stay stable at 1 kHz.
                        jj.setSpringStiffness(i, hspec.stiffness)
                        jj.setDampingCoefficient(i, hspec.damping)
                        jj.setRestPosition(i, neutral[key])
                    finger_dofs += dnames
                    length, r = lengths[k], radii[k]
                    m = TISSUE_DENSITY * math.pi * r * r * length
                    com = direction * (length / 2)
                    Ra = _align_z(direction)
                    I_local = Ra @ _cylinder_inertia(m, r, length) @ Ra.T
                    Mi = np.diag([1.0, 1.0 if side == "left" else -1.0, 1.0])
                    I_local = Mi @ I_local @ Mi
                    self.body(bn, f"{side}_{finger}_{segs[k]}", m, P(com), I_local)
                    self.capsule(bn, P((0.0, 0.0, 0.0)), P(direction * length), r, colour)
                    parts.append((m, origin + com))
                    parent, offset = bn, P(direction * length)
                    origin = origin + direction * length
        m_fingers = sum(m for m, _ in parts)
        m_palm = m_hand - m_fingers
        if m_palm <= 0.2 * m_hand:
            raise ValueError(f"finger masses ({m_fingers:.3f} kg) leave too little of the hand's {m_hand:.3f} kg")
        # The palm's CM is placed so that palm + straight fingers have de Leva's hand CM
        # (hand.com of WJC-MET3 down the hand's long axis, on that axis).
        target = np.array([0.0, 0.0, -hd.com * l_wm]) * m_hand
        palm_com = (target - sum((m * c for m, c in parts), np.zeros(3))) / m_palm
        I_palm = m_palm * np.diag([(hd.r_trans * l_wm) ** 2, (hd.r_sag * l_wm) ** 2, (hd.r_long * l_wm) ** 2])
        self.body(hand, f"{side}_hand", m_palm, P(palm_com), I_palm)
        self.shape(
            hand,
            dart.dynamics.BoxShape(np.array([breadth, 0.33 * breadth, l_wm])),
            np.eye(3),
            P((-0.08 * breadth, 0.0, -0.5 * l_wm)),
            colour,
        )
        return finger_dofs


# ---------------------------------------------------------------------------------------------
# Reading back what was built
# ---------------------------------------------------------------------------------------------


def contact_pairs(result: Any) -> list[tuple[Any, Any]]:
    """The body-node pairs of a DART CollisionResult's contacts."""
    pairs = []
    for i in range(result.getNumContacts()):
        ct = result.getContact(i)
        pairs.append((ct.collisionObject1.getShapeFrame().getBodyNodePtr(), ct.collisionObject2.getShapeFrame().getBodyNodePtr()))
    return pairs


def read_shapes(bodies: Sequence[Any]) -> list[Shape]:
    """Every visual shape of the skeleton, as plain data (works for built-in and loaded models)."""
    out: list[Shape] = []
    for bn in bodies:
        for k in range(bn.getNumShapeNodes()):
            node = bn.getShapeNode(k)
            if not node.hasVisualAspect():
                continue
            shape = node.getShape()
            kind = shape.getType()
            T = node.getRelativeTransform().matrix()
            rgba = tuple(float(c) for c in node.getVisualAspect().getRGBA())
            mesh = ""
            if kind == "CapsuleShape":
                size: tuple[float, ...] = (shape.getRadius(), shape.getHeight())
            elif kind == "CylinderShape":
                size = (shape.getRadius(), shape.getHeight())
            elif kind == "SphereShape":
                size = (shape.getRadius(),)
            elif kind == "BoxShape":
                size = tuple(shape.getSize())
            elif kind == "EllipsoidShape":
                size = tuple(shape.getDiameters())
            elif kind == "MeshShape":
                size = tuple(shape.getScale())
                mesh = str(shape.getMeshUri())
            else:
                continue
            out.append(Shape(bn.getName(), kind.removesuffix("Shape").lower(), size, T, rgba, mesh))  # type: ignore[arg-type]
    return out

