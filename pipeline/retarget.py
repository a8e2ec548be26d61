"""Stage 2, retarget: each captured hand path in the character's torso-fixed frame, and the upper body's other channels.

Per side, the captured end point (hand, or wrist) is taken relative to the capture's shoulder and
expressed in a torso frame built from the capture itself, which removes whole-body motion (walking,
turning): ``y`` from the right shoulder to the left, ``z`` up (from the pelvis or spine to the
mid-shoulder point, made orthogonal to ``y``; world Z where the capture has neither), ``x = y × z``
forward. The character's own torso frame is its world frame (it faces +X with its left on +Y, Z up),
so with ``retarget.hand_path = scaled`` the path lands on the character at
``shoulder + scale * (R_torso^T (p - p_shoulder))`` with ``scale`` = the character's arm length over the
capture's, measured on the capture's own landmarks (where the capture's path ends at the wrist, the
shoulder -> wrist lengths', and the end carried on along the captured forearm by the character's hand
length, since the character's end point is its hand: ``hand_carried``); with ``chained``, it is the end of the capture's bone
directions (shoulder -> elbow -> wrist -> hand, in that torso frame) chained from the character's shoulder
with the character's own bone lengths (GMR's local scaling).

Beyond the hand path, each arm gets :class:`pipeline.canonical.ArmChannels` (the chained landmarks, the
elbow's swivel and the hand's orientation, :mod:`pipeline.anatomy`'s definitions) and the capture gets
:class:`pipeline.canonical.BodyChannels` (the torso relative to the pelvis, the head relative to the torso),
each from the capture's points or, for a skeleton, its joint rotations; what a capture lacks is absent
(None, or invalid frames with NaN), never zeros.

Points beyond ``reach_fraction`` of the character's arm length from its shoulder are pulled back onto
that sphere (and counted); short gaps are interpolated and long ones split the path into segments.

Arrays: times ``(N,)`` seconds from the capture's first frame; points ``(N, 3)`` metres in the
character's world frame (right-handed, Z up), as everywhere in the pipeline (see ``pipeline.canonical``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from pipeline import anatomy
from pipeline.canonical import (
    ARM,
    FINGER_JOINTS,
    FINGERS,
    GLOVE,
    ArmChannels,
    BodyChannels,
    FingerChannels,
    FingerPoints,
    LandmarkTable,
    Skeleton,
)
from pipeline.config import RetargetConfig
from pipeline.errors import InputError

_OTHER = {"left": "right", "right": "left"}


@dataclass(frozen=True)
class Segment:
    """One gap-free stretch of a retargeted path.

    Attributes:
        times: ``(N,)`` float64 s, from the capture's first frame, increasing.
        points: ``(N, 3)`` float64 m, the target path in the character's world frame.
        frames: ``(N,)`` int64, the capture frames they come from.
        interpolated: ``(N,)`` bool, True where a short gap was filled in.
    """

    times: np.ndarray
    points: np.ndarray
    frames: np.ndarray
    interpolated: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.times[-1] - self.times[0])


@dataclass(frozen=True)
class ArmPath:
    """One side's retargeted path: its segments and how it was made.

    Attributes:
        side: ``"left"`` or ``"right"``.
        end: the captured landmark followed (``hand`` or ``wrist``).
        segments: the gap-free segments, in time order (possibly none).
        stats: JSON-ready: ``end``, ``hand_path`` (``scaled`` or ``chained``), ``scale`` (the scaled path's),
            ``capture_arm_length_m``, ``character_arm_length_m``,
            ``torso_frame`` (``"shoulders+pelvis"``, ``"shoulders+spine"``, ``"shoulders"``,
            ``"none"``), ``frames_used``, ``frames_interpolated``, ``clamped`` (points pulled back),
            ``segments``, ``segments_dropped``.
    """

    side: str
    end: str
    segments: list[Segment]
    stats: dict[str, Any]


@dataclass(frozen=True)
class Retargeted:
    """The retargeted channels of one capture.

    Attributes:
        arms: side -> :class:`ArmPath`, the hand paths.
        warnings: what was noticed.
        channels: side -> :class:`pipeline.canonical.ArmChannels` (the same sides as ``arms``).
        body: the torso's and head's orientations, None where the capture has neither.
        found: JSON-ready, which channels were found and from what (:func:`channels_found`): the
            ``retarget.channels`` of ``metrics.json``.
        fingers: side -> :class:`pipeline.canonical.FingerChannels`, the hands whose fingers the capture has.
    """

    arms: dict[str, ArmPath]
    warnings: list[str] = field(default_factory=list)
    channels: dict[str, ArmChannels] = field(default_factory=dict)
    body: BodyChannels | None = None
    found: dict[str, Any] = field(default_factory=dict)
    fingers: dict[str, FingerChannels] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """``metrics.json``'s ``retarget`` block: per side the hand path's stats, and ``channels``."""
        return {**{s: a.stats for s, a in self.arms.items()}, "channels": self.found}


BONES = ("upper_arm", "forearm", "hand")
"""The arm's bones, proximal to distal: shoulder -> elbow, elbow -> wrist, wrist -> hand (end point)."""


def retarget(
    lm: LandmarkTable,
    cfg: RetargetConfig,
    shoulders: Mapping[str, np.ndarray],
    arm_lengths: Mapping[str, float],
    *,
    bone_lengths: Mapping[str, tuple[float, float, float] | None] | None = None,
    skeleton: Skeleton | None = None,
    fingers: Mapping[str, FingerPoints | None] | None = None,
    held: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None,
    finger_lengths: Mapping[str, np.ndarray] | None = None,
    where: str = "capture",
) -> Retargeted:
    """Retarget every arm that both the capture (complete landmarks) and the character have.

    Args:
        lm: the capture's landmarks, resolved once (``pipeline.landmarks.table``: spikes are gaps already).
        cfg: the retarget settings.
        shoulders: side -> ``(3,)`` m, the character's shoulder joint centre (world).
        arm_lengths: side -> the character's arm length, m (shoulder to end point, extended).
        bone_lengths: side -> the character's :data:`BONES` lengths, m; without them (or None for a
            side) that arm has no chained landmarks and its hand path is scaled, with a warning.
        skeleton: the capture's skeleton (BVH), for orientations from its joint rotations.
        fingers: side -> the capture's finger chains (:func:`pipeline.landmarks.finger_points`) or None; their
            angles become :attr:`Retargeted.fingers`.
        held: side -> the character's held reaching posture's hand point ``(3,)`` m and hand frame ``(3, 3)``
            (``pair`` cue), torso-fixed frame, for the hands of a capture without arms (``lm.hand_only``):
            such an arm's path holds that point and its hand frame turns as the captured hand turns about
            its mean orientation (:func:`_held_arm`).
        finger_lengths: side -> ``(5, 3)`` m, the character's finger bones (base to tip, fingers in
            :data:`pipeline.canonical.FINGERS` order): the finger model a marker glove's markers are read
            with (:func:`pipeline.anatomy.glove_hand_angles`); without them a glove's fingers are not read.
        where: what errors name (the capture's file).

    Raises:
        InputError: fewer than 2 frames, no arm in common, or no usable frame on any arm.
    """
    n_frames = len(lm.time)
    if n_frames < 2:
        raise InputError(where, f"the capture has {n_frames} frame(s); a path needs at least 2")
    sides = [s for s in lm.sides if s in shoulders]
    hands = [s for s in lm.hand_only if s in (held or {}) and (fingers or {}).get(s) is not None]
    if not sides and not hands:
        have = list(lm.sides) or [f"{s} hand" for s in lm.hand_only]
        raise InputError(where, f"no arm in common: the capture has {have}, the character {list(shoulders)}")
    warnings: list[str] = []
    arms, channels = {}, {}
    joints = _Joints(skeleton, lm) if skeleton is not None else None
    torso: dict[str, tuple[np.ndarray, np.ndarray, str] | None] = {}
    for side in sides:
        torso[side] = _torso_frames(lm, side) if cfg.torso_frame else None
        bones = (bone_lengths or {}).get(side)
        chained = cfg.hand_path == "chained" and bones is not None
        channels[side] = _arm_channels(lm, side, np.asarray(shoulders[side], float), bones, torso[side], joints,
                                       chained)
        arms[side] = _retarget_arm(lm, cfg, side, np.asarray(shoulders[side], float), float(arm_lengths[side]),
                                   warnings, where, torso[side], channels[side], bones)
        channels[side] = replace(channels[side], scale=float(arms[side].stats["scale"]))
        own = {n for lmk in ARM for n in lm.sources.get(f"{side}_{lmk}", ())}
        arms[side].stats["spikes"] = int(sum(lm.spikes.get(n, 0) for n in own))
    # The hand frame of each hand with finger chains, once: the held arm's target and the fingers' frame.
    # A glove has no finger joints to take it from: its arm's hand landmarks give it.
    hand_frames = {s: _hand_frame(c[2], c[3]) for s, c in (fingers or {}).items()
                   if c is not None and c[0] != GLOVE}
    for side, c in (fingers or {}).items():
        if c is not None and c[0] == GLOVE and side in sides:
            H, ok, _, _ = _hand_rotation_points(lm, side)
            if H is None or (finger_lengths or {}).get(side) is None:
                warnings.append(f"{side} hand: glove finger markers but no hand frame (map {side}_radial and "
                                f"{side}_ulnar) or no finger model: its fingers are not retargeted")
            else:
                hand_frames[side] = (H, ok)
    for side in hands:
        arms[side], channels[side] = _held_arm(lm, side, held[side], hand_frames[side], fingers[side][0],
                                               float(arm_lengths[side]))
    if not any(a.segments for a in arms.values()):
        raise InputError(
            where,
            f"no path segment of at least {cfg.min_segment_s:g} s on any arm (gaps longer than {cfg.max_gap_s:g} s split it)",
        )
    frame = next((torso[s] for s in sides if torso[s] is not None), None)
    body = _body_channels(lm, frame, joints) if sides else None
    finger_ch = {}
    for side in arms:
        if side in hand_frames:
            fc = _finger_channels(lm, side, fingers[side], hand_frames[side], (finger_lengths or {}).get(side))
            if fc is not None:
                finger_ch[side] = fc
    found = channels_found(arms, channels, body, warnings, finger_ch)
    if hands:
        found["hand_only"] = hands
    return Retargeted(arms, warnings, channels, body, found, finger_ch)


def _held_arm(lm: LandmarkTable, side: str, held: tuple[np.ndarray, np.ndarray],
              hand_frame: tuple[np.ndarray, np.ndarray], source: str, length_c: float) -> tuple[ArmPath, ArmChannels]:
    """A hand without its arm (a hand-only capture): the path holds the character's reaching hand point on
    every frame, and the hand frame target is the character's reaching hand frame turned as the captured hand
    turns from its mean orientation, in the hand's own frame: ``R0 mean^T R(t)`` (the capture's world
    axes, a tracker's own, never enter). ``hand_frame``: the captured hand's ``(T, 3, 3)`` frames and ``(T,)``
    validity (:func:`_hand_frame`); ``source``: what gave them (``joints`` or ``points``)."""
    from scipy.spatial.transform import Rotation

    point, R0 = (np.asarray(a, dtype=np.float64) for a in held)
    t = lm.time
    n = len(t)
    R, ok = hand_frame
    H = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    if ok.any():
        mean = Rotation.from_matrix(R[ok]).mean().as_matrix()
        H[ok] = R0 @ mean.T @ R[ok]
    pts = np.broadcast_to(point, (n, 3)).copy()
    seg = Segment(t.copy(), pts, np.arange(n, dtype=np.int64), np.zeros(n, dtype=bool))
    for arr in (seg.times, seg.points, seg.frames, seg.interpolated):
        arr.flags.writeable = False
    stats = {"end": "hand", "hand_path": "held", "hand_carried": False, "scale": 1.0, "capture_arm_length_m": None,
             "character_arm_length_m": length_c, "torso_frame": "none", "frames_used": n, "frames_interpolated": 0,
             "clamped": 0, "segments": 1, "segments_dropped": 0, "spikes": 0}
    nan = np.full((n, len(ARM), 3), np.nan)
    chan = ArmChannels(side, *_frozen(t.copy(), nan, np.zeros((n, len(ARM)), bool), np.full(n, np.nan),
                                      np.zeros(n, bool), H, ok.copy()), "pair", source)
    return ArmPath(side, "hand", [seg], stats), chan


def _hand_frame(pts: np.ndarray, wrist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(T, 3, 3)`` hand frames and ``(T,)`` validity from the finger chains ``(T, 5, 4, 3)`` m and the wrist
    ``(T, 3)`` m: the wrist, the middle finger's base (the hand's end point, as the character's) and the
    index's base radial of the little finger's (the ``pair`` cue)."""
    mid, index, little = (pts[:, FINGERS.index(f), 0] for f in ("middle", "index", "little"))
    R, ok = anatomy.hand_frame(np.nan_to_num(wrist), np.nan_to_num(mid), np.nan_to_num(index - little))
    return R, ok & np.isfinite(wrist).all(axis=1) & np.isfinite(mid).all(axis=1) & np.isfinite(index - little).all(axis=1)


def _finger_channels(lm: LandmarkTable, side: str, chains: FingerPoints, hand_frame: tuple[np.ndarray, np.ndarray],
                     lengths: np.ndarray | None) -> FingerChannels | None:
    """The hand's finger angles from its chains (:data:`pipeline.canonical.FingerPoints`) in its hand frames
    and their validity (:func:`_hand_frame`), a glove's through the finger model of ``lengths`` ``(5, 3)``
    m; None where no angle is valid."""
    source, names, pts, _ = chains
    R, ok = hand_frame
    if source == GLOVE:
        angles, valid, _ = anatomy.glove_hand_angles(R, pts[:, :, 1], pts[:, :, 3], side, np.asarray(lengths),
                                                     FINGERS)
        valid &= ok[:, None, None]
    else:
        angles = np.full((len(lm.time), len(FINGERS), 4), np.nan)
        valid = np.zeros((len(lm.time), len(FINGERS), 4), dtype=bool)
        for i, finger in enumerate(FINGERS):
            angles[:, i], v = anatomy.finger_angles(R, pts[:, i], side, finger)
            valid[:, i] = v & ok[:, None]
    angles = np.where(valid, angles, np.nan)
    if not valid.any():
        return None
    return FingerChannels(side, *_frozen(lm.time.copy(), angles, valid), source, dict(names))


def _path(lm: LandmarkTable, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    return lm.path(name) if lm.has(name) else None


def _median_norm(d: np.ndarray, valid: np.ndarray) -> float:
    n = np.linalg.norm(d[valid], axis=1)
    return float(np.median(n)) if n.size else float("nan")


def _retarget_arm(
    lm: LandmarkTable, cfg: RetargetConfig, side: str, shoulder_c: np.ndarray, length_c: float,
    warnings: list[str], file: str, frames: tuple[np.ndarray, np.ndarray, str] | None,
    chan: ArmChannels, char_bones: tuple[float, float, float] | None,
) -> ArmPath:
    sh, v_sh = lm.path(f"{side}_shoulder")
    el, v_el = lm.path(f"{side}_elbow")
    wr, v_wr = lm.path(f"{side}_wrist")
    hand = _path(lm, f"{side}_hand")
    if cfg.end == "hand" and hand is None:
        raise InputError(file, f"retarget.end = hand, but the capture has no {side}_hand landmark")
    use_hand = hand is not None and cfg.end in ("auto", "hand") and hand[1].any()
    end, v_end = hand if use_hand else (wr, v_wr)

    # The capture's arm length: the median of each bone over the frames where it is seen, so that
    # a few bad frames do not set the scale.
    bones = [_median_norm(el - sh, v_sh & v_el), _median_norm(wr - el, v_el & v_wr)]
    if use_hand:
        bones.append(_median_norm(end - wr, v_wr & v_end))
    length_cap = float(sum(bones))
    if not (np.isfinite(length_cap) and length_cap > 1e-3):
        raise InputError(file, f"{side} arm: its shoulder, elbow and wrist are never seen together, so its length is unknown")
    # A capture whose path ends at the wrist is scaled on the character's shoulder -> wrist length, and its
    # end carried on along the captured forearm by the character's hand: the character's end point is its
    # hand, so that its wrist (not its hand) lands on the capture's scaled wrist.
    carry_hand = not use_hand and char_bones is not None
    scale = (char_bones[0] + char_bones[1] if carry_hand else length_c) / length_cap

    valid = v_sh & v_end
    rel = end - sh
    frame_kind = "none"
    if cfg.torso_frame:
        if frames is not None:
            R, v_R, frame_kind = frames
            valid &= v_R
            rel = np.einsum("tji,tj->ti", R, np.nan_to_num(rel))  # R^T (p - p_shoulder)
        else:
            warnings.append(
                f"{side} arm: neither both shoulders nor sternum and spine points in the capture, so whole-body "
                "turning is not removed (paths are taken relative to the shoulder in the capture's own axes)"
            )
    method = cfg.hand_path
    if method == "chained" and char_bones is None:
        warnings.append(f"{side} arm: the character's bone lengths are unknown, so its hand path is scaled, not chained")
        method = "scaled"
    if method == "chained":
        # The chain's end: the hand landmark, or (a capture without one, or one on the wrist) the
        # forearm's direction carried on by the character's hand length.
        chain_hand = use_hand and bool(chan.landmarks_valid[:, 3].any())
        k = 3 if chain_hand else 2
        local = chan.landmarks[:, k] - shoulder_c
        valid = chan.landmarks_valid[:, k].copy()
        if not chain_hand:
            fore = chan.landmarks[:, 2] - chan.landmarks[:, 1]
            local = local + char_bones[2] * fore / np.where(valid, np.linalg.norm(fore, axis=1), 1.0)[:, None]
    else:
        local = scale * rel
        if carry_hand:
            fore = chan.landmarks[:, 2] - chan.landmarks[:, 1]
            ok = chan.landmarks_valid[:, 2]
            valid = valid & ok
            local = local + char_bones[2] * fore / np.where(ok, np.linalg.norm(fore, axis=1), 1.0)[:, None]
    local = np.array(local, dtype=np.float64)
    local[~valid] = np.nan

    t = lm.time
    segments, n_interp, n_dropped = [], 0, 0
    for a, b in _runs(valid, t, cfg.max_gap_s):
        seg_t = t[a:b]
        ok = valid[a:b]
        pts = local[a:b].copy()
        filled = ~ok
        if filled.any():
            for k in range(3):
                pts[filled, k] = np.interp(seg_t[filled], seg_t[ok], pts[ok, k])
        if seg_t[-1] - seg_t[0] < cfg.min_segment_s or len(seg_t) < 2:
            n_dropped += 1
            continue
        n_interp += int(filled.sum())
        segments.append(Segment(seg_t.copy(), pts, np.arange(a, b, dtype=np.int64), filled))
    if n_dropped:
        warnings.append(f"{side} arm: dropped {n_dropped} segment(s) shorter than {cfg.min_segment_s:g} s")

    # Onto the character, then back inside its reach.
    limit = cfg.reach_fraction * length_c
    clamped = 0
    for seg in segments:
        p = seg.points
        r = np.linalg.norm(p, axis=1)
        far = r > limit
        if far.any():
            p[far] *= (limit / r[far])[:, None]
            clamped += int(far.sum())
        p += shoulder_c
        for arr in (seg.times, seg.points, seg.frames, seg.interpolated):
            arr.flags.writeable = False
    used = int(sum(len(s.times) for s in segments))
    if clamped:
        warnings.append(
            f"{side} arm: {clamped} of {used} points ({100.0 * clamped / max(used, 1):.1f}%) were beyond "
            f"{cfg.reach_fraction:g} of the character's reach and were pulled back to it"
        )
    stats = {
        "end": "hand" if use_hand else "wrist",
        "hand_path": method,
        "hand_carried": bool(method == "scaled" and carry_hand),
        "scale": scale,
        "capture_arm_length_m": length_cap,
        "character_arm_length_m": length_c,
        "torso_frame": frame_kind,
        "frames_used": used,
        "frames_interpolated": n_interp,
        "clamped": clamped,
        "segments": len(segments),
        "segments_dropped": n_dropped,
    }
    return ArmPath(side, stats["end"], segments, stats)


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(v, axis=1)
    ok = n > 1e-6
    return v / np.where(ok, n, 1.0)[:, None], ok


def _seen(lm: LandmarkTable, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    """A landmark's path where it is mostly seen (over half the frames); a flicker is worse than none."""
    ref = _path(lm, name)
    return ref if ref is not None and ref[1].mean() > 0.5 else None


def _torso_frames(lm: LandmarkTable, side: str) -> tuple[np.ndarray, np.ndarray, str] | None:
    """``(T, 3, 3)`` rotations whose columns are the torso's x (forward), y (left), z (up) axes, their
    ``(T,)`` validity, and which points made them; None where the capture cannot tell.

    From both shoulders (y), with up from the pelvis or spine to the mid-shoulder point, else world Z;
    for one-arm marker sets, from the sternum and spine (x = spine -> sternum), with up from the pelvis
    to their midpoint, else world Z.
    """
    n = len(lm.time)
    world_up = np.tile([0.0, 0.0, 1.0], (n, 1))
    own = lm.path(f"{side}_shoulder")
    other = _path(lm, f"{_OTHER[side]}_shoulder")
    if other is not None and other[1].any():
        (left, v_left), (right, v_right) = (own, other) if side == "left" else (other, own)
        y, ok = _unit(left - right)
        valid = v_left & v_right & ok
        mid = 0.5 * (left + right)
        up, v_up, kind = world_up, np.ones(n, dtype=bool), "shoulders"
        for name in ("pelvis", "spine"):
            ref = _seen(lm, name)
            if ref is not None:
                up, v_up, kind = mid - ref[0], ref[1], f"shoulders+{name}"
                break
        z, ok = _unit(up - np.einsum("ti,ti->t", up, y)[:, None] * y)
        valid &= v_up & ok
        x = np.cross(y, z)
    else:
        st, sp = _seen(lm, "sternum"), _seen(lm, "spine")
        if st is None or sp is None:
            return None
        fwd = st[0] - sp[0]
        valid = st[1] & sp[1]
        pelvis = _seen(lm, "pelvis")
        if pelvis is not None:
            up, kind = 0.5 * (st[0] + sp[0]) - pelvis[0], "sternum+spine+pelvis"
            valid &= pelvis[1]
        else:
            up, kind = world_up, "sternum+spine"
        z, ok = _unit(up)
        valid &= ok
        x, ok = _unit(fwd - np.einsum("ti,ti->t", fwd, z)[:, None] * z)
        valid &= ok
        y = np.cross(z, x)
    R = np.stack((x, y, z), axis=2)
    R[~valid] = np.eye(3)
    return R, valid, kind


def _runs(valid: np.ndarray, t: np.ndarray, max_gap_s: float) -> list[tuple[int, int]]:
    """``[a, b)`` frame ranges that start and end on valid frames and hold no gap longer than
    ``max_gap_s`` (the time between the valid frames on either side of it)."""
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return []
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    # A gap lasts from the frame after the last valid one to the frame before the next: their time
    # difference less one frame period.
    breaks = np.flatnonzero(t[idx[1:]] - t[idx[:-1]] - dt > max_gap_s + 1e-9)
    starts = np.concatenate(([idx[0]], idx[breaks + 1]))
    ends = np.concatenate((idx[breaks], [idx[-1]])) + 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


# ---------------------------------------------------------------------------------------------
# The channels beyond the hand path
# ---------------------------------------------------------------------------------------------

_PARTIAL = 0.9
"""A channel seen on fewer than this fraction of the frames its arm's hand path uses gets a warning."""


class _Joints:
    """A skeleton's world rotations, for the landmarks that are its joints (each computed once)."""

    def __init__(self, skeleton: Skeleton, lm: LandmarkTable):
        self.skel = skeleton
        self.lm = lm
        self.index = {n: j for j, n in enumerate(skeleton.joint_names)}
        self._world: dict[int, np.ndarray] = {}
        # The rest pose (every rotation the identity): each joint at its parent plus its offset.
        rest = np.zeros((len(skeleton.joint_names), 3))
        for j, p in enumerate(skeleton.parents):
            rest[j] = skeleton.offsets[j] + (rest[p] if p >= 0 else 0.0)
        self.rest = rest

    def joint(self, landmark: str) -> int | None:
        """The joint a landmark is (a single point that is one of the skeleton's joints), else None."""
        src = self.lm.sources.get(landmark, ())
        return self.index.get(src[0]) if len(src) == 1 else None

    def world(self, j: int) -> np.ndarray:
        """``(T, 3, 3)`` joint ``j``'s world rotation (``R_world[parent] @ R_local``)."""
        if j not in self._world:
            from scipy.spatial.transform import Rotation

            local = Rotation.from_quat(self.skel.rotations[:, j]).as_matrix()
            p = int(self.skel.parents[j])
            self._world[j] = local if p < 0 else self.world(p) @ local
        return self._world[j]

    def ancestors(self, j: int) -> list[int]:
        out = [j]
        while self.skel.parents[out[-1]] >= 0:
            out.append(int(self.skel.parents[out[-1]]))
        return out

    def rest_point(self, landmark: str) -> np.ndarray | None:
        """``(3,)`` m, a landmark's rest-pose position: a joint's, or an End Site's (``<joint>_End``: its
        offset read back from the frames through its joint's rotation, the joint placed from the nearest
        ancestor that is a landmark); None for anything else."""
        j = self.joint(landmark)
        if j is not None:
            return self.rest[j]
        src = self.lm.sources.get(landmark, ())
        if len(src) != 1 or not src[0].endswith("_End") or src[0][:-4] not in self.index:
            return None
        e = self.index[src[0][:-4]]
        anchors = {self.joint(n): n for n in self.lm.names if self.joint(n) is not None}
        chain = self.ancestors(e)
        k = next((i for i, a in enumerate(chain) if a in anchors), None)
        if k is None:
            return None
        q, vq = self.lm.path(anchors[chain[k]])
        pe = q.copy()
        for c in reversed(chain[:k]):  # down from the anchor to the End Site's joint
            pe = pe + np.einsum("tij,j->ti", self.world(int(self.skel.parents[c])), self.skel.offsets[c])
        p, v = self.lm.path(landmark)
        ok = v & vq
        if not ok.any():
            return None
        local = np.einsum("tji,tj->ti", self.world(e)[ok], p[ok] - pe[ok])
        return self.rest[e] + np.median(local, axis=0)

    def heading(self) -> np.ndarray | None:
        """``(3, 3)`` the rest pose's torso frame (its shoulders' left, world up), None without both shoulders
        or where the rest pose does not stand upright (its spine more than 30 degrees from vertical or its
        shoulder line from horizontal: Bandai's skeleton, whose bones all lie along X at rest), so that no
        orientation is measured from a rest pose that is not a neutral posture."""
        ends = [self.joint(f"{s}_shoulder") for s in ("right", "left")]
        if None in ends:
            return None
        across = self.rest[ends[1]] - self.rest[ends[0]]
        pelvis = self.joint("pelvis")
        if pelvis is None:
            return None
        up, ok_up = anatomy.unit(0.5 * (self.rest[ends[0]] + self.rest[ends[1]]) - self.rest[pelvis])
        side, ok_side = anatomy.unit(across)
        if not (ok_up and ok_side) or up[2] < np.cos(np.radians(30.0)) or abs(side[2]) > np.sin(np.radians(30.0)):
            return None
        R, ok = anatomy.frame_from_axes(across, np.array([0.0, 0.0, 1.0]), "yz")
        return R if ok else None


def _in_torso(R: np.ndarray | None, v: np.ndarray) -> np.ndarray:
    """Directions ``(T, 3)`` (world) in the capture's torso frame ``R`` ``(T, 3, 3)`` (world where None)."""
    return v if R is None else np.einsum("tji,tj->ti", R, v)


def _arm_channels(lm: LandmarkTable, side: str, shoulder_c: np.ndarray, bones: tuple[float, float, float] | None,
                  frames: tuple[np.ndarray, np.ndarray, str] | None, joints: _Joints | None,
                  chained: bool) -> ArmChannels:
    """One arm's chained landmarks, swivel and hand orientation in the capture's torso frame (see the module).

    The swivel is taken on the geometry the hand path follows: the chain's points (``chained``), else the
    captured ones (the scaled path scales them uniformly, which keeps the angle)."""
    t = lm.time
    n = len(t)
    R, v_R = (frames[0], frames[1]) if frames is not None else (None, np.ones(n, dtype=bool))
    sh, v_sh = lm.path(f"{side}_shoulder")
    el, v_el = lm.path(f"{side}_elbow")
    wr, v_wr = lm.path(f"{side}_wrist")
    hand = _path(lm, f"{side}_hand")
    hd, v_hd = hand if hand is not None else (np.full((n, 3), np.nan), np.zeros(n, dtype=bool))
    # The captured bones in the torso frame (NaN where a point is unseen).
    d_ua = _in_torso(R, el - sh)
    d_fa = _in_torso(R, wr - el)
    d_hd = _in_torso(R, hd - wr)

    # Chained: the capture's directions, the character's lengths, from the character's shoulder.
    L = np.full((n, 4, 3), np.nan)
    ok = np.zeros((n, 4), dtype=bool)
    if bones is not None:
        ok[:, 0] = v_sh & v_R
        ok[:, 1] = ok[:, 0] & v_el
        ok[:, 2] = ok[:, 1] & v_wr
        ok[:, 3] = ok[:, 2] & v_hd
        u_ua, g1 = anatomy.unit(np.nan_to_num(d_ua))
        u_fa, g2 = anatomy.unit(np.nan_to_num(d_fa))
        u_hd, g3 = anatomy.unit(np.nan_to_num(d_hd))
        ok[:, 1] &= g1
        ok[:, 2] &= g2 & ok[:, 1]
        ok[:, 3] &= g3 & ok[:, 2]
        L[:, 0] = shoulder_c
        L[:, 1] = L[:, 0] + bones[0] * u_ua
        L[:, 2] = L[:, 1] + bones[1] * u_fa
        L[:, 3] = L[:, 2] + bones[2] * u_hd
        L[~ok] = np.nan

    # The swivel, on the hand path's geometry: the bones' ratio changes the shoulder -> wrist axis, so the
    # chain's angle is not quite the capture's.
    if chained:
        sw, v_sw = anatomy.swivel(np.nan_to_num(L[:, 0]), np.nan_to_num(L[:, 1]), np.nan_to_num(L[:, 2]))
        v_sw = v_sw & ok[:, 2]
    else:
        zero = np.zeros((n, 3))
        sw, v_sw = anatomy.swivel(zero, np.nan_to_num(d_ua), np.nan_to_num(d_ua + d_fa))
        v_sw = v_sw & v_sh & v_el & v_wr & v_R
    sw = np.where(v_sw, sw, np.nan)

    H, v_H, cue, source = _hand_rotation(lm, side, joints)
    if H is not None and R is not None:
        H = np.einsum("tji,tjk->tik", R, H)
    if H is None:
        H, v_H = np.full((n, 3, 3), np.nan), np.zeros(n, dtype=bool)
    else:
        v_H = v_H & v_R
        H = np.where(v_H[:, None, None], H, np.nan)
    own = np.stack([np.zeros((n, 3)), d_ua, d_ua + d_fa, d_ua + d_fa + d_hd], axis=1)
    own[~ok] = np.nan
    return ArmChannels(side, *_frozen(t.copy(), L, ok, sw, v_sw, H, v_H), cue, source, *_frozen(own))


def _hand_rotation(lm: LandmarkTable, side: str, joints: _Joints | None
                   ) -> tuple[np.ndarray | None, np.ndarray, str | None, str | None]:
    """The hand frame in the world ``(T, 3, 3)``, its validity, its radial cue and its source.

    A skeleton whose wrist is a joint: its rest pose's hand frame (wrist, hand and thumb rest positions;
    forward where it has no thumb) carried by the wrist joint's world rotation. Otherwise the wrist and
    hand points with the radial cue (radial minus ulnar point, else the thumb's base minus the wrist).
    """
    n = len(lm.time)
    if joints is not None:
        H = _hand_rotation_joints(joints, side)
        if H is not None:
            return H[0], np.ones(n, dtype=bool), H[1], "joints"
    return _hand_rotation_points(lm, side)


def _hand_rotation_points(lm: LandmarkTable, side: str) -> tuple[np.ndarray | None, np.ndarray, str | None, str | None]:
    n = len(lm.time)
    none = (None, np.zeros(n, dtype=bool), None, None)
    hand = _path(lm, f"{side}_hand")
    if hand is None:
        return none
    wr, v_wr = lm.path(f"{side}_wrist")
    radial, ulnar, thumb = (_path(lm, f"{side}_{c}") for c in ("radial", "ulnar", "thumb"))
    if radial is not None and ulnar is not None:
        d, v_d, cue = radial[0] - ulnar[0], radial[1] & ulnar[1], "pair"
    elif thumb is not None:
        d, v_d, cue = thumb[0] - wr, thumb[1] & v_wr, "thumb"
    else:
        return none
    H, ok = anatomy.hand_frame(np.nan_to_num(wr), np.nan_to_num(hand[0]), np.nan_to_num(d))
    return H, ok & v_wr & hand[1] & v_d, cue, "points"


_MIN_BONE_M = 1e-3
"""A rest-pose bone shorter than this (a joint placed on its parent, as CMU's thumb and some finger bases
are) gives no direction."""


def _hand_rotation_joints(joints: _Joints, side: str) -> tuple[np.ndarray, str] | None:
    j = joints.joint(f"{side}_wrist")
    wrist = joints.rest_point(f"{side}_wrist")
    if j is None or wrist is None:
        return None
    # Distal: the rest pose's wrist -> hand, or (a hand point on the wrist) its elbow -> wrist.
    distal = None
    for a, b in ((wrist, joints.rest_point(f"{side}_hand")), (joints.rest_point(f"{side}_elbow"), wrist)):
        if a is not None and b is not None and np.linalg.norm(b - a) > _MIN_BONE_M:
            distal = b - a
            break
    if distal is None:
        return None
    thumb = joints.rest_point(f"{side}_thumb")
    if thumb is not None and np.linalg.norm(thumb - wrist) > _MIN_BONE_M:
        radial, cue = thumb - wrist, "thumb"
    else:
        heading = joints.heading()
        if heading is None:
            return None
        radial, cue = heading[:, 0], "rest"
    A, ok = anatomy.hand_frame(np.zeros(3), distal, radial)
    if not ok:
        return None
    return joints.world(j) @ A, cue


def _body_channels(lm: LandmarkTable, frames: tuple[np.ndarray, np.ndarray, str] | None,
                   joints: _Joints | None) -> BodyChannels | None:
    """The torso relative to the pelvis and the head relative to the torso, from joints where the capture
    is a skeleton with those joints, else from points; None where it has neither channel."""
    n = len(lm.time)
    torso = head = None
    if joints is not None:
        torso, head = _body_joints(joints)
    if torso is None and frames is not None:
        P = _pelvis_frame(lm)
        if P is not None:
            rel = np.einsum("tji,tjk->tik", P[0], frames[0])
            torso = (rel, P[1] & frames[1], "points")
    if head is None and frames is not None:
        Hd = _head_frame(lm)
        if Hd is not None:
            rel = np.einsum("tji,tjk->tik", frames[0], Hd[0])
            head = (rel, Hd[1] & frames[1], "points")
    if torso is None and head is None:
        return None

    def part(x):
        if x is None:
            return np.full((n, 3, 3), np.nan), np.zeros(n, dtype=bool), None
        R, v, src = x
        return np.where(v[:, None, None], R, np.nan), np.asarray(v, bool), src

    (tR, tv, ts), (hR, hv, hs) = part(torso), part(head)
    return BodyChannels(*_frozen(lm.time.copy(), tR, tv.copy(), hR, hv.copy()), {"torso": ts, "head": hs})


def _frozen(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """The channels' arrays, read-only (as every array handed on between stages)."""
    out = []
    for a in arrays:
        a = np.array(a)  # owned, so that no caller's array is frozen
        a.flags.writeable = False
        out.append(a)
    return tuple(out)


def _body_joints(joints: _Joints):
    """From a skeleton: the torso joint (the shoulders' nearest common ancestor), the pelvis joint and the
    head joint, each relative to the next, in the rest pose's anatomical axes (identity at rest)."""
    A = joints.heading()
    ends = [joints.joint(f"{s}_shoulder") for s in ("left", "right")]
    if A is None or None in ends:
        return None, None
    left = joints.ancestors(ends[0])
    right = set(joints.ancestors(ends[1]))
    chest = next((j for j in left if j in right), None)
    pelvis = joints.joint("pelvis")
    if pelvis is None and chest is not None:
        pelvis = joints.ancestors(chest)[-1]
    head = joints.joint("head")
    n = joints.skel.rotations.shape[0]
    ones = np.ones(n, dtype=bool)

    def rel(a: int, b: int) -> np.ndarray:
        return A.T @ np.einsum("tji,tjk->tik", joints.world(a), joints.world(b)) @ A

    torso = (rel(pelvis, chest), ones, "joints") if chest is not None and pelvis is not None and pelvis != chest \
        and pelvis in joints.ancestors(chest) else None
    hd = (rel(chest, head), ones, "joints") if chest is not None and head is not None \
        and chest in joints.ancestors(head) and head != chest else None
    return torso, hd


def _pelvis_frame(lm: LandmarkTable) -> tuple[np.ndarray, np.ndarray] | None:
    """The pelvis frame from its right, left and back points (front: the right-left midpoint); a skeleton's
    hips have no back point, so there ``z`` is up from the hips' midpoint towards the spine point."""
    r, left, back = (_seen(lm, f"pelvis_{k}") for k in ("right", "left", "back"))
    if r is None or left is None:
        return None
    mid = 0.5 * (r[0] + left[0])
    if back is not None:
        R, ok = anatomy.pelvis_frame(np.nan_to_num(r[0]), np.nan_to_num(left[0]), np.nan_to_num(back[0]),
                                     np.nan_to_num(mid))
        return R, ok & r[1] & left[1] & back[1]
    spine = _seen(lm, "spine")
    if spine is None:
        return None
    R, ok = anatomy.frame_from_axes(np.nan_to_num(left[0] - r[0]), np.nan_to_num(spine[0] - mid), "yz")
    return R, ok & r[1] & left[1] & spine[1]


def _head_frame(lm: LandmarkTable) -> tuple[np.ndarray, np.ndarray] | None:
    """The head frame from its right and left points with a back and front (front: the right-left midpoint
    where it has none), else with its top (``z`` towards it)."""
    r, left = _seen(lm, "head_right"), _seen(lm, "head_left")
    if r is None or left is None:
        return None
    back, front, top = (_seen(lm, f"head_{k}") for k in ("back", "front", "top"))
    mid = 0.5 * (r[0] + left[0])
    v = r[1] & left[1]
    if back is not None:
        f = front[0] if front is not None else mid
        v = v & back[1] & (front[1] if front is not None else True)
        R, ok = anatomy.head_frame(np.nan_to_num(r[0]), np.nan_to_num(left[0]), np.nan_to_num(back[0]), np.nan_to_num(f))
    elif top is not None:
        R, ok = anatomy.frame_from_axes(np.nan_to_num(left[0] - r[0]), np.nan_to_num(top[0] - mid), "yz")
        v = v & top[1]
    else:
        return None
    return R, ok & v


def channels_found(arms: Mapping[str, ArmPath], channels: Mapping[str, ArmChannels], body: BodyChannels | None,
                   warnings: list[str], fingers: Mapping[str, FingerChannels] | None = None) -> dict[str, Any]:
    """``retarget.channels``: per side ``hand_path``, ``swivel``, ``hand_orientation``, ``landmarks`` and
    ``fingers`` (with the angles' names, ``<finger>_<joint>``, found on any frame), then
    ``torso`` and ``head``, each ``{"found": bool, "source": "points" | "joints" | None, "valid_frac": ...}``
    (the fraction of frames it is defined on); partial ones (seen on under 90% of frames) get a warning."""

    def entry(kind: str, valid: np.ndarray | None, source: str | None, **extra: Any) -> dict[str, Any]:
        frac = float(np.mean(valid)) if valid is not None and valid.size else 0.0
        found = source is not None and frac > 0.0
        if found and frac < _PARTIAL:
            warnings.append(f"{kind}: seen on only {100.0 * frac:.0f}% of the frames")
        return {"found": found, "source": source if found else None, "valid_frac": frac, **extra}

    out: dict[str, Any] = {}
    for side, ch in channels.items():
        a = arms[side]
        lm_found = [k for k, name in enumerate(ARM) if ch.landmarks_valid[:, k].any()]
        out[side] = {
            "hand_path": {"found": bool(a.segments) and a.stats.get("hand_path") != "held",
                          "source": None if a.stats.get("hand_path") == "held" else "points",
                          "method": a.stats.get("hand_path"), "end": a.end},
            "swivel": entry(f"{side} arm's elbow swivel", ch.swivel_valid, "points"),
            "hand_orientation": entry(f"{side} hand's orientation", ch.hand_rotation_valid, ch.hand_rotation_source,
                                      radial_cue=ch.radial_cue),
            "landmarks": entry(f"{side} arm's chained landmarks", ch.landmarks_valid[:, 2],
                               "points" if lm_found else None, names=[ARM[k] for k in lm_found]),
        }
        fc = (fingers or {}).get(side)
        if fc is None:
            out[side]["fingers"] = {"found": False, "source": None, "valid_frac": 0.0}
        else:
            seen = fc.valid.any(axis=0)
            out[side]["fingers"] = entry(f"{side} hand's fingers", fc.valid.any(axis=(1, 2)), fc.source, joints=[
                f"{f}_{j}" for i, f in enumerate(FINGERS) for k, j in enumerate(FINGER_JOINTS[f]) if seen[i, k]])
    for part in ("torso", "head"):
        if body is None or body.sources.get(part) is None:
            out[part] = {"found": False, "source": None, "valid_frac": 0.0}
        else:
            out[part] = entry(part, getattr(body, f"{part}_valid"), body.sources[part])
    return out
