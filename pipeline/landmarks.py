"""Landmark presets: which capture points are each side's shoulder, elbow, wrist, hand and radial cue, and the
torso's, head's and pelvis's.

A landmark is found by an *expression*: a point name, or ``A+B`` for the mean of several points (a
wrist between its radial and ulnar markers). Names match exactly first, then without a subject
prefix (``Derrick:RWRA`` answers ``RWRA``) and case-insensitively. Each preset lists, per landmark,
alternatives tried in order; templates use ``{L}`` (L/R), ``{Left}`` (Left/Right), ``{l}`` (l/r),
``{left}`` (left/right) and ``{_L}`` (_L/_R) so one line serves both sides.

Subjects live here too (:func:`subjects`, :func:`pick`): a file with several performers, told apart by
their name prefixes, gives one capture per performer; a name that two subjects answer is never taken
for one of them silently (a one-line SubjectError says the subjects cannot be told apart).
"""

from __future__ import annotations

import dataclasses
import re
import warnings as _pywarnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from pipeline.canonical import (
    CORE_LANDMARKS,
    GLOVE,
    LANDMARKS,
    SIDES,
    Capture,
    CaptureFigure,
    FingerPoints,
    LandmarkTable,
)
from pipeline.config import LandmarksConfig
from pipeline.errors import ConfigError, LandmarkError, SubjectError, listing

REQUIRED_ARM = ("shoulder", "elbow", "wrist")

_SIDE_WORDS = {
    "left": {"L": "L", "Left": "Left", "l": "l", "left": "left", "_L": "_L"},
    "right": {"L": "R", "Left": "Right", "l": "r", "left": "right", "_L": "_R"},
}


@dataclass(frozen=True)
class Preset:
    """A naming convention.

    Attributes:
        name: the preset's name, as given to ``landmarks.preset``.
        description: the skeletons or marker sets it is for.
        arm: arm landmark (:data:`pipeline.canonical.ARM` and :data:`pipeline.canonical.HAND_CUES`) ->
            alternative expression templates (both sides).
        torso: torso, head, pelvis and thorax landmark -> alternative expressions.
        signature: names that must all be present for ``auto`` to choose this preset.
        single_arm: for one-arm marker sets without L/R in the names: the side is the one whose
            reference point (``(left_ref, right_ref)``) lies nearer the shoulder.
    """

    name: str
    description: str
    arm: Mapping[str, Sequence[str]]
    torso: Mapping[str, Sequence[str]] = field(default_factory=dict)
    signature: Sequence[str] = ()
    single_arm: tuple[str, str] | None = None


