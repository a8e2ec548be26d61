"""Mutation fuzzing of the capture readers: every input ends in a valid Capture or one clean InputError.

Each case takes a real capture file (a *seed*), mutates it with one of :data:`KINDS` (deterministically,
from a NumPy Generator), and reads the result with :func:`pipeline.formats.read_capture` in a child
process under a time bound and a memory bound (:func:`check_one`). The outcome is one of

* ``parsed``: a Capture whose points are finite where valid, whose time is finite, starts at 0 and
  increases, and which saves and loads back equal;
* ``error``: an :class:`~pipeline.errors.InputError` whose one-line message starts with the file;

or a bug (:data:`BUGS`): ``exception`` (any other exception), ``timeout`` (over the time bound),
``memory`` (a peak over ``MEM_BASE + MEM_FACTOR x file size``, or a MemoryError), ``bad-capture``
(a Capture that breaks its contract), ``bad-error`` (an InputError that does not name the file or is
not one line) or ``crash`` (the child died).

``python -m pipeline.fuzz --seconds 180 --seed 0 --json out.json`` runs cases round-robin over the
seeds and kinds until the time is up, prints a table of outcomes per reader and kind, keeps every
bug's input under ``--keep`` and exits 1 if any bug was found.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import math
import multiprocessing
import os
import re
import signal
import struct
import sys
import tempfile
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.config import IngestConfig
from pipeline.errors import InputError

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ROOT / "data" / "samples"
FIXTURES = ROOT / "data" / "fixtures"

FORMATS = ("bvh", "c3d", "trc", "csv", "mcap", "tsv")
TEXT_FORMATS = ("bvh", "trc", "csv", "tsv")
KINDS = (
    "truncate", "flip", "shuffle", "duplicate", "huge_count", "nan_inf", "empty", "wrong_ext", "garbage",
    "encoding",
)
OUTCOMES = ("parsed", "error")
BUGS = ("exception", "timeout", "memory", "bad-capture", "bad-error", "crash")

#: Per-file bounds: wall time, and peak traced allocation MEM_BASE + MEM_FACTOR x the file's size.
TIME_LIMIT_S = 20.0
MEM_BASE = 64 << 20
MEM_FACTOR = 50

#: The readers' config under the fuzzer: C3D's own guards fire well inside the bounds above.
FUZZ_CONFIG = IngestConfig(c3d_timeout_s=8.0, max_memory_mb=1024)


# -- seeds ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Seed:
    name: str
    fmt: str
    data: bytes


def crop_text(data: bytes, fmt: str, frames: int) -> bytes:
    """A real text capture cut to its header and first ``frames`` data lines (BVH: Frames fixed up)."""
    lines = data.splitlines(keepends=True)
    if fmt == "bvh":
        at = next(i for i, ln in enumerate(lines) if ln.lstrip().lower().startswith(b"frame time"))
        head = [re.sub(rb"(Frames:\s*)\d+", rb"\g<1>%d" % frames, ln) for ln in lines[: at + 1]]
        return b"".join(head + lines[at + 1 : at + 1 + frames])
    if fmt == "tsv":
        head = next((i + 1 for i, ln in enumerate(lines[:64]) if ln.lower().startswith(b"frame\t")), 12)
    else:
        head = 6 if fmt in ("trc", "csv") else 0
    return b"".join(lines[: head + frames])


def mcap_seeds(capture: Any, stem: str) -> list[Seed]:
    """Our own capture MCAP of ``capture``, and a foreign one (its Foxglove ``/tf`` channel only)."""
    from pipeline.formats.mcapfile import FRAME_TOPIC, write_capture_mcap

    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / f"{stem}.mcap"
        write_capture_mcap(capture, p)
        own = p.read_bytes()
    foreign = rewrite_mcap(own, drop_topics=(FRAME_TOPIC,), drop_metadata=True)
    return [Seed(f"{stem}.mcap", "mcap", own), Seed(f"{stem}_tf.mcap", "mcap", foreign)]


def default_seeds(full: bool = False, shared: Path | None = None) -> list[Seed]:
    """Seeds from the bundled samples, cropped to a few frames (``full``: the whole files too),
    two MCAPs written from the TRC sample, and with ``shared`` a few small files from that folder."""
    from pipeline.formats import read_capture

    seeds: list[Seed] = []
    # The bundled samples, and the fixtures of the formats no sample covers (data/fixtures).
    for p in sorted(SAMPLES.iterdir()) + (sorted(FIXTURES.iterdir()) if FIXTURES.is_dir() else []):
        fmt = p.suffix.lower().lstrip(".")
        if fmt not in FORMATS:
            continue
        data = p.read_bytes()
        if fmt in TEXT_FORMATS:
            seeds.append(Seed(f"{p.stem}_40.{fmt}", fmt, crop_text(data, fmt, 40)))
            if full:
                seeds.append(Seed(p.name, fmt, data))
        else:
            seeds.append(Seed(p.name, fmt, data))
    with tempfile.TemporaryDirectory() as tmp:
        small = Path(tmp) / "pyomeca_markers_40.trc"
        small.write_bytes(next(s.data for s in seeds if s.name == small.name))
        seeds += mcap_seeds(read_capture(small, IngestConfig()), "pyomeca_markers_40")
    if shared is not None and shared.is_dir():
        for fmt in FORMATS:
            files = sorted(
                p for p in shared.glob(f"{fmt}/**/*.{fmt}")
                if "edge" not in p.parts and p.stat().st_size <= 256 << 10
            )
            seeds += [Seed(f"shared/{p.name}", fmt, p.read_bytes()) for p in files[:6]]
    return seeds


# -- mutations -----------------------------------------------------------------------------------------
_NUMBER = re.compile(rb"(?<![\w.])[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?(?![\w.])")
_NAN_INF = (b"nan", b"NaN", b"inf", b"-inf", b"Infinity", b"-Infinity", b"1e999", b"-1e999", b"1e308", b"NAN")
_HUGE = (b"999999999", b"2147483647", b"2147483648", b"4294967296", b"9223372036854775808", b"1" + b"0" * 40, b"-1")
_BAD_UTF8 = (b"\xff", b"\xfe", b"\xc3\x28", b"\xe2\x82", b"\xed\xa0\x80", b"\xf8\x88\x80\x80\x80", b"\x80", b"\xc0\xaf")
_LATIN1 = "éüßµ°øÅñ"


def _pick(rng: np.random.Generator, seq: Sequence[Any]) -> Any:
    return seq[int(rng.integers(len(seq)))]


def _near_front(rng: np.random.Generator, n: int, front: int = 4096) -> int:
    """A random index below ``n``: half the time anywhere, half the time in the first ``front``."""
    if n <= 0:
        return 0
    return int(rng.integers(n if rng.random() < 0.5 else min(n, front)))


def _replace_numbers(data: bytes, rng: np.random.Generator, values: Sequence[bytes], k: int) -> bytes:
    spans = [m.span() for m in _NUMBER.finditer(data)]
    if not spans:
        return data
    chosen = sorted({_near_front(rng, len(spans), 64) for _ in range(k)}, reverse=True)
    out = bytearray(data)
    for i in chosen:
        a, b = spans[i]
        out[a:b] = _pick(rng, values)
    return bytes(out)


def _lines(data: bytes) -> list[bytes]:
    return data.splitlines(keepends=True) or [data]


def _blocks(data: bytes, size: int) -> list[bytes]:
    return [data[i : i + size] for i in range(0, len(data), size)] or [data]


def _units(data: bytes, fmt: str) -> list[bytes]:
    """Lines for text formats, 512-byte blocks for C3D (MCAP is mutated by messages instead)."""
    return _lines(data) if fmt in TEXT_FORMATS else _blocks(data, 512)


def m_truncate(data: bytes, fmt: str, rng: np.random.Generator) -> bytes:
    return data[: _near_front(rng, len(data))]


def m_flip(data: bytes, fmt: str, rng: np.random.Generator) -> bytes:
    out = bytearray(data)
    for _ in range(int(rng.integers(1, 9))):
        if out:
            out[_near_front(rng, len(out))] ^= int(rng.integers(1, 256))
    return bytes(out)


def m_shuffle(data: bytes, fmt: str, rng: np.random.Generator) -> bytes:
    if fmt == "mcap":
        return rewrite_mcap(data, rng=rng, order="shuffle")
    units = _units(data, fmt)
    if rng.random() < 0.2:
        rng.shuffle(units)
    else:
        a = _near_front(rng, len(units), 12)
        w = int(rng.integers(2, 12))
        window = units[a : a + w]
        rng.shuffle(window)
        units[a : a + w] = window
    return b"".join(units)


def m_duplicate(data: bytes, fmt: str, rng: np.random.Generator) -> bytes:
    if fmt == "mcap":
        return rewrite_mcap(data, rng=rng, order="duplicate")
    units = _units(data, fmt)
    for _ in range(int(rng.integers(1, 4))):
        i = _near_front(rng, len(units), 12)
        units.insert(int(rng.integers(len(units) + 1)) if rng.random() < 0.3 else i, units[i])
    return b"".join(units)


def _huge_text(data: bytes, fmt: str, rng: np.random.Generator) -> bytes:
    big = _pick(rng, _HUGE)
    lines = _lines(data)
    if fmt == "bvh":
        choice = rng.integers(3)
        if choice == 0:
            return re.sub(rb"(Frames:[ \t]*)\S+", rb"\g<1>" + big, data, count=1)
        if choice == 1:
            spans = [m.span(1) for m in re.finditer(rb"CHANNELS[ \t]+(\d+)", data)]
            if spans:
                a, b = _pick(rng, spans)
                return data[:a] + big + data[b:]
        return re.sub(rb"(Frame Time:[ \t]*)\S+", rb"\g<1>" + _pick(rng, (b"1e-300", b"1e300", b"0", b"-1")), data, count=1)
    if fmt == "tsv" and rng.random() < 0.6:
        for i, ln in enumerate(lines[:16]):
            if ln.startswith((b"NO_OF_FRAMES", b"NO_OF_MARKERS", b"FREQUENCY")) and rng.random() < 0.6:
                lines[i] = ln.split(b"\t", 1)[0] + b"\t" + big + b"\n"
        return b"".join(lines)
    if fmt == "trc" and len(lines) > 2 and rng.random() < 0.6:
        sep = b"\t" if b"\t" in lines[1] else (b"," if b"," in lines[1] else None)
        keys = [k.strip().lower() for k in lines[1].split(sep)]
        vals = lines[2].rstrip(b"\r\n").split(sep)
        for key in (b"numframes", b"nummarkers", b"orignumframes"):
            if key in keys and keys.index(key) < len(vals) and rng.random() < 0.6:
                vals[keys.index(key)] = big
        lines[2] = (sep or b" ").join(vals) + b"\n"
        return b"".join(lines)
    # A data row whose frame number or time jumps by a huge amount, or that holds 100 000 cells.
    i = len(lines) - 1 - int(rng.integers(min(len(lines), 20)))
    sep = b"\t" if b"\t" in lines[i] else b","
    cells = lines[i].rstrip(b"\r\n").split(sep)
    if rng.random() < 0.3:
        lines[i] = sep.join(cells) + sep * 100_000 + b"\n"
    else:
        cells[int(rng.integers(min(2, len(cells))))] = big
        lines[i] = sep.join(cells) + b"\n"
    return b"".join(lines)


def _c3d_parts(data: bytes) -> tuple[str, int, dict[str, tuple[int, int]]] | None:
    """``(struct byte order, parameter section offset, {"GROUP:NAME": (offset in file, type)})``."""
    from pipeline.formats.c3dfile import PROCESSORS, _scan_parameters

    if len(data) < 516:
        return None
    at = (data[0] - 1) * 512
    if not 0 <= at <= len(data) - 4:
        return None
    processor = PROCESSORS.get(data[at + 3], "intel")
    section = data[at : at + 255 * 512]
    try:
        _params, where, _issue = _scan_parameters(section, len(section), processor)
    except (struct.error, ValueError, IndexError):
        where = {}
    order = ">" if processor == "mips" else "<"
    return order, at, {k: (at + off, typ) for k, (off, typ) in where.items()}


def _put(out: bytearray, at: int, fmt: str, *values: Any) -> None:
    if 0 <= at and at + struct.calcsize(fmt) <= len(out):
        struct.pack_into(fmt, out, at, *values)


def _huge_c3d(data: bytes, rng: np.random.Generator) -> bytes:
    parts = _c3d_parts(data)
    if parts is None:
        return data + b"\xff" * 512
    order, at, where = parts
    out = bytearray(data)
    targets = ["h_points", "h_analog", "h_frames", "h_data", "param_blocks"] + [
        k for k in ("POINT:USED", "POINT:FRAMES", "ANALOG:USED", "POINT:DATA_START", "POINT:LONG_FRAMES") if k in where
    ]
    for _ in range(int(rng.integers(1, 3))):
        t = _pick(rng, targets)
        big = int(_pick(rng, (65535, 32767, 32768, 1)))
        if t == "h_points":
            _put(out, 2, order + "H", big)
        elif t == "h_analog":
            _put(out, 4, order + "H", big)
        elif t == "h_frames":
            first, last = (1, 65535) if rng.random() < 0.6 else (65535, 1)
            _put(out, 6, order + "2H", first, last)
        elif t == "h_data":
            _put(out, 16, order + "H", big)
        elif t == "param_blocks":
            out[at + 2] = 255
        else:
            off, typ = where[t]
            if typ == 2:
                _put(out, off, order + "h", _pick(rng, (32767, -1, -32768)))
            elif typ == 4:
                _put(out, off, order + "f", _pick(rng, (1e9, 3.4e38, -1.0, 2.0**31)))
            elif typ == 1:
                out[off] = 255
    return bytes(out)


def _mcap_records(data: bytes) -> list[tuple[int, int, int]]:
    """``(offset, opcode, body length)`` of the top-level records of an MCAP image (stops at damage)."""
    recs, pos = [], 8
    while pos + 9 <= len(data):
        op, n = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        recs.append((pos, op, n))
        if pos + 9 + n > len(data):
            break
        pos += 9 + n
    return recs


def _huge_mcap(data: bytes, rng: np.random.Generator) -> bytes:
    choice = int(rng.integers(5))
    if choice == 0:  # a metadata count
        key = _pick(rng, ("n_frames", "n_points"))
        return rewrite_mcap(data, rng=rng, metadata_edit=lambda md: {**md, key: _pick(rng, _HUGE).decode()})
    if choice == 4:  # huge numbers in the messages (stamps, frame numbers, coordinates)
        return rewrite_mcap(data, rng=rng, share=0.2, payload_edit=lambda b: _replace_numbers(b, rng, _HUGE, 3))
    recs = _mcap_records(data)
    if not recs:
        return data
    out = bytearray(data)
    big = int(_pick(rng, (1 << 62, (1 << 64) - 1, 1 << 40, 1 << 31)))
    pos, op, n = _pick(rng, recs)
    if choice == 1:  # a record's length
        struct.pack_into("<Q", out, pos + 1, big)
    elif choice == 2 and any(o == 0x06 for _, o, _ in recs):  # a chunk's uncompressed size or its records' length
        pos, op, n = _pick(rng, [r for r in recs if r[1] == 0x06])
        struct.pack_into("<Q", out, pos + 9 + 16, big)
    elif n >= 4:  # any 32-bit field inside a record's body (string and array lengths)
        struct.pack_into("<I", out, pos + 9 + int(rng.integers(n - 3)), 0x7FFFFFFF)
    return bytes(out)


def m_huge_count(data: bytes, fmt: str, rng: np.random.Generator) -> bytes:
    if fmt == "c3d":
        return _huge_c3d(data, rng)
    if fmt == "mcap":
        return _huge_mcap(data, rng)
    return _huge_text(data, fmt, rng)


def m_nan_inf(data: bytes, fmt: str, rng: np.random.Generator) -> bytes:
    k = int(rng.integers(1, 20))
    if fmt in TEXT_FORMATS:
        return _replace_numbers(data, rng, _NAN_INF, k)
    if fmt == "mcap":
        return rewrite_mcap(data, rng=rng, payload_edit=lambda b: _replace_numbers(b, rng, _NAN_INF, 3), share=0.2,
                            metadata_edit=(lambda md: _nan_meta(md, rng)) if rng.random() < 0.3 else None)
    parts = _c3d_parts(data)
    if parts is None:
        return data
    order, _at, where = parts
    out = bytearray(data)
    bad = (math.nan, math.inf, -math.inf)
    if rng.random() < 0.4:  # header scale and rate, the parameters' scale and rate
        for off in [12, 20] + [where[k][0] for k in ("POINT:SCALE", "POINT:RATE", "ANALOG:RATE") if k in where]:
            if rng.random() < 0.5:
                _put(out, off, order + "f", _pick(rng, bad))
    else:  # the data (4-byte words from the data start)
        start = (struct.unpack_from(order + "H", data, 16)[0] - 1) * 512
        words = (len(data) - start) // 4
        for _ in range(k * 5):
            if start >= 0 and words > 0:
                _put(out, start + 4 * int(rng.integers(words)), order + "f", _pick(rng, bad))
    return bytes(out)


def _nan_meta(md: dict[str, str], rng: np.random.Generator) -> dict[str, str]:
    """Our own MCAP's metadata with a NaN or Inf rate or source scale."""
    try:
        meta = json.loads(md["capture"])
        key = _pick(rng, ("rate_hz", "source"))
        if key == "rate_hz":
            meta["rate_hz"] = _pick(rng, (math.nan, math.inf, -math.inf))
        else:
            meta["source"]["scale_to_m"] = math.nan
        return {**md, "capture": json.dumps(meta)}
    except (KeyError, TypeError, ValueError):
        return md


