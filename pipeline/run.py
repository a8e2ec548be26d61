"""`dsmc run`: ingest -> retarget -> subsample -> learn (cached) -> track -> metrics, per capture.

The orchestrator is the only module that calls every stage; the stages never import each other.
Per capture, in ``OUT/<capture>/``:

* ``metrics.json``: ``capture``, ``file``, ``subject`` (only for a capture cut to one subject of its
  file, :func:`pipeline.landmarks.pick`), ``status`` (``ok`` | ``failed``), ``error``, ``frames``,
  ``duration_s``, and ``results.<method>.<arm>`` with the path and via-point metrics
  (:func:`pipeline.metrics.arm_metrics`) and the arm's posture (:func:`pipeline.metrics.arm_posture_metrics`),
  ``results.<method>.body`` with the whole body's (:func:`pipeline.metrics.body_metrics`), plus what
  each stage reported;
* ``track.mcap``: body transforms, captured and simulated end-point paths and targets (Foxglove);
* ``track.npz``: the recorded arrays (schema ``dsmc.track``), from which the report is drawn;
* ``targets.json``: the retargeted, sub-sampled targets per arm and segment.

A file with several performers gives one capture per performer, ``OUT/<stem>@<subject>/``.
In ``OUT``: ``summary.csv`` (one row per capture), ``run.json`` (code version, resolved config and
its hash, input hashes, per-capture status, error and timings) and ``report.html``; per capture also
``plots/*.png``, ``video.webm`` and ``video.mp4`` and ``index.html``. Every file is written atomically,
and one bad capture never stops the others.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import re
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import landmarks, metrics, provenance
from pipeline.canonical import (
    ArmChannels,
    BodyChannels,
    BodyTree,
    LandmarkTable,
    MethodTrack,
    TrackRecord,
    finite_json,
    write_bytes_atomic,
)
from pipeline.config import RUN_METHODS as METHODS
from pipeline.config import Config
from pipeline.errors import InputError, PipelineError, UsageError
from pipeline.export.foxglove import write_track_mcap
from pipeline.export.motion import export_capture
from pipeline.ingest import expand_inputs, expand_subjects, ingest_one
from pipeline.provenance import readable_sha256, versions
from pipeline.sim.bodies import body_tree, posed
from pipeline.sim.figure import FigureSpec, figure_at, figure_spec, held_hand, sensed_from_cue
from pipeline.sim.hands import finger_dofs

SUMMARY_METRICS = (
    "rmse_m", "rmse_lag_m", "rmse_lag_rel", "lag_s", "targets", "targets_reached", "dtw_m", "frechet_m",
    "speed_corr", "peak_speed_ratio", "sim_sparc", "sim_power_law_beta", "torque_rms_nm",
)
"""``summary.csv``'s path metrics, per method and arm (``<method>_<arm>_<metric>``)."""
HELD_KEYFRAME_S = 0.05
"""Longest time between two targets of a hand-only capture's held arm, s: its hand frame keyframes (20 Hz)."""
SUMMARY_POSTURE = ("swivel_deg_median", "hand_orientation_deg_median", "finger_deg_median")
"""``summary.csv``'s posture metrics, per method and arm, after the path metrics."""
SUMMARY_BODY = ("mpjpe_mm", "mpjpe_capture_mm", "torso_deg_median", "head_deg_median", "penetration_max_mm")
"""``summary.csv``'s whole-body metrics, per method (``<method>_body_<metric>``)."""


# Names a capture folder must not take: the run's own files and folders in OUT.
_RESERVED = {"summary.csv", "run.json", "report.html", "compare.html", "index.html", "assets", "plots"}
_MAX_NAME = 120


def safe_name(stem: str) -> str:
    """A capture folder name from a file stem that cannot leave OUT or clash with the run's own files:
    path separators and control characters become ``_``, a leading ``.`` (``..``, hidden names, ``.dsmc``)
    becomes ``_``, an empty name is ``capture``, the run's own file names get a ``_`` appended, and it is
    at most 120 characters (200 bytes). Anything else is kept (the report escapes it: ``a&b<i>`` stays)."""
    name = re.sub(r"[/\\\x00-\x1f\x7f]", "_", stem)
    if name.startswith("."):
        name = "_" + name[1:]
    # At most 120 characters and 200 UTF-8 bytes (a file name may hold 255 bytes; ``_2`` and ``.tmp`` suffixes follow).
    name = name[:_MAX_NAME].encode("utf-8")[:200].decode("utf-8", "ignore") or "capture"
    return name + "_" if name.lower() in _RESERVED else name


