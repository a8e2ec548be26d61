"""Marker CSV files (Vicon Nexus export, Kinetics Toolkit export, generic name_x/y/z) -> canonical Capture."""

from __future__ import annotations

import csv as _stdcsv  # the standard library's csv
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

import pipeline
from pipeline.canonical import Capture
from pipeline.config import IngestConfig
from pipeline.errors import CaptureFormatError
from pipeline.formats._common import (
    MIN_POINTS_FOR_BODY,
    UNIT_SCALE,
    body_size,
    check_rate,
    check_table_size,
    choose_up,
    finite_or_nan,
    grid_time,
    is_number,
    marker_capture,
    parse_numeric,
    parse_unit,
    rate_from_time,
    read_text,
    resolve_rate,
    resolve_units,
)

READER = f"pipeline csv parser {pipeline.__version__}"

EXPECTED = (
    "expected a Vicon 'Trajectories' export, a Kinetics Toolkit 'Time, <name>[0], <name>[1], <name>[2]' "
    "header, or 'time, <name>_x, <name>_y, <name>_z' columns"
)

#: Section titles of a Vicon Nexus CSV export (a line holding only the title).
VICON_SECTIONS = ("trajectories", "devices", "model outputs", "joints", "segments", "events", "global angle")

_KTK_COL = re.compile(r"^\s*(?P<name>.+?)\[(?P<i>\d+)\]\s*$")
_POS_COL = re.compile(
    r"^\s*(?P<name>.*?\S)\s*[_.:\s]\s*(?P<axis>[xyzw])\s*(?:[\(\[]\s*(?P<unit>[^\)\]]*?)\s*[\)\]])?\s*$",
    re.IGNORECASE,
)
_TIME_COL = re.compile(
    r"^\s*(?P<name>time|t|times|timestamp|time_s|seconds|secs?)\s*(?:[\(\[]\s*(?P<unit>[^\)\]]*?)\s*[\)\]])?\s*$",
    re.IGNORECASE,
)
_TIME_UNITS = {"s": 1.0, "sec": 1.0, "secs": 1.0, "second": 1.0, "seconds": 1.0, "ms": 1e-3, "us": 1e-6}


def _blank(cells: Sequence[str]) -> bool:
    return not any(c.strip() for c in cells)


def _section_title(cells: Sequence[str]) -> str | None:
    """The Vicon section title a line holds (lower case), or None."""
    if not cells or not cells[0].strip():
        return None
    if any(c.strip() for c in cells[1:]):
        return None
    t = cells[0].strip().lower()
    return t if t in VICON_SECTIONS else None


def _data_rows(
    rows: list[list[str]], start: int, stop: int, text: str, width: int, warnings: list[str]
) -> tuple[list[list[str]], list[int]]:
    """Non-blank rows ``start..stop`` with their 1-based line numbers; a cut-off last row is dropped.

    ``width`` is the cell count the header implies (the reference for a file with one data row).
    """
    out: list[list[str]] = []
    nos: list[int] = []
    for i in range(start, stop):
        if not _blank(rows[i]):
            out.append(rows[i])
            nos.append(i + 1)
    # A file cut mid-line ends without a newline and with a shorter last row than the one before.
    ref = len(out[-2]) if len(out) >= 2 else width
    if stop == len(rows) and out and not text.endswith(("\n", "\r")) and len(out[-1]) < ref:
        warnings.append(f"last line ({nos[-1]}) is incomplete (file truncated?); dropped")
        out.pop()
        nos.pop()
    return out, nos


def _units(stated: str | None, raw: np.ndarray, cfg: IngestConfig, warnings: list[str], fallback: str) -> tuple[str, float]:
    """``(Source.units label, metres per unit)``: config, else stated, else body size, else ``fallback``."""
    if cfg.units != "auto" or stated is not None:
        label, scale, _ = resolve_units(stated, cfg)
        return label, scale
    size = body_size(raw) if raw.shape[1] >= MIN_POINTS_FOR_BODY else None
    if size is not None:
        label, scale, _ = resolve_units(None, cfg, size)
        return label, scale
    warnings.append(f"the file states no units and holds too few points to tell them; assumed {fallback}")
    return f"{fallback} (assumed)", UNIT_SCALE[fallback]


