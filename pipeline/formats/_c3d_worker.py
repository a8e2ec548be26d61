"""Isolated C3D parser process: runs ezc3d and py-c3d on one file, writes arrays and facts for the parent."""

from __future__ import annotations

import json
import os
import sys
import warnings
from pathlib import Path
from typing import Any

#: Exit codes the parent (pipeline.formats.c3dfile) tells apart; a negative code is a signal (a crash).
EXIT_OK = 0
EXIT_NO_READER = 2  # every requested stage failed cleanly
EXIT_INFRA = 3  # the worker itself could not run (bad request, import error)

#: Stages in the order the parent asks for them.
STAGES = ("ezc3d", "ezc3d-ibf", "py-c3d")

_MAX_ERROR = 300

PARSE_MARGIN_MB = 256
PARSE_PER_FILE_BYTE = 64
"""The address space allowed for parsing is min(ingest.max_memory_mb, what the process takes after
its imports + PARSE_MARGIN_MB + PARSE_PER_FILE_BYTE x the file's size). The parsers need about 15x
the file's size on the real files; a hostile size field then fails in a fraction of a second
instead of zero-filling gigabytes first (ezc3d does that on bad_parameter_section.c3d)."""


class _StageFailed(Exception):
    """A library read the file but what it returned is unusable (e.g. no points although declared)."""


class _Events:
    """Append-only, unbuffered JSON lines: what the parent reads back even after a crash.

    stdout is not used for this because ezc3d's C++ code may print there.
    """

    def __init__(self, path: Path):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)

    def emit(self, **event: Any) -> None:
        os.write(self._fd, (json.dumps(event) + "\n").encode("utf-8"))


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or "(no message)"
    if len(text) > _MAX_ERROR:
        text = text[: _MAX_ERROR - 3] + "..."
    kind = type(exc)
    name = kind.__qualname__ if kind.__module__ == "builtins" else f"{kind.__module__}.{kind.__qualname__}"
    return f"{name}: {text}"


def _vm_mb() -> float | None:
    """This process's address-space size in MiB (Linux), None where it cannot be told."""
    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("VmSize:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return None


def _set_memory_limit(max_memory_mb: int) -> str | None:
    """Cap the address space at ``max_memory_mb`` MiB; returns why it could not be done, or None."""
    try:
        import resource

        limit = int(max_memory_mb) << 20
        _soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        if hard != resource.RLIM_INFINITY:
            limit = min(limit, hard)
        resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    except (ImportError, AttributeError, ValueError, OSError) as exc:
        return _one_line(exc)
    return None


def _first_string(value: Any) -> str | None:
    """The first non-blank string of a CHAR parameter's value (a list of str), else None."""
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, (list, tuple)):
        return None
    for v in value:
        if isinstance(v, str) and v.strip().strip("\x00").strip():
            return v.strip().strip("\x00").strip()
    return None


def _first_number(value: Any) -> float | None:
    import numpy as np

    try:
        a = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        return None
    return float(a[0]) if a.size else None


# -- ezc3d ---------------------------------------------------------------------------------------
def _ezc3d_labels(group: Any, key: str, n: int) -> tuple[list[str], str]:
    """``n`` labels from ``<key>``, ``<key>2``, ``<key>3`` ... of an ezc3d parameter group."""
    labels: list[str] = []
    used = []
    for i in range(1, 1000):
        name = key if i == 1 else f"{key}{i}"
        if name not in group:
            break
        value = group[name].get("value", [])
        labels.extend(str(v) for v in (value if isinstance(value, (list, tuple)) else []))
        used.append(name)
        if len(labels) >= n:
            break
    source = "+".join(used) if used else "none"
    labels = [s.strip().strip("\x00").strip() for s in labels[:n]]
    return labels + [""] * (n - len(labels)), source


def _check_layout(reader: str, points: int, analog_words: int, expect: dict[str, Any]) -> None:
    """Fail the stage where the library steps through frames with another stride than the file's."""
    want = expect.get("analog_words")
    if points and points == expect.get("points") and want is not None and analog_words != want:
        raise _StageFailed(
            f"{reader} would skip {analog_words} analog samples per frame where the file holds {want}, "
            "garbling every frame after the first"
        )


