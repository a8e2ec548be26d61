"""Character files: the YAML schema (built-in character or model file), its loading and validation.

The built-in characters are package data, ``pipeline/characters/<name>.yaml``, read with
importlib.resources so that they are found wherever the package is installed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from pipeline.canonical import SIDES
from pipeline.config import build_dataclass, read_yaml
from pipeline.errors import ConfigError
from pipeline.sim.anthropometry import (
    ARM_LAYOUTS,
    ARM_LIMITS_DEG,
    ARM_NEUTRAL_DEG,
    ARM_TORQUE_LIMITS,
    FINGER_DOFS,
    FINGER_LIMITS_DEG,
    FINGER_NEUTRAL_DEG,
    THUMB_DOFS,
    TRUNK_JOINTS,
    TRUNK_LIMITS_DEG,
    TRUNK_NEUTRAL_DEG,
    TRUNK_TORQUE_LIMITS,
)

BUILTIN_CHARACTERS = "characters"
"""The package-data folder (``pipeline/characters``) holding the built-in characters' ``<name>.yaml``."""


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
    torque_limit: float = 1.0
    """Largest torque on a finger DoF, N·m, where the tracking drives the fingers (a capture with finger angles)."""
    limits_deg: Mapping[str, tuple[float, ...]] = field(default_factory=lambda: dict(FINGER_LIMITS_DEG))
    """Per finger DoF [lower, upper], degrees; thumb_* keys for the thumb, the others for all four fingers."""
    neutral_deg: Mapping[str, float] = field(default_factory=lambda: dict(FINGER_NEUTRAL_DEG))
    """Per finger DoF neutral angle (the springs' rest position), degrees."""


@dataclass(frozen=True)
class TrunkSpec:
    """The built-in trunk: a 3-DoF waist (pelvis -> torso) and a 3-DoF neck (torso -> head), each optional."""

    waist: bool = False
    """A pelvis body (the root) and an EulerJoint ``waist`` to the torso at the navel (de Leva's OMPH);
    False: the whole trunk is one torso body, the root (as in the paper)."""
    neck: bool = False
    """An EulerJoint ``neck`` between torso and head at CERV; False: the head is welded to the torso."""
    damping: float = 0.0
    """Viscous damping on every trunk DoF, N·m·s/rad."""
    limits_deg: Mapping[str, tuple[float, ...]] = field(default_factory=lambda: dict(TRUNK_LIMITS_DEG))
    """Per DoF [lower, upper], degrees (waist_* and neck_* flexion, lateral_bending, axial_rotation)."""
    neutral_deg: Mapping[str, float] = field(default_factory=lambda: dict(TRUNK_NEUTRAL_DEG))
    """Per DoF neutral (initial) angle, degrees: the torso-fixed frame is the torso at this posture."""
    torque_limits: Mapping[str, float] = field(default_factory=lambda: dict(TRUNK_TORQUE_LIMITS))
    """Per joint (waist, neck) torque limit of each of its DoFs, N·m."""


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
    radial_axis: tuple[float, ...] | None = None
    """The hand's radial (thumb-side) direction in the end-effector body's frame; null: from the model, the
    direction a quarter turn from the forearm towards the front and up in the sagittal plane at the zero
    posture (a hanging arm's thumb points forward, a forearm held forward has its thumb up)."""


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
    self_collision: bool | Literal["arms", "hands", "measure"] = False
    """``measure``: the pairs of ``arms`` are detected and counted (penetration), none collides; ``arms``: the hands and forearms collide with the torso, the head and the other arm (not the pelvis),
    and each upper arm with the other arm (DART's contacts on the capsules and boxes, Bullet; fingers
    excluded); ``hands``: the same pairs are detected and counted, but only those with a hand collide
    (a forearm passes through the torso, counted); true: every pair of non-adjacent bodies (fingers
    included, slower); false: shapes are for drawing and cost nothing."""
    base_position: tuple[float, ...] = (0.0, 0.0, 0.0)
    """Model files: world position of the model's root, m."""
    base_rpy_deg: tuple[float, ...] = (0.0, 0.0, 0.0)
    """Model files: world orientation of the model's root, roll-pitch-yaw about fixed X, Y, Z, degrees."""
    face_forward: bool = True
    """Model files with two arms: turn the model about the vertical so that it faces +X, its right shoulder ->
    left shoulder along +Y (the frame the retargeted paths and the mirrored map are in)."""
    hold_deg: Mapping[str, float] = field(default_factory=dict)
    """Model files: the posture at which the DoFs outside the arms (legs, waist, head, a gripper) are held,
    degrees (metres for a prismatic DoF) by DoF name; unlisted: 0 clipped into the model's limits."""
    arm: ArmSpec = field(default_factory=ArmSpec)
    """Built-in: the arms."""
    hand: HandSpec = field(default_factory=HandSpec)
    """Built-in: the hands."""
    trunk: TrunkSpec = field(default_factory=TrunkSpec)
    """Built-in: the waist and neck."""
    root_hold: RootHoldSpec = field(default_factory=RootHoldSpec)
    """root: free: the springs that hold the root."""
    arms: Mapping[str, ModelArmSpec] = field(default_factory=dict)
    """Model files: per side (left, right), the arm's chain."""
    waist: tuple[str, ...] = ()
    """Model files: the robot's own waist, 1-3 of its revolute joints along the chain from the pelvis to the torso
    the arms hang from, pelvis side first (the Unitree G1's ``[waist_yaw_joint, waist_roll_joint, waist_pitch_joint]``,
    the H1-2's ``[torso_joint]``). They follow the captured torso's rotation in the pelvis (``track.follow``'s
    ``torso``) by their own axes, within the model's position and effort limits (pipeline/sim/trunk.py);
    empty: the waist is held with the legs (``hold_deg``) and the torso channel is not applicable."""
    neck: tuple[str, ...] = ()
    """Model files: the robot's neck, 1-3 revolute joints from the torso to the head, torso side first; they follow
    the captured head's rotation in the torso. Empty: the head is held (or has no joints)."""


