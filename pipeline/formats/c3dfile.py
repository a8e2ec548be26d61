"""C3D reader: the header and parameter section are checked here, the parsing runs in an isolated process."""

from __future__ import annotations

import json
import math
import os
import re
import signal
import struct
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.canonical import Capture
from pipeline.config import IngestConfig
from pipeline.errors import CaptureFormatError, ConfigError
from pipeline.formats import _c3d_worker as worker
from pipeline.formats._common import (
    make_capture,
    parse_unit,
    resolve_rate,
    resolve_units,
    resolve_up,
    to_canonical,
)
from pipeline.provenance import file_sha256

BLOCK = 512
"""C3D files are made of 512-byte blocks; pointers in the header count blocks from 1."""

PROCESSORS = {84: "intel", 85: "dec", 86: "mips"}
"""Processor-type byte (4th byte of the parameter section) -> number format of the file."""

ROTATION_BYTES = 64
"""Lower bound of the bytes one 4x4 rotation sample takes (16 floats; ezc3d also stores a reliability)."""

_WANTED = frozenset(
    {
        ("POINT", "USED"), ("POINT", "FRAMES"), ("POINT", "DATA_START"), ("POINT", "SCALE"), ("POINT", "RATE"),
        ("ANALOG", "USED"), ("ANALOG", "RATE"),
        ("ROTATION", "USED"), ("ROTATION", "RATIO"), ("ROTATION", "DATA_START"),
        ("POINT", "LONG_FRAMES"), ("TRIAL", "ACTUAL_START_FIELD"), ("TRIAL", "ACTUAL_END_FIELD"),
    }
)
"""Parameters the pre-flight check reads: the ones that size what a parser allocates."""
_WANTED_NAMES = frozenset(n for _, n in _WANTED)

_MAX_RECORDS = 1 << 16

MAX_MISSING_BYTES = 64 << 20
"""A file may hold fewer frames than it declares (a cut copy; writers that never fix up the count:
ezc3d_Optotrak.c3d declares 1149 frames and holds 29), and is then read to its last complete frame.
A declaration that exceeds the file by more than this many bytes is refused before any parser runs."""


# -- pre-flight: header and parameter section ----------------------------------------------------------
@dataclass(frozen=True)
class Layout:
    """What the file declares about itself, read with ``struct`` and checked against its size.

    Counts are those a parser sizes its reads by: parameters where the parsers let them override
    the header (POINT:USED, ANALOG:USED, the frame-count parameters), the header otherwise.

    Attributes:
        processor: ``"intel" | "dec" | "mips"`` (byte order and float format of the file).
        first_frame: the header's first frame number (1-based, as stored).
        frames: declared frame count (the largest of the header's and the parameters' counts).
        frames_held: complete frames the data section can hold (``frames`` where it holds them all).
        points: declared 3-D points per frame.
        analog_channels: declared analog channels (ignored by this reader, reported only).
        header_rate: the header's frame rate in Hz (0 where it is not set).
        is_float: the header's scale factor is negative, i.e. the data are 4-byte floats.
        params: the parameters of ``_WANTED`` that the file has, ``"GROUP:NAME" -> values``.
        param_issue: why the walk through the parameter section stopped early, or None.
        has_rotations: the file has a ROTATION group (segment poses, e.g. Theia3D).
        patches: ``(file offset, bytes)`` to apply to a private copy before parsing: a float
            ANALOG:RATE that would make the parsers misplace every frame (see read_layout).
        notes: warnings about the layout, for the capture.
        analog_words: analog samples stored per frame, as the file size confirms; None if unknown.
            A parser that skips a different number between frames misplaces every later frame.
    """

    processor: str
    first_frame: int
    frames: int
    frames_held: int
    points: int
    analog_channels: int
    header_rate: float
    is_float: bool
    params: dict[str, list[Any]] = field(default_factory=dict)
    param_issue: str | None = None
    has_rotations: bool = False
    patches: tuple[tuple[int, bytes], ...] = ()
    notes: tuple[str, ...] = ()
    analog_words: int | None = None


def _f32(buf: bytes, off: int, processor: str) -> float:
    """One 4-byte float at ``off`` in the file's own format."""
    raw = buf[off : off + 4]
    if processor == "mips":
        return struct.unpack(">f", raw)[0]
    if processor == "dec":
        # DEC F-float: swap the 16-bit words to get IEEE layout; DEC's exponent bias and hidden
        # bit put the value 4 times too high.
        return struct.unpack("<f", bytes((raw[2], raw[3], raw[0], raw[1])))[0] / 4.0
    return struct.unpack("<f", raw)[0]


