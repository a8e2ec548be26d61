"""What every reader shares: units, up axes, rates, hashing, and building the canonical Capture."""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.canonical import Capture, Skeleton, Source, unique_names
from pipeline.config import IngestConfig
from pipeline.errors import CaptureFormatError
from pipeline.provenance import file_sha256

#: Metres per file unit.
UNIT_SCALE: dict[str, float] = {
    "m": 1.0,
    "dm": 0.1,
    "cm": 0.01,
    "mm": 0.001,
    "inch": 0.0254,
    "cmu": 0.0254 / 0.45,  # CMU ASF "length 0.45" skeletons, kept by the cgspeed BVH conversions
}

_UNIT_ALIASES = {
    "m": "m", "meter": "m", "meters": "m", "metre": "m", "metres": "m", "mete": "m", "met": "m",
    "dm": "dm",
    "cm": "cm", "centimeter": "cm", "centimeters": "cm", "centimetre": "cm", "centimetres": "cm",
    "mm": "mm", "millimeter": "mm", "millimeters": "mm", "millimetre": "mm", "millimetres": "mm",
    "in": "inch", "inch": "inch", "inches": "inch",
}

#: A typical adult's height in metres, used to infer units from a body's size.
TYPICAL_HEIGHT_M = 1.7


def parse_unit(text: str | None) -> str | None:
    """Normalise a unit string as files write it (``'mm'``, ``'mete'``, ``'Meters'``); None if unknown."""
    if text is None:
        return None
    key = str(text).strip().strip("\x00").strip().lower()
    return _UNIT_ALIASES.get(key)


def infer_unit(body_size: float) -> str:
    """The unit that makes a body of ``body_size`` file units closest to a typical height.

    ``body_size`` is the largest extent of the body (rest-pose skeleton or a frame's point cloud),
    in file units. The choice is made in log space among m, cm, mm, inch and cmu.
    """
    if not (np.isfinite(body_size) and body_size > 0):
        return "m"
    best = min(
        ("m", "cm", "mm", "inch", "cmu"),
        key=lambda u: abs(math.log(body_size * UNIT_SCALE[u] / TYPICAL_HEIGHT_M)),
    )
    return best


def resolve_units(
    stated: str | None, cfg: IngestConfig, body_size: float | None = None
) -> tuple[str, float, str | None]:
    """Pick the unit: a config override, else what the file states, else inferred from body size.

    Returns ``(label for Source.units, metres per unit, warning or None)``.
    """
    if cfg.units != "auto":
        return f"{cfg.units} (config)", UNIT_SCALE[cfg.units], None
    if stated is not None:
        return stated, UNIT_SCALE[stated], None
    if body_size is not None:
        u = infer_unit(body_size)
        return f"{u} (inferred)", UNIT_SCALE[u], None
    return "mm (assumed)", UNIT_SCALE["mm"], "the file states no units; assumed mm"


def up_axis_matrix(up: str) -> np.ndarray:
    """``(3, 3)`` rotation that takes coordinates with ``up`` as the up axis to Z up (right-handed)."""
    if up == "z":
        return np.eye(3)
    if up == "y":  # +90 deg about X: (x, y, z) -> (x, -z, y)
        return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    if up == "x":  # -90 deg about Y: (x, y, z) -> (-z, y, x)
        return np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    raise ValueError(f"unknown up axis {up!r}")


def resolve_up(file_up: str, cfg: IngestConfig) -> str:
    """The config's up axis if it overrides, else the file's."""
    return file_up if cfg.up_axis == "auto" else cfg.up_axis


def to_canonical(raw: np.ndarray, scale: float, up: str) -> np.ndarray:
    """``(..., 3)`` file coordinates -> metres, Z up; non-finite values (gaps) become NaN."""
    raw = np.asarray(raw, dtype=np.float64)
    # In place on one copy: a long take's points are the largest array a reader holds.
    out = np.where(np.isfinite(raw), raw, np.nan)
    # A NaN in one coordinate must not leak into the others through the matrix product's zeros.
    gap = np.isnan(out).any(axis=-1)
    out[gap] = 0.0
    out *= scale
    out = out @ up_axis_matrix(up).T
    out[gap] = np.nan
    return out


def estimate_rate(time_s: np.ndarray) -> float | None:
    """Frame rate from a time column: 1 / median step; None if it cannot be told."""
    t = np.asarray(time_s, dtype=np.float64)
    if t.size < 2:
        return None
    dt = np.diff(t)
    dt = dt[np.isfinite(dt) & (dt > 0)]
    if dt.size == 0:
        return None
    return float(1.0 / np.median(dt))


