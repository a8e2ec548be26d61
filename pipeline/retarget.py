"""Stage 2, retarget: each captured hand path in the character's shoulder frame, scaled to its arm.

Per side, the captured end point (hand, or wrist) is taken relative to the capture's shoulder and
expressed in a torso frame built from the capture itself, which removes whole-body motion (walking,
turning): ``y`` from the right shoulder to the left, ``z`` up (from the pelvis or spine to the
mid-shoulder point, made orthogonal to ``y``; world Z where the capture has neither), ``x = y × z``
forward. The character's own torso frame is its world frame (it faces +X with its left on +Y, Z up),
so the path lands on the character at ``shoulder + scale * (R_torso^T (p - p_shoulder))`` with
``scale`` = the character's arm length over the capture's, measured on the capture's own landmarks.

Points beyond ``reach_fraction`` of the character's arm length from its shoulder are pulled back onto
that sphere (and counted); short gaps are interpolated and long ones split the path into segments.

Arrays: times ``(N,)`` seconds from the capture's first frame; points ``(N, 3)`` metres in the
character's world frame (right-handed, Z up), as everywhere in the pipeline (see ``pipeline.canonical``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.canonical import ARM, LandmarkTable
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
        stats: JSON-ready: ``end``, ``scale``, ``capture_arm_length_m``, ``character_arm_length_m``,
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
    """The retargeted paths of one capture: ``arms`` side -> :class:`ArmPath`, and what was noticed."""

    arms: dict[str, ArmPath]
    warnings: list[str] = field(default_factory=list)


def retarget(
    lm: LandmarkTable,
    cfg: RetargetConfig,
    shoulders: Mapping[str, np.ndarray],
    arm_lengths: Mapping[str, float],
    *,
    where: str = "capture",
) -> Retargeted:
    """Retarget every arm that both the capture (complete landmarks) and the character have.

    Args:
        lm: the capture's landmarks, resolved once (``pipeline.landmarks.table``: spikes are gaps already).
        cfg: the retarget settings.
        shoulders: side -> ``(3,)`` m, the character's shoulder joint centre (world).
        arm_lengths: side -> the character's arm length, m (shoulder to end point, extended).
        where: what errors name (the capture's file).

    Raises:
        InputError: fewer than 2 frames, no arm in common, or no usable frame on any arm.
    """
    n_frames = len(lm.time)
    if n_frames < 2:
        raise InputError(where, f"the capture has {n_frames} frame(s); a path needs at least 2")
    sides = [s for s in lm.sides if s in shoulders]
    if not sides:
        raise InputError(where, f"no arm in common: the capture has {list(lm.sides)}, the character {list(shoulders)}")
    warnings: list[str] = []
    arms = {}
    for side in sides:
        arms[side] = _retarget_arm(lm, cfg, side, np.asarray(shoulders[side], float), float(arm_lengths[side]),
                                   warnings, where)
        own = {n for lmk in ARM for n in lm.sources.get(f"{side}_{lmk}", ())}
        arms[side].stats["spikes"] = int(sum(lm.spikes.get(n, 0) for n in own))
    if not any(a.segments for a in arms.values()):
        raise InputError(
            where,
            f"no path segment of at least {cfg.min_segment_s:g} s on any arm (gaps longer than {cfg.max_gap_s:g} s split it)",
        )
    return Retargeted(arms, warnings)


def _path(lm: LandmarkTable, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    return lm.path(name) if lm.has(name) else None


def _median_norm(d: np.ndarray, valid: np.ndarray) -> float:
    n = np.linalg.norm(d[valid], axis=1)
    return float(np.median(n)) if n.size else float("nan")


def _retarget_arm(
    lm: LandmarkTable, cfg: RetargetConfig, side: str, shoulder_c: np.ndarray, length_c: float,
    warnings: list[str], file: str,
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
    scale = length_c / length_cap

    valid = v_sh & v_end
    rel = end - sh
    frame_kind = "none"
    if cfg.torso_frame:
        frames = _torso_frames(lm, side)
        if frames is not None:
            R, v_R, frame_kind = frames
            valid &= v_R
            rel = np.einsum("tji,tj->ti", R, np.nan_to_num(rel))  # R^T (p - p_shoulder)
        else:
            warnings.append(
                f"{side} arm: neither both shoulders nor sternum and spine points in the capture, so whole-body "
                "turning is not removed (paths are taken relative to the shoulder in the capture's own axes)"
            )
    local = scale * rel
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