def _printable(raw: bytes, limit: int = 32) -> str:
    """A record name as text for messages: upper case ASCII, '?' for anything else, at most ``limit``."""
    text = "".join(chr(b) if 32 <= b < 127 else "?" for b in raw).strip().upper()
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _decode(typ: int, raw: bytes, processor: str) -> list[Any]:
    """A parameter's values: ``typ`` -1 char, 1 byte, 2 int16, 4 float."""
    if typ == -1:
        return [raw.decode("latin-1")]
    if typ == 1:
        return list(raw)
    if typ == 2:
        fmt = ">" if processor == "mips" else "<"
        return list(struct.unpack(f"{fmt}{len(raw) // 2}h", raw))
    return [_f32(raw, i, processor) for i in range(0, len(raw) - 3, 4)]


def _scan_parameters(
    buf: bytes, declared_end: int, processor: str
) -> tuple[dict[str, list[Any]], dict[str, tuple[int, int]], str | None]:
    """Walk the parameter records of a section ``buf`` (from its 4-byte header on).

    Records start before ``declared_end`` (the section's declared size, or the data start where
    a writer under-declared the section) and must end inside ``buf``. Every offset is checked,
    so a corrupt section ends the walk (the reason is returned) instead of sending it anywhere.
    Only ``_WANTED`` values are decoded. Returns ``(values, where, issue)``: ``where`` maps a key
    to ``(offset of its value in buf, type)``.
    """
    big = processor == "mips"
    end = len(buf)
    groups: dict[int, str] = {}
    raw_params: list[tuple[int, str, list[Any], int, int]] = []
    issue: str | None = None
    pos = 4
    for _ in range(_MAX_RECORDS):
        if pos + 2 > min(end, declared_end):
            break
        n_chars, gid = struct.unpack_from("bb", buf, pos)
        if n_chars == 0 or gid == 0:
            break  # the end-of-section marker
        name_end = pos + 2 + abs(n_chars)
        if name_end + 2 > end:
            issue = f"a record at byte {pos} of the parameter section runs past its end"
            break
        name = _printable(buf[pos + 2 : name_end])
        (offset,) = struct.unpack_from(">h" if big else "<h", buf, name_end)
        body = name_end + 2
        last = offset == 0
        nxt = end if last else name_end + offset
        if not last and not (body <= nxt <= end):
            issue = f"record {name!r} at byte {pos} of the parameter section has an impossible offset {offset}"
            nxt, last = min(end, max(body, nxt)), True
        if gid < 0:
            groups.setdefault(-gid, name)
        elif body + 2 <= nxt:
            typ, n_dims = struct.unpack_from("bB", buf, body)
            dims = buf[body + 2 : body + 2 + n_dims]
            data_at = body + 2 + n_dims
            count = math.prod(dims) if n_dims else 1
            size = abs(typ) * count if typ in (-1, 1, 2, 4) else -1
            if size < 0 or data_at + size > nxt:
                issue = issue or f"parameter {name!r} at byte {pos} of the parameter section overruns its record"
            elif name in _WANTED_NAMES:
                values = _decode(typ, buf[data_at : data_at + size], processor)
                raw_params.append((gid, name, values, data_at, typ))
        if last:
            break
        pos = nxt
    params: dict[str, list[Any]] = {}
    where: dict[str, tuple[int, int]] = {}
    for gid, name, values, at, typ in raw_params:
        group = groups.get(gid)
        if group is not None and (group, name) in _WANTED and f"{group}:{name}" not in params:
            params[f"{group}:{name}"] = values
            where[f"{group}:{name}"] = (at, typ)
    return params, where, issue



def _count(params: dict[str, list[Any]], key: str) -> int | None:
    """An unsigned count parameter (int16 counts above 32767 are stored as negatives); -1 if absurd."""
    values = params.get(key)
    if not values or not isinstance(values[0], (int, float)):
        return None
    v = values[0]
    if isinstance(v, float):
        return int(v) if math.isfinite(v) and 0 <= v < 2**40 else -1
    return v & 0xFFFF


def _number(params: dict[str, list[Any]], key: str) -> float | None:
    values = params.get(key)
    if not values or not isinstance(values[0], (int, float)) or not math.isfinite(values[0]):
        return None
    return float(values[0])


def _field32(params: dict[str, list[Any]], key: str) -> int | None:
    """A TRIAL:ACTUAL_*_FIELD frame number: two unsigned 16-bit words, low word first."""
    values = params.get(key)
    if not values or len(values) < 2 or not all(isinstance(v, int) for v in values[:2]):
        return None
    return (values[0] & 0xFFFF) + ((values[1] & 0xFFFF) << 16)


def _declared_frames(path: Path, params: dict[str, list[Any]], first: int, last: int) -> int:
    """The largest frame count any reader takes from the file (the header's 16-bit frame numbers,
    POINT:FRAMES for ezc3d, POINT:LONG_FRAMES and TRIAL:ACTUAL_END_FIELD for py-c3d)."""
    counts = []
    for key in ("POINT:FRAMES", "POINT:LONG_FRAMES"):
        n = _count(params, key)
        if n is not None and n < 0:
            raise CaptureFormatError(path, f"{key} holds an impossible value {params[key][0]!r}")
        if n:
            counts.append(n)
    end = _field32(params, "TRIAL:ACTUAL_END_FIELD")
    start = _field32(params, "TRIAL:ACTUAL_START_FIELD") or first
    if end is not None and end >= start:
        counts.append(end - start + 1)
    if last >= first:
        counts.append(last - first + 1)
    elif not counts:
        raise CaptureFormatError(path, f"the header's last frame {last} precedes its first frame {first}")
    return max(counts)