def _folder_names(files: Sequence[tuple[Path, Path]], subjects: Sequence[str | None] | None = None) -> list[str]:
    """One output folder per capture: the file's stem, or stem_ext where two inputs share a stem, with
    ``@<subject>`` for each performer of a file that holds several (``subjects``, None for a file's own
    capture; a file is listed once per subject); made safe (:func:`safe_name`) and unique (``_2``, ``_3`` ...
    where two still clash, case-insensitively)."""
    subjects = list(subjects) if subjects is not None else [None] * len(files)
    stems = [f.stem for f in dict.fromkeys(f for f, _ in files)]
    raw = [(f"{f.stem}_{f.suffix.lstrip('.').lower()}" if stems.count(f.stem) > 1 else f.stem)
           + ("" if s is None else f"@{s}") for (f, _), s in zip(files, subjects, strict=True)]
    names: list[str] = []
    taken: set[str] = set()
    for r in raw:
        base = safe_name(r)
        name, k = base, 2
        while name.lower() in taken:
            name, k = f"{base}_{k}", k + 1
        taken.add(name.lower())
        names.append(name)
    return names


def check_out_dir(out: str | Path, flag: str = "--out") -> Path:
    """``out`` as a folder, made if absent; a one-line UsageError where it is a file or cannot be made."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(flag, f"{out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(flag, f"cannot make the output folder {out} ({exc.strerror or exc})") from None
    return out


class _Stages:
    """What every capture shares: the character, the learned map, the providers (made once)."""

    def __init__(self, cfg: Config, models: str | Path | None):
        from pipeline.sim.character import Character

        self.cfg = cfg
        self.models = models
        self.progress_file: str | None = None
        self.character = Character.load(cfg.character.name, dt=cfg.track.dt, height_m=cfg.character.height_m)
        self._model = None
        self._dynamics = None
        self._tree = None
        self._figure: FigureSpec | None = None
        self.learn_info: dict[str, Any] = {}

    def figure_spec(self) -> FigureSpec:
        """Where the character's anatomical points sit (:func:`pipeline.sim.figure.figure_spec`), made once."""
        if self._figure is None:
            self._figure = figure_spec(self.character)
        return self._figure

    def body_tree(self) -> BodyTree:
        """The character's moving bodies (:func:`pipeline.sim.bodies.body_tree`), made once, for the exports."""
        if self._tree is None:
            self._tree = body_tree(self.character)
        return self._tree

    def model(self):
        if self._model is None:
            from pipeline.learn import load_or_learn

            self._model, self.learn_info = load_or_learn(self.character, self.cfg.learn, models_dir=self.models)
        return self._model

    def dynamics(self):
        """The character's learned dynamics where ``track.dynamics`` needs them (learned once, cached), else None."""
        if self.cfg.track.dynamics == "model":
            return None
        if self._dynamics is None:
            from pipeline.learn import load_or_learn_dynamics

            self._dynamics, self.dynamics_info = load_or_learn_dynamics(self.character, models_dir=self.models)
        return self._dynamics

    def provider(self, method: str):
        from pipeline.sim.control import make_provider

        cfg = self.cfg
        return make_provider(method, jacobian=cfg.track.jacobian, dsmc=cfg.track.dsmc,
                             model=self.model() if method == "dsmc" else None, model_side=cfg.learn.side,
                             map_gain=cfg.experiment.dsmc_gain == "map")


@dataclass
class Prepared:
    """A capture taken through ingest, retarget and subsample (everything before the simulation).

    ``channels`` (side -> :class:`pipeline.canonical.ArmChannels`: the chained landmarks, swivel and hand
    orientation on the capture's clock) and ``body`` (:class:`pipeline.canonical.BodyChannels` or None) are
    the retargeted channels beyond the hand paths, for ``track(..., body=)`` and the metrics; the plans carry
    their keyframes at the hand targets' times.
    """

    capture: Any
    landmarks: LandmarkTable
    retargeted: Any
    plans: dict[str, Any]
    captured: dict[str, list[tuple[np.ndarray, np.ndarray]]]
    subsample: dict[str, list[dict[str, Any]]]
    targets_json: dict[str, list[dict[str, list]]]
    timings: dict[str, float]
    channels: dict[str, ArmChannels] = field(default_factory=dict)
    body: BodyChannels | None = None