PRESETS: tuple[Preset, ...] = (
    Preset(
        "cmu_bvh",
        "CMU BVH conversions (cgspeed): LeftArm / LeftForeArm / LeftHand / LeftFingerBase",
        arm={
            "shoulder": ["{Left}Arm"],
            "elbow": ["{Left}ForeArm"],
            "wrist": ["{Left}Hand"],
            "hand": ["{Left}HandIndex1", "{Left}FingerBase", "{L}Fingers"],
            # The thumb joint sits on the wrist (a zero offset): its End Site gives the direction.
            "thumb": ["{L}Thumb_End", "{L}Thumb"],
        },
        torso={"spine": ["Spine1", "Spine"], "pelvis": ["Hips"], "head": ["Head"], "neck": ["Neck"],
               "pelvis_right": ["RightUpLeg"], "pelvis_left": ["LeftUpLeg"]},
        signature=("LowerBack", "LeftFingerBase"),
    ),
    Preset(
        "bandai_bvh",
        "Bandai Namco Research Motion Dataset BVH: UpperArm_L / LowerArm_L / Hand_L",
        arm={
            "shoulder": ["UpperArm{_L}"],
            "elbow": ["LowerArm{_L}"],
            "wrist": ["Hand{_L}"],
            "hand": ["Hand{_L}_End"],
        },
        torso={"spine": ["Chest", "Spine"], "pelvis": ["Hips"], "head": ["Head"], "neck": ["Neck"],
               "pelvis_right": ["UpperLeg_R"], "pelvis_left": ["UpperLeg_L"]},
    ),
    Preset(
        "bvh_standard",
        "MotionBuilder / Mixamo style BVH: LeftArm / LeftForeArm / LeftHand (any 'prefix:')",
        arm={
            "shoulder": ["{Left}Arm", "{Left}UpArm"],
            "elbow": ["{Left}ForeArm", "{Left}LowArm"],
            "wrist": ["{Left}Hand"],
            "hand": ["{Left}HandMiddle1", "{Left}HandIndex1", "{Left}HandIndex", "{Left}Hand_End"],
            "thumb": ["{Left}HandThumb1", "{Left}Thumb1", "{L}Thumb"],
        },
        torso={"spine": ["Spine2", "Spine1", "Chest", "Spine"], "pelvis": ["Hips"], "head": ["Head"],
               "neck": ["Neck"], "pelvis_right": ["RightUpLeg"], "pelvis_left": ["LeftUpLeg"]},
    ),
    Preset(
        "bvh_collar",
        "BVH with collar joints: LeftCollar / LeftShoulder / LeftElbow / LeftWrist",
        arm={
            "shoulder": ["{Left}Shoulder"],
            "elbow": ["{Left}Elbow"],
            "wrist": ["{Left}Wrist"],
            "hand": ["{Left}Wrist_End"],
        },
        torso={"spine": ["Chest2", "Chest"], "pelvis": ["Hips"], "head": ["Head"], "neck": ["Neck"],
               "pelvis_right": ["RightHip"], "pelvis_left": ["LeftHip"]},
        signature=("LeftCollar",),
    ),
    Preset(
        "plug_in_gait",
        "Vicon Plug-in Gait and similar optical sets (also Kinetics Toolkit, Motion Analysis): "
        "LSHO / LELB / LWRA+LWRB / LFIN",
        arm={
            "shoulder": ["{L}SHO"],
            "elbow": ["{L}ELB"],
            "wrist": ["{L}WRA+{L}WRB", "{L}WRI", "{L}WRA", "{L}WRB"],
            "hand": ["{L}FIN", "{L}HND"],
            "radial": ["{L}WRA"],
            "ulnar": ["{L}WRB"],
        },
        torso={
            "sternum": ["STRN", "CLAV"],
            "spine": ["C7", "T10"],
            "pelvis": ["LASI+RASI+LPSI+RPSI", "LASI+RASI"],
            "head_right": ["RFHD+RBHD"],
            "head_left": ["LFHD+LBHD"],
            "head_front": ["LFHD+RFHD"],
            "head_back": ["LBHD+RBHD"],
            "pelvis_right": ["RASI"],
            "pelvis_left": ["LASI"],
            "pelvis_back": ["LPSI+RPSI", "SACR", "VSAC"],
            "clav": ["CLAV"],
            "strn": ["STRN"],
            "c7": ["C7"],
            "t10": ["T10"],
        },
    ),
    Preset(
        "opensim",
        "OpenSim TRC marker sets (gait2354, Rajagopal, arm26)",
        arm={
            "shoulder": ["{L}.Shoulder", "{L}.Acromium", "{L}.Acromion", "{l}_acromion"],
            "elbow": ["{L}.Elbow", "{L}.Elbow.Lat+{L}.Elbow.Med", "{l}_humerus_epicondyle"],
            "wrist": ["{L}.Wrist", "{L}.Wrist.Med+{L}.Wrist.Lat", "{l}_radius_styloid"],
            "hand": ["{L}.Hand", "{L}.Finger"],
            # Lateral and medial in the anatomical position (palms forward): radial and ulnar.
            "radial": ["{L}.Wrist.Lat", "{l}_radius_styloid"],
            "ulnar": ["{L}.Wrist.Med", "{l}_ulna_styloid"],
        },
        torso={
            "sternum": ["Sternum", "L.Clavicle+R.Clavicle"],
            "spine": ["C7", "Top.Head"],
            "pelvis": ["L.ASIS+R.ASIS+V.Sacral", "L.ASIS+R.ASIS+L.PSIS+R.PSIS", "L.ASIS+R.ASIS"],
            "head_right": ["R.Temple"],
            "head_left": ["L.Temple"],
            "head_top": ["Top.Head"],
            "pelvis_right": ["R.ASIS"],
            "pelvis_left": ["L.ASIS"],
            "pelvis_back": ["V.Sacral", "L.PSIS+R.PSIS", "S2"],
            "clav": ["Sternum"],
            "c7": ["C7"],
        },
    ),
    Preset(
        "isb_hand",
        "ISB-style upper-limb markers (Qualisys QTM): R_SAJ / R_HLE+R_HME / R_RSP+R_UHE / R_HM2+R_HM5",
        arm={
            "shoulder": ["{L}_SAJ", "{L}_SAE"],
            "elbow": ["{L}_HLE+{L}_HME", "{L}_HLE"],
            "wrist": ["{L}_RSP+{L}_UHE", "{L}_RSP"],
            "hand": ["{L}_HM2+{L}_HM5", "{L}_HM2"],
            "radial": ["{L}_RSP"],
            "ulnar": ["{L}_UHE"],
        },
        torso={"sternum": ["SNJ", "SXS"], "spine": ["CV7", "TV8"], "pelvis": ["L_IAS+R_IAS+L_IPS+R_IPS"],
               "head_right": ["R_HDF+R_HDB"], "head_left": ["L_HDF+L_HDB"], "head_front": ["L_HDF+R_HDF"],
               "head_back": ["L_HDB+R_HDB"], "pelvis_right": ["R_IAS"], "pelvis_left": ["L_IAS"],
               "pelvis_back": ["L_IPS+R_IPS"], "clav": ["SNJ"], "strn": ["SXS"], "c7": ["CV7"]},
    ),
    Preset(
        "xsens",
        "Xsens MVN virtual landmarks: pRightAcromion / pRightArmLatEpicondyle / pRightUlnarStyloid",
        arm={
            "shoulder": ["p{Left}Acromion"],
            "elbow": ["p{Left}ArmLatEpicondyle+p{Left}ArmMedEpicondyle", "p{Left}ArmLatEpicondyle"],
            "wrist": ["p{Left}UlnarStyloid+p{Left}RadialStyloid"],
            "hand": ["p{Left}TopOfHand", "p{Left}BallHand"],
            "radial": ["p{Left}RadialStyloid"],
            "ulnar": ["p{Left}UlnarStyloid"],
        },
        torso={"sternum": ["pIJ", "pPX"], "spine": ["pC7SpinalProcess"], "pelvis": ["pHipOrigin"],
               "head_right": ["pRightAuricularis"], "head_left": ["pLeftAuricularis"], "head_back": ["pBackOfHead"],
               "head_top": ["pTopOfHead"], "pelvis_right": ["pRightASI"], "pelvis_left": ["pLeftASI"],
               "pelvis_back": ["pSacrum"], "clav": ["pIJ"], "strn": ["pPX"], "c7": ["pC7SpinalProcess"]},
    ),
    Preset(
        "art_human",
        "A.R.T. ART-Human joint points: LSHO / LUAR / LLAR / LHAN",
        arm={
            "shoulder": ["{L}SHO"],
            "elbow": ["{L}UAR"],
            "wrist": ["{L}LAR"],
            "hand": ["{L}HAN"],
        },
        torso={"spine": ["UTSP", "NECK"], "pelvis": ["PELV"], "head": ["HEAD"], "neck": ["NECK"]},
        signature=("PELV", "UTSP"),
    ),
    Preset(
        "ktk_wheelchair",
        "Kinetics Toolkit wheelchair sets: AcromionL / LateralEpicondyleL / HandL or GloveL1..3",
        arm={
            "shoulder": ["Acromion{L}"],
            "elbow": ["LateralEpicondyle{L}"],
            "wrist": ["Hand{L}", "Glove{L}1+Glove{L}2+Glove{L}3"],
        },
        torso={"sternum": ["Sternum"], "spine": ["C7"]},
    ),
    Preset(
        "irsst_upper_limb",
        "IRSST / pyomeca one-arm shoulder study: ACRO_tip / EPICl+EPICm / STYLr+STYLu / INDEX",
        arm={
            "shoulder": ["ACRO_tip", "CLAV_AC"],
            "elbow": ["EPICl+EPICm", "EPICl"],
            "wrist": ["STYLr+STYLu", "WRIST"],
            "hand": ["INDEX"],
            "radial": ["STYLr"],
            "ulnar": ["STYLu"],
        },
        torso={"sternum": ["STER", "XIPH"], "spine": ["T1", "T10"], "pelvis": ["ASISl+ASISr+PSISl+PSISr"],
               "pelvis_right": ["ASISr"], "pelvis_left": ["ASISl"], "pelvis_back": ["PSISl+PSISr"],
               "clav": ["STER"], "strn": ["XIPH"], "t10": ["T10"]},
        single_arm=("ASISl", "ASISr"),
    ),
)

