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
"""The elbow must lie this far from the shoulder -> wrist axis for its swivel to be defined."""

THUMB_SPREAD_DEG = 40.0
"""The straight thumb's direction in the palm's plane, degrees radial of the hand's long axis: the thumb's
zero posture (its CMC flexion is measured from it, towards the little finger)."""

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


# ---------------------------------------------------------------------------------------------
# Fingers from a marker glove: a marker over a phalanx and one on the tip, no joint centres
# ---------------------------------------------------------------------------------------------

FINGER_CURL = {"thumb": (1.0, 0.0, 1.0, 1.0), "long": (1.0, 0.0, 1.0, 2.0 / 3.0)}
"""How a curl of one radian turns a finger's :data:`pipeline.canonical.FINGER_JOINTS` (the abduction, index
1, is free). Two markers per finger cannot tell its flexing joints apart, but the fingers' flexors span
them all (flexor digitorum profundus ends on the distal phalanx, superficialis on the middle one), so a
glove's finger is read as one curl plus its spread: the DIP at 2/3 of the PIP (Rijpkema & Girard 1991),
the MCP with the PIP as in a power grasp; the thumb's CMC flexion, MCP and IP alike."""

GLOVE_MARKER_BONE = {"thumb": 1, "long": 0}
"""Which bone of a finger's chain (metacarpal, proximal, distal for the thumb; proximal, middle, distal for
the others) a glove's ``<finger>_middle`` marker sits over, at its middle: the proximal phalanx. (Its
distance to the tip marker, 55-60 mm on the index, is that of a straight finger's proximal-phalanx middle
to its tip; a marker on the middle phalanx would be 25-30 mm from it.)"""

GLOVE_MARKER_HEIGHT = 0.25
"""A glove marker's height above its bone's axis, as a fraction of the bone the middle marker sits over
(about 10 mm on a 43 mm proximal phalanx: the finger's half thickness and the marker's radius)."""

GLOVE_RANGE_DEG = {"thumb": ((-10.0, 70.0), (-20.0, 60.0)), "long": ((-30.0, 30.0), (-20.0, 90.0))}
"""Per finger kind, the range searched for its abduction and its curl, degrees: the chord's direction also
fits a mirror posture, bent backwards; searching only anatomical postures keeps it off that branch."""


def _finger_kind(finger: str) -> str:
    return "thumb" if finger == "thumb" else "long"


def finger_bones(angles: np.ndarray, finger: str) -> tuple[np.ndarray, np.ndarray]:
    """A finger's bones from its four angles: the inverse of :func:`finger_angles`.

    Args:
        angles: ``(T, 4)`` rad, the finger's :data:`pipeline.canonical.FINGER_JOINTS`.
        finger: one of :data:`pipeline.canonical.FINGERS`.

    Returns:
        ``(T, 3, 3)`` unit directions of its three bones and ``(T, 3, 3)`` their dorsal normals (in their
        flexion plane, away from the palm), in the hand's anatomical axes: distal, radial, palmar (the hand
        frame's ``x``, ``y`` and ``-z`` of a right hand, ``+z`` of a left).
    """
    a = np.asarray(angles, dtype=np.float64)
    n = len(a)
    if finger == "thumb":
        abd, psi = a[:, 1], np.radians(THUMB_SPREAD_DEG) - a[:, 0]
        b0 = np.stack((np.cos(abd) * np.cos(psi), np.cos(abd) * np.sin(psi), np.sin(abd)), axis=-1)
        inplane = np.stack((np.cos(psi), np.sin(psi), np.zeros(n)), axis=-1)
        axis = np.cos(abd)[:, None] * np.array([0.0, 0.0, -1.0]) + np.sin(abd)[:, None] * inplane
    else:
        away = 1.0 if finger in ("index", "middle") else -1.0
        beta, flex = away * a[:, 1], a[:, 0]
        b0 = np.stack((np.cos(beta) * np.cos(flex), np.sin(beta), np.cos(beta) * np.sin(flex)), axis=-1)
        axis = np.stack((np.sin(beta) * np.cos(flex), -np.cos(beta), np.sin(beta) * np.sin(flex)), axis=-1)
    bones = [b0]
    for theta in (a[:, 2], a[:, 3]):
        b = bones[-1]
        bones.append(b * np.cos(theta)[:, None] + np.cross(axis, b) * np.sin(theta)[:, None])
    bones_arr = np.stack(bones, axis=1)
    return bones_arr, np.cross(bones_arr, axis[:, None, :])


def _glove_chord(p: np.ndarray, finger: str, lengths: np.ndarray) -> np.ndarray:
    """``(T, 3)`` the model's middle-to-tip marker vector (hand's anatomical axes) for ``p = (abduction,
    curl)`` ``(T, 2)`` rad (:data:`FINGER_CURL`)."""
    kind = _finger_kind(finger)
    angles = p[:, 1:2] * np.asarray(FINGER_CURL[kind])
    angles[:, 1] = p[:, 0]
    bones, dorsal = finger_bones(angles, finger)
    m = GLOVE_MARKER_BONE[kind]
    h = GLOVE_MARKER_HEIGHT * lengths[m]
    seg = lengths[None, :, None] * bones
    tip = seg.sum(axis=1) + h * dorsal[:, 2]
    middle = seg[:, :m].sum(axis=1) + 0.5 * seg[:, m] + h * dorsal[:, m]
    return tip - middle