def resolve_rate(path: Path, file_rate: float | None, cfg: IngestConfig, warnings: list[str]) -> float:
    """The config's rate if set, else the file's; a missing or absurd rate is the file's error."""
    if cfg.rate_hz is not None:
        if not cfg.rate_hz > 0:
            raise CaptureFormatError(path, f"configured rate_hz {cfg.rate_hz} is not positive")
        if file_rate is not None and abs(file_rate - cfg.rate_hz) > 1e-9 * cfg.rate_hz:
            warnings.append(f"frame rate {file_rate:g} Hz in the file replaced by {cfg.rate_hz:g} Hz (config)")
        return float(cfg.rate_hz)
    if file_rate is None or not np.isfinite(file_rate) or file_rate <= 0:
        raise CaptureFormatError(
            path, f"no usable frame rate in the file ({file_rate!r}); set ingest.rate_hz"
        )
    return check_rate(path, float(file_rate))


def make_capture(
    path: Path,
    *,
    fmt: str,
    names: Sequence[str],
    points: np.ndarray,
    valid: np.ndarray | None,
    rate_hz: float,
    units: str,
    scale_to_m: float,
    up_axis: str,
    frames_in_file: int,
    reader: str,
    time_s: np.ndarray | None = None,
    extra: Mapping[str, Any] | None = None,
    warnings: Sequence[str] = (),
    skeleton: Skeleton | None = None,
    sha256: str | None = None,
) -> Capture:
    """Assemble the canonical Capture from what a reader found.

    Args:
        points: ``(T, P, 3)`` metres, Z up (already converted with :func:`to_canonical`).
        valid: ``(T, P)`` bool or None (None: valid wherever finite).
        time_s: ``(T,)`` seconds; None means ``arange(T) / rate_hz``. It is shifted to start at 0.
        names: ``P`` labels as the file gives them; blank and duplicate ones are renamed and
            reported in the warnings.
    """
    warn = list(warnings)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 3 or pts.shape[2] != 3 or pts.shape[1] != len(names):
        raise CaptureFormatError(path, f"internal shape mismatch {pts.shape} for {len(names)} points")
    n_frames = pts.shape[0]
    if n_frames == 0:
        raise CaptureFormatError(path, "the file holds no frames")
    if len(names) == 0:
        raise CaptureFormatError(path, "the file holds no 3-D points")
    uniq, notes = unique_names(names)
    if notes:
        if len(notes) > 5:
            warn.append(f"{len(notes)} blank or duplicate labels renamed: " + "; ".join(notes[:5]) + "; ...")
        else:
            warn.extend(notes)
    ok = np.isfinite(pts).all(axis=2)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    if time_s is None:
        t = np.arange(n_frames, dtype=np.float64) / rate_hz
    else:
        t = np.asarray(time_s, dtype=np.float64)
        if t.shape != (n_frames,) or not np.all(np.isfinite(t)):
            raise CaptureFormatError(path, "the time column is missing values")
        if np.any(np.diff(t) <= 0):
            raise CaptureFormatError(path, "time does not increase from frame to frame")
        t = t - t[0]
    if not ok.any():
        warn.append("every sample is a gap (no valid point in any frame)")
    src = Source(
        format=fmt,
        file=path.name,
        sha256=sha256 if sha256 is not None else file_sha256(path),
        units=units,
        scale_to_m=float(scale_to_m),
        up_axis=up_axis,
        frames_in_file=int(frames_in_file),
        reader=reader,
        extra=dict(extra or {}),
    )
    return Capture(
        name=path.stem,
        point_names=uniq,
        points=pts,
        valid=ok,
        time=t,
        rate_hz=rate_hz,
        source=src,
        skeleton=skeleton,
        warnings=tuple(warn),
    )


def marker_capture(
    path: Path,
    *,
    fmt: str,
    names: Sequence[str],
    raw: np.ndarray,
    scale: float,
    units: str,
    up: str,
    rate_hz: float,
    frames_in_file: int,
    reader: str,
    time_s: np.ndarray | None,
    extra: Mapping[str, Any],
    warnings: Sequence[str],
    valid: np.ndarray | None = None,
) -> Capture:
    """:func:`make_capture` for marker tables: ``raw`` is ``(T, P, 3)`` in file units and axes, NaN in gaps;
    ``valid`` ``(T, P)`` bool marks further gaps (None: valid wherever finite)."""
    return make_capture(
        path,
        fmt=fmt,
        names=names,
        points=to_canonical(raw, scale, up),
        valid=valid,
        rate_hz=rate_hz,
        units=units,
        scale_to_m=scale,
        up_axis=up,
        frames_in_file=frames_in_file,
        reader=reader,
        time_s=time_s,
        extra=extra,
        warnings=warnings,
    )


