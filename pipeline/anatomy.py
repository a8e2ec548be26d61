"""The upper body's geometry, defined once for the capture and the character alike: frames, swivel, angles.

Every frame is a rotation whose columns are its x, y, z axes in the frame the points are given in.
The conventions (a body standing upright, facing +x, its left on +y, z up):

* **torso frame**: ``y`` from the right shoulder to the left, ``z`` up (from the pelvis towards the
  mid-shoulder point, made orthogonal to ``y``), ``x = y × z`` forward;
* **pelvis frame**: ``y`` from the right hip (or ASIS) to the left, ``x`` forward (back -> front, made
  orthogonal to ``y``), ``z = x × y`` up;
* **head frame**: ``y`` from the head's right side to its left, ``x`` forward, ``z = x × y`` up;
* **hand frame**: ``x`` distal (wrist -> hand), ``y`` radial (the hand's thumb side, made orthogonal to
  ``x``), ``z = x × y``. The radial direction comes from a *cue* that the capture and the character
  take from the same anatomical points (:data:`RADIAL_CUES`), so that the two frames mean the same;
* **fingers**: per finger its base joint's flexion and abduction and its two distal hinges
  (:data:`pipeline.canonical.FINGER_JOINTS`), from its chain of points in the hand frame
  (:func:`finger_angles`): 0 with the finger straight along the hand's ``x`` (the thumb
  :data:`THUMB_SPREAD_DEG` radial of it, in the palm's plane), flexion towards the palm;
* **swivel**: the elbow's angle about the shoulder -> wrist axis, from the plane through that axis and
  the reference direction :data:`SWIVEL_REFERENCE` (torso frame: back and down, where an arm seldom
  points), positive by the right-hand rule about the axis; undefined where the elbow is within
  :data:`SWIVEL_MIN_OFFSET_M` of the axis (a straight arm) or the axis along the reference.

Arrays: points ``(..., 3)`` m in one frame; rotations ``(..., 3, 3)``; angles rad.
"""

from __future__ import annotations

import numpy as np

RADIAL_CUES = ("pair", "thumb", "rest")
"""How a hand's radial direction is found: ``pair``, from an ulnar to a radial point (wrist markers
``WRB -> WRA``, styloids ``STYLu -> STYLr``, or the little finger's base to the index's); ``thumb``, from
the wrist to the thumb's base (a skeleton whose hand has only a thumb and one finger joint); ``rest``, a
skeleton without a thumb: forward in its rest pose (a T-pose's palms face down, hanging arms' palms face
the thighs: the thumb points forward either way), carried by the wrist joint's rotation."""

SWIVEL_REFERENCE = np.array([-1.0, 0.0, -1.0]) / np.sqrt(2.0)
"""The swivel angle's zero (torso frame): back and down."""

SWIVEL_MIN_OFFSET_M = 0.01

THUMB_SPREAD_DEG = 40.0
"""The straight thumb's direction in the palm's plane, degrees radial of the hand's long axis: the thumb's
zero posture (its CMC flexion is measured from it, towards the little finger)."""
"""The elbow must lie this far from the shoulder -> wrist axis for its swivel to be defined."""

_TINY = 1e-9


def unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``v`` ``(..., 3)`` scaled to unit length, and whether each had a length at all."""
    n = np.linalg.norm(v, axis=-1)
    ok = n > _TINY
    return v / np.where(ok, n, 1.0)[..., None], ok


def frame_from_axes(primary: np.ndarray, secondary: np.ndarray, order: str) -> tuple[np.ndarray, np.ndarray]:
    """A right-handed frame ``(..., 3, 3)`` from two directions and its validity.

    ``order`` names the axes the directions give: ``"xy"`` (``x`` = primary, ``y`` = secondary made
    orthogonal to it, ``z = x × y``), ``"yz"`` (``y`` = primary, ``z`` = secondary made orthogonal,
    ``x = y × z``) or ``"yx"`` (``y`` = primary, ``x`` = secondary made orthogonal, ``z = x × y``).
    Invalid where either direction is zero or they are parallel (the frame is the identity there).
    """
    a, ok_a = unit(primary)
    b = secondary - np.einsum("...i,...i->...", secondary, a)[..., None] * a
    b, ok_b = unit(b)
    if order == "xy":
        x, y = a, b
        z = np.cross(x, y)
    elif order == "yz":
        y, z = a, b
        x = np.cross(y, z)
    elif order == "yx":
        y, x = a, b
        z = np.cross(x, y)
    else:
        raise ValueError(f"order must be xy, yz or yx, got {order!r}")
    R = np.stack((x, y, z), axis=-1)
    ok = ok_a & ok_b
    R[~ok] = np.eye(3)
    return R, ok


def torso_frame(right_shoulder: np.ndarray, left_shoulder: np.ndarray, below: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The torso frame from both shoulders and a point below them (the pelvis or spine), and its validity."""
    mid = 0.5 * (left_shoulder + right_shoulder)
    return frame_from_axes(left_shoulder - right_shoulder, mid - below, "yz")


