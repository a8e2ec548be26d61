"""Stage 1, ingest: capture files (BVH, C3D, TRC, CSV, MCAP, Qualisys TSV) -> canonical captures (``.npz``)."""

from __future__ import annotations

import csv
import glob
import io
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline import landmarks, provenance
from pipeline.canonical import FINGERS, SIDES, Capture, write_bytes_atomic
from pipeline.config import Config
from pipeline.errors import InputError, PipelineError, SubjectError, UsageError
from pipeline.formats import READERS, read_capture


def expand_inputs(inputs: Sequence[str]) -> list[tuple[Path, Path]]:
    """Files, folders (searched recursively for supported extensions) and globs -> input files.

    Returns ``(file, relative name for the output)`` pairs, in a stable order, each file once.
    A name that matches nothing is a usage error.
    """
    out: list[tuple[Path, Path]] = []
    seen: set[Path] = set()

    def add(p: Path, rel: Path) -> None:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            out.append((p, rel))

    for item in inputs:
        p = Path(item)
        if p.is_dir():
            found = sorted(f for f in p.rglob("*") if f.is_file() and f.suffix.lower() in READERS)
            if not found:
                raise UsageError(item, f"folder holds no capture files ({', '.join(READERS)})")
            for f in found:
                add(f, f.relative_to(p))
        elif p.exists():
            add(p, Path(p.name))
        elif glob.has_magic(item):
            matches = sorted(Path(m) for m in glob.glob(item, recursive=True))
            files = [m for m in matches if m.is_file()]
            if not files:
                raise UsageError(item, "pattern matches no files")
            for f in files:
                add(f, Path(f.name))
        else:
            raise UsageError(item, "no such file or folder")
    return out


def expand_subjects(files: Iterable[tuple[Path, Path]], cfg: Config,
                    durations: dict[Path, float] | None = None) -> list[tuple[Path, Path, str | None]]:
    """Each input once per capture it gives: ``(file, relative name, subject)``, the subject set for each
    performer of a file that holds several (``landmarks.subject``: that one alone), else None (the file's
    own capture). The files are read here to find their subjects; one that fails to read, or whose
    subjects cannot be told apart, is listed once with None, so that its own job reports the error.
    ``durations``, where given, gets each file's duration, s (a batch runs the longest first)."""
    out: list[tuple[Path, Path, str | None]] = []
    for path, rel in files:
        try:
            capture = read_capture(path, cfg.ingest)
            if durations is not None:
                durations[path] = capture.duration_s
            found = landmarks.subjects(capture, cfg.landmarks)
            wanted = found.wanted(cfg.landmarks.subject) if found.several else (None,)
        except Exception:  # whatever it is, the file's own job meets it again and reports it
            wanted = (None,)
        out += [(path, rel, s) for s in wanted]
    return out


def ingest_one(path: Path, cfg: Config, subject: str | None = None) -> tuple[Capture, landmarks.LandmarkMap | None]:
    """Read one file, cut it to ``subject`` (default ``landmarks.subject``; :func:`pipeline.landmarks.pick`)
    and check its landmarks (an error when ``ingest.require_landmarks``)."""
    capture = read_capture(path, cfg.ingest)
    found = landmarks.subjects(capture, cfg.landmarks)
    capture = landmarks.pick(capture, found, subject or cfg.landmarks.subject)
    return capture, _landmarks(capture, cfg)


def _landmarks(capture: Capture, cfg: Config) -> landmarks.LandmarkMap | None:
    return landmarks.resolve(capture, cfg.landmarks.preset, cfg.landmarks.mapping,
                             require=cfg.ingest.require_landmarks)