def read_layout(path: Path, size: int) -> Layout:
    """Check the header and parameter section of ``path`` (``size`` bytes) before any parser sees it.

    Rejects, with a CaptureFormatError, a file whose pointers leave the file, that holds not one
    complete frame of what it declares, or whose declared frames x (points + analog samples)
    exceed its size by more than MAX_MISSING_BYTES, so that no absurd declared size reaches a parser.
    """
    if size < BLOCK:
        raise CaptureFormatError(path, f"too short for a C3D file ({size} bytes; the header alone is {BLOCK})")
    with open(path, "rb") as fh:
        header = fh.read(BLOCK)
        param_block, key = header[0], header[1]
        if key != 0x50:
            raise CaptureFormatError(path, f"not a C3D file (header byte 2 is 0x{key:02x}, not 0x50)")
        if param_block < 2 or (param_block - 1) * BLOCK + 4 > size:
            raise CaptureFormatError(
                path, f"the header points to a parameter section at block {param_block}, outside the file"
            )
        param_at = (param_block - 1) * BLOCK
        fh.seek(param_at)
        section_head = fh.read(4)
        n_blocks, proc_byte = section_head[2], section_head[3]
        processor = PROCESSORS.get(proc_byte)
        if processor is None:
            raise CaptureFormatError(
                path, f"unknown processor type {proc_byte} (84 Intel, 85 DEC or 86 SGI/MIPS expected)"
            )
        if param_at + n_blocks * BLOCK > size:
            raise CaptureFormatError(
                path,
                f"the parameter section ({n_blocks} blocks from block {param_block}) runs past the end "
                f"of the file ({size} bytes): truncated",
            )
        fmt = ">" if processor == "mips" else "<"
        h_points, h_analog, first, last = struct.unpack_from(f"{fmt}4H", header, 2)
        h_data_block, h_analog_per_frame = struct.unpack_from(f"{fmt}2H", header, 16)
        # Some writers under-declare the section (Phoenix, Peak): let records run on up to the data.
        declared_end = n_blocks * BLOCK
        section_end = max(declared_end, (h_data_block - 1) * BLOCK - param_at, 0)
        section_end = min(section_end, size - param_at, 255 * BLOCK)
        fh.seek(param_at)
        section = fh.read(section_end)
    scale = _f32(header, 12, processor)
    rate = _f32(header, 20, processor)
    if n_blocks:
        params, where, issue = _scan_parameters(section, max(declared_end, len(section)), processor)
    else:
        params, where, issue = {}, {}, None

    points = _count(params, "POINT:USED")
    points = h_points if points is None else points
    frames = _declared_frames(path, params, first, last)
    channels = _count(params, "ANALOG:USED")
    analog_rate, point_rate = _number(params, "ANALOG:RATE"), _number(params, "POINT:RATE")
    if channels is None or channels < 0:
        analog_words = h_analog
        channels = h_analog // h_analog_per_frame if h_analog_per_frame else 0
    elif analog_rate is not None and point_rate is not None and int(point_rate) != 0:
        # What ezc3d and py-c3d read per frame: ANALOG:USED x int(ANALOG:RATE / POINT:RATE).
        per_frame = analog_rate / point_rate
        analog_words = channels * (int(per_frame) if 0 <= per_frame < 2**32 else 2**32)
    else:
        analog_words = channels * h_analog_per_frame
    # A reader takes the data as floats only where the scale is negative; the smaller word size
    # where header and parameter disagree keeps the size check a true lower bound.
    param_scale = _number(params, "POINT:SCALE")
    is_float = scale < 0
    word = 4 if is_float and (param_scale is None or param_scale < 0) else 2

    starts = [b for b in (h_data_block, _count(params, "POINT:DATA_START")) if b is not None and b >= 2]
    data_at = (min(starts) - 1) * BLOCK if starts else 0
    patches: list[tuple[int, bytes]] = []
    notes: list[str] = []
    # Header and parameters may disagree on the analog samples per frame, and so on where each
    # frame's points start: the layout whose data end in the file's last block is the true one.
    # A parser whose own layout differs would return every frame after the first garbled.
    true_word = 4 if is_float else 2

    def fits(words: int) -> bool:
        return bool(starts) and 0 <= size - data_at - frames * (points * 4 + words) * true_word < BLOCK

    expected_words: int | None = h_analog
    if analog_words != h_analog:
        expected_words = analog_words if fits(analog_words) else (h_analog if fits(h_analog) else None)
        if expected_words == h_analog:
            patch = _analog_rate_patch(params, where, param_at, processor, h_analog, channels, point_rate)
            if patch is not None:
                patches.append(patch)
                per_frame = h_analog // max(channels, 1)
                notes.append(
                    f"ANALOG:RATE / POINT:RATE ({analog_rate:g} / {point_rate:g} Hz) gives "
                    f"{analog_words // max(channels, 1)} analog samples per frame, the header and the file size "
                    f"{per_frame}: read as if ANALOG:RATE were {per_frame * (point_rate or 0):g} Hz"
                )
        analog_words = min(analog_words, h_analog) if expected_words is None else expected_words
    bytes_per_frame = points * 4 * word + analog_words * word

    frames_held = frames
    if bytes_per_frame and frames:
        if not starts:
            raise CaptureFormatError(path, "neither the header nor POINT:DATA_START gives a valid data block")
        frames_held = min(frames, max(size - data_at, 0) // bytes_per_frame)
        if frames_held < frames:
            what = f"{frames} frames x {points} points"
            if analog_words:
                what += f" (+ {analog_words} analog samples per frame)"
            missing = (frames - frames_held) * bytes_per_frame
            if frames_held == 0 or missing > MAX_MISSING_BYTES:
                raise CaptureFormatError(
                    path,
                    f"the file declares {what}, {frames * bytes_per_frame} bytes of data from block "
                    f"{min(starts)}, but it is only {size} bytes: truncated or a corrupt header",
                )
    has_rotations = "ROTATION:USED" in params
    if has_rotations:
        used = _count(params, "ROTATION:USED") or 0
        ratio = _count(params, "ROTATION:RATIO") or 1
        start = _count(params, "ROTATION:DATA_START") or 0
        rot_at = (start - 1) * BLOCK if start >= 2 else (min(starts, default=2) - 1) * BLOCK
        need = frames * ratio * used * ROTATION_BYTES
        if used < 0 or ratio < 0 or need - max(size - rot_at, 0) > MAX_MISSING_BYTES:
            raise CaptureFormatError(
                path, f"the file declares {frames} frames x {used} rotations, far more than it holds ({size} bytes)"
            )
    return Layout(
        processor=processor,
        first_frame=int(first),
        frames=int(frames),
        frames_held=int(frames_held),
        points=int(points),
        analog_channels=int(channels),
        header_rate=float(rate) if math.isfinite(rate) else 0.0,
        is_float=is_float,
        params=params,
        param_issue=issue,
        has_rotations=has_rotations,
        patches=tuple(patches),
        notes=tuple(notes),
        analog_words=expected_words,
    )


def _analog_rate_patch(
    params: dict[str, list[Any]],
    where: dict[str, tuple[int, int]],
    param_at: int,
    processor: str,
    header_words: int,
    channels: int,
    point_rate: float | None,
) -> tuple[int, bytes] | None:
    """``(file offset, bytes)`` that set a float ANALOG:RATE to the header's samples per frame x POINT:RATE."""
    if "ANALOG:RATE" not in where or not channels or header_words % channels or not point_rate:
        return None
    at, typ = where["ANALOG:RATE"]
    if typ != 4:
        return None
    value = header_words // channels * point_rate
    if processor == "mips":
        raw = struct.pack(">f", value)
    elif processor == "dec":
        ieee = struct.pack("<f", value * 4.0)
        raw = bytes((ieee[2], ieee[3], ieee[0], ieee[1]))
    else:
        raw = struct.pack("<f", value)
    return param_at + at, raw


# -- the isolated parse ----------------------------------------------------------------------------
@dataclass
class _Parsed:
    """What the worker returned: facts (JSON) and arrays ``xyz`` (T, P, 3) and ``residual`` (T, P)."""

    facts: dict[str, Any]
    xyz: np.ndarray
    residual: np.ndarray
    failures: list[tuple[str, str]]
    versions: dict[str, str]
    limit_error: str | None = None


def _stage_label(stage: str, versions: dict[str, str]) -> str:
    if stage == "py-c3d":
        return f"py-c3d {versions.get('py-c3d', '')}".strip()
    label = f"ezc3d {versions.get('ezc3d', '')}".strip()
    return label + " (ignore_bad_formatting)" if stage == "ezc3d-ibf" else label


def _signal_name(rc: int) -> str:
    try:
        return signal.Signals(-rc).name
    except ValueError:
        return f"signal {-rc}"


def _worker_env() -> dict[str, str]:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])  # the folder that holds the pipeline package
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    # One BLAS thread: the worker does no linear algebra, and every thread reserves address space
    # that counts against the RLIMIT_AS set in the worker.
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    return env


