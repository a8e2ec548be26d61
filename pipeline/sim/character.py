"""The DART character: a torso fixed in the world, a head, two arms and two hands, built from YAML."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import dartpy as dart
import numpy as np

from pipeline.config import build_dataclass, read_yaml
from pipeline.errors import ConfigError, SimulationDiverged

BUILTIN_CHARACTERS = "characters"
"""The package-data folder (``pipeline/characters``) holding the built-in characters' ``<name>.yaml``."""

GRAVITY = np.array([0.0, 0.0, -9.81])
"""World gravity, m/s^2 (Z up: the pipeline's canonical frame, see pipeline/types.py)."""

# ---------------------------------------------------------------------------------------------
# Anthropometry
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Segment:
    """One row of de Leva's Table 4, at that table's reference stature.

    Attributes:
        length: metres between the two endpoints at the reference stature.
        mass: fraction of body mass.
        com: centre of mass from the first endpoint, fraction of ``length``.
        r_sag, r_trans, r_long: radii of gyration about the sagittal (antero-posterior), transverse
            (medio-lateral) and longitudinal axes through the CM, fractions of ``length``.
    """

    length: float
    mass: float
    com: float
    r_sag: float
    r_trans: float
    r_long: float


# de Leva P. (1996) Adjustments to Zatsiorsky-Seluyanov's segment inertia parameters.
# J. Biomech. 29(9):1223-1230, Table 4 (segment lengths in mm there; metres here). Endpoints:
#   head      VERT-CERV (vertex to 7th cervical vertebra), CM from VERT   (table 4, lower half)
#   trunk     MIDS-MIDH (mid shoulder joint centres to mid hip joint centres), CM from MIDS
#   upper_arm SJC-EJC, forearm EJC-WJC, hand WJC-MET3 (3rd metacarpal head), CM from the first
#   hand_length: WJC-DA3 (tip of the middle finger), used only to size the fingers
#   trunk_cerv:  CERV-MIDH length, used only to place MIDH below CERV (the vertical layout)
DE_LEVA: dict[str, dict[str, Any]] = {
    "male": {
        "stature": 1.741,
        "mass": 73.0,
        "head": Segment(0.2429, 0.0694, 0.5002, 0.303, 0.315, 0.261),
        "trunk": Segment(0.5155, 0.4346, 0.4310, 0.384, 0.358, 0.197),
        "upper_arm": Segment(0.2817, 0.0271, 0.5772, 0.285, 0.269, 0.158),
        "forearm": Segment(0.2689, 0.0162, 0.4574, 0.276, 0.265, 0.121),
        "hand": Segment(0.0862, 0.0061, 0.7900, 0.628, 0.513, 0.401),
        "hand_length": 0.1879,
        "trunk_cerv": 0.6033,
    },
    "female": {
        "stature": 1.735,
        "mass": 61.9,
        "head": Segment(0.2437, 0.0668, 0.4841, 0.271, 0.295, 0.261),
        "trunk": Segment(0.4979, 0.4257, 0.3782, 0.379, 0.361, 0.182),
        "upper_arm": Segment(0.2751, 0.0255, 0.5754, 0.278, 0.260, 0.148),
        "forearm": Segment(0.2643, 0.0138, 0.4559, 0.261, 0.257, 0.094),
        "hand": Segment(0.0780, 0.0056, 0.7474, 0.531, 0.454, 0.335),
        "hand_length": 0.1701,
        "trunk_cerv": 0.6148,
    },
}

# Fingers: Buchholz B, Armstrong TJ, Goldstein SA (1992) Anthropometric data for describing the
# kinematics of the human hand. Ergonomics 35(3):261-273: kinematic segment lengths as fractions
# of hand length (wrist crease to the tip of the middle finger; we use de Leva's WJC-DA3).
# Thumb: metacarpal, proximal, distal; fingers: proximal, middle, distal phalanx.
FINGER_LENGTHS: dict[str, tuple[float, float, float]] = {
    "thumb": (0.251, 0.196, 0.158),
    "index": (0.265, 0.143, 0.097),
    "middle": (0.277, 0.170, 0.108),
    "ring": (0.259, 0.165, 0.107),
    "little": (0.206, 0.117, 0.093),
}
#: Metacarpal lengths of the four fingers (Buchholz et al. 1992), fractions of hand length: the
#: MCP joints sit this much proximal of the 3rd MCP (de Leva's MET3) relative to the middle finger.
METACARPAL_LENGTHS = {"index": 0.374, "middle": 0.373, "ring": 0.336, "little": 0.295}
#: MCP joint positions across the palm (radial +), fractions of hand breadth, from the 3rd metacarpal axis.
MCP_ACROSS = {"index": 0.26, "middle": 0.0, "ring": -0.22, "little": -0.42}
#: Hand (metacarpal) breadth as a fraction of hand length (adult mean ratio, ANSUR II: ~90/194 mm).
HAND_BREADTH = 0.46
#: Phalanx radius = this x hand length x finger factor x segment factor (a 19 mm proximal index phalanx).
FINGER_RADIUS = 0.047
FINGER_FACTOR = {"thumb": 1.15, "index": 1.0, "middle": 1.0, "ring": 0.95, "little": 0.85}
SEGMENT_FACTOR = (1.0, 0.9, 0.8)
#: Soft-tissue density, kg/m^3 (Dempster 1955 gives 1.05-1.16 for limb segments): finger masses are
#: solid cylinders of this density; the palm takes the rest of de Leva's hand mass.
TISSUE_DENSITY = 1100.0
#: Thumb direction in the palm plane, degrees radial of the hand's long axis, with the thumb straight.
THUMB_SPREAD_DEG = 40.0

FINGERS = ("thumb", "index", "middle", "ring", "little")
SIDES = ("left", "right")

# Arm DoFs (the built-in layouts): joint name, DART joint type, DoF names (without the side prefix).
ARM_LAYOUTS: dict[str, tuple[tuple[str, str, tuple[str, ...]], ...]] = {
    "7dof": (
        ("shoulder", "EulerJoint", ("shoulder_elevation", "shoulder_plane", "shoulder_rotation")),
        ("elbow", "RevoluteJoint", ("elbow_flexion",)),
        ("forearm", "RevoluteJoint", ("forearm_pronation",)),
        ("wrist", "UniversalJoint", ("wrist_flexion", "wrist_deviation")),
    ),
    "6dof": (
        ("shoulder", "EulerJoint", ("shoulder_elevation", "shoulder_plane", "shoulder_rotation")),
        ("elbow", "RevoluteJoint", ("elbow_flexion",)),
        ("wrist", "UniversalJoint", ("wrist_flexion", "wrist_deviation")),
    ),
}

