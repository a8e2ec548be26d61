"""YAML config -> frozen dataclasses, one section per stage; unknown keys and wrong types are errors.

The schema is the dataclasses below: every field has a default and a one-line docstring (the
string literal after it), so ``IngestConfig()`` is always valid and ``dsmc config`` can print the
documentation. ``load_config`` merges, in order: the built-in defaults, ``configs/default.yaml`` (or
``--config FILE``), then each ``--set section.key=value``.
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import inspect
import json
import math
import textwrap
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from pipeline.errors import ConfigError

UNITS = ("auto", "m", "cm", "mm", "inch", "cmu")
"""Length units a file may be read in. ``cmu`` is the CMU ASF unit (inch / 0.45, 5.64 cm)."""


@dataclass(frozen=True)
class IngestConfig:
    """How capture files are read into canonical captures."""

    units: Literal["auto", "m", "cm", "mm", "inch", "cmu"] = "auto"
    """Length unit of the files' coordinates; auto: as stated by the file, else inferred from body size."""
    up_axis: Literal["auto", "x", "y", "z"] = "auto"
    """Up axis of the files' coordinates; auto: the format's convention or what the file states."""
    rate_hz: float | None = None
    """Frame rate to use instead of the file's (for files whose header lies); null keeps the file's."""
    drop_tpose: Literal["auto", "always", "never"] = "auto"
    """Drop a leading T-pose frame (CMU BVH conversions add one): auto detects it."""
    c3d_timeout_s: float = 120.0
    """Seconds one C3D parser process may take before it is stopped (a fallback parser gets its own)."""
    c3d_fallback: bool = True
    """Retry with the pure-Python c3d package where ezc3d rejects a file."""
    max_memory_mb: int = 4096
    """Ceiling on an isolated parser process's address space, MiB; the worker sets a lower one sized from the file."""
    require_landmarks: bool = True
    """Fail a capture that lacks the arm landmarks (shoulder, elbow, wrist) for at least one side."""
    mcap_topics: tuple[str, ...] = ()
    """MCAP topics (or TF child frames) to read; empty reads every supported one."""


@dataclass(frozen=True)
class LandmarksConfig:
    """How capture point names map to the shoulder/elbow/wrist/hand landmarks that later stages use."""

    preset: str = "auto"
    """Landmark preset name (see ``dsmc landmarks``), or auto: the first preset that matches."""
    mapping: Mapping[str, str] = field(default_factory=dict)
    """User mapping, landmark -> point name or 'A+B' (mean of points); it overrides the preset."""


@dataclass(frozen=True)
class CharacterConfig:
    """Which simulated character to build."""

    name: str = "default"
    """Character YAML: a name in configs/characters (default, paper6dof, ...) or a path to one."""
    height_m: float | None = None
    """Body height in metres that scales the anthropometric segments; null keeps the YAML's."""