def prepare(path: Path, cfg: Config, ch, subject: str | None = None) -> Prepared:
    """Ingest (``subject``: that subject's capture, :func:`pipeline.ingest.ingest_one`), retarget onto ``ch``
    and sub-sample one capture file."""
    from pipeline.retarget import retarget
    from pipeline.subsample import sample_angle, sample_rotations, subsample
    from pipeline.track import Plan

    timings: dict[str, float] = {}
    t = time.perf_counter()
    capture, lm = ingest_one(path, cfg, subject)
    timings["ingest_s"] = time.perf_counter() - t
    if lm is None:
        lm = landmarks.resolve(capture, cfg.landmarks.preset, cfg.landmarks.mapping, require=True)

    t = time.perf_counter()
    table = landmarks.table(capture, lm, cfg.landmarks)
    shoulders = {s: ch.shoulder_point(s) for s in ch.sides}
    lengths = {s: ch.arms[s].length for s in ch.sides}
    bones = {s: ch.bone_lengths(s) for s in ch.sides}
    fingers = {s: landmarks.finger_points(capture, s, lm.sides) for s in ch.sides}
    finger_lengths = {s: ch.finger_lengths(s) for s in ch.sides}
    spec = figure_spec(ch)
    held = {s: held_hand(ch, spec, s)[1:] for s in table.hand_only if s in ch.sides}
    rt = retarget(table, cfg.retarget, shoulders, lengths, bone_lengths=bones, skeleton=capture.skeleton,
                  fingers=fingers, held=held, finger_lengths=finger_lengths, where=capture.source.file)
    timings["retarget_s"] = time.perf_counter() - t

    t = time.perf_counter()
    limit = cfg.run.max_duration_s
    plans, targets_json, captured = {}, {}, {}
    sub_stats: dict[str, list[dict[str, Any]]] = {}
    for side, arm_path in rt.arms.items():
        segs, caps, stats, tj = [], [], [], []
        chan = rt.channels.get(side)
        rots, swivel = [], []
        # The plans' hand frames are the ones the character senses (its palm's radial axis), whatever
        # radial cue the capture's came from; the channels keep the cue's, as the metrics compare them.
        to_sensed = (sensed_from_cue(ch, spec, side, chan.radial_cue)
                     if chan is not None and chan.hand_rotation_valid.any() else np.eye(3))
        for seg in arm_path.segments:
            times, points = seg.times, seg.points
            if limit is not None:
                keep = times <= limit
                if keep.sum() < 2:
                    continue
                times, points = times[keep], points[keep]
            # A held arm's path stands still: its keyframes come often enough for the hand's turning.
            sub = (dataclasses.replace(cfg.subsample, max_segment_s=HELD_KEYFRAME_S) if arm_path.stats["hand_path"] == "held"
                   else cfg.subsample)
            tg = subsample(times, points, sub, lengths[side])
            segs.append((tg.times, tg.points))
            caps.append((times, points))
            stats.append(tg.stats)
            tj.append({"times": tg.times.tolist(), "points": tg.points.tolist(), "stats": tg.stats})
            if chan is not None:
                # Keyframes of the orientation channels at the hand targets' times (NaN where not captured).
                rots.append(sample_rotations(chan.time, chan.hand_rotation, chan.hand_rotation_valid, tg.times) @ to_sensed)
                swivel.append(sample_angle(chan.time, chan.swivel, chan.swivel_valid, tg.times))
                if chan.swivel_valid.any():
                    tj[-1]["swivel_rad"] = swivel[-1].tolist()
                if chan.hand_rotation_valid.any():
                    tj[-1]["hand_rotation"] = rots[-1].tolist()
        if segs:
            follow = cfg.track.follow
            has_rot = "hand_orientation" in follow and any(np.isfinite(r).any() for r in rots)
            has_sw = "swivel" in follow and any(np.isfinite(a).any() for a in swivel)
            plans[side] = Plan(side, segs, rotations=tuple(rots) if has_rot else (),
                               swivel=tuple(swivel) if has_sw else ())
            captured[side] = caps
            sub_stats[side] = stats
            targets_json[side] = tj
    timings["subsample_s"] = time.perf_counter() - t
    if not plans:
        raise PipelineError(f"{capture.source.file}: nothing to track within run.max_duration_s = {limit}")
    return Prepared(capture, table, rt, plans, captured, sub_stats, targets_json, timings,
                    channels=dict(rt.channels), body=rt.body)


