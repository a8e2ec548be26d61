"""OpenSim TRC marker files (tab-, comma- or space-delimited) -> canonical Capture."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

import pipeline
from pipeline.canonical import Capture
from pipeline.config import IngestConfig
from pipeline.errors import CaptureFormatError
from pipeline.formats._common import (
    MIN_POINTS_FOR_BODY,
    body_size,
    check_rate,
    choose_up,
    finite_or_nan,
    grid_time,
    marker_capture,
    marker_table,
    parse_unit,
    rate_from_time,
    read_text,
    resolve_rate,
    resolve_units,
)

READER = f"pipeline trc parser {pipeline.__version__}"

# -- the TRC reader ----------------------------------------------------------------------------------


def split_cells(line: str, delim: str | None) -> list[str]:
    return line.split(delim) if delim is not None else line.split()


def _header_number(header: dict[str, str], key: str, warnings: list[str]) -> float | None:
    raw = header.get(key.lower())
    if raw is None or raw == "":
        return None
    try:
        v = float(raw)
    except ValueError:
        warnings.append(f"header {key} {raw[:20]!r} is not a number; ignored")
        return None
    if not math.isfinite(v):
        warnings.append(f"header {key} {raw[:20]!r} is not finite; ignored")
        return None
    return v


def _header_count(header: dict[str, str], key: str, warnings: list[str]) -> int | None:
    v = _header_number(header, key, warnings)
    if v is None:
        return None
    if v < 0 or v != int(v):
        warnings.append(f"header {key} {header[key.lower()][:20]!r} is not a whole count; ignored")
        return None
    return int(v)


def read(path: Path, cfg: IngestConfig) -> Capture:
    """Read an OpenSim TRC file.

    Layout (one record per line)::

        PathFileType  4  (X/Y/Z)  <name>
        DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  OrigNumFrames
        <the values of those keys>
        Frame#  Time  <marker 1>  <blank>  <blank>  <marker 2> ...
        <blank> <blank> X1 Y1 Z1 X2 Y2 Z2 ...
        <optional blank line>
        <frame> <time> x y z x y z ...      (empty cells or NaN: gaps)

    Decisions:

    * The data rule: the frame and marker counts are what the rows hold; a header count that disagrees
      is a warning, never an allocation size. ``Source.frames_in_file`` is the header's NumFrames.
    * Rate: DataRate (else CameraRate, else estimated from the Time column); ``cfg.rate_hz`` overrides.
    * Time: the Time column where it lies on the rate's frame grid (``time = k / rate``, which keeps a
      dropped frame as a longer step and removes the writer's rounding); else ``frame index / rate``.
      The column's first value is recorded as ``extra["time_start_s"]`` and time is shifted to start at 0.
    * Units: the header's Units; if missing or unknown, inferred from body size (8 markers or more), else
      mm (the OpenSim norm).
    * Up axis: TRC headers do not state one. OpenSim's convention is +Y up and is the default; but where
      the marker names include head/shoulder/sternum *and* pelvis/foot landmarks, and the median vector
      from the lower to the upper ones lies within ~37 degrees of one positive axis, that axis is used
      (with a warning when it is not Y). pyomeca's comma-delimited TRC is a Vicon lab export with +Z up
      (sternum 430 mm above the ASIS markers along Z) and is read as Z up this way. ``cfg.up_axis``
      overrides both.

    Returns a Capture with ``points`` ``(T, P, 3)`` metres, Z up, and ``time`` ``(T,)`` seconds from 0;
    ``Source.extra`` holds the header as found, the delimiter, the rule that chose the up axis and
    the original start time.
    """
    path = Path(path)
    text = read_text(path)
    lines = text.splitlines()
    warnings: list[str] = []
    if not lines or not lines[0].lstrip().lower().startswith("pathfiletype"):
        raise CaptureFormatError(path, "not a TRC file: the first line should start with 'PathFileType'")
    if len(lines) < 5:
        raise CaptureFormatError(
            path, f"TRC header is incomplete: {len(lines)} line(s), expected 5 (PathFileType, keys, values, names, X1 Y1 Z1)"
        )
    keys_line = lines[1]
    delim: str | None = "\t" if "\t" in keys_line else ("," if "," in keys_line else None)
    keys = [c.strip() for c in split_cells(keys_line, delim) if c.strip()]
    if not any(k.lower() in ("datarate", "numframes", "nummarkers") for k in keys):
        raise CaptureFormatError(path, "line 2 should name the header fields (DataRate, CameraRate, NumFrames, ...)")
    # The Rajagopal files double some tabs on the values line only: pair the non-blank cells.
    vals = [c.strip() for c in split_cells(lines[2], delim) if c.strip()]
    if len(vals) != len(keys):
        warnings.append(f"header has {len(keys)} keys but {len(vals)} values; paired in order")
    header_raw = dict(zip(keys, vals, strict=False))  # extra keys or values are left unpaired
    header = {k.lower(): v for k, v in header_raw.items()}

    name_cells = [c.strip() for c in split_cells(lines[3], delim)]
    if len(name_cells) < 2 or not name_cells[0].lower().startswith("frame") or name_cells[1].lower() != "time":
        raise CaptureFormatError(path, "line 4 should start with 'Frame#' and 'Time', then the marker names")
    rest = name_cells[2:]
    while rest and not rest[-1]:
        rest.pop()
    # Names sit every third cell with two blanks between; writers that do not pad are read as listed.
    if all(not c for j, c in enumerate(rest) if j % 3):
        names = rest[0::3]
    else:
        names = [c for c in rest if c]

    start = 4
    axis_cells = [c.strip() for c in split_cells(lines[4], delim) if c.strip()]
    if axis_cells and re.fullmatch(r"[XYZxyz]\d*", axis_cells[0]):
        start = 5
    else:
        warnings.append("no 'X1 Y1 Z1 ...' line after the marker names; data read from line 5")

    names, table = marker_table(path, text, lines, start, lambda line: split_cells(line, delim), names, 2, "TRC",
                                "the names line", warnings)
    n_markers = len(names)
    n_frames = table.shape[0]
    raw = finite_or_nan(table[:, 2:].reshape(n_frames, n_markers, 3))
    time_col = table[:, 1]

    declared_frames = _header_count(header, "NumFrames", warnings)
    declared_markers = _header_count(header, "NumMarkers", warnings)
    if declared_frames is not None and declared_frames != n_frames:
        warnings.append(f"header NumFrames says {declared_frames}, the file holds {n_frames} frames; read {n_frames}")
    if declared_markers is not None and declared_markers != n_markers:
        warnings.append(
            f"header NumMarkers says {declared_markers}, the file has {n_markers} "
            f"({len([n for n in names if n])} named); read {n_markers}"
        )

    # Rate: DataRate, else CameraRate, else the Time column's steps.
    file_rate = _header_number(header, "DataRate", warnings)
    rate_from = "DataRate"
    if file_rate is None or file_rate <= 0:
        file_rate, rate_from = _header_number(header, "CameraRate", warnings), "CameraRate"
    if file_rate is None or file_rate <= 0:
        file_rate, rate_from = rate_from_time(time_col), "Time column"
        if file_rate is not None:
            warnings.append(f"no DataRate in the header; {file_rate:.6g} Hz from the Time column")
    rate = check_rate(path, resolve_rate(path, file_rate, cfg, warnings))

    extra: dict[str, Any] = {
        "delimiter": {"\t": "tab", ",": "comma", None: "whitespace"}[delim],
        "header": header_raw,
        "frames_declared": declared_frames,
        "markers_declared": declared_markers,
        "frames_read": n_frames,
        "rate_from": "config" if cfg.rate_hz is not None else rate_from,
    }
    time_s, why = grid_time(time_col, rate)
    if time_s is not None:
        t0 = float(time_col[0])
        extra["time_from"] = "Time column"
        extra["time_start_s"] = t0
        if t0 < 0:
            warnings.append(f"time starts at {t0:g} s; shifted to 0 (original start in extra.time_start_s)")
    else:
        extra["time_from"] = f"frame index / rate ({why})"
        if cfg.rate_hz is None:
            warnings.append(f"{why}; times taken from the frame index at {rate:g} Hz")
        if np.isfinite(time_col[0]):
            extra["time_start_s"] = float(time_col[0])

    unit_text = header.get("units")
    stated = parse_unit(unit_text)
    size = body_size(raw) if n_markers >= MIN_POINTS_FOR_BODY else None
    if stated is None and cfg.units == "auto":
        if unit_text:
            warnings.append(f"header Units {unit_text[:20]!r} is not a known unit")
        if size is not None:
            units, scale, w = resolve_units(None, cfg, size)
        else:
            units, scale, w = resolve_units(None, cfg, None)
        if w:
            warnings.append(w)
    else:
        units, scale, _ = resolve_units(stated, cfg)

    up, rule = choose_up(names, raw, cfg, "y", warnings, "OpenSim default")
    extra["up_axis_rule"] = rule

    return marker_capture(
        path, fmt="trc", names=names, raw=raw, scale=scale, units=units, up=up, rate_hz=rate,
        frames_in_file=declared_frames if declared_frames is not None else n_frames, reader=READER, time_s=time_s, extra=extra, warnings=warnings,
    )
