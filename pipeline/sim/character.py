"""The DART character: a trunk fixed in the world (a waist and a neck optional), a head, two arms and two hands, built from YAML.

:class:`Character` is the facade over one DART world and skeleton: named arms, validated state access,
kinematics and dynamics, and :class:`~pipeline.sim.fast.FastHandle` (``Character.fast``) for the loops at the physics rate.
The parts live beside it: the anthropometric tables (anthropometry.py), the character files
(spec.py), the skeleton's construction (builder.py) and the batched kinematics (kinematics.py).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import dartpy as dart
import numpy as np

from pipeline.canonical import readonly
from pipeline.errors import ConfigError
from pipeline.sim import arm_geometry
from pipeline.sim.builder import (
    ArmDef,
    Builder,
    Shape,
    arm_collider,
    arm_collision_pair,
    contact_pairs,
    iso,
    read_shapes,
)
from pipeline.sim.fast import FastHandle
from pipeline.sim.kinematics import HAND_RADIAL_AXIS, Chain, right_jacobian
from pipeline.sim.models import DRAWN_KINDS, joint_capsules, load_model, model_arm_tables
from pipeline.sim.spec import CharacterSpec, load_spec, resolve_character_path
from pipeline.sim.trunk import TrunkJoint, builtin_trunk, model_trunk

__all__ = ["GRAVITY", "Arm", "Character", "Shape"]

GRAVITY = np.array([0.0, 0.0, -9.81])
"""World gravity, m/s^2 (Z up: the pipeline's canonical frame, see pipeline/canonical/)."""


@dataclass(frozen=True, eq=False)
class Arm:
    """One arm's chain as the controllers see it. Angles in radians, lengths in metres.

    Attributes:
        side: ``"left"`` or ``"right"``.
        dofs: ``(n,)`` int64, indices into the skeleton's generalized coordinates, chain order,
            shoulder first.
        joint_names: the chain's joints (a multi-DoF joint appears once).
        dof_names: ``n`` DoF names, in ``dofs`` order.
        lower, upper: ``(n,)`` float64 joint limits, rad.
        neutral: ``(n,)`` float64 neutral (initial) posture, rad, inside the limits.
        end_body: the body carrying the end point.
        end_offset: ``(3,)`` float64, the end point in ``end_body``'s frame, m.
        shoulder_body: the body the chain hangs from (the parent of its first joint; it does not
            move with the arm's DoFs): the torso for the built-in characters.
        length: shoulder joint centre to end point with the chain fully extended, m: the sum of the
            distances between successive joint centres and the end point (posture-independent).
        torque_limits: ``(n,)`` float64, N·m, symmetric (the controller clamps to +-limit).
        ball_dofs: ``(k,)`` int64 indices *into this arm's dofs* of BallJoint coordinates (rotation
            vectors; take errors with the log map). Empty for Euler/revolute chains.
        elbow: index into ``joint_names`` of the elbow joint (:func:`pipeline.sim.arm_geometry.elbow_index`),
            -1 for an arm without one.
        radial_axis: ``(3,)`` the hand's radial (thumb-side) direction in ``end_body``'s frame (the built-in
            palm's x axis; a model's from its file or :func:`pipeline.sim.arm_geometry.radial_axis`).
        velocity_limits: ``(n,)`` float64 rad/s, the model's joint speed limits (DART enforces them with the
            position limits; inf: none, as for the built-in arms); the planner keeps its steps within them.
    """

    side: str
    dofs: np.ndarray
    joint_names: tuple[str, ...]
    dof_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    neutral: np.ndarray
    end_body: str
    end_offset: np.ndarray
    shoulder_body: str
    length: float
    torque_limits: np.ndarray
    ball_dofs: np.ndarray
    elbow: int = -1
    radial_axis: np.ndarray = field(default_factory=lambda: HAND_RADIAL_AXIS.copy())
    velocity_limits: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.velocity_limits is None:
            object.__setattr__(self, "velocity_limits", np.full(len(self.dofs), np.inf))
        for key in ("dofs", "ball_dofs"):
            object.__setattr__(self, key, readonly(getattr(self, key), np.int64))
        for key in ("lower", "upper", "neutral", "end_offset", "torque_limits", "radial_axis", "velocity_limits"):
            object.__setattr__(self, key, readonly(getattr(self, key), np.float64))
        n = self.dofs.shape[0]
        if any(getattr(self, k).shape != (n,) for k in ("lower", "upper", "neutral", "torque_limits", "velocity_limits")):
            raise ValueError(f"arm {self.side}: per-DoF arrays must be ({n},)")

    @property
    def n(self) -> int:
        """Number of DoFs of this arm."""
        return int(self.dofs.shape[0])


# ---------------------------------------------------------------------------------------------
# The fast handle
# ---------------------------------------------------------------------------------------------


# ---------------------------------------------------------------------------------------------
# The character
# ---------------------------------------------------------------------------------------------


class Character:
    """A DART world holding one character, with named accessors for its arms.

    Frames and units: world frame right-handed, Z up, metres, radians, seconds (pipeline/canonical/).
    The built-in character faces +X with its left on +Y; its torso frame (and pelvis frame) sits at the mid-hip joint
    centres at the neutral posture, and its shoulder joint centres are at ``0.810 x height`` (male table; 1.418 m for
    1.75 m), ``shoulder_width x height`` apart. Each worker process builds its own Character:
    dartpy objects never cross processes (build one with ``Character.load`` or ``clone``).

    Attributes:
        fast: the :class:`~pipeline.sim.fast.FastHandle`, pre-bound DART calls that trust their inputs, for the loops at
            the physics rate (the facade's methods check theirs).
        world, skeleton: the dartpy World and Skeleton, for inspection and what the facade lacks
            (the loops use ``fast``).
        name: the character's name (its file stem).
        spec: the validated character file (a frozen CharacterSpec).
        source: the YAML it was loaded from (None when built from a spec).
        dt: physics time step, s.
        sides: the arms' sides, e.g. ``("left", "right")``.
        arms: per side, its :class:`Arm`.
        finger_dofs: ``(k,)`` int64 indices of the finger DoFs (springs hold them at neutral).
        speed_watched: ``(n_dofs,)`` 1.0 where a joint's speed counts towards divergence
            (:func:`~pipeline.sim.fast.check_state`), 0.0 on the passive finger DoFs (their states must still be finite).
        root_dofs: ``(6,)`` int64 indices of a free root's DoFs (rotation vector, then translation),
            empty for a fixed root.
        trunk: ``waist`` and/or ``neck`` -> :class:`~pipeline.sim.trunk.TrunkJoint` (built-in characters
            with ``trunk.waist`` / ``trunk.neck``, a model file's ``waist:`` / ``neck:``; empty otherwise).
        held_dofs: ``(h,)`` int64 indices of a model's DoFs outside the arms and its trunk joints (a robot's legs),
            held at their neutral (``hold_deg``, else 0 within the model's limits); empty for the built-in ones.
        body_dofs: ``(k,)`` int64 indices of the trunk's DoFs (waist then neck), then the held DoFs: servoed
            beside the arms by the same controllers.
        body_torque_limits: ``(k,)`` float64 N·m, the model's effort limits of ``body_dofs`` (inf: none).
        mirror_signs: ``(n_arm,)`` float64 of +-1, the left arm at ``S q`` mirrors the right at ``q`` (all 1 for
            the built-in arms; a robot's roll and yaw joints -1), or None where the arms are no mirror images.
        warnings: what loading a model file dropped or changed (missing meshes, a welded base, a turn).
        torso_neutral: ``(4, 4)`` the torso's world pose at the neutral posture: the torso-fixed frame
            (:meth:`torso_fixed`) in the world.
        torso_moves: whether any joint between the world and the torso has DoFs (a waist, a free root);
            False: the torso-fixed frame is the world frame and nothing is transformed.
        n_dofs: number of generalized coordinates of the skeleton.
        neutral: ``(n_dofs,)`` float64 neutral posture, rad (the state after load).
        body_names, joint_names, dof_names: in DART's order (``body_transforms`` uses body_names).
        shapes: tuple of :class:`Shape`, plain data to draw the character from body transforms (a model's
            bodies without a primitive shape: capsules between their joints, :func:`~pipeline.sim.models.joint_capsules`).
    """

    def __init__(self, spec: CharacterSpec, *, name: str, dt: float | None = None, source: str | Path | None = None):
        self.spec = spec
        self.name = name
        self.source = None if source is None else Path(source)
        self.dt = float(spec.dt if dt is None else dt)
        if not (0.0 < self.dt <= 0.05):
            raise ConfigError(name, f"dt: must be in (0, 0.05] s, got {self.dt}")
        built = Builder(spec).build() if spec.model is None else load_model(spec)
        skel = built.skeleton
        self.skeleton = skel
        skel.setSelfCollisionCheck(bool(spec.self_collision))
        skel.setAdjacentBodyCheck(False)
        world = dart.simulation.World()
        world.setGravity(GRAVITY)
        world.setTimeStep(self.dt)
        # DART 6.20 puts resting skeletons to sleep by default; a held posture must keep simulating
        # (and sleeping would make results depend on the history of speeds).
        opts = world.getDeactivationOptions()
        opts.mEnabled = False
        world.setDeactivationOptions(opts)
        if spec.self_collision:
            # FCL (DART's default) has no capsule here: it swaps in a 0.1 m sphere. Bullet has one.
            world.setCollisionDetector(dart.collision.BulletCollisionDetector())
        else:
            # Nothing else is in the world, so collision geometry would only cost a broad phase
            # every step (and FCL's complaints about capsules in loaded models).
            for i in range(skel.getNumBodyNodes()):
                bn = skel.getBodyNode(i)
                for k in range(bn.getNumShapeNodes()):
                    node = bn.getShapeNode(k)
                    if node.hasCollisionAspect():
                        node.removeCollisionAspect()
        world.addSkeleton(skel)
        self.world = world
        self._world_frame = dart.dynamics.Frame.World()

        self._bodies = [skel.getBodyNode(i) for i in range(skel.getNumBodyNodes())]
        self.body_names = tuple(b.getName() for b in self._bodies)
        self.joint_names = tuple(skel.getJoint(i).getName() for i in range(skel.getNumJoints()))
        self.n_dofs = int(skel.getNumDofs())
        self.dof_names = tuple(skel.getDof(i).getName() for i in range(self.n_dofs))
        where = str(self.source) if self.source is not None else name
        dof_index = {n: i for i, n in enumerate(self.dof_names)}
        self.finger_dofs = readonly([dof_index[n] for n in built.finger_dofs], np.int64)
        # 1 on the DoFs whose speed tells a diverging simulation, 0 on the passive fingers: a phalanx, a few
        # grams on a spring, flicks past 100 rad/s for a millisecond when its hand strikes the body.
        watched = np.ones(len(self.dof_names))
        watched[self.finger_dofs] = 0.0
        self.speed_watched = readonly(watched, np.float64)
        rj = skel.getJoint(built.root_joint)
        self.root_dofs = readonly([rj.getIndexInSkeleton(i) for i in range(rj.getNumDofs())], np.int64)

        neutral = np.zeros(self.n_dofs)
        for i in range(self.n_dofs):
            dof = skel.getDof(i)
            neutral[i] = dof.getRestPosition() if dof.getSpringStiffness() > 0 else dof.getPosition()
        self.arms: dict[str, Arm] = {}
        self._end: dict[str, Any] = {}
        self._end_frame: dict[str, Any] = {}
        self._first_joint: dict[str, Any] = {}
        self._jac_cols: dict[str, np.ndarray] = {}
        self._chains: dict[str, Chain] = {}
        for side, adef in built.arms.items():
            arm = self._make_arm(side, adef, where)
            neutral[arm.dofs] = arm.neutral
            self.arms[side] = arm
        self.sides = tuple(self.arms)
        self.trunk: dict[str, TrunkJoint] = builtin_trunk(skel, built.trunk, neutral) if spec.model is None else model_trunk(
            skel, spec, neutral, {j for a in self.arms.values() for j in a.joint_names},
            [a.shoulder_body for a in self.arms.values()], where)
        self.held_dofs = readonly(self._held(neutral, where), np.int64)
        trunk_dofs = [int(i) for t in self.trunk.values() for i in t.dofs]
        self.body_dofs = readonly(trunk_dofs + self.held_dofs.tolist(), np.int64)
        lim = np.array([skel.getDof(int(i)).getForceUpperLimit() for i in self.body_dofs])
        self.body_torque_limits = readonly(np.where(np.isfinite(lim) & (lim > 0), lim, np.inf), np.float64)
        self.neutral = readonly(neutral, np.float64)
        self.warnings = tuple(built.warnings)
        shapes = read_shapes(self._bodies)
        if spec.model is not None:
            shapes += joint_capsules(self._bodies, {sh.body for sh in shapes if sh.kind in DRAWN_KINDS})
        self.shapes = tuple(shapes)
        self.reset()
        torso = skel.getBodyNode("torso")
        if torso is None and self.arms:
            torso = skel.getBodyNode(next(iter(self.arms.values())).shoulder_body)
        self._torso = torso
        self.torso_moves = torso is not None and self._moves(torso)
        self.torso_neutral = readonly(np.eye(4) if torso is None else torso.getWorldTransform().matrix(), np.float64)
        self.fast = FastHandle(skel, world, {s: a.dofs.tolist() for s, a in self.arms.items()}, self._end_frame,
                               torso if self.torso_moves else None, np.array(self.torso_neutral))
        if self.torso_moves:
            for chain in self._chains.values():
                chain.frame = self.fixed_from_world
        self._measure_arms()
        if spec.self_collision:
            self._filter_designed_contacts()

    def _dof_joints(self) -> dict[int, Any]:
        """DoF index -> the joint it belongs to (dartpy's DoF has no getJoint)."""
        skel = self.skeleton
        return {j.getIndexInSkeleton(k): j for j in (skel.getJoint(i) for i in range(skel.getNumJoints()))
                for k in range(j.getNumDofs())}

    def _held(self, neutral: np.ndarray, where: str) -> list[int]:
        """The DoFs outside the arms, the fingers, the trunk joints and a free root (a robot's legs, a waist or
        head its file does not map): held by the arms' controllers at ``hold_deg`` (0 clipped into the model's limits), which is
        written into ``neutral`` ``(n_dofs,)``; their joints keep the model's limits, enforced as the arms'."""
        skel = self.skeleton
        taken = {int(i) for a in self.arms.values() for i in a.dofs}
        taken |= {int(i) for i in self.finger_dofs} | {int(i) for i in self.root_dofs}
        taken |= {int(i) for t in self.trunk.values() for i in t.dofs}
        held = [i for i in range(self.n_dofs) if i not in taken]
        owner = self._dof_joints()
        names = {self.dof_names[i]: i for i in held}
        hold = self.spec.hold_deg if self.spec.model is not None else {}
        for name in hold:
            if name not in names:
                raise ConfigError(where, f"hold_deg: {name!r} is not a DoF outside the arms, waist and neck; those are: {', '.join(names) or '(none)'}")
        for i in held:
            dof = skel.getDof(i)
            value = hold.get(self.dof_names[i])
            if value is not None:
                q = float(value) if owner[i].getType() == "PrismaticJoint" else math.radians(float(value))
            else:
                q = 0.0 if dof.getSpringStiffness() == 0 else neutral[i]
            lo, hi = dof.getPositionLowerLimit(), dof.getPositionUpperLimit()
            if value is not None and not (lo - 1e-9 <= q <= hi + 1e-9):
                raise ConfigError(where, f"hold_deg.{self.dof_names[i]}: {value} is outside the model's limits")
            neutral[i] = min(max(q, lo), hi)
        for j in {id(owner[i]): owner[i] for i in held}.values():
            j.setLimitEnforcement(self.spec.enforce_limits)
        return held

    def _measure_arms(self) -> None:
        """Each arm's elbow, shoulder centre, reach, radial axis, and the arms' mirror signs, from the model
        (:mod:`pipeline.sim.arm_geometry`); the built-in arms keep their designed shoulder centre, length and
        radial axis. Read at the neutral posture (the radial axis and the mirror at the arms' zero posture)."""
        skel = self.skeleton
        model = self.spec.model is not None
        self._shoulder_centre: dict[str, tuple[Any, np.ndarray]] = {}
        zero = np.array(self.neutral)
        for arm in self.arms.values():
            zero[arm.dofs] = 0.0
        for side, arm in list(self.arms.items()):
            joints = [skel.getJoint(n) for n in arm.joint_names]
            elbow = arm_geometry.elbow_index(joints, arm.length)
            base = skel.getBodyNode(arm.shoulder_body)
            T = base.getWorldTransform().matrix()
            centre = arm_geometry.shoulder_centre(joints, elbow) if model else self._joint_centre(joints[0])
            self._shoulder_centre[side] = (base, T[:3, :3].T @ (centre - T[:3, 3]))
            changes: dict[str, Any] = {"elbow": elbow}
            if model:
                changes["length"] = arm_geometry.reach(lambda Q, s=side: self.fk_many(s, Q), self.torso_fixed(centre),
                                                       arm.lower, arm.upper)
                given = self.spec.arms[side].radial_axis
                if given is not None:
                    changes["radial_axis"] = np.asarray(given, float) / np.linalg.norm(given)
                else:
                    skel.setPositions(zero)
                    end = self._end[side]
                    el = self._joint_centre(joints[elbow]) if elbow >= 0 else centre
                    changes["radial_axis"] = arm_geometry.radial_axis(
                        end.getWorldTransform().matrix()[:3, :3], self._joint_centre(joints[-1]),
                        self._end_world(end, arm.end_offset), el)
                    skel.setPositions(np.array(self.neutral))
            self.arms[side] = dataclasses.replace(arm, **changes)
        self.mirror_signs = self._mirror_signs(zero)

    def _mirror_signs(self, zero: np.ndarray) -> np.ndarray | None:
        if set(self.arms) != {"left", "right"}:
            return None
        left, right = self.arms["left"], self.arms["right"]
        if left.n != right.n:
            return None
        skel = self.skeleton
        skel.setPositions(zero)

        def axes(arm: Arm) -> list[np.ndarray | None]:
            out: list[np.ndarray | None] = []
            for d in arm.dofs:
                j = owner[int(d)]
                out.append(arm_geometry.joint_axis(j)[1] if j.getNumDofs() == 1 else None)
            return out

        owner = self._dof_joints()
        a_left, a_right = axes(left), axes(right)
        skel.setPositions(np.array(self.neutral))
        mid = 0.5 * (self.shoulder_point("left") + self.shoulder_point("right"))
        Q = np.random.default_rng(0).uniform(right.lower, right.upper, size=(64, right.n))

        def check(S: np.ndarray) -> float:
            p = self.fk_many("right", Q) - mid
            p[:, 1] *= -1.0
            return float(np.abs(self.fk_many("left", Q * S) - (p + mid)).max())

        return arm_geometry.mirror_signs(a_left, a_right, check)

    @staticmethod
    def _moves(body: Any) -> bool:
        while body is not None:
            if body.getParentJoint().getNumDofs() > 0:
                return True
            body = body.getParentBodyNode()
        return False

    def fixed_from_world(self) -> np.ndarray:
        """``(4, 4)``: world -> torso-fixed frame at the current state (``T_torso_neutral inv(T_torso_now)``)."""
        T = self._torso.getWorldTransform().matrix()
        R = self.torso_neutral[:3, :3] @ T[:3, :3].T
        M = np.eye(4)
        M[:3, :3] = R
        M[:3, 3] = self.torso_neutral[:3, 3] - R @ T[:3, 3]
        return M

    def torso_fixed(self, points: np.ndarray) -> np.ndarray:
        """World points ``(..., 3)`` m -> the **torso-fixed frame** at the current state, ``(..., 3)`` m.

        The torso-fixed frame is the world frame as it is with the torso at its neutral posture
        (:attr:`torso_neutral`): ``T_torso_neutral inv(T_torso_now) p``. The arms' targets, the learned
        map (learned with the torso at neutral) and every arm measurement of the loops live in it, so they
        stay valid while the torso turns. Where the torso cannot move (welded to the world: the paper's
        character) it is the world frame and the points are returned as they are.
        """
        p = np.asarray(points, dtype=np.float64)
        if not self.torso_moves:
            return p
        M = self.fixed_from_world()
        return p @ M[:3, :3].T + M[:3, 3]

    def _filter_designed_contacts(self) -> None:
        # Bodies two joints apart (across the massless elbow link, palm and middle phalanges) and
        # bodies already touching at the neutral posture overlap by design: never collide them.
        solver = self.world.getConstraintSolver()
        option = solver.getCollisionOption()
        filt = option.collisionFilter
        self._count_option = option
        mode = self.spec.self_collision
        if mode in ("arms", "hands", "measure"):
            # Contacts only between the pairs of arm_collision_pair (a hand or forearm with the trunk, the head
            # or the other arm), with "hands" only those with a hand; every such pair is counted
            # (deepest_contact), by its own filter on the same collision group.
            count = dart.collision.BodyNodeCollisionFilter()
            self._count_option = dart.collision.CollisionOption(True, 1000, count)
            coll = [bn for bn in self._bodies if arm_collider(bn.getName()) is not None]
            for i, a in enumerate(coll):
                for b in coll[i + 1 :]:
                    na, nb = a.getName(), b.getName()
                    pair = arm_collision_pair(na, nb)
                    if not pair:
                        count.addBodyNodePairToBlackList(a, b)
                    hand = na.endswith("_hand") or nb.endswith("_hand")
                    if not pair or mode == "measure" or (mode == "hands" and not hand):
                        filt.addBodyNodePairToBlackList(a, b)
        for bn in self._bodies:
            parent = bn.getParentBodyNode()
            grand = parent.getParentBodyNode() if parent is not None else None
            if grand is not None:
                filt.addBodyNodePairToBlackList(bn, grand)
        result = dart.collision.CollisionResult()
        solver.getCollisionGroup().collide(option, result)
        for bn1, bn2 in contact_pairs(result):
            filt.addBodyNodePairToBlackList(bn1, bn2)

    # -- construction helpers -----------------------------------------------------------------
    def _make_arm(self, side: str, adef: ArmDef, where: str) -> Arm:
        skel = self.skeleton
        key = f"arms.{side}"
        joints = []
        for jn in adef.joints:
            if skel.getJoint(jn) is None:
                raise ConfigError(where, f"{key}.joints: no joint {jn!r}; the model has {', '.join(self.joint_names)}")
            j = skel.getJoint(jn)
            if j.getNumDofs() == 0:
                raise ConfigError(where, f"{key}.joints: {jn!r} is a {j.getType()} with no DoFs")
            joints.append(j)
        for body in (adef.shoulder_body, adef.end_body):
            if skel.getBodyNode(body) is None:
                raise ConfigError(where, f"{key}: no body {body!r}; the model has {', '.join(self.body_names)}")
        end = skel.getBodyNode(adef.end_body)
        first = joints[0]
        base = first.getParentBodyNode()
        base_name = base.getName() if base is not None else "world"
        if base_name != adef.shoulder_body:
            raise ConfigError(
                where, f"{key}.shoulder: {adef.shoulder_body!r} is not the parent body of the first joint {first.getName()!r} (that is {base_name!r})"
            )
        # The path of joints from the shoulder body down to the end body, shoulder first.
        path: list[Any] = []
        bn = end
        while bn is not None and bn.getName() != base_name:
            path.append(bn.getParentJoint())
            bn = bn.getParentBodyNode()
        if bn is None:
            raise ConfigError(where, f"{key}: end_effector {adef.end_body!r} does not hang from {base_name!r}")
        path.reverse()
        on_path = [j.getName() for j in path]
        for j in joints:
            if j.getName() not in on_path:
                raise ConfigError(where, f"{key}.joints: {j.getName()!r} is not on the chain from {base_name!r} to {adef.end_body!r}")
        order = [n for n in on_path if n in adef.joints]
        if order != list(adef.joints):
            raise ConfigError(where, f"{key}.joints: list them shoulder first along the chain: {', '.join(order)}")
        dofs = [j.getIndexInSkeleton(i) for j in joints for i in range(j.getNumDofs())]
        kinds = [j.getType() for j in joints for _ in range(j.getNumDofs())]
        ball = [k for k, kind in enumerate(kinds) if kind == "BallJoint"]
        spec_arm = self.spec.arms.get(side) if self.spec.model is not None else None
        lower, upper, neutral, torque = adef.lower, adef.upper, adef.neutral, adef.torque_limits
        if spec_arm is not None:
            lower, upper, neutral, torque = model_arm_tables(self.skeleton, spec_arm, dofs, key, where)
        # DART's dependent-DoF order for the end body's Jacobian columns: map ours onto it.
        dep = [end.getDependentGenCoordIndex(i) for i in range(end.getNumDependentGenCoords())]
        self._jac_cols[side] = np.array([dep.index(d) for d in dofs], dtype=np.int64)
        self._end[side] = end
        # A frame on the end body at the end point: DART keeps its world transform up to date, so a read is
        # one call (the kinematic loop reads it every tick, with its caches cold after the physics).
        self._end_frame[side] = dart.dynamics.SimpleFrame(end, f"{side}_end_point", iso(t=adef.end_offset))
        self._first_joint[side] = first
        self._chains[side] = Chain(skel, base, path, dofs, np.asarray(adef.end_offset, float))
        for k, d in enumerate(dofs):
            dof = skel.getDof(d)
            dof.setPositionLowerLimit(float(lower[k]))
            dof.setPositionUpperLimit(float(upper[k]))
            dof.setForceLowerLimit(-float(torque[k]))
            dof.setForceUpperLimit(float(torque[k]))
        for j in joints:
            j.setLimitEnforcement(self.spec.enforce_limits)
        length = self._chain_length(joints, end, np.asarray(adef.end_offset, float))
        return Arm(
            side=side,
            dofs=np.array(dofs),
            joint_names=tuple(j.getName() for j in joints),
            dof_names=tuple(skel.getDof(d).getName() for d in dofs),
            lower=lower,
            upper=upper,
            neutral=neutral,
            end_body=adef.end_body,
            end_offset=adef.end_offset,
            shoulder_body=base_name,
            length=length,
            torque_limits=torque,
            ball_dofs=np.array(ball, dtype=np.int64).reshape(-1),
            velocity_limits=np.array([min(-skel.getDof(d).getVelocityLowerLimit(), skel.getDof(d).getVelocityUpperLimit())
                                      for d in dofs]),
        )

    def _chain_length(self, joints: list[Any], end: Any, offset: np.ndarray) -> float:
        # Joint centres are rigidly linked in pairs, so the sum of their distances (plus the last to
        # the end point) is the fully extended length whatever the current posture.
        pts = [self._joint_centre(j) for j in joints]
        pts.append(self._end_world(end, offset))
        return float(sum(np.linalg.norm(b - a) for a, b in zip(pts, pts[1:], strict=False)))

    @staticmethod
    def _joint_centre(joint: Any) -> np.ndarray:
        child = joint.getChildBodyNode()
        T = child.getWorldTransform().matrix() @ joint.getTransformFromChildBodyNode().matrix()
        return T[:3, 3].copy()

    @staticmethod
    def _end_world(body: Any, offset: np.ndarray) -> np.ndarray:
        T = body.getWorldTransform().matrix()
        return T[:3, :3] @ offset + T[:3, 3]

    # -- loading ------------------------------------------------------------------------------
    @classmethod
    def load(cls, name_or_path: str | Path, *, dt: float | None = None, height_m: float | None = None) -> Character:
        """Build a built-in character (``pipeline/characters/<name>.yaml``) or one from a YAML path.

        Args:
            name_or_path: a built-in character's name (``"default"``, ``"paper6dof"``) or a path.
            dt: physics time step, s; None: the file's ``dt`` (default 0.001).
            height_m: built-in characters only: stature, m, replacing the file's (mass keeps the
                file's BMI).
        """
        path = resolve_character_path(name_or_path)
        spec = load_spec(path, height_m=height_m)
        return cls(spec, name=path.stem, dt=dt, source=path)

    def clone(self) -> Character:
        """A new, independent world and skeleton with the same spec and the same state."""
        other = Character(self.spec, name=self.name, dt=self.dt, source=self.source)
        other.set_positions(self.positions())
        other.set_velocities(self.velocities())
        other.world.setTime(self.world.getTime())
        return other

    # -- state --------------------------------------------------------------------------------
    def reset(self) -> None:
        """Neutral posture, zero velocities, time 0."""
        self.skeleton.setPositions(np.array(self.neutral))
        self.skeleton.setVelocities(np.zeros(self.n_dofs))
        self.skeleton.resetGeneralizedForces()
        self.world.setTime(0.0)

    @property
    def time(self) -> float:
        """Simulated time, s."""
        return float(self.world.getTime())

    def positions(self) -> np.ndarray:
        """``(n_dofs,)`` generalized coordinates, rad (m for a free root's translation)."""
        return np.asarray(self.skeleton.getPositions(), dtype=np.float64)

    def velocities(self) -> np.ndarray:
        """``(n_dofs,)`` generalized velocities, rad/s (m/s)."""
        return np.asarray(self.skeleton.getVelocities(), dtype=np.float64)

    def set_positions(self, q: np.ndarray) -> None:
        """Set all ``(n_dofs,)`` coordinates (no clamping to limits)."""
        self.skeleton.setPositions(self._vec(q, self.n_dofs, "q"))

    def set_velocities(self, qd: np.ndarray) -> None:
        """Set all ``(n_dofs,)`` generalized velocities."""
        self.skeleton.setVelocities(self._vec(qd, self.n_dofs, "qd"))

    def set_arm_positions(self, side: str, q_arm: np.ndarray) -> None:
        """Set one arm's ``(n_arm,)`` coordinates, rad; the other DoFs keep theirs."""
        arm = self.arm(side)
        self.skeleton.setPositions(arm.dofs.tolist(), self._vec(q_arm, arm.n, "q_arm"))

    def arm(self, side: str) -> Arm:
        try:
            return self.arms[side]
        except KeyError:
            raise KeyError(f"{self.name}: no {side!r} arm; sides: {', '.join(self.sides)}") from None

    @staticmethod
    def _vec(v: Any, n: int, what: str) -> np.ndarray:
        a = np.asarray(v, dtype=np.float64)
        if a.shape != (n,):
            raise ValueError(f"{what} must be ({n},), got {a.shape}")
        return a

    # -- kinematics ---------------------------------------------------------------------------
    def end_point(self, side: str) -> np.ndarray:
        """``(3,)`` position of the arm's end point in the torso-fixed frame (:meth:`torso_fixed`), m."""
        try:
            return self.fast.end_point(side)
        except KeyError:
            self.arm(side)  # the error that names the sides
            raise

    def shoulder_point(self, side: str) -> np.ndarray:
        """``(3,)`` position of the shoulder centre, torso-fixed frame, m: the first arm joint's centre for the
        built-in characters, a model's the point nearest its shoulder joints' axes
        (:func:`pipeline.sim.arm_geometry.shoulder_centre`); fixed on the shoulder body."""
        self.arm(side)
        body, offset = self._shoulder_centre[side]
        return self.torso_fixed(self._end_world(body, offset))

    def bone_lengths(self, side: str) -> tuple[float, float, float] | None:
        """The arm's upper arm, forearm and hand lengths, m: its successive distinct joint centres (joints at
        one centre count once: an elbow and a pronation joint) and its end point, where the chain has
        exactly three such centres (shoulder, elbow, wrist); else None. Posture-independent."""
        arm = self.arm(side)
        pts = [self._joint_centre(self.skeleton.getJoint(n)) for n in arm.joint_names] + [self.end_point(side)]
        centres = [pts[0]]
        for p in pts[1:]:
            if np.linalg.norm(p - centres[-1]) > 1e-6:
                centres.append(p)
        if len(centres) != 4:
            return None
        ua, fa, hd = (float(np.linalg.norm(b - a)) for a, b in zip(centres, centres[1:], strict=False))
        return ua, fa, hd

    def jacobian(self, side: str) -> np.ndarray:
        """``(3, n_arm)`` d(end point)/d(arm coordinates), torso-fixed frame, m/rad: the derivative of :meth:`fk`.

        DART's analytic BodyNode Jacobian has one column per *dependent* DoF of the end body (the
        DoFs on its path to the root, in DART's order); we pick and reorder the arm's. For a
        BallJoint DART's columns are w.r.t. its generalized *velocity* (the child's angular velocity,
        R' = R [w]x), not the rotation vector's rate; we multiply them by the SO(3) right Jacobian
        so that every column is d fk / d q (identical for Euler and revolute DoFs).
        """
        arm = self.arm(side)
        # In the torso's coordinates where the torso moves: the torso-fixed frame turned by the torso's neutral
        # orientation (the identity for the built-in characters).
        frame = self._torso if self.torso_moves else self._world_frame
        J = np.asarray(self._end[side].getLinearJacobian(arm.end_offset, frame), dtype=np.float64)
        J = J[:, self._jac_cols[side]]
        if self.torso_moves and self.fast._torso_R is not None:
            J = self.fast._torso_R @ J
        for k in range(0, arm.ball_dofs.size, 3):
            cols = arm.ball_dofs[k : k + 3]
            r = np.asarray(self.skeleton.getPositions(arm.dofs[cols].tolist()))
            J[:, cols] = J[:, cols] @ right_jacobian(r)
        return J

    def ik(self, side: str, target: np.ndarray, q0: np.ndarray | None = None, iters: int = 200) -> np.ndarray:
        """An arm posture ``(n_arm,)`` rad inside the limits whose end point is nearest ``target`` ``(3,)`` m.

        Damped least squares from ``q0`` (default: the neutral posture), clamped to the limits at each
        iteration; kinematic only, and the character's state is restored. For placing an arm at the
        start of a tracked path before the simulation starts.
        """
        arm = self.arm(side)
        target = self._vec(target, 3, "target")
        idx = arm.dofs.tolist()
        saved = np.asarray(self.skeleton.getPositions(idx))
        q = np.clip(arm.neutral if q0 is None else self._vec(q0, arm.n, "q0"), arm.lower, arm.upper).astype(np.float64)
        lam2 = (0.05 * arm.length) ** 2
        try:
            for _ in range(iters):
                self.skeleton.setPositions(idx, q)
                e = target - self.end_point(side)
                if e @ e < (1e-4 * arm.length) ** 2:
                    break
                J = self.jacobian(side)
                dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(3), e)
                q = np.clip(q + dq, arm.lower, arm.upper)
            return q
        finally:
            self.skeleton.setPositions(idx, saved)

    def fk(self, side: str, q_arm: np.ndarray) -> np.ndarray:
        """``(3,)`` end point (torso-fixed frame) for arm posture ``q_arm`` ``(n_arm,)`` rad; the state is restored."""
        arm = self.arm(side)
        q_arm = self._vec(q_arm, arm.n, "q_arm")
        saved = np.asarray(self.skeleton.getPositions(arm.dofs.tolist()))
        idx = arm.dofs.tolist()
        self.skeleton.setPositions(idx, q_arm)
        try:
            return self.end_point(side)
        finally:
            self.skeleton.setPositions(idx, saved)

    def fk_many(self, side: str, Q: np.ndarray, *, chunk: int = 20000) -> np.ndarray:
        """``(N, 3)`` end points (torso-fixed frame) for ``(N, n_arm)`` arm postures (rad), kinematics only.

        Batched numpy over the chain read from DART (joint frames and axes); other DoFs stay at
        their current values and the state is untouched. Joint types without a batched form fall
        back to DART, one posture at a time.
        """
        arm = self.arm(side)
        Q = np.asarray(Q, dtype=np.float64)
        if Q.ndim != 2 or Q.shape[1] != arm.n:
            raise ValueError(f"Q must be (N, {arm.n}), got {Q.shape}")
        chain = self._chains[side]
        chain.refresh()  # non-arm joints on the path (if any) at their current values
        if not chain.supported:
            return np.array([self.fk(side, q) for q in Q]).reshape(-1, 3)
        out = np.empty((Q.shape[0], 3))
        for i in range(0, Q.shape[0], chunk):
            out[i : i + chunk] = chain(Q[i : i + chunk])
        return out

    # -- dynamics -----------------------------------------------------------------------------
    def mass_matrix(self) -> np.ndarray:
        """``(n_dofs, n_dofs)`` joint-space inertia M(q), kg·m^2 (kg for translations)."""
        return np.asarray(self.skeleton.getMassMatrix(), dtype=np.float64)

    def gravity_forces(self) -> np.ndarray:
        """``(n_dofs,)`` g(q) in DART's sign: tau = M qdd + c + g, so gravity compensation *adds* +g (N·m)."""
        return np.asarray(self.skeleton.getGravityForces(), dtype=np.float64)

    def coriolis_gravity(self) -> np.ndarray:
        """``(n_dofs,)`` c(q, qd) + g(q), same sign convention as :meth:`gravity_forces` (N·m)."""
        return np.asarray(self.skeleton.getCoriolisAndGravityForces(), dtype=np.float64)

    def step(self, tau: np.ndarray) -> None:
        """Apply joint torques ``(n_dofs,)`` (N·m; no clamping, see Arm.torque_limits) for one step.

        Checks ``tau``'s shape; the loops at the physics rate call ``fast.set_forces`` and ``fast.step``."""
        self.skeleton.setForces(self._vec(tau, self.n_dofs, "tau"))
        self.world.step()

    def deepest_contact(self) -> tuple[float, str]:
        """The deepest contact between two of the character's bodies at the current posture: depth (m, 0
        without contact; DART's ``penetrationDepth``) and ``"a|b"`` (the two bodies in :attr:`body_names`
        order; ``""`` without contact). ``(nan, "")`` for a character without self-collision.

        ``self_collision: arms | hands`` counts every pair of :func:`~pipeline.sim.builder.arm_collision_pair`
        (with ``hands``, also those that DART lets pass: a forearm in the trunk); ``true`` those DART
        collides. One collision check (Bullet) of the current posture: the tracking loop calls it at the
        recording rate.
        """
        if not self.spec.self_collision:
            return math.nan, ""
        result = dart.collision.CollisionResult()
        self.world.getConstraintSolver().getCollisionGroup().collide(self._count_option, result)
        best, pair = 0.0, ""
        for i in range(result.getNumContacts()):
            ct = result.getContact(i)
            if ct.penetrationDepth > best:
                best = float(ct.penetrationDepth)
                a = ct.collisionObject1.getShapeFrame().getBodyNodePtr().getName()
                b = ct.collisionObject2.getShapeFrame().getBodyNodePtr().getName()
                pair = f"{a}|{b}" if self.body_names.index(a) <= self.body_names.index(b) else f"{b}|{a}"
        return best, pair

    def finger_points(self, side: str) -> np.ndarray:
        """``(5, 4, 3)`` m, world: each finger's chain (:data:`pipeline.canonical.FINGER_POINTS`, fingers in
        :data:`pipeline.canonical.FINGERS` order) at the current posture: its three joint centres (the
        phalanges' body origins) and its tip (the distal capsule's end); NaN for a hand without fingers."""
        from pipeline.canonical import FINGERS

        out = np.full((len(FINGERS), 4, 3), np.nan)
        segs = {"thumb": ("metacarpal", "proximal", "distal")}
        for i, finger in enumerate(FINGERS):
            names = [f"{side}_{finger}_{seg}" for seg in segs.get(finger, ("proximal", "middle", "distal"))]
            bodies = [self.skeleton.getBodyNode(n) for n in names]
            if any(b is None for b in bodies):
                continue
            for k, b in enumerate(bodies):
                out[i, k] = b.getWorldTransform().translation()
            # The distal capsule runs from the joint along its z axis: the tip is its far end (cylinder + radius).
            node = bodies[2].getShapeNode(0)
            shape = node.getShape()
            T = bodies[2].getWorldTransform().matrix() @ node.getRelativeTransform().matrix()
            out[i, 3] = T[:3, 3] + T[:3, 2] * (0.5 * shape.getHeight() + 0.5 * shape.getRadius())
        return out

    def finger_lengths(self, side: str) -> np.ndarray | None:
        """``(5, 3)`` m, each finger's three bones (:meth:`finger_points`' chain, base to tip; the posture
        does not change them); None for a hand without fingers."""
        lengths = np.linalg.norm(np.diff(self.finger_points(side), axis=1), axis=2)
        return None if np.isnan(lengths).all() else lengths

    def body_transforms(self) -> np.ndarray:
        """``(B, 4, 4)`` float64 world poses of the bodies, in ``body_names`` order."""
        return np.stack([b.getWorldTransform().matrix() for b in self._bodies])