def followed_body(body: BodyChannels | None, follow: Sequence[str]) -> BodyChannels | None:
    """The torso and head targets the character follows (``track.follow``): a channel not followed is
    invalid throughout, which holds its joint at its neutral posture; None where neither is followed."""
    if body is None or not {"torso", "head"} & set(follow):
        return None
    return dataclasses.replace(
        body, torso_valid=body.torso_valid if "torso" in follow else np.zeros_like(body.torso_valid),
        head_valid=body.head_valid if "head" in follow else np.zeros_like(body.head_valid))


def applicable_channels(ch) -> dict[str, Any]:
    """Which retargeted channels the character has joints for: per side ``hand_orientation`` (at least two DoFs
    after the elbow: a wrist), ``swivel`` (an elbow), ``fingers`` (finger DoFs); ``torso`` (a waist joint) and
    ``head`` (a neck joint). A channel a capture has and the character lacks is reported, not followed."""
    from pipeline.sim.hands import finger_dofs

    out: dict[str, Any] = {}
    for side in ch.sides:
        arm = ch.arms[side]
        wrist = 0
        if arm.elbow >= 0:
            wrist = sum(ch.skeleton.getJoint(j).getNumDofs() for j in arm.joint_names[arm.elbow + 1:])
        out[side] = {"hand_orientation": wrist >= 2, "swivel": arm.elbow >= 0, "fingers": finger_dofs(ch, side) is not None}
    out["torso"], out["head"] = "waist" in ch.trunk, "neck" in ch.trunk
    return out


def _not_applicable(ch, applicable: dict[str, Any], found: dict[str, Any]) -> list[str]:
    """A warning per channel the capture has (``retarget.channels``) and the character has no joints for."""
    lines = []
    for side in ch.sides:
        for key in ("hand_orientation", "swivel", "fingers"):
            if found.get(side, {}).get(key, {}).get("found") and not applicable[side][key]:
                lines.append(f"{side} {key.replace('_', ' ')}: captured, not applicable to {ch.name} (no joints for it)")
    for key in ("torso", "head"):
        if found.get(key, {}).get("found") and not applicable[key]:
            lines.append(f"{key}: captured, not applicable to {ch.name} (no {'waist' if key == 'torso' else 'neck'} joint)")
    return lines