def inspect_file(path: Path, cfg: Config) -> dict[str, Any]:
    """:func:`describe` of one file for ``dsmc inspect``: the file's own capture (or ``landmarks.subject``'s),
    and its subjects, each performer with the landmarks it resolves; a file whose subjects cannot be told
    apart is described all the same, with that problem."""
    capture = read_capture(path, cfg.ingest)
    subject = cfg.landmarks.subject
    lm, listed, problem = None, [], None
    try:
        found = landmarks.subjects(capture, cfg.landmarks)
    except SubjectError as exc:
        found, problem = None, exc.reason
    if found is not None:
        for s in found.names:
            entry: dict[str, Any] = {"name": s, "points": found.owners.count(s), "performer": s in found.performers}
            if found.several and s in found.performers:
                try:
                    m = landmarks.resolve(landmarks.pick(capture, found, s), cfg.landmarks.preset,
                                          cfg.landmarks.mapping, require=False)
                    entry.update(landmark_preset=m and m.preset, landmark_sides=list(m.sides) if m else [])
                except PipelineError as exc:
                    entry["error"] = exc.reason if isinstance(exc, InputError) else str(exc)
            listed.append(entry)
        if subject is not None or not found.several:
            capture = landmarks.pick(capture, found, subject)
            try:
                lm = landmarks.resolve(capture, cfg.landmarks.preset, cfg.landmarks.mapping, require=False)
            except SubjectError as exc:
                problem = exc.reason
    return describe(capture, lm, listed, problem)


def describe(capture: Capture, lm: landmarks.LandmarkMap | None, subjects: Sequence[dict[str, Any]] = (),
             subjects_problem: str | None = None) -> dict[str, Any]:
    """What ``dsmc inspect --json`` prints: the facts a user checks before running the pipeline, with the
    file's subjects (:func:`inspect_file`) and why they cannot be told apart, where they cannot."""
    box = capture.bbox()
    src = capture.source
    arms = () if lm is None else lm.sides
    fingers = {}
    for side in SIDES:
        convention, chains, _ = landmarks.finger_chains(capture.point_names, side, unsided=tuple(arms) == (side,))
        if chains:
            fingers[side] = {"convention": convention, "fingers": [f for f in FINGERS if f in chains]}
    return {
        "file": src.file,
        "format": src.format,
        "frames": src.frames_in_file,
        "frames_read": capture.n_frames,
        "rate_hz": capture.rate_hz,
        "duration_s": capture.duration_s,
        "points": list(capture.point_names),
        "units": src.units,
        "up_axis": src.up_axis,
        "gap_fraction": capture.gap_fraction,
        "bbox_m": None if box is None else {"min": box[0].tolist(), "max": box[1].tolist()},
        "landmark_preset": None if lm is None else lm.preset,
        "landmark_sides": [] if lm is None else list(lm.sides),
        "landmark_hands_only": [] if lm is None else list(lm.hand_only),
        "landmarks": None if lm is None else {k: list(v) for k, v in lm.points.items()},
        "fingers": fingers,
        "skeleton_joints": None if capture.skeleton is None else len(capture.skeleton.joint_names),
        "reader": src.reader,
        "sha256": src.sha256,
        "warnings": list(capture.warnings),
        "extra": dict(src.extra),
        "subject": src.subject,
        "subjects": [dict(e) for e in subjects],
        "subjects_problem": subjects_problem,
    }