PRESET_NAMES = tuple(p.name for p in PRESETS)


def check_config(cfg) -> None:
    """A :data:`pipeline.config.Check`: ``landmarks.preset`` must name a preset (or be auto)."""
    preset = cfg.landmarks.preset
    if preset != "auto" and preset not in PRESET_NAMES:
        raise ConfigError("config", f"landmarks.preset: unknown preset {preset!r}; valid: auto, {', '.join(PRESET_NAMES)}")


@dataclass(frozen=True)
class LandmarkMap:
    """Which capture points make each landmark.

    Attributes:
        preset: the preset used (``"config"`` where the user mapping alone resolved everything).
        points: landmark -> the point names whose mean is the landmark.
        sides: the sides whose shoulder, elbow and wrist all resolved.
        hand_only: the hands of a capture without arms (preset ``hand_only``: their wrist and hand only).
    """

    preset: str
    points: Mapping[str, tuple[str, ...]]
    sides: tuple[str, ...]
    hand_only: tuple[str, ...] = ()

    def missing(self) -> tuple[str, ...]:
        return tuple(lm for lm in LANDMARKS if lm not in self.points)

    def to_json(self) -> dict:
        return {"preset": self.preset, "sides": list(self.sides), "hand_only": list(self.hand_only),
                "points": {k: list(v) for k, v in self.points.items()}}


#: Path segments that name a message kind rather than a point (``/mocap/RWRA/pose``).
_GENERIC_SEGMENTS = {"pose", "poses", "point", "position", "transform", "tf", "marker", "markers"}


def _bare(name: str) -> str:
    """A name without subject prefix or topic path, lower case: ``/mocap/Subj:RWRA/pose`` -> ``rwra``."""
    segments = [s for s in name.strip().split("/") if s and s.lower() not in _GENERIC_SEGMENTS]
    last = segments[-1] if segments else name
    return last.rsplit(":", 1)[-1].strip().lower()


class _Lookup:
    """Point-name lookup: exact, then without subject prefix and case-insensitively.

    A name that several points answer (``RSHO`` beside ``Derrick:RSHO`` and ``Viktor:RSHO``, or beside both
    ``RSHO`` and ``Derrick:RSHO``) is not found: it goes to :attr:`ambiguous` with the points it could be, so
    that no subject is ever taken for another silently. A name with its prefix (``Derrick:RSHO``) answers
    only that subject's points.
    """

    def __init__(self, names: Sequence[str]):
        self.exact = set(names)
        self.bare: dict[str, list[str]] = {}
        for n in names:
            self.bare.setdefault(_bare(n), []).append(n)
        self.ambiguous: dict[str, list[str]] = {}

    def find(self, expr: str) -> tuple[str, ...] | None:
        out = []
        for part in expr.split("+"):
            part = part.strip()
            key = _bare(part)
            same = self.bare.get(key, [])
            if part in self.exact and (len(same) == 1 or key != part.lower()):
                out.append(part)
                continue
            if own := subject_of(part).lower():  # ``Derrick:RFIN`` is never Viktor's RFIN
                same = [n for n in same if subject_of(n).lower() == own]
            if len(same) == 1:
                out.append(same[0])
            else:
                if same:
                    self.ambiguous.setdefault(part, same)
                return None
        return tuple(out)


