"""YAML config -> frozen dataclasses: every key declared once, with its type, default, doc and range rule.

Each section is a frozen dataclass whose fields are made by :func:`key` (a default, a one-line doc
and an optional :class:`Rule`) or :func:`section` (a nested section). Types and rules are checked
when a section is constructed, so a ``Config`` cannot exist with a value no stage can use: a bad value
is one :class:`ConfigError` naming the key, and, when it was loaded, the file or ``--set`` flag it
came from. ``load_config`` merges, in order: the built-in defaults, ``--config FILE``, then each
``--set section.key=value`` (nested keys: ``--set track.tracking.v_max=5``). ``describe()`` prints
every key as YAML; ``configs/default.yaml`` is that text (a test keeps them equal).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import types
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any, ClassVar, Literal

import yaml

from pipeline.canonical import LANDMARKS
from pipeline.errors import ConfigError

UNITS = ("auto", "m", "cm", "mm", "inch", "cmu")
"""Length units a file may be read in. ``cmu`` is the CMU ASF unit (inch / 0.45, 5.64 cm)."""

RUN_METHODS = ("dsmc", "jacobian")
"""The controllers ``run.methods`` may name: the DSMC (learned map) and the analytic baseline."""

VIDEO_FORMATS = ("webm", "mp4")
"""The containers ``video.formats`` may name."""


# ---------------------------------------------------------------------------------------------
# Rules and declarations
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Rule:
    """A range rule: ``ok(value)`` says whether a (type-checked) value is usable; ``why`` says what is."""

    ok: Callable[[Any], bool]
    why: str


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _fmt(v: float) -> str:
    return "pi" if v == math.pi else ("2 pi" if v == 2 * math.pi else f"{v:g}")


def between(lo: float, hi: float, unit: str = "", *, open_lo: bool = False, open_hi: bool = False) -> Rule:
    """``lo <= v <= hi`` (``<`` where open), finite."""
    left, right = "(" if open_lo else "[", ")" if open_hi else "]"

    def ok(v: Any) -> bool:
        return _finite(v) and (lo < v if open_lo else lo <= v) and (v < hi if open_hi else v <= hi)

    return Rule(ok, f"must be in {left}{_fmt(lo)}, {_fmt(hi)}{right}{' ' + unit if unit else ''}")


def above(lo: float, unit: str = "") -> Rule:
    """``v > lo``, finite."""
    return Rule(lambda v: _finite(v) and v > lo, f"must be > {_fmt(lo)}{' ' + unit if unit else ''}")


def at_least(lo: float, unit: str = "", note: str = "") -> Rule:
    """``v >= lo``, finite."""
    return Rule(lambda v: _finite(v) and v >= lo, f"must be a finite number >= {_fmt(lo)}{' ' + unit if unit else ''}{note}")


def optional(rule: Rule) -> Rule:
    """None, or a value that passes ``rule``."""
    return Rule(lambda v: v is None or rule.ok(v), f"{rule.why} or null")


def even(lo: int, hi: int) -> Rule:
    return Rule(lambda v: lo <= v <= hi and v % 2 == 0, f"must be even, {lo}..{hi} (4:2:0 video)")


def distinct(choices: Sequence[str], *, allow_empty: bool = False) -> Rule:
    """A list of distinct names from ``choices`` (at least one unless ``allow_empty``)."""
    return Rule(lambda v: (allow_empty or len(v) > 0) and len(set(v)) == len(v) and all(x in choices for x in v),
                f"must be distinct names from {', '.join(choices)}")


def key(default: Any, doc: str, rule: Rule | None = None) -> Any:
    """A config key: its default, its one-line doc and its range rule, declared together."""
    meta = {"doc": " ".join(doc.split()), "rule": rule}
    if isinstance(default, (dict, list)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


def section(cls: type, **defaults: Any) -> Any:
    """A nested section, with its own defaults unless given here."""
    return field(default_factory=lambda: cls(**defaults), metadata={"doc": " ".join((cls.__doc__ or "").split())})


@cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_section(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, Section)


class Section:
    """Base of every config section: checks each field's type and rule on construction (and on
    ``dataclasses.replace``), then the section's cross-field rules (:meth:`_check`)."""

    PATH: ClassVar[str] = ""
    """The section's dotted name in the config (``track.tracking``): errors name keys by it."""

    def __post_init__(self) -> None:
        hints = _hints(type(self))
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value, tp, name = getattr(self, f.name), hints[f.name], f"{self.PATH}.{f.name}"
            if _is_section(tp):
                if not isinstance(value, tp):
                    raise ConfigError("config", f"{name}: expected a mapping of {tp.PATH} keys, got {value!r}")
                continue
            value = _coerce(value, tp, name)
            object.__setattr__(self, f.name, value)
            rule = f.metadata.get("rule")
            if rule is not None and not rule.ok(value):
                raise ConfigError("config", f"{name}: {rule.why}, got {_shown(value)}")
        self._check()

    def _check(self) -> None:
        """Rules that tie several keys of the section together (none by default)."""

    def _fail(self, name: str, why: str) -> None:
        raise ConfigError("config", f"{self.PATH}.{name}: {why}, got {_shown(getattr(self, name))}")


def _shown(v: Any) -> str:
    return repr(list(v)) if isinstance(v, tuple) else repr(v)