def _read_events(out: Path) -> list[dict[str, Any]]:
    events = []
    try:
        lines = (out / "events.jsonl").read_text(encoding="utf-8", errors="replace").splitlines()
    except FileNotFoundError:
        return []
    for line in lines:
        try:
            e = json.loads(line)
        except ValueError:
            continue  # a line cut short by a crash
        if isinstance(e, dict):
            events.append(e)
    return events


def _tail(text: bytes | str | None, n: int = 300) -> str:
    if not text:
        return ""
    if isinstance(text, bytes):
        text = text.decode("utf-8", errors="replace")
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return " ".join(lines[-1].split())[-n:] if lines else ""


def _run_worker(
    path: Path, out: Path, stages: list[str], layout: Layout, cfg: IngestConfig, env: dict[str, str]
) -> tuple[int | None, list[dict[str, Any]], bytes]:
    """One worker process on ``stages``: ``(exit code or None on timeout, its events, its stderr)``."""
    request = {
        "path": str(path.resolve()),
        "out": str(out),
        "stages": stages,
        "max_memory_mb": int(cfg.max_memory_mb),
        "expect": {"points": layout.points, "analog_words": layout.analog_words},
        "patches": [[offset, raw.hex()] for offset, raw in layout.patches],
    }
    # -P: the worker runs with its own folder off sys.path, so no module of ours can shadow a package.
    cmd = [sys.executable, "-P", "-m", "pipeline.formats._c3d_worker", json.dumps(request)]
    try:
        proc = subprocess.run(
            cmd, cwd=out, env=env, stdin=subprocess.DEVNULL, capture_output=True, timeout=float(cfg.c3d_timeout_s)
        )
    except subprocess.TimeoutExpired as exc:  # run() has killed the process
        return None, _read_events(out), exc.stderr or b""
    except OSError as exc:
        raise RuntimeError(f"cannot start the C3D parser process ({sys.executable}): {exc}") from exc
    return proc.returncode, _read_events(out), proc.stderr


