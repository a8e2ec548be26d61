"""The upper body's channels beyond the hand path, retargeted from a capture (arms, torso, head, fingers)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from pipeline.canonical.capture import ARM

# ---------------------------------------------------------------------------------------------
# The upper body's channels beyond the hand path (retarget -> subsample -> track -> metrics)
# ---------------------------------------------------------------------------------------------

ARM_LANDMARKS = ARM
"""The landmarks of :attr:`ArmChannels.landmarks`, in order (shoulder, elbow, wrist, hand)."""


@dataclass(frozen=True, eq=False)
class ArmChannels:
    """One arm's retargeted channels beyond its hand path, on the capture's clock.

    Frame: the character's **torso-fixed frame**, its world frame as it is with the torso at its
    neutral posture (where the hand path lives too); where the torso turns, these turn with it.
    Frames and angles follow :mod:`pipeline.anatomy`.

    Attributes:
        side: the arm.
        time: ``(T,)`` s, the capture's clock.
        landmarks: ``(T, 4, 3)`` m: shoulder, elbow, wrist, hand (:data:`ARM_LANDMARKS`), the capture's
            bone directions chained from the character's shoulder with the character's bone lengths.
        landmarks_valid: ``(T, 4)`` bool.
        swivel: ``(T,)`` rad, the elbow's swivel (NaN where undefined); swivel_valid: ``(T,)`` bool.
        hand_rotation: ``(T, 3, 3)`` the hand frame in the torso frame; hand_rotation_valid: ``(T,)`` bool.
        radial_cue: how the hand's radial direction was found (:data:`pipeline.anatomy.RADIAL_CUES`),
            None where the capture has no cue (no hand orientation then).
        hand_rotation_source: what gave the hand orientation: ``"points"`` (hand and wrist markers) or
            ``"joints"`` (a skeleton's wrist rotation), None where the capture lacks it.
        own_landmarks: ``(T, 4, 3)`` m, the capture's own landmarks at its own size: each relative to its
            shoulder, in its torso frame (valid where ``landmarks_valid``); None on the character's side.
        scale: the character's arm length over the capture's (the scaled hand path's factor).
    """

    side: str
    time: np.ndarray
    landmarks: np.ndarray
    landmarks_valid: np.ndarray
    swivel: np.ndarray
    swivel_valid: np.ndarray
    hand_rotation: np.ndarray
    hand_rotation_valid: np.ndarray
    radial_cue: str | None = None
    hand_rotation_source: str | None = None
    own_landmarks: np.ndarray | None = None
    scale: float = 1.0


@dataclass(frozen=True, eq=False)
class BodyChannels:
    """The torso's orientation relative to the pelvis and the head's relative to the torso, per frame.

    Attributes:
        time: ``(T,)`` s, the capture's clock.
        torso: ``(T, 3, 3)`` the torso frame in the pelvis frame (:mod:`pipeline.anatomy`); torso_valid ``(T,)``.
        head: ``(T, 3, 3)`` the head frame in the torso frame; head_valid ``(T,)``.
        sources: ``{"torso": ..., "head": ...}``: what gave each (``"points"``, ``"joints"``), None where
            the capture lacks it (the character then holds that joint at its neutral posture).
    """

    time: np.ndarray
    torso: np.ndarray
    torso_valid: np.ndarray
    head: np.ndarray
    head_valid: np.ndarray
    sources: Mapping[str, str | None] = field(default_factory=dict)




# ---------------------------------------------------------------------------------------------
# The fingers
# ---------------------------------------------------------------------------------------------

FINGERS = ("thumb", "index", "middle", "ring", "little")
"""The fingers, in the order of every per-finger axis."""

FINGER_JOINTS = {
    "thumb": ("cmc_flexion", "cmc_abduction", "mcp", "ip"),
    **{f: ("mcp_flexion", "mcp_abduction", "pip", "dip") for f in FINGERS[1:]},
}
"""Each finger's four angles, in order (the character's finger DoFs, ``<side>_<finger>_<joint>``): the base
joint's flexion and abduction (the thumb's CMC, the others' MCP), then the two hinges distal to it."""

FINGER_POINTS = ("base", "second", "third", "tip")
"""The points of a finger's chain: its base joint (thumb CMC, finger MCP), the next two joints, the tip."""

FingerPoints = tuple[str, dict[str, tuple[str | None, ...]], np.ndarray, np.ndarray]
"""A hand's finger chains as a capture has them (:func:`pipeline.landmarks.finger_points`): ``(source, names,
points, wrist)``: ``"joints"``, ``"points"`` or :data:`GLOVE`, finger -> its four point names (None where
absent), ``(T, 5, 4, 3)`` m (NaN where missing or unseen) and the wrist ``(T, 3)`` m."""

GLOVE = "glove"
"""The source of a marker glove's fingers: no joint centres, a marker over the proximal phalanx in a chain's
``second`` slot (:data:`FINGER_POINTS`) and one on the tip in its ``tip`` slot, the others NaN."""


@dataclass(frozen=True, eq=False)
class FingerChannels:
    """One hand's captured finger angles, on the capture's clock (:func:`pipeline.anatomy.finger_angles`).

    Attributes:
        side: the arm.
        time: ``(T,)`` s.
        angles: ``(T, 5, 4)`` rad, per finger (:data:`FINGERS`) its :data:`FINGER_JOINTS`; NaN where not valid.
        valid: ``(T, 5, 4)`` bool, where the capture gives that angle.
        source: ``"joints"`` (a skeleton's finger joints, through their positions) or ``"points"`` (markers).
        points: finger -> the four capture point names of its chain (:data:`FINGER_POINTS`; None where absent).
    """

    side: str
    time: np.ndarray
    angles: np.ndarray
    valid: np.ndarray
    source: str
    points: Mapping[str, tuple[str | None, ...]] = field(default_factory=dict)