# Human ranges of motion (degrees; signs as in the module's axis conventions, see _arm_frames):
# shoulder_elevation: in the scapular plane (45 deg anterior of the frontal plane), + raises the arm;
# shoulder_plane: out of that plane, + towards anterior-medial (horizontal flexion); the Euler
#   sequence locks at +-90 here, i.e. with the humerus horizontal at 45 deg medial of forward or
#   45 deg behind lateral: the two ends of the human horizontal range, kept outside the limits;
# shoulder_rotation: about the humerus, + internal; elbow_flexion: 0 = straight;
# forearm_pronation: 0 = thumb forward (palm medial), + pronation; wrist_flexion: + towards the
# palm; wrist_deviation: + radial. Sources: AAOS/Kapandji-style norms (flexion 180, extension 60,
# rotation 70-90, elbow 145, pronation/supination 80-85, wrist 80/70, deviation 20/30).
ARM_LIMITS_DEG: dict[str, tuple[float, float]] = {
    "shoulder_elevation": (-40.0, 170.0),
    "shoulder_plane": (-70.0, 80.0),
    "shoulder_rotation": (-90.0, 80.0),
    "elbow_flexion": (0.0, 145.0),
    "forearm_pronation": (-85.0, 80.0),
    "wrist_flexion": (-70.0, 80.0),
    "wrist_deviation": (-30.0, 20.0),
}
ARM_NEUTRAL_DEG: dict[str, float] = {
    "shoulder_elevation": 10.0,
    "shoulder_plane": 0.0,
    "shoulder_rotation": 0.0,
    "elbow_flexion": 20.0,
    "forearm_pronation": 0.0,
    "wrist_flexion": 0.0,
    "wrist_deviation": 0.0,
}
ARM_TORQUE_LIMITS: dict[str, float] = {"shoulder": 80.0, "elbow": 50.0, "forearm": 10.0, "wrist": 10.0}
"""N·m per DoF of each joint (dsmc.md §2.3: human-like limits)."""

# Finger DoFs: the thumb has CMC (2: flexion across the palm, palmar abduction), MCP, IP; the other
# four MCP (2: flexion, abduction away from the middle finger; the middle finger's + is radial),
# PIP, DIP. Keys as in the YAML; full names are <side>_<finger>_<key without "thumb_">.
THUMB_DOFS = ("thumb_cmc_flexion", "thumb_cmc_abduction", "thumb_mcp", "thumb_ip")
FINGER_DOFS = ("mcp_flexion", "mcp_abduction", "pip", "dip")
FINGER_LIMITS_DEG: dict[str, tuple[float, float]] = {
    "thumb_cmc_flexion": (-20.0, 50.0),
    "thumb_cmc_abduction": (0.0, 60.0),
    "thumb_mcp": (-10.0, 60.0),
    "thumb_ip": (-15.0, 80.0),
    "mcp_flexion": (-20.0, 90.0),
    "mcp_abduction": (-20.0, 20.0),
    "pip": (0.0, 110.0),
    "dip": (-10.0, 80.0),
}
FINGER_NEUTRAL_DEG: dict[str, float] = {
    "thumb_cmc_flexion": 10.0,
    "thumb_cmc_abduction": 30.0,
    "thumb_mcp": 10.0,
    "thumb_ip": 10.0,
    "mcp_flexion": 20.0,
    "mcp_abduction": 0.0,
    "pip": 30.0,
    "dip": 15.0,
}

# ---------------------------------------------------------------------------------------------
# The YAML schema
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmSpec:
    """The built-in arms: DoF layout, end point, joint limits, neutral posture, torque limits."""

    layout: Literal["7dof", "6dof"] = "7dof"
    """7dof: shoulder 3, elbow 1, forearm pronation 1, wrist 2; 6dof: shoulder 3, elbow 1, wrist 2 (the paper's)."""
    end_point: Literal["met3", "palm"] = "met3"
    """met3: head of the 3rd metacarpal (de Leva's hand endpoint); palm: midway between wrist and met3."""
    shoulder_width: float = 0.20
    """Distance between the shoulder joint centres, fraction of height (GH centres ~ biacromial breadth - 5 cm)."""
    damping: float = 0.0
    """Viscous damping on every arm DoF, N·m·s/rad (0: the controller supplies all of it)."""
    limits_deg: Mapping[str, tuple[float, ...]] = field(default_factory=lambda: dict(ARM_LIMITS_DEG))
    """Per DoF [lower, upper], degrees; keys the layout's DoF names; unlisted DoFs keep the built-in range."""
    neutral_deg: Mapping[str, float] = field(default_factory=lambda: dict(ARM_NEUTRAL_DEG))
    """Per DoF neutral (initial) angle, degrees."""
    torque_limits: Mapping[str, float] = field(default_factory=lambda: dict(ARM_TORQUE_LIMITS))
    """Per joint (shoulder, elbow, forearm, wrist) torque limit of each of its DoFs, N·m."""


@dataclass(frozen=True)
class HandSpec:
    """The built-in hands: five fingers of 4 DoF each, held at a neutral posture by joint springs."""

    fingers: bool = True
    """Build the fingers (False: a rigid hand, 0 finger DoFs)."""
    stiffness: float = 1.0
    """Joint spring on every finger DoF, N·m/rad, towards its neutral angle (DART integrates it implicitly)."""
    damping: float = 0.05
    """Joint damping on every finger DoF, N·m·s/rad (implicit too, so large values are stable)."""
    limits_deg: Mapping[str, tuple[float, ...]] = field(default_factory=lambda: dict(FINGER_LIMITS_DEG))
    """Per finger DoF [lower, upper], degrees; thumb_* keys for the thumb, the others for all four fingers."""
    neutral_deg: Mapping[str, float] = field(default_factory=lambda: dict(FINGER_NEUTRAL_DEG))
    """Per finger DoF neutral angle (the springs' rest position), degrees."""


@dataclass(frozen=True)
class RootHoldSpec:
    """Springs on the six DoFs of a free root (root: free) that hold the torso at its pose."""

    linear_stiffness: float = 1.0e6
    """N/m on each translation DoF: ~0.5 mm sag under the character's weight."""
    linear_damping: float = 1.5e4
    """N·s/m on each translation DoF (about critical for ~45 kg)."""
    angular_stiffness: float = 1.0e5
    """N·m/rad on each rotation DoF (rotation-vector coordinates)."""
    angular_damping: float = 1.5e3
    """N·m·s/rad on each rotation DoF."""


@dataclass(frozen=True)
class ModelArmSpec:
    """One arm of a bring-your-own model: which bodies and joints form it."""

    shoulder: str = ""
    """Body the arm hangs from: the parent body of its first joint (a torso or base link)."""
    joints: tuple[str, ...] = ()
    """Joint names along the chain, shoulder first; every DoF of each becomes an arm DoF."""
    end_effector: str = ""
    """Body that carries the end point."""
    end_offset: tuple[float, ...] = (0.0, 0.0, 0.0)
    """End point in the end-effector body's frame, metres."""
    limits_deg: tuple[tuple[float, ...], ...] | None = None
    """Per arm DoF [lower, upper], degrees; null: the model's limits (unlimited DoFs get [-180, 180])."""
    neutral_deg: tuple[float, ...] | None = None
    """Per arm DoF neutral angle, degrees; null: 0 clipped into the limits."""
    torque_limits: tuple[float, ...] | float | None = None
    """N·m per arm DoF (a list, or one value for all); null: the model's effort limits (else unlimited)."""