def _parse_isolated(path: Path, layout: Layout, cfg: IngestConfig, size: int) -> _Parsed:
    """Run the worker: ezc3d strict, ezc3d ignore_bad_formatting, py-c3d, in one process.

    Only a crash (a signal) or a hang (past ``cfg.c3d_timeout_s``) costs another process, which
    goes on with the stages after the one that failed so, skipping the other ezc3d mode (it would
    fail the same way). Each process gets the full timeout.
    """
    stages = ["ezc3d", "ezc3d-ibf"] + (["py-c3d"] if cfg.c3d_fallback else [])
    failures: list[tuple[str, str]] = []
    versions: dict[str, str] = {}
    notes: dict[str, Any] = {}
    env = _worker_env()
    timed_out = False
    with tempfile.TemporaryDirectory(prefix="dsmc-c3d-") as tmp:
        for run in range(len(stages)):
            if not stages:
                break
            out = Path(tmp) / f"run{run}"
            out.mkdir()
            rc, events, stderr = _run_worker(path, out, stages, layout, cfg, env)
            for e in events:
                if e.get("event") == "ready":
                    versions.update({str(k): str(v) for k, v in (e.get("versions") or {}).items()})
                    notes["limit_mb"] = e.get("limit_mb")
                    if e.get("limit_error"):
                        notes["limit_error"] = str(e["limit_error"])
                elif e.get("event") == "import_error":
                    raise RuntimeError(f"the C3D parser process could not start: {e.get('error')}")
                elif e.get("event") == "limit_too_low":
                    raise ConfigError(
                        "ingest.max_memory_mb",
                        f"{cfg.max_memory_mb} MiB is below what the C3D parser process takes before it "
                        f"reads anything (about {e.get('vm_mb')} MiB of address space)",
                    )
                elif e.get("event") == "fail":
                    error = str(e.get("error"))
                    if e.get("memory"):
                        error = f"ran out of memory under a {notes.get('limit_mb')} MiB limit ({error})"
                    failures.append((str(e.get("stage")), error))
            ready = any(e.get("event") == "ready" for e in events)
            if rc is not None and not ready:
                how = f"died ({_signal_name(rc)})" if rc < 0 else f"exited {rc}"
                detail = _tail(stderr)
                raise RuntimeError(
                    f"the C3D parser process {how} before reading the file" + (f": {detail}" if detail else "")
                )
            if rc == worker.EXIT_OK and (out / "result.json").is_file():
                facts = json.loads((out / "result.json").read_text(encoding="utf-8"))
                with np.load(out / "result.npz", allow_pickle=False) as z:
                    xyz, residual = z["xyz"], z["residual"]
                return _Parsed(facts, xyz, residual, failures, versions, notes.get("limit_error"))
            if rc == worker.EXIT_NO_READER:
                break
            if rc is not None and rc >= 0:
                raise RuntimeError(f"the C3D parser process failed (exit {rc}): {_tail(stderr) or 'no message'}")
            # A crash or a hang: blame the stage that started last without finishing, go on after it.
            ended = {e.get("stage") for e in events if e.get("event") in ("fail", "done")}
            started = [e.get("stage") for e in events if e.get("event") == "start"]
            culprit = next((s for s in reversed(started) if s not in ended), None)
            if culprit is None or culprit not in stages:
                # Killed, or dead, before any parser ran: nothing to blame on the file's parse.
                how = "did not start parsing" if rc is None else f"died ({_signal_name(rc)})"
                raise CaptureFormatError(
                    path,
                    f"the C3D parser process {how} within {cfg.c3d_timeout_s:g} s (ingest.c3d_timeout_s)",
                )
            if rc is None:
                timed_out = True
                failures.append((culprit, f"did not finish within {cfg.c3d_timeout_s:g} s"))
            else:
                failures.append((culprit, f"crashed ({_signal_name(rc)})"))
            rest = stages[stages.index(culprit) + 1 :]
            if culprit.startswith("ezc3d"):
                rest = [s for s in rest if not s.startswith("ezc3d")]
            stages = rest
    message = _failure_message(failures, versions, cfg, layout, size, notes.get("limit_mb"))
    if timed_out:
        message += "; raise ingest.c3d_timeout_s if the file is just large"
    raise CaptureFormatError(path, message)