def m_empty(data: bytes, fmt: str, rng: np.random.Generator) -> bytes:
    return b"" if rng.random() < 0.7 else _pick(rng, (b"\n", b" \n\n", b"\r\n", b"\x00", b"\xef\xbb\xbf"))


def m_garbage(data: bytes, fmt: str, rng: np.random.Generator) -> bytes:
    n = int(rng.integers(1, 65536))
    choice = int(rng.integers(3))
    if choice == 0:  # random bytes
        return rng.bytes(n)
    if choice == 1:  # the seed's magic and header, then random bytes
        head = data[: int(rng.integers(1, min(len(data), 1024) + 1))]
        return head + rng.bytes(n)
    # printable junk: words, numbers and separators on lines
    alphabet = np.frombuffer(b"abcXYZ019.,-+eE \t\t,,,\n\n:{}", dtype=np.uint8)
    return alphabet[rng.integers(len(alphabet), size=n)].tobytes()


def _string_runs(data: bytes, lo: int, hi: int) -> list[tuple[int, int]]:
    return [m.span() for m in re.finditer(rb"[A-Za-z0-9_:]{3,}", data[lo:hi])]


def m_encoding(data: bytes, fmt: str, rng: np.random.Generator) -> bytes:
    if fmt in TEXT_FORMATS:
        choice = int(rng.integers(5))
        if choice in (0, 1):  # UTF-16 with a BOM, either byte order; UTF-8 with a BOM
            text = data.decode("latin-1")
            return text.encode(_pick(rng, ("utf-16", "utf-16-le", "utf-16-be"))) if choice == 0 else (
                "\ufeff".encode("utf-16-be" if rng.random() < 0.5 else "utf-16-le") + text.encode("utf-16-le")
                if rng.random() < 0.3 else b"\xef\xbb\xbf" + data
            )
        out = bytearray(data)
        for _ in range(int(rng.integers(1, 6))):
            at = _near_front(rng, len(out) + 1, 2048)
            if choice == 2:  # latin-1 letters (as latin-1 bytes, i.e. invalid UTF-8)
                out[at:at] = _pick(rng, _LATIN1).encode("latin-1")
            elif choice == 3:  # invalid UTF-8 sequences
                out[at:at] = _pick(rng, _BAD_UTF8)
            else:  # valid UTF-8 letters outside ASCII, and a lone NUL-free control
                out[at:at] = _pick(rng, (_LATIN1 + "\u2028\u0085\x0c\x1b")).encode("utf-8")
        return bytes(out)
    if fmt == "mcap":
        return rewrite_mcap(data, rng=rng, share=0.2, payload_edit=lambda b: _insert_bytes(b, rng, _BAD_UTF8))
    parts = _c3d_parts(data)
    lo, hi = (parts[1], parts[1] + 255 * 512) if parts else (0, min(len(data), 4096))
    runs = _string_runs(data, lo, hi)
    out = bytearray(data)
    for _ in range(int(rng.integers(1, 6))):
        if runs:
            a, b = _pick(rng, runs)
            out[lo + int(rng.integers(a, b))] = _pick(rng, (0xFF, 0xE9, 0xC3, 0x80, 0x00, 0xB5))
    return bytes(out)


