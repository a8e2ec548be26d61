"""What the tests share: the bundled samples, the read-only ../shared data, and the ``dsmc`` command."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ROOT / "data" / "samples"
_shared_env = os.environ.get("DSMC_SHARED_DATA")
SHARED = Path(_shared_env) if _shared_env else (ROOT.parent / "shared" / "data")


def shared_file(rel: str) -> Path:
    """A file under ../shared/data, or skip the test cleanly where that folder is absent."""
    p = SHARED / rel
    if not p.exists():
        pytest.skip(f"shared data not available: {p}")
    return p


def shared_files(pattern: str) -> list[Path]:
    """Files under ../shared/data matching a glob; [] where the folder is absent (the test is skipped)."""
    if not SHARED.is_dir():
        return []
    return sorted(SHARED.glob(pattern))


def ids(paths: list[Path]) -> list[str]:
    return [p.name for p in paths]


def dsmc_command(*args: str) -> list[str]:
    """The ``dsmc`` command line, run from this checkout: ``python -m pipeline ARGS``."""
    return [sys.executable, "-m", "pipeline", *args]


def dsmc_env(**extra: str) -> dict[str, str]:
    """The environment a ``dsmc`` child runs in: this checkout's package first on the path."""
    return dict(os.environ, PYTHONPATH=str(ROOT), **extra)


def dsmc(*args: str, cwd: Path | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``dsmc ARGS`` from this checkout (in ``cwd``, default the checkout) and capture its output."""
    return subprocess.run(dsmc_command(*args), capture_output=True, text=True, cwd=cwd or ROOT, env=dsmc_env(),
                          timeout=timeout)


def npz_member_data(path: Path, member: str) -> tuple[int, int]:
    """Where a zip member's (compressed) data lies in ``path``: its offset and length in bytes."""
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(member)
    with open(path, "rb") as fh:
        fh.seek(info.header_offset)
        local = fh.read(30)
    name_len, extra_len = struct.unpack("<HH", local[26:30])
    return info.header_offset + 30 + name_len + extra_len, info.compress_size


def corrupt_deflate(path: Path, member: str) -> None:
    """Overwrite the start of a deflated member's stream with 0xFF bytes: a block of the reserved
    type 3, which zlib refuses (``invalid block type``)."""
    start, _ = npz_member_data(path, member)
    b = bytearray(path.read_bytes())
    b[start: start + 16] = b"\xff" * 16
    path.write_bytes(bytes(b))


def cut_member_short(path: Path, member: str) -> None:
    """Make the central directory say a member's compressed stream is half as long as it is: the
    stream then ends before the data it declares."""
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(member)
    b = bytearray(path.read_bytes())
    # The member's central directory entry: its signature, its CRC at 16 and its name at 46.
    sig, name, crc = b"PK\x01\x02", member.encode(), struct.pack("<I", info.CRC)
    entry = -1
    while True:
        entry = b.find(sig, entry + 1)
        if entry < 0:
            raise LookupError(f"{path}: no central directory entry for {member}")
        if b[entry + 46: entry + 46 + len(name)] == name and b[entry + 16: entry + 20] == crc:
            break
    struct.pack_into("<I", b, entry + 20, info.compress_size // 2)
    path.write_bytes(bytes(b))