@dataclass(frozen=True)
class CharacterSpec:
    """A character file: the built-in character's parameters, or a model file plus its arm chains."""

    description: str = ""
    """Free text."""
    model: str | None = None
    """URDF, SDF, MJCF (.xml) or DART .skel file, relative to this YAML; null: the built-in character."""
    skeleton: str | None = None
    """Model files holding several skeletons: which one (null: the first with DoFs)."""
    height_m: float = 1.75
    """Built-in: stature, m; every length scales with it (de Leva's reference statures)."""
    mass_kg: float | None = 73.0
    """Built-in: body mass, kg; null: height at de Leva's reference BMI (73 kg / 1.741 m^2 male)."""
    sex: Literal["male", "female"] = "male"
    """Built-in: which of de Leva's tables."""
    root: Literal["fixed", "free"] = "fixed"
    """fixed: the torso (model root) welded to the world; free: a FreeJoint held by stiff springs (root_hold)."""
    dt: float = 0.001
    """Physics time step, s (Character.load(dt=...) overrides it)."""
    enforce_limits: bool = True
    """DART enforces the joint limits (constraint solver); the controller should also clamp its targets."""
    self_collision: bool = False
    """Collide the character's own non-adjacent bodies (off: shapes are for drawing and cost nothing)."""
    base_position: tuple[float, ...] = (0.0, 0.0, 0.0)
    """Model files: world position of the model's root, m."""
    base_rpy_deg: tuple[float, ...] = (0.0, 0.0, 0.0)
    """Model files: world orientation of the model's root, roll-pitch-yaw about fixed X, Y, Z, degrees."""
    arm: ArmSpec = field(default_factory=ArmSpec)
    """Built-in: the arms."""
    hand: HandSpec = field(default_factory=HandSpec)
    """Built-in: the hands."""
    root_hold: RootHoldSpec = field(default_factory=RootHoldSpec)
    """root: free: the springs that hold the root."""
    arms: Mapping[str, ModelArmSpec] = field(default_factory=dict)
    """Model files: per side (left, right), the arm's chain."""


_NESTED = {"arm": ArmSpec, "hand": HandSpec, "root_hold": RootHoldSpec}
_BUILTIN_ONLY = ("height_m", "mass_kg", "sex", "arm", "hand")
_MODEL_ONLY = ("skeleton", "base_position", "base_rpy_deg", "arms")


def _builtin_dir() -> Path:
    # Package data, read where the package is installed (a checkout, a wheel, a cluster worker).
    return Path(str(resources.files("pipeline") / BUILTIN_CHARACTERS))


def available_characters() -> tuple[str, ...]:
    """Names of the built-in characters (the package's ``characters/*.yaml`` stems), sorted."""
    d = _builtin_dir()
    return tuple(sorted(p.stem for p in d.glob("*.yaml"))) if d.is_dir() else ()


def resolve_character_path(name_or_path: str | Path) -> Path:
    """A built-in character's name or a path to a character YAML -> the file's path."""
    text = str(name_or_path)
    p = Path(text)
    if p.suffix.lower() in (".yaml", ".yml") or p.parent != Path("."):
        if not p.is_file():
            raise ConfigError(p, "no such character file")
        return p
    cand = _builtin_dir() / f"{text}.yaml"
    if cand.is_file():
        return cand
    if p.is_file():
        return p
    names = ", ".join(available_characters()) or "(none)"
    raise ConfigError(text, f"unknown character; available: {names}")


def _read_yaml(path: Path) -> dict[str, Any]:
    return read_yaml(path, "character", "a character file must be a mapping of keys")


def load_spec(path: str | Path, *, height_m: float | None = None) -> CharacterSpec:
    """Read and validate a character YAML; unknown keys and wrong types are ConfigErrors.

    ``height_m`` (built-in only) replaces the file's stature; the mass then scales with height^2
    (the file's BMI is kept), since a subject's mass is rarely known where only the height is.
    """
    path = Path(path)
    data = _read_yaml(path)
    where = str(path)
    top = {k: v for k, v in data.items() if k not in _NESTED and k != "arms"}
    spec = build_dataclass(CharacterSpec, top, where, "character")
    nested: dict[str, Any] = {}
    for key, cls in _NESTED.items():
        values = data.get(key) or {}
        if not isinstance(values, dict):
            raise ConfigError(where, f"{key}: expected a mapping, got {values!r}")
        sec = build_dataclass(cls, values, where, key)
        # Partial tables merge over the built-in ones, so a file may change one range only.
        for name in ("limits_deg", "neutral_deg", "torque_limits"):
            if name in values:
                _check_table_keys(where, key, name, sec, getattr(sec, name))
                default = getattr(cls(), name)
                sec = dataclasses.replace(sec, **{name: {**default, **getattr(sec, name)}})
        nested[key] = sec
    arms_raw = data.get("arms") or {}
    if not isinstance(arms_raw, dict):
        raise ConfigError(where, f"arms: expected a mapping of side -> arm, got {arms_raw!r}")
    arms: dict[str, ModelArmSpec] = {}
    for side, values in arms_raw.items():
        if side not in SIDES:
            raise ConfigError(where, f"arms: unknown side {side!r}; valid sides: {', '.join(SIDES)}")
        if not isinstance(values, dict):
            raise ConfigError(where, f"arms.{side}: expected a mapping, got {values!r}")
        arms[side] = build_dataclass(ModelArmSpec, values, where, f"arms.{side}")
    spec = dataclasses.replace(spec, arms=arms, **nested)
    if spec.model is None:
        for key in _MODEL_ONLY:
            if key in data:
                raise ConfigError(where, f"{key}: applies to model files only (this file has no model:)")
    else:
        for key in _BUILTIN_ONLY:
            if key in data:
                raise ConfigError(where, f"{key}: applies to the built-in character only (this file sets model:)")
        if height_m is not None:
            raise ConfigError(where, "height_m: a model file cannot be rescaled; only the built-in character can")
        model = Path(spec.model)
        if not model.is_absolute():
            model = path.resolve().parent / model
        spec = dataclasses.replace(spec, model=str(model))
    if height_m is not None:
        mass = spec.mass_kg
        if mass is not None:
            mass = mass * (height_m / spec.height_m) ** 2
        spec = dataclasses.replace(spec, height_m=float(height_m), mass_kg=mass)
    _check_spec(spec, where)
    return spec