@dataclass(frozen=True)
class TrackConfig:
    """The control loop shared by the DSMC and the analytic baseline (dsmc.md section 2)."""

    controller: Literal["jacobian", "dsmc"] = "dsmc"
    """Direction provider of the outer loop: dsmc (the learned map, section learn) or jacobian (the analytic baseline: damped least squares + null-space limit avoidance)."""
    dt: float = 0.001
    """Physics and PID time step, seconds (1 kHz)."""
    kin_every: int = 10
    """Physics steps per kinematic tick of the outer loop (10 gives 100 Hz)."""
    bandwidth_hz: float = 4.0
    """PID bandwidth: a triple real pole at -2*pi*bandwidth per joint."""
    inertia_floor: float = 0.002
    """Smallest effective joint inertia (kg m^2) used to derive gains, for light distal joints."""
    gain_schedule_every: int = 10
    """Re-derive the PID gains from the current posture's inertia every this many kinematic ticks (10: at 10 Hz; 0: never, the gains of each reach's start posture). Each costs the whole body's mass matrix, which also leaves the next ticks' caches colder."""
    reference_weight: float = 0.5
    """PID proportional setpoint weight b (derivative on the measurement), as a reference prefilter: 1 is a plain PID (about 20% step overshoot), 0.5 settles a step in about 4/omega without overshoot."""
    gravity_compensation: bool = True
    """Add DART's gravity torques to the PID; false gives the paper-faithful PID-only run."""
    v_max: float = 1.0
    """Task-space speed cap of the step law, m/s."""
    k_e: float = 6.0
    """Task-space P gain of the step law, 1/s (v_des = min(v_max, k_e * distance))."""
    eta_max: float = 0.05
    """Largest joint-space step per kinematic tick, rad."""
    leash: float = 0.15
    """Largest distance of the joint reference from the measured posture, rad."""
    gain_floor: float = 0.05
    """Smallest task-space gain of a unit joint step, as a fraction of the arm length per rad."""
    dls_lambda: float = 0.03
    """Damping of the damped-least-squares Jacobian inverse, metres."""
    nullspace_k: float = 0.5
    """Weight of the null-space joint-limit avoidance term (0 disables it)."""
    success_tol: float = 0.01
    """Reaching succeeds within this fraction of the arm length."""
    time_limit_s: float = 4.0
    """A reach that has not succeeded by then fails."""
    stagnation_s: float = 0.5
    """Window over which a reach must make progress ..."""
    stagnation_frac: float = 0.001
    """... of at least this fraction of the arm length, or it fails as stagnant."""
    dsmc_gain: Literal["online", "map"] = "online"
    """DSMC step size from the task-space gain measured online (dsmc.md 2.2 step 5), or from the map's stored gains (which the null-space part of random exploration biases low)."""
    dsmc_search_eps: float = 0.5
    """DSMC map queries: approximate kd-tree search, the K-th neighbour within (1 + eps) of the true one (0 is exact; 0.5 halves a controller's query and leaves its pointing as exact, ``dsmc bench map``; 1.0 is faster still and points as well on average, but its answers jump more from tick to tick, and the sensory loop tracks the bundled samples worse with it)."""
    tracking_bandwidth_hz: float = 12.0
    """Tracking a capture: PID bandwidth (replaces bandwidth_hz; captured gestures are faster than the benchmark's reaches)."""
    tracking_v_max: float = 6.0
    """Tracking a capture: task-space speed cap, m/s (replaces v_max; a waving hand reaches 4-5 m/s)."""
    tracking_eta_max: float = 0.3
    """Tracking a capture: largest joint step per tick, rad (replaces eta_max)."""
    tracking_leash: float = 0.6
    """Tracking a capture: largest distance of the reference from the measured posture, rad (replaces leash)."""
    tracking_lead_s: float = 0.1
    """Tracking a capture: each target is aimed at this much before its captured time, which cancels the loop's own delay (PID and prefilter)."""
    via_radius_rel: float = 0.02
    """Tracking: the next target becomes active when the end point is within this fraction of the arm length of the current one (dsmc.md 2.5)."""
    late_s: float = 0.1
    """Tracking: ...or when the current target's time is this many seconds past."""
    min_time_to_go_s: float = 0.05
    """Tracking: speed towards a target = distance / max(time left, this), capped at v_max, so the captured timing is kept."""
    max_joint_velocity: float = 100.0
    """Joint speed (rad/s) beyond which the simulation counts as diverged."""
    loop: Literal["planned", "sensory"] = "planned"
    """Tracking a capture: ``planned`` runs the outer loop ahead on the character's kinematics (an internal model: the end point of the commanded posture) and the body follows the smoothed joint path by computed torque; ``sensory`` is the paper's loop, the map queried at the measured posture through the dynamics (see pipeline/sim/plan.py)."""
    plan_iters: int = 10
    """Planned loop: most outer-loop steps per sample of the target path."""
    plan_tol_rel: float = 0.001
    """Planned loop: a sample is reached within this fraction of the arm length."""
    plan_posture_k: float = 0.1
    """Planned loop: pull towards the middle of the joint ranges before each sample, as a fraction of a radian (0 disables it)."""
    plan_cutoff_hz: float = 12.0
    """Planned loop: zero-phase low-pass cutoff of the joint path, Hz (0 disables it)."""