def _resolve_preset(preset: Preset, look: _Lookup, capture: Capture | None) -> dict[str, tuple[str, ...]]:
    found: dict[str, tuple[str, ...]] = {}
    if preset.single_arm is None:
        arm_sides = SIDES
    else:
        arm_sides = ("arm",)
    for side in arm_sides:
        words = _SIDE_WORDS.get(side, {})
        for part, alternatives in preset.arm.items():
            for template in alternatives:
                hit = look.find(template.format(**words) if words else template)
                if hit:
                    found[f"{side}_{part}"] = hit
                    break
    for part, alternatives in preset.torso.items():
        for expr in alternatives:
            hit = look.find(expr)
            if hit:
                found[part] = hit
                break
    if preset.single_arm is not None:
        side = _which_side(preset.single_arm, look, found, capture)
        found = {(k.replace("arm_", f"{side}_", 1) if k.startswith("arm_") else k): v for k, v in found.items()}
    return found


def _which_side(refs: tuple[str, str], look: _Lookup, found: Mapping[str, tuple[str, ...]], capture: Capture | None) -> str:
    """The side of a one-arm marker set: the pelvis reference nearer its shoulder (right if unknown)."""
    if capture is None or "arm_shoulder" not in found:
        return "right"
    left, right = look.find(refs[0]), look.find(refs[1])
    if not left or not right:
        return "right"
    sho = capture.points[:, capture.index(found["arm_shoulder"][0])]
    dl = np.nanmedian(np.linalg.norm(sho - capture.points[:, capture.index(left[0])], axis=1))
    dr = np.nanmedian(np.linalg.norm(sho - capture.points[:, capture.index(right[0])], axis=1))
    return "left" if dl < dr else "right"


def _complete_sides(points: Mapping[str, tuple[str, ...]]) -> tuple[str, ...]:
    return tuple(s for s in SIDES if all(f"{s}_{a}" in points for a in REQUIRED_ARM))


def resolve(
    capture: Capture,
    preset: str = "auto",
    mapping: Mapping[str, str] | None = None,
    *,
    require: bool = True,
) -> LandmarkMap | None:
    """Map the capture's points to landmarks.

    ``preset="auto"`` takes the preset that resolves the most complete arms (then the most
    landmarks), skipping presets whose signature names are absent. ``mapping`` (landmark ->
    expression) overrides the preset per landmark. With ``require``, a capture with no complete
    arm raises LandmarkError listing the point names it has; without, None is returned.
    """
    mapping = dict(mapping or {})
    for key in mapping:
        if key not in LANDMARKS:
            raise LandmarkError("landmarks.mapping", f"unknown landmark {key!r}; valid: {', '.join(LANDMARKS)}")
    look = _Lookup(capture.point_names)
    if preset == "auto":
        candidates = [p for p in PRESETS if all(look.find(s) for s in p.signature)]
    else:
        by_name = {p.name: p for p in PRESETS}
        if preset not in by_name:
            raise LandmarkError("landmarks.preset", f"unknown preset {preset!r}; valid: auto, {', '.join(PRESET_NAMES)}")
        candidates = [by_name[preset]]
    look.ambiguous = {}  # a signature name that several points answer only rules its preset out

    user: dict[str, tuple[str, ...]] = {}
    for key, expr in mapping.items():
        hit = look.find(expr)
        if look.ambiguous:
            raise _apart(capture, look.ambiguous, f"landmarks.mapping {key}")
        if hit is None:
            raise LandmarkError(
                capture.source.file, f"landmarks.mapping {key}={expr!r}: no such point; the file has {_names(capture)}"
            )
        user[key] = hit

    # Score by complete arms (the user's mapping included), then by what the preset itself found,
    # so that a mapping alone is reported as "config" rather than as whichever preset came first.
    # Only the hand path's landmarks count (CORE_LANDMARKS): the radial cues, head and pelvis points a preset
    # also names must not change which preset a capture resolves to.
    best: tuple[tuple[int, int], str, dict[str, tuple[str, ...]]] = ((len(_complete_sides(user)), 0), "config", user)
    ambiguous: dict[str, dict[str, list[str]]] = {}  # preset -> the names it asked for that several points answer
    for p in candidates:
        look.ambiguous = {}
        own = _resolve_preset(p, look, capture)
        ambiguous[p.name] = look.ambiguous
        if not own:
            continue
        pts = {**own, **user}
        score = (len(_complete_sides(pts)), sum(k in CORE_LANDMARKS for k in own))
        if score > best[0]:
            best = (score, p.name, pts)
    _, name, pts = best
    sides = _complete_sides(pts)
    # The chosen preset's preference order must not have skipped a name only because two subjects answer it.
    if ambiguous.get(name):
        raise _apart(capture, ambiguous[name], f"preset {name}")
    if sides:
        _check_doubled(capture, pts, sides)
    if not sides:
        hands = _hand_only(capture) if not user else None
        if hands is not None:
            return hands
        if require and any(ambiguous.values()):
            preset_name, found = next((k, v) for k, v in ambiguous.items() if v)
            raise _apart(capture, found, f"preset {preset_name}")
        if require:
            raise LandmarkError(
                capture.source.file,
                "no arm landmarks (shoulder, elbow, wrist) matched any preset or landmarks.mapping; "
                f"the file has {_names(capture)}",
            )
        return None
    return LandmarkMap(preset=name, points=pts, sides=sides)


def _apart(capture: Capture, ambiguous: Mapping[str, list[str]], what: str) -> SubjectError:
    """The one-line error of names that several points answer: the file's subjects cannot be told apart."""
    name, same = next(iter(ambiguous.items()))
    return SubjectError(capture.source.file, f"cannot tell its subjects apart: {what} asks for {name!r}, which could be "
                        f"{' or '.join(same[:4])}{' ...' if len(same) > 4 else ''}; set landmarks.subject or name the "
                        "points in landmarks.mapping")