def _time_and_rate(
    path: Path, t_col: np.ndarray | None, file_rate: float | None, cfg: IngestConfig, warnings: list[str], extra: dict[str, Any]
) -> tuple[float, np.ndarray | None]:
    """Rate and ``(T,)`` seconds (None: frame index / rate) from a time column and/or a stated rate."""
    if file_rate is None and t_col is not None:
        file_rate = rate_from_time(t_col)
        extra["rate_from"] = "time column"
    if cfg.rate_hz is not None:
        extra["rate_from"] = "config"
    rate = check_rate(path, resolve_rate(path, file_rate, cfg, warnings))
    if t_col is None:
        extra["time_from"] = "frame index / rate"
        return rate, None
    time_s, why = grid_time(t_col, rate)
    if time_s is None:
        extra["time_from"] = f"frame index / rate ({why})"
        if cfg.rate_hz is None:
            warnings.append(f"{why}; times taken from the frame index at {rate:g} Hz")
        return rate, None
    extra["time_from"] = "time column"
    extra["time_start_s"] = float(t_col[0])
    if t_col[0] < 0:
        warnings.append(f"time starts at {float(t_col[0]):g} s; shifted to 0 (original start in extra.time_start_s)")
    return rate, time_s


# -- layout 1: Vicon Nexus ---------------------------------------------------------------------------


def _read_vicon(path: Path, rows: list[list[str]], text: str, cfg: IngestConfig) -> Capture:
    warnings: list[str] = []
    sections = [(i, _section_title(r)) for i, r in enumerate(rows) if _section_title(r)]
    traj = [i for i, title in sections if title == "trajectories"]
    if not traj:
        found = ", ".join(sorted({str(t) for _, t in sections}))
        raise CaptureFormatError(path, f"Vicon CSV export without a 'Trajectories' section (found: {found})")
    s = traj[0]
    if len(rows) < s + 5:
        raise CaptureFormatError(
            path, "the Trajectories section is cut short: expected rate, labels, axes and units lines before the data"
        )
    rate_cells = [c.strip() for c in rows[s + 1] if c.strip()]
    file_rate = float(rate_cells[0]) if rate_cells and is_number(rate_cells[0]) else None
    if file_rate is None:
        warnings.append("no frame rate on the line after 'Trajectories'")
    elif not (math.isfinite(file_rate) and file_rate > 0):
        warnings.append(f"frame rate {rate_cells[0]!r} after 'Trajectories' is not usable")
        file_rate = None
    labels = [c.strip() for c in rows[s + 2]]
    axes = [c.strip().lower() for c in rows[s + 3]]
    unit_cells = [c.strip() for c in rows[s + 4]]
    if not axes or axes[0] != "frame":
        raise CaptureFormatError(path, f"line {s + 4} should be the axes line 'Frame, Sub Frame, X, Y, Z, ...'")
    cols = [c for c in range(len(axes) - 2) if axes[c : c + 3] == ["x", "y", "z"]]
    if not cols:
        raise CaptureFormatError(path, f"no X, Y, Z columns on the axes line (line {s + 4}); {EXPECTED}")
    names = [labels[c] if c < len(labels) else "" for c in cols]
    units_found = {(unit_cells[c + k] if c + k < len(unit_cells) else "") for c in cols for k in range(3)}
    parsed = {parse_unit(u) for u in units_found}
    if len(parsed) > 1:
        raise CaptureFormatError(path, f"mixed units on the units line: {', '.join(sorted(units_found))}")
    stated = parsed.pop()
    if stated is None and cfg.units == "auto":
        warnings.append(f"units line gives {', '.join(sorted(units_found))!r}, not a known unit")

    stop = next((i for i, _ in sections if i > s), len(rows))
    end = s + 5
    while end < stop and not _blank(rows[end]):
        end += 1  # the section's data ends at its first blank line
    data, nos = _data_rows(rows, s + 5, end, text, len(axes), warnings)
    if not data:
        raise CaptureFormatError(path, "the Trajectories section holds no data rows")
    width = max(len(axes), cols[-1] + 3)
    table = parse_numeric(data, width, path, nos)
    raw = finite_or_nan(np.stack([table[:, c : c + 3] for c in cols], axis=1))  # (T, P, 3)
    extra: dict[str, Any] = {
        "layout": "vicon",
        "sections": [str(t) for _, t in sections],
        "subjects": sorted({n.split(":", 1)[0] for n in names if ":" in n}),
        "rate_from": "rate line",
    }
    if len(axes) > 1 and axes[1] == "sub frame" and np.any(np.nan_to_num(table[:, 1]) != 0):
        warnings.append("rows with a non-zero Sub Frame; each row read as one frame")
    frames = table[:, 0]
    t_col = None
    if file_rate is not None and np.all(np.isfinite(frames)):
        with np.errstate(over="ignore", invalid="ignore"):  # absurd frame numbers: grid_time rejects
            t_col = (frames - frames[0]) / file_rate
        extra["first_frame"] = int(frames[0]) if abs(frames[0]) < 2**53 else None
    rate, time_s = _time_and_rate(path, t_col, file_rate, cfg, warnings, extra)
    # Vicon time comes from the Frame column (there is no time column to have a start).
    extra.pop("time_start_s", None)
    extra["time_from"] = extra["time_from"].replace("time column", "Frame column")
    units, scale = _units(stated, raw, cfg, warnings, "mm")
    up, rule = choose_up(names, raw, cfg, "z", warnings, "Vicon convention")
    extra["up_axis_rule"] = rule
    return marker_capture(
        path, fmt="csv", names=names, raw=raw, scale=scale, units=units, up=up, rate_hz=rate,
        frames_in_file=raw.shape[0], reader=READER, time_s=time_s, extra=extra, warnings=warnings,
    )