@dataclass(frozen=True)
class RetargetConfig:
    """Stage 2: each captured hand path in the character's shoulder frame, scaled to its arm (dsmc.md 6.2)."""

    end: Literal["auto", "hand", "wrist"] = "auto"
    """Captured point that the character's end point follows: hand (where the capture has one), wrist, or auto (hand, else wrist)."""
    torso_frame: bool = True
    """Remove whole-body motion (walking, turning): paths relative to a torso frame from both shoulders (and pelvis or spine when present)."""
    reach_fraction: float = 0.97
    """Targets farther from the shoulder than this fraction of the character's arm length are pulled back to it (and counted)."""
    max_gap_s: float = 0.1
    """Gaps up to this long are interpolated linearly; longer ones split the path into separately tracked segments."""
    min_segment_s: float = 0.25
    """Segments shorter than this (after splitting at long gaps) are dropped, with a warning."""
    spike_speed_mps: float = 10.0
    """A one-frame spike (teleporting marker): a sample that leaves both neighbours faster than this, m/s, while they stay close to each other, is made a gap (counted, with a warning)."""
    freeze_s: float = 1.0
    """A landmark point that stays exactly still for longer than this, s, while the others move, is reported as frozen (a warning; the data are kept)."""


@dataclass(frozen=True)
class SubsampleConfig:
    """Stage 3: adaptive sub-sampling of each path into via-point targets (dsmc.md 5.2, DPPLA-style)."""

    tolerance_rel: float = 0.01
    """Largest synchronous Euclidean distance between the path and its piecewise-linear reconstruction, fraction of the arm length."""
    lowpass_hz: float = 8.0
    """Zero-phase Butterworth low-pass applied before sub-sampling, Hz (0 disables it)."""
    lowpass_order: int = 4
    """Order of that filter (applied forwards and backwards, so the response is of twice this order)."""
    max_segment_s: float = 1.0
    """Longest time between two targets, s; it also bounds the search, which keeps the cost linear in the capture's length."""


@dataclass(frozen=True)
class RunConfig:
    """`dsmc run`: the whole pipeline per capture."""

    methods: tuple[str, ...] = ("dsmc", "jacobian")
    """Controllers tracked on the same targets: dsmc (learned map) and jacobian (analytic baseline)."""
    record_hz: float = 200.0
    """Rate at which joint states, torques and end points are recorded, Hz."""
    body_hz: float = 30.0
    """Rate at which body transforms are recorded (for Foxglove and the videos), Hz."""
    max_duration_s: float | None = None
    """Track at most this much of each capture (from its start), s; null tracks all of it."""
    time_limit_factor: float = 10.0
    """A capture still running after this many times its duration, plus time_limit_base_s, is stopped and recorded as failed."""
    time_limit_base_s: float = 60.0
    """The fixed part of each capture's time limit, s (start-up, learning the map is done before)."""


@dataclass(frozen=True)
class VideoConfig:
    """Stage 6: the rendered video of each capture (drawn from the recorded body transforms)."""

    enabled: bool = True
    """Render a video per capture in dsmc run and dsmc report (false: plots and pages only)."""
    fps: float = 30.0
    """Frames per second; the video keeps the capture's own timing."""
    width: int = 1280
    """Frame width, pixels."""
    height: int = 720
    """Frame height, pixels."""
    azimuth_deg: float = 35.0
    """Camera yaw about the world Z axis; 0 looks at the character's front (it faces +X)."""
    elevation_deg: float = 12.0
    """Camera elevation above the horizontal, degrees."""
    fov_deg: float = 35.0
    """Camera vertical field of view, degrees."""
    method: Literal["dsmc", "jacobian"] = "dsmc"
    """Which simulated character is drawn (the other method's end-point path is drawn too)."""
    formats: tuple[str, ...] = ("webm", "mp4")
    """Containers written: webm (VP9, plays in browsers) and mp4 (mp4v)."""