_COPY = re.compile(r"^(.*)_(\d+)$")


def _check_doubled(capture: Capture, points: Mapping[str, tuple[str, ...]], sides: Sequence[str]) -> None:
    """SubjectError where every shoulder, elbow and wrist point of an arm appears twice under one name: two
    bodies without subject prefixes (the reader renamed the second copies ``<name>_2``, see
    :func:`pipeline.canonical.unique_names`). A single doubled label is a labelling slip the reader reports."""
    copied = {m.group(1) for n in capture.point_names if (m := _COPY.match(n)) and int(m.group(2)) >= 2}
    for side in sides:
        arm = [p for part in REQUIRED_ARM for p in points[f"{side}_{part}"]]
        if all(p in copied for p in arm):
            raise SubjectError(capture.source.file, f"cannot tell its subjects apart: the {side} arm's points "
                               f"({', '.join(arm)}) each appear twice under one name, with no subject prefix")


# ---------------------------------------------------------------------------------------------
# Finger chains
# ---------------------------------------------------------------------------------------------

#: Per naming convention, the templates of a finger's chain (:data:`pipeline.canonical.FINGER_POINTS`:
#: base joint, two joints, tip), ``{L}`` / ``{Left}`` / ``{l}`` the side's words (:data:`_SIDE_WORDS`) and
#: ``{F}`` the convention's finger word; tried in order, a chain needs its base and one more point.
FINGER_CONVENTIONS: tuple[tuple[str, dict[str, str], tuple[str, ...], str], ...] = (
    # Mixamo, Xsens MVN, Perception Neuron, Rokoko (BVH joints; the tip an End Site or a 4th joint)
    ("bvh_long", {"thumb": "Thumb", "index": "Index", "middle": "Middle", "ring": "Ring", "little": "Pinky"},
     ("{Left}Hand{F}1", "{Left}Hand{F}2", "{Left}Hand{F}3", "{Left}Hand{F}4|{Left}Hand{F}3_End"), "{Left}Hand"),
    # Leap Motion (jestRecord): rIndex1-3, rMid, rPinky; rHand at the wrist
    ("leap", {"thumb": "Thumb", "index": "Index", "middle": "Mid", "ring": "Ring", "little": "Pinky"},
     ("{l}{F}1", "{l}{F}2", "{l}{F}3", "{l}{F}3_End"), "{l}Hand"),
    # ART-Human C3D: a point per joint, RIFI/RIFM/RIFO/RIFT (inner, middle, outer, tip); thumb RTIN/RTMI/RTOU/RTTI
    ("art_human", {"thumb": "T", "index": "IF", "middle": "MF", "ring": "RF", "little": "P"},
     ("{L}{F}I|{L}{F}IN", "{L}{F}M|{L}{F}MI", "{L}{F}O|{L}{F}OU", "{L}{F}T|{L}{F}TI"), "{L}LAR"),
    # A marker glove (the DFKI glove of Qualisys recordings): no joint centres, a marker over the proximal
    # phalanx and one on the tip per finger (``index_middle``, ``index_tip``), the hand frame from the arm's
    # landmarks (its wrist, hand and radial/ulnar pair).
    (GLOVE, {"thumb": "thumb", "index": "index", "middle": "middle", "ring": "ring", "little": "little"},
     ("", "{left}_{F}_middle|{F}_middle", "", "{left}_{F}_tip|{F}_tip"), ""),
)
"""The last template names the convention's wrist point (the hand frame's origin); an empty template, a
point the convention does not have. A glove's chain (:data:`pipeline.canonical.GLOVE`) needs both its markers, another one
its base and one more point."""


def finger_chains(point_names: Sequence[str], side: str, *, unsided: bool = False
                  ) -> tuple[str, dict[str, tuple[str | None, ...]], str | None]:
    """The capture points of each finger's chain on ``side``: ``(convention, {finger: four names or None},
    wrist point or None)``, the first convention (:data:`FINGER_CONVENTIONS`) that names at least one
    finger's chain; ``("", {}, None)`` where none does. Names match as landmarks do (exactly, then without a
    subject prefix, case-insensitively); a name without a side word (a glove's ``index_tip``) only where
    ``unsided`` (the capture's only arm is ``side``)."""
    from pipeline.canonical import FINGERS

    look = _Lookup(point_names)
    words, other = _SIDE_WORDS[side], _SIDE_WORDS["left" if side == "right" else "right"]
    for name, fingers, templates, wrist in FINGER_CONVENTIONS:
        found: dict[str, tuple[str | None, ...]] = {}
        for finger in FINGERS:
            chain = []
            for template in templates:
                hit = None
                for alt in template.split("|") if template else ():
                    here = alt.format(**words, F=fingers[finger])
                    if not unsided and here == alt.format(**other, F=fingers[finger]):
                        continue
                    hit = look.find(here)
                    if hit:
                        break
                chain.append(hit[0] if hit else None)
            need = [c for c, t in zip(chain, templates, strict=True) if t]
            if (all(c is not None for c in need) if not templates[0]
                    else chain[0] is not None and any(c is not None for c in chain[1:])):
                found[finger] = tuple(chain)
        if found:
            w = look.find(wrist.format(**words)) if wrist else None
            return name, found, (w[0] if w else None)
    return "", {}, None