def _insert_bytes(data: bytes, rng: np.random.Generator, pieces: Sequence[bytes]) -> bytes:
    at = int(rng.integers(len(data) + 1))
    return data[:at] + _pick(rng, pieces) + data[at:]


MUTATIONS: dict[str, Callable[[bytes, str, np.random.Generator], bytes]] = {
    "truncate": m_truncate,
    "flip": m_flip,
    "shuffle": m_shuffle,
    "duplicate": m_duplicate,
    "huge_count": m_huge_count,
    "nan_inf": m_nan_inf,
    "empty": m_empty,
    "wrong_ext": lambda data, fmt, rng: data,
    "garbage": m_garbage,
    "encoding": m_encoding,
}


def mutate(data: bytes, fmt: str, kind: str, rng: np.random.Generator) -> tuple[bytes, str]:
    """``(mutated bytes, file extension without dot)``; deterministic given ``rng``'s state."""
    out = MUTATIONS[kind](data, fmt, rng)
    if kind == "wrong_ext":
        return out, _pick(rng, [f for f in FORMATS if f != fmt])
    return out, fmt


# -- MCAP rewriting (messages mutated, records and CRCs kept valid) -----------------------------------------
def rewrite_mcap(
    data: bytes,
    *,
    rng: np.random.Generator | None = None,
    payload_edit: Callable[[bytes], bytes] | None = None,
    share: float = 1.0,
    metadata_edit: Callable[[dict[str, str]], dict[str, str]] | None = None,
    order: str | None = None,
    drop_topics: Sequence[str] = (),
    drop_metadata: bool = False,
) -> bytes:
    """Read an MCAP image and write it again, with its messages (a ``share`` of them through
    ``payload_edit``), shuffled or duplicated (``order``), its metadata edited, or topics dropped.
    A seed the mcap library cannot read is returned unchanged."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    try:
        reader = make_reader(io.BytesIO(data))
        messages = list(reader.iter_messages(log_time_order=False))
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        attachments = list(reader.iter_attachments())
    except Exception:  # noqa: BLE001 - whatever the library raises on a seed it cannot read
        return data
    if order == "shuffle" and rng is not None and len(messages) > 1:
        a = int(rng.integers(len(messages) - 1))
        window = messages[a : a + int(rng.integers(2, 40))]
        perm = rng.permutation(len(window))
        messages[a : a + len(window)] = [window[i] for i in perm]
    elif order == "duplicate" and rng is not None and messages:
        for _ in range(int(rng.integers(1, 4))):
            i = int(rng.integers(len(messages)))
            messages.insert(i, messages[i])
    buf = io.BytesIO()
    comp = CompressionType.ZSTD if rng is None else _pick(rng, (CompressionType.NONE, CompressionType.ZSTD, CompressionType.LZ4))
    w = Writer(buf, chunk_size=1 << 16, compression=comp)
    w.start(profile="", library="dsmc fuzz")
    for name, md in metadata:
        if drop_metadata:
            continue
        w.add_metadata(name, metadata_edit(md) if metadata_edit else md)
    for a in attachments:
        w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    for schema, channel, msg in messages:
        if channel.topic in drop_topics:
            continue
        if channel.id not in channels:
            sid = 0
            if schema is not None:
                if schema.id not in schemas:
                    schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                sid = schemas[schema.id]
            channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid, dict(channel.metadata))
        payload = msg.data
        if payload_edit is not None and (rng is None or rng.random() < share):
            payload = payload_edit(payload)
        w.add_message(channels[channel.id], msg.log_time, payload, msg.publish_time, msg.sequence)
    w.finish()
    return buf.getvalue()


# -- one case ------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Outcome:
    kind: str  # one of OUTCOMES or BUGS
    detail: str = ""
    seconds: float = 0.0
    peak_bytes: int = 0

    @property
    def is_bug(self) -> bool:
        return self.kind in BUGS


def capture_problem(cap: Any) -> str | None:
    """Why ``cap`` breaks the Capture contract, or None."""
    from pipeline.canonical import Capture

    if not isinstance(cap, Capture):
        return f"read_capture returned {type(cap).__name__}"
    t_n, p_n = cap.points.shape[:2]
    if t_n < 1 or p_n < 1:
        return f"empty capture {cap.points.shape}"
    if not np.isfinite(cap.points[cap.valid]).all():
        return "non-finite points marked valid"
    if not np.isfinite(cap.time).all() or cap.time[0] != 0 or np.any(np.diff(cap.time) <= 0):
        return "time is not finite, from 0 and increasing"
    if not (math.isfinite(cap.rate_hz) and cap.rate_hz > 0):
        return f"rate {cap.rate_hz}"
    if any(not n for n in cap.point_names):
        return "a blank point name"
    sk = cap.skeleton
    if sk is not None:
        rot = sk.rotations[cap.valid.all(axis=1)]  # a NaN channel is a gap in the points below its joint
        if rot.size and not (np.isfinite(rot).all() and np.allclose(np.linalg.norm(rot, axis=-1), 1.0, atol=1e-6)):
            return "skeleton rotations are not unit quaternions in frames where every point is valid"
        if not np.isfinite(sk.offsets).all():
            return "non-finite skeleton offsets"
    try:
        json.dumps(cap.meta_json(), allow_nan=False).encode("utf-8")
    except (TypeError, ValueError, UnicodeError) as exc:
        return f"capture meta is not strict JSON: {type(exc).__name__}: {str(exc)[:120]}"
    with tempfile.TemporaryDirectory() as tmp:
        try:
            back = Capture.load(cap.save(Path(tmp) / "c.npz"))
        except Exception as exc:  # noqa: BLE001 - any failure to round-trip is the finding
            return f"save/load failed: {type(exc).__name__}: {str(exc)[:120]}"
        if not _same(back, cap):
            return "the capture does not load back equal"
    return None


def _same(a: Any, b: Any) -> bool:
    """``a.equals(b)``, but NaN rotations (a BVH channel that is NaN, in a gap) equal NaN."""
    if a.skeleton is None or b.skeleton is None:
        return bool(a.equals(b))
    sa, sb = a.skeleton, b.skeleton
    return (
        dataclasses.replace(a, skeleton=None).equals(dataclasses.replace(b, skeleton=None))
        and sa.joint_names == sb.joint_names
        and np.array_equal(sa.parents, sb.parents)
        and np.array_equal(sa.offsets, sb.offsets, equal_nan=True)
        and np.array_equal(sa.rotations, sb.rotations, equal_nan=True)
    )


def _where(exc: BaseException) -> str:
    tb = traceback.extract_tb(exc.__traceback__)
    inside = [f for f in tb if "/pipeline/" in f.filename] or tb
    if not inside:
        return ""
    f = inside[-1]
    return f" at {Path(f.filename).name}:{f.lineno} ({f.name})"


def _vm_bytes() -> int | None:
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmSize:"):
                    return int(line.split()[1]) << 10
    except (OSError, ValueError, IndexError):
        pass
    return None


def _child(path: str, cfg: IngestConfig, mem_bound: int, measure: bool, conn: Any) -> None:
    import tracemalloc

    os.setsid()  # its own process group: the parent ends it, and any C3D worker, at once
    try:  # a hard backstop far above the traced bound, so a runaway never takes the machine
        import resource

        vm = _vm_bytes()
        if vm is not None:
            _soft, hard = resource.getrlimit(resource.RLIMIT_AS)
            resource.setrlimit(resource.RLIMIT_AS, (vm + 4 * mem_bound + (2 << 30), hard))
    except (ImportError, ValueError, OSError):
        pass
    from pipeline.formats import read_capture

    t0 = time.perf_counter()
    if measure:
        tracemalloc.start()
    peak = 0
    try:
        cap = read_capture(Path(path), cfg)
        if measure:
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
        why = capture_problem(cap)
        kind, detail = ("bad-capture", why) if why else ("parsed", f"{cap.n_frames}x{cap.n_points}")
    except MemoryError as exc:
        kind, detail = "memory", f"MemoryError{_where(exc)}"
    except InputError as exc:
        msg = str(exc)
        if not msg.startswith(str(path) + ": ") or "\n" in msg or "\r" in msg:
            kind, detail = "bad-error", f"{type(exc).__name__}: {msg[:300]!r}"
        else:
            kind, detail = "error", msg[len(str(path)) + 2 :][:300]
    except BaseException as exc:  # noqa: BLE001 - everything else is the finding
        kind, detail = "exception", f"{type(exc).__name__}: {str(exc)[:200]}{_where(exc)}"
    if measure and tracemalloc.is_tracing():
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    if kind in OUTCOMES and peak > mem_bound:
        kind, detail = "memory", f"peak {peak / 2**20:.1f} MiB over the {mem_bound / 2**20:.1f} MiB bound ({kind}: {detail})"
    conn.send((kind, detail, time.perf_counter() - t0, peak))
    conn.close()


_CTX = multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn")


def check_one(
    path: str | Path, cfg: IngestConfig = FUZZ_CONFIG, timeout_s: float = TIME_LIMIT_S, measure: bool | None = None
) -> Outcome:
    """Read ``path`` in a child process under the time and memory bounds, and classify the outcome.

    ``measure`` (default: every reader but C3D's, whose parsing runs in its own limited process) traces
    the child's allocations with tracemalloc; the bound is ``MEM_BASE + MEM_FACTOR x file size``.
    """
    import pipeline.formats  # noqa: F401 - imported before the fork, so the child's trace holds only the read
    from pipeline.formats import READERS, format_of

    path = Path(path)
    size = path.stat().st_size if path.exists() else 0
    if measure is None:
        measure = path.suffix.lower() != ".c3d"
    try:
        __import__(READERS["." + format_of(path)])
    except InputError:
        pass
    bound = MEM_BASE + MEM_FACTOR * size
    recv, send = _CTX.Pipe(duplex=False)
    t0 = time.perf_counter()
    proc = _CTX.Process(target=_child, args=(str(path), cfg, bound, measure, send), daemon=True)
    proc.start()
    send.close()
    try:
        if recv.poll(timeout_s):
            try:
                kind, detail, secs, peak = recv.recv()
                return Outcome(kind, detail, secs, peak)
            except EOFError:
                pass
            proc.join(5)
            return Outcome("crash", f"the reader's process died (exit {proc.exitcode})", time.perf_counter() - t0)
        return Outcome("timeout", f"no result within {timeout_s:g} s", time.perf_counter() - t0)
    finally:
        if proc.is_alive() or proc.exitcode is None:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                proc.kill()
        proc.join(5)
        recv.close()


def case_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def run_case(seed: Seed, kind: str, rng: np.random.Generator, folder: Path, **kw: Any) -> tuple[Outcome, Path]:
    """Mutate ``seed`` with ``kind``, write it under ``folder`` and check it."""
    data, ext = mutate(seed.data, seed.fmt, kind, rng)
    stem = Path(seed.name).stem.replace("/", "_")
    path = folder / f"{stem}-{kind}.{ext}"
    path.write_bytes(data)
    return check_one(path, **kw), path


# -- the long run --------------------------------------------------------------------------------------
def cases(seeds: Sequence[Seed], kinds: Sequence[str]) -> Iterator[tuple[int, Seed, str]]:
    """Round-robin over every seed and kind, forever."""
    i = 0
    while True:
        for kind in kinds:
            for s in seeds:
                yield i, s, kind
                i += 1


def table(counts: Counter, rows: Sequence[tuple[str, ...]], label: Sequence[str], at: Sequence[int]) -> str:
    """Counts keyed ``(reader, kind, outcome)`` summed per row; ``at``: which key fields a row gives."""
    cols = list(OUTCOMES) + [b for b in BUGS if any(k[-1] == b for k in counts)]
    head = [*label, *cols, "total"]
    body = []
    for r in rows:
        n = [sum(v for k, v in counts.items() if tuple(k[j] for j in at) == r and k[-1] == c) for c in cols]
        if sum(n):
            body.append([*r, *map(str, n), str(sum(n))])
    widths = [max(len(x) for x in col) for col in zip(head, *body, strict=True)]
    fmt = lambda row: "  ".join(c.ljust(w) if j < len(label) else c.rjust(w) for j, (c, w) in enumerate(zip(row, widths, strict=True)))  # noqa: E731
    return "\n".join([fmt(head), fmt(["-" * w for w in widths]), *map(fmt, body)])


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.fuzz", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="how long to run (default 60)")
    ap.add_argument("--seed", type=int, default=0, help="base seed of the mutations (default 0)")
    ap.add_argument("--json", type=Path, help="write counts and bugs here")
    ap.add_argument("--keep", type=Path, default=ROOT / "out" / "fuzz", help="folder for bug inputs (default out/fuzz)")
    ap.add_argument("--kinds", default=",".join(KINDS), help="comma-separated mutation kinds")
    ap.add_argument("--formats", default=",".join(FORMATS), help="comma-separated seed formats")
    ap.add_argument("--shared", type=Path, nargs="?", const=ROOT.parent / "shared" / "data",
                    help="also seed from small files of this folder (default ../shared/data)")
    ap.add_argument("--timeout", type=float, default=TIME_LIMIT_S, help=f"seconds per file (default {TIME_LIMIT_S:g})")
    args = ap.parse_args(argv)
    kinds = [k for k in args.kinds.split(",") if k]
    fmts = [f for f in args.formats.split(",") if f]
    bad = [k for k in kinds if k not in KINDS] + [f for f in fmts if f not in FORMATS]
    if bad:
        ap.error(f"unknown kind or format: {', '.join(bad)}")
    seeds = [s for s in default_seeds(full=True, shared=args.shared) if s.fmt in fmts]
    counts: Counter = Counter()
    bugs: list[dict[str, Any]] = []
    slowest: list[tuple[float, str]] = []
    t_end = time.monotonic() + args.seconds
    n = 0
    with tempfile.TemporaryDirectory(prefix="dsmc-fuzz-") as tmp:
        for i, seed, kind in cases(seeds, kinds):
            if time.monotonic() >= t_end:
                break
            out, path = run_case(seed, kind, case_rng(args.seed, i), Path(tmp), timeout_s=args.timeout)
            reader = path.suffix.lstrip(".")
            counts[(reader, kind, out.kind)] += 1
            slowest = sorted([*slowest, (out.seconds, f"{seed.name} {kind} #{i}")], reverse=True)[:5]
            n += 1
            if out.is_bug:
                args.keep.mkdir(parents=True, exist_ok=True)
                kept = args.keep / f"{i:06d}-{path.name}"
                kept.write_bytes(path.read_bytes())
                bugs.append({"case": i, "seed_file": seed.name, "kind": kind, "reader": reader,
                             "outcome": out.kind, "detail": out.detail, "file": str(kept)})
                print(f"BUG {out.kind} #{i} {seed.name} {kind} -> {kept}: {out.detail}", file=sys.stderr)
            path.unlink()
    by_reader = sorted({k[0] for k in counts})
    print(f"{n} cases in {args.seconds:g} s from {len(seeds)} seeds (seed {args.seed}); bugs: {len(bugs)}\n")
    print(table(counts, [(r,) for r in by_reader], ["reader"], [0]) + "\n")
    print(table(counts, [(k,) for k in kinds], ["kind"], [1]) + "\n")
    print(table(counts, [(r, k) for r in by_reader for k in kinds], ["reader", "kind"], [0, 1]))
    print("\nslowest: " + "; ".join(f"{s:.2f} s {what}" for s, what in slowest))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({
            "seed": args.seed, "seconds": args.seconds, "cases": n, "seeds": [s.name for s in seeds],
            "counts": [{"reader": r, "kind": k, "outcome": o, "n": c} for (r, k, o), c in sorted(counts.items())],
            "bugs": bugs,
        }, indent=1))
    return 1 if bugs else 0


if __name__ == "__main__":
    sys.exit(main())