def _check_table_keys(where: str, sec: str, table: str, spec: Any, values: Mapping[str, Any]) -> None:
    if isinstance(spec, ArmSpec):
        layout = ARM_LAYOUTS[spec.layout]
        valid = [j for j, _, _ in layout] if table == "torque_limits" else [d for _, _, ds in layout for d in ds]
        what = f"the {spec.layout} layout's {'joints' if table == 'torque_limits' else 'DoFs'}"
    else:
        valid = list(THUMB_DOFS + FINGER_DOFS)
        what = "the finger DoFs"
    for key in values:
        if key not in valid:
            raise ConfigError(where, f"{sec}.{table}: unknown key {key!r}; valid ({what}): {', '.join(valid)}")


def _check_spec(spec: CharacterSpec, where: str) -> None:
    if not (0.0 < spec.dt <= 0.05):
        raise ConfigError(where, f"dt: must be in (0, 0.05] s, got {spec.dt}")
    if spec.model is not None:
        if not spec.arms:
            raise ConfigError(where, "arms: a model file needs at least one arm (left or right)")
        for side, arm in spec.arms.items():
            key = f"arms.{side}"
            if not arm.shoulder or not arm.joints or not arm.end_effector:
                raise ConfigError(where, f"{key}: shoulder, joints and end_effector are required")
            if len(arm.end_offset) != 3:
                raise ConfigError(where, f"{key}.end_offset: expected 3 numbers (m), got {list(arm.end_offset)}")
        if len(spec.base_position) != 3 or len(spec.base_rpy_deg) != 3:
            raise ConfigError(where, "base_position and base_rpy_deg: expected 3 numbers each")
        return
    if not (0.5 <= spec.height_m <= 2.5):
        raise ConfigError(where, f"height_m: must be in [0.5, 2.5] m, got {spec.height_m}")
    if spec.mass_kg is not None and not (5.0 <= spec.mass_kg <= 300.0):
        raise ConfigError(where, f"mass_kg: must be in [5, 300] kg, got {spec.mass_kg}")
    arm = spec.arm
    if not (0.05 <= arm.shoulder_width <= 0.4):
        raise ConfigError(where, f"arm.shoulder_width: must be in [0.05, 0.4] (fraction of height), got {arm.shoulder_width}")
    if arm.damping < 0:
        raise ConfigError(where, f"arm.damping: must be >= 0, got {arm.damping}")
    dofs = [d for _, _, names in ARM_LAYOUTS[arm.layout] for d in names]
    joints = [j for j, _, _ in ARM_LAYOUTS[arm.layout]]
    _check_table(where, "arm", arm.limits_deg, arm.neutral_deg, dofs)
    lo, hi = arm.limits_deg["shoulder_plane"]
    if lo <= -90.0 or hi >= 90.0:
        raise ConfigError(
            where, "arm.limits_deg.shoulder_plane: must stay inside (-90, 90); the shoulder's Euler sequence locks at +-90"
        )
    for key in joints:
        value = arm.torque_limits[key]
        if not value > 0:
            raise ConfigError(where, f"arm.torque_limits.{key}: must be > 0 N·m, got {value}")
    hand = spec.hand
    if hand.stiffness < 0 or hand.damping < 0:
        raise ConfigError(where, "hand.stiffness and hand.damping: must be >= 0")
    _check_table(where, "hand", hand.limits_deg, hand.neutral_deg, list(THUMB_DOFS + FINGER_DOFS))
    hold = spec.root_hold
    if min(hold.linear_stiffness, hold.angular_stiffness) <= 0 or min(hold.linear_damping, hold.angular_damping) < 0:
        raise ConfigError(where, "root_hold: stiffnesses must be > 0 and dampings >= 0")


def _check_table(where: str, sec: str, limits: Mapping[str, Any], neutral: Mapping[str, Any], dofs: list[str]) -> None:
    for key in dofs:
        lim = limits[key]
        if len(lim) != 2 or not (-180.0 <= lim[0] < lim[1] <= 180.0):
            raise ConfigError(where, f"{sec}.limits_deg.{key}: expected [lower, upper] within [-180, 180], got {list(lim)}")
        if not (lim[0] <= neutral[key] <= lim[1]):
            raise ConfigError(where, f"{sec}.neutral_deg.{key}: {neutral[key]} is outside its limits {list(lim)}")


# ---------------------------------------------------------------------------------------------
# Small geometry helpers
# ---------------------------------------------------------------------------------------------


def _iso(R: np.ndarray | None = None, t: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0)) -> dart.math.Isometry3:
    return dart.math.Isometry3(np.eye(3) if R is None else np.asarray(R, float), np.asarray(t, float))


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _align_z(u: np.ndarray) -> np.ndarray:
    """A rotation whose z column is the unit vector ``u`` (shapes are drawn along their local z)."""
    u = np.asarray(u, float) / np.linalg.norm(u)
    ref = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(ref, u)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(u, x), u])


def _rpy(deg: Sequence[float]) -> np.ndarray:
    r, p, y = np.radians(np.asarray(deg, float))
    cx, sx, cy, sy, cz, sz = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _cylinder_inertia(m: float, r: float, length: float) -> np.ndarray:
    """Solid cylinder along z about its CM, kg·m^2."""
    it = m * (3 * r * r + length * length) / 12.0
    return np.diag([it, it, 0.5 * m * r * r])


# ---------------------------------------------------------------------------------------------
# Plain data handed out
# ---------------------------------------------------------------------------------------------


def _ro(a: Any, dtype: Any = np.float64) -> np.ndarray:
    out = np.array(a, dtype=dtype, copy=True)
    out.flags.writeable = False
    return out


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

    def __post_init__(self) -> None:
        for key in ("dofs", "ball_dofs"):
            object.__setattr__(self, key, _ro(getattr(self, key), np.int64))
        for key in ("lower", "upper", "neutral", "end_offset", "torque_limits"):
            object.__setattr__(self, key, _ro(getattr(self, key)))
        n = self.dofs.shape[0]
        if any(getattr(self, k).shape != (n,) for k in ("lower", "upper", "neutral", "torque_limits")):
            raise ValueError(f"arm {self.side}: per-DoF arrays must be ({n},)")

    @property
    def n(self) -> int:
        """Number of DoFs of this arm."""
        return int(self.dofs.shape[0])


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
        object.__setattr__(self, "transform", _ro(self.transform))
        object.__setattr__(self, "size", tuple(float(s) for s in self.size))


# ---------------------------------------------------------------------------------------------
# Building the built-in character
# ---------------------------------------------------------------------------------------------


@dataclass
class _ArmDef:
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
class _Built:
    skeleton: Any
    arms: dict[str, _ArmDef]
    finger_dofs: list[str]
    root_joint: str


_COLOURS = {
    "torso": (0.55, 0.6, 0.7, 1.0),
    "head": (0.85, 0.75, 0.65, 1.0),
    "left": (0.35, 0.55, 0.85, 1.0),
    "right": (0.85, 0.45, 0.35, 1.0),
    "hand": (0.85, 0.75, 0.65, 1.0),
}