def finger_points(capture: Capture, side: str, arms: Sequence[str] = ()) -> FingerPoints | None:
    """``side``'s finger chains in ``capture`` (:func:`finger_chains`; names without a side word where
    ``arms``, the capture's arms, are ``side`` alone): ``(source, names, points, wrist)``, points ``(T, 5, 4,
    3)`` m (fingers in :data:`pipeline.canonical.FINGERS` order, NaN where a point is missing or not seen),
    wrist ``(T, 3)`` m (NaN likewise), source ``"joints"`` for a skeleton's joints, ``GLOVE`` for a
    marker glove's markers, else ``"points"``; None without any chain."""
    from pipeline.canonical import FINGERS

    convention, names, wrist = finger_chains(capture.point_names, side, unsided=tuple(arms) == (side,))
    if not names:
        return None

    def path(name: str | None) -> np.ndarray:
        if name is None:
            return np.full((capture.n_frames, 3), np.nan)
        j = capture.index(name)
        return np.where(capture.valid[:, j, None], capture.points[:, j], np.nan)

    out = np.stack([np.stack([path(n) for n in names.get(f, (None,) * 4)], axis=1) for f in FINGERS], axis=1)
    source = GLOVE if convention == GLOVE else "joints" if capture.skeleton is not None else "points"
    return source, names, out, path(wrist)


def _hand_only(capture: Capture) -> LandmarkMap | None:
    """A capture of hands alone (no shoulder, elbow and wrist landmarks, a hand's finger chains and wrist
    point: a Leap Motion recording): the hands' wrist and hand (the middle finger's base) landmarks."""
    points: dict[str, tuple[str, ...]] = {}
    sides = []
    for side in SIDES:
        _, names, wrist = finger_chains(capture.point_names, side)
        if wrist is not None and "middle" in names:
            points[f"{side}_wrist"] = (wrist,)
            points[f"{side}_hand"] = (names["middle"][0],)
            sides.append(side)
    return LandmarkMap(preset="hand_only", points=points, sides=(), hand_only=tuple(sides)) if sides else None


def _names(capture: Capture, limit: int = 60) -> str:
    names = list(capture.point_names)
    shown = ", ".join(names[:limit])
    return f"{len(names)} points: {shown}" + (", ..." if len(names) > limit else "")


# ---------------------------------------------------------------------------------------------
# Subjects: several performers in one file
# ---------------------------------------------------------------------------------------------


def subject_of(name: str) -> str:
    """The subject a point belongs to, "" for none: the prefix before ``:`` (Vicon's ``Derrick:RSHO``, also
    in an MCAP topic ``/mocap/Derrick:RSHO/pose``), else the path segment above the point's own (a ROS
    frame or topic ``vicon/Derrick/RSHO``; message-kind segments such as ``pose`` do not count)."""
    segments = [s for s in name.strip().split("/") if s and s.lower() not in _GENERIC_SEGMENTS]
    last = segments[-1] if segments else name.strip()
    if ":" in last:
        return last.rsplit(":", 1)[0].strip()
    return segments[-2].strip() if len(segments) > 1 else ""


@dataclass(frozen=True)
class Subjects:
    """A capture's subjects, told by its point names (:func:`subject_of`).

    Attributes:
        file: the capture's file name, for errors.
        owners: per point, its subject ("" for a point without a prefix).
        names: the subjects, in the order of their first points.
        performers: the subjects whose own points make an arm (shoulder, elbow and wrist) under
            ``landmarks.preset``, or hands alone (:func:`resolve`'s ``hand_only``). Where there are two or more, each is its own capture; the other points
            (a prop's, such as a box or a tool, and those without a prefix) belong to no performer and go
            with each. A skeletal capture (BVH) is one body whatever its joints' prefixes: it names no subjects.
    """

    file: str
    owners: tuple[str, ...]
    names: tuple[str, ...]
    performers: tuple[str, ...]

    @property
    def several(self) -> bool:
        """Whether the file holds two or more performers (each then its own capture, ``<stem>@<subject>``)."""
        return len(self.performers) > 1

    def wanted(self, subject: str | None) -> tuple[str | None, ...]:
        """The subjects the file gives captures of: ``subject`` alone where one is asked for (SubjectError
        where the file lacks it), else each performer where there are several, else ``(None,)``: the file's
        own capture."""
        if subject is not None:
            if subject not in self.names:
                has = f"its subjects are {listing(list(self.names))}" if self.names else "it names no subjects"
                raise SubjectError(self.file, f"no subject {subject!r} (landmarks.subject); {has}")
            return (subject,)
        return self.performers if self.several else (None,)


def subjects(capture: Capture, cfg: LandmarksConfig) -> Subjects:
    """The capture's subjects and which of them are performers (see :class:`Subjects`).

    SubjectError where they cannot be told apart: points without a prefix that make an arm of their own
    beside a prefixed performer; and, from :func:`resolve` on each subject's points, a name two points
    answer or an arm whose every point appears twice under one name.
    """
    if capture.skeleton is not None:  # one body, whatever its joints' prefixes (``mixamorig:Hips``)
        return Subjects(capture.source.file, ("",) * capture.n_points, (), ())
    owners = tuple(subject_of(n) for n in capture.point_names)
    names = tuple(dict.fromkeys(o for o in owners if o))
    if not names:
        return Subjects(capture.source.file, owners, names, ())
    performers = []
    for s in (*names, "") if "" in owners else names:
        part = _cut(capture, [i for i, o in enumerate(owners) if o == s])
        lm = resolve(part, cfg.preset, None, require=False)
        if lm is None:
            continue
        if s:
            performers.append(s)
        elif performers:
            arm = [p for side in lm.sides for a in REQUIRED_ARM for p in lm.points[f"{side}_{a}"]] or sorted(
                {p for pts in lm.points.values() for p in pts})
            raise SubjectError(capture.source.file, f"cannot tell its subjects apart: points without a subject prefix "
                               f"({listing(arm)}) make a body of their own beside {listing(performers)}")
    return Subjects(capture.source.file, owners, names, tuple(performers))