def run_one(path: Path, name: str, out_dir: Path, st: _Stages, subject: str | None = None) -> dict[str, Any]:
    """The whole pipeline for one capture (``subject``: of that subject of the file); returns its
    ``metrics.json`` dict (:func:`run_capture` writes it)."""
    from pipeline.track import track

    cfg, ch = st.cfg, st.character
    lengths = {s: ch.arms[s].length for s in ch.sides}
    pr = prepare(path, cfg, ch, subject)
    capture, table, rt, plans, captured, sub_stats, targets_json, timings = (
        pr.capture, pr.landmarks, pr.retargeted, pr.plans, pr.captured, pr.subsample, pr.targets_json, pr.timings)
    if st.progress_file:
        # The batch sets this capture's time limit from its duration, known only now.
        write_bytes_atomic(Path(st.progress_file), json.dumps({"duration_s": capture.duration_s}).encode())

    folder = out_dir / name
    folder.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(folder / "targets.json", (json.dumps(finite_json(targets_json)) + "\n").encode())

    results: dict[str, dict[str, Any]] = {}
    tracks = {}
    errors = []
    for method in cfg.run.methods:
        t = time.perf_counter()
        provider = st.provider(method)
        if method == "dsmc":
            timings["learn_s"] = time.perf_counter() - t
            t = time.perf_counter()
        res = track(ch, provider, plans, cfg, method, body=followed_body(pr.body, cfg.track.follow),
                    fingers=rt.fingers if "fingers" in cfg.track.follow else None, dynamics=st.dynamics())
        timings[f"track_{method}_s"] = time.perf_counter() - t
        tracks[method] = res
        if res.status != "ok":
            errors.append(res.error)
        t = time.perf_counter()
        results[method] = {
            side: metrics.arm_metrics(
                res.times, res.end_points[side], captured[side], res.arms[side].targets, lengths[side],
                reached_rel=cfg.track.tracking.via_radius_rel, tau=res.tau[:, ch.arms[side].dofs],
                torque_limits=ch.arms[side].torque_limits,
            )
            for side in plans
        }
        posture, body = _posture_metrics(res, pr, ch, st.figure_spec())
        for side in plans:
            results[method][side].update(posture[side])
            fc, idx = rt.fingers.get(side), finger_dofs(ch, side)
            sim_q = res.q[:, idx.reshape(-1)] if fc is not None and idx is not None else None
            results[method][side].update(metrics.finger_metrics(fc if sim_q is not None else None, res.times, sim_q))
        results[method][metrics.BODY] = body
        timings[f"metrics_{method}_s"] = time.perf_counter() - t
    # The capture's own movement, to compare with the simulated paths' (smoothness, the power law).
    capture_movement = {side: metrics.path_movement(captured[side]) for side in plans}

    t = time.perf_counter()
    # The MCAP, the exports and the plots are drawn from what track.npz holds (its rounded values), so that
    # dsmc export and dsmc report, which read it later, make the same files.
    _record(capture, table, tracks, captured, plans, ch).save(folder / "track.npz")
    record = TrackRecord.load(folder)
    write_track_mcap(folder / "track.mcap", record)
    timings["write_s"] = time.perf_counter() - t
    if cfg.export.enabled:
        t = time.perf_counter()
        tree = st.body_tree()
        export_capture(folder, record, tree, lambda Q: posed(ch, tree, Q), cfg.export,
                       provenance=provenance.record(path, cfg, capture.source.sha256, capture.source.subject))
        timings["export_s"] = time.perf_counter() - t
    # Stage 6, drawn from the record: plots and (where enabled) the video.
    from pipeline.report import render_capture

    render_capture(folder, cfg.video, record=record, timings=timings)
    applicable = applicable_channels(ch)
    retargeted = rt.to_json()
    out = {
        "capture": name,
        "file": str(path),
        **({} if capture.source.subject is None else {"subject": capture.source.subject}),
        "status": "failed" if errors else "ok",
        "error": "; ".join(errors),
        "frames": capture.n_frames,
        "duration_s": capture.duration_s,
        "rate_hz": capture.rate_hz,
        "character": ch.name,
        "arm_length_m": {s: lengths[s] for s in plans},
        "results": results,
        "capture_movement": capture_movement,
        "retarget": retargeted,
        "subsample": sub_stats,
        "landmarks": table.to_json(),
        "channels_applicable": applicable,
        "warnings": (list(ch.warnings) + list(capture.warnings) + list(table.warnings) + rt.warnings
                     + _not_applicable(ch, applicable, retargeted.get("channels", {}))),
        "simulation": {
            m: {"status": r.status, "error": r.error, "steps": r.steps, "seconds": r.seconds,
                "real_time_factor": (r.steps * ch.dt) / r.seconds if r.seconds > 0 else None,
                "loop": r.loop, "plan_seconds": r.plan_seconds,
                # How far the planned joint path's own end point strays from the targets' path (m).
                "plan_error_m": {s: {"median": float(np.median(e)), "max": float(e.max())}
                                 for s, e in r.plan_error_m.items() if len(e)}}
            for m, r in tracks.items()
        },
        "timings": timings,
        "sha256": capture.source.sha256,
    }
    return out