def _read_ezc3d(path: str, ignore_bad_formatting: bool, expect: dict[str, Any]) -> tuple[dict, dict]:
    """ezc3d's points (or ROTATION segment origins) and facts; ``expect`` holds the parent's layout."""
    import ezc3d
    import numpy as np

    c = ezc3d.c3d(path, ignore_bad_formatting=ignore_bad_formatting)
    header = c.c3d_swig.header()
    _check_layout("ezc3d", int(header.nb3dPoints()), int(header.nbAnalogs()) * int(header.nbAnalogByFrame()), expect)
    params = c["parameters"]
    point = params.get("POINT", {})
    pts = np.asarray(c["data"]["points"])  # (4, P, T): x, y, z, 1
    res = np.asarray(c["data"]["meta_points"]["residuals"])  # (1, P, T)
    n_points, n_frames = int(pts.shape[1]), int(pts.shape[2])
    facts: dict[str, Any] = {
        "units": _first_string(point.get("UNITS", {}).get("value")),
        "rate": _first_number(point.get("RATE", {}).get("value")),
        "x_screen": _first_string(point.get("X_SCREEN", {}).get("value")),
        "y_screen": _first_string(point.get("Y_SCREEN", {}).get("value")),
        "analog_channels": int(c["header"]["analogs"]["size"]),
        "content": "points",
        "notes": [],
    }
    if n_points == 0 and "ROTATION" in params:
        rot = np.asarray(c["data"]["rotations"])  # (4, 4, R, T * ratio) homogeneous segment poses
        if rot.ndim == 4 and rot.shape[:2] == (4, 4) and rot.shape[2] > 0 and rot.shape[3] > 0:
            group = params["ROTATION"]
            ratio = _first_number(group.get("RATIO", {}).get("value")) or 1.0
            labels, source = _ezc3d_labels(group, "LABELS", int(rot.shape[2]))
            xyz = np.ascontiguousarray(rot[:3, 3].transpose(2, 1, 0), dtype=np.float32)  # (T, R, 3) origins
            # Rotations carry no residual word; a non-finite pose (ezc3d's NaN) is the gap marker.
            resid = np.where(np.isfinite(rot).all(axis=(0, 1)).T, 0.0, -1.0).astype(np.float32)
            facts.update(
                content="rotation origins",
                labels=labels,
                label_source=f"ROTATION:{source}",
                rate=None if facts["rate"] is None else facts["rate"] * ratio,
            )
            return facts, {"xyz": xyz, "residual": resid}
    declared_points = int(expect.get("points") or 0)
    if n_points == 0 and declared_points > 0:
        raise _StageFailed(f"ezc3d read no points although the header declares {declared_points}")
    if n_frames == 0 and n_points > 0:
        raise _StageFailed("ezc3d read no frames")
    labels, source = _ezc3d_labels(point, "LABELS", n_points)
    facts.update(labels=labels, label_source=f"POINT:{source}")
    xyz = np.ascontiguousarray(pts[:3].transpose(2, 1, 0), dtype=np.float32)  # (T, P, 3)
    resid = np.ascontiguousarray(res[0].T, dtype=np.float32) if res.size else np.zeros(xyz.shape[:2], np.float32)
    return facts, {"xyz": xyz, "residual": resid}


# -- py-c3d --------------------------------------------------------------------------------------
def _pyc3d_string(reader: Any, key: str) -> str | None:
    try:
        param = reader.get(key)
        return None if param is None else _first_string([param.string_value])
    except Exception:  # a malformed optional parameter is not worth failing the read for
        return None


def _pyc3d_labels(reader: Any, n: int) -> tuple[list[str], str]:
    labels: list[str] = []
    used = []
    for i in range(1, 1000):
        name = "LABELS" if i == 1 else f"LABELS{i}"
        try:
            param = reader.get(f"POINT:{name}")
            values = [] if param is None else list(param.string_array)
        except Exception:  # unreadable labels: the points get generated names
            values, param = [], None
        if param is None:
            break
        labels.extend(str(v) for v in values)
        used.append(name)
        if len(labels) >= n:
            break
    labels = [s.strip().strip("\x00").strip() for s in labels[:n]]
    return labels + [""] * (n - len(labels)), "POINT:" + ("+".join(used) if used else "none")


def _read_pyc3d(path: str, expect: dict[str, Any]) -> tuple[dict, dict]:
    """py-c3d's points and facts, frame by frame to the end of the data."""
    import c3d
    import numpy as np

    with open(path, "rb") as fh, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # py-c3d warns about every missing optional parameter
        reader = c3d.Reader(fh)
        n_points = int(reader.point_used)
        declared = int(reader.frame_count)
        words = int(reader.analog_used) * int(reader.analog_per_frame) if reader.analog_used else 0
        _check_layout("py-c3d", n_points, words, expect)
        frames = []
        # Frames are collected one by one up to the end of the file, never pre-allocated from the
        # declared count (the parent has checked that count against the file size anyway).
        for _, pts, _ in reader.read_frames(copy=False, analog_transform=False, check_nan=True):
            frames.append(np.array(pts[:, :4], dtype=np.float32))
        rate = float(reader.point_rate)
        try:
            analog_channels = int(reader.analog_used)
        except Exception:  # analog metadata is informative only
            analog_channels = 0
        labels, source = _pyc3d_labels(reader, n_points)
        facts: dict[str, Any] = {
            "units": _pyc3d_string(reader, "POINT:UNITS"),
            "rate": rate,
            "x_screen": _pyc3d_string(reader, "POINT:X_SCREEN"),
            "y_screen": _pyc3d_string(reader, "POINT:Y_SCREEN"),
            "analog_channels": analog_channels,
            "content": "points",
            "labels": labels,
            "label_source": source,
            "notes": [],
        }
    if n_points == 0:
        raise _StageFailed("py-c3d found no points")
    if not frames:
        raise _StageFailed("py-c3d read no frames")
    if len(frames) < declared:
        facts["notes"].append(f"py-c3d read {len(frames)} of {declared} declared frames (the file ends early)")
    a = np.stack(frames)  # (T, P, 4): x, y, z, residual (-1 marks an invalid sample)
    return facts, {"xyz": np.ascontiguousarray(a[..., :3]), "residual": np.ascontiguousarray(a[..., 3])}