def read_text(path: Path, max_bytes: int = 1 << 30) -> str:
    """A text capture's contents, with a clean error for binary or undecodable files."""
    size = path.stat().st_size
    if size > max_bytes:
        raise CaptureFormatError(path, f"file is {size} bytes, over the {max_bytes}-byte limit for text formats")
    data = path.read_bytes()
    if b"\x00" in data[:65536]:
        raise CaptureFormatError(path, "binary data in a text format (NUL bytes)")
    for enc in ("utf-8-sig", "latin-1"):
        try:
            return data.decode(enc)
        except UnicodeDecodeError:
            continue
    raise CaptureFormatError(path, "not a text file")  # pragma: no cover - latin-1 decodes anything


# -- up axis from the body, table parsing and time columns (text formats) -----------------------------

#: Fewest points that make a body whose size can tell the unit.
MIN_POINTS_FOR_BODY = 8

# Landmark names (lower case, subject prefix removed) above / below the trunk's middle; used only to
# tell which axis is up. Kept to names that are unambiguous across Vicon PiG, OpenSim and BVH rigs.
_UPPER = re.compile(r"head|^[lr][fb]hd$|temple|^c7$|ster|^strn$|clav|acro|shoulder|^[lr]sho$|neck")
_LOWER = re.compile(r"ankle|^[lr]ank$|heel|^[lr]hee$|toe|^[lr]mt5$|\.mt5$|foot|asis|^[lr]asi$|psis|^[lr]psi$|sacr|knee|^[lr]kne$")

#: Smallest |cos| between the lower->upper landmark vector and an axis for that axis to count as up.
_UP_COS_MIN = 0.8




def landmark_key(name: str) -> str:
    """A point name as the landmark patterns see it: lower case, without a ``Subject:`` prefix."""
    return str(name).rsplit(":", 1)[-1].strip().lower()


def detect_up_axis(names: Sequence[str], raw: np.ndarray) -> tuple[str | None, str]:
    """The file's up axis told by its landmarks, or None where they cannot tell it robustly.

    Args:
        names: ``P`` point names.
        raw: ``(T, P, 3)`` file coordinates (any unit, file axes), NaN in gaps.

    Returns ``(axis or None, one-line reason)``: ``"x" | "y" | "z"``, or ``"-x" | "-y" | "-z"`` for a
    body that points down an axis (which the canonical conversion cannot take: callers report it).
    """
    keys = [landmark_key(n) for n in names]
    up = [i for i, k in enumerate(keys) if _UPPER.search(k) and not _LOWER.search(k)]
    lo = [i for i, k in enumerate(keys) if _LOWER.search(k) and not _UPPER.search(k)]
    if not up or not lo:
        return None, "no head/shoulder and pelvis/foot landmarks to tell the up axis"
    pts = np.asarray(raw, dtype=np.float64)

    def mean_of(idx: list[int]) -> np.ndarray:
        sub = pts[:, idx, :]
        ok = np.isfinite(sub).all(axis=2)
        n = ok.sum(axis=1)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            tot = np.where(ok[..., None], sub, 0.0).sum(axis=1)
            return np.where(n[:, None] > 0, tot / np.maximum(n, 1)[:, None], np.nan)

    with np.errstate(over="ignore", invalid="ignore"):
        d = mean_of(up) - mean_of(lo)
    d = d[np.isfinite(d).all(axis=1)]
    if d.shape[0] == 0:
        return None, "the landmarks are never seen together"
    med = np.median(d, axis=0)
    with np.errstate(over="ignore"):
        norm = float(np.linalg.norm(med))
    if not math.isfinite(norm):
        return None, "the landmarks are too far apart to be a body"
    if not norm > 0:
        return None, "the landmarks coincide"
    ax = int(np.argmax(np.abs(med)))
    cos = float(abs(med[ax]) / norm)
    axis = "xyz"[ax]
    sample = f"{names[up[0]]} above {names[lo[0]]}"
    if cos < _UP_COS_MIN:
        return None, f"the landmarks do not line up with one axis ({sample} is {math.degrees(math.acos(cos)):.0f} deg off {axis})"
    if med[ax] < 0:
        return f"-{axis}", f"{sample} along -{axis}"
    return axis, f"{sample} along +{axis}"