def _posture_metrics(res, pr: Prepared, ch, spec: FigureSpec) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """One method's posture metrics per arm of the plans, and the whole body's, at the capture's frames
    inside the simulated span (the character's figure from its recorded joint path, no time shift)."""
    cap_arms: dict[str, ArmChannels] = {}
    sim_arms: dict[str, ArmChannels] = {}
    cap_body = sim_body = None
    if len(res.times) > 1:
        t0, t1 = float(res.times[0]), float(res.times[-1])
        cues = {s: c.radial_cue for s, c in pr.channels.items()}
        made: list[tuple[np.ndarray, tuple]] = []  # the figure once per clock (the channels share the capture's)

        def sim_at(clock: np.ndarray) -> tuple:
            for c, fig in made:
                if np.array_equal(c, clock):
                    return fig
            made.append((clock, figure_at(ch, spec, res.times, res.q, clock, cues)))
            return made[-1][1]

        for side, c in pr.channels.items():
            cap_arms[side] = metrics.in_span(c, t0, t1)
            sim = sim_at(cap_arms[side].time)[0]
            if side in sim:  # else the character lacks that arm: its metrics are null
                sim_arms[side] = sim[side]
        if pr.body is not None:
            cap_body = metrics.in_span(pr.body, t0, t1)
            sim_body = sim_at(cap_body.time)[1]
    per_arm = {s: metrics.arm_posture_metrics(cap_arms.get(s), sim_arms.get(s)) for s in pr.plans}
    body = metrics.body_metrics(cap_arms, sim_arms, cap_body, sim_body, res.penetration_m)
    return per_arm, body


def _record(capture, table: LandmarkTable, tracks: dict, captured: dict, plans: dict, ch) -> TrackRecord:
    """What ``track.npz`` and ``track.mcap`` hold: every method's simulation, the captured paths and
    targets, the capture's own figure and the character's arms and shapes."""
    methods = {
        m: MethodTrack(status=r.status, error=r.error, bodies=tuple(r.bodies), dof_names=tuple(r.dof_names),
                       times=r.times, q=r.q, tau=r.tau, end_points=r.end_points, body_times=r.body_times,
                       body_poses=r.body_poses, targets={s: a.targets for s, a in r.arms.items()},
                       penetration_m=r.penetration_m, penetration_pair=tuple(r.penetration_pair))
        for m, r in tracks.items()
    }
    return TrackRecord(
        capture=capture.name, character=ch.name, methods=methods, captured=captured,
        targets={s: list(p.segments) for s, p in plans.items()}, figure=landmarks.figure(capture, table),
        arm_length_m={s: ch.arms[s].length for s in ch.sides},
        shoulders={s: ch.shoulder_point(s).tolist() for s in ch.sides},
        arm_dofs={s: ch.arms[s].dofs.tolist() for s in ch.sides},
        torque_limits={s: ch.arms[s].torque_limits.tolist() for s in ch.sides},
        shapes=[{"body": sh.body, "kind": sh.kind, "size": list(sh.size), "transform": sh.transform.tolist(),
                 "rgba": list(sh.rgba)} for sh in ch.shapes],
    )


def warm_up(st: _Stages) -> None:
    """What every capture needs before it starts, done once: the stages' and their libraries' imports, the
    learned map (where the DSMC runs), the character's body tree and figure. A warm batch server
    (:func:`pipeline.worker.serve`) does it once and forks each capture from there."""
    import jinja2  # noqa: F401 - the report's templates

    import pipeline.formats  # noqa: F401 - every reader
    import pipeline.report  # noqa: F401
    import pipeline.retarget  # noqa: F401
    import pipeline.subsample  # noqa: F401
    import pipeline.track  # noqa: F401
    import pipeline.viz.plots  # noqa: F401 - matplotlib
    import pipeline.viz.video  # noqa: F401 - cv2 and av

    if "dsmc" in st.cfg.run.methods:
        st.model()
    st.body_tree()
    st.figure_spec()


