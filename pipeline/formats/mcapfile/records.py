"""The bounded MCAP record stream: every record in file order, no size that the file declares trusted.

A cut file (a crashed recorder, a file still being written) ends the stream early and says where;
a damaged one raises CaptureFormatError near the byte at fault.
"""

from __future__ import annotations

import dataclasses
import io
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import lz4.frame
import zstandard
from mcap.exceptions import EndOfFile, InvalidMagic, McapError, RecordLengthLimitExceeded
from mcap.records import Chunk
from mcap.stream_reader import StreamReader, breakup_chunk

from pipeline.errors import CaptureFormatError, one_line

#: Largest decompressed chunk we accept; a chunk's declared size is checked before anything inflates.
MAX_CHUNK_BYTES = 1 << 30


class BoundedFile:
    """Read-only file view whose reads never ask for more bytes than the file has left.

    MCAP strings, chunks and messages carry their own lengths; a plain ``file.read(n)`` allocates
    ``n`` bytes up front, so a damaged length could ask for exabytes. Clamping keeps every
    allocation within the file's size.
    """

    def __init__(self, fh: io.BufferedReader, size: int):
        self._fh = fh
        self._size = size

    def read(self, n: int | None = -1) -> bytes:
        left = max(self._size - self._fh.tell(), 0)
        if n is None or n < 0 or n > left:
            n = left
        return self._fh.read(n)

    def tell(self) -> int:
        return self._fh.tell()

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        return self._fh.seek(offset, whence)

    def seekable(self) -> bool:
        return True


class Damaged(Exception):
    """A record that is not what MCAP says it should be (not a truncation)."""


def inflate(chunk: Chunk) -> bytes:
    """A chunk's records, decompressed in bounded pieces and checked against its declared size and CRC."""
    size = chunk.uncompressed_size
    if size > MAX_CHUNK_BYTES:
        raise Damaged(f"a chunk declares {size} uncompressed bytes (limit {MAX_CHUNK_BYTES})")
    if chunk.compression == "":
        data = chunk.data
    elif chunk.compression == "zstd":
        out = bytearray()
        # Pieces of at most 16 MiB: memory follows what really comes out, not what the chunk claims.
        with zstandard.ZstdDecompressor().stream_reader(chunk.data, read_across_frames=True) as zr:
            while len(out) <= size:
                piece = zr.read(min(1 << 24, size + 1 - len(out)))
                if not piece:
                    break
                out += piece
        data = bytes(out)
    elif chunk.compression == "lz4":
        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size + 1)
    else:
        raise Damaged(f"chunk compression {chunk.compression!r} is not supported")
    if len(data) != size:
        raise Damaged(f"a chunk inflates to {len(data)}{'+' if len(data) > size else ''} bytes, not {size}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise Damaged("a chunk fails its CRC check")
    return data


def _records(stream: BoundedFile, size: int) -> Iterator[Any]:
    """Every record of the file in order, chunks opened in place (the summary is never trusted)."""
    reader = StreamReader(stream, emit_chunks=True, record_size_limit=size)
    for rec in reader.records:
        if isinstance(rec, Chunk):
            plain = dataclasses.replace(rec, compression="", data=inflate(rec))
            try:
                inner = breakup_chunk(plain, validate_crc=False)
            except (McapError, struct.error, ValueError) as exc:
                raise Damaged(f"a chunk's records are damaged ({one_line(exc)})") from None
            yield from inner
        else:
            yield rec


class RecordStream:
    """Every record of one MCAP file in order, chunks opened in place; use it as a context manager.

    Iterating stops early where the file is cut short, with :attr:`ended_early` saying where and
    why (None: the stream reached the end); a file that is not MCAP, or damaged before its end,
    raises CaptureFormatError naming the file and the byte.
    """

    def __init__(self, path: Path):
        self.path = path
        try:
            self.size = path.stat().st_size
            self._fh = open(path, "rb")
        except OSError as exc:
            raise CaptureFormatError(path, f"cannot read ({exc.strerror or exc})") from None
        self.ended_early: str | None = None

    def __enter__(self) -> RecordStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self._fh.close()

    def __iter__(self) -> Iterator[Any]:
        path, size = self.path, self.size
        stream = BoundedFile(self._fh, size)
        it = _records(stream, size)
        while True:
            try:
                rec = next(it)
            except StopIteration:
                return
            except InvalidMagic:
                if stream.tell() <= 8:
                    raise CaptureFormatError(path, "not an MCAP file (no MCAP magic at the start)") from None
                self.ended_early = "the closing magic is damaged"
                return
            except (EndOfFile, RecordLengthLimitExceeded, struct.error) as exc:
                # A cut file, or one still being written (an unclosed chunk declares an absurd length).
                why = "a record runs past the end"
                if isinstance(exc, RecordLengthLimitExceeded):
                    why += f" ({one_line(str(exc), 120)})"
                self.ended_early = f"at byte {stream.tell()} of {size}: {why}"
                return
            except (
                Damaged, McapError, ValueError, zstandard.ZstdError, RuntimeError, OSError,
                IndexError, KeyError, TypeError, OverflowError,
            ) as exc:
                if stream.tell() >= size:  # a cut inside a record can look like bad contents
                    self.ended_early = f"at byte {size}: {one_line(exc, 120)}"
                    return
                raise CaptureFormatError(
                    path, f"damaged MCAP near byte {stream.tell()}: {one_line(exc, 160)}"
                ) from None
            yield rec