def pelvis_frame(right: np.ndarray, left: np.ndarray, back: np.ndarray, front: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pelvis frame from its right and left points (hips or ASIS) and a back -> front pair (the
    PSIS and ASIS midpoints; for hips: the hips' midpoint and a point in front of it)."""
    return frame_from_axes(left - right, front - back, "yx")


def head_frame(right: np.ndarray, left: np.ndarray, back: np.ndarray, front: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The head frame from its right and left points and a back -> front pair (head markers' midpoints)."""
    return frame_from_axes(left - right, front - back, "yx")


def hand_frame(wrist: np.ndarray, hand: np.ndarray, radial: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The hand frame from the wrist, the hand (the end point: the middle finger's base) and the radial
    direction (:data:`RADIAL_CUES`), and its validity."""
    return frame_from_axes(hand - wrist, radial, "xy")


def swivel(shoulder: np.ndarray, elbow: np.ndarray, wrist: np.ndarray,
           reference: np.ndarray = SWIVEL_REFERENCE) -> tuple[np.ndarray, np.ndarray]:
    """The elbow's swivel angle (rad, in (-pi, pi]) and its validity, from points ``(..., 3)`` in the
    torso frame (see the module's docstring)."""
    n, ok_n = unit(wrist - shoulder)
    e = elbow - shoulder
    e_perp = e - np.einsum("...i,...i->...", e, n)[..., None] * n
    r = reference - np.einsum("i,...i->...", reference, n)[..., None] * n
    r, ok_r = unit(r)
    off = np.linalg.norm(e_perp, axis=-1)
    angle = np.arctan2(np.einsum("...i,...i->...", n, np.cross(r, e_perp)), np.einsum("...i,...i->...", r, e_perp))
    ok = ok_n & ok_r & (off > SWIVEL_MIN_OFFSET_M)
    return np.where(ok, angle, np.nan), ok


def swivel_gradient(shoulder: np.ndarray, elbow: np.ndarray, wrist: np.ndarray,
                    reference: np.ndarray = SWIVEL_REFERENCE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The gradient of :func:`swivel` (rad/m) with respect to each of its three points ``(3,)``: ``(d/d
    shoulder, d/d elbow, d/d wrist)``, each ``(3,)`` (NaN where the swivel is undefined).

    With ``a = elbow - shoulder``, ``b = wrist - shoulder``, ``n = b / |b|``, ``e`` the part of ``a``
    normal to ``n``, ``u`` that of the reference and ``c = n x unit(u)``: turning ``e`` about ``n`` gives
    ``d/da = (n x e) / |e|^2``; tilting the axis turns both ``e`` and the reference's zero, which gives
    ``d/db = ((ref . n) / |u| c - (a . n) (n x e) / |e|^2) / |b|``; a shift of all three points changes
    nothing, so ``d/d shoulder = -(d/da + d/db)``.
    """
    _, ok = swivel(shoulder, elbow, wrist, reference)
    if not ok:
        nan = np.full(3, np.nan)
        return nan, nan, nan
    a, b = elbow - shoulder, wrist - shoulder
    nb = float(np.linalg.norm(b))
    n = b / nb
    e = a - (a @ n) * n
    u = reference - (reference @ n) * n
    nu = float(np.linalg.norm(u))
    c = np.cross(n, u / nu)
    ne = np.cross(n, e) / (e @ e)
    g_a = ne
    g_b = ((reference @ n) / nu * c - (a @ n) * ne) / nb
    return -(g_a + g_b), g_a, g_b


def geodesic_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """The angle, degrees, of the rotation between two frames ``(..., 3, 3)`` (0 where they agree)."""
    cos = (np.einsum("...ij,...ij->...", Ra, Rb) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def wrapped_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``|a - b|`` of two angles (rad) wrapped to [0, 180] degrees."""
    d = np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b))))
    return np.degrees(np.abs(d))


def finger_angles(hand: np.ndarray, chain: np.ndarray, side: str, finger: str) -> tuple[np.ndarray, np.ndarray]:
    """A finger's four angles (:data:`pipeline.canonical.FINGER_JOINTS`) from its chain of points.

    Args:
        hand: ``(T, 3, 3)`` the hand frame (:func:`hand_frame`) in the points' frame.
        chain: ``(T, 4, 3)`` m, the finger's base joint, next two joints and tip
            (:data:`pipeline.canonical.FINGER_POINTS`); NaN where a point is missing.
        side: ``"left"`` or ``"right"`` (the palm is ``-z`` of the right hand's frame, ``+z`` of the left's).
        finger: one of :data:`pipeline.canonical.FINGERS`.

    Returns:
        ``(T, 4)`` rad and ``(T, 4)`` bool validity (NaN where invalid). A long finger's base bone ``b``
        gives the MCP's abduction ``asin(b . away)`` (away from the middle finger; the middle's own is
        radial) and flexion ``atan2(b . palmar, b . distal)``: the universal joint's two angles, abduction
        then flexion. The thumb's metacarpal gives the CMC's palmar abduction ``asin(b . palmar)`` and its
        flexion across the palm ``spread - atan2(b . radial, b . distal)``. A hinge is the signed angle
        between two successive bones about the axis its flexion turns about.
    """
    R = np.asarray(hand, dtype=np.float64)
    pts = np.asarray(chain, dtype=np.float64)
    # The bones in the hand frame's coordinates: distal (x), radial (y), palmar.
    bones = np.einsum("tji,tkj->tki", R, np.diff(pts, axis=1))
    if side == "right":
        bones[..., 2] *= -1.0
    u, ok = unit(bones)
    ok &= np.isfinite(bones).all(axis=-1)
    out = np.full((len(pts), 4), np.nan)
    b0 = u[:, 0]
    if finger == "thumb":
        out[:, 1] = np.arcsin(np.clip(b0[:, 2], -1.0, 1.0))
        out[:, 0] = np.radians(THUMB_SPREAD_DEG) - np.arctan2(b0[:, 1], b0[:, 0])
        # The hinges turn about the CMC-turned dorsal axis: cos(abduction) dorsal + sin(abduction) (in-plane b).
        inplane, _ = unit(np.stack((b0[:, 0], b0[:, 1], np.zeros(len(b0))), axis=-1))
        axis = np.cos(out[:, 1])[:, None] * np.array([0.0, 0.0, -1.0]) + np.sin(out[:, 1])[:, None] * inplane
        axes = [axis, axis]
    else:
        away = 1.0 if finger in ("index", "middle") else -1.0
        out[:, 1] = np.arcsin(np.clip(away * b0[:, 1], -1.0, 1.0))
        out[:, 0] = np.arctan2(b0[:, 2], b0[:, 0])
        # The two hinges turn about the MCP-turned transverse axis (-radial, abducted by beta, then flexed).
        beta, flex = away * out[:, 1], out[:, 0]
        axis = np.stack((np.sin(beta) * np.cos(flex), -np.cos(beta), np.sin(beta) * np.sin(flex)), axis=-1)
        axes = [axis, axis]
    for j, k in ((2, 0), (3, 1)):
        a, b = u[:, k], u[:, k + 1]
        sin = np.einsum("ti,ti->t", np.cross(a, b), axes[k])
        out[:, j] = np.arctan2(sin, np.einsum("ti,ti->t", a, b))
    valid = np.stack((ok[:, 0], ok[:, 0], ok[:, 0] & ok[:, 1], ok[:, 1] & ok[:, 2]), axis=1)
    out[~valid] = np.nan
    return out, valid