def pick(capture: Capture, found: Subjects, subject: str | None) -> Capture:
    """The capture of one subject (None: the file's own capture, SubjectError where it holds several
    performers): its own points and those of no performer, in the file's order and under the file's names
    (prefixes kept), with ``source.subject`` set; named ``<name>@<subject>`` where the file holds several
    performers. A file with one performer gives all its points, as its own capture does."""
    if subject is None:
        if found.several:
            raise SubjectError(found.file, f"holds {len(found.performers)} subjects ({listing(list(found.performers))}); "
                               "each is its own capture in dsmc run and dsmc ingest, or set landmarks.subject")
        return capture
    found.wanted(subject)
    keep = [i for i, o in enumerate(found.owners) if o == subject or o not in found.performers]
    name = f"{capture.name}@{subject}" if found.several else capture.name
    return _cut(capture, keep, name=name, source=dataclasses.replace(capture.source, subject=subject))


def _cut(capture: Capture, keep: Sequence[int], name: str | None = None, source=None) -> Capture:
    """``capture`` with only the points ``keep`` (indices, in order); a skeletal one keeps every point."""
    idx = np.asarray(keep, dtype=np.int64)
    whole = capture.skeleton is not None or np.array_equal(idx, np.arange(capture.n_points))
    return Capture(
        name=capture.name if name is None else name,
        point_names=capture.point_names if whole else tuple(capture.point_names[i] for i in idx),
        points=capture.points if whole else capture.points[:, idx],
        valid=capture.valid if whole else capture.valid[:, idx],
        time=capture.time, rate_hz=capture.rate_hz, source=capture.source if source is None else source,
        skeleton=capture.skeleton, warnings=capture.warnings,
    )


# ---------------------------------------------------------------------------------------------
# The table: every landmark's path, once per capture
# ---------------------------------------------------------------------------------------------


FIGURE_BONES = (
    ("left_shoulder", "right_shoulder"), ("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"),
    ("left_wrist", "left_hand"), ("right_shoulder", "right_elbow"), ("right_elbow", "right_wrist"),
    ("right_wrist", "right_hand"), ("sternum", "spine"), ("spine", "pelvis"),
    ("left_wrist", "left_thumb"), ("right_wrist", "right_thumb"), ("left_radial", "left_ulnar"),
    ("right_radial", "right_ulnar"), ("spine", "neck"), ("neck", "head"), ("head_left", "head_right"),
    ("head_back", "head_front"), ("pelvis_left", "pelvis_right"), ("clav", "strn"), ("c7", "t10"),
)
"""The stick figure's bones between landmarks, for drawing the capture beside the simulation."""


def figure(capture: Capture, lm: LandmarkTable) -> CaptureFigure:
    """The capture as drawn beside the simulation: every point, the landmarks' stick figure and, for a
    skeletal capture, its whole skeleton (each joint to its parent, each ``<joint>_End`` to its joint)."""
    names = lm.names
    bones = tuple((names.index(a), names.index(b)) for a, b in FIGURE_BONES if a in names and b in names)
    point_bones: list[tuple[int, int]] = []
    sk = capture.skeleton
    if sk is not None:
        point_bones = [(j, int(p)) for j, p in enumerate(sk.parents.tolist()) if p >= 0]
        joint = {n: j for j, n in enumerate(sk.joint_names)}
        for i, n in enumerate(capture.point_names[len(sk.joint_names):], start=len(sk.joint_names)):
            if n.endswith("_End") and n[: -len("_End")] in joint:
                point_bones.append((i, joint[n[: -len("_End")]]))
    return CaptureFigure(capture.time, capture.points, lm.positions, capture.point_names, names, bones,
                         capture.rate_hz, tuple(point_bones))


def table(capture: Capture, lm: LandmarkMap, cfg: LandmarksConfig) -> LandmarkTable:
    """The capture's landmarks on its clock, each the mean of its points (valid where all of them are).

    Before that, one-frame spikes of the landmark points (a sample that leaves both its neighbours
    faster than ``cfg.spike_speed_mps`` while they stay close: a teleporting marker) become gaps, counted,
    with a warning; a landmark point that stays exactly still for longer than ``cfg.freeze_s`` while other
    points move is reported (a warning; its data are kept). Retargeting, the metrics and the video's
    capture figure all read this one table.
    """
    warnings: list[str] = []
    valid, spikes = _despike(capture, lm, cfg.spike_speed_mps, warnings)
    points = capture.points if valid is capture.valid else np.where(valid[..., None], capture.points, np.nan)
    frozen = _frozen(capture, points, valid, lm, cfg.freeze_s, warnings)
    names = [n for n in LANDMARKS if n in lm.points]
    pos = np.full((capture.n_frames, len(names), 3), np.nan)
    ok = np.zeros((capture.n_frames, len(names)), dtype=bool)
    for j, name in enumerate(names):
        idx = [capture.index(p) for p in lm.points[name]]
        v = valid[:, idx].all(axis=1)
        if v.any():
            pos[v, j] = points[v][:, idx, :].mean(axis=1)
        ok[:, j] = v
    return LandmarkTable(lm.preset, dict(lm.points), lm.sides, capture.time, tuple(names), pos, ok, spikes, frozen,
                         tuple(warnings), lm.hand_only)


