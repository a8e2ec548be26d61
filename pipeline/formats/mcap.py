"""MCAP captures: ROS 1/2 and Foxglove poses, points and transforms in; our own lossless capture MCAP out.

Also tracking results out (:func:`write_track_mcap`): simulated bodies, paths and targets for Foxglove Studio.
"""

# Absolute imports: `import mcap` below is the top-level mcap library, never this module
# (pipeline.formats.mcap is only reachable under its package name).
from __future__ import annotations

import dataclasses
import heapq
import importlib.metadata
import io
import json
import math
import re
import struct
import zlib
from array import array
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import lz4.frame
import numpy as np
import zstandard
from mcap.exceptions import EndOfFile, InvalidMagic, McapError, RecordLengthLimitExceeded
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, DataEnd, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from pipeline import __version__ as _PIPELINE_VERSION
from pipeline.config import IngestConfig
from pipeline.errors import CaptureFormatError, SchemaError
from pipeline.formats._common import (
    estimate_rate,
    make_capture,
    resolve_rate,
    resolve_units,
    resolve_up,
    to_canonical,
)
from pipeline.types import CAPTURE_SCHEMA, CAPTURE_SCHEMA_VERSION, Capture, Skeleton, Source, write_atomic

#: Our own capture MCAP: the metadata record's ``schema`` and ``schema_version`` (checked on read).
MCAP_SCHEMA = "dsmc.capture.mcap"
MCAP_SCHEMA_VERSION = 1
#: Name of the metadata record that holds the capture's JSON meta (``Capture.meta_json()``).
META_RECORD = "dsmc.capture"
#: JSON schema name, topic and attachment names of our lossless per-frame channel.
FRAME_SCHEMA = "dsmc.CaptureFrame"
FRAME_TOPIC = "/dsmc/capture"
SKELETON_ATTACHMENTS = ("parents", "offsets", "rotations")
#: Topic of the Foxglove ``FrameTransforms`` channel that lets Foxglove's 3D panel show the points.
TF_TOPIC = "/tf"

#: Largest decompressed chunk we accept; a chunk's declared size is checked before anything inflates.
MAX_CHUNK_BYTES = 1 << 30

_NS = 1_000_000_000
_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1
_MAX_LISTED = 12

#: schema name (ROS 2 names without ``/msg/``) -> what its messages hold.
_ROS_KINDS = {
    "geometry_msgs/PoseStamped": "pose",
    "geometry_msgs/PointStamped": "point",
    "geometry_msgs/TransformStamped": "transform",
    "tf2_msgs/TFMessage": "transforms",
}
_FOXGLOVE_KINDS = {
    "foxglove.PoseInFrame": "pose",
    "foxglove.PosesInFrame": "poses",
    "foxglove.Point3InFrame": "point",
    "foxglove.FrameTransform": "transform",
    "foxglove.FrameTransforms": "transforms",
}
#: ROS 1 md5sums of the standard definitions; a channel that declares another one is a different type.
_ROS1_MD5 = {
    "geometry_msgs/PoseStamped": "d3812c3cbc69362b77dc0b19b345f8f5",
    "geometry_msgs/PointStamped": "c63aecb41bfdfd6b7e1fac37c7cbe7bf",
    "geometry_msgs/TransformStamped": "b5764a33bfeb3588febc2682852579b0",
    "tf2_msgs/TFMessage": "94810edda583a504dfda3829e70d7eec",
}
#: The standard ROS 2 definitions of the supported types and what they use: type -> (field type, name).
_F64 = "float64"
_ROS2_DEFS: dict[str, tuple[tuple[str, str], ...]] = {
    "builtin_interfaces/Time": (("int32", "sec"), ("uint32", "nanosec")),
    "std_msgs/Header": (("builtin_interfaces/Time", "stamp"), ("string", "frame_id")),
    "geometry_msgs/Point": ((_F64, "x"), (_F64, "y"), (_F64, "z")),
    "geometry_msgs/Vector3": ((_F64, "x"), (_F64, "y"), (_F64, "z")),
    "geometry_msgs/Quaternion": ((_F64, "x"), (_F64, "y"), (_F64, "z"), (_F64, "w")),
    "geometry_msgs/Pose": (("geometry_msgs/Point", "position"), ("geometry_msgs/Quaternion", "orientation")),
    "geometry_msgs/Transform": (("geometry_msgs/Vector3", "translation"), ("geometry_msgs/Quaternion", "rotation")),
    "geometry_msgs/PoseStamped": (("std_msgs/Header", "header"), ("geometry_msgs/Pose", "pose")),
    "geometry_msgs/PointStamped": (("std_msgs/Header", "header"), ("geometry_msgs/Point", "point")),
    "geometry_msgs/TransformStamped": (
        ("std_msgs/Header", "header"), ("string", "child_frame_id"), ("geometry_msgs/Transform", "transform"),
    ),
    "tf2_msgs/TFMessage": (("geometry_msgs/TransformStamped[]", "transforms"),),
}
_PRIMITIVES = {
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
}
SUPPORTED = (
    "ROS 1/2 geometry_msgs PoseStamped, PointStamped, TransformStamped, tf2_msgs TFMessage; "
    "Foxglove PoseInFrame, PosesInFrame, Point3InFrame, FrameTransform(s) in JSON or protobuf"
)


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "?"


def _one_line(exc: BaseException | str, limit: int = 200) -> str:
    text = exc if isinstance(exc, str) else (f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__)
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _listing(items: list[str]) -> str:
    shown = ", ".join(items[:_MAX_LISTED])
    return shown + (f", ... ({len(items) - _MAX_LISTED} more)" if len(items) > _MAX_LISTED else "")


# ---------------------------------------------------------------------------------------------
# Record stream: bounded reads and bounded decompression
# ---------------------------------------------------------------------------------------------
class _BoundedFile:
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


class _Damaged(Exception):
    """A record that is not what MCAP says it should be (not a truncation)."""


