"""What a result was made from: the code version (a hash of the package's own files) and file hashes.

The release version (``pipeline.__version__``) is bumped by hand and says little: results made by
older code must never be reused. The *code version* is a sha256 over the package's own source and
data files (every file under ``pipeline/`` but byte-code), so it changes whenever the code does, in
a checkout or an installed wheel alike; ``code_version(parts)`` hashes a subset (the files that shape
a learned map, for its cache key). Both are computed once per process.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from functools import cache
from pathlib import Path

import pipeline

PACKAGE_DIR = Path(pipeline.__file__).resolve().parent
"""The installed package's folder, whose files the code version hashes."""

_SKIPPED_DIRS = {"__pycache__"}
_SKIPPED_SUFFIXES = {".pyc", ".pyo"}
_BLOCK = 1 << 20


def _package_files(parts: tuple[str, ...]) -> list[Path]:
    """The package's files under ``parts`` (paths relative to the package: files or folders), sorted."""
    out: list[Path] = []
    for part in parts:
        root = PACKAGE_DIR / part
        if not root.exists():
            raise FileNotFoundError(f"{root}: not part of the package (code_version parts are package paths)")
        candidates = [root] if root.is_file() else root.rglob("*")
        for p in candidates:
            if p.is_file() and p.suffix not in _SKIPPED_SUFFIXES and not (_SKIPPED_DIRS & set(p.relative_to(PACKAGE_DIR).parts)):
                out.append(p)
    return sorted(set(out))


@cache
def _digest(parts: tuple[str, ...]) -> str:
    h = hashlib.sha256()
    for p in _package_files(parts):
        rel = p.relative_to(PACKAGE_DIR).as_posix().encode()
        # The name and the size frame each file, so that moving bytes between files changes the hash.
        data = p.read_bytes()
        h.update(len(rel).to_bytes(4, "little") + rel + len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()[:16]


def code_version(parts: Sequence[str] = (".",)) -> str:
    """16 hex digits of sha256 over the package's files under ``parts`` (default: the whole package)."""
    return _digest(tuple(parts))


def versions() -> dict[str, str]:
    """``{"release": pipeline.__version__, "code": code_version()}``: what every output records."""
    return {"release": pipeline.__version__, "code": code_version()}


def record(path: str | Path, cfg, sha256: str | None = None, subject: str | None = None) -> dict[str, str | None]:
    """What a result made from one input depends on: the input's bytes (``sha256`` if known), the subject
    it was cut to (where it was: a file of several performers), the resolved config (``cfg.digest()``) and
    the code (:func:`versions`). A rerun reuses a result only where this is equal."""
    v = versions()
    cut = {} if subject is None else {"subject": subject}
    return {"input_sha256": sha256 or readable_sha256(path), **cut, "config_sha256": cfg.digest(),
            "code_version": v["code"], "release": v["release"]}


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes (OSError where it cannot be read)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(_BLOCK), b""):
            h.update(block)
    return h.hexdigest()


def readable_sha256(path: str | Path) -> str | None:
    """:func:`file_sha256`, or None where the file cannot be read (a record of a failure still gets written)."""
    try:
        return file_sha256(path)
    except OSError:
        return None
