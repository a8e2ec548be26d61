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
from pipeline.canonical import Capture, write_bytes_atomic
from pipeline.config import Config
from pipeline.errors import PipelineError, UsageError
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


def ingest_one(path: Path, cfg: Config) -> tuple[Capture, landmarks.LandmarkMap | None]:
    """Read one file and check its landmarks (an error when ``ingest.require_landmarks``)."""
    capture = read_capture(path, cfg.ingest)
    lm = landmarks.resolve(
        capture, cfg.landmarks.preset, cfg.landmarks.mapping, require=cfg.ingest.require_landmarks
    )
    return capture, lm


def describe(capture: Capture, lm: landmarks.LandmarkMap | None) -> dict[str, Any]:
    """What ``dsmc inspect --json`` prints: the facts a user checks before running the pipeline."""
    box = capture.bbox()
    src = capture.source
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
        "skeleton_joints": None if capture.skeleton is None else len(capture.skeleton.joint_names),
        "reader": src.reader,
        "sha256": src.sha256,
        "warnings": list(capture.warnings),
        "extra": dict(src.extra),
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
    if d["landmark_preset"]:
        arms = f"arms: {', '.join(d['landmark_sides'])}" if d["landmark_sides"] else ""
        hands = f"hands without arms: {', '.join(d['landmark_hands_only'])}" if d.get("landmark_hands_only") else ""
        lines.append(f"landmarks     preset {d['landmark_preset']}, {arms or hands or 'arms: none'}")
        for key, pts in d["landmarks"].items():
            lines.append(f"  {key:<15} {' + '.join(pts)}")
    else:
        lines.append("landmarks     no preset matched (set landmarks.mapping)")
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

    Each capture is written atomically (temporary file, then rename), and ``out_dir/summary.csv``
    is rewritten atomically at the end, so nothing already written is lost or half-written.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError("--out", f"{out_dir} exists and is not a folder")
    items = list(files)
    results: list[IngestResult] = []
    taken: set[Path] = set()
    iterator: Iterable = progress(items) if progress else items
    for path, rel in iterator:
        t0 = time.perf_counter()
        target = out_dir / rel.parent / f"{rel.name}.{save_as}"
        k = 2
        while target in taken:
            target = out_dir / rel.parent / f"{rel.name}-{k}.{save_as}"
            k += 1
        taken.add(target)
        try:
            capture, lm = ingest_one(path, cfg)
            if save_as == "mcap":
                # Imported here: only this output form needs the MCAP writer and its compressors.
                from pipeline.formats.mcapfile import write_capture_mcap

                write_capture_mcap(capture, target)
            else:
                capture.save(target)
            results.append(
                IngestResult(
                    path, target, "ok", "", capture, lm.preset if lm else None,
                    time.perf_counter() - t0, lm.sides if lm else (),
                )
            )
        except PipelineError as exc:
            results.append(IngestResult(path, None, "failed", str(exc), None, None, time.perf_counter() - t0))
        except (MemoryError, RuntimeError, OSError) as exc:
            # Not the file's fault (or not provably so): reported as an internal error, batch goes on.
            msg = f"{path}: internal error: {type(exc).__name__}: {exc}"
            results.append(IngestResult(path, None, "internal-error", msg, None, None, time.perf_counter() - t0))
    write_summary(out_dir / "summary.csv", results, cfg)
    return results


def summary_rows(results: Sequence[IngestResult], cfg: Config) -> list[dict[str, Any]]:
    """One row per input; ``sha256``, ``config_sha256`` and ``code_version`` say what its output was made from."""
    rows = []
    for r in results:
        c = r.capture
        row: dict[str, Any] = {k: "" for k in SUMMARY_FIELDS}
        rec = provenance.record(r.file, cfg, c.source.sha256 if c is not None else None)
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
    w = csv.DictWriter(buf, fieldnames=SUMMARY_FIELDS, lineterminator="\n")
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
        if c is None:
            rows.append((r.file.name, r.status, "", "", "", "", "", ""))
        else:
            rows.append(
                (r.file.name, r.status, c.source.format, str(c.n_frames), f"{c.rate_hz:g}", str(c.n_points),
                 f"{100 * c.gap_fraction:.1f}%", r.preset or "-")
            )
    widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h) for i, h in enumerate(header)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    lines = [fmt.format(*header), fmt.format(*("-" * w for w in widths))]
    lines += [fmt.format(*row) for row in rows]
    return "\n".join(lines)