# -- layouts 2 and 3: one header line ----------------------------------------------------------------


def _ktk_columns(header: list[str]) -> list[tuple[str, list[int | None]]]:
    """``[(name, [col of [0], [1], [2], [3] or None])]`` for every name with [0], [1] and [2]."""
    found: dict[str, dict[int, int]] = {}
    order: list[str] = []
    for c, cell in enumerate(header):
        m = _KTK_COL.match(cell)
        if not m:
            continue
        name, i = m.group("name").strip(), int(m.group("i"))
        if name not in found:
            found[name] = {}
            order.append(name)
        found[name].setdefault(i, c)
    out = []
    for name in order:
        idx = found[name]
        if all(i in idx for i in (0, 1, 2)) and set(idx) <= {0, 1, 2, 3}:
            out.append((name, [idx[0], idx[1], idx[2], idx.get(3)]))
    return out


def _generic_columns(header: list[str]) -> tuple[list[tuple[str, int, str | None]], int, bool]:
    """Position triplets ``[(name, first col, unit text)]``, axis columns left out, and whether any
    axis columns came in another order than x, y, z (a sign of Euler angles)."""
    parsed = [_POS_COL.match(c) for c in header]
    quats = {m.group("name").lower() for m in parsed if m and m.group("axis").lower() == "w"}
    used: set[int] = set()
    out: list[tuple[str, int, str | None]] = []
    c = 0
    while c + 2 < len(header):
        ms = parsed[c : c + 3]
        if all(ms):
            names = [m.group("name") for m in ms]  # type: ignore[union-attr]
            axes = [m.group("axis").lower() for m in ms]  # type: ignore[union-attr]
            if axes == ["x", "y", "z"] and len({n.lower() for n in names}) == 1 and names[0].lower() not in quats:
                out.append((names[0], c, ms[0].group("unit")))  # type: ignore[union-attr]
                used.update((c, c + 1, c + 2))
                c += 3
                continue
        c += 1
    axis_cols = [i for i, m in enumerate(parsed) if m]
    left = [i for i in axis_cols if i not in used]
    misordered = bool(left) and any(parsed[i].group("axis").lower() != "w" for i in left)  # type: ignore[union-attr]
    return out, len(left), misordered