@dataclass(frozen=True)
class LearnConfig:
    """How the sensory-motor map is learned by exploring the character's own arm (dsmc.md section 4)."""

    learner: Literal["naive", "active"] = "active"
    """naive: the paper's joint-space novelty test (section 4.1); active: the sensory-space novelty test (section 4.2 A)."""
    samples: int = 20000
    """Samples p to store in the map (the paper's naive learner needs about 60k; the active one does as well with 20k, see README)."""
    seed: int = 0
    """Seed of the exploration (random postures and joint steps); one seed always gives the same map."""
    side: Literal["left", "right"] = "right"
    """The arm the map is learned on; the other arm reuses it with the query direction mirrored (y -> -y)."""
    step_rad: float = 0.01
    """Length r of the small exploratory joint step, rad (also the active learner's probe along the map's answer)."""
    eps_start: float = 1.0
    """Naive: novelty chord epsilon_0 at the first sample (chord between unit joint directions; 1.0 is about 58 deg)."""
    eps_min: float = 0.3
    """Naive: the schedule epsilon_i = max(eps_min, eps_start * (1 - i/p)^0.5) never goes below this chord."""
    eps_sensory_deg: float = 20.0
    """Active: store a candidate when the map's own step moves the hand more than this many degrees off its direction."""
    limit_aware: bool = True
    """Active: scale the step's joint j by (distance to its nearest limit) / (half its range) + 0.05, which learns limit avoidance."""
    n_neighbors: int = 40
    """K, the neighbours each map query averages (the paper asks for at least 40); the first K samples are always stored."""
    taper: float = 2.0
    """Kernel taper c: the K-th neighbour weighs exp(-c) relative to a sample on the query (0 is a plain K-NN mean)."""
    state_scale: float = 1.0
    """Weight a_y of the joint angles in the neighbour metric, 1/rad."""
    sensory_scale: float = 1.0
    """Weight a_s of the unit direction in the neighbour metric (chord between directions, about the angle in rad)."""
    min_acceptance: float = 0.01
    """Active: when fewer than this share of 1000 candidates is stored, the threshold shrinks by 0.85 (down to 2 deg)."""
    max_candidates_factor: int = 40
    """Active: give up, with a warning, after samples x this many candidates (when eps_sensory_deg makes acceptance too rare)."""
    batch: int = 2048
    """Candidates per forward-kinematics batch (speed only: the map is the same for any batch)."""


SECTIONS: dict[str, type] = {
    "ingest": IngestConfig,
    "landmarks": LandmarksConfig,
    "character": CharacterConfig,
    "track": TrackConfig,
    "learn": LearnConfig,
    "retarget": RetargetConfig,
    "subsample": SubsampleConfig,
    "run": RunConfig,
    "video": VideoConfig,
}
"""Config sections, by name. Each later stage adds its own."""


@dataclass(frozen=True)
class Config:
    """The resolved config: one frozen dataclass per section."""

    ingest: IngestConfig = field(default_factory=IngestConfig)
    landmarks: LandmarksConfig = field(default_factory=LandmarksConfig)
    character: CharacterConfig = field(default_factory=CharacterConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    learn: LearnConfig = field(default_factory=LearnConfig)
    retarget: RetargetConfig = field(default_factory=RetargetConfig)
    subsample: SubsampleConfig = field(default_factory=SubsampleConfig)
    run: RunConfig = field(default_factory=RunConfig)
    video: VideoConfig = field(default_factory=VideoConfig)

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


def field_docs(cls: type) -> dict[str, str]:
    """The docstring that follows each field in a dataclass's source (nerfstudio/tyro style)."""
    src = textwrap.dedent(inspect.getsource(cls))
    body = ast.parse(src).body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for prev, node in zip(body, body[1:], strict=False):
        if (
            isinstance(prev, ast.AnnAssign)
            and isinstance(prev.target, ast.Name)
            and isinstance(node, ast.Expr)
            and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, str)
        ):
            docs[prev.target.id] = " ".join(node.value.value.split())
    return docs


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