def run_capture(path: Path, name: str, out_dir: Path, st: _Stages, debug: bool = False,
                subject: str | None = None) -> dict[str, Any]:
    """One capture (``subject``: of that subject of the file, else ``landmarks.subject``'s where set), isolated
    from the rest of the batch: the ``metrics.json`` dict (written, also for a failure: ``status: "failed"``
    with its ``error``); an unexpected exception becomes an internal error."""
    t = time.perf_counter()
    subject = subject or st.cfg.landmarks.subject
    cut = {} if subject is None else {"subject": subject}
    try:
        m = run_one(path, name, out_dir, st, subject)
    except PipelineError as exc:
        m = {"capture": name, "file": str(path), **cut, "status": "failed", "error": str(exc)}
    except Exception as exc:  # one capture's bug must not cost the batch its other results
        if debug:
            raise
        m = {"capture": name, "file": str(path), **cut, "status": "failed",
             "error": f"{path}: internal error: {type(exc).__name__}: {exc}",
             "internal": True, "traceback": traceback.format_exc()}
    m["seconds"] = time.perf_counter() - t
    m.setdefault("sha256", readable_sha256(path))
    m["provenance"] = provenance.record(path, st.cfg, m["sha256"], subject)
    # Written last, with the provenance: its presence says the capture's outputs are complete.
    write_metrics(out_dir / name, m)
    return m


def clean_temporaries(folder: Path) -> None:
    """Remove what an interrupted run left half-written in a capture folder or the run's own folder (atomic
    writes leave only hidden ``.<name>.*.tmp*`` files behind, never a damaged result)."""
    if folder.is_dir():
        for p in list(folder.glob(".*.tmp*")) + list(folder.glob("plots/.*.tmp*")):
            p.unlink(missing_ok=True)


def write_metrics(folder: Path, m: dict[str, Any]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(folder / "metrics.json", (json.dumps(finite_json(m), indent=2) + "\n").encode())


def subsample_batch(
    inputs: Sequence[str], out_dir: str | Path, cfg: Config, *,
    progress: Callable[[Iterable], Iterable] | None = None,
) -> list[dict[str, Any]]:
    """`dsmc subsample`: ingest, retarget and sub-sample each input into ``OUT/<capture>/targets.json``.

    Returns per input ``capture``, ``file``, ``status``, ``error`` and ``arms`` (side -> the per-segment
    sub-sampling stats).
    """
    from pipeline.sim.character import Character

    if Path(out_dir).exists() and not Path(out_dir).is_dir():
        raise UsageError("--out", f"{out_dir} exists and is not a folder")
    files = expand_subjects(expand_inputs(inputs), cfg)
    names = _folder_names([(f, r) for f, r, _ in files], [s for _, _, s in files])
    out_dir = check_out_dir(out_dir)
    ch = Character.load(cfg.character.name, dt=cfg.track.dt, height_m=cfg.character.height_m)
    rows = []
    items = list(zip(files, names, strict=True))
    for (path, _, subject), name in progress(items) if progress else items:
        try:
            pr = prepare(path, cfg, ch, subject)
        except PipelineError as exc:
            rows.append({"capture": name, "file": str(path), "status": "failed", "error": str(exc)})
            continue
        folder = out_dir / name
        folder.mkdir(parents=True, exist_ok=True)
        doc = {"capture": name, "file": str(path),
               "provenance": provenance.record(path, cfg, pr.capture.source.sha256, pr.capture.source.subject),
               "character": ch.name, "arms": pr.targets_json,
               "retarget": pr.retargeted.to_json(),
               "warnings": list(pr.capture.warnings) + pr.retargeted.warnings}
        write_bytes_atomic(folder / "targets.json", (json.dumps(finite_json(doc), indent=1) + "\n").encode())
        rows.append({"capture": name, "file": str(path), "status": "ok", "error": "", "arms": pr.subsample})
    return rows


def _csv_value(v: Any) -> Any:
    return "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else (
        f"{v:.6g}" if isinstance(v, float) else v)


