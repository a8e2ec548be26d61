"""Capture readers, one module (or package) per format; the only importers of ezc3d.

``read_capture(path, cfg)`` picks the reader from the file's extension and returns the canonical
:class:`pipeline.canonical.Capture`. Every reader raises :class:`pipeline.errors.CaptureFormatError`
(one line naming the file and the problem) for anything that is the file's fault.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from pipeline.canonical import Capture
from pipeline.config import IngestConfig
from pipeline.errors import CaptureFormatError, InputError

#: extension -> reader module (each has ``read(path: Path, cfg: IngestConfig) -> Capture``).
READERS: dict[str, str] = {
    ".bvh": "pipeline.formats.bvh",
    ".c3d": "pipeline.formats.c3dfile",
    ".trc": "pipeline.formats.trc",
    ".csv": "pipeline.formats.delimited",
    ".mcap": "pipeline.formats.mcapfile",
    ".tsv": "pipeline.formats.tsv",
}

FORMATS = tuple(ext.lstrip(".") for ext in READERS)


def format_of(path: str | Path) -> str:
    """``"bvh" | "c3d" | ...`` from the extension, or an InputError naming the supported ones."""
    ext = Path(path).suffix.lower()
    if ext not in READERS:
        raise InputError(path, f"unsupported file type {ext or '(none)'!r}; supported: {', '.join(FORMATS)}")
    return ext.lstrip(".")


def read_capture(path: str | Path, cfg: IngestConfig | None = None) -> Capture:
    """Read one capture file into the canonical form."""
    path = Path(path)
    cfg = cfg or IngestConfig()
    fmt = format_of(path)
    if not path.exists():
        raise InputError(path, "no such file")
    if not path.is_file():
        raise InputError(path, "not a regular file")
    try:
        with open(path, "rb"):
            pass
    except OSError as exc:
        raise InputError(path, f"cannot open ({exc.strerror or exc})") from None
    if path.stat().st_size == 0:
        raise CaptureFormatError(path, "empty file")
    reader = importlib.import_module(READERS["." + fmt])
    return reader.read(path, cfg)
