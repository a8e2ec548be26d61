"""Artefact files: atomic writes, pickle-free ``.npz`` reading with its size guard, schema headers, JSON-ready values."""

from __future__ import annotations

import json
import math
import os
import tempfile
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from pipeline.errors import SchemaError

#: Largest uncompressed member we accept in a saved artefact (a guard against zip bombs).
MAX_MEMBER_BYTES = 4 << 30


def readonly(a: Any, dtype: Any) -> np.ndarray:
    """A C-ordered, read-only copy of ``a`` as ``dtype`` (what every artefact hands out)."""
    out = np.array(a, dtype=dtype, copy=True, order="C")
    out.flags.writeable = False
    return out


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# Read once: os.umask can only be read by setting it, which is not safe while other threads create files.
_UMASK = _read_umask()


def write_atomic(path: str | Path, write: Callable[[BinaryIO], None]) -> Path:
    """Call ``write(fh)`` on a temporary file beside ``path``, then rename it into place.

    A crash or an exception leaves the previous ``path`` (if any) untouched and no temporary behind.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file private (0600); results are meant to be shared like any file the user writes.
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def save_npz_atomic(path: str | Path, arrays: Mapping[str, np.ndarray]) -> Path:
    """Write an uncompressed ``.npz`` atomically (see :func:`write_atomic`)."""
    return write_atomic(path, lambda fh: np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()}))


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` atomically (see :func:`write_atomic`)."""
    return write_atomic(path, lambda fh: fh.write(data))


def load_npz_safe(path: str | Path) -> dict[str, np.ndarray]:
    """Load every member of an ``.npz`` without pickle, refusing oversized or object members.

    Sizes declared inside the file are checked against :data:`MAX_MEMBER_BYTES` before anything is
    decompressed, so a hostile archive cannot make us allocate gigabytes.
    """
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if info.file_size > MAX_MEMBER_BYTES:
                    raise SchemaError(path, f"member {info.filename} declares {info.file_size} bytes")
        with np.load(path, allow_pickle=False) as npz:
            out: dict[str, np.ndarray] = {}
            for key in npz.files:
                arr = npz[key]
                arr.flags.writeable = False
                out[key] = arr
            return out
    except SchemaError:
        raise
    except FileNotFoundError:
        raise SchemaError(path, "no such file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise SchemaError(path, f"not a readable .npz artefact ({exc})") from None


def read_meta(arrays: Mapping[str, np.ndarray], path: str | Path, schema: str, version: int) -> dict[str, Any]:
    if "meta" not in arrays:
        raise SchemaError(path, "no metadata header; not a pipeline artefact")
    try:
        meta = json.loads(bytes(np.asarray(arrays["meta"], dtype=np.uint8)).decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise SchemaError(path, f"unreadable metadata header ({exc})") from None
    if not isinstance(meta, dict) or meta.get("schema") != schema:
        raise SchemaError(path, f"not a {schema} artefact")
    if meta.get("schema_version") != version:
        raise SchemaError(
            path, f"schema version {meta.get('schema_version')!r} is not supported (this code reads {version})"
        )
    return meta


def finite_json(v: Any) -> Any:
    """``v`` with every NaN and infinity made None: JSON has neither."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: finite_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite_json(x) for x in v]
    if isinstance(v, np.generic):
        return finite_json(v.item())
    if isinstance(v, np.ndarray):
        return finite_json(v.tolist())
    return v