def _read_ktk(path: Path, header: list[str], rows: list[list[str]], first: int, text: str, cfg: IngestConfig) -> Capture:
    warnings: list[str] = []
    cols = _ktk_columns(header)
    if not cols:
        raise CaptureFormatError(path, f"no '<name>[0], <name>[1], <name>[2]' columns; {EXPECTED}")
    data, nos = _data_rows(rows, first + 1, len(rows), text, len(header), warnings)
    if not data:
        raise CaptureFormatError(path, "no data rows after the header")
    table = parse_numeric(data, len(header), path, nos)
    names = [n for n, _ in cols]
    raw = finite_or_nan(np.stack([table[:, idx[:3]] for _, idx in cols], axis=1))  # (T, P, 3)
    valid = np.ones(raw.shape[:2], dtype=bool)
    for p, (_, idx) in enumerate(cols):
        if idx[3] is not None:
            w = table[:, idx[3]]
            bad = np.isfinite(w) & (np.abs(w - 1.0) > 1e-9)
            valid[:, p] &= ~bad
    n_bad = int((~valid & np.isfinite(raw).all(axis=2)).sum())
    if n_bad:
        warnings.append(f"{n_bad} samples whose homogeneous 4th component is not 1 read as gaps")
    extra: dict[str, Any] = {"layout": "kinetics_toolkit"}
    rate, time_s = _time_and_rate(path, table[:, 0], None, cfg, warnings, extra)
    if cfg.units != "auto":
        units, scale, _ = resolve_units(None, cfg)
    else:
        units, scale = "m (Kinetics Toolkit convention)", 1.0  # KTK stores SI units and states none
    up, rule = choose_up(names, raw, cfg, "z", warnings, "Kinetics Toolkit convention")
    extra["up_axis_rule"] = rule
    return marker_capture(
        path, fmt="csv", names=names, raw=raw, scale=scale, units=units, up=up, rate_hz=rate,
        frames_in_file=raw.shape[0], reader=READER, time_s=time_s, extra=extra, warnings=warnings, valid=valid,
    )


def _read_generic(
    path: Path, header: list[str], rows: list[list[str]], first: int, text: str, cfg: IngestConfig
) -> Capture:
    warnings: list[str] = []
    triplets, n_left, misordered = _generic_columns(header)
    if not triplets:
        why = (
            "its x/y/z columns are not consecutive x, y, z triplets (rotations?)"
            if misordered
            else "it has no position columns"
        )
        raise CaptureFormatError(path, f"no marker positions: {why}; {EXPECTED}")
    if n_left:
        warnings.append(f"{n_left} axis column(s) outside x, y, z triplets ignored")
    time_cols = [(c, _TIME_COL.match(h)) for c, h in enumerate(header)]
    time_cols = [(c, m) for c, m in time_cols if m]
    data, nos = _data_rows(rows, first + 1, len(rows), text, len(header), warnings)
    if not data:
        raise CaptureFormatError(path, "no data rows after the header")
    width = max(len(header), triplets[-1][1] + 3)
    pos_cols = sorted({c + k for _, c, _ in triplets for k in range(3)} | {c for c, _ in time_cols[:1]})
    # Only the columns we read must be numeric (labels or notes elsewhere are left alone).
    check_table_size(path, data, width)
    picked = [[r[c] if c < len(r) else "" for c in pos_cols] for r in data]
    table_small = parse_numeric(picked, len(pos_cols), path, nos)
    where = {c: j for j, c in enumerate(pos_cols)}
    names = [n for n, _, _ in triplets]
    raw = finite_or_nan(
        np.stack([table_small[:, [where[c], where[c + 1], where[c + 2]]] for _, c, _ in triplets], axis=1)
    )
    extra: dict[str, Any] = {"layout": "generic", "columns": width}

    t_col = None
    if time_cols:
        c, m = time_cols[0]
        tu = (m.group("unit") or "s").strip().lower()
        if tu not in _TIME_UNITS:
            raise CaptureFormatError(path, f"time column {header[c].strip()!r}: unknown time unit {tu!r}")
        t_col = table_small[:, where[c]] * _TIME_UNITS[tu]
        extra["time_column"] = header[c].strip()
    elif cfg.rate_hz is None:
        raise CaptureFormatError(
            path,
            "no time column ('time' or 't'), so the rows are not frames of a capture (a table such as a "
            f"skeleton hierarchy?); {EXPECTED}, or set ingest.rate_hz to read rows as frames",
        )
    rate, time_s = _time_and_rate(path, t_col, None, cfg, warnings, extra)

    hints = {u.strip() for _, _, u in triplets if u}
    stated = None
    if hints:
        parsed = {parse_unit(u) for u in hints}
        if len(parsed) == 1 and None not in parsed:
            stated = parsed.pop()
        else:
            warnings.append(f"unit hints in the header ({', '.join(sorted(hints))}) are mixed or unknown; ignored")
    units, scale = _units(stated, raw, cfg, warnings, "m")
    up, rule = choose_up(names, raw, cfg, "z", warnings, "canonical default")
    extra["up_axis_rule"] = rule
    return marker_capture(
        path, fmt="csv", names=names, raw=raw, scale=scale, units=units, up=up, rate_hz=rate,
        frames_in_file=raw.shape[0], reader=READER, time_s=time_s, extra=extra, warnings=warnings,
    )