class _Builder:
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

    def shape(self, bn: Any, shape: Any, R: np.ndarray, t: np.ndarray, rgba: tuple[float, ...]) -> None:
        node = bn.createShapeNode(shape)
        node.setRelativeTransform(_iso(R, t))
        node.createVisualAspect().setRGBA(np.asarray(rgba, float))
        if self.shapes_self_collide:
            # Only worth its cost when something can collide: with self-collision off there is
            # nothing else in the world, and FCL would still run its broad phase every step.
            node.createCollisionAspect()
            node.createDynamicsAspect()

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
    def build(self) -> _Built:
        spec, s = self.spec, self.s
        skel = self.skel
        head, l_head, m_head = self.seg("head")
        trunk, l_trunk, m_trunk = self.seg("trunk")
        # Vertical layout from de Leva's endpoints: VERT at the stature, CERV one head length
        # below, MIDH one CERV-MIDH length below that, MIDS (the shoulder centres) above MIDH.
        z_cerv = spec.height_m - l_head
        z_midh = z_cerv - self.table["trunk_cerv"] * s
        self.half_width = 0.5 * spec.arm.shoulder_width * spec.height_m

        if spec.root == "free":
            props = dart.dynamics.FreeJointProperties()
            props.mName = "root"
            props.mT_ParentBodyToJoint = _iso(t=(0.0, 0.0, z_midh))
            root_j, torso = skel.createFreeJointAndBodyNodePair(None, props)
            hold = spec.root_hold
            for i in range(6):
                k, c = (hold.angular_stiffness, hold.angular_damping) if i < 3 else (hold.linear_stiffness, hold.linear_damping)
                root_j.setSpringStiffness(i, k)
                root_j.setRestPosition(i, 0.0)
                root_j.setDampingCoefficient(i, c)
        else:
            root_j, torso = skel.createWeldJointAndBodyNodePair()
            root_j.setName("root")
            root_j.setTransformFromParentBodyNode(_iso(t=(0.0, 0.0, z_midh)))
        # Torso frame at MIDH; its CM is trunk.com of the way down from MIDS.
        I_trunk = m_trunk * np.diag([(trunk.r_sag * l_trunk) ** 2, (trunk.r_trans * l_trunk) ** 2, (trunk.r_long * l_trunk) ** 2])
        self.body(torso, "torso", m_trunk, (0.0, 0.0, l_trunk * (1.0 - trunk.com)), I_trunk)
        width = max(2 * self.half_width - 2.4 * self._limb_radius("upper_arm"), 0.1 * s)
        self.shape(torso, dart.dynamics.BoxShape(np.array([0.65 * width, width, l_trunk])), np.eye(3), np.array([0.0, 0.0, l_trunk / 2]), _COLOURS["torso"])
        self.capsule(torso, (0.0, -self.half_width, l_trunk), (0.0, self.half_width, l_trunk), 0.9 * self._limb_radius("upper_arm"), _COLOURS["torso"])
        self.capsule(torso, (0.0, 0.0, l_trunk), (0.0, 0.0, z_cerv - z_midh), 0.055 * s, _COLOURS["head"])

        neck, head_bn = skel.createWeldJointAndBodyNodePair(torso)
        neck.setName("neck")
        neck.setTransformFromParentBodyNode(_iso(t=(0.0, 0.0, z_cerv - z_midh)))
        I_head = m_head * np.diag([(head.r_sag * l_head) ** 2, (head.r_trans * l_head) ** 2, (head.r_long * l_head) ** 2])
        head_com = np.array([0.0, 0.0, l_head * (1.0 - head.com)])
        self.body(head_bn, "head", m_head, head_com, I_head)
        self.shape(head_bn, dart.dynamics.SphereShape(0.09 * s), np.eye(3), head_com, _COLOURS["head"])

        arms: dict[str, _ArmDef] = {}
        fingers: list[str] = []
        for side in SIDES:
            arms[side], f = self.arm(torso, side, l_trunk)
            fingers += f
        return _Built(skeleton=skel, arms=arms, finger_dofs=fingers, root_joint="root")

    def _limb_radius(self, key: str) -> float:
        _, length, mass = self.seg(key)
        return math.sqrt(mass / (TISSUE_DENSITY * math.pi * length))

    def arm(self, torso: Any, side: str, l_trunk: float) -> tuple[_ArmDef, list[str]]:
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
        props.mT_ParentBodyToJoint = _iso(Rj, P((0.0, self.half_width, l_trunk)))
        props.mT_ChildBodyToJoint = _iso(Rj)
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
            p.mT_ParentBodyToJoint = _iso(t=t)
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
        p.mT_ParentBodyToJoint = _iso(t=(0.0, 0.0, -l_fa))
        jw, hand = skel.createUniversalJointAndBodyNodePair(forearm, p)
        wdofs = ("wrist_flexion", "wrist_deviation")
        self.set_dofs(jw, [f"{side}_{d}" for d in wdofs], [lim[d][0] for d in wdofs], [lim[d][1] for d in wdofs])
        joints.append(f"{side}_wrist")
        fingers = self.hand(hand, side, P, A)

        hd, l_wm, _ = self.seg("hand")
        end = l_wm if arm.end_point == "met3" else 0.5 * l_wm
        adef = _ArmDef(joints=joints, shoulder_body="torso", end_body=f"{side}_hand", end_offset=np.array([0.0, 0.0, -end]))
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
                        p.mT_ParentBodyToJoint = _iso(t=offset)
                        jj, bn = skel.createUniversalJointAndBodyNodePair(parent, p)
                    else:
                        p = dart.dynamics.RevoluteJointProperties()
                        p.mAxis = A(hinge)
                        p.mName = jname
                        p.mT_ParentBodyToJoint = _iso(t=offset)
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
# Bring-your-own models
# ---------------------------------------------------------------------------------------------