# ---------------------------------------------------------------------------------------------
# The sections
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class IngestConfig(Section):
    """How capture files are read into canonical captures."""

    PATH = "ingest"
    units: Literal["auto", "m", "cm", "mm", "inch", "cmu"] = key(
        "auto", "Length unit of the files' coordinates; auto: as stated by the file, else inferred from body size.")
    up_axis: Literal["auto", "x", "y", "z"] = key(
        "auto", "Up axis of the files' coordinates; auto: the format's convention or what the file states.")
    rate_hz: float | None = key(
        None, "Frame rate to use instead of the file's (for files whose header lies); null keeps the file's.",
        optional(between(0.0, 100_000.0, "Hz", open_lo=True)))
    drop_tpose: Literal["auto", "always", "never"] = key(
        "auto", "Drop a leading T-pose frame (CMU BVH conversions add one): auto detects it.")
    c3d_timeout_s: float = key(
        120.0, "Seconds one C3D parser process may take before it is stopped (a fallback parser gets its own).",
        between(0.0, 86_400.0, "s", open_lo=True))
    c3d_fallback: bool = key(True, "Retry with the pure-Python c3d package where ezc3d rejects a file.")
    max_memory_mb: int = key(
        4096, "Ceiling on an isolated parser process's address space, MiB; the worker sets a lower one sized from the file.",
        between(64, 1 << 22, "MiB"))
    require_landmarks: bool = key(
        True, "Fail a capture that lacks the arm landmarks (shoulder, elbow, wrist) for at least one side.")
    mcap_topics: tuple[str, ...] = key((), "MCAP topics (or TF child frames) to read; empty reads every supported one.")


@dataclass(frozen=True)
class LandmarksConfig(Section):
    """How capture point names map to the shoulder/elbow/wrist/hand landmarks that later stages use."""

    PATH = "landmarks"
    preset: str = key("auto", "Landmark preset name (see ``dsmc landmarks``), or auto: the first preset that matches.",
                      Rule(bool, "must not be empty"))
    mapping: Mapping[str, str] = key(
        {}, "User mapping, landmark -> point name or 'A+B' (mean of points); it overrides the preset.",
        Rule(lambda m: all(k in LANDMARKS for k in m), f"has an unknown landmark; valid: {', '.join(LANDMARKS)}"))
    subject: str | None = key(
        None, "A file with several performers, told apart by name prefixes (Derrick:RSHO, Viktor:RSHO), gives one "
              "capture per performer, <stem>@<subject>; a subject's name here keeps only that one (a file that lacks "
              "it fails). null: every performer.", optional(Rule(lambda v: bool(v.strip()), "must not be empty")))
    spike_speed_mps: float = key(10.0, "A one-frame spike (teleporting marker): a sample that leaves both neighbours "
                                       "faster than this, m/s, while they stay close to each other, is made a gap "
                                       "(counted, with a warning).", above(0.0, "m/s"))
    freeze_s: float = key(1.0, "A landmark point that stays exactly still for longer than this, s, while the others "
                               "move, is reported as frozen (a warning; the data are kept).", above(0.0, "s"))


@dataclass(frozen=True)
class CharacterConfig(Section):
    """Which simulated character to build."""

    PATH = "character"
    name: str = key("default", "Character: a built-in name (default, paper6dof; see `dsmc characters`) or a path to a character YAML.")
    height_m: float | None = key(None, "Body height in metres that scales the anthropometric segments; null keeps the YAML's.",
                                 optional(between(0.5, 2.5, "m")))


@dataclass(frozen=True)
class PIDConfig(Section):
    """The per-joint PID and its gain design (dsmc.md 2.3), shared by every loop."""

    PATH = "track.pid"
    inertia_floor: float = key(0.002, "Smallest effective joint inertia (kg m^2) used to derive gains, for light distal joints.",
                               above(0.0, "kg m^2"))
    gain_schedule_every: int = key(
        10, "Re-derive the PID gains from the current posture's inertia every this many kinematic ticks (10: at 10 Hz; "
            "0: never, the gains of each reach's start posture). Each costs the whole body's mass matrix.",
        Rule(lambda v: 0 <= v <= 100_000, "must be in [0, 100000] ticks (0 disables it)"))
    reference_weight: float = key(
        0.5, "Proportional setpoint weight b (derivative on the measurement), as a reference prefilter: 1 is a plain PID "
             "(about 20% step overshoot), 0.5 settles a step in about 4/omega without overshoot.", between(0.0, 1.0))
    gravity_compensation: bool = key(True, "Add DART's gravity torques to the PID; false gives the paper-faithful PID-only run.")


@dataclass(frozen=True)
class ReachConfig(Section):
    """The reaching loop of the paper's benchmark (``dsmc bench reach``, ``dsmc bench step``): its step law and success test."""

    PATH = "track.reach"
    bandwidth_hz: float = key(4.0, "PID bandwidth: a triple real pole at -2*pi*bandwidth per joint.",
                              above(0.0, "Hz"))
    v_max: float = key(1.0, "Task-space speed cap of the step law, m/s.", between(0.0, 100.0, "m/s", open_lo=True))
    k_e: float = key(6.0, "Task-space P gain of the step law, 1/s (v_des = min(v_max, k_e * distance)).",
                     above(0.0, "(1/s)"))
    eta_max: float = key(0.05, "Largest joint-space step per kinematic tick, rad.",
                         between(0.0, math.pi, "rad", open_lo=True))
    leash: float = key(0.15, "Largest distance of the joint reference from the measured posture, rad.",
                       between(0.0, 2 * math.pi, "rad", open_lo=True))
    gain_floor: float = key(0.05, "Smallest task-space gain of a unit joint step, as a fraction of the arm length per rad.",
                            above(0.0))
    success_tol: float = key(0.01, "Reaching succeeds within this fraction of the arm length.",
                             between(0.0, 1.0, open_lo=True, open_hi=True))
    time_limit_s: float = key(4.0, "A reach that has not succeeded by then fails.", between(0.0, 3600.0, "s", open_lo=True))
    stagnation_s: float = key(0.5, "Window over which a reach must make progress ...", above(0.0, "s"))
    stagnation_frac: float = key(0.001, "... of at least this fraction of the arm length, or it fails as stagnant.",
                                 between(0.0, 1.0))