def choose_up(
    names: Sequence[str], raw: np.ndarray, cfg: IngestConfig, default: str, warnings: list[str], label: str
) -> tuple[str, str]:
    """The up axis to convert from: the config's, else the landmarks', else ``default``.

    Returns ``(axis, rule)`` where ``rule`` says which decided (for ``Source.extra``); a landmark
    verdict that departs from ``default`` is reported in ``warnings``.
    """
    if cfg.up_axis != "auto":
        return resolve_up(default, cfg), "config"
    axis, why = detect_up_axis(names, raw)
    if axis is None:
        return default, f"{label} ({why})"
    if axis.startswith("-"):
        warnings.append(
            f"the landmarks say {axis} is up ({why}), which is not supported; kept the {label} +{default}"
            " (set ingest.up_axis if that is wrong)"
        )
        return default, f"{label} (landmarks point down {axis})"
    if axis != default:
        warnings.append(f"up axis +{axis} told by the landmarks ({why}), not the {label} +{default}")
    return axis, f"landmarks ({why})"


#: Padding allowance: a table may hold this many times the cells the rows hold, plus PAD_CELLS.
PAD_FACTOR = 4
PAD_CELLS = 1 << 22


def check_table_size(path: Path, rows: Sequence[Sequence[str]], width: int) -> None:
    """Refuse a table whose padding would dwarf its content.

    Rows shorter than ``width`` are padded with gaps; a names line (or one row) declaring 100 000
    columns over 100 000 two-cell rows would otherwise take gigabytes from a file of a few hundred KiB.
    """
    present = sum(min(len(r), width) for r in rows)
    if len(rows) * width > PAD_FACTOR * present + PAD_CELLS:
        raise CaptureFormatError(
            path, f"{len(rows)} rows of {width} columns, but the rows hold only {present} cells: header and data do not fit"
        )


def parse_numeric(rows: Sequence[Sequence[str]], width: int, path: Path, line_nos: Sequence[int]) -> np.ndarray:
    """Text cells -> ``(N, width)`` float64; blank cells and missing trailing cells are NaN.

    A cell that is not a number is the file's error (reported with its line number); so is a table
    far wider than its rows (see :func:`check_table_size`).
    """
    check_table_size(path, rows, width)
    padded = []
    for cells in rows:
        r = [c if c.strip() else "nan" for c in cells[:width]]
        if len(r) < width:
            r.extend(["nan"] * (width - len(r)))
        padded.append(r)
    if not padded:
        return np.empty((0, width), dtype=np.float64)
    try:
        return np.array(padded, dtype=np.float64)
    except (ValueError, OverflowError):
        pass
    for cells, n in zip(padded, line_nos, strict=True):  # find the culprit for the message
        for j, c in enumerate(cells):
            try:
                float(c)
            except ValueError:
                raise CaptureFormatError(path, f"line {n}, column {j + 1}: {c.strip()[:40]!r} is not a number") from None
    raise CaptureFormatError(path, "unparseable numbers in the data")  # pragma: no cover


def is_number(cell: str) -> bool:
    """Whether a text cell parses as a float."""
    try:
        float(cell)
    except ValueError:
        return False
    return True


