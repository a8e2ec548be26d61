"""Landmark presets: which capture points are each side's shoulder, elbow, wrist and hand, and the torso's.

A landmark is found by an *expression*: a point name, or ``A+B`` for the mean of several points (a
wrist between its radial and ulnar markers). Names match exactly first, then without a subject
prefix (``Derrick:RWRA`` answers ``RWRA``) and case-insensitively. Each preset lists, per landmark,
alternatives tried in order; templates use ``{L}`` (L/R), ``{Left}`` (Left/Right), ``{l}`` (l/r),
``{left}`` (left/right) and ``{_L}`` (_L/_R) so one line serves both sides.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import ConfigError, LandmarkError
from pipeline.types import LANDMARKS, SIDES, Capture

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
        arm: arm landmark -> alternative expression templates (both sides).
        torso: torso landmark -> alternative expressions.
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
        },
        torso={"spine": ["Spine1", "Spine"], "pelvis": ["Hips"]},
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
        torso={"spine": ["Chest", "Spine"], "pelvis": ["Hips"]},
    ),
    Preset(
        "bvh_standard",
        "MotionBuilder / Mixamo style BVH: LeftArm / LeftForeArm / LeftHand (any 'prefix:')",
        arm={
            "shoulder": ["{Left}Arm", "{Left}UpArm"],
            "elbow": ["{Left}ForeArm", "{Left}LowArm"],
            "wrist": ["{Left}Hand"],
            "hand": ["{Left}HandMiddle1", "{Left}HandIndex1", "{Left}HandIndex", "{Left}Hand_End"],
        },
        torso={"spine": ["Spine2", "Spine1", "Chest", "Spine"], "pelvis": ["Hips"]},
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
        torso={"spine": ["Chest2", "Chest"], "pelvis": ["Hips"]},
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
        },
        torso={
            "sternum": ["STRN", "CLAV"],
            "spine": ["C7", "T10"],
            "pelvis": ["LASI+RASI+LPSI+RPSI", "LASI+RASI"],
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
        },
        torso={
            "sternum": ["Sternum", "L.Clavicle+R.Clavicle"],
            "spine": ["C7", "Top.Head"],
            "pelvis": ["L.ASIS+R.ASIS+V.Sacral", "L.ASIS+R.ASIS+L.PSIS+R.PSIS", "L.ASIS+R.ASIS"],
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
        },
        torso={"sternum": ["SNJ", "SXS"], "spine": ["CV7", "TV8"], "pelvis": ["L_IAS+R_IAS+L_IPS+R_IPS"]},
    ),
    Preset(
        "xsens",
        "Xsens MVN virtual landmarks: pRightAcromion / pRightArmLatEpicondyle / pRightUlnarStyloid",
        arm={
            "shoulder": ["p{Left}Acromion"],
            "elbow": ["p{Left}ArmLatEpicondyle+p{Left}ArmMedEpicondyle", "p{Left}ArmLatEpicondyle"],
            "wrist": ["p{Left}UlnarStyloid+p{Left}RadialStyloid"],
            "hand": ["p{Left}TopOfHand", "p{Left}BallHand"],
        },
        torso={"sternum": ["pIJ", "pPX"], "spine": ["pC7SpinalProcess"], "pelvis": ["pHipOrigin"]},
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
        torso={"spine": ["UTSP", "NECK"], "pelvis": ["PELV"]},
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
        },
        torso={"sternum": ["STER", "XIPH"], "spine": ["T1", "T10"], "pelvis": ["ASISl+ASISr+PSISl+PSISr"]},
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
    """

    preset: str
    points: Mapping[str, tuple[str, ...]]
    sides: tuple[str, ...]

    def missing(self) -> tuple[str, ...]:
        return tuple(lm for lm in LANDMARKS if lm not in self.points)

    def path(self, capture: Capture, landmark: str) -> tuple[np.ndarray, np.ndarray]:
        """``(T, 3)`` metres (canonical frame) and ``(T,)`` bool validity of one landmark.

        A mean of several points is valid only where all of them are.
        """
        names = self.points[landmark]
        idx = [capture.index(n) for n in names]
        valid = capture.valid[:, idx].all(axis=1)
        pos = np.full((capture.n_frames, 3), np.nan)
        if valid.any():
            pos[valid] = capture.points[valid][:, idx, :].mean(axis=1)
        return pos, valid

    def to_json(self) -> dict:
        return {"preset": self.preset, "sides": list(self.sides), "points": {k: list(v) for k, v in self.points.items()}}


#: Path segments that name a message kind rather than a point (``/mocap/RWRA/pose``).
_GENERIC_SEGMENTS = {"pose", "poses", "point", "position", "transform", "tf", "marker", "markers"}


def _bare(name: str) -> str:
    """A name without subject prefix or topic path, lower case: ``/mocap/Subj:RWRA/pose`` -> ``rwra``."""
    segments = [s for s in name.strip().split("/") if s and s.lower() not in _GENERIC_SEGMENTS]
    last = segments[-1] if segments else name
    return last.rsplit(":", 1)[-1].strip().lower()


class _Lookup:
    """Point-name lookup: exact, then without subject prefix and case-insensitively."""

    def __init__(self, names: Sequence[str]):
        self.exact = set(names)
        self.bare: dict[str, str] = {}
        for n in names:
            self.bare.setdefault(_bare(n), n)

    def find(self, expr: str) -> tuple[str, ...] | None:
        out = []
        for part in expr.split("+"):
            part = part.strip()
            if part in self.exact:
                out.append(part)
            elif _bare(part) in self.bare:
                out.append(self.bare[_bare(part)])
            else:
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

    user: dict[str, tuple[str, ...]] = {}
    for key, expr in mapping.items():
        hit = look.find(expr)
        if hit is None:
            raise LandmarkError(
                capture.source.file, f"landmarks.mapping {key}={expr!r}: no such point; the file has {_names(capture)}"
            )
        user[key] = hit

    # Score by complete arms (the user's mapping included), then by what the preset itself found,
    # so that a mapping alone is reported as "config" rather than as whichever preset came first.
    best: tuple[tuple[int, int], str, dict[str, tuple[str, ...]]] = ((len(_complete_sides(user)), 0), "config", user)
    for p in candidates:
        own = _resolve_preset(p, look, capture)
        if not own:
            continue
        pts = {**own, **user}
        score = (len(_complete_sides(pts)), len(own))
        if score > best[0]:
            best = (score, p.name, pts)
    _, name, pts = best
    sides = _complete_sides(pts)
    if not sides:
        if require:
            raise LandmarkError(
                capture.source.file,
                "no arm landmarks (shoulder, elbow, wrist) matched any preset or landmarks.mapping; "
                f"the file has {_names(capture)}",
            )
        return None
    return LandmarkMap(preset=name, points=pts, sides=sides)


def _names(capture: Capture, limit: int = 60) -> str:
    names = list(capture.point_names)
    shown = ", ".join(names[:limit])
    return f"{len(names)} points: {shown}" + (", ..." if len(names) > limit else "")