@dataclass(frozen=True)
class TrackingConfig(Section):
    """Tracking a capture (``dsmc run``): the outer loop's step law and the via-point schedule (dsmc.md 2.5)."""

    PATH = "track.tracking"
    bandwidth_hz: float = key(12.0, "PID (sensory loop) or computed-torque (planned loop) bandwidth, Hz: captured "
                                    "gestures are faster than the benchmark's reaches.", above(0.0, "Hz"))
    v_max: float = key(6.0, "Task-space speed cap, m/s (a waving hand reaches 4-5 m/s).",
                       between(0.0, 100.0, "m/s", open_lo=True))
    eta_max: float = key(0.3, "Largest joint step per kinematic tick, rad.", between(0.0, math.pi, "rad", open_lo=True))
    leash: float = key(0.6, "Largest distance of the reference from the measured posture, rad.",
                       between(0.0, 2 * math.pi, "rad", open_lo=True))
    gain_floor: float = key(0.05, "Smallest task-space gain of a unit joint step, as a fraction of the arm length per rad.",
                            above(0.0))
    lead_s: float = key(0.1, "Each target is aimed at this much before its captured time, which cancels the loop's own "
                             "delay (PID and prefilter).", between(0.0, 1.0, "s"))
    via_radius_rel: float = key(0.02, "The next target becomes active when the end point is within this fraction of the "
                                      "arm length of the current one (dsmc.md 2.5).",
                                between(0.0, 1.0, "(fraction of the arm length)", open_lo=True, open_hi=True))
    late_s: float = key(0.1, "...or when the current target's time is this many seconds past.", between(0.0, 60.0, "s"))
    min_time_to_go_s: float = key(0.05, "Speed towards a target = distance / max(time left, this), capped at v_max, so "
                                        "the captured timing is kept.", between(0.0, 60.0, "s", open_lo=True))


@dataclass(frozen=True)
class PlanConfig(Section):
    """The planned loop (``track.loop = planned``, pipeline/sim/plan.py): the outer loop run ahead on the kinematics."""

    PATH = "track.plan"
    iters: int = key(10, "Most outer-loop steps per sample of the target path.",
                     Rule(lambda v: 1 <= v <= 1000, "must be in [1, 1000]"))
    every: int = key(2, "Kinematic ticks per sample of the planned path (2: 50 Hz at the default 100 Hz ticks), "
                        "which the body follows as a cubic spline: the path is low-passed at cutoff_hz anyway, and "
                        "planning at half the rate halves the DSMC's planning with the bundled samples' wrist errors "
                        "within 0.11 percentage point.", Rule(lambda v: 1 <= v <= 10, "must be in [1, 10]"))
    warm_start: float = key(0.8, "Each sample starts from the last sample's posture moved on by this share of the "
                                 "last sample's joint step, where that brings the hand closer to the new target "
                                 "(0 disables it): fewer map queries per sample.", between(0.0, 1.0))
    tol_rel: float = key(0.001, "A sample is reached within this fraction of the arm length.",
                         between(0.0, 0.5, "(fraction of the arm length)", open_lo=True))
    posture_k: float = key(0.1, "Pull towards the middle of the joint ranges before each sample, as a fraction of a "
                                "radian (0 disables it).", between(0.0, 1.0, "rad"))
    cutoff_hz: float = key(12.0, "Zero-phase low-pass cutoff of the joint path, Hz (0 disables it).",
                           at_least(0.0, "Hz", " (0 disables it)"))
    orientation_gain: float = key(1.0, "Hand orientation task (second priority, where the capture has it): the share "
                                       "of its error each step asks to correct (0 disables the task).",
                                  between(0.0, 1.0))
    swivel_gain: float = key(1.0, "Elbow swivel task (third priority, where the capture has it): the share of its "
                                  "error each step asks to correct (0 disables the task).", between(0.0, 1.0))
    orientation_tol_deg: float = key(2.0, "A sample's hand orientation is reached within this angle, degrees.",
                                     between(0.0, 180.0, "degrees", open_lo=True))
    swivel_tol_deg: float = key(2.0, "A sample's elbow swivel is reached within this angle, degrees.",
                                between(0.0, 180.0, "degrees", open_lo=True))
    secondary_lambda: float = key(0.05, "Damping of the orientation and swivel tasks' pseudo-inverses, rad.",
                                  at_least(0.0, "rad"))
    secondary_max_step: float = key(0.05, "Largest joint step of the orientation and swivel tasks per iteration, rad "
                                          "(their leak into the hand position through a learned null space grows with it).",
                                    between(0.0, math.pi, "rad", open_lo=True))