def _failure_message(
    failures: list[tuple[str, str]],
    versions: dict[str, str],
    cfg: IngestConfig,
    layout: Layout,
    size: int,
    limit_mb: int | None,
) -> str:
    """One line: what went wrong first (a crash, memory), then each reader's own words."""
    crash = next((e for _, e in failures if e.startswith("crashed")), None)
    memory = [e for _, e in failures if e.startswith("ran out of memory")]
    capped = limit_mb is not None and limit_mb < int(cfg.max_memory_mb)
    hang = next((e for _, e in failures if e.startswith("did not finish")), None)
    if crash is not None:
        lead = f"the C3D parser {crash} on this file, which is likely corrupt"
    elif hang is not None:
        lead = f"the C3D parser {hang}"
    elif memory and len(memory) == len(failures) and not capped:
        lead = f"parsing it needs more memory than ingest.max_memory_mb ({cfg.max_memory_mb} MiB) allows"
    else:
        lead = "no C3D reader could parse it"
    if memory and capped:
        # The worker's limit scales with the file (see _c3d_worker.PARSE_PER_FILE_BYTE): parsers
        # need a fraction of it, so hitting it points at a corrupt size field.
        lead += f"; a parser asked for over {limit_mb} MiB for a {size // 1024} KiB file, a sign of corruption"
    if layout.param_issue:
        lead += f"; the parameter section looks corrupt: {layout.param_issue}"
    details = "; ".join(f"{_stage_label(s, versions)}: {e}" for s, e in failures)
    msg = f"{lead} ({details})" if details else lead
    if not cfg.c3d_fallback:
        msg += "; the py-c3d fallback is off (ingest.c3d_fallback)"
    return msg


# -- building the capture ----------------------------------------------------------------------------
_AXES = "xyz"
_SCREEN = re.compile(r"^\s*([+-]?)\s*([XYZ])\s*$", re.I)
_SIDE = r"^P?(?:LEFT|RIGHT|[LR])?"
_HEAD = re.compile(_SIDE + r"(?:HEAD|FHD|BHD|HDF|HDB|THEA|FHEA|RHEA|LHEA|FOREHEAD|TOPOFHEAD|CV7|C7|TEMPLE|VERTEX)")
_PELVIS = re.compile(_SIDE + r"(?:ASIS|ASI|PSIS|PSI|IAS|IPS|SACR|VSAC|PELV)")
_FOOT = re.compile(_SIDE + r"(?:HEEL|HEE|TOE|ANK|FOOT|FOO|MT[125]|MET\d*$|FCC|FM[125]|CAL|MAL)")
_NOT_A_MARKER = re.compile(r"ANGLE|FORCE|MOMENT|POWER|REACTION")  # model outputs stored as POINTs


def _norm_label(name: str) -> str:
    return re.sub(r"[^A-Z0-9]", "", name.rsplit(":", 1)[-1].upper())


def _masked_mean(xyz: np.ndarray, valid: np.ndarray, idx: list[int]) -> np.ndarray:
    """``(T, 3)`` mean of the valid points ``idx`` per frame, NaN where none is valid."""
    v = valid[:, idx]
    s = np.where(v[..., None], xyz[:, idx], 0.0).sum(axis=1)
    n = v.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return s / n[:, None]


def anatomical_up(names: list[str], xyz_m: np.ndarray, valid: np.ndarray) -> tuple[int, float, str] | None:
    """The file axis that points from the feet up the body, from marker names; None if not clear.

    Args:
        names: ``P`` labels.
        xyz_m: ``(T, P, 3)`` metres in the file's axes.
        valid: ``(T, P)`` bool.

    Returns ``(axis index, signed distance in m, "head" | "pelvis")``: the median vector from the
    feet markers to the head markers (or, where no head marker has data, to the pelvis markers)
    must be at least 0.4 m long along one axis and twice as long as across it.
    """
    norm = [_norm_label(n) for n in names]
    markers = [not _NOT_A_MARKER.search(n) for n in norm]
    foot = [i for i, n in enumerate(norm) if markers[i] and _FOOT.match(n)]
    if not foot:
        return None
    feet = _masked_mean(xyz_m, valid, foot)
    for part, pattern in (("head", _HEAD), ("pelvis", _PELVIS)):
        top = [i for i, n in enumerate(norm) if markers[i] and pattern.match(n) and not _FOOT.match(n)]
        if not top:
            continue
        d = _masked_mean(xyz_m, valid, top) - feet
        d = d[np.isfinite(d).all(axis=1)]
        if len(d) == 0 or len(d) < min(5, len(xyz_m)):
            continue
        v = np.median(d, axis=0)
        k = int(np.argmax(np.abs(v)))
        across = float(np.linalg.norm(np.delete(v, k)))
        if abs(v[k]) >= 0.4 and abs(v[k]) >= 2.0 * across:
            return k, float(v[k]), part
        return None  # the markers are there but do not line up: no evidence either way
    return None