def write_summary(out_dir: Path, rows: list[dict[str, Any]]) -> None:
    """``summary.csv``: a row per input; per method and arm :data:`SUMMARY_METRICS`, then per method and
    arm :data:`SUMMARY_POSTURE` and per method :data:`SUMMARY_BODY` (empty where null)."""
    cfg_methods = sorted({m for r in rows for m in r.get("results", {})}, key=lambda m: METHODS.index(m))
    fields = ["capture", "file", "status", "error", "frames", "duration_s"]
    for m in cfg_methods or list(METHODS):
        for s in ("left", "right"):
            fields += [f"{m}_{s}_{k}" for k in SUMMARY_METRICS]
    for m in cfg_methods or list(METHODS):
        for s in ("left", "right"):
            fields += [f"{m}_{s}_{k}" for k in SUMMARY_POSTURE]
        fields += [f"{m}_{metrics.BODY}_{k}" for k in SUMMARY_BODY]
    fields.append("seconds")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        row = {k: r.get(k, "") for k in ("capture", "file", "status", "error", "frames", "duration_s", "seconds")}
        for m, arms in r.get("results", {}).items():
            for s, vals in arms.items():
                keys = SUMMARY_BODY if s == metrics.BODY else SUMMARY_METRICS + SUMMARY_POSTURE
                for k in keys:
                    row[f"{m}_{s}_{k}"] = _csv_value(vals.get(k))
        for k in ("duration_s", "seconds"):
            if isinstance(row.get(k), float):
                row[k] = f"{row[k]:.3f}"
        w.writerow(row)
    write_bytes_atomic(out_dir / "summary.csv", buf.getvalue().encode())


def write_manifest(out_dir: Path, cfg: Config, rows: list[dict[str, Any]], st: _Stages, seconds: float) -> None:
    doc = {
        "schema": "dsmc.run",
        "schema_version": 1,
        "code_version": versions()["code"],
        "release": versions()["release"],
        "config": cfg.to_json(),
        "config_sha256": cfg.digest(),
        "character": st.character.name,
        "model": {k: st.learn_info.get(k) for k in ("path", "key", "cached", "original_learn_seconds", "warnings")} if st.learn_info else None,
        "inputs": [{"file": r["file"], "sha256": r.get("sha256")} for r in rows],
        "captures": [
            {k: r.get(k) for k in ("capture", "file", "subject", "status", "error", "seconds", "timings", "provenance",
                                   "skipped") if k != "subject" or "subject" in r}
            for r in rows
        ],
        "seconds": seconds,
    }
    write_bytes_atomic(out_dir / "run.json", (json.dumps(finite_json(doc), indent=2) + "\n").encode())


def export_run(run_dir: str | Path, cfg: Config, *, methods: Sequence[str] | None = None,
               progress: Callable[[Iterable], Iterable] | None = None) -> list[dict[str, Any]]:
    """`dsmc export RUN_DIR`: every capture's motion export again, from its recorded ``track.npz`` (no
    simulation), with ``cfg.export``'s settings, on the character the run used (its ``run.json``).

    Returns one row per capture folder: ``capture``, ``status`` (``ok``, ``failed`` or ``skipped``: the
    capture itself failed), ``error`` and ``files`` (method -> format -> name). A damaged or missing
    ``track.npz`` fails that capture alone.
    """
    import dataclasses

    from pipeline.sim.character import Character

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise UsageError("RUN_DIR", f"{run_dir}: no such results folder")
    folders = sorted(p.parent for p in run_dir.glob("*/metrics.json"))
    if not folders:
        raise InputError(run_dir, "holds no capture results (no <capture>/metrics.json)")
    char = cfg.character
    try:
        ran = json.loads((run_dir / "run.json").read_text())["config"]["character"]
        char = dataclasses.replace(char, name=ran["name"], height_m=ran.get("height_m"))
    except (OSError, ValueError, KeyError, TypeError):
        pass  # no run.json (or not ours): the config's character
    ch = Character.load(char.name, dt=cfg.track.dt, height_m=char.height_m)
    tree = body_tree(ch)
    rows = []
    for folder in progress(folders) if progress else folders:
        row: dict[str, Any] = {"capture": folder.name, "status": "ok", "error": "", "files": {}}
        try:
            m = json.loads((folder / "metrics.json").read_text())
            if m.get("status") != "ok":
                row.update(status="skipped", error=f"{folder}: the capture failed ({m.get('error') or 'no reason'})")
            else:
                record = TrackRecord.load(folder)
                if record.character != ch.name:
                    raise InputError(folder, f"track.npz is of character {record.character!r}, not {ch.name!r}")
                row["files"] = export_capture(folder, record, tree, lambda Q: posed(ch, tree, Q), cfg.export,
                                              methods=methods, provenance=m.get("provenance") or {})
        except (OSError, ValueError) as exc:
            row.update(status="failed", error=f"{folder}: {exc}")
        except InputError as exc:
            row.update(status="failed", error=str(exc))
        rows.append(row)
    return rows