@dataclass(frozen=True)
class JacobianConfig(Section):
    """The analytic baseline's direction provider: damped least squares + null-space limit avoidance (dsmc.md 2.7)."""

    PATH = "track.jacobian"
    dls_lambda: float = key(0.03, "Damping of the damped-least-squares Jacobian inverse, metres.", at_least(0.0, "m"))
    nullspace_k: float = key(0.5, "Weight of the null-space joint-limit avoidance term (0 disables it).", at_least(0.0))


@dataclass(frozen=True)
class DSMCConfig(Section):
    """The DSMC's direction provider: the learned map (section learn) queried in the Jacobian's place."""

    PATH = "track.dsmc"
    search_eps: float = key(
        0.5, "Map queries: approximate kd-tree search, the K-th neighbour within (1 + eps) of the true one (0 is exact; "
             "0.5 halves a controller's query and leaves its pointing as exact, ``dsmc bench map``).", at_least(0.0))
    local_neighbors: int = key(60, "Hand orientation and swivel tasks: the explored postures nearest the current one "
                                   "whose sensed hand frame and swivel are regressed into a local Jacobian "
                                   "(pipeline/sim/body_schema.py).", Rule(lambda v: 10 <= v <= 10_000, "must be in [10, 10000]"))
    refine: bool = key(False, "Turn each map answer's hand motion onto the asked direction with the body schema's learned "
                              "position Jacobian (a local regression on the explored end points; no analytic Jacobian): a "
                              "robot whose gain differs much between directions (README, robots).")


FOLLOW_CHANNELS = ("hand_orientation", "swivel", "torso", "head", "fingers")
"""The channels ``track.follow`` may name."""


@dataclass(frozen=True)
class TrackConfig(Section):
    """Stage 5: the simulation and the control loops shared by the DSMC and the analytic baseline (dsmc.md section 2)."""

    PATH = "track"
    dt: float = key(0.001, "Physics and PID time step, seconds (1 kHz).",
                    between(0.0, 0.01, "s (at least 100 Hz physics)", open_lo=True))
    kin_every: int = key(10, "Physics steps per kinematic tick of the outer loop (10 gives 100 Hz).",
                         Rule(lambda v: 1 <= v <= 1000, "must be in [1, 1000] physics steps"))
    max_joint_velocity: float = key(100.0, "A driven joint's speed (rad/s) beyond which the simulation counts as diverged (the "
                                           "passive fingers' states need only stay finite).",
                                    above(0.0, "rad/s"))
    loop: Literal["planned", "sensory"] = key(
        "planned", "Tracking a capture: planned runs the outer loop ahead on the character's kinematics (an internal "
                   "model) and the body follows the smoothed joint path by computed torque; sensory is the paper's "
                   "loop, the map queried at the measured posture through the dynamics (see pipeline/sim/plan.py).")
    dynamics: Literal["model", "learned", "pid"] = key(
        "model", "What the controllers know of the body's dynamics, in both loops: model is DART's (computed torque "
                 "with its mass matrix, Coriolis and gravity forces in the planned loop; PID gains from the mass "
                 "matrix's diagonal and DART's gravity torques in the sensory loop); learned is a feed-forward learned "
                 "from the character's own motor babbling (static torque, inertia) plus PIDs whose gains come from the "
                 "identified inertias; pid is those PIDs alone, the paper's inversion of the dynamics (see "
                 "pipeline/sim/dynamics.py and the README's ablation).")
    follow: tuple[str, ...] = key(
        FOLLOW_CHANNELS, "Retargeted channels the character follows besides the hand paths, where the capture has "
                         "them: hand_orientation, swivel (the arms' lower-priority tasks), torso, head (the waist and "
                         "neck), fingers (the finger joints, planned loop). Empty: the hand paths alone, the rest at its neutral posture; every channel found is "
                         "measured either way (README, The whole upper body's posture).",
        distinct(FOLLOW_CHANNELS, allow_empty=True))
    trunk_cutoff_hz: float = key(
        2.0, "Zero-phase low-pass cutoff of the torso and head targets, Hz (0 disables it): the waist carries the "
             "arms and the head, and a faster trunk asks for more than its torque limits (at 4 Hz a tennis "
             "serve's trunk saturates the waist and neck and the simulation diverges).",
        at_least(0.0, "Hz", " (0 disables it)"))
    finger_cutoff_hz: float = key(
        6.0, "Zero-phase low-pass cutoff of the finger angle targets, Hz (0 disables it).",
        at_least(0.0, "Hz", " (0 disables it)"))
    pid: PIDConfig = section(PIDConfig)
    reach: ReachConfig = section(ReachConfig)
    tracking: TrackingConfig = section(TrackingConfig)
    plan: PlanConfig = section(PlanConfig)
    jacobian: JacobianConfig = section(JacobianConfig)
    dsmc: DSMCConfig = section(DSMCConfig)

    def _check(self) -> None:
        nyq = 0.5 / self.dt
        for loop in (self.reach, self.tracking):
            if not loop.bandwidth_hz < nyq:
                raise ConfigError("config", f"{loop.PATH}.bandwidth_hz: must be in (0, {nyq:g}) Hz (below half the "
                                            f"physics rate), got {loop.bandwidth_hz!r}")