def marker_spread(xyz_m: np.ndarray, valid: np.ndarray, max_frames: int = 200) -> np.ndarray | None:
    """``(3,)`` metres: median over frames of each axis' 10-90 % spread of the valid points; None if unknown."""
    if xyz_m.shape[0] == 0:
        return None
    idx = np.unique(np.linspace(0, xyz_m.shape[0] - 1, min(max_frames, xyz_m.shape[0])).astype(int))
    pts, ok = xyz_m[idx], valid[idx]
    enough = ok.sum(axis=1) >= 3
    if not enough.any():
        return None
    p = np.where(ok[enough][..., None], pts[enough], np.nan)
    q = np.nanpercentile(p, [10.0, 90.0], axis=1)  # (2, F, 3)
    return np.median(q[1] - q[0], axis=0)


def _resolve_up_axis(
    facts: dict[str, Any], names: list[str], xyz_m: np.ndarray, valid: np.ndarray, cfg: IngestConfig, warnings: list[str]
) -> tuple[str, str]:
    """``(up axis, where it came from)``: config, else head/feet markers, else POINT:Y_SCREEN, else Z."""
    m = _SCREEN.match(str(facts.get("y_screen") or ""))
    if m:
        file_up, source = m.group(2).lower(), f"POINT:Y_SCREEN {facts['y_screen']!r}"
    else:
        file_up, source = "z", "C3D convention (Z up)"
        if facts.get("y_screen"):
            warnings.append(f"POINT:Y_SCREEN {facts['y_screen']!r} is not an axis; assumed Z up")
    if cfg.up_axis != "auto":
        return resolve_up(file_up, cfg), "config"
    found = anatomical_up(names, xyz_m, valid)
    if found is not None:
        k, dist, part = found
        if _AXES[k] != file_up:
            warnings.append(
                f"{source} gives {file_up.upper()} up, but the {part} markers lie {abs(dist):.2f} m from the feet "
                f"along {_AXES[k].upper()}; using {_AXES[k].upper()} up (set ingest.up_axis to override)"
            )
            file_up, source = _AXES[k], f"{part}/feet markers"
        if dist < 0:
            warnings.append(
                f"the {part} markers lie below the feet along {_AXES[k].upper()}: the capture may be upside down"
            )
        return file_up, source
    spread = marker_spread(xyz_m, valid)
    if spread is not None:
        k = int(np.argmax(spread))
        up = _AXES.index(file_up)
        if k != up and spread[k] >= 0.8 and spread[k] >= 1.8 * spread[up]:
            warnings.append(
                f"the markers spread {spread[k]:.2f} m along {_AXES[k].upper()} but only {spread[up]:.2f} m "
                f"along the up axis {file_up.upper()} ({source}); if the body is not upright, set ingest.up_axis"
            )
    return file_up, source