def _coerce(value: Any, tp: Any, where: str, key: str) -> Any:
    """Check ``value`` against annotation ``tp``; return it in the field's type or raise ConfigError."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    bad = ConfigError(where, f"{key}: expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        if value in args and not isinstance(value, bool):
            return value
        raise bad
    if origin in (typing.Union, types.UnionType):
        for a in args:
            try:
                return _coerce(value, a, where, key)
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
        return tuple(_coerce(v, item, where, f"{key}[{i}]") if item is not Any else v for i, v in enumerate(value))
    if origin in (Mapping, dict):
        if not isinstance(value, Mapping):
            raise bad
        kt, vt = args if args else (str, Any)
        return {
            _coerce(k, kt, where, f"{key} key"): _coerce(v, vt, where, f"{key}.{k}") for k, v in value.items()
        }
    return value


def build_section(cls: type, values: Mapping[str, Any], where: str, section: str) -> Any:
    """Make ``cls(**values)`` after checking every key and type; errors name the valid keys."""
    hints = typing.get_type_hints(cls)
    valid = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in values.items():
        if key not in hints:
            raise ConfigError(
                where, f"unknown key {section}.{key}; valid keys in [{section}]: {', '.join(valid)}"
            )
        kwargs[key] = _coerce(value, hints[key], where, f"{section}.{key}")
    return cls(**kwargs)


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


def parse_override(text: str) -> tuple[str, str, Any]:
    """``"ingest.units=cm"`` -> ``("ingest", "units", "cm")``; the value is parsed as YAML."""
    if "=" not in text:
        raise ConfigError("--set", f"{text!r}: expected section.key=value")
    dotted, raw = text.split("=", 1)
    parts = dotted.strip().split(".")
    if len(parts) != 2 or not all(parts):
        raise ConfigError("--set", f"{text!r}: expected section.key=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    return parts[0], parts[1], value


def load_config(path: str | Path | None = None, overrides: Sequence[str] = ()) -> Config:
    """Resolve the config: defaults, then the YAML file (if any), then ``--set`` overrides."""
    merged: dict[str, dict[str, Any]] = {name: {} for name in SECTIONS}
    origin: dict[tuple[str, str], str] = {}
    if path is not None:
        path = Path(path)
        data = read_yaml(path)
        for section, values in data.items():
            if section not in SECTIONS:
                raise ConfigError(
                    path, f"unknown section {section!r}; valid sections: {', '.join(SECTIONS)}"
                )
            if values is None:
                continue
            if not isinstance(values, dict):
                raise ConfigError(path, f"section {section!r} must be a mapping")
            for key, value in values.items():
                merged[section][str(key)] = value
                origin[(section, str(key))] = str(path)
    for text in overrides:
        section, key, value = parse_override(text)
        if section not in SECTIONS:
            raise ConfigError("--set", f"unknown section {section!r}; valid sections: {', '.join(SECTIONS)}")
        merged[section][key] = value
        origin[(section, key)] = f"--set {text}"
    sections = {}
    for name, cls in SECTIONS.items():
        values = merged[name]
        # Report a bad key against the place that supplied it (the file, or the --set flag).
        for key in values:
            where = origin.get((name, key), "config")
            build_section(cls, {key: values[key]}, where, name)
        sections[name] = build_section(cls, values, "config", name)
    _check_landmarks(sections["landmarks"], origin)
    cfg = Config(**sections)
    _check_ranges(cfg, origin)
    return cfg


def _check_landmarks(lm: LandmarksConfig, origin: Mapping[tuple[str, str], str]) -> None:
    # Late import: landmarks sits above config in the layering only for its preset table.
    from pipeline.landmarks import LANDMARKS, PRESET_NAMES

    if lm.preset != "auto" and lm.preset not in PRESET_NAMES:
        where = origin.get(("landmarks", "preset"), "config")
        raise ConfigError(where, f"landmarks.preset: unknown preset {lm.preset!r}; valid: auto, {', '.join(PRESET_NAMES)}")
    for key in lm.mapping:
        if key not in LANDMARKS:
            where = origin.get(("landmarks", "mapping"), "config")
            raise ConfigError(where, f"landmarks.mapping: unknown landmark {key!r}; valid: {', '.join(LANDMARKS)}")


# ---------------------------------------------------------------------------------------------
# Range checks: every value a stage cannot use is a one-line ConfigError naming its key, at load
# ---------------------------------------------------------------------------------------------

RUN_METHODS = ("dsmc", "jacobian")
"""The controllers ``run.methods`` may name."""

_Rule = tuple[str, Any, bool, str]  # (key, value, ok, why)


def _fin(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _gt(v: Any, lo: float, hi: float = math.inf) -> bool:
    """``lo < v <= hi``, finite."""
    return _fin(v) and lo < v <= hi


def _ge(v: Any, lo: float, hi: float = math.inf) -> bool:
    """``lo <= v <= hi``, finite."""
    return _fin(v) and lo <= v <= hi


def _opt(v: Any, ok: bool) -> bool:
    return v is None or ok


def learn_rules(c: LearnConfig) -> list[_Rule]:
    """The ``learn`` range rules (also used by ``pipeline.learn.check_config``)."""
    return [
        ("samples", c.samples, 1 <= c.samples <= 10_000_000, "must be in [1, 10000000]"),
        ("seed", c.seed, 0 <= c.seed < 2**63, "must be in [0, 2^63)"),
        ("step_rad", c.step_rad, _gt(c.step_rad, 0.0, 0.5), "must be in (0, 0.5] rad"),
        ("eps_start", c.eps_start, _gt(c.eps_start, 0.0), "must be > 0"),
        ("eps_min", c.eps_min, _ge(c.eps_min, 0.0, 2.0), "must be in [0, 2] (a chord between unit vectors)"),
        ("eps_sensory_deg", c.eps_sensory_deg, _fin(c.eps_sensory_deg) and 0.0 < c.eps_sensory_deg < 180.0,
         "must be in (0, 180) degrees"),
        ("n_neighbors", c.n_neighbors, 1 <= c.n_neighbors <= 10_000, "must be in [1, 10000]"),
        ("taper", c.taper, _ge(c.taper, 0.0), "must be a finite number >= 0"),
        ("state_scale", c.state_scale, _gt(c.state_scale, 0.0), "must be > 0"),
        ("sensory_scale", c.sensory_scale, _gt(c.sensory_scale, 0.0), "must be > 0"),
        ("min_acceptance", c.min_acceptance, _fin(c.min_acceptance) and 0.0 <= c.min_acceptance < 1.0,
         "must be in [0, 1)"),
        ("max_candidates_factor", c.max_candidates_factor, c.max_candidates_factor >= 1, "must be at least 1"),
        ("batch", c.batch, 1 <= c.batch <= 1_000_000, "must be in [1, 1000000]"),
    ]


def retarget_rules(r: RetargetConfig) -> list[_Rule]:
    """The ``retarget`` range rules (also used by ``pipeline.retarget``)."""
    return [
        ("reach_fraction", r.reach_fraction, _gt(r.reach_fraction, 0.0, 1.0), "must be in (0, 1]"),
        ("max_gap_s", r.max_gap_s, _ge(r.max_gap_s, 0.0), "must be a finite number >= 0 s"),
        ("min_segment_s", r.min_segment_s, _ge(r.min_segment_s, 0.0), "must be a finite number >= 0 s"),
        ("spike_speed_mps", r.spike_speed_mps, _gt(r.spike_speed_mps, 0.0), "must be > 0 m/s"),
        ("freeze_s", r.freeze_s, _gt(r.freeze_s, 0.0), "must be > 0 s"),
    ]


def _rules(cfg: Config) -> dict[str, list[_Rule]]:
    i, ch, t, s, ru = cfg.ingest, cfg.character, cfg.track, cfg.subsample, cfg.run
    dt = t.dt
    nyq = 0.5 / dt if _gt(dt, 0.0) else math.inf
    top = 1.0 / dt if _gt(dt, 0.0) else math.inf
    bad_methods = (not ru.methods or len(set(ru.methods)) != len(ru.methods)
                   or any(m not in RUN_METHODS for m in ru.methods))
    return {
        "ingest": [
            ("rate_hz", i.rate_hz, _opt(i.rate_hz, _gt(i.rate_hz, 0.0, 100_000.0)), "must be in (0, 100000] Hz or null"),
            ("c3d_timeout_s", i.c3d_timeout_s, _gt(i.c3d_timeout_s, 0.0, 86_400.0), "must be in (0, 86400] s"),
            ("max_memory_mb", i.max_memory_mb, 64 <= i.max_memory_mb <= 1 << 22, "must be in [64, 4194304] MiB"),
        ],
        "character": [
            ("height_m", ch.height_m, _opt(ch.height_m, _ge(ch.height_m, 0.5, 2.5)), "must be in [0.5, 2.5] m or null"),
        ],
        "track": [
            ("dt", dt, _gt(dt, 0.0, 0.01), "must be in (0, 0.01] s (at least 100 Hz physics)"),
            ("kin_every", t.kin_every, 1 <= t.kin_every <= 1000, "must be in [1, 1000] physics steps"),
            ("bandwidth_hz", t.bandwidth_hz, _fin(t.bandwidth_hz) and 0.0 < t.bandwidth_hz < nyq,
             f"must be in (0, {nyq:g}) Hz (below half the physics rate)"),
            ("inertia_floor", t.inertia_floor, _gt(t.inertia_floor, 0.0), "must be > 0 kg m^2"),
            ("gain_schedule_every", t.gain_schedule_every, 0 <= t.gain_schedule_every <= 100000,
             "must be in [0, 100000] ticks (0 disables it)"),
            ("reference_weight", t.reference_weight, _ge(t.reference_weight, 0.0, 1.0), "must be in [0, 1]"),
            ("v_max", t.v_max, _gt(t.v_max, 0.0, 100.0), "must be in (0, 100] m/s"),
            ("k_e", t.k_e, _gt(t.k_e, 0.0), "must be > 0 (1/s)"),
            ("eta_max", t.eta_max, _gt(t.eta_max, 0.0, math.pi), "must be in (0, pi] rad"),
            ("leash", t.leash, _gt(t.leash, 0.0, 2 * math.pi), "must be in (0, 2 pi] rad"),
            ("gain_floor", t.gain_floor, _gt(t.gain_floor, 0.0), "must be > 0"),
            ("dls_lambda", t.dls_lambda, _ge(t.dls_lambda, 0.0), "must be a finite number >= 0 m"),
            ("nullspace_k", t.nullspace_k, _ge(t.nullspace_k, 0.0), "must be a finite number >= 0"),
            ("success_tol", t.success_tol, _fin(t.success_tol) and 0.0 < t.success_tol < 1.0, "must be in (0, 1)"),
            ("time_limit_s", t.time_limit_s, _gt(t.time_limit_s, 0.0, 3600.0), "must be in (0, 3600] s"),
            ("stagnation_s", t.stagnation_s, _gt(t.stagnation_s, 0.0), "must be > 0 s"),
            ("stagnation_frac", t.stagnation_frac, _ge(t.stagnation_frac, 0.0, 1.0), "must be in [0, 1]"),
            ("dsmc_search_eps", t.dsmc_search_eps, _ge(t.dsmc_search_eps, 0.0), "must be a finite number >= 0"),
            ("tracking_bandwidth_hz", t.tracking_bandwidth_hz,
             _fin(t.tracking_bandwidth_hz) and 0.0 < t.tracking_bandwidth_hz < nyq,
             f"must be in (0, {nyq:g}) Hz (below half the physics rate)"),
            ("tracking_v_max", t.tracking_v_max, _gt(t.tracking_v_max, 0.0, 100.0), "must be in (0, 100] m/s"),
            ("tracking_eta_max", t.tracking_eta_max, _gt(t.tracking_eta_max, 0.0, math.pi), "must be in (0, pi] rad"),
            ("tracking_leash", t.tracking_leash, _gt(t.tracking_leash, 0.0, 2 * math.pi), "must be in (0, 2 pi] rad"),
            ("tracking_lead_s", t.tracking_lead_s, _ge(t.tracking_lead_s, 0.0, 1.0), "must be in [0, 1] s"),
            ("via_radius_rel", t.via_radius_rel, _fin(t.via_radius_rel) and 0.0 < t.via_radius_rel < 1.0,
             "must be in (0, 1) (fraction of the arm length)"),
            ("late_s", t.late_s, _ge(t.late_s, 0.0, 60.0), "must be in [0, 60] s"),
            ("min_time_to_go_s", t.min_time_to_go_s, _gt(t.min_time_to_go_s, 0.0, 60.0), "must be in (0, 60] s"),
            ("max_joint_velocity", t.max_joint_velocity, _gt(t.max_joint_velocity, 0.0), "must be > 0 rad/s"),
            ("plan_iters", t.plan_iters, 1 <= t.plan_iters <= 1000, "must be in [1, 1000]"),
            ("plan_tol_rel", t.plan_tol_rel, _gt(t.plan_tol_rel, 0.0, 0.5), "must be in (0, 0.5] (fraction of the arm length)"),
            ("plan_posture_k", t.plan_posture_k, _ge(t.plan_posture_k, 0.0, 1.0), "must be in [0, 1] rad"),
            ("plan_cutoff_hz", t.plan_cutoff_hz, _ge(t.plan_cutoff_hz, 0.0), "must be a finite number >= 0 Hz (0 disables it)"),
        ],
        "learn": learn_rules(cfg.learn),
        "retarget": retarget_rules(cfg.retarget),
        "subsample": [
            ("tolerance_rel", s.tolerance_rel, _fin(s.tolerance_rel) and 0.0 < s.tolerance_rel < 1.0,
             "must be in (0, 1) (fraction of the arm length)"),
            ("lowpass_hz", s.lowpass_hz, _ge(s.lowpass_hz, 0.0), "must be a finite number >= 0 Hz (0 disables it)"),
            ("lowpass_order", s.lowpass_order, 1 <= s.lowpass_order <= 10, "must be in [1, 10]"),
            ("max_segment_s", s.max_segment_s, _gt(s.max_segment_s, 0.0, 60.0), "must be in (0, 60] s"),
        ],
        "run": [
            ("methods", list(ru.methods), not bad_methods, f"must be distinct names from {', '.join(RUN_METHODS)}"),
            ("record_hz", ru.record_hz, _gt(ru.record_hz, 0.0, top), f"must be in (0, {top:g}] Hz (the physics rate)"),
            ("body_hz", ru.body_hz, _gt(ru.body_hz, 0.0, top), f"must be in (0, {top:g}] Hz (the physics rate)"),
            ("max_duration_s", ru.max_duration_s, _opt(ru.max_duration_s, _gt(ru.max_duration_s, 0.0)),
             "must be > 0 s or null"),
            ("time_limit_factor", ru.time_limit_factor, _gt(ru.time_limit_factor, 0.0), "must be > 0"),
            ("time_limit_base_s", ru.time_limit_base_s, _gt(ru.time_limit_base_s, 0.0), "must be > 0 s"),
        ],
    }


def check_config(cfg: Config) -> None:
    """Raise ConfigError, one line naming the key, for any value that no stage can use (a negative
    tolerance, zero samples, a rate beyond the physics rate, a NaN ...). ``load_config`` calls it, so
    every command checks its config before it does any work."""
    _check_ranges(cfg, {})


def _check_ranges(cfg: Config, origin: Mapping[tuple[str, str], str]) -> None:
    for section, rules in _rules(cfg).items():
        for key, value, ok, why in rules:
            if not ok:
                raise ConfigError(origin.get((section, key), "config"), f"{section}.{key}: {why}, got {value!r}")
    # The video section keeps its checks beside the renderer, which knows its codecs.
    from pipeline.viz.video import check_settings

    try:
        check_settings(cfg.video)
    except ConfigError as exc:
        raise ConfigError(origin.get(tuple(exc.where.split(".", 1)), "config"), f"{exc.where}: {exc.reason}") from None

def default_config_path() -> Path | None:
    """``configs/default.yaml`` of the source tree, where the package runs from one."""
    p = Path(__file__).resolve().parent.parent / "configs" / "default.yaml"
    return p if p.is_file() else None


def describe() -> str:
    """Every section, key, default and docstring, as YAML comments (``dsmc config``)."""
    lines = []
    for name, cls in SECTIONS.items():
        lines.append(f"{name}:  # {(cls.__doc__ or '').strip()}")
        docs = field_docs(cls)
        for f in dataclasses.fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
            shown = yaml.safe_dump(_plain(default), default_flow_style=True).strip()
            if shown.endswith("..."):
                shown = shown[:-3].strip()
            lines.append(f"  {f.name}: {shown}  # {docs.get(f.name, '')}")
    return "\n".join(lines) + "\n"