@dataclass(frozen=True)
class LearnConfig(Section):
    """How the sensory-motor map is learned by exploring the character's own arm (dsmc.md section 4)."""

    PATH = "learn"
    learner: Literal["naive", "active"] = key(
        "active", "naive: the paper's joint-space novelty test (section 4.1); active: the sensory-space novelty test "
                  "(section 4.2 A) with joint-limit-aware exploration.")
    samples: int = key(20000, "Samples p to store in the map (the paper's naive learner needs about 60k; the active one "
                              "does as well with 20k, see README).", Rule(lambda v: 1 <= v <= 10_000_000, "must be in [1, 10000000]"))
    seed: int = key(0, "Seed of the exploration (random postures and joint steps); one seed always gives the same map.",
                    Rule(lambda v: 0 <= v < 2**63, "must be in [0, 2^63)"))
    side: Literal["left", "right"] = key(
        "right", "The arm the map is learned on; the other arm reuses it with the query direction mirrored (y -> -y).")
    step_rad: float = key(0.01, "Length r of the small exploratory joint step, rad (also the active learner's probe "
                                "along the map's answer).", between(0.0, 0.5, "rad", open_lo=True))
    eps_start: float = key(1.0, "Naive: novelty chord epsilon_0 at the first sample (chord between unit joint "
                                "directions; 1.0 is about 58 deg).", above(0.0))
    eps_min: float = key(0.3, "Naive: the schedule epsilon_i = max(eps_min, eps_start * (1 - i/p)^0.5) never goes below "
                              "this chord.", between(0.0, 2.0, "(a chord between unit vectors)"))
    eps_sensory_deg: float = key(20.0, "Active: store a candidate when the map's own step moves the hand more than this "
                                       "many degrees off its direction.", between(0.0, 180.0, "degrees", open_lo=True, open_hi=True))
    n_neighbors: int = key(40, "K, the neighbours each map query averages (the paper asks for at least 40); the first K "
                               "samples are always stored.", Rule(lambda v: 1 <= v <= 10_000, "must be in [1, 10000]"))
    taper: float = key(2.0, "Kernel taper c: the K-th neighbour weighs exp(-c) relative to a sample on the query (0 is a "
                            "plain K-NN mean).", at_least(0.0))
    state_scale: float = key(1.0, "Weight a_y of the joint angles in the neighbour metric, 1/rad.", above(0.0))
    sensory_scale: float = key(1.0, "Weight a_s of the unit direction in the neighbour metric (chord between directions, "
                                    "about the angle in rad).", above(0.0))
    min_acceptance: float = key(0.01, "Active: when fewer than this share of 1000 candidates is stored, the threshold "
                                      "shrinks by 0.85 (down to 2 deg).", between(0.0, 1.0, open_hi=True))
    max_candidates_factor: int = key(40, "Active: give up, with a warning, after samples x this many candidates (when "
                                         "eps_sensory_deg makes acceptance too rare).", Rule(lambda v: v >= 1, "must be at least 1"))


@dataclass(frozen=True)
class RetargetConfig(Section):
    """Stage 2: each captured hand path in the character's torso-fixed frame, fitted to its arm (dsmc.md 6.2),
    and the upper body's other channels (swivel, hand orientation, torso, head)."""

    PATH = "retarget"
    hand_path: Literal["scaled", "chained"] = key(
        "scaled", "How the hand path fits the character: scaled (the captured end point about the shoulder, times "
                  "the character's arm length over the capture's) or chained (the captured bone directions chained "
                  "from the character's shoulder with its own bone lengths).")
    end: Literal["auto", "hand", "wrist"] = key(
        "auto", "Captured point that the character's end point follows: hand (where the capture has one), wrist, or "
                "auto (hand, else wrist).")
    torso_frame: bool = key(True, "Remove whole-body motion (walking, turning): paths relative to a torso frame from "
                                  "both shoulders (and pelvis or spine when present).")
    reach_fraction: float = key(0.97, "Targets farther from the shoulder than this fraction of the character's arm "
                                      "length are pulled back to it (and counted).", between(0.0, 1.0, open_lo=True))
    max_gap_s: float = key(0.1, "Gaps up to this long are interpolated linearly; longer ones split the path into "
                                "separately tracked segments.", at_least(0.0, "s"))
    min_segment_s: float = key(0.25, "Segments shorter than this (after splitting at long gaps) are dropped, with a "
                                     "warning.", at_least(0.0, "s"))


@dataclass(frozen=True)
class SubsampleConfig(Section):
    """Stage 3: adaptive sub-sampling of each path into via-point targets (dsmc.md 5.2, DPPLA-style)."""

    PATH = "subsample"
    tolerance_rel: float = key(0.01, "Largest synchronous Euclidean distance between the path and its piecewise-linear "
                                     "reconstruction, fraction of the arm length.",
                               between(0.0, 1.0, "(fraction of the arm length)", open_lo=True, open_hi=True))
    lowpass_hz: float = key(8.0, "Zero-phase Butterworth low-pass applied before sub-sampling, Hz (0 disables it).",
                            at_least(0.0, "Hz", " (0 disables it)"))
    lowpass_order: int = key(4, "Order of that filter (applied forwards and backwards, so the response is of twice "
                                "this order).", Rule(lambda v: 1 <= v <= 10, "must be in [1, 10]"))
    max_segment_s: float = key(1.0, "Longest time between two targets, s; it also bounds the search, which keeps the "
                                    "cost linear in the capture's length.", between(0.0, 60.0, "s", open_lo=True))


