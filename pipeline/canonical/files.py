"""Artefact files: atomic writes, pickle-free ``.npz`` reading with its size guard, schema headers, JSON-ready values."""

from __future__ import annotations

import json
import math
import os
import tempfile
import zipfile
import zlib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from pipeline.errors import SchemaError, one_line

#: Most uncompressed bytes we accept in a saved artefact, all its members together (a guard against zip bombs).
MAX_NPZ_BYTES = 4 << 30


def readonly(a: Any, dtype: Any) -> np.ndarray:
    """A C-ordered, read-only copy of ``a`` as ``dtype`` (what every artefact hands out)."""
    out = np.array(a, dtype=dtype, copy=True, order="C")
    out.flags.writeable = False
    return out


_F32_MAX = float(np.finfo(np.float32).max)


def to_float32(a: Any) -> np.ndarray:
    """``a`` as float32 (rounded to nearest: at most 6e-8 relative), or as float64 where a finite value
    lies beyond float32's range (a diverged simulation's torques), which float32 would make infinite."""
    a = np.asarray(a, dtype=np.float64)
    finite = a[np.isfinite(a)]
    return a if finite.size and np.abs(finite).max() > _F32_MAX else a.astype(np.float32)


#: Largest integer a fixed-step code may hold: beyond 2**52 steps, float64 no longer holds every multiple.
_MAX_STEPS = float(1 << 52)


def pack_steps(a: Any, step: float | Sequence[float], order: int = 2) -> np.ndarray | None:
    """``a`` ``(N, ...)`` (N samples in time order) as whole multiples of ``step`` (one number, or one per
    entry of the last axis: a pose's position and quaternion), differenced ``order`` times
    along the samples, as ``(nbytes, M, N)`` uint8 byte planes (M the values per sample); None where a value is
    not finite or lies beyond 2**52 steps (the caller then stores the values themselves).

    The rounding (at most ``step / 2``) is the only loss: the integers are exact, so :func:`unpack_steps`
    gives back exactly ``k * step``. Smooth signals at a high rate have small differences of second or
    third order, and deflate packs small integers best with each one zigzagged (the sign in its lowest bit,
    so that -1 is 1, not 0xFF..) and with the same byte of every value side by side, each value's own column
    of samples contiguous: on the wave's joint positions (second differences) 30% smaller than deflated
    int32 differences and 59% smaller than float32 (``data/bench/NOTES.md``).
    """
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 0 or not len(a):
        return None
    k = a / np.asarray(step, dtype=np.float64)
    if not np.isfinite(k).all() or np.abs(k).max(initial=0.0) > _MAX_STEPS:
        return None
    d = np.rint(k).astype(np.int64).reshape(len(a), -1).T  # (M, N): each value's samples contiguous
    for _ in range(order):
        d = np.diff(d, axis=1, prepend=0)
    z = ((d << 1) ^ (d >> 63)).view(np.uint64)
    top = int(z.max(initial=0))
    nbytes = next(n for n in (1, 2, 4, 8) if top < 1 << (8 * n))
    z = np.ascontiguousarray(z.astype(f"<u{nbytes}"))
    return np.ascontiguousarray(np.moveaxis(z.view(np.uint8).reshape(*z.shape, nbytes), -1, 0))