def read(path: Path, cfg: IngestConfig) -> Capture:
    """Read a marker CSV in one of the three layouts.

    The layout is told from the content, not the name:

    1. **Vicon Nexus** (a section-name line ``Trajectories``): rate line, labels line (``Subject:Marker``
       every third cell), axes line (``Frame, Sub Frame, X, Y, Z ...``), units line (``mm`` ...), then data
       until a blank line or the next section (``Devices``, ``Model Outputs`` ... are not read). Units from
       the units line, rate from the rate line, time from the Frame column. Up: +Z (Vicon's lab frame).
    2. **Kinetics Toolkit** (one header line ``Time, C7[0], C7[1], C7[2], C7[3], ...``: homogeneous
       ``x, y, z, 1`` per marker). Units: metres (KTK stores SI and states no unit). Up: +Z, because the
       same motion shipped as ``ktk_kinematics_tennis_serve.c3d`` (POINT:UNITS m, Z up, 'Derrick:C7' ...)
       holds the same numbers as the CSV to float32 precision (4.7e-8 m), with the ankles at z = 0.06 m and
       C7 at z = 1.43 m. A 4th component other than 1 marks that sample a gap.
    3. **Generic** (``time, <name>_x, <name>_y, <name>_z, ...``; also ``<name>.x``, ``<name> X``, any case, an
       optional unit in brackets such as ``C7_x (mm)``). A point is three *consecutive* columns in x, y, z
       order: Euler-angle exports (bvh-toolbox's ``*_rot.csv`` lists ``Hips.z, Hips.x, Hips.y``) and
       quaternions (a ``.w`` column) are not positions. Units: ``cfg.units``, else the header's unit,
       else inferred from body size (8 points or more), else metres with a warning. Up: ``cfg.up_axis``,
       else the axis told by head/shoulder vs pelvis/foot landmarks where they agree robustly (the
       bvh-toolbox ``*_pos.csv`` is a BVH conversion and comes out +Y up this way), else +Z (canonical).

    For the Vicon and KTK layouts too, landmarks that robustly put the body along another axis than
    the layout's convention win, with a warning (neither real file triggers this).

    Rate: the file's (Vicon rate line), else estimated from the time column; ``cfg.rate_hz`` overrides.
    Empty cells and NaN are gaps. A header-less CSV, or one without position columns, is rejected with a
    message that names the layouts read here.

    Returns a Capture with ``points`` ``(T, P, 3)`` metres, Z up; ``Source.extra["layout"]`` names the
    layout found and ``extra["up_axis_rule"]`` what decided the up axis.
    """
    path = Path(path)
    text = read_text(path)
    lines = text.splitlines()
    head = next((ln for ln in lines if ln.strip()), "")
    # Commas, unless the first line has none and tabs or semicolons instead (spreadsheet exports).
    delim = "," if "," in head else ("\t" if "\t" in head else (";" if ";" in head else ","))
    try:
        rows = list(_stdcsv.reader(lines, delimiter=delim))
    except _stdcsv.Error as exc:
        raise CaptureFormatError(path, f"not a readable CSV ({exc})") from None
    first = next((i for i, r in enumerate(rows) if not _blank(r)), None)
    if first is None:
        raise CaptureFormatError(path, f"no content; {EXPECTED}")
    if _section_title(rows[first]) is not None:
        return _read_vicon(path, rows, text, cfg)
    header = [c.strip() for c in rows[first]]
    nonblank = [c for c in header if c]
    if nonblank and sum(is_number(c) for c in nonblank) > len(nonblank) / 2:
        raise CaptureFormatError(path, f"no header line (the first line holds numbers, so its columns have no names); {EXPECTED}")
    if _ktk_columns(header) and header[0].lower() == "time":
        return _read_ktk(path, header, rows, first, text, cfg)
    return _read_generic(path, header, rows, first, text, cfg)