_NESTED = {"arm": ArmSpec, "hand": HandSpec, "trunk": TrunkSpec, "root_hold": RootHoldSpec}
_BUILTIN_ONLY = ("height_m", "mass_kg", "sex", "arm", "hand", "trunk")
_MODEL_ONLY = ("skeleton", "base_position", "base_rpy_deg", "arms", "face_forward", "hold_deg", "waist", "neck")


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
    elif isinstance(spec, TrunkSpec):
        valid = list(TRUNK_JOINTS) if table == "torque_limits" else [d for ds in TRUNK_JOINTS.values() for d in ds]
        what = f"the trunk's {'joints' if table == 'torque_limits' else 'DoFs'}"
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
            if arm.radial_axis is not None and (len(arm.radial_axis) != 3 or not any(arm.radial_axis)):
                raise ConfigError(where, f"{key}.radial_axis: expected 3 numbers, not all 0, got {list(arm.radial_axis)}")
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
    if not hand.torque_limit > 0:
        raise ConfigError(where, "hand.torque_limit: must be > 0 N·m")
    _check_table(where, "hand", hand.limits_deg, hand.neutral_deg, list(THUMB_DOFS + FINGER_DOFS))
    trunk = spec.trunk
    if trunk.damping < 0:
        raise ConfigError(where, f"trunk.damping: must be >= 0, got {trunk.damping}")
    _check_table(where, "trunk", trunk.limits_deg, trunk.neutral_deg, [d for ds in TRUNK_JOINTS.values() for d in ds])
    for key in ("waist_lateral_bending", "neck_lateral_bending"):
        lo, hi = trunk.limits_deg[key]
        if lo <= -90.0 or hi >= 90.0:
            raise ConfigError(where, f"trunk.limits_deg.{key}: must stay inside (-90, 90); the Euler sequence locks at +-90")
    for key in TRUNK_JOINTS:
        if not trunk.torque_limits[key] > 0:
            raise ConfigError(where, f"trunk.torque_limits.{key}: must be > 0 N·m, got {trunk.torque_limits[key]}")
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