def format_description(d: dict[str, Any]) -> str:
    """Human-readable form of :func:`describe`."""
    lines = [
        f"file          {d['file']}",
        f"format        {d['format']} (read by {d['reader']})",
        f"frames        {d['frames']} in the file, {d['frames_read']} read",
        f"rate          {d['rate_hz']:g} Hz, {d['duration_s']:.3f} s",
        f"units         {d['units']}; up axis {d['up_axis']} (converted to metres, Z up)",
        f"gaps          {100 * d['gap_fraction']:.2f}% of samples",
    ]
    if d["bbox_m"] is not None:
        lo, hi = d["bbox_m"]["min"], d["bbox_m"]["max"]
        size = [h - lo_ for lo_, h in zip(lo, hi, strict=True)]
        lines.append(
            "bounding box  "
            + " ".join(f"{a}[{lo_:+.3f}, {h:+.3f}]" for a, lo_, h in zip("xyz", lo, hi, strict=True))
            + f" m (size {size[0]:.2f} x {size[1]:.2f} x {size[2]:.2f})"
        )
    if d["skeleton_joints"]:
        lines.append(f"skeleton      {d['skeleton_joints']} joints")
    names = d["points"]
    shown = ", ".join(names[:12]) + (f", ... ({len(names)} in all)" if len(names) > 12 else "")
    lines.append(f"points        {len(names)}: {shown}")
    several = sum(e["performer"] for e in d["subjects"]) > 1
    if d["subjects"]:
        lines.append("subjects      " + ", ".join(
            f"{e['name']} ({e['points']} points" + ("" if e["performer"] else ", no arm") + ")" for e in d["subjects"])
            + ("; each performer is its own capture, <file>@<subject>" if several else ""))
        if d["subject"]:
            lines.append(f"subject       {d['subject']} (landmarks.subject)")
    if d["subjects_problem"]:
        lines.append(f"subjects      {d['subjects_problem']}")
    if several and not d["subject"]:
        for e in d["subjects"]:
            if "error" in e:
                lines.append(f"  {e['name']:<15} {e['error']}")
            elif e["performer"]:
                lines.append(f"  {e['name']:<15} preset {e['landmark_preset']}, arms: {', '.join(e['landmark_sides'])}")
        lines.append("landmarks     per subject (landmarks.subject shows one)")
    elif d["landmark_preset"]:
        arms = f"arms: {', '.join(d['landmark_sides'])}" if d["landmark_sides"] else ""
        hands = f"hands without arms: {', '.join(d['landmark_hands_only'])}" if d.get("landmark_hands_only") else ""
        lines.append(f"landmarks     preset {d['landmark_preset']}, {arms or hands or 'arms: none'}")
        for key, pts in d["landmarks"].items():
            lines.append(f"  {key:<15} {' + '.join(pts)}")
    else:
        lines.append("landmarks     no preset matched (set landmarks.mapping)")
    for side, f in (d.get("fingers") or {}).items():
        lines.append(f"fingers       {side}: {', '.join(f['fingers'])} ({f['convention']})")
    for w in d["warnings"]:
        lines.append(f"warning       {w}")
    return "\n".join(lines)


@dataclass
class IngestResult:
    """One input's outcome in a batch."""

    file: Path
    output: Path | None
    status: str  # "ok" | "failed" | "internal-error"
    error: str
    capture: Capture | None
    preset: str | None
    seconds: float
    arms: tuple[str, ...] = ()
    subject: str | None = None  # the subject it was cut to (:func:`pipeline.landmarks.pick`); None: the file's own


SUMMARY_FIELDS = (
    "file", "status", "error", "format", "frames", "rate_hz", "duration_s", "points",
    "gap_fraction", "units", "up_axis", "landmark_preset", "arms", "warnings", "output",
    "sha256", "config_sha256", "code_version",
)