@dataclass(frozen=True)
class RunConfig(Section):
    """`dsmc run`: the whole pipeline per capture."""

    PATH = "run"
    methods: tuple[str, ...] = key(("dsmc", "jacobian"), "Controllers tracked on the same targets: dsmc (learned map) "
                                                         "and jacobian (analytic baseline).", distinct(RUN_METHODS))
    record_hz: float = key(200.0, "Rate at which joint states, torques and end points are recorded, Hz.", above(0.0, "Hz"))
    body_hz: float = key(30.0, "Rate at which body transforms are recorded (for Foxglove and the videos), Hz.",
                         above(0.0, "Hz"))
    max_duration_s: float | None = key(None, "Track at most this much of each capture (from its start), s; null tracks "
                                             "all of it.", optional(above(0.0, "s")))
    time_limit_factor: float = key(10.0, "A capture still running after this many times its duration, plus "
                                         "time_limit_base_s, is stopped and recorded as failed.", above(0.0))
    time_limit_base_s: float = key(60.0, "The fixed part of each capture's time limit, s (start-up; learning the map is "
                                         "done before).", above(0.0, "s"))


@dataclass(frozen=True)
class VideoConfig(Section):
    """Stage 6: the rendered video of each capture (drawn from the recorded body transforms)."""

    PATH = "video"
    enabled: bool = key(True, "Render a video per capture in dsmc run and dsmc report (false: plots and pages only).")
    fps: float = key(30.0, "Frames per second; the video keeps the capture's own timing.", between(0.0, 240.0, open_lo=True))
    width: int = key(1280, "Frame width, pixels.", even(160, 7680))
    height: int = key(720, "Frame height, pixels.", even(120, 4320))
    azimuth_deg: float = key(35.0, "Camera yaw about the world Z axis; 0 looks at the character's front (it faces +X).",
                             Rule(_finite, "must be finite"))
    elevation_deg: float = key(12.0, "Camera elevation above the horizontal, degrees.", between(-80.0, 80.0))
    fov_deg: float = key(35.0, "Camera vertical field of view, degrees.", between(5.0, 120.0))
    method: Literal["dsmc", "jacobian"] = key("dsmc", "Which simulated character is drawn (the other method's end-point "
                                                      "path is drawn too).")
    formats: tuple[str, ...] = key(VIDEO_FORMATS, "Containers written: webm (VP9) and mp4 (H.264); both play in browsers.",
                                   distinct(VIDEO_FORMATS))


EXPORT_FORMATS = ("bvh", "csv", "mot")
"""What ``export.formats`` may name: the BVH, the joint-angle CSV, the OpenSim .mot."""


@dataclass(frozen=True)
class ExportConfig(Section):
    """Stage 6: the simulated motion as files for other tools, per capture and method in ``<capture>/export/``."""

    PATH = "export"
    enabled: bool = key(False, "Export every method's motion in dsmc run as well; off, dsmc export RUN_DIR writes the "
                               "same files later from track.npz, without simulating (they are a third of a run's output).")
    formats: tuple[str, ...] = key(EXPORT_FORMATS, "Files written: bvh (the character's skeleton and motion, for "
                                                   "animation tools), csv (time and one column per DoF), mot "
                                                   "(the same table as an OpenSim Storage file).",
                                   distinct(EXPORT_FORMATS))
    up_axis: Literal["y", "z"] = key("y", "The BVH's up axis: y, as animation tools expect (x stays forward), or z (the pipeline's own frame).")
    units: Literal["cm", "m", "mm", "inch"] = key("cm", "The BVH's length unit.")
    rate_hz: float | None = key(None, "Frames per second of every export; null: the capture's own rate.",
                                optional(between(0.0, 10_000.0, "Hz", open_lo=True)))
    angles: Literal["deg", "rad"] = key("deg", "The CSV's angle unit (the .mot is in degrees, as OpenSim's motions are; "
                                               "translations are in metres in both).")


@dataclass(frozen=True)
class ExperimentConfig(Section):
    """Switches that exist for experiments and ablations, not for ordinary use."""

    PATH = "experiment"
    dsmc_gain: Literal["online", "map"] = key(
        "online", "DSMC step size from the task-space gain measured online (dsmc.md 2.2 step 5), or from the map's "
                  "stored gains (which the null-space part of random exploration biases low: 2-4 times the reach "
                  "failures).")


SECTIONS: dict[str, type[Section]] = {
    "ingest": IngestConfig,
    "landmarks": LandmarksConfig,
    "character": CharacterConfig,
    "track": TrackConfig,
    "learn": LearnConfig,
    "retarget": RetargetConfig,
    "subsample": SubsampleConfig,
    "run": RunConfig,
    "video": VideoConfig,
    "export": ExportConfig,
    "experiment": ExperimentConfig,
}
"""The top-level sections, by name."""