def _build(path: Path, layout: Layout, parsed: _Parsed, cfg: IngestConfig, sha256: str) -> Capture:
    """The canonical Capture from the worker's arrays: gaps, units, rate, up axis, provenance."""
    facts = parsed.facts
    xyz = np.asarray(parsed.xyz, dtype=np.float64)  # (T, P, 3) file units and axes
    residual = np.asarray(parsed.residual, dtype=np.float64)  # (T, P), negative marks an invalid sample
    if xyz.ndim != 3 or xyz.shape[2] != 3 or residual.shape != xyz.shape[:2]:
        raise RuntimeError(f"the C3D parser process returned arrays of shapes {xyz.shape} and {residual.shape}")
    n_frames, n_points = xyz.shape[0], xyz.shape[1]
    if n_points == 0:
        raise CaptureFormatError(path, "no 3-D points in the file")
    if n_frames == 0:
        raise CaptureFormatError(path, "no frames in the file")
    warnings: list[str] = []
    stage = facts["stage"]
    reader = _stage_label(stage, parsed.versions)
    failed = {s: e for s, e in parsed.failures}
    if stage == "ezc3d-ibf":
        warnings.append(f"ezc3d rejected the file in strict mode ({failed.get('ezc3d')}); read with ignore_bad_formatting")
    elif stage == "py-c3d":
        why = "; ".join(f"{_stage_label(s, parsed.versions)}: {e}" for s, e in parsed.failures)
        warnings.append(f"read with the py-c3d fallback after ezc3d failed ({why})")
    warnings.extend(layout.notes)
    is_points = facts.get("content", "points") == "points"
    if is_points and layout.frames_held < layout.frames:
        warnings.append(
            f"the file declares {layout.frames} frames but holds {layout.frames_held} complete ones "
            "(truncated, or a stale frame count); read those"
        )
    if is_points and n_frames > layout.frames_held:
        # Past the data the file holds, a parser can only return what it made up at the end of file.
        xyz, residual = xyz[: layout.frames_held], residual[: layout.frames_held]
        n_frames = layout.frames_held
    elif not is_points or layout.frames_held == layout.frames:
        warnings.extend(str(n) for n in facts.get("notes", []))  # py-c3d's own count disagrees with ours

    # Gaps: a negative residual is C3D's "invalid sample" flag; NaN and an exact (0, 0, 0) are
    # what other writers leave in a hole. Each sample is counted under the first reason that applies.
    negative = ~(residual >= 0)  # a NaN residual counts as negative
    non_finite = ~np.isfinite(xyz).all(axis=2) & ~negative
    zero = (xyz == 0.0).all(axis=2) & ~negative & ~non_finite
    valid = ~(negative | non_finite | zero)
    gaps = {"negative_residual": int(negative.sum()), "non_finite": int(non_finite.sum()), "zero_xyz": int(zero.sum())}
    if negative.all():
        warnings.append("every residual is negative: the file marks all its samples invalid")

    raw_units = facts.get("units")
    stated = parse_unit(raw_units)
    units, scale, unit_warning = resolve_units(stated, cfg)
    if raw_units and stated is None and cfg.units == "auto":
        unit_warning = f"POINT:UNITS {raw_units!r} is not a known unit; assumed mm"
    if unit_warning:
        warnings.append(unit_warning)

    rate = facts.get("rate")
    rate = float(rate) if isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0 else None
    param_rate = _number(layout.params, "POINT:RATE")
    if not (param_rate and param_rate > 0) and (layout.param_issue is None or rate is None):
        # ezc3d invents POINT:RATE from the header where the file lacks it: say so.
        rate = layout.header_rate if layout.header_rate > 0 else None
        if rate is not None:
            warnings.append(f"the file has no usable POINT:RATE; using the header's frame rate {rate:g} Hz")
    rate_hz = resolve_rate(path, rate, cfg, warnings)

    names = [str(n) for n in facts.get("labels", [])][:n_points]
    names += [""] * (n_points - len(names))
    up, up_source = _resolve_up_axis(facts, names, xyz * scale, valid, cfg, warnings)
    points = to_canonical(np.where(valid[..., None], xyz, np.nan), scale, up)
    extra = {
        "processor": layout.processor,
        "data_format": "float" if layout.is_float else "integer",
        "analog_channels": int(facts.get("analog_channels", layout.analog_channels)),
        "first_frame": layout.first_frame,
        "content": facts.get("content", "points"),
        "label_source": facts.get("label_source", "none"),
        "gaps": gaps,
        "up_axis_source": up_source,
        "x_screen": facts.get("x_screen"),
        "y_screen": facts.get("y_screen"),
    }
    if layout.param_issue:
        extra["parameter_issue"] = layout.param_issue
    if parsed.limit_error:
        warnings.append(f"the parser's memory could not be limited on this system ({parsed.limit_error})")
    if parsed.failures:
        extra["reader_failures"] = [f"{_stage_label(s, parsed.versions)}: {e}" for s, e in parsed.failures]
    return make_capture(
        path,
        fmt="c3d",
        names=names,
        points=points,
        valid=valid,
        rate_hz=rate_hz,
        units=units,
        scale_to_m=scale,
        up_axis=up,
        frames_in_file=layout.frames,
        reader=reader,
        extra=extra,
        warnings=warnings,
        sha256=sha256,
    )


def read(path: Path, cfg: IngestConfig) -> Capture:
    """Read a C3D file into a canonical Capture (metres, Z up; gaps where residuals are negative).

    The header and parameter section are checked here; ezc3d (strict, then ignore_bad_formatting)
    and the py-c3d fallback run in a separate process under ``cfg.max_memory_mb`` and
    ``cfg.c3d_timeout_s``, so a parser crash on a corrupt file ends as a CaptureFormatError.
    Raises RuntimeError where the parser process itself cannot run (not the file's fault).
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        layout = read_layout(path, size)
        if layout.points == 0 and not layout.has_rotations:
            raise CaptureFormatError(
                path,
                f"no 3-D points: the file declares 0 points and no ROTATION group "
                f"({layout.analog_channels} analog channels, which this reader ignores)",
            )
        sha256 = file_sha256(path)
        parsed = _parse_isolated(path, layout, cfg, size)
        return _build(path, layout, parsed, cfg, sha256)
    except MemoryError:
        raise RuntimeError(f"{path}: out of memory while building the capture") from None