def glove_finger_angles(hand: np.ndarray, middle: np.ndarray, tip: np.ndarray, side: str, finger: str,
                        lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A finger's four angles (:data:`pipeline.canonical.FINGER_JOINTS`) from a marker glove's two markers.

    The direction from the middle marker (over the proximal phalanx, :data:`GLOVE_MARKER_BONE`) to the tip
    marker, in the hand frame, is matched by a finger model with ``lengths``' proportions whose joints
    follow one curl and a spread (:data:`FINGER_CURL`): a grid search over :data:`GLOVE_RANGE_DEG`, then
    Gauss-Newton steps, every frame at once. Its length is not used: only the proportions of the model
    matter, not its size.

    Args:
        hand: ``(T, 3, 3)`` the hand frame (:func:`hand_frame`) in the markers' frame.
        middle, tip: ``(T, 3)`` m, the two markers; NaN where unseen.
        side: ``"left"`` or ``"right"``.
        finger: one of :data:`pipeline.canonical.FINGERS`.
        lengths: ``(3,)`` m, the model finger's bones (the character's), base to tip.

    Returns:
        ``(T, 4)`` rad (NaN where invalid) and ``(T, 4)`` bool validity: every angle of a frame where both
        markers and the hand frame are seen.
    """
    R = np.asarray(hand, dtype=np.float64)
    chord = np.einsum("tji,tj->ti", R, np.asarray(tip, dtype=np.float64) - np.asarray(middle, dtype=np.float64))
    if side == "right":
        chord[:, 2] *= -1.0
    want, ok = unit(np.nan_to_num(chord))
    ok &= np.isfinite(chord).all(axis=1) & np.isfinite(R).all(axis=(1, 2))
    lengths = np.asarray(lengths, dtype=np.float64)
    kind = _finger_kind(finger)
    (a_lo, a_hi), (q_lo, q_hi) = (np.radians(r) for r in GLOVE_RANGE_DEG[kind])
    lo, hi = np.array([a_lo, q_lo]), np.array([a_hi, q_hi])
    # A coarse grid first: Gauss-Newton from one start can settle on the far side of the curl's range.
    grid = np.stack(np.meshgrid(np.linspace(a_lo, a_hi, 7), np.linspace(q_lo, q_hi, 12)), axis=-1).reshape(-1, 2)
    model, _ = unit(_glove_chord(grid, finger, lengths))
    p = grid[np.argmax(want @ model.T, axis=1)]
    eps = 1e-6
    for _ in range(12):
        r, _ = unit(_glove_chord(p, finger, lengths))
        r = r - want
        J = np.stack([(unit(_glove_chord(p + eps * e, finger, lengths))[0] - want - r) / eps
                      for e in np.eye(2)], axis=-1)
        JtJ = np.einsum("tki,tkj->tij", J, J) + 1e-6 * np.eye(2)
        step = np.linalg.solve(JtJ, np.einsum("tki,tk->ti", J, r)[..., None])[..., 0]
        p = np.clip(p - step, lo, hi)
    angles = p[:, 1:2] * np.asarray(FINGER_CURL[kind])
    angles[:, 1] = p[:, 0]
    angles[~ok] = np.nan
    return angles, np.repeat(ok[:, None], 4, axis=1)


def glove_hand_angles(hand: np.ndarray, middle: np.ndarray, tip: np.ndarray, side: str, lengths: np.ndarray,
                      fingers: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, float]:
    """A hand's finger angles from a marker glove (:func:`glove_finger_angles` per finger).

    The hand-back markers that give the hand frame do not line up with the metacarpals, so the frame is
    first turned about its palm normal until the middle finger's median spread is zero (the middle
    finger's abduction is the hand's own radial-ulnar axis: only the other fingers' spread from it is
    measured).

    Args:
        hand: ``(T, 3, 3)`` the hand frame (:func:`hand_frame`) in the markers' frame.
        middle, tip: ``(T, F, 3)`` m, each finger's two markers; NaN where unseen or absent.
        side: ``"left"`` or ``"right"``.
        lengths: ``(F, 3)`` m, the model fingers' bones.
        fingers: the ``F`` fingers' names (:data:`pipeline.canonical.FINGERS`, which holds the middle one).

    Returns:
        ``(T, F, 4)`` rad (NaN where invalid), ``(T, F, 4)`` validity, and the turn, degrees (radial +).
    """
    R0 = np.asarray(hand, dtype=np.float64)
    k = fingers.index("middle")

    def turned(turn: float) -> np.ndarray:
        # The hand frame's own x (distal) and y (radial) turned by `turn` about its z, radial positive.
        c, s = np.cos(turn), np.sin(turn)
        return np.stack((c * R0[..., 0] + s * R0[..., 1], -s * R0[..., 0] + c * R0[..., 1], R0[..., 2]), axis=-1)

    def spread(turn: float) -> float:
        a, v = glove_finger_angles(turned(turn), middle[:, k], tip[:, k], side, "middle", lengths[k])
        return float(np.median(a[v[:, 1], 1])) if v[:, 1].any() else 0.0

    # The spread of a curled finger is not its azimuth, so the turn is a root, found by secant steps.
    t0, f0 = 0.0, spread(0.0)
    t1 = f0
    for _ in range(8):
        f1 = spread(t1)
        if abs(f1) < 1e-8 or f1 == f0:
            break
        t0, t1, f0 = t1, t1 - f1 * (t1 - t0) / (f1 - f0), f1
    turn = t1
    R = turned(turn)
    angles = np.full((len(R), len(fingers), 4), np.nan)
    valid = np.zeros((len(R), len(fingers), 4), dtype=bool)
    for i, finger in enumerate(fingers):
        angles[:, i], valid[:, i] = glove_finger_angles(R, middle[:, i], tip[:, i], side, finger, lengths[i])
    return angles, valid, float(np.degrees(turn))
