"""Qualisys Track Manager TSV exports (3D marker data) -> canonical Capture."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

import pipeline
from pipeline.canonical import Capture
from pipeline.config import IngestConfig
from pipeline.errors import CaptureFormatError
from pipeline.formats._common import (
    check_rate,
    choose_up,
    finite_or_nan,
    grid_time,
    is_number,
    marker_capture,
    marker_table,
    rate_from_time,
    read_text,
    resolve_rate,
    resolve_units,
)

READER = f"pipeline tsv parser {pipeline.__version__}"

#: Header keys of a QTM 3D export that this reader reads (others are kept in ``extra["header"]``).
HEADER_KEYS = ("NO_OF_FRAMES", "NO_OF_CAMERAS", "NO_OF_MARKERS", "FREQUENCY", "NO_OF_ANALOG", "ANALOG_FREQUENCY",
               "DESCRIPTION", "TIME_STAMP", "DATA_INCLUDED", "MARKER_NAMES", "TRAJECTORY_TYPES")
MAX_HEADER_LINES = 64
"""A QTM header has a dozen lines: a file with no data table within this many lines is not a QTM export."""


def _number(header: dict[str, list[str]], key: str, warnings: list[str], whole: bool = False) -> float | None:
    cells = header.get(key)
    if not cells:
        return None
    try:
        v = float(cells[0])
    except ValueError:
        warnings.append(f"header {key} {cells[0][:20]!r} is not a number; ignored")
        return None
    if not math.isfinite(v) or (whole and (v < 0 or v != int(v))):
        warnings.append(f"header {key} {cells[0][:20]!r} is not a {'whole count' if whole else 'finite number'}; ignored")
        return None
    return v


def read(path: Path, cfg: IngestConfig) -> Capture:
    """Read a Qualisys Track Manager TSV export of 3D marker trajectories.

    Layout (tab-delimited, one record per line)::

        NO_OF_FRAMES   6000
        NO_OF_CAMERAS  7
        NO_OF_MARKERS  21
        FREQUENCY      100
        ...            (NO_OF_ANALOG, ANALOG_FREQUENCY, DESCRIPTION, TIME_STAMP, DATA_INCLUDED 3D)
        MARKER_NAMES   <name 1>  <name 2> ...
        TRAJECTORY_TYPES  Measured  Mixed ...      (optional)
        Frame  Time  <name 1> X  <name 1> Y  <name 1> Z  ...     (optional: older exports have none)
        <frame> <time> x y z x y z ...             (mm; 0 0 0, empty cells or NaN: a gap)

    Decisions:

    * The data rule: the frame and marker counts are what the rows hold; NO_OF_FRAMES and NO_OF_MARKERS
      that disagree are warnings, never allocation sizes. ``Source.frames_in_file`` is NO_OF_FRAMES.
    * Marker names: MARKER_NAMES, else the ``<name> X`` column heads; data columns past the names are
      unnamed markers (a warning).
    * Gaps: QTM writes an unmeasured marker as ``0.000 0.000 0.000`` (or leaves its cells empty): a
      marker exactly at the origin in all three coordinates is a gap, as are empty and non-finite cells.
    * Rate: FREQUENCY, else the Time column's steps; ``cfg.rate_hz`` overrides. Time: the Time column
      where it lies on the rate's grid, else ``frame index / rate``; shifted to start at 0.
    * Units: QTM's 3D export is in millimetres; ``cfg.units`` overrides.
    * Up axis: QTM's lab frame is +Z up by default; the body's own up (head/shoulder over pelvis/feet
      markers) wins where the names allow it, and ``cfg.up_axis`` overrides both.
    * Only 3D data: a 6DOF or 2D export (``DATA_INCLUDED``) is an error naming it.

    Returns a Capture with ``points`` ``(T, P, 3)`` metres, Z up, and ``time`` ``(T,)`` seconds from 0;
    ``Source.extra`` holds the header as found, the trajectory types and the original start time.
    """
    path = Path(path)
    text = read_text(path)
    lines = text.splitlines()
    warnings: list[str] = []
    if not lines or not lines[0].lstrip().upper().startswith("NO_OF_FRAMES"):
        raise CaptureFormatError(path, "not a Qualisys TSV export: the first line should start with 'NO_OF_FRAMES'")

    header: dict[str, list[str]] = {}
    start = None
    col_heads: list[str] | None = None
    for i, line in enumerate(lines[:MAX_HEADER_LINES]):
        cells = line.rstrip("\r\n").split("\t")
        key = cells[0].strip()
        if key.lower() == "frame" and len(cells) > 1 and cells[1].strip().lower() == "time":
            col_heads = [c.strip() for c in cells]
            start = i + 1
            break
        if key.upper() in HEADER_KEYS or (key.isupper() and key.replace("_", "").isalnum()):
            header[key.upper()] = [c.strip() for c in cells[1:]]
            continue
        if key and is_number(key):
            start = i  # an older export: the data begin right after the header
            break
        if not line.strip():
            continue
        raise CaptureFormatError(path, f"line {i + 1} is neither a header field nor the 'Frame Time ...' row: {line[:40]!r}")
    if start is None:
        raise CaptureFormatError(path, f"no data table within the first {MAX_HEADER_LINES} lines (a 'Frame Time ...' row or numbers)")

    included = (header.get("DATA_INCLUDED") or ["3D"])[0].upper()
    if included != "3D":
        raise CaptureFormatError(path, f"DATA_INCLUDED is {included!r}: only 3D marker exports are read")
    names = list(header.get("MARKER_NAMES", []))
    while names and not names[-1]:
        names.pop()
    first = 2 if col_heads is not None else 0
    if not names and col_heads is not None:
        names = [h.rsplit(" ", 1)[0] for h in col_heads[first::3] if h]

    names, table = marker_table(path, text, lines, start, lambda line: line.split("\t"), names, first, "TSV",
                                "MARKER_NAMES", warnings)
    n_markers = len(names)
    n_frames = table.shape[0]
    raw = finite_or_nan(table[:, first:].reshape(n_frames, n_markers, 3))
    at_origin = (raw == 0.0).all(axis=2)
    raw[at_origin] = np.nan
    time_col = table[:, 1] if first else np.full(n_frames, np.nan)

    declared_frames = _number(header, "NO_OF_FRAMES", warnings, whole=True)
    declared_markers = _number(header, "NO_OF_MARKERS", warnings, whole=True)
    if declared_frames is not None and int(declared_frames) != n_frames:
        warnings.append(f"NO_OF_FRAMES says {int(declared_frames)}, the file holds {n_frames} frames; read {n_frames}")
    if declared_markers is not None and int(declared_markers) != n_markers:
        warnings.append(f"NO_OF_MARKERS says {int(declared_markers)}, the file has {n_markers}; read {n_markers}")

    file_rate, rate_from = _number(header, "FREQUENCY", warnings), "FREQUENCY"
    if file_rate is None or file_rate <= 0:
        file_rate, rate_from = (rate_from_time(time_col) if first else None), "Time column"
        if file_rate is not None:
            warnings.append(f"no FREQUENCY in the header; {file_rate:.6g} Hz from the Time column")
    rate = check_rate(path, resolve_rate(path, file_rate, cfg, warnings))

    extra: dict[str, Any] = {
        "header": {k: " ".join(v) for k, v in header.items() if k not in ("MARKER_NAMES", "TRAJECTORY_TYPES")},
        "trajectory_types": header.get("TRAJECTORY_TYPES", [])[:n_markers],
        "frames_declared": None if declared_frames is None else int(declared_frames),
        "markers_declared": None if declared_markers is None else int(declared_markers),
        "frames_read": n_frames,
        "gaps_at_origin": int(at_origin.sum()),
        "rate_from": "config" if cfg.rate_hz is not None else rate_from,
    }
    time_s, why = grid_time(time_col, rate) if first else (None, "no Time column")
    if time_s is not None:
        extra["time_from"] = "Time column"
        extra["time_start_s"] = float(time_col[0])
    else:
        extra["time_from"] = f"frame index / rate ({why})"
        if cfg.rate_hz is None and first:
            warnings.append(f"{why}; times taken from the frame index at {rate:g} Hz")

    units, scale, _ = resolve_units("mm", cfg)
    up, rule = choose_up(names, raw, cfg, "z", warnings, "Qualisys default")
    extra["up_axis_rule"] = rule
    return marker_capture(
        path, fmt="tsv", names=names, raw=raw, scale=scale, units=units, up=up, rate_hz=rate,
        frames_in_file=int(declared_frames) if declared_frames is not None else n_frames, reader=READER,
        time_s=time_s, extra=extra, warnings=warnings,
    )