def unpack_steps(planes: np.ndarray, shape: Any, step: Any, order: Any) -> np.ndarray:
    """The float64 array of shape ``shape`` that :func:`pack_steps` packed into ``planes`` at ``step`` and
    ``order``: ``k * step`` exactly. ValueError where the planes or the parameters cannot be that."""
    if not (isinstance(shape, list) and shape and all(isinstance(n, int) and n >= 0 for n in shape)):
        raise ValueError(f"shape {shape!r} is not a list of sizes")
    steps = step if isinstance(step, list) and len(step) == shape[-1] else [step]
    if not all(isinstance(x, float) and math.isfinite(x) and x > 0 for x in steps):
        raise ValueError(f"step {step!r} is not a positive number (or one per entry of the last axis)")
    if not (isinstance(order, int) and 0 <= order <= 3):
        raise ValueError(f"order {order!r} is not 0 to 3")
    n, m = shape[0], math.prod(shape[1:])
    if planes.dtype != np.uint8 or planes.ndim != 3 or planes.shape[0] not in (1, 2, 4, 8) or planes.shape[1:] != (m, n):
        raise ValueError(f"{planes.dtype} planes of shape {planes.shape} do not hold {shape} values")
    if n * m > MAX_NPZ_BYTES // 8:  # the float64 values, against a small deflated member that declares huge planes
        raise ValueError(f"{shape} values are more than this code reads")
    z = np.ascontiguousarray(np.moveaxis(planes, 0, -1)).view(f"<u{planes.shape[0]}")[..., 0].astype(np.uint64)
    d = (z >> np.uint64(1)).view(np.int64) ^ -(z & np.uint64(1)).view(np.int64)
    for _ in range(order):
        d = np.cumsum(d, axis=1)
    return (d.T.reshape(shape) * np.asarray(steps, dtype=np.float64))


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
    """Write a deflate-compressed ``.npz`` atomically (see :func:`write_atomic`), never pickling.

    What ``np.savez_compressed`` writes (``np.load`` reads it), at zlib's default level: level 9 gains
    under 0.1% on our artefacts for 20% more time.
    """
    def write(fh: BinaryIO) -> None:
        with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for key, value in arrays.items():
                with zf.open(f"{key}.npy", "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, np.asarray(value), allow_pickle=False)

    return write_atomic(path, write)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` atomically (see :func:`write_atomic`)."""
    return write_atomic(path, lambda fh: fh.write(data))


def load_npz_safe(path: str | Path) -> dict[str, np.ndarray]:
    """Load every member of an ``.npz`` without pickle, refusing oversized, object or damaged members.

    The sizes the archive declares are checked against :data:`MAX_NPZ_BYTES` before anything is
    decompressed; then each member is inflated a block at a time and never past the size it declares
    (so a deflate stream that inflates further cannot make us allocate more), its ``.npy`` header must
    account for exactly that size, and its CRC must match. Only stored and deflated members are read:
    bzip2 and LZMA members inflate without a bound per call. Every failure is one SchemaError naming
    ``path``.
    """
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            declared = 0
            for info in infos:
                if info.file_size > MAX_NPZ_BYTES:
                    raise SchemaError(path, f"member {info.filename} declares {info.file_size} bytes")
                declared += info.file_size
            if declared > MAX_NPZ_BYTES:
                raise SchemaError(path, f"its members declare {declared} bytes in all")
            out: dict[str, np.ndarray] = {}
            for info in infos:
                key = info.filename.removesuffix(".npy")
                if key in out:
                    raise SchemaError(path, f"member {info.filename} appears twice")
                out[key] = _read_member(zf, info, path)
            return out
    except SchemaError:
        raise
    except FileNotFoundError:
        raise SchemaError(path, "no such file") from None
    except (OSError, ValueError, zipfile.BadZipFile, zlib.error, EOFError, RuntimeError) as exc:
        # zlib.error: a corrupt deflate stream; RuntimeError: an encrypted member; BadZipFile: a CRC mismatch.
        raise SchemaError(path, f"not a readable .npz artefact ({one_line(exc)})") from None


_BLOCK = 1 << 20


def read_npy_header(fh: BinaryIO) -> tuple[tuple[int, ...], bool, np.dtype]:
    """An ``.npy`` stream's header, read up to its data: ``(shape, fortran order, dtype)``; ValueError for
    a version other than 1.0 or 2.0 or a dtype that holds Python objects (it would need pickle). Nothing is
    allocated: the caller checks the declared shape against the bytes the stream holds."""
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
    else:
        raise ValueError(f".npy version {version} is not supported")
    if dtype.hasobject:
        raise ValueError(f"dtype {dtype} holds Python objects (it would need pickle)")
    return shape, fortran, dtype


def _read_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, path: Path) -> np.ndarray:
    """One ``.npy`` member as a read-only array (see :func:`load_npz_safe`)."""
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise SchemaError(path, f"member {info.filename} is compressed with method {info.compress_type}, "
                                "not deflate")
    with zf.open(info) as fh:
        try:
            shape, fortran, dtype = read_npy_header(fh)
        except ValueError as exc:
            raise SchemaError(path, f"member {info.filename}: {exc}") from None
        size = math.prod(shape) * dtype.itemsize
        if fh.tell() + size != info.file_size:
            raise SchemaError(path, f"member {info.filename}: its header's {shape} {dtype} is not the "
                                    f"{info.file_size - fh.tell()} bytes it holds")
        # zipfile stops at the declared size and checks the CRC on the block that reaches it.
        data = bytearray()
        while len(data) < size:
            block = fh.read(min(_BLOCK, size - len(data)))
            if not block:
                raise SchemaError(path, f"member {info.filename} ends after {len(data)} of {size} bytes")
            data += block
    arr = np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C")
    arr.flags.writeable = False
    return arr


def read_meta(arrays: Mapping[str, np.ndarray], path: str | Path, schema: str, version: int,
              older: str = "", also: Sequence[int] = ()) -> dict[str, Any]:
    """The JSON header of an artefact's ``meta`` member, checked to be ``schema`` at ``version`` (or at one
    of the earlier versions ``also``, which the caller still reads); ``older``: what to do about a file of
    an earlier version that it does not (said in the error)."""
    if "meta" not in arrays:
        raise SchemaError(path, "no metadata header; not a pipeline artefact")
    try:
        meta = json.loads(bytes(np.asarray(arrays["meta"], dtype=np.uint8)).decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise SchemaError(path, f"unreadable metadata header ({exc})") from None
    if not isinstance(meta, dict) or meta.get("schema") != schema:
        raise SchemaError(path, f"not a {schema} artefact")
    got = meta.get("schema_version")
    if got != version and (isinstance(got, bool) or got not in also):
        hint = f": an earlier release wrote it; {older}" if older and isinstance(got, int) and got < version else ""
        reads = " and ".join(str(v) for v in sorted({*also, version}))
        raise SchemaError(path, f"schema version {got!r} is not supported (this code reads {reads}{hint})")
    return meta


def read_caller(header: Mapping[str, Any], path: str | Path, what: str,
                expect: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The ``caller`` metadata of an artefact's header (:func:`read_meta`), checked to hold each key of
    ``expect`` with the same value, compared as JSON (tuples are lists there); :class:`SchemaError` names
    the missing or different key (``what``: the artefact's name in the message, e.g. "GRNN model")."""
    caller = header.get("caller")
    if not isinstance(caller, dict):
        raise SchemaError(path, f"not a valid {what} (no caller metadata)")
    for key, want in (expect or {}).items():
        want = json.loads(json.dumps(want))
        if key not in caller:
            raise SchemaError(path, f"metadata has no {key!r} (expected {want!r})")
        if caller[key] != want:
            raise SchemaError(path, f"metadata {key!r} is {caller[key]!r}, expected {want!r}")
    return caller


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