def ingest_batch(
    files: Iterable[tuple[Path, Path]],
    out_dir: Path,
    cfg: Config,
    progress: Callable[[Iterable], Iterable] | None = None,
    save_as: str = "npz",
) -> list[IngestResult]:
    """Ingest every file into ``out_dir/<relative name>.npz`` (or ``.mcap``); one bad file never stops the others.

    A file with several performers gives one capture per performer (:func:`pipeline.landmarks.subjects`),
    ``<stem>@<subject><ext>.npz``, each ingested on its own. Each capture is written atomically (temporary
    file, then rename), and ``out_dir/summary.csv`` is rewritten atomically at the end, so nothing already
    written is lost or half-written.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError("--out", f"{out_dir} exists and is not a folder")
    items = list(files)
    results: list[IngestResult] = []
    taken: set[Path] = set()

    def target_of(rel: Path, label: str) -> Path:
        target = out_dir / rel.parent / f"{label}.{save_as}"
        k = 2
        while target in taken:
            target = out_dir / rel.parent / f"{label}-{k}.{save_as}"
            k += 1
        taken.add(target)
        return target

    def failed(path: Path, exc: Exception, t0: float, subject: str | None) -> IngestResult:
        if isinstance(exc, PipelineError):
            return IngestResult(path, None, "failed", str(exc), None, None, time.perf_counter() - t0, subject=subject)
        # Not the file's fault (or not provably so): reported as an internal error, batch goes on.
        msg = f"{path}: internal error: {type(exc).__name__}: {exc}"
        return IngestResult(path, None, "internal-error", msg, None, None, time.perf_counter() - t0, subject=subject)

    iterator: Iterable = progress(items) if progress else items
    for path, rel in iterator:
        t0 = time.perf_counter()
        try:
            whole = read_capture(path, cfg.ingest)
            found = landmarks.subjects(whole, cfg.landmarks)
            wanted = found.wanted(cfg.landmarks.subject)
        except (PipelineError, MemoryError, RuntimeError, OSError) as exc:
            target_of(rel, rel.name)
            results.append(failed(path, exc, t0, None))
            continue
        for subject in wanted:
            target = target_of(rel, f"{rel.stem}@{subject}{rel.suffix}" if found.several else rel.name)
            try:
                capture = landmarks.pick(whole, found, subject)
                lm = _landmarks(capture, cfg)
                if save_as == "mcap":
                    # Imported here: only this output form needs the MCAP writer and its compressors.
                    from pipeline.formats.mcapfile import write_capture_mcap

                    write_capture_mcap(capture, target)
                else:
                    capture.save(target)
                results.append(
                    IngestResult(
                        path, target, "ok", "", capture, lm.preset if lm else None,
                        time.perf_counter() - t0, lm.sides if lm else (), subject,
                    )
                )
            except (PipelineError, MemoryError, RuntimeError, OSError) as exc:
                results.append(failed(path, exc, t0, subject))
    write_summary(out_dir / "summary.csv", results, cfg)
    return results


def summary_fields(results: Sequence[IngestResult]) -> tuple[str, ...]:
    """:data:`SUMMARY_FIELDS`, with ``subject`` after ``file`` where a capture was cut to a subject."""
    if not any(r.subject is not None for r in results):
        return SUMMARY_FIELDS
    return SUMMARY_FIELDS[:1] + ("subject",) + SUMMARY_FIELDS[1:]


def summary_rows(results: Sequence[IngestResult], cfg: Config) -> list[dict[str, Any]]:
    """One row per capture; ``sha256``, ``config_sha256`` and ``code_version`` say what its output was made from."""
    rows = []
    fields = summary_fields(results)
    for r in results:
        c = r.capture
        row: dict[str, Any] = {k: "" for k in fields}
        rec = provenance.record(r.file, cfg, c.source.sha256 if c is not None else None, subject=r.subject)
        if r.subject is not None:
            row["subject"] = r.subject
        row.update(file=str(r.file), status=r.status, error=r.error, output="" if r.output is None else str(r.output),
                   sha256=rec["input_sha256"] or "", config_sha256=rec["config_sha256"], code_version=rec["code_version"])
        if c is not None:
            row.update(
                format=c.source.format,
                frames=c.n_frames,
                rate_hz=f"{c.rate_hz:g}",
                duration_s=f"{c.duration_s:.3f}",
                points=c.n_points,
                gap_fraction=f"{c.gap_fraction:.4f}",
                units=c.source.units,
                up_axis=c.source.up_axis,
                landmark_preset=r.preset or "",
                arms=" ".join(r.arms),
                warnings=len(c.warnings),
            )
        rows.append(row)
    return rows


def write_summary(path: Path, results: Sequence[IngestResult], cfg: Config) -> Path:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=summary_fields(results), lineterminator="\n")
    w.writeheader()
    for row in summary_rows(results, cfg):
        w.writerow(row)
    return write_bytes_atomic(path, buf.getvalue().encode("utf-8"))


def format_table(results: Sequence[IngestResult]) -> str:
    """A fixed-width summary table for the terminal."""
    header = ("file", "status", "format", "frames", "rate", "points", "gaps", "preset")
    rows = []
    for r in results:
        c = r.capture
        file = r.file.name if r.subject is None else f"{r.file.name}@{r.subject}"
        if c is None:
            rows.append((file, r.status, "", "", "", "", "", ""))
        else:
            rows.append(
                (file, r.status, c.source.format, str(c.n_frames), f"{c.rate_hz:g}", str(c.n_points),
                 f"{100 * c.gap_fraction:.1f}%", r.preset or "-")
            )
    widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h) for i, h in enumerate(header)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    lines = [fmt.format(*header), fmt.format(*("-" * w for w in widths))]
    lines += [fmt.format(*row) for row in rows]
    return "\n".join(lines)