def _load_model(spec: CharacterSpec) -> _Built:
    """Load a URDF/SDF/MJCF/SKEL file with dartpy's parsers and describe its arms."""
    assert spec.model is not None
    path = Path(spec.model)
    where = str(path)
    ext = path.suffix.lower()
    if ext not in (".urdf", ".sdf", ".world", ".xml", ".skel"):
        raise ConfigError(where, f"unsupported model format {ext!r}; expected .urdf, .sdf, .xml (MJCF) or .skel")
    if not path.is_file():
        raise ConfigError(where, "no such model file")
    uri = str(path.resolve())
    skel = None
    try:
        if ext == ".urdf":
            loader = dart.utils.DartLoader()
            opts = dart.utils.DartLoaderOptions()
            opts.mDefaultRootJointType = (
                dart.utils.DartLoaderRootJointType.FLOATING if spec.root == "free" else dart.utils.DartLoaderRootJointType.FIXED
            )
            loader.setOptions(opts)
            skel = loader.parseSkeleton(uri)
            skels = [skel] if skel is not None else []
        elif ext in (".sdf", ".world"):
            # A file with a <world> reads as a world; one with a bare <model> only as a skeleton.
            world = dart.utils.SdfParser.readWorld(uri)
            skels = _world_skeletons(world)
            if not skels:
                skel = dart.utils.SdfParser.readSkeleton(uri)
                skels = [skel] if skel is not None else []
        elif ext == ".xml":
            world = dart.utils.MjcfParser.readWorld(uri)
            skels = _world_skeletons(world)
        else:
            world = dart.utils.SkelParser.readWorld(uri)
            skels = _world_skeletons(world)
    except Exception as exc:  # dartpy raises plain RuntimeErrors for parse failures
        raise ConfigError(where, f"cannot load model ({exc})") from None
    if not skels:
        raise ConfigError(where, "the model file holds no skeleton (DART could not parse it; see its log)")
    if spec.skeleton is not None:
        named = [s for s in skels if s.getName() == spec.skeleton]
        if not named:
            raise ConfigError(where, f"skeleton: no skeleton {spec.skeleton!r}; the file has {', '.join(s.getName() for s in skels)}")
        skel = named[0]
    else:
        movable = [s for s in skels if s.getNumDofs() > 0]
        skel = movable[0] if movable else skels[0]
    root = skel.getRootJoint()
    rtype = root.getType()
    base = _iso(_rpy(spec.base_rpy_deg), spec.base_position)
    if rtype == "FreeJoint":
        if spec.root == "fixed":
            raise ConfigError(where, "root: fixed, but the model's root joint is a FreeJoint; set root: free (held by springs)")
        hold = spec.root_hold
        root.setTransformFromParentBodyNode(base.multiply(root.getTransformFromParentBodyNode()))
        for i in range(6):
            k, c = (hold.angular_stiffness, hold.angular_damping) if i < 3 else (hold.linear_stiffness, hold.linear_damping)
            root.setSpringStiffness(i, k)
            root.setRestPosition(i, float(root.getPosition(i)))
            root.setDampingCoefficient(i, c)
    elif rtype == "WeldJoint":
        if spec.root == "free":
            raise ConfigError(where, "root: free, but the model's root is welded to the world; set root: fixed")
        root.setTransformFromParentBodyNode(base.multiply(root.getTransformFromParentBodyNode()))
    else:
        raise ConfigError(where, f"the model's root joint is a {rtype}; only a fixed (weld) or free root is supported")
    arms: dict[str, _ArmDef] = {}
    for side, a in spec.arms.items():
        arms[side] = _ArmDef(
            joints=list(a.joints),
            shoulder_body=a.shoulder,
            end_body=a.end_effector,
            end_offset=np.asarray(a.end_offset, float),
        )
    return _Built(skeleton=skel, arms=arms, finger_dofs=[], root_joint=root.getName())


def _world_skeletons(world: Any) -> list[Any]:
    if world is None:
        return []
    skels = [world.getSkeleton(i) for i in range(world.getNumSkeletons())]
    for s in skels:
        world.removeSkeleton(s)
    return skels


# ---------------------------------------------------------------------------------------------
# Batched kinematics (numpy), for fk_many
# ---------------------------------------------------------------------------------------------