# -- driver ----------------------------------------------------------------------------------------
def run(request: dict[str, Any]) -> int:
    """Try each requested stage in order until one reads the file; returns the exit code."""
    out = Path(request["out"])
    events = _Events(out / "events.jsonl")
    stages = [s for s in request["stages"] if s in STAGES]
    try:
        import numpy as np

        versions: dict[str, str] = {}
        if any(s.startswith("ezc3d") for s in stages):
            import ezc3d

            versions["ezc3d"] = str(getattr(ezc3d, "__version__", "?"))
        if "py-c3d" in stages:
            import c3d

            versions["py-c3d"] = str(getattr(c3d, "__version__", "?"))
    except Exception as exc:  # any import failure is the environment's, not the file's
        events.emit(event="import_error", error=_one_line(exc))
        return EXIT_INFRA
    vm_mb = _vm_mb()
    limit_mb = int(request["max_memory_mb"])
    if vm_mb is not None:
        if limit_mb < vm_mb + 8:
            # Below what the interpreter and the libraries already take, every allocation would
            # fail and each library would report that as the file's fault.
            events.emit(event="limit_too_low", vm_mb=round(vm_mb))
            return EXIT_INFRA
        try:
            file_mb = os.path.getsize(request["path"]) / (1 << 20)
        except OSError:
            file_mb = 0.0
        limit_mb = min(limit_mb, int(vm_mb + PARSE_MARGIN_MB + PARSE_PER_FILE_BYTE * file_mb))
    limit_error = _set_memory_limit(limit_mb)
    events.emit(event="ready", versions=versions, vm_mb=vm_mb, limit_mb=limit_mb, limit_error=limit_error)

    path = str(request["path"])
    if request.get("patches"):
        # A private copy with the parent's fixes (a float ANALOG:RATE that would misplace every frame).
        data = bytearray(Path(path).read_bytes())
        for offset, raw in request["patches"]:
            patch = bytes.fromhex(raw)
            data[int(offset) : int(offset) + len(patch)] = patch
        path = str(out / "patched.c3d")
        Path(path).write_bytes(bytes(data))
        del data
    strict_raised = False
    for stage in stages:
        if stage == "ezc3d-ibf" and not strict_raised:
            continue  # only a strict-mode rejection can be cured by ignore_bad_formatting
        events.emit(event="start", stage=stage)
        try:
            expect = request.get("expect") or {}
            if stage == "py-c3d":
                facts, arrays = _read_pyc3d(path, expect)
            else:
                facts, arrays = _read_ezc3d(path, stage == "ezc3d-ibf", expect)
        except MemoryError:
            events.emit(event="fail", stage=stage, error="MemoryError", memory=True)
            strict_raised = strict_raised or stage == "ezc3d"
            continue
        except _StageFailed as exc:
            events.emit(event="fail", stage=stage, error=str(exc))
            continue
        except Exception as exc:  # a library's rejection of the file, whatever its type
            # ezc3d's C++ std::bad_alloc reaches Python as a RuntimeError, not a MemoryError.
            memory = "bad_alloc" in str(exc)
            events.emit(event="fail", stage=stage, error=_one_line(exc), memory=memory)
            strict_raised = strict_raised or stage == "ezc3d"
            continue
        facts["stage"] = stage
        facts["version"] = versions["py-c3d" if stage == "py-c3d" else "ezc3d"]
        try:
            np.savez(out / "result.npz", xyz=arrays["xyz"], residual=arrays["residual"])
            (out / "result.json").write_text(json.dumps(facts), encoding="utf-8")
        except MemoryError:
            events.emit(event="fail", stage=stage, error="MemoryError", memory=True)
            continue
        events.emit(event="done", stage=stage)
        return EXIT_OK
    return EXIT_NO_READER


def main(argv: list[str]) -> int:
    try:
        request = json.loads(argv[1])
        ok = Path(request["out"]).is_dir() and isinstance(request["stages"], list)
    except (IndexError, ValueError, KeyError, TypeError):
        ok = False
    if not ok:
        print("usage: python -m pipeline.formats._c3d_worker REQUEST_JSON", file=sys.stderr)
        return EXIT_INFRA
    return run(request)


if __name__ == "__main__":
    sys.exit(main(sys.argv))