@dataclass(frozen=True)
class Config:
    """The resolved config: one frozen section per stage (each checked when made)."""

    ingest: IngestConfig = field(default_factory=IngestConfig)
    landmarks: LandmarksConfig = field(default_factory=LandmarksConfig)
    character: CharacterConfig = field(default_factory=CharacterConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    learn: LearnConfig = field(default_factory=LearnConfig)
    retarget: RetargetConfig = field(default_factory=RetargetConfig)
    subsample: SubsampleConfig = field(default_factory=SubsampleConfig)
    run: RunConfig = field(default_factory=RunConfig)
    video: VideoConfig = field(default_factory=VideoConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)

    def __post_init__(self) -> None:
        top = 1.0 / self.track.dt
        for name in ("record_hz", "body_hz"):
            v = getattr(self.run, name)
            if not v <= top:
                raise ConfigError("config", f"run.{name}: must be in (0, {top:g}] Hz (the physics rate), got {v!r}")

    def to_json(self) -> dict[str, Any]:
        return {name: _plain(dataclasses.asdict(getattr(self, name))) for name in SECTIONS}

    def digest(self) -> str:
        """sha256 of the resolved config, stable across key order (it goes into every manifest)."""
        blob = json.dumps(self.to_json(), sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()


def _plain(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


# Old key names: one line naming the new one (keys renamed when `track` was nested by concern).
_RENAMED = {
    **{f"track.{k}": f"track.pid.{k}" for k in ("inertia_floor", "gain_schedule_every", "reference_weight",
                                                "gravity_compensation")},
    **{f"track.{k}": f"track.reach.{k}" for k in ("bandwidth_hz", "v_max", "k_e", "eta_max", "leash", "gain_floor",
                                                  "success_tol", "time_limit_s", "stagnation_s", "stagnation_frac")},
    **{f"track.tracking_{k}": f"track.tracking.{k}" for k in ("bandwidth_hz", "v_max", "eta_max", "leash")},
    "track.tracking_lead_s": "track.tracking.lead_s",
    **{f"track.{k}": f"track.tracking.{k}" for k in ("via_radius_rel", "late_s", "min_time_to_go_s")},
    **{f"track.plan_{k}": f"track.plan.{k}" for k in ("iters", "tol_rel", "posture_k", "cutoff_hz")},
    "track.dls_lambda": "track.jacobian.dls_lambda",
    "track.nullspace_k": "track.jacobian.nullspace_k",
    "track.dsmc_search_eps": "track.dsmc.search_eps",
    "track.dsmc_gain": "experiment.dsmc_gain",
    "retarget.spike_speed_mps": "landmarks.spike_speed_mps",
    "retarget.freeze_s": "landmarks.freeze_s",
}
_REMOVED = {
    "track.controller": "dsmc run tracks every method of run.methods; dsmc bench reach takes --controller",
    "learn.batch": "it only chunked the learner's queries, which never changes the map",
    "learn.limit_aware": "the active learner always explores limit-aware",
}


# ---------------------------------------------------------------------------------------------
# Checking values against their declared types
# ---------------------------------------------------------------------------------------------


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if tp is type(None):
        return "null"
    if origin in (tuple, Sequence):
        return "a list"
    if origin in (Mapping, dict):
        return "a mapping"
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, name: str) -> Any:
    """``value`` in the field's type (ints become floats for a float key), or ConfigError naming ``name``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    bad = ConfigError("config", f"{name}: expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        if value in args and not isinstance(value, bool):
            return value
        raise bad
    if origin in (typing.Union, types.UnionType):
        for a in args:
            try:
                return _coerce(value, a, name)
            except ConfigError:
                continue
        raise bad
    if tp is type(None):
        if value is None:
            return None
        raise bad
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise bad
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise bad
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise bad
    if tp is str:
        if isinstance(value, str):
            return value
        raise bad
    if origin in (tuple, Sequence):
        if isinstance(value, str) or not isinstance(value, (list, tuple)):
            raise bad
        item = args[0] if args else Any
        return tuple(v if item is Any else _coerce(v, item, f"{name}[{i}]") for i, v in enumerate(value))
    if origin in (Mapping, dict):
        if not isinstance(value, Mapping):
            raise bad
        kt, vt = args if args else (str, Any)
        return {_coerce(k, kt, f"{name} key"): _coerce(v, vt, f"{name}.{k}") for k, v in value.items()}
    return value


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------


def read_yaml(path: Path, kind: str = "config", top: str = "the top level must be a mapping of sections") -> dict[str, Any]:
    """A YAML file whose top level is a mapping; every problem is a one-line ConfigError naming ``path``."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(path, f"no such {kind} file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(path, f"cannot read {kind} ({exc})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(path, f"invalid YAML{at}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(path, top)
    return data


def parse_override(text: str) -> tuple[tuple[str, ...], Any]:
    """``"track.tracking.v_max=5"`` -> ``(("track", "tracking", "v_max"), 5.0)``; the value is parsed as YAML."""
    if "=" not in text:
        raise ConfigError("--set", f"{text!r}: expected section.key=value")
    dotted, raw = text.split("=", 1)
    parts = tuple(p.strip() for p in dotted.strip().split("."))
    if len(parts) < 2 or not all(parts):
        raise ConfigError("--set", f"{text!r}: expected section.key=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    return parts, value


Check = Callable[["Config"], None]
"""A check of a loaded config by the module that owns a registry (landmark presets, characters): it raises
ConfigError(``"config"``, ``"<dotted key>: <why>"``), which ``load_config`` attributes to where the key was set."""


def load_config(path: str | Path | None = None, overrides: Sequence[str] = (), checks: Iterable[Check] = ()) -> Config:
    """Resolve the config: the declared defaults, then the YAML file (if any), then ``--set`` overrides.

    Every error is one ConfigError naming the key and the file or ``--set`` flag it came from; an old key
    name names its new one. ``checks`` run on the result (see :data:`Check`).
    """
    merged: dict[str, Any] = {}
    origin: dict[str, str] = {}

    def put(parts: Sequence[str], value: Any, where: str) -> None:
        node = merged
        for p in parts[:-1]:
            nxt = node.get(p)
            if not isinstance(nxt, dict):
                nxt = node[p] = {}
            node = nxt
        node[parts[-1]] = value
        origin[".".join(parts)] = where

    def flatten(prefix: tuple[str, ...], values: Mapping[str, Any], where: str) -> None:
        for k, v in values.items():
            parts = (*prefix, str(k))
            # A nested section given as a mapping is merged key by key (a later file or --set changes one key).
            if isinstance(v, dict) and _is_section(_field_type(parts)):
                flatten(parts, v, where)
            else:
                put(parts, v, where)

    if path is not None:
        path = Path(path)
        data = read_yaml(path)
        for name, values in data.items():
            if name not in SECTIONS:
                raise ConfigError(path, f"unknown section {name!r}; valid sections: {', '.join(SECTIONS)}")
            if values is None:
                continue
            if not isinstance(values, dict):
                raise ConfigError(path, f"section {name!r} must be a mapping")
            flatten((name,), values, str(path))
    for text in overrides:
        parts, value = parse_override(text)
        if parts[0] not in SECTIONS:
            raise ConfigError("--set", f"unknown section {parts[0]!r}; valid sections: {', '.join(SECTIONS)}")
        if isinstance(value, dict) and _is_section(_field_type(parts)):
            flatten(parts, value, f"--set {text}")
        else:
            put(parts, value, f"--set {text}")

    def where(name: str) -> str:
        # The key's own origin, else that of the nearest enclosing key set as a whole.
        parts = name.split(".")
        for n in range(len(parts), 0, -1):
            w = origin.get(".".join(parts[:n]))
            if w is not None:
                return w
        return "config"

    try:
        cfg = Config(**{name: _build(cls, merged.get(name, {}), where) for name, cls in SECTIONS.items()})
        for check in checks:
            check(cfg)
    except ConfigError as exc:
        if exc.where != "config":
            raise
        raise ConfigError(where(exc.reason.split(":", 1)[0]), exc.reason) from None
    return cfg


def _field_type(parts: Sequence[str]) -> Any:
    """The declared type at a dotted path (None where there is no such key)."""
    tp: Any = SECTIONS.get(parts[0])
    for p in parts[1:]:
        if not _is_section(tp):
            return None
        tp = _hints(tp).get(p)
    return tp


def _build(cls: type[Section], values: Mapping[str, Any], where: Callable[[str], str]) -> Any:
    """``cls(**values)``, nested sections built first; unknown, renamed and removed keys are errors."""
    hints = _hints(cls)
    valid = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    kwargs = {}
    for k, v in values.items():
        name = f"{cls.PATH}.{k}"
        if k not in valid:
            if name in _RENAMED:
                raise ConfigError(where(name), f"{name} is now {_RENAMED[name]}")
            if name in _REMOVED:
                raise ConfigError(where(name), f"{name} was removed: {_REMOVED[name]}")
            raise ConfigError(where(name), f"unknown key {name}; valid keys in [{cls.PATH}]: {', '.join(valid)}")
        tp = hints[k]
        if _is_section(tp):
            if not isinstance(v, Mapping):
                raise ConfigError(where(name), f"{name} must be a mapping of keys ({', '.join(f.name for f in dataclasses.fields(tp))})")
            v = _build(tp, v, where)
        kwargs[k] = v
    return cls(**kwargs)


def build_dataclass(cls: type, values: Mapping[str, Any], where: str | Path, prefix: str) -> Any:
    """``cls(**values)`` for a plain dataclass read from a file (a character YAML), every key and type
    checked: an unknown key or a wrong type is one ConfigError naming ``where`` and ``prefix.key``."""
    hints = _hints(cls)
    valid = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for k, v in values.items():
        if k not in valid:
            raise ConfigError(where, f"unknown key {prefix}.{k}; valid keys in [{prefix}]: {', '.join(valid)}")
        try:
            kwargs[k] = _coerce(v, hints[k], f"{prefix}.{k}")
        except ConfigError as exc:
            raise ConfigError(where, exc.reason) from None
    return cls(**kwargs)


# ---------------------------------------------------------------------------------------------
# Documentation
# ---------------------------------------------------------------------------------------------

_HEADER = """\
# Every config key of the dsmc pipeline, with its default and meaning: generated by `dsmc config --doc`
# from the declarations in pipeline/config.py (tests/test_config.py keeps this file equal to them).
# A config file names only what it changes; pass it with --config FILE, or change one key with
# --set section.key=value (nested: --set track.tracking.v_max=5). Unknown keys and bad values are errors.
"""


def describe() -> str:
    """Every section and key with its default and doc, as commented YAML (``dsmc config --doc``)."""
    lines = [_HEADER.rstrip("\n")]

    def emit(cls: type, indent: str) -> None:
        for f in dataclasses.fields(cls):
            tp = _hints(cls)[f.name]
            if _is_section(tp):
                lines.append(f"{indent}{f.name}:  # {f.metadata['doc']}")
                emit(tp, indent + "  ")
                continue
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
            shown = yaml.safe_dump(_plain(default), default_flow_style=True, width=10_000).strip()
            if shown.endswith("..."):
                shown = shown[:-3].strip()
            lines.append(f"{indent}{f.name}: {shown}  # {f.metadata['doc']}")

    for name, cls in SECTIONS.items():
        lines.append("")
        lines.append(f"{name}:  # {' '.join((cls.__doc__ or '').split())}")
        emit(cls, "  ")
    return "\n".join(lines) + "\n"