def marker_table(
    path: Path, text: str, lines: Sequence[str], start: int, split: Callable[[str], list[str]],
    names: Sequence[str], first: int, label: str, names_from: str, warnings: list[str],
) -> tuple[list[str], np.ndarray]:
    """A marker table's data rows from line index ``start``: ``(names, (N, first + 3 * markers) float64)``.

    ``first`` leading columns (frame, time), then x y z per marker. Blank lines are skipped; a file cut
    mid-line (no final newline, its last row shorter than the one before or than ``names`` implies)
    loses that row with a warning. The marker count is what the widest row holds (never a header's
    count): columns past ``names`` are unnamed markers (a warning naming ``names_from``). ``label``
    names the format in the errors.
    """
    rows: list[list[str]] = []
    raw_counts: list[int] = []
    line_nos: list[int] = []
    for i in range(start, len(lines)):
        line = lines[i]
        if not line.strip(" \t,\r"):
            continue
        cells = split(line)
        raw_counts.append(len(cells))
        while cells and not cells[-1].strip():
            cells.pop()
        rows.append(cells)
        line_nos.append(i + 1)
    ref = raw_counts[-2] if len(rows) >= 2 else first + 3 * len(names)
    if rows and not text.endswith(("\n", "\r")) and raw_counts[-1] < ref:
        warnings.append(f"last line ({line_nos[-1]}) is incomplete (file truncated?); dropped")
        rows.pop()
        line_nos.pop()
    if not rows:
        raise CaptureFormatError(path, f"no data rows after the {label} header")
    widest = max(len(r) for r in rows)
    n_data = max(0, -(-(widest - first) // 3))
    n_markers = max(len(names), n_data)
    if n_data > len(names):
        warnings.append(f"data rows hold {n_data} markers but {names_from} lists {len(names)}; extra ones unnamed")
    out = list(names) + [""] * (n_markers - len(names))
    if n_markers == 0:
        raise CaptureFormatError(path, f"the {label} file names no markers and its rows hold no coordinates")
    return out, parse_numeric(rows, first + 3 * n_markers, path, line_nos)


def grid_time(t: np.ndarray, rate_hz: float) -> tuple[np.ndarray | None, str]:
    """``(T,)`` seconds snapped to the ``1 / rate_hz`` grid from ``t[0]``, or None if ``t`` is off it.

    The column is on the grid when it is finite, each value is within a quarter frame of a grid
    point, and the frame numbers so found increase. Returns ``(k / rate_hz or None, reason)``.
    """
    t = np.asarray(t, dtype=np.float64)
    if not np.all(np.isfinite(t)):
        return None, "the time column has blank or non-finite values"
    with np.errstate(over="ignore", invalid="ignore"):
        rel = (t - t[0]) * rate_hz
    if not np.all(np.isfinite(rel)):
        return None, "the time column's span overflows at this rate"
    k = np.rint(rel)
    if t.size > 1 and np.any(np.diff(k) <= 0):
        return None, "the time column does not increase by whole frames"
    if np.any(np.abs(rel - k) > 0.25):
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            est = estimate_rate(t)
        at = f" (its steps suggest {est:.4g} Hz)" if est else ""
        return None, f"the time column is off the {rate_hz:g} Hz frame grid{at}"
    return k / rate_hz, "on the grid"


def rate_from_time(t: np.ndarray) -> float | None:
    """Frame rate from a time column: the median step, refined over the whole span where the column
    sits on that grid (so a column rounded to 5 decimals at 24 Hz gives 24.000, not 23.998)."""
    t = np.asarray(t, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # absurd times give None
        r0 = estimate_rate(t[np.isfinite(t)])
    if r0 is None or not math.isfinite(r0):
        return None
    snapped, _ = grid_time(t, r0)
    if snapped is None or snapped[-1] <= 0:
        return r0
    k_last = round(float(snapped[-1]) * r0)
    with np.errstate(over="ignore"):
        rate = float(k_last / (t[-1] - t[0]))
    return rate if math.isfinite(rate) else r0


def body_size(raw: np.ndarray) -> float | None:
    """Median over frames of the largest per-axis extent of the frame's valid points (file units).

    ``raw`` is ``(T, P, 3)``; frames with fewer than two valid points are left out; None if none is left.
    """
    v = np.isfinite(raw).all(axis=2)
    keep = v.sum(axis=1) >= 2
    if not keep.any():
        return None
    sub, vk = raw[keep], v[keep][..., None]
    hi = np.where(vk, sub, -np.inf).max(axis=1)
    lo = np.where(vk, sub, np.inf).min(axis=1)
    with np.errstate(over="ignore"):  # absurd coordinates (1e308) give inf, which infer_unit handles
        return float(np.median((hi - lo).max(axis=1)))


#: Frame rates outside this range (Hz) are taken as a corrupt header rather than a capture.
RATE_RANGE_HZ = (1e-3, 1e6)


def check_rate(path: Path, rate: float) -> float:
    """``rate`` if plausible for a capture, else the file's (or config's) error."""
    lo, hi = RATE_RANGE_HZ
    if not lo <= rate <= hi:
        raise CaptureFormatError(path, f"frame rate {rate:g} Hz is implausible (expected {lo:g} to {hi:g} Hz)")
    return rate


def finite_or_nan(raw: np.ndarray) -> np.ndarray:
    """``raw`` with every non-finite value (inf from '1e999' or 'inf' cells) as NaN: a gap."""
    return np.where(np.isfinite(raw), raw, np.nan)
