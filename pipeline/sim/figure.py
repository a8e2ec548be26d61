"""The character's anatomical points and frames (shoulder, elbow, wrist, hand; hand, torso, head) from its body poses.

What the metrics compare with the capture's retargeted channels (:mod:`pipeline.canonical.channels`),
made with the same recipes (:mod:`pipeline.anatomy`) from the character's own anatomy:

* per arm, the **shoulder**, **elbow** and **wrist** joint centres and the **hand**, the arm's end point
  (``Character.end_point``: the head of the 3rd metacarpal for the built-in character); the **hand
  frame** ``anatomy.hand_frame(wrist, hand, radial)`` with the radial direction taken the way the
  capture took its own (:data:`pipeline.anatomy.RADIAL_CUES`): ``pair``, from the little finger's base
  to the index finger's (their MCP joint centres on the palm); ``thumb``, from the wrist to the thumb's
  base (its CMC joint centre). A hand without those fingers (a rigid hand, a model file) uses its
  body's own x axis (the built-in palm's radial axis);
* the **torso frame**, :func:`pipeline.anatomy.torso_frame` of the shoulder joint centres and the torso
  body's origin (the mid-hip point) at the neutral posture, carried by the torso body; the **pelvis**
  and **head** frames are their bodies' orientations (the waist's parent and the neck's child, else the
  ``pelvis`` and ``head`` bodies), equal to the torso frame at the neutral posture (a character without a
  pelvis has its pelvis rigid with the torso). The torso's orientation
  is its frame relative to the pelvis frame, the head's relative to the torso frame: the identity at
  the neutral posture, and while the torso is welded to the pelvis (or the world) and the neck rigid.

Every point and the hand frame are in the **torso-fixed frame** (UB15): the world as it is with the torso
at its neutral pose, ``T_torso_neutral @ inv(T_torso(t)) @ p_world``, the identity while the torso does not
move. The offsets are read from the character once (:func:`figure_spec`); :func:`figure` is numpy on
batches of poses.

Arrays: body poses ``(F, K, 7)`` world ``[x, y, z, qx, qy, qz, qw]`` (m, unit quaternion); points
``(F, 3)`` m; rotations ``(F, 3, 3)``; swivel rad.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline import anatomy
from pipeline.canonical import readonly
from pipeline.canonical.channels import ARM_LANDMARKS, ArmChannels, BodyChannels
from pipeline.sim.bodies import world_transforms

_RADIAL_PROBE_M = 0.01  # the fallback radial pair: the end point and a point this far along the arm's radial axis


@dataclass(frozen=True, eq=False)
class FigureSpec:
    """Where the character's anatomical points and frames sit on its bodies (from :func:`figure_spec`).

    Attributes:
        bodies: the ``K`` bodies read, in the order of the poses :func:`figure` takes (names from the
            character's ``body_names``); body_index: ``(K,)`` int64, their indices in ``body_names``.
        sides: the arms.
        point_names: ``P`` names, ``<side>.<landmark>`` (:data:`ARM_LANDMARKS`) and ``<side>.radial.<cue>.from``
            / ``.to``; point_body: ``(P,)`` int64 slot in ``bodies``; point_offset: ``(P, 3)`` m in that body's frame.
        torso, pelvis, head: slots in ``bodies`` (pelvis = torso without a pelvis body; head -1 without a head).
        torso_neutral: ``(4, 4)`` the torso body's world pose at the neutral posture.
        rest: ``(3, 3, 3)`` for torso, pelvis, head: ``R_body(neutral)^T @ R_torso_frame(neutral)``, so that each
            frame is ``R_body(t) @ rest`` (the identity for the head where there is none).
        torso_frame_neutral: ``(3, 3)`` the torso frame at the neutral posture (world = torso-fixed frame).
    """

    bodies: tuple[str, ...]
    body_index: np.ndarray
    sides: tuple[str, ...]
    point_names: tuple[str, ...]
    point_body: np.ndarray
    point_offset: np.ndarray
    torso: int
    pelvis: int
    head: int
    torso_neutral: np.ndarray
    rest: np.ndarray
    torso_frame_neutral: np.ndarray

    def __post_init__(self) -> None:
        for key in ("body_index", "point_body"):
            object.__setattr__(self, key, readonly(getattr(self, key), np.int64))
        for key in ("point_offset", "torso_neutral", "rest", "torso_frame_neutral"):
            object.__setattr__(self, key, readonly(getattr(self, key), np.float64))

    def point(self, name: str) -> int:
        """The index of a point by its name."""
        return self.point_names.index(name)


def _joint_point(joint) -> tuple[str, np.ndarray]:
    """A joint's centre as (its child body, the offset in that body), m."""
    return joint.getChildBodyNode().getName(), np.asarray(joint.getTransformFromChildBodyNode().translation(), float)


def _on_parent(joint) -> tuple[str, np.ndarray]:
    """A joint's centre as (its parent body, the offset in that body), m: rigid with the parent."""
    return joint.getParentBodyNode().getName(), np.asarray(joint.getTransformFromParentBodyNode().translation(), float)


def figure_spec(character) -> FigureSpec:
    """Read the anatomical points' bodies and offsets, and the neutral frames, from ``character``
    (a :class:`pipeline.sim.character.Character`; its state is left as it was)."""
    skel = character.skeleton
    names = list(character.body_names)
    saved = np.asarray(skel.getPositions()).copy()
    points: list[tuple[str, str, np.ndarray]] = []  # (point name, body, offset)
    try:
        skel.setPositions(np.array(character.neutral))

        def world(body: str, offset: np.ndarray) -> np.ndarray:
            T = skel.getBodyNode(body).getWorldTransform().matrix()
            return T[:3, :3] @ offset + T[:3, 3]

        for side in character.sides:
            arm = character.arms[side]
            joints = [skel.getJoint(j) for j in arm.joint_names]
            shoulder = _joint_point(joints[0])
            wrist = _joint_point(joints[-1])
            elbow = _joint_point(joints[arm.elbow if arm.elbow > 0 else len(joints) // 2])
            hand = (arm.end_body, np.asarray(arm.end_offset, float))
            for lm, (body, off) in zip(ARM_LANDMARKS, (shoulder, elbow, wrist, hand), strict=True):
                points.append((f"{side}.{lm}", body, off))
            for cue, (a, b) in _radial_points(skel, side, arm.end_body, wrist, hand[1], arm.radial_axis).items():
                points.append((f"{side}.radial.{cue}.from", *a))
                points.append((f"{side}.radial.{cue}.to", *b))
        torso_name = character.arms[character.sides[0]].shoulder_body if character.sides else names[0]
        # A waist's parent is the pelvis and a neck's child the head (a model names its own); else the built-in names.
        trunk = character.trunk
        pelvis_name = trunk["waist"].parent if "waist" in trunk else "pelvis" if "pelvis" in names else torso_name
        head_name = trunk["neck"].child if "neck" in trunk else "head" if "head" in names else None
        torso_T = skel.getBodyNode(torso_name).getWorldTransform().matrix().copy()
        R_tf = _neutral_torso_frame(character, world, torso_T)
        rest = np.empty((3, 3, 3))
        for k, body in enumerate((torso_name, pelvis_name, head_name)):
            if body is None:
                rest[k] = np.eye(3)
            else:
                rest[k] = skel.getBodyNode(body).getWorldTransform().matrix()[:3, :3].T @ R_tf
    finally:
        skel.setPositions(saved)
    used = [torso_name, pelvis_name] + ([head_name] if head_name else []) + [b for _, b, _ in points]
    bodies = tuple(dict.fromkeys(used))
    slot = {b: i for i, b in enumerate(bodies)}
    return FigureSpec(
        bodies=bodies, body_index=np.array([names.index(b) for b in bodies]), sides=tuple(character.sides),
        point_names=tuple(p for p, _, _ in points), point_body=np.array([slot[b] for _, b, _ in points], dtype=np.int64),
        point_offset=np.array([o for _, _, o in points], dtype=float).reshape(-1, 3),
        torso=slot[torso_name], pelvis=slot[pelvis_name], head=slot[head_name] if head_name else -1,
        torso_neutral=torso_T, rest=rest, torso_frame_neutral=R_tf,
    )


def _radial_points(skel, side: str, hand_body: str, wrist: tuple[str, np.ndarray],
                   end_offset: np.ndarray, radial_axis: np.ndarray) -> dict[str, tuple]:
    """Per radial cue (:data:`pipeline.anatomy.RADIAL_CUES`) the (from, to) points, each (body, offset):
    ``pair``, the little finger's MCP centre to the index's; ``thumb``, the wrist joint centre to the
    thumb's CMC centre (both MCP and CMC on the palm's side of their joints); where the hand lacks those
    fingers, the end point to a point along the arm's radial axis (``Arm.radial_axis``: the built-in palm's
    x axis); ``rest``, the rest pose's forward direction: that axis too."""

    def base(finger_body: str):
        bn = skel.getBodyNode(finger_body)
        if bn is None or bn.getParentBodyNode() is None or bn.getParentBodyNode().getName() != hand_body:
            return None
        return _on_parent(bn.getParentJoint())

    fallback = ((hand_body, end_offset), (hand_body, end_offset + _RADIAL_PROBE_M * np.asarray(radial_axis, float)))
    index, little, thumb = (base(f"{side}_{f}") for f in ("index_proximal", "little_proximal", "thumb_metacarpal"))
    return {
        "pair": (little, index) if index is not None and little is not None else fallback,
        "thumb": (wrist, thumb) if thumb is not None else fallback,
        # A skeleton's rest pose faces forward, as the character's zero posture does with the palm's x.
        "rest": fallback,
    }


def _neutral_torso_frame(character, world, torso_T: np.ndarray) -> np.ndarray:
    """The torso frame at the neutral posture: from both shoulders and the torso body's origin, or the
    world's axes where the character lacks an arm or the frame is degenerate."""
    if set(character.sides) >= {"left", "right"}:
        sh = {s: world(*_joint_point(character.skeleton.getJoint(character.arms[s].joint_names[0])))
              for s in ("left", "right")}
        R, ok = anatomy.torso_frame(sh["right"], sh["left"], torso_T[:3, 3])
        if bool(ok):
            return R
    return np.eye(3)


# ---------------------------------------------------------------------------------------------
# Poses -> figure
# ---------------------------------------------------------------------------------------------


def body_poses(character, spec: FigureSpec, Q: np.ndarray) -> np.ndarray:
    """``(N, K, 7)`` world poses of ``spec.bodies`` at each posture of ``Q`` ``(N, n_dofs)`` (rad; the
    character's state is left as it was)."""
    T = world_transforms(character, spec.body_index, Q)
    nodes = spec.body_index
    out = np.empty((len(Q), len(nodes), 7))
    out[..., :3] = T[..., :3, 3]
    out[..., 3:] = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat().reshape(len(Q), len(nodes), 4)
    return out


def select_poses(spec: FigureSpec, bodies: Sequence[str], poses: np.ndarray) -> np.ndarray:
    """``(F, K, 7)``: the poses of ``spec.bodies`` out of recorded ``poses`` ``(F, B, 7)`` of ``bodies``
    (a :class:`~pipeline.canonical.MethodTrack`'s ``bodies`` and ``body_poses``)."""
    index = {b: i for i, b in enumerate(bodies)}
    missing = [b for b in spec.bodies if b not in index]
    if missing:
        raise ValueError(f"the recorded bodies lack {', '.join(missing)}")
    return np.asarray(poses, dtype=np.float64)[:, [index[b] for b in spec.bodies]]


def figure(spec: FigureSpec, time: np.ndarray, poses: np.ndarray,
           radial_cues: Mapping[str, str | None] | None = None) -> tuple[dict[str, ArmChannels], BodyChannels]:
    """The character's figure at ``time`` ``(F,)`` s from the poses ``(F, K, 7)`` of ``spec.bodies``
    (:func:`body_poses`, :func:`select_poses`), as the channel types the capture's are in.

    Returns per side an :class:`ArmChannels` (landmarks in the torso-fixed frame, their validity all
    true; the swivel; the hand frame in the torso-fixed frame with the side's ``radial_cues`` entry,
    default ``pair``) and a :class:`BodyChannels` (torso rel. pelvis, head rel. torso; the head invalid
    where the character has none).
    """
    poses = np.asarray(poses, dtype=np.float64)
    F = poses.shape[0]
    if poses.shape[1:] != (len(spec.bodies), 7):
        raise ValueError(f"poses must be (F, {len(spec.bodies)}, 7), got {poses.shape}")
    R = Rotation.from_quat(poses[..., 3:].reshape(-1, 4)).as_matrix().reshape(F, len(spec.bodies), 3, 3)
    t = poses[..., :3]
    # The torso-fixed frame: A(t) = T_torso_neutral @ inv(T_torso(t)).
    Rn, pn = spec.torso_neutral[:3, :3], spec.torso_neutral[:3, 3]
    Rt, pt = R[:, spec.torso], t[:, spec.torso]
    RA = np.einsum("ij,fkj->fik", Rn, Rt)
    pA = pn - np.einsum("fij,fj->fi", RA, pt)
    pw = np.einsum("fpij,pj->fpi", R[:, spec.point_body], spec.point_offset) + t[:, spec.point_body]
    p = np.einsum("fij,fpj->fpi", RA, pw) + pA[:, None, :]

    def pt_(name: str) -> np.ndarray:
        return p[:, spec.point(name)]

    torso_w = R[:, spec.torso] @ spec.rest[0]
    pelvis_w = R[:, spec.pelvis] @ spec.rest[1]
    Rtf = spec.torso_frame_neutral  # the torso frame in the torso-fixed frame, at every frame
    cues = radial_cues or {}
    arms = {}
    for side in spec.sides:
        lm = np.stack([pt_(f"{side}.{k}") for k in ARM_LANDMARKS], axis=1)
        cue = cues.get(side) or "pair"
        radial = pt_(f"{side}.radial.{cue}.to") - pt_(f"{side}.radial.{cue}.from")
        hand_R, hand_ok = anatomy.hand_frame(lm[:, 2], lm[:, 3], radial)
        # anatomy.swivel takes torso-frame coordinates; only directions matter, so rotate the points.
        sw, sw_ok = anatomy.swivel(*(lm[:, k] @ Rtf for k in range(3)))
        arms[side] = ArmChannels(
            side=side, time=np.asarray(time, float), landmarks=lm, landmarks_valid=np.ones((F, 4), bool),
            swivel=sw, swivel_valid=sw_ok, hand_rotation=hand_R, hand_rotation_valid=hand_ok, radial_cue=cue)
    if spec.head >= 0:
        head_w = R[:, spec.head] @ spec.rest[2]
        head = np.einsum("fji,fjk->fik", torso_w, head_w)
        head_ok = np.ones(F, bool)
    else:
        head, head_ok = np.broadcast_to(np.eye(3), (F, 3, 3)).copy(), np.zeros(F, bool)
    body = BodyChannels(
        time=np.asarray(time, float), torso=np.einsum("fji,fjk->fik", pelvis_w, torso_w), torso_valid=np.ones(F, bool),
        head=head, head_valid=head_ok, sources={"torso": "character", "head": "character" if spec.head >= 0 else None})
    return arms, body


def figure_at(character, spec: FigureSpec, times: np.ndarray, q: np.ndarray, t: np.ndarray,
              radial_cues: Mapping[str, str | None] | None = None) -> tuple[dict[str, ArmChannels], BodyChannels]:
    """:func:`figure` at times ``t`` ``(N,)`` s (inside ``times``' span) of a recorded joint path ``q``
    ``(S, n_dofs)`` at ``times`` ``(S,)``: the coordinates interpolated linearly (at the 200 Hz record
    rate, closer than interpolating the 30 Hz body poses), then the bodies posed by DART."""
    t = np.asarray(t, dtype=np.float64)
    Q = np.stack([np.interp(t, times, q[:, j]) for j in range(q.shape[1])], axis=1) if len(t) else np.empty((0, q.shape[1]))
    return figure(spec, t, body_poses(character, spec, Q), radial_cues)


def sensed_from_cue(character, spec: FigureSpec, side: str, cue: str | None) -> np.ndarray:
    """``(3, 3)`` C with ``F_sensed = F_cue @ C``: the hand frame the planner senses
    (:class:`pipeline.sim.kinematics.ArmSensors`, the palm's radial axis) from the one a capture's radial
    ``cue`` gives (:func:`figure`). Every point of both lies on the hand body, so C is constant; a capture's
    hand-frame targets become the planner's by it."""
    from pipeline.sim.kinematics import arm_sensors

    arm = character.arms[side]
    Q = np.array(character.neutral, dtype=np.float64)[None, :]
    arms, _ = figure(spec, np.zeros(1), body_poses(character, spec, Q), {side: cue})
    _, R_sensed, _ = arm_sensors(character, side).sense_many(Q[:, arm.dofs])
    return arms[side].hand_rotation[0].T @ R_sensed[0]


HELD_ELBOW_DEG = 90.0
"""The held reaching posture of a hand-only capture's arm: its neutral posture with the elbow at this flexion."""


def held_hand(character, spec: FigureSpec, side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The arm's held reaching posture ``(n_arm,)`` rad (its neutral, the elbow DoF at :data:`HELD_ELBOW_DEG`
    within its limits), and there the hand point ``(3,)`` m and the hand frame ``(3, 3)`` (``pair`` cue) in
    the torso-fixed frame, with the rest of the body at its neutral posture."""
    arm = character.arms[side]
    q_arm = np.array(arm.neutral, dtype=np.float64)
    for k, name in enumerate(arm.dof_names):
        if "elbow" in name:
            q_arm[k] = np.clip(np.radians(HELD_ELBOW_DEG), arm.lower[k], arm.upper[k])
    Q = np.array(character.neutral, dtype=np.float64)[None, :]
    Q[0, arm.dofs] = q_arm
    arms, _ = figure(spec, np.zeros(1), body_poses(character, spec, Q), {side: "pair"})
    return q_arm, arms[side].landmarks[0, 3].copy(), arms[side].hand_rotation[0].copy()