def _rot_batch(axis: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotations about the unit ``axis`` by ``theta`` (N,) rad (Rodrigues)."""
    K = _skew(axis)
    K2 = K @ K
    s, c = np.sin(theta), np.cos(theta)
    return np.eye(3) + s[:, None, None] * K + (1.0 - c)[:, None, None] * K2


def _exp_batch(r: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotations from rotation vectors ``r`` (N, 3) (BallJoint coordinates)."""
    th2 = np.einsum("ij,ij->i", r, r)
    th = np.sqrt(th2)
    small = th < 1e-8
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = np.zeros((r.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -r[:, 2], r[:, 1], -r[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = r[:, 2], -r[:, 1], r[:, 0]
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


_X, _Y, _Z = np.eye(3)


def _right_jacobian(r: np.ndarray) -> np.ndarray:
    """``(3, 3)`` right Jacobian of SO(3) at rotation vector ``r``: w_body = J_r(r) r'."""
    th2 = float(r @ r)
    K = _skew(r)
    if th2 < 1e-12:
        return np.eye(3) - 0.5 * K + K @ K / 6.0
    th = math.sqrt(th2)
    return np.eye(3) - (1.0 - math.cos(th)) / th2 * K + (th - math.sin(th)) / (th2 * th) * (K @ K)


@dataclass
class _Step:
    pre_R: np.ndarray
    pre_t: np.ndarray
    kind: str  # revolute | prismatic | universal | euler_xyz | euler_zyx | ball
    cols: np.ndarray  # columns of the arm's q this joint reads
    axes: tuple[np.ndarray, ...]
    post_R: np.ndarray  # inverse of the joint's child-body-to-joint transform
    post_t: np.ndarray


class _Chain:
    """The kinematic chain from an arm's shoulder body to its end point, for batched FK in numpy.

    Non-arm joints on the path are frozen at their values when the chain is built (refresh() on a
    state change); the shoulder body's world pose is read from DART at call time.
    """

    def __init__(self, skel: Any, base: Any, path: list[Any], arm_dofs: list[int], end_offset: np.ndarray):
        self.skel, self.base = skel, base
        self.path, self.arm_dofs, self.end_offset = path, arm_dofs, end_offset
        self.supported = all(j.getType() in _FAST_JOINTS or j.getNumDofs() == 0 or not self._is_arm(j) for j in path)
        self.refresh()

    def _is_arm(self, joint: Any) -> bool:
        return any(joint.getIndexInSkeleton(i) in self.arm_dofs for i in range(joint.getNumDofs()))

    def refresh(self) -> None:
        col = {d: i for i, d in enumerate(self.arm_dofs)}
        steps: list[_Step] = []
        acc = np.eye(4)  # fixed transform accumulated since the last arm joint
        for j in self.path:
            if not self._is_arm(j):
                acc = acc @ j.getRelativeTransform().matrix()
                continue
            Tp = acc @ j.getTransformFromParentBodyNode().matrix()
            Tc = np.linalg.inv(j.getTransformFromChildBodyNode().matrix())
            cols = np.array([col[j.getIndexInSkeleton(i)] for i in range(j.getNumDofs())])
            jt = j.getType()
            if jt in ("RevoluteJoint", "PrismaticJoint"):
                axes = (np.asarray(j.getAxis(), float),)
                kind = "revolute" if jt == "RevoluteJoint" else "prismatic"
            elif jt == "UniversalJoint":
                axes = (np.asarray(j.getAxis1(), float), np.asarray(j.getAxis2(), float))
                kind = "universal"
            elif jt == "EulerJoint":
                axes, kind = (), _euler_order(j)
            elif jt == "BallJoint":
                axes, kind = (), "ball"
            else:
                axes, kind = (), "unsupported"
            steps.append(_Step(Tp[:3, :3].copy(), Tp[:3, 3].copy(), kind, cols, axes, Tc[:3, :3].copy(), Tc[:3, 3].copy()))
            acc = np.eye(4)
        self.steps = steps
        self.tail = acc  # fixed transform from the last arm joint's child body to the end body

    def __call__(self, Q: np.ndarray) -> np.ndarray:
        """End points ``(N, 3)`` (world, m) for arm postures ``Q`` ``(N, n_arm)`` (rad)."""
        n = Q.shape[0]
        Tb = self.base.getWorldTransform().matrix()
        R = np.broadcast_to(Tb[:3, :3], (n, 3, 3))
        t = np.broadcast_to(Tb[:3, 3], (n, 3))
        for st in self.steps:
            t = t + R @ st.pre_t
            R = R @ st.pre_R
            q = Q[:, st.cols]
            if st.kind == "revolute":
                R = R @ _rot_batch(st.axes[0], q[:, 0])
            elif st.kind == "prismatic":
                t = t + np.einsum("nij,nj->ni", R, q[:, :1] * st.axes[0])
            elif st.kind == "universal":
                R = R @ _rot_batch(st.axes[0], q[:, 0]) @ _rot_batch(st.axes[1], q[:, 1])
            elif st.kind == "euler_xyz":
                R = R @ _rot_batch(_X, q[:, 0]) @ _rot_batch(_Y, q[:, 1]) @ _rot_batch(_Z, q[:, 2])
            elif st.kind == "euler_zyx":
                R = R @ _rot_batch(_Z, q[:, 0]) @ _rot_batch(_Y, q[:, 1]) @ _rot_batch(_X, q[:, 2])
            elif st.kind == "ball":
                R = R @ _exp_batch(q)
            else:  # pragma: no cover - guarded by self.supported
                raise RuntimeError(f"no batched FK for joint kind {st.kind}")
            t = t + R @ st.post_t
            R = R @ st.post_R
        p = self.tail[:3, :3] @ self.end_offset + self.tail[:3, 3]
        return t + R @ p


_FAST_JOINTS = ("RevoluteJoint", "PrismaticJoint", "UniversalJoint", "EulerJoint", "BallJoint")


def _euler_order(joint: Any) -> str:
    # dartpy cannot return EulerJoint::AxisOrder (an unregistered enum), so tell XYZ from ZYX by
    # comparing convertToRotation with both products for a generic angle triple.
    q = np.array([0.3, -0.5, 0.7])
    R = np.asarray(joint.convertToRotation(q))
    xyz = _rot_batch(_X, q[:1])[0] @ _rot_batch(_Y, q[1:2])[0] @ _rot_batch(_Z, q[2:])[0]
    if np.allclose(R, xyz, atol=1e-12):
        return "euler_xyz"
    zyx = _rot_batch(_Z, q[:1])[0] @ _rot_batch(_Y, q[1:2])[0] @ _rot_batch(_X, q[2:])[0]
    if np.allclose(R, zyx, atol=1e-12):
        return "euler_zyx"
    return "unsupported"


# ---------------------------------------------------------------------------------------------
# The character
# ---------------------------------------------------------------------------------------------


class Character:
    """A DART world holding one character, with named accessors for its arms.

    Frames and units: world frame right-handed, Z up, metres, radians, seconds (pipeline/types.py).
    The built-in character faces +X with its left on +Y; its torso frame sits at the mid-hip joint
    centres, and its shoulder joint centres are at ``0.810 x height`` (male table; 1.418 m for
    1.75 m), ``shoulder_width x height`` apart. Each worker process builds its own Character:
    dartpy objects never cross processes (build one with ``Character.load`` or ``clone``).

    Attributes:
        world, skeleton: the dartpy World and Skeleton (a controller may call ``skeleton.setForces``
            and ``world.step`` directly to skip :meth:`step`'s argument check).
        name: the character's name (its file stem).
        spec: the validated character file (a frozen CharacterSpec).
        source: the YAML it was loaded from (None when built from a spec).
        dt: physics time step, s.
        sides: the arms' sides, e.g. ``("left", "right")``.
        arms: per side, its :class:`Arm`.
        finger_dofs: ``(k,)`` int64 indices of the finger DoFs (springs hold them at neutral).
        root_dofs: ``(6,)`` int64 indices of a free root's DoFs (rotation vector, then translation),
            empty for a fixed root.
        n_dofs: number of generalized coordinates of the skeleton.
        neutral: ``(n_dofs,)`` float64 neutral posture, rad (the state after load).
        body_names, joint_names, dof_names: in DART's order (``body_transforms`` uses body_names).
        shapes: tuple of :class:`Shape`, plain data to draw the character from body transforms.
    """

    def __init__(self, spec: CharacterSpec, *, name: str, dt: float | None = None, source: str | Path | None = None):
        self.spec = spec
        self.name = name
        self.source = None if source is None else Path(source)
        self.dt = float(spec.dt if dt is None else dt)
        if not (0.0 < self.dt <= 0.05):
            raise ConfigError(name, f"dt: must be in (0, 0.05] s, got {self.dt}")
        built = _Builder(spec).build() if spec.model is None else _load_model(spec)
        skel = built.skeleton
        self.skeleton = skel
        skel.setSelfCollisionCheck(spec.self_collision)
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
        self.finger_dofs = _ro([dof_index[n] for n in built.finger_dofs], np.int64)
        rj = skel.getJoint(built.root_joint)
        self.root_dofs = _ro([rj.getIndexInSkeleton(i) for i in range(rj.getNumDofs())], np.int64)

        neutral = np.zeros(self.n_dofs)
        for i in range(self.n_dofs):
            dof = skel.getDof(i)
            neutral[i] = dof.getRestPosition() if dof.getSpringStiffness() > 0 else dof.getPosition()
        self.arms: dict[str, Arm] = {}
        self._end: dict[str, Any] = {}
        self._end_frame: dict[str, Any] = {}
        self._first_joint: dict[str, Any] = {}
        self._jac_cols: dict[str, np.ndarray] = {}
        self._chains: dict[str, _Chain] = {}
        for side, adef in built.arms.items():
            arm = self._make_arm(side, adef, where)
            neutral[arm.dofs] = arm.neutral
            self.arms[side] = arm
        self.sides = tuple(self.arms)
        self.neutral = _ro(neutral)
        self.shapes = tuple(_read_shapes(self._bodies))
        self.reset()
        if spec.self_collision:
            self._filter_designed_contacts()

    def _filter_designed_contacts(self) -> None:
        # Bodies two joints apart (across the massless elbow link, palm and middle phalanges) and
        # bodies already touching at the neutral posture overlap by design: never collide them.
        solver = self.world.getConstraintSolver()
        option = solver.getCollisionOption()
        filt = option.collisionFilter
        for bn in self._bodies:
            parent = bn.getParentBodyNode()
            grand = parent.getParentBodyNode() if parent is not None else None
            if grand is not None:
                filt.addBodyNodePairToBlackList(bn, grand)
        result = dart.collision.CollisionResult()
        solver.getCollisionGroup().collide(option, result)
        for bn1, bn2 in _contact_pairs(result):
            filt.addBodyNodePairToBlackList(bn1, bn2)

    # -- construction helpers -----------------------------------------------------------------
    def _make_arm(self, side: str, adef: _ArmDef, where: str) -> Arm:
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
            lower, upper, neutral, torque = self._model_arm_tables(spec_arm, dofs, key, where)
        # DART's dependent-DoF order for the end body's Jacobian columns: map ours onto it.
        dep = [end.getDependentGenCoordIndex(i) for i in range(end.getNumDependentGenCoords())]
        self._jac_cols[side] = np.array([dep.index(d) for d in dofs], dtype=np.int64)
        self._end[side] = end
        # A frame on the end body at the end point: DART keeps its world transform up to date, so a read is
        # one call (the kinematic loop reads it every tick, with its caches cold after the physics).
        self._end_frame[side] = dart.dynamics.SimpleFrame(end, f"{side}_end_point", _iso(t=adef.end_offset))
        self._first_joint[side] = first
        self._chains[side] = _Chain(skel, base, path, dofs, np.asarray(adef.end_offset, float))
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
        )

    def _model_arm_tables(self, a: ModelArmSpec, dofs: list[int], key: str, where: str) -> tuple[np.ndarray, ...]:
        skel = self.skeleton
        n = len(dofs)
        if a.limits_deg is not None:
            if len(a.limits_deg) != n or any(len(x) != 2 or not x[0] < x[1] for x in a.limits_deg):
                raise ConfigError(where, f"{key}.limits_deg: expected {n} pairs [lower, upper] (deg), got {a.limits_deg}")
            lim = np.radians(np.array(a.limits_deg, float))
            lower, upper = lim[:, 0], lim[:, 1]
        else:
            lower = np.array([skel.getDof(d).getPositionLowerLimit() for d in dofs])
            upper = np.array([skel.getDof(d).getPositionUpperLimit() for d in dofs])
            # A controller needs a finite box to sample and clamp in; unlimited DoFs get one turn.
            lower = np.where(np.isfinite(lower), lower, -math.pi)
            upper = np.where(np.isfinite(upper), upper, math.pi)
        if a.neutral_deg is not None:
            if len(a.neutral_deg) != n:
                raise ConfigError(where, f"{key}.neutral_deg: expected {n} angles (deg), got {list(a.neutral_deg)}")
            neutral = np.radians(np.array(a.neutral_deg, float))
            if np.any(neutral < lower) or np.any(neutral > upper):
                raise ConfigError(where, f"{key}.neutral_deg: outside the limits")
        else:
            neutral = np.clip(0.0, lower, upper)
        if a.torque_limits is None:
            torque = np.array([skel.getDof(d).getForceUpperLimit() for d in dofs])
            torque = np.where(np.isfinite(torque) & (torque > 0), torque, np.inf)
        elif isinstance(a.torque_limits, float):
            torque = np.full(n, a.torque_limits)
        else:
            if len(a.torque_limits) != n:
                raise ConfigError(where, f"{key}.torque_limits: expected {n} values (N·m), got {list(a.torque_limits)}")
            torque = np.array(a.torque_limits, float)
        if np.any(torque <= 0):
            raise ConfigError(where, f"{key}.torque_limits: must be > 0")
        return lower, upper, neutral, torque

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
        q = self._vec(q, self.n_dofs, "q")
        self.skeleton.setPositions(q)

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
        """``(3,)`` world position of the arm's end point, m."""
        try:
            return self._end_frame[side].getWorldTransform().translation()
        except KeyError:
            self.arm(side)  # the error that names the sides
            raise

    def shoulder_point(self, side: str) -> np.ndarray:
        """``(3,)`` world position of the shoulder joint centre (the first arm joint's), m."""
        self.arm(side)
        return self._joint_centre(self._first_joint[side])

    def jacobian(self, side: str) -> np.ndarray:
        """``(3, n_arm)`` d(end point)/d(arm coordinates), world frame, m/rad: the derivative of :meth:`fk`.

        DART's analytic BodyNode Jacobian has one column per *dependent* DoF of the end body (the
        DoFs on its path to the root, in DART's order); we pick and reorder the arm's. For a
        BallJoint DART's columns are w.r.t. its generalized *velocity* (the child's angular velocity,
        R' = R [w]x), not the rotation vector's rate; we multiply them by the SO(3) right Jacobian
        so that every column is d fk / d q (identical for Euler and revolute DoFs).
        """
        arm = self.arm(side)
        J = np.asarray(self._end[side].getLinearJacobian(arm.end_offset, self._world_frame), dtype=np.float64)
        J = J[:, self._jac_cols[side]]
        for k in range(0, arm.ball_dofs.size, 3):
            cols = arm.ball_dofs[k : k + 3]
            r = np.asarray(self.skeleton.getPositions(arm.dofs[cols].tolist()))
            J[:, cols] = J[:, cols] @ _right_jacobian(r)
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
        """``(3,)`` world end point for arm posture ``q_arm`` ``(n_arm,)`` rad; the state is restored."""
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
        """``(N, 3)`` world end points for ``(N, n_arm)`` arm postures (rad), kinematics only.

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
        """Apply joint torques ``(n_dofs,)`` (N·m; no clamping, see Arm.torque_limits) for one step."""
        self.skeleton.setForces(self._vec(tau, self.n_dofs, "tau"))
        self.world.step()

    def body_transforms(self) -> np.ndarray:
        """``(B, 4, 4)`` float64 world poses of the bodies, in ``body_names`` order."""
        return np.stack([b.getWorldTransform().matrix() for b in self._bodies])


def _contact_pairs(result: Any) -> list[tuple[Any, Any]]:
    pairs = []
    for i in range(result.getNumContacts()):
        ct = result.getContact(i)
        pairs.append((ct.collisionObject1.getShapeFrame().getBodyNodePtr(), ct.collisionObject2.getShapeFrame().getBodyNodePtr()))
    return pairs


def _read_shapes(bodies: Sequence[Any]) -> list[Shape]:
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


def check_state(character: Character, *, max_velocity: float = 100.0) -> None:
    """Raise SimulationDiverged on non-finite positions/velocities or any |qd| > max_velocity (rad/s)."""
    q, qd = character.positions(), character.velocities()
    t = character.time
    if not (np.isfinite(q).all() and np.isfinite(qd).all()):
        bad = np.flatnonzero(~(np.isfinite(q) & np.isfinite(qd)))
        raise SimulationDiverged(
            f"{character.name}: non-finite state at t = {t:.3f} s (DoF {character.dof_names[bad[0]]})"
        )
    k = int(np.argmax(np.abs(qd)))
    if abs(qd[k]) > max_velocity:
        raise SimulationDiverged(
            f"{character.name}: runaway velocity {qd[k]:.1f} at {character.dof_names[k]} (limit {max_velocity:g}) at t = {t:.3f} s"
        )