def _inflate(chunk: Chunk) -> bytes:
    """A chunk's records, decompressed in bounded pieces and checked against its declared size and CRC."""
    size = chunk.uncompressed_size
    if size > MAX_CHUNK_BYTES:
        raise _Damaged(f"a chunk declares {size} uncompressed bytes (limit {MAX_CHUNK_BYTES})")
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
        raise _Damaged(f"chunk compression {chunk.compression!r} is not supported")
    if len(data) != size:
        raise _Damaged(f"a chunk inflates to {len(data)}{'+' if len(data) > size else ''} bytes, not {size}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Damaged("a chunk fails its CRC check")
    return data


def _records(stream: _BoundedFile, size: int) -> Iterator[Any]:
    """Every record of the file in order, chunks opened in place (the summary is never trusted)."""
    reader = StreamReader(stream, emit_chunks=True, record_size_limit=size)
    for rec in reader.records:
        if isinstance(rec, Chunk):
            plain = dataclasses.replace(rec, compression="", data=_inflate(rec))
            try:
                inner = breakup_chunk(plain, validate_crc=False)
            except (McapError, struct.error, ValueError) as exc:
                raise _Damaged(f"a chunk's records are damaged ({_one_line(exc)})") from None
            yield from inner
        else:
            yield rec


# ---------------------------------------------------------------------------------------------
# Message decoders: each turns one message into samples
# ---------------------------------------------------------------------------------------------
# A point sample: ("P", index or None, frame_id, stamp_ns, x, y, z)
# A transform sample: ("T", child_frame_id, parent_frame_id, stamp_ns, tx, ty, tz, qx, qy, qz, qw)
Sample = tuple


def _num(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(f"expected a number, got {type(v).__name__}")
    return float(v)


def _text(v: Any) -> str:
    if not isinstance(v, str):
        raise TypeError(f"expected a string, got {type(v).__name__}")
    return v


def _xyz(v: Any) -> tuple[float, float, float]:
    return _num(v.x), _num(v.y), _num(v.z)


def _xyzw(v: Any) -> tuple[float, float, float, float]:
    return _num(v.x), _num(v.y), _num(v.z), _num(v.w)


def _ros_stamp(header: Any) -> int:
    return int(header.stamp.sec) * _NS + int(header.stamp.nanosec)


def _fox_stamp(ts: Any) -> int:
    if ts is None:  # no timestamp at all: the log time stands in, as for a zero stamp
        return 0
    if hasattr(ts, "seconds"):  # protobuf google.protobuf.Timestamp
        return int(ts.seconds) * _NS + int(ts.nanos)
    return int(ts.sec) * _NS + int(ts.nsec)  # Foxglove JSON time


def _ros_samples(kind: str, m: Any) -> list[Sample]:
    """Samples of a decoded ROS 2 message (or our ROS 1 decoder's namespaces, which share its shape)."""
    if kind == "pose":
        return [("P", None, _text(m.header.frame_id), _ros_stamp(m.header), *_xyz(m.pose.position))]
    if kind == "point":
        return [("P", None, _text(m.header.frame_id), _ros_stamp(m.header), *_xyz(m.point))]
    items = [m] if kind == "transform" else list(m.transforms)
    return [
        (
            "T", _text(t.child_frame_id), _text(t.header.frame_id), _ros_stamp(t.header),
            *_xyz(t.transform.translation), *_xyzw(t.transform.rotation),
        )
        for t in items
    ]


def _fox_samples(kind: str, m: Any) -> list[Sample]:
    """Samples of a decoded Foxglove message (JSON as namespaces, or protobuf)."""
    if kind == "pose":
        return [("P", None, _text(m.frame_id), _fox_stamp(getattr(m, "timestamp", None)), *_xyz(m.pose.position))]
    if kind == "point":
        return [("P", None, _text(m.frame_id), _fox_stamp(getattr(m, "timestamp", None)), *_xyz(m.point))]
    if kind == "poses":
        stamp, frame = _fox_stamp(getattr(m, "timestamp", None)), _text(m.frame_id)
        return [("P", i, frame, stamp, *_xyz(p.position)) for i, p in enumerate(m.poses)]
    items = [m] if kind == "transform" else list(m.transforms)
    return [
        (
            "T", _text(t.child_frame_id), _text(t.parent_frame_id), _fox_stamp(getattr(t, "timestamp", None)),
            *_xyz(t.translation), *_xyzw(t.rotation),
        )
        for t in items
    ]


class _Ros1:
    """Decoder of the four standard ROS 1 types (little-endian, unpadded), exact-length checked.

    We decode these few fixed layouts ourselves: mcap-ros1-support generates and imports Python code
    from the file's message definition, which we will not do for untrusted files.
    """

    _I = struct.Struct("<I")
    _HDR = struct.Struct("<III")  # seq, stamp.secs, stamp.nsecs
    _D3 = struct.Struct("<3d")
    _D7 = struct.Struct("<7d")
    _MIN_TRANSFORM = 12 + 4 + 4 + 56  # header, two empty strings, 7 float64

    def __init__(self, data: bytes):
        self.b = data
        self.o = 0

    def _take(self, st: struct.Struct) -> tuple:
        v = st.unpack_from(self.b, self.o)
        self.o += st.size
        return v

    def _string(self) -> str:
        (n,) = self._take(self._I)
        if n > len(self.b) - self.o:
            raise ValueError("a string runs past the message")
        s = self.b[self.o : self.o + n].decode("utf-8")
        self.o += n
        return s

    def _header(self) -> SimpleNamespace:
        _, secs, nsecs = self._take(self._HDR)
        frame = self._string()
        return SimpleNamespace(stamp=SimpleNamespace(sec=secs, nanosec=nsecs), frame_id=frame)

    def _vec(self, st: struct.Struct) -> SimpleNamespace:
        v = self._take(st)
        return SimpleNamespace(**dict(zip("xyzw", v, strict=False)))

    def _transform_stamped(self) -> SimpleNamespace:
        header = self._header()
        child = self._string()
        t = self._take(self._D7)
        return SimpleNamespace(
            header=header,
            child_frame_id=child,
            transform=SimpleNamespace(
                translation=SimpleNamespace(x=t[0], y=t[1], z=t[2]),
                rotation=SimpleNamespace(x=t[3], y=t[4], z=t[5], w=t[6]),
            ),
        )

    def decode(self, kind: str) -> SimpleNamespace:
        if kind == "pose":
            header = self._header()
            v = self._take(self._D7)
            m = SimpleNamespace(header=header, pose=SimpleNamespace(position=SimpleNamespace(x=v[0], y=v[1], z=v[2])))
        elif kind == "point":
            m = SimpleNamespace(header=self._header(), point=self._vec(self._D3))
        elif kind == "transform":
            m = self._transform_stamped()
        else:
            (n,) = self._take(self._I)
            if n * self._MIN_TRANSFORM > len(self.b) - self.o:  # never loop on a count the bytes cannot hold
                raise ValueError(f"{n} transforms cannot fit in {len(self.b) - self.o} bytes")
            m = SimpleNamespace(transforms=[self._transform_stamped() for _ in range(n)])
        if self.o != len(self.b):
            raise ValueError(f"{len(self.b) - self.o} bytes left over: not the standard definition")
        return m


def _ros2_type(typ: str, pkg: str) -> str:
    base, bracket, rest = typ.partition("[")
    base = base.replace("/msg/", "/")
    if base == "Header":
        base = "std_msgs/Header"
    elif "/" not in base and base not in _PRIMITIVES:
        base = f"{pkg}/{base}"
    return base + bracket + rest


def _ros2_definition_mismatch(name: str, text: str) -> str | None:
    """Why a ROS 2 message definition is not the standard one for ``name`` (None: it is).

    mcap-ros2-support decodes with whatever definition the file carries, and a byte array read past
    the end comes back empty rather than failing: a definition such as ``Foo[2000000000]`` of
    ``uint8[1]`` makes it build two billion objects from a 4-byte message. The supported types are
    checked field by field first, so that every element it reads must cost bytes.
    """
    sections = re.split(r"^={10,}\s*$", text, flags=re.MULTILINE)
    found: dict[str, tuple[tuple[str, str], ...]] = {}
    for k, sec in enumerate(sections):
        lines = [ln.split("#", 1)[0].strip() for ln in sec.splitlines()]
        lines = [ln for ln in lines if ln]
        if k == 0:
            typ = name
        elif lines and lines[0].startswith("MSG:"):
            typ = lines.pop(0)[4:].strip().replace("/msg/", "/")
        else:
            return "a dependency section without its MSG: line"
        pkg = typ.split("/", 1)[0]
        fields = []
        for ln in lines:
            parts = ln.split()
            if len(parts) < 2:
                return f"unreadable line {ln[:40]!r}"
            if "=" in ln:
                continue  # a constant (TYPE NAME=value) is not a field
            fields.append((_ros2_type(parts[0], pkg), parts[1]))
        found[typ] = tuple(fields)
    todo, seen = [name], set()
    while todo:
        typ = todo.pop()
        if typ in seen:
            continue
        seen.add(typ)
        want = _ROS2_DEFS[typ]
        if found.get(typ) != want:
            return f"{typ} is not the standard definition"
        todo.extend(t.split("[", 1)[0] for t, _ in want if t.split("[", 1)[0] in _ROS2_DEFS)
    return None


def _json_namespace(data: bytes) -> Any:
    return json.loads(data, object_hook=lambda d: SimpleNamespace(**d))


@dataclasses.dataclass
class _Channel:
    """One channel we decode: its topic, what it holds and how to turn a message into samples."""

    topic: str
    schema: str
    encoding: str
    kind: str
    decode: Callable[[bytes], list[Sample]]
    library: str
    static: bool
    messages: int = 0
    failed: int = 0
    first_error: str = ""


def _is_static_topic(topic: str) -> bool:
    return topic.rstrip("/").rsplit("/", 1)[-1] == "tf_static"


def _make_channel(channel: Channel, schema: Schema | None) -> _Channel | str:
    """A decoder for a supported channel, or the reason (one line) why it is not one."""
    enc = channel.message_encoding
    if schema is None:
        return f"no schema ({enc or 'no encoding'})"
    label = f"{schema.name} ({enc})"
    static = _is_static_topic(channel.topic)
    if enc == "cdr" and schema.encoding == "ros2msg":
        std = schema.name.replace("/msg/", "/")
        kind = _ROS_KINDS.get(std)
        if kind is None:
            return label
        try:
            mismatch = _ros2_definition_mismatch(std, schema.data.decode("utf-8"))
        except UnicodeDecodeError:
            mismatch = "the message definition is not UTF-8 text"
        if mismatch:
            return f"{label}: {mismatch}"
        try:
            from mcap_ros2.decoder import DecoderFactory

            ros2 = DecoderFactory().decoder_for(enc, schema)
        except Exception as exc:  # the file's message definition did not parse
            return f"{label}: bad message definition ({_one_line(exc, 80)})"
        if ros2 is None:
            return label
        return _Channel(
            channel.topic, schema.name, enc, kind, lambda b: _ros_samples(kind, ros2(b)),
            f"mcap-ros2-support {_version('mcap-ros2-support')}", static,
        )
    if enc == "ros1" and schema.encoding == "ros1msg":
        kind = _ROS_KINDS.get(schema.name)
        if kind is None:
            return label
        md5 = channel.metadata.get("md5sum", "")
        if md5 not in ("", "*", _ROS1_MD5[schema.name]):
            return f"{label}: md5sum {md5} is not the standard definition's"
        return _Channel(
            channel.topic, schema.name, enc, kind, lambda b: _ros_samples(kind, _Ros1(b).decode(kind)),
            "built-in ROS 1 decoder", static,
        )
    kind = _FOXGLOVE_KINDS.get(schema.name)
    if kind is None:
        return label
    if enc == "json":
        return _Channel(
            channel.topic, schema.name, enc, kind, lambda b: _fox_samples(kind, _json_namespace(b)), "json", static
        )
    if enc == "protobuf" and schema.encoding == "protobuf":
        try:
            from mcap_protobuf.decoder import DecoderFactory as ProtoFactory
        except ImportError:
            return f"{label}: needs the protobuf and mcap-protobuf-support packages"
        try:
            proto = ProtoFactory().decoder_for(enc, schema)
        except Exception as exc:  # the file's FileDescriptorSet did not load
            return f"{label}: bad protobuf schema ({_one_line(exc, 80)})"
        if proto is None:
            return label
        return _Channel(
            channel.topic, schema.name, enc, kind, lambda b: _fox_samples(kind, proto(b)),
            f"protobuf {_version('protobuf')}", static,
        )
    return label


# ---------------------------------------------------------------------------------------------
# Sample tracks
# ---------------------------------------------------------------------------------------------
def _frame_name(frame_id: str) -> str:
    # tf2 drops a leading slash ("/world" and "world" are one frame).
    return frame_id.lstrip("/")


class _Track:
    """Samples of one output point (a pose topic, one index of a PosesInFrame, or a TF child frame).

    ``values`` holds 3 floats per sample (a point in its frame, metres) or 7 (a transform's
    translation and rotation quaternion x, y, z, w, parent -> child).
    """

    def __init__(self, name: str, is_frame: bool, order: int):
        self.name = name
        self.is_frame = is_frame
        self.order = order
        self.topics: dict[str, None] = {}
        self.stamps = array("q")
        self.frames = array("l")  # index into _Scan.frame_names: parent (transforms) or frame_id (points)
        self.values = array("d")
        self.static = array("b")

    # filled by _finish_tracks: sorted unique stamps (n,) ns, values (n, 3 or 7), the one frame, static or not
    stamp_ns: np.ndarray
    vals: np.ndarray
    frame: str
    is_static: bool


@dataclasses.dataclass
class _Scan:
    """What one pass over the file found."""

    size: int
    profile: str = ""
    library: str = ""
    schemas: dict[int, Schema] = dataclasses.field(default_factory=dict)
    channels: dict[int, Channel] = dataclasses.field(default_factory=dict)
    decoders: dict[int, _Channel | str] = dataclasses.field(default_factory=dict)
    counts: Counter = dataclasses.field(default_factory=Counter)
    orphans: int = 0
    tracks: dict[tuple[bool, str], _Track] = dataclasses.field(default_factory=dict)
    frame_ids: dict[str, int] = dataclasses.field(default_factory=dict)
    frame_names: list[str] = dataclasses.field(default_factory=list)
    log_time_used: int = 0
    samples: int = 0
    data_end: bool = False
    ended_early: str | None = None
    own_meta: dict[str, str] | None = None
    own_frames: list[bytes] = dataclasses.field(default_factory=list)
    own_channel: bool = False
    attachments: dict[str, bytes] = dataclasses.field(default_factory=dict)

    @property
    def own(self) -> bool:
        return self.own_meta is not None or self.own_channel

    def frame_index(self, frame_id: str) -> int:
        name = _frame_name(frame_id)
        i = self.frame_ids.get(name)
        if i is None:
            i = self.frame_ids[name] = len(self.frame_names)
            self.frame_names.append(name)
        return i

    def track(self, name: str, is_frame: bool) -> _Track:
        key = (is_frame, name)
        tr = self.tracks.get(key)
        if tr is None:
            tr = self.tracks[key] = _Track(name, is_frame, len(self.tracks))
        return tr

    def on_message(self, msg: Message) -> None:
        ch = self.channels.get(msg.channel_id)
        if ch is None:
            self.orphans += 1
            return
        self.counts[msg.channel_id] += 1
        dec = self.decoders.get(msg.channel_id)
        if dec is None:
            schema = self.schemas.get(ch.schema_id) if ch.schema_id else None
            if schema is not None and schema.name == FRAME_SCHEMA and ch.message_encoding == "json":
                dec = "own"
                self.own_channel = True
            else:
                dec = _make_channel(ch, schema)
            self.decoders[msg.channel_id] = dec
        if dec == "own":
            self.own_frames.append(msg.data)
            return
        if isinstance(dec, str) or self.own:
            return  # unsupported; or our own file, whose other channels (the /tf view) are not needed
        dec.messages += 1
        try:
            samples = dec.decode(msg.data)
            # No header stamp (zero): the log time is the best clock we have.
            stamps = [s[3] or msg.log_time for s in samples]
            if any(not _INT64_MIN <= t <= _INT64_MAX for t in stamps):
                raise OverflowError("a time stamp is out of the int64 nanosecond range")
        except Exception as exc:  # any decoder failure (CDR, protobuf, JSON, layout) is this message's fault
            dec.failed += 1
            if not dec.first_error:
                dec.first_error = _one_line(exc, 120)
            return
        for s, stamp in zip(samples, stamps, strict=True):
            self.log_time_used += s[3] == 0
            self.samples += 1
            if s[0] == "T":
                tr = self.track(_frame_name(s[1]), True)
                tr.frames.append(self.frame_index(s[2]))
                tr.values.extend(s[4:11])
            else:
                name = dec.topic if s[1] is None else f"{dec.topic}[{s[1]}]"
                tr = self.track(name, False)
                tr.frames.append(self.frame_index(s[2]))
                tr.values.extend(s[4:7])
            tr.topics[dec.topic] = None
            tr.stamps.append(stamp)
            tr.static.append(dec.static)


def _scan(path: Path) -> _Scan:
    """One linear pass: schemas, channels, decoded samples, our metadata; faults become one line."""
    try:
        size = path.stat().st_size
        fh = open(path, "rb")
    except OSError as exc:
        raise CaptureFormatError(path, f"cannot read ({exc.strerror or exc})") from None
    scan = _Scan(size=size)
    with fh:
        stream = _BoundedFile(fh, size)
        it = _records(stream, size)
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except InvalidMagic:
                if stream.tell() <= 8:
                    raise CaptureFormatError(path, "not an MCAP file (no MCAP magic at the start)") from None
                scan.ended_early = "the closing magic is damaged"
                break
            except (EndOfFile, RecordLengthLimitExceeded, struct.error) as exc:
                # A cut file, or one still being written (an unclosed chunk declares an absurd length).
                why = "a record runs past the end"
                if isinstance(exc, RecordLengthLimitExceeded):
                    why += f" ({_one_line(str(exc), 120)})"
                scan.ended_early = f"at byte {stream.tell()} of {size}: {why}"
                break
            except (
                _Damaged, McapError, ValueError, zstandard.ZstdError, RuntimeError, OSError,
                IndexError, KeyError, TypeError, OverflowError,
            ) as exc:
                if stream.tell() >= size:  # a cut inside a record can look like bad contents
                    scan.ended_early = f"at byte {size}: {_one_line(exc, 120)}"
                    break
                raise CaptureFormatError(
                    path, f"damaged MCAP near byte {stream.tell()}: {_one_line(exc, 160)}"
                ) from None
            if isinstance(rec, Message):
                scan.on_message(rec)
            elif isinstance(rec, Schema):
                scan.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                scan.channels[rec.id] = rec
            elif isinstance(rec, Header):
                scan.profile, scan.library = rec.profile, rec.library
            elif isinstance(rec, Metadata) and rec.name == META_RECORD:
                scan.own_meta = dict(rec.metadata)
            elif isinstance(rec, Attachment) and rec.name.startswith("dsmc/"):
                scan.attachments[rec.name] = rec.data
            elif isinstance(rec, DataEnd):
                scan.data_end = True
    return scan


# ---------------------------------------------------------------------------------------------
# Foreign files: tracks -> timeline -> composed positions
# ---------------------------------------------------------------------------------------------
def _quat_matrices(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(T, 4)`` quaternions ``(x, y, z, w)`` -> ``(T, 3, 3)`` rotations and ``(T,)`` usable flags.

    A zero-length or non-finite quaternion is unusable (tf2 rejects them too); others are normalised.
    """
    n = np.linalg.norm(q, axis=1)
    ok = np.isfinite(n) & (n > 1e-12)
    qn = np.where(ok[:, None], q / np.where(ok, n, 1.0)[:, None], np.array([0.0, 0.0, 0.0, 1.0]))
    x, y, z, w = qn.T
    r = np.empty((q.shape[0], 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - z * w)
    r[:, 0, 2] = 2 * (x * z + y * w)
    r[:, 1, 0] = 2 * (x * y + z * w)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - x * w)
    r[:, 2, 0] = 2 * (x * z - y * w)
    r[:, 2, 1] = 2 * (y * z + x * w)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r, ok


class _Cycle(Exception):
    pass


class _Composer:
    """Transforms of every TF child frame on one timeline, composed to each chain's root.

    ``world(f)`` is ``(R, p, ok)``: ``(T, 3, 3)``, ``(T, 3)`` metres and ``(T,)`` bool, the pose of
    frame ``f`` in its root frame, usable where every link of the chain has a sample at that exact
    stamp (static links: always). None means ``f`` is a root (identity).
    """

    def __init__(self, timeline: np.ndarray, frames: dict[str, _Track]):
        self.tl = timeline
        self.frames = frames
        self.parent = {name: tr.frame for name, tr in frames.items()}
        self.memo: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def dense(self, tr: _Track, width: int) -> tuple[np.ndarray, np.ndarray]:
        """A track's first ``width`` values on the timeline ``(T, width)`` (NaN where no sample) and ``(T,)`` presence."""
        t = self.tl.shape[0]
        if tr.is_static:
            return np.broadcast_to(tr.vals[-1, :width], (t, width)).copy(), np.ones(t, dtype=bool)
        out = np.full((t, width), np.nan)
        has = np.zeros(t, dtype=bool)
        idx = np.searchsorted(self.tl, tr.stamp_ns)
        hit = idx < t
        hit[hit] = self.tl[idx[hit]] == tr.stamp_ns[hit]
        out[idx[hit]] = tr.vals[hit, :width]
        has[idx[hit]] = True
        return out, has

    def root(self, frame: str) -> str:
        seen = set()
        while frame in self.parent:
            if frame in seen:
                raise _Cycle(frame)
            seen.add(frame)
            frame = self.parent[frame]
        return frame

    def world(self, frame: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        if frame not in self.parent:
            return None
        path, cur, seen = [], frame, set()
        while cur in self.parent and cur not in self.memo:
            if cur in seen:
                raise _Cycle(cur)
            seen.add(cur)
            path.append(cur)
            cur = self.parent[cur]
        base = self.memo.get(cur)
        for f in reversed(path):
            local, has = self.dense(self.frames[f], 7)
            rot, qok = _quat_matrices(local[:, 3:])
            if base is None:
                w = (rot, local[:, :3], has & qok)
            else:
                rp, pp, okp = base
                w = (rp @ rot, np.einsum("tij,tj->ti", rp, local[:, :3]) + pp, okp & has & qok)
            self.memo[f] = w
            base = w
        return self.memo[frame]


def _finish_tracks(scan: _Scan, warnings: list[str]) -> None:
    """Sort each track by stamp, keep one sample per stamp and one parent frame per track."""
    dup_total, reparented = 0, []
    for tr in scan.tracks.values():
        width = 7 if tr.is_frame else 3
        st = np.frombuffer(tr.stamps, dtype=np.int64)
        fr = np.frombuffer(tr.frames, dtype=np.dtype(tr.frames.typecode))
        vals = np.frombuffer(tr.values, dtype=np.float64).reshape(-1, width)
        static = np.frombuffer(tr.static, dtype=np.int8).astype(bool)
        # One parent per child frame (or one frame per topic): the most common, as tf2 would not
        # reparent a frame mid-recording; the rest are dropped and reported.
        ids, counts = np.unique(fr, return_counts=True)
        best = int(ids[np.argmax(counts)]) if ids.size > 1 else int(ids[0])
        if ids.size > 1:
            keep = fr == best
            reparented.append(f"{tr.name} ({int((~keep).sum())} samples)")
            st, vals, static = st[keep], vals[keep], static[keep]
        order = np.argsort(st, kind="stable")
        st, vals, static = st[order], vals[order], static[order]
        last = np.ones(st.shape[0], dtype=bool)
        last[:-1] = st[1:] != st[:-1]  # the last sample in file order wins at a repeated stamp
        dup_total += int((~last).sum())
        tr.stamp_ns, tr.vals = st[last], vals[last]
        tr.frame = scan.frame_names[best]
        tr.is_static = bool(tr.is_frame and static.all())
    if dup_total:
        warnings.append(f"{dup_total} samples repeat a stamp already seen for their point; the last one was kept")
    if reparented:
        warnings.append(
            "samples in a frame other than their point's usual one were dropped: " + _listing(reparented)
        )


def _select(path: Path, scan: _Scan, cfg: IngestConfig) -> list[_Track]:
    tracks = sorted(scan.tracks.values(), key=lambda tr: tr.order)
    if not cfg.mcap_topics:
        return tracks
    wanted = {w.lstrip("/"): w for w in cfg.mcap_topics}
    chosen, matched = [], set()
    for tr in tracks:
        keys = {tr.name.lstrip("/"), *(t.lstrip("/") for t in tr.topics)}
        hit = keys & wanted.keys()
        if hit:
            chosen.append(tr)
            matched |= hit
    missing = [wanted[k] for k in wanted if k not in matched]
    if missing:
        topics = sorted({t for tr in tracks for t in tr.topics})
        frames = [tr.name for tr in tracks if tr.is_frame]
        raise CaptureFormatError(
            path,
            f"ingest.mcap_topics names {_listing(missing)}, not in the file; "
            f"topics: {_listing(topics) or 'none'}; frames: {_listing(frames) or 'none'}",
        )
    return chosen


def _no_data_error(path: Path, scan: _Scan) -> CaptureFormatError:
    found = []
    for cid, ch in sorted(scan.channels.items()):
        dec = scan.decoders.get(cid)
        schema = scan.schemas.get(ch.schema_id) if ch.schema_id else None
        what = dec if isinstance(dec, str) else (f"{schema.name} ({ch.message_encoding})" if schema else "no schema")
        found.append(f"{ch.topic} [{what}, {scan.counts[cid]} msgs]")
    usable = [d for d in scan.decoders.values() if isinstance(d, _Channel)]
    failed = [d for d in usable if d.failed]
    if failed:
        d = failed[0]
        reason = f"no message on the supported topics could be decoded ({d.topic}: {d.first_error})"
    elif usable:
        reason = "the supported topics hold no samples"
    else:
        reason = "no supported channel"
    parts = [reason]
    if found:
        parts.append(f"found {_listing(found)}")
    elif scan.orphans:
        parts.append(f"{scan.orphans} messages refer to channels that have no Channel record")
    else:
        parts.append("the file holds no channels")
    if scan.ended_early:
        parts.append(f"the file ends early {scan.ended_early}")
    if not usable:
        parts.append(f"supported: {SUPPORTED}")
    return CaptureFormatError(path, "; ".join(parts))


def _foreign_capture(path: Path, scan: _Scan, cfg: IngestConfig) -> Capture:
    warnings: list[str] = []
    if not scan.tracks:
        raise _no_data_error(path, scan)
    _finish_tracks(scan, warnings)
    chosen = _select(path, scan, cfg)
    frames = {tr.name: tr for tr in scan.tracks.values() if tr.is_frame}

    dynamic = [tr.stamp_ns for tr in chosen if not tr.is_static]
    # The union of the chosen points' stamps; static transforms hold at every stamp and only make
    # the timeline when nothing else does.
    stamps = dynamic or [tr.stamp_ns[-1:] for tr in chosen]
    timeline = np.unique(np.concatenate(stamps))
    n_t = timeline.shape[0]
    # Points over stamps are stored dense; a small file of scattered samples (distinct frames, each at
    # its own stamp) would otherwise ask for T x P. About five (T, P, 3) float64 copies live at once,
    # plus a (T, 3, 3) rotation and (T, 3) position per frame that serves as a link.
    links = {tr.frame for tr in scan.tracks.values()} & frames.keys()
    need = n_t * (len(chosen) * 5 * 24 + len(links) * 13 * 8)
    if need > cfg.max_memory_mb << 20:
        raise CaptureFormatError(
            path,
            f"{len(chosen)} points over {n_t} distinct stamps would take about {need >> 20} MiB as a dense "
            f"capture, over ingest.max_memory_mb ({cfg.max_memory_mb}); choose topics with ingest.mcap_topics",
        )
    comp = _Composer(timeline, frames)

    names, cols, oks, roots = [], [], [], {}
    dropped, cyclic = [], []
    for tr in chosen:
        try:
            root = comp.root(tr.frame)
            w = comp.world(tr.frame)
        except _Cycle:
            cyclic.append(tr.name)
            continue
        x, has = comp.dense(tr, 3)
        if w is None:
            pos, ok = x, has
        else:
            rot, p, okw = w
            pos, ok = np.einsum("tij,tj->ti", rot, x) + p, has & okw
            lost = int((has & ~ok).sum())
            if lost:
                dropped.append((lost, int(has.sum()), tr.name))
        names.append(tr.name)
        cols.append(pos)
        oks.append(ok)
        roots[tr.name] = root
    if cyclic:
        warnings.append(f"transforms form a cycle; these points have no root and were dropped: {_listing(cyclic)}")
    if not names:
        raise CaptureFormatError(path, "every point's transform chain is a cycle; nothing has a root frame")
    if dropped:
        dropped.sort(reverse=True)
        worst = [f"{n} {a}/{b}" for a, b, n in dropped]
        warnings.append(
            f"{sum(a for a, _, _ in dropped)} samples of {len(dropped)} chained points dropped: a link of their "
            f"chain had no transform at the same stamp (no interpolation): {_listing(worst)}"
        )
    root_set = sorted(set(roots.values()))
    if len(root_set) > 1:
        warnings.append(
            f"points lie in {len(root_set)} unrelated frames ({_listing(root_set)}); each is given in its own root"
        )

    raw = np.stack(cols, axis=1) if n_t else np.zeros((0, len(names), 3))
    valid = np.stack(oks, axis=1)
    units, scale, unit_warn = resolve_units("m", cfg)  # ROS REP 103 and Foxglove: metres
    if unit_warn:
        warnings.append(unit_warn)
    up = resolve_up("z", cfg)  # ... and Z up
    points = to_canonical(raw, scale, up)
    time_s = (timeline - timeline[0]) / 1e9

    estimated = estimate_rate(time_s)
    if n_t == 1 and cfg.rate_hz is None:
        raise CaptureFormatError(
            path, "the chosen topics hold a single time stamp, so no frame rate can be told; set ingest.rate_hz"
        )
    if cfg.rate_hz is not None and estimated is not None and abs(estimated - cfg.rate_hz) > 1e-9 * cfg.rate_hz:
        warnings.append(f"frame rate {estimated:g} Hz estimated from the stamps replaced by {cfg.rate_hz:g} Hz (config)")
    rate = resolve_rate(path, None if cfg.rate_hz is not None else estimated, cfg, warnings)
    if n_t > 2:
        dt = np.diff(timeline).astype(np.float64)
        med = float(np.median(dt))
        off = int((np.abs(dt - med) > 0.25 * med).sum())
        if off:
            warnings.append(
                f"{off} of {dt.size} frame steps differ from the median step ({med / 1e6:.4g} ms) by over 25% "
                f"(min {dt.min() / 1e6:.4g} ms, max {dt.max() / 1e6:.4g} ms): dropped frames or unsynchronised topics"
            )
    if scan.log_time_used:
        warnings.append(
            f"{scan.log_time_used} of {scan.samples} samples have no header stamp (zero); their log time was used"
        )
    used = [d for d in scan.decoders.values() if isinstance(d, _Channel)]
    for d in used:
        if d.failed:
            warnings.append(f"{d.failed} of {d.messages} messages on {d.topic} could not be decoded ({d.first_error})")
    if scan.ended_early:
        if scan.data_end:
            warnings.append(f"the file's summary section is cut short ({scan.ended_early}); every message was read")
        else:
            warnings.append(
                f"the file ends early (truncated, or still being written) {scan.ended_early}; "
                f"read the {sum(scan.counts.values())} messages before that"
            )

    topics_used = sorted({t for tr in chosen for t in tr.topics} | {t for f in frames.values() for t in f.topics})
    by_topic = {d.topic: d for d in used}
    libraries = sorted({d.library for d in used if d.topic in topics_used and d.library != "json"})
    extra: dict[str, Any] = {
        "profile": scan.profile,
        "library": scan.library,
        "topics": topics_used,
        "schemas": {t: by_topic[t].schema for t in topics_used if t in by_topic},
        "encodings": {t: by_topic[t].encoding for t in topics_used if t in by_topic},
        "message_counts": {t: by_topic[t].messages for t in topics_used if t in by_topic},
        "root_frame": root_set[0] if len(root_set) == 1 else None,
        "start_stamp_ns": int(timeline[0]),  # time 0 of the capture, on the file's clock
        "frames": {name: tr.frame for name, tr in frames.items()},
        "static_frames": sorted(name for name, tr in frames.items() if tr.is_static),
        "samples_from_log_time": scan.log_time_used,
        "skipped_channels": {
            scan.channels[cid].topic: dec
            for cid, dec in sorted(scan.decoders.items())
            if isinstance(dec, str) and dec != "own"
        },
    }
    if len(root_set) > 1:
        extra["root_frames"] = roots
    return make_capture(
        path,
        fmt="mcap",
        names=names,
        points=points,
        valid=valid,
        rate_hz=rate,
        units=units,
        scale_to_m=scale,
        up_axis=up,
        frames_in_file=n_t,
        reader=" + ".join([f"mcap {_version('mcap')}", *libraries]),
        time_s=time_s,
        extra=extra,
        warnings=warnings,
    )


# ---------------------------------------------------------------------------------------------
# Our own capture MCAP
# ---------------------------------------------------------------------------------------------
_FRAME_JSON_SCHEMA = {
    "title": FRAME_SCHEMA,
    "description": "One frame of a dsmc capture: canonical positions (metres, right-handed, Z up), null in gaps",
    "type": "object",
    "properties": {
        "frame": {"type": "integer", "minimum": 0, "description": "frame index"},
        "time": {"type": "number", "description": "seconds from the first frame"},
        "positions": {
            "type": "array",
            "description": "one entry per point, in the order of the capture's point_names",
            "items": {
                "oneOf": [
                    {"type": "null"},
                    {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
                ]
            },
        },
    },
    "required": ["frame", "time", "positions"],
}

_NUMBER = {"type": "number"}
# Foxglove's own jsonschema for FrameTransforms (same structure; descriptions shortened).
_FRAME_TRANSFORMS_JSON_SCHEMA = {
    "title": "foxglove.FrameTransforms",
    "description": "An array of FrameTransform messages",
    "type": "object",
    "properties": {
        "transforms": {
            "type": "array",
            "items": {
                "title": "foxglove.FrameTransform",
                "description": "A transform between two reference frames in 3D space",
                "type": "object",
                "properties": {
                    "timestamp": {
                        "type": "object",
                        "title": "time",
                        "properties": {
                            "sec": {"type": "integer", "minimum": 0},
                            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
                        },
                    },
                    "parent_frame_id": {"type": "string"},
                    "child_frame_id": {"type": "string"},
                    "translation": {
                        "title": "foxglove.Vector3",
                        "type": "object",
                        "properties": {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER},
                    },
                    "rotation": {
                        "title": "foxglove.Quaternion",
                        "type": "object",
                        "properties": {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER, "w": _NUMBER},
                    },
                },
            },
        }
    },
}


def _load_npy(blob: bytes) -> np.ndarray:
    """An ``.npy`` attachment, its declared shape checked against its bytes before anything is allocated."""
    f = io.BytesIO(blob)
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise ValueError(f"npy format version {version} is not supported")
    if dtype.hasobject or dtype.kind not in "biuf":
        raise ValueError(f"npy dtype {dtype} is not numeric")
    count = math.prod(shape)
    if count * dtype.itemsize != len(blob) - f.tell():
        raise ValueError(f"npy header declares {shape} {dtype}, not what its {len(blob)} bytes hold")
    return np.frombuffer(blob, dtype=dtype, count=count, offset=f.tell()).reshape(shape, order="F" if fortran else "C")


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def _root_frame_name(names: tuple[str, ...]) -> str:
    root, k = "world", 1
    while root in names:
        k += 1
        root = f"world_{k}"
    return root


def _write(capture: Capture, fh: io.BufferedWriter) -> None:
    w = Writer(fh, chunk_size=1 << 20, compression=CompressionType.ZSTD)
    w.start(profile="", library=f"dsmc-pipeline {_PIPELINE_VERSION}; mcap {_version('mcap')}")
    n_t, n_p = capture.n_frames, capture.n_points
    # Metadata and attachments first: a file cut short keeps what is needed to tell what it is.
    w.add_metadata(
        META_RECORD,
        {
            "schema": MCAP_SCHEMA,
            "schema_version": str(MCAP_SCHEMA_VERSION),
            "capture": json.dumps(capture.meta_json()),
            "n_frames": str(n_t),
            "n_points": str(n_p),
            "frame_topic": FRAME_TOPIC,
        },
    )
    if capture.skeleton is not None:
        for key in SKELETON_ATTACHMENTS:
            w.add_attachment(0, 0, f"dsmc/skeleton_{key}.npy", "application/x-npy", _npy(getattr(capture.skeleton, key)))
    frame_schema = w.register_schema(FRAME_SCHEMA, "jsonschema", json.dumps(_FRAME_JSON_SCHEMA).encode())
    frame_ch = w.register_channel(
        FRAME_TOPIC, "json", frame_schema, {"dsmc_schema_version": str(MCAP_SCHEMA_VERSION)}
    )
    tf_schema = w.register_schema(
        "foxglove.FrameTransforms", "jsonschema", json.dumps(_FRAME_TRANSFORMS_JSON_SCHEMA).encode()
    )
    tf_ch = w.register_channel(TF_TOPIC, "json", tf_schema)
    root = _root_frame_name(capture.point_names)
    names = capture.point_names
    for i in range(n_t):
        t = float(capture.time[i])
        ns = round(t * 1e9)
        row = capture.points[i].tolist()
        ok = capture.valid[i].tolist()
        positions = [row[j] if ok[j] else None for j in range(n_p)]
        # json writes floats with repr(), which round-trips every float64 exactly.
        frame = {"frame": i, "time": t, "positions": positions}
        w.add_message(frame_ch, ns, json.dumps(frame, separators=(",", ":")).encode(), ns)
        stamp = {"sec": ns // _NS, "nsec": ns % _NS}
        tfs = [
            {
                "timestamp": stamp,
                "parent_frame_id": root,
                "child_frame_id": names[j],
                "translation": {"x": p[0], "y": p[1], "z": p[2]},
                "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            }
            for j, p in enumerate(positions)
            if p is not None
        ]
        w.add_message(tf_ch, ns, json.dumps({"transforms": tfs}, separators=(",", ":")).encode(), ns)
    w.finish()


def write_capture_mcap(capture: Capture, path: str | Path) -> Path:
    """Write ``capture`` as an MCAP that :func:`read` turns back into an equal Capture.

    Atomic: a temporary file beside ``path``, then a rename. The file holds:

    * metadata record ``dsmc.capture``: ``schema`` (``dsmc.capture.mcap``), ``schema_version``,
      ``capture`` (``Capture.meta_json()`` as JSON: name, point names, rate, source, warnings, joint
      names), ``n_frames`` and ``n_points``;
    * for a skeletal capture, attachments ``dsmc/skeleton_{parents,offsets,rotations}.npy``
      (``(J,)`` int64, ``(J, 3)`` metres, ``(T, J, 4)`` quaternions x, y, z, w);
    * topic ``/dsmc/capture`` (JSON, schema ``dsmc.CaptureFrame``), one message per frame:
      ``{"frame": i, "time": s, "positions": [[x, y, z] or null, ...]}`` in metres, Z up, null in a
      gap; the message log time is ``round(time * 1e9)`` ns;
    * topic ``/tf`` (JSON ``foxglove.FrameTransforms``): each valid point as a child of frame
      ``world`` (identity rotation), so that Foxglove's 3D panel shows the capture.
    """
    return write_atomic(path, lambda fh: _write(capture, fh))


_NAN3 = (math.nan, math.nan, math.nan)


def _frame_row(data: bytes, n_p: int) -> tuple[int, float, np.ndarray]:
    """One ``dsmc.CaptureFrame`` message -> ``(frame index, time s, (P, 3) metres with NaN in gaps)``."""
    # Only numbers and nulls may follow the three keys: a quote or a boolean anywhere else is not ours
    # (checked on the bytes, as NumPy would happily turn "1.5" or true into a float).
    if data.count(b'"') != 6 or b"true" in data or b"false" in data:
        raise ValueError("a frame message holds strings or booleans")
    d = json.loads(data)
    if not isinstance(d, dict):
        raise ValueError("a frame message is not a JSON object")
    i, t, pos = d["frame"], _num(d["time"]), d["positions"]
    if isinstance(i, bool) or not isinstance(i, int) or not isinstance(pos, list) or len(pos) != n_p:
        raise ValueError("a frame message does not match the capture's points")
    row = np.array([_NAN3 if p is None else p for p in pos], dtype=np.float64).reshape(-1, 3)
    if row.shape != (n_p, 3):
        raise ValueError(f"frame {i}: positions are not [x, y, z] or null")
    return i, t, row


def _own_capture(path: Path, scan: _Scan, cfg: IngestConfig) -> Capture:
    """The Capture that :func:`write_capture_mcap` saved, exactly (its own name and source)."""
    m = scan.own_meta
    if m is None:
        raise CaptureFormatError(path, f"a dsmc capture MCAP without its {META_RECORD} metadata record (cut short?)")
    if m.get("schema") != MCAP_SCHEMA:
        raise CaptureFormatError(path, f"metadata record {META_RECORD} is not a {MCAP_SCHEMA} record")
    version = m.get("schema_version")
    if version != str(MCAP_SCHEMA_VERSION):
        raise SchemaError(
            path, f"{MCAP_SCHEMA} schema version {version!r} is not supported (this code reads {MCAP_SCHEMA_VERSION})"
        )
    try:
        meta = json.loads(m["capture"])
        if meta.get("schema") != CAPTURE_SCHEMA or meta.get("schema_version") != CAPTURE_SCHEMA_VERSION:
            raise SchemaError(
                path,
                f"capture meta {meta.get('schema')!r} version {meta.get('schema_version')!r} is not supported "
                f"(this code reads {CAPTURE_SCHEMA} {CAPTURE_SCHEMA_VERSION})",
            )
        n_t, n_p = int(m["n_frames"]), int(m["n_points"])
        names = tuple(meta["point_names"])
        if len(names) != n_p:
            raise ValueError(f"{len(names)} point names for {n_p} points")
        if len(scan.own_frames) != n_t:
            cut = f"; the file ends early {scan.ended_early}" if scan.ended_early else ""
            raise CaptureFormatError(
                path, f"the capture holds {len(scan.own_frames)} of its {n_t} frames (cut short?){cut}"
            )
        points = np.empty((n_t, n_p, 3))
        time = np.empty(n_t)
        for k, data in enumerate(scan.own_frames):
            i, t, row = _frame_row(data, n_p)
            if i != k:
                raise ValueError(f"frame {k} is labelled {i}")
            points[k], time[k] = row, t
        skeleton = None
        if meta.get("joint_names") is not None:
            arrays = {}
            for key in SKELETON_ATTACHMENTS:
                blob = scan.attachments.get(f"dsmc/skeleton_{key}.npy")
                if blob is None:
                    raise ValueError(f"the skeleton's {key} attachment is missing")
                arrays[key] = _load_npy(blob)
            skeleton = Skeleton(joint_names=tuple(meta["joint_names"]), **arrays)
        warnings = list(meta.get("warnings", ()))
        ignored = [
            k for k, on in (
                ("units", cfg.units != "auto"), ("up_axis", cfg.up_axis != "auto"),
                ("rate_hz", cfg.rate_hz is not None), ("mcap_topics", bool(cfg.mcap_topics)),
            ) if on
        ]
        if ignored:
            warnings.append(
                f"ingest.{', ingest.'.join(ignored)} ignored: this is a saved dsmc capture, already canonical"
            )
        if scan.ended_early and not scan.data_end:
            warnings.append(f"the file ends early {scan.ended_early}; every frame was read")
        return Capture(
            name=str(meta["name"]),
            point_names=names,
            points=points,
            valid=np.isfinite(points).all(axis=2),
            time=time,
            rate_hz=float(meta["rate_hz"]),
            source=Source.from_json(meta["source"]),
            skeleton=skeleton,
            warnings=tuple(warnings),
        )
    except (SchemaError, CaptureFormatError):
        raise
    except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as exc:
        raise CaptureFormatError(path, f"not a valid dsmc capture MCAP ({_one_line(exc, 160)})") from None


# ---------------------------------------------------------------------------------------------
# Tracking results MCAP (for Foxglove Studio)
# ---------------------------------------------------------------------------------------------
#: Tracking MCAP: the metadata record's ``schema`` and ``schema_version``, and the record's name.
TRACK_SCHEMA = "dsmc.track.mcap"
TRACK_SCHEMA_VERSION = 1
TRACK_META_RECORD = "dsmc.track"
#: Topic of the ``foxglove.SceneUpdate`` with the paths (lines) and targets (spheres).
PATHS_TOPIC = "/paths"
#: Fixed frame of everything in a track file; body frames are ``<method>/<body>`` children of it.
TRACK_WORLD_FRAME = "world"
#: Arm sides a path or target set may be given for, in the order their channels are written.
TRACK_SIDES = ("left", "right")
#: Source name of the captured paths (topics ``/captured/<side>/end_point``, entities ``captured/<side>``)
#: and of the targets' entities (``targets/<side>``): no method may take either.
TRACK_CAPTURED = "captured"
TRACK_TARGETS = "targets"

_TRACK_KEYS = ("name", "meta", "methods", "captured", "targets")
_METHOD_KEYS = ("bodies", "body_times", "body_poses", "paths")
_PATH_KEYS = ("times", "points")
_RESERVED_META = ("schema", "schema_version", "name")
#: A method name goes into topics and frame ids: no slash, no space.
_METHOD_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]*")
#: Foxglove time ``sec`` is a uint32; log times are ``round(t * 1e9)`` ns.
_MAX_TRACK_SECONDS = float(1 << 32)
#: Largest accepted deviation of a body quaternion's norm from 1 (it is normalised on write).
_QUAT_TOLERANCE = 1e-3

#: Colours (r, g, b, a in 0..1): captured paths grey, targets red, methods in this order (tab10, no red/grey).
_CAPTURED_COLOR = (0.6, 0.6, 0.6, 1.0)
_TARGET_COLOR = (0.84, 0.15, 0.16, 0.9)
_METHOD_COLORS = (
    (0.12, 0.47, 0.71, 1.0),
    (1.0, 0.5, 0.05, 1.0),
    (0.17, 0.63, 0.17, 1.0),
    (0.58, 0.4, 0.74, 1.0),
    (0.55, 0.34, 0.29, 1.0),
    (0.89, 0.47, 0.76, 1.0),
    (0.74, 0.74, 0.13, 1.0),
    (0.09, 0.75, 0.81, 1.0),
)
#: Path line thickness and target sphere diameter, metres (world scale: ``scale_invariant`` false).
_LINE_THICKNESS = 0.006
_TARGET_DIAMETER = 0.03

# Foxglove's own jsonschemas of the types we write, cut to the fields we fill (structure, titles and
# enum constants as in foxglove/schemas; descriptions left out).
_INT = {"type": "integer"}
_STRING = {"type": "string"}
_TIME_JSON = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
}
_DURATION_JSON = {
    "type": "object",
    "title": "duration",
    "properties": {"sec": _INT, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
}


def _xyz_json(title: str) -> dict[str, Any]:
    return {
        "title": title, "type": "object",
        "properties": {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER}, "required": ["x", "y", "z"],
    }


_QUATERNION_JSON = {
    "title": "foxglove.Quaternion", "type": "object",
    "properties": {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER, "w": _NUMBER}, "required": ["x", "y", "z", "w"],
}
_POSE_JSON = {
    "title": "foxglove.Pose", "type": "object",
    "properties": {"position": _xyz_json("foxglove.Vector3"), "orientation": _QUATERNION_JSON},
    "required": ["position", "orientation"],
}
_COLOR_JSON = {
    "title": "foxglove.Color", "type": "object",
    "properties": {"r": _NUMBER, "g": _NUMBER, "b": _NUMBER, "a": _NUMBER}, "required": ["r", "g", "b", "a"],
}
_POSE_IN_FRAME_JSON_SCHEMA = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {"timestamp": _TIME_JSON, "frame_id": _STRING, "pose": _POSE_JSON},
    "required": ["timestamp", "frame_id", "pose"],
}
_LINE_JSON = {
    "title": "foxglove.LinePrimitive", "type": "object",
    "properties": {
        "type": {
            "title": "foxglove.LineType",
            "oneOf": [
                {"title": "LINE_STRIP", "const": 0},
                {"title": "LINE_LOOP", "const": 1},
                {"title": "LINE_LIST", "const": 2},
            ],
        },
        "pose": _POSE_JSON,
        "thickness": _NUMBER,
        "scale_invariant": {"type": "boolean"},
        "points": {"type": "array", "items": _xyz_json("foxglove.Point3")},
        "color": _COLOR_JSON,
        "colors": {"type": "array", "items": _COLOR_JSON},
        "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}},
    },
    "required": ["type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices"],
}
_SPHERE_JSON = {
    "title": "foxglove.SpherePrimitive", "type": "object",
    "properties": {"pose": _POSE_JSON, "size": _xyz_json("foxglove.Vector3"), "color": _COLOR_JSON},
    "required": ["pose", "size", "color"],
}
#: The primitive arrays of a SceneEntity that we always leave empty.
_UNUSED_PRIMITIVES = ("arrows", "cubes", "cylinders", "triangles", "texts", "models")
_SCENE_UPDATE_JSON_SCHEMA = {
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {
        "deletions": {
            "type": "array",
            "items": {
                "title": "foxglove.SceneEntityDeletion", "type": "object",
                "properties": {
                    "timestamp": _TIME_JSON,
                    "type": {
                        "title": "foxglove.SceneEntityDeletionType",
                        "oneOf": [{"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}],
                    },
                    "id": _STRING,
                },
                "required": ["timestamp", "type", "id"],
            },
        },
        "entities": {
            "type": "array",
            "items": {
                "title": "foxglove.SceneEntity", "type": "object",
                "properties": {
                    "timestamp": _TIME_JSON,
                    "frame_id": _STRING,
                    "id": _STRING,
                    "lifetime": _DURATION_JSON,
                    "frame_locked": {"type": "boolean"},
                    "metadata": {
                        "type": "array",
                        "items": {
                            "title": "foxglove.KeyValuePair", "type": "object",
                            "properties": {"key": _STRING, "value": _STRING}, "required": ["key", "value"],
                        },
                    },
                    "spheres": {"type": "array", "items": _SPHERE_JSON},
                    "lines": {"type": "array", "items": _LINE_JSON},
                    # Always empty here: left as plain arrays of objects.
                    **{k: {"type": "array", "items": {"type": "object"}} for k in _UNUSED_PRIMITIVES},
                },
                "required": [
                    "timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata",
                    "arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models",
                ],
            },
        },
    },
    "required": ["deletions", "entities"],
}


@dataclasses.dataclass
class _TrackPath:
    """A checked end-point path (or target set): times in s and in ns, (N, 3) points in metres."""

    times: list[float]
    ns: list[int]
    points: list[list[float]]


@dataclasses.dataclass
class _TrackMethod:
    """A checked simulated character: body names, sample times (s, ns), poses, end-point paths."""

    name: str
    bodies: tuple[str, ...]
    ns: list[int]
    poses: list[list[list[float]]]  # (S, B, 7), quaternions normalised
    paths: dict[str, _TrackPath]


def _keys(value: Any, key: str, allowed: tuple[str, ...], hint: str = "") -> dict:
    """``value`` as a dict holding exactly the ``allowed`` keys (ValueError naming ``key`` otherwise)."""
    where = f"track {key}" if key else "track"
    if not isinstance(value, dict):
        raise ValueError(f"{where}: expected a dict with keys {', '.join(allowed)}, got {type(value).__name__}")
    missing = [k for k in allowed if k not in value]
    extra = sorted(str(k) for k in value if k not in allowed)
    if missing or extra:
        parts = ([f"missing {', '.join(missing)}"] if missing else []) + (
            [f"unknown {_listing(extra)}"] if extra else []
        )
        raise ValueError(f"{where}: {'; '.join(parts)} (expected keys {', '.join(allowed)}){hint}")
    return value


def _track_floats(value: Any, key: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape`` (None: any length), ValueError naming ``key``."""
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nested lists
        raise ValueError(f"track {key}: not an array of numbers ({_one_line(exc, 120)})") from None
    if raw.dtype.kind not in "biuf":
        raise ValueError(f"track {key}: expected numbers, got an array of dtype {raw.dtype}")
    a = raw.astype(np.float64)
    if a.ndim != len(shape) or any(w is not None and n != w for n, w in zip(a.shape, shape, strict=True)):
        want = "(" + ", ".join("n" if w is None else str(w) for w in shape) + ("," if len(shape) == 1 else "") + ")"
        raise ValueError(f"track {key}: expected shape {want}, got {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"track {key}: {int(bad.sum())} non-finite value(s), the first at index {first}")
    return a


def _track_times(value: Any, key: str) -> tuple[list[float], list[int]]:
    """Strictly increasing sample times in [0, 2**32) s -> (seconds, log times ``round(t * 1e9)`` ns)."""
    t = _track_floats(value, key, (None,))
    if t.size and (t.min() < 0 or t.max() >= _MAX_TRACK_SECONDS):
        raise ValueError(f"track {key}: times must lie in [0, 2**32) s, got {t.min()!r} .. {t.max()!r}")
    secs = t.tolist()
    ns = [round(s * 1e9) for s in secs]
    for i in range(1, len(ns)):
        if ns[i] <= ns[i - 1]:
            raise ValueError(
                f"track {key}: times must increase strictly (to the ns), but sample {i} is at {secs[i]!r} s "
                f"after {secs[i - 1]!r} s"
            )
    return secs, ns


def _track_path(value: Any, key: str, allow_empty: bool) -> _TrackPath:
    d = _keys(value, key, _PATH_KEYS)
    secs, ns = _track_times(d["times"], f"{key}.times")
    if not secs and not allow_empty:
        raise ValueError(f"track {key}.times: a path needs at least one sample")
    pts = _track_floats(d["points"], f"{key}.points", (None, 3))
    if len(pts) != len(secs):
        raise ValueError(f"track {key}.points: {len(pts)} points for {len(secs)} times (lengths must match)")
    return _TrackPath(secs, ns, pts.tolist())


def _track_sides(value: Any, key: str, allow_empty: bool) -> dict[str, _TrackPath]:
    """A dict side -> path, in :data:`TRACK_SIDES` order."""
    if not isinstance(value, dict):
        raise ValueError(f"track {key}: expected a dict side -> {{times, points}}, got {type(value).__name__}")
    extra = sorted(str(k) for k in value if k not in TRACK_SIDES)
    if extra:
        raise ValueError(f"track {key}: unknown side(s) {_listing(extra)} (sides are {', '.join(TRACK_SIDES)})")
    return {s: _track_path(value[s], f"{key}.{s}", allow_empty) for s in TRACK_SIDES if s in value}


def _track_method(name: Any, value: Any) -> _TrackMethod:
    if not isinstance(name, str) or not _METHOD_NAME.fullmatch(name) or name in (TRACK_CAPTURED, TRACK_TARGETS):
        raise ValueError(
            f"track methods: method name {name!r} must be a non-empty string of letters, digits, _ . + - "
            f"(no slash or space), neither {TRACK_CAPTURED!r} nor {TRACK_TARGETS!r}"
        )
    key = f"methods.{name}"
    d = _keys(value, key, _METHOD_KEYS)
    bodies = d["bodies"]
    if isinstance(bodies, str) or not isinstance(bodies, (list, tuple)):
        raise ValueError(f"track {key}.bodies: expected a list of body names, got {type(bodies).__name__}")
    if not bodies or not all(isinstance(b, str) and b for b in bodies):
        raise ValueError(f"track {key}.bodies: expected one or more non-empty strings, got {bodies!r:.120}")
    dup = sorted(b for b, n in Counter(bodies).items() if n > 1)
    if dup:
        raise ValueError(f"track {key}.bodies: repeated body name(s) {_listing(dup)}")
    _, ns = _track_times(d["body_times"], f"{key}.body_times")
    if not ns:
        raise ValueError(f"track {key}.body_times: a method needs at least one sample")
    poses = _track_floats(d["body_poses"], f"{key}.body_poses", (len(ns), len(bodies), 7))
    norm = np.linalg.norm(poses[..., 3:], axis=-1)
    off = np.abs(norm - 1.0) > _QUAT_TOLERANCE
    if off.any():
        i, j = (int(v) for v in np.argwhere(off)[0])
        raise ValueError(
            f"track {key}.body_poses: quaternion [qx, qy, qz, qw] of body {bodies[j]!r} at sample {i} has norm "
            f"{norm[i, j]:.6g}, not 1 ({int(off.sum())} such)"
        )
    poses[..., 3:] /= norm[..., None]
    paths = _track_sides(d["paths"], f"{key}.paths", allow_empty=False)
    return _TrackMethod(name, tuple(bodies), ns, poses.tolist(), paths)


def _check_track(track: Any) -> tuple[str, dict, list[_TrackMethod], dict[str, _TrackPath], dict[str, _TrackPath]]:
    hint = (
        " (bodies, body_times and body_poses belong to each methods[<name>])"
        if isinstance(track, dict) and any(k in track for k in ("bodies", "body_times", "body_poses"))
        else ""
    )
    d = _keys(track, "", _TRACK_KEYS, hint)
    name = d["name"]
    if not isinstance(name, str) or not name:
        raise ValueError(f"track name: expected a non-empty string, got {name!r:.80}")
    meta = d["meta"]
    if not isinstance(meta, dict) or not all(isinstance(k, str) for k in meta):
        raise ValueError(f"track meta: expected a dict with string keys, got {type(meta).__name__}")
    ours = {"schema": TRACK_SCHEMA, "schema_version": TRACK_SCHEMA_VERSION, "name": name}
    clash = [k for k in _RESERVED_META if k in meta and meta[k] != ours[k]]
    if clash:
        raise ValueError(f"track meta: {', '.join(clash)} are set by the writer (to {ours}); leave them out")
    meta = {**meta, **ours}
    try:
        json.dumps(meta, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"track meta: not JSON-ready ({_one_line(exc, 120)})") from None
    methods_in = d["methods"]
    if not isinstance(methods_in, dict) or not methods_in:
        raise ValueError("track methods: expected a non-empty dict method name -> {bodies, body_times, body_poses, paths}")
    methods = [_track_method(k, v) for k, v in methods_in.items()]
    captured = _track_sides(d["captured"], "captured", allow_empty=False)
    targets = _track_sides(d["targets"], "targets", allow_empty=True)
    return name, meta, methods, captured, targets


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // _NS, "nsec": ns % _NS}


def _dumps(obj: Any) -> bytes:
    # json writes floats with repr(), which round-trips every float64 exactly.
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def _color(c: tuple[float, float, float, float]) -> dict[str, float]:
    return dict(zip("rgba", c, strict=True))


_IDENTITY_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _tf_stream(methods: list[_TrackMethod]) -> Iterator[tuple[int, bytes]]:
    """One ``FrameTransforms`` per distinct sample time: every body of every method sampled then."""
    order = sorted((ns, k, i) for k, m in enumerate(methods) for i, ns in enumerate(m.ns))
    start = 0
    while start < len(order):
        ns = order[start][0]
        stop = start
        while stop < len(order) and order[stop][0] == ns:
            stop += 1
        stamp = _stamp(ns)
        tfs = []
        for _, k, i in order[start:stop]:
            m = methods[k]
            for body, p in zip(m.bodies, m.poses[i], strict=True):
                tfs.append({
                    "timestamp": stamp,
                    "parent_frame_id": TRACK_WORLD_FRAME,
                    "child_frame_id": f"{m.name}/{body}",
                    "translation": {"x": p[0], "y": p[1], "z": p[2]},
                    "rotation": {"x": p[3], "y": p[4], "z": p[5], "w": p[6]},
                })
        yield ns, _dumps({"transforms": tfs})
        start = stop


def _end_point_stream(path: _TrackPath) -> Iterator[tuple[int, bytes]]:
    for ns, p in zip(path.ns, path.points, strict=True):
        pose = {"position": {"x": p[0], "y": p[1], "z": p[2]}, "orientation": _IDENTITY_POSE["orientation"]}
        yield ns, _dumps({"timestamp": _stamp(ns), "frame_id": TRACK_WORLD_FRAME, "pose": pose})


def _entity(stamp: dict, eid: str, info: dict[str, str], lines: list | None = None, spheres: list | None = None) -> dict:
    return {
        "timestamp": stamp,
        "frame_id": TRACK_WORLD_FRAME,
        "id": eid,
        "lifetime": {"sec": 0, "nsec": 0},  # zero: shown until replaced
        "frame_locked": False,
        "metadata": [{"key": k, "value": v} for k, v in info.items()],
        "lines": lines or [],
        "spheres": spheres or [],
        **{k: [] for k in _UNUSED_PRIMITIVES},
    }


def _line(path: _TrackPath, color: tuple[float, float, float, float]) -> dict:
    return {
        "type": 0,  # LINE_STRIP
        "pose": _IDENTITY_POSE,
        "thickness": _LINE_THICKNESS,
        "scale_invariant": False,
        "points": [{"x": p[0], "y": p[1], "z": p[2]} for p in path.points],
        "color": _color(color),
        "colors": [],
        "indices": [],
    }


def _scene_update(
    ns: int, methods: list[_TrackMethod], captured: dict[str, _TrackPath], targets: dict[str, _TrackPath]
) -> bytes:
    stamp = _stamp(ns)
    entities = [
        _entity(stamp, f"{TRACK_CAPTURED}/{side}", {"kind": "path", "source": TRACK_CAPTURED, "side": side},
                lines=[_line(p, _CAPTURED_COLOR)])
        for side, p in captured.items()
    ]
    for k, m in enumerate(methods):
        color = _METHOD_COLORS[k % len(_METHOD_COLORS)]
        entities += [
            _entity(stamp, f"{m.name}/{side}", {"kind": "path", "source": m.name, "side": side},
                    lines=[_line(p, color)])
            for side, p in m.paths.items()
        ]
    size = {"x": _TARGET_DIAMETER, "y": _TARGET_DIAMETER, "z": _TARGET_DIAMETER}
    for side, tg in targets.items():
        spheres = [
            {
                "pose": {"position": {"x": p[0], "y": p[1], "z": p[2]}, "orientation": _IDENTITY_POSE["orientation"]},
                "size": size,
                "color": _color(_TARGET_COLOR),
            }
            for p in tg.points
        ]
        info = {"kind": TRACK_TARGETS, "side": side, "times": json.dumps(tg.times)}
        entities.append(_entity(stamp, f"{TRACK_TARGETS}/{side}", info, spheres=spheres))
    return _dumps({"deletions": [], "entities": entities})


def _tagged(k: int, channel: int, stream: Iterator[tuple[int, bytes]]) -> Iterator[tuple[int, int, int, bytes]]:
    return ((ns, k, channel, data) for ns, data in stream)


def _write_track(
    name: str, meta: dict, methods: list[_TrackMethod], captured: dict[str, _TrackPath],
    targets: dict[str, _TrackPath], fh: io.BufferedWriter,
) -> None:
    w = Writer(fh, chunk_size=1 << 20, compression=CompressionType.ZSTD)
    w.start(profile="", library=f"dsmc-pipeline {_PIPELINE_VERSION}; mcap {_version('mcap')}")
    w.add_metadata(
        TRACK_META_RECORD,
        {
            "schema": TRACK_SCHEMA,
            "schema_version": str(TRACK_SCHEMA_VERSION),
            "name": name,
            "meta": json.dumps(meta, allow_nan=False),
        },
    )
    tf_schema = w.register_schema(
        "foxglove.FrameTransforms", "jsonschema", json.dumps(_FRAME_TRANSFORMS_JSON_SCHEMA).encode()
    )
    scene_schema = w.register_schema("foxglove.SceneUpdate", "jsonschema", json.dumps(_SCENE_UPDATE_JSON_SCHEMA).encode())
    pose_schema = w.register_schema("foxglove.PoseInFrame", "jsonschema", json.dumps(_POSE_IN_FRAME_JSON_SCHEMA).encode())
    streams = [(w.register_channel(TF_TOPIC, "json", tf_schema), _tf_stream(methods))]
    paths_ch = w.register_channel(PATHS_TOPIC, "json", scene_schema)
    firsts = [m.ns[0] for m in methods] + [p.ns[0] for p in captured.values()]
    firsts += [p.ns[0] for m in methods for p in m.paths.values()] + [p.ns[0] for p in targets.values() if p.ns]
    start = min(firsts)
    streams.append((paths_ch, iter([(start, _scene_update(start, methods, captured, targets))])))
    end_points = [(m.name, m.paths) for m in methods] + [(TRACK_CAPTURED, captured)]
    for source, paths in end_points:
        for side, p in paths.items():
            ch = w.register_channel(f"/{source}/{side}/end_point", "json", pose_schema)
            streams.append((ch, _end_point_stream(p)))
    # Every stream is in time order: merged, the file is too (equal times keep the channel order above).
    for ns, _, ch, data in heapq.merge(*(_tagged(k, ch, it) for k, (ch, it) in enumerate(streams))):
        w.add_message(ch, ns, data, ns)
    w.finish()


def write_track_mcap(path: str | Path, track: dict) -> Path:
    """Write tracking results as an MCAP that Foxglove Studio opens (3D panel, plots, raw messages).

    ``track`` is a plain dict with exactly these keys (arrays: anything NumPy turns into numbers;
    every value finite; lengths in metres, world frame of the character, Z up; times in seconds, in
    [0, 2**32), strictly increasing to the nanosecond within each array):

    * ``"name"``: str, the capture's name;
    * ``"meta"``: JSON-ready dict (str keys; no NaN), stored with ``schema`` = ``dsmc.track.mcap``,
      ``schema_version`` = 1 and ``name`` added (it may hold these only with those same values);
    * ``"methods"``: non-empty dict method name (letters, digits, ``_ . + -``; neither ``captured``
      nor ``targets``) -> one simulated character, a dict with exactly:

      - ``"bodies"``: list of B >= 1 distinct body names (str);
      - ``"body_times"``: (S,) sample times, S >= 1;
      - ``"body_poses"``: (S, B, 7) world pose of each body at each sample, ``[x, y, z, qx, qy, qz,
        qw]``; each quaternion's norm within 1e-3 of 1 (written normalised);
      - ``"paths"``: dict side (``"left"`` / ``"right"``, either or both or none) -> ``{"times": (N,),
        "points": (N, 3)}``, N >= 1: the simulated end-point path;

    * ``"captured"``: dict side -> ``{"times": (N,), "points": (N, 3)}``, N >= 1: the retargeted
      captured end-point path (no gaps: drop them first);
    * ``"targets"``: dict side -> ``{"times": (K,), "points": (K, 3)}``, K >= 0: the targets.

    A bad dict raises ValueError naming the key (e.g. ``methods.dsmc.body_poses``) before anything is
    written. Atomic: a temporary file beside ``path``, then a rename. The file holds (JSON messages
    with Foxglove's jsonschemas; log time = publish time = ``round(t * 1e9)`` ns, and every
    ``timestamp`` the same time as ``{sec, nsec}``):

    * metadata record ``dsmc.track``: ``schema``, ``schema_version`` (``"1"``), ``name`` and ``meta``
      (the meta dict above as JSON);
    * ``/tf`` (``foxglove.FrameTransforms``): one message per distinct body sample time (the union
      over methods; S when the methods share one timeline), holding a transform ``world`` ->
      ``<method>/<body>`` for every body of every method sampled at that time;
    * ``/paths`` (``foxglove.SceneUpdate``): one message at the earliest time in the track; entities
      (frame ``world``, lifetime 0 = forever, not frame-locked) ``captured/<side>`` (grey line strip),
      ``<method>/<side>`` (line strip, one colour per method in dict order) and ``targets/<side>``
      (a red sphere per target; the target times in the entity's ``times`` metadata entry);
    * ``/<method>/<side>/end_point`` and ``/captured/<side>/end_point`` (``foxglove.PoseInFrame``,
      frame ``world``, identity orientation): one message per path sample.
    """
    checked = _check_track(track)
    return write_atomic(path, lambda fh: _write_track(*checked, fh))


def read_track_mcap_summary(path: str | Path) -> dict[str, Any]:
    """What a track MCAP holds: ``{"topics": {topic: message count}, "schemas": {topic: schema name},
    "meta": the ``dsmc.track`` meta dict (decoded JSON; None without that record), "name": its name}``.

    Counts come from the summary's statistics, or from reading every message where the file has none.
    """
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics: Counter[str] = Counter()
        schemas: dict[str, str] = {}
        if summary is not None and summary.statistics is not None:
            for cid, ch in summary.channels.items():
                topics[ch.topic] += summary.statistics.channel_message_counts.get(cid, 0)
                sc = summary.schemas.get(ch.schema_id)
                schemas[ch.topic] = sc.name if sc is not None else ""
        else:
            for sc, ch, _ in reader.iter_messages(log_time_order=False):
                topics[ch.topic] += 1
                schemas[ch.topic] = sc.name if sc is not None else ""
        meta, name = None, None
        for rec in reader.iter_metadata():
            if rec.name == TRACK_META_RECORD:
                meta, name = json.loads(rec.metadata["meta"]), rec.metadata.get("name")
    return {"topics": dict(topics), "schemas": schemas, "meta": meta, "name": name}


# ---------------------------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------------------------
def read(path: Path, cfg: IngestConfig) -> Capture:
    """Read an MCAP file: one of our own capture files, or ROS 1/2 / Foxglove poses and transforms.

    Points: one per TF child frame (``TransformStamped``, ``TFMessage``, ``FrameTransform(s)``), one
    per topic for poses and points (``PoseStamped``, ``PointStamped``, ``PoseInFrame``,
    ``Point3InFrame``), and one per index for ``PosesInFrame``, named ``<topic>[i]``.
    ``cfg.mcap_topics`` keeps only the named topics or child frames (every transform still serves
    as a link of a chain).

    Time: each sample's header stamp (ROS ``header.stamp``, Foxglove ``timestamp``), its log time
    where the stamp is zero. The timeline is the union of the chosen points' stamps; a point is valid
    at the stamps where it has a sample and a gap elsewhere (nothing is interpolated). A repeated
    stamp keeps the last sample in file order.

    Frames: transforms whose parent is another child frame (incl. ``/tf_static``, which holds at
    every stamp) are composed to the chain's root, at the stamps where every link has a sample,
    else a gap. Poses and points in a child frame are composed the same way. The root frame goes to
    ``Source.extra["root_frame"]`` (None, and ``extra["root_frames"]`` per point, where the points
    lie in unrelated trees). Lengths are metres and Z is up (ROS REP 103, Foxglove), unless
    ``cfg.units`` / ``cfg.up_axis`` say otherwise.

    Rate: 1 / median step of the timeline; ``cfg.rate_hz`` overrides. A single stamp has no rate
    and is an error unless ``cfg.rate_hz`` is set (we do not invent one).

    Decoders: ROS 2 CDR through mcap-ros2-support, after its message definition is checked to be the
    standard one; ROS 1 with our own fixed-layout decoder (md5sum checked where the channel states
    one); Foxglove JSON with ``json``, protobuf through mcap-protobuf-support. A message that does
    not decode is skipped and counted in a warning.

    Faults: a file cut short (a crashed recorder) gives the messages before the cut, with a warning;
    a damaged file, or one without a supported channel, raises CaptureFormatError naming the topics
    and schemas found. Lengths inside the file are never trusted for allocation: reads are clamped
    to the file, chunks inflate in bounded pieces up to :data:`MAX_CHUNK_BYTES`, and a dense capture
    larger than ``cfg.max_memory_mb`` is refused before it is built.

    Our own files (written by :func:`write_capture_mcap`, recognised by their ``dsmc.capture``
    metadata record or ``dsmc.CaptureFrame`` channel) come back exactly as saved, name and source
    included; an unsupported schema version raises SchemaError, a missing frame CaptureFormatError.
    """
    path = Path(path)
    scan = _scan(path)
    if scan.own:
        return _own_capture(path, scan, cfg)
    return _foreign_capture(path, scan, cfg)


__all__ = [
    "MCAP_SCHEMA",
    "MCAP_SCHEMA_VERSION",
    "TRACK_SCHEMA",
    "TRACK_SCHEMA_VERSION",
    "read",
    "read_track_mcap_summary",
    "write_capture_mcap",
    "write_track_mcap",
]