def _landmark_columns(capture: Capture, lm: LandmarkMap) -> list[int]:
    names = sorted({n for names in lm.points.values() for n in names})
    return [capture.index(n) for n in names]


def _despike(capture: Capture, lm: LandmarkMap, speed: float, warnings: list[str]) -> tuple[np.ndarray, dict[str, int]]:
    """The capture's ``(T, P)`` validity with the one-frame spikes of its landmark points made gaps (the
    capture's own array where there is none), and their count per point.

    Sample ``i`` of a point is a spike where it and both neighbours are seen, it is reached from
    ``i - 1`` and left to ``i + 1`` faster than ``speed`` (m/s), and the neighbours are closer to each
    other than half the way out and back (a jump and return, not a fast straight movement). The first
    (last) sample is a spike where it leaves its neighbour faster than ``speed`` and the next step is
    slower than it.
    """
    cols = _landmark_columns(capture, lm)
    n = capture.n_frames
    if n < 3 or not cols:
        return capture.valid, {}
    P = capture.points[:, cols]  # (T, k, 3)
    V = capture.valid[:, cols]
    t = capture.time
    with np.errstate(invalid="ignore"):
        step = np.linalg.norm(np.diff(P, axis=0), axis=2)  # (T-1, k): frame i -> i+1
        fast = (step / np.diff(t)[:, None] > speed) & V[1:] & V[:-1]  # NaN compares False
        d_nb = np.linalg.norm(P[2:] - P[:-2], axis=2)
        spike = np.zeros((n, len(cols)), dtype=bool)
        spike[1:-1] = fast[:-1] & fast[1:] & V[2:] & V[:-2] & (d_nb < 0.5 * (step[:-1] + step[1:]))
        slow = ~fast & V[1:] & V[:-1]
        spike[0] = fast[0] & slow[1]
        spike[-1] = fast[-1] & slow[-2]
    counts = spike.sum(axis=0)
    if not counts.any():
        return capture.valid, {}
    valid = capture.valid.copy()
    valid[:, cols] &= ~spike
    found = {capture.point_names[c]: int(k) for c, k in zip(cols, counts, strict=True) if k}
    listed = ", ".join(f"{name} {k}" for name, k in sorted(found.items(), key=lambda kv: -kv[1])[:8])
    more = f" and {len(found) - 8} more point(s)" if len(found) > 8 else ""
    warnings.append(
        f"{int(counts.sum())} one-frame spike(s) (a sample leaving both neighbours faster than {speed:g} m/s: a "
        f"teleporting marker) made gaps: {listed}{more}"
    )
    return valid, found


_STILL_M = 1e-9  # m: "exactly still", allowing for the rounding of a unit conversion
_MOVING_M = 0.01  # m: another point that spans more than this meanwhile is moving


def _frozen(capture: Capture, points: np.ndarray, valid: np.ndarray, lm: LandmarkMap, freeze_s: float,
            warnings: list[str]) -> dict[str, float]:
    """Landmark points that stay exactly still for longer than ``freeze_s`` while another landmark
    point moves (more than 1 cm) meanwhile: point name -> seconds of its longest such stretch.
    ``points`` ``(T, P, 3)`` m and ``valid`` ``(T, P)``: the capture's, spikes made gaps."""
    cols = _landmark_columns(capture, lm)
    if capture.n_frames < 2 or len(cols) < 2:
        return {}
    P = points[:, cols]
    V = valid[:, cols]
    t = capture.time
    with np.errstate(invalid="ignore"):
        still = (np.abs(np.diff(P, axis=0)).max(axis=2) <= _STILL_M) & V[1:] & V[:-1]  # (T-1, k)
    found: dict[str, tuple[float, int, int]] = {}
    for j in np.flatnonzero(still.any(axis=0)):
        s = np.concatenate(([False], still[:, j], [False]))
        edges = np.flatnonzero(np.diff(s.astype(np.int8)))
        for a, b in zip(edges[::2], edges[1::2], strict=True):  # steps a..b-1: frames a..b
            dur = float(t[b] - t[a])
            if dur <= freeze_s or (capture.point_names[cols[j]] in found and found[capture.point_names[cols[j]]][0] >= dur):
                continue
            others = np.delete(P[a : b + 1], j, axis=1)
            with np.errstate(invalid="ignore"), _pywarnings.catch_warnings():
                _pywarnings.simplefilter("ignore", RuntimeWarning)  # an unseen point spans nothing
                span = np.nanmax(others, axis=0) - np.nanmin(others, axis=0)
            if np.nanmax(np.nan_to_num(span, nan=0.0)) > _MOVING_M:
                found[capture.point_names[cols[j]]] = (dur, int(a), int(b))
    if found:
        listed = ", ".join(f"{name} {d:.2f} s (frames {a}-{b})" for name, (d, a, b) in
                           sorted(found.items(), key=lambda kv: -kv[1][0])[:8])
        more = f" and {len(found) - 8} more" if len(found) > 8 else ""
        warnings.append(
            f"{len(found)} landmark point(s) stay exactly still for more than {freeze_s:g} s while others move "
            f"(frozen markers? their data are kept): {listed}{more}"
        )
    return {name: d for name, (d, _, _) in found.items()}


