"""Message decoders as mcap ``DecoderFactory`` plug-ins: ROS 1, ROS 2 and Foxglove (JSON, protobuf) -> samples.

Each factory's ``decoder_for(message_encoding, schema)`` returns a callable that turns one message's
bytes into samples (or None where it does not decode that schema), so the factories also plug into
``mcap.reader.make_reader(..., decoder_factories=...)``. :meth:`SampleDecoderFactory.explain` says in
one line why a schema of the factory's encoding is refused; :func:`channel_decoder` asks every
factory in turn for one channel.

A point sample: ``("P", index or None, frame_id, stamp_ns, x, y, z)``; a transform sample:
``("T", child_frame_id, parent_frame_id, stamp_ns, tx, ty, tz, qx, qy, qz, qw)`` (metres, the
quaternion parent -> child). A stamp of 0 means the message has none.
"""

from __future__ import annotations

import dataclasses
import json
import re
import struct
from collections.abc import Callable, Mapping
from types import SimpleNamespace
from typing import Any

from mcap.decoder import DecoderFactory
from mcap.records import Channel, Schema

from pipeline.errors import one_line
from pipeline.mcap_common import NS, package_version

Sample = tuple

#: schema name (ROS 2 names without ``/msg/``) -> what its messages hold.
ROS_KINDS = {
    "geometry_msgs/PoseStamped": "pose",
    "geometry_msgs/PointStamped": "point",
    "geometry_msgs/TransformStamped": "transform",
    "tf2_msgs/TFMessage": "transforms",
}
FOXGLOVE_KINDS = {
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


# ---------------------------------------------------------------------------------------------
# Decoded messages -> samples
# ---------------------------------------------------------------------------------------------
def number(v: Any) -> float:
    """``v`` as a float; TypeError for anything but an int or float (a bool included)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(f"expected a number, got {type(v).__name__}")
    return float(v)


def _text(v: Any) -> str:
    if not isinstance(v, str):
        raise TypeError(f"expected a string, got {type(v).__name__}")
    return v


def _xyz(v: Any) -> tuple[float, float, float]:
    return number(v.x), number(v.y), number(v.z)


def _xyzw(v: Any) -> tuple[float, float, float, float]:
    return number(v.x), number(v.y), number(v.z), number(v.w)


def _ros_stamp(header: Any) -> int:
    return int(header.stamp.sec) * NS + int(header.stamp.nanosec)


def _fox_stamp(ts: Any) -> int:
    if ts is None:  # no timestamp at all: the log time stands in, as for a zero stamp
        return 0
    if hasattr(ts, "seconds"):  # protobuf google.protobuf.Timestamp
        return int(ts.seconds) * NS + int(ts.nanos)
    return int(ts.sec) * NS + int(ts.nsec)  # Foxglove JSON time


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


# ---------------------------------------------------------------------------------------------
# ROS 1: our own fixed-layout decoder
# ---------------------------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------------------------
# ROS 2: the file's definition checked against the standard one, then mcap-ros2-support
# ---------------------------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------------------------
# The factories
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SampleDecoder:
    """Turns one message's bytes into samples; ``kind`` says what its schema holds, ``library`` what decodes it."""

    kind: str
    library: str
    decode: Callable[[bytes], list[Sample]]

    def __call__(self, data: bytes) -> list[Sample]:
        return self.decode(data)


def _label(schema: Schema, message_encoding: str) -> str:
    return f"{schema.name} ({message_encoding})"


class SampleDecoderFactory(DecoderFactory):
    """A DecoderFactory whose decoders turn a message into samples, and that says why it refuses one."""

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> SampleDecoder | None:
        found = self.explain(message_encoding, schema)
        return found if isinstance(found, SampleDecoder) else None

    def explain(
        self, message_encoding: str, schema: Schema | None, channel_metadata: Mapping[str, str] | None = None
    ) -> SampleDecoder | str | None:
        """A decoder for ``schema``; or, for a schema of this factory's encoding that it will not decode,
        why (one line); None where the encoding is not this factory's."""
        raise NotImplementedError


class Ros2DecoderFactory(SampleDecoderFactory):
    """ROS 2 CDR (``ros2msg`` schemas) through mcap-ros2-support, once the definition is the standard one."""

    def explain(self, message_encoding, schema, channel_metadata=None):
        if message_encoding != "cdr" or schema is None or schema.encoding != "ros2msg":
            return None
        label = _label(schema, message_encoding)
        std = schema.name.replace("/msg/", "/")
        kind = ROS_KINDS.get(std)
        if kind is None:
            return label
        try:
            mismatch = _ros2_definition_mismatch(std, schema.data.decode("utf-8"))
        except UnicodeDecodeError:
            mismatch = "the message definition is not UTF-8 text"
        if mismatch:
            return f"{label}: {mismatch}"
        try:
            from mcap_ros2.decoder import DecoderFactory as Ros2Factory

            ros2 = Ros2Factory().decoder_for(message_encoding, schema)
        except Exception as exc:  # the file's message definition did not parse
            return f"{label}: bad message definition ({one_line(exc, 80)})"
        if ros2 is None:
            return label
        return SampleDecoder(
            kind, f"mcap-ros2-support {package_version('mcap-ros2-support')}", lambda b: _ros_samples(kind, ros2(b))
        )


class Ros1DecoderFactory(SampleDecoderFactory):
    """ROS 1 (``ros1msg`` schemas) with our fixed-layout decoder; a channel's md5sum, where given, must be standard.

    Through ``decoder_for`` (the mcap interface, which sees no channel) the md5sum is not checked;
    the exact-length check still refuses every message of another layout.
    """

    def explain(self, message_encoding, schema, channel_metadata=None):
        if message_encoding != "ros1" or schema is None or schema.encoding != "ros1msg":
            return None
        label = _label(schema, message_encoding)
        kind = ROS_KINDS.get(schema.name)
        if kind is None:
            return label
        md5 = (channel_metadata or {}).get("md5sum", "")
        if md5 not in ("", "*", _ROS1_MD5[schema.name]):
            return f"{label}: md5sum {md5} is not the standard definition's"
        return SampleDecoder(kind, "built-in ROS 1 decoder", lambda b: _ros_samples(kind, _Ros1(b).decode(kind)))


class FoxgloveJsonDecoderFactory(SampleDecoderFactory):
    """Foxglove schemas in JSON messages, with the standard library's ``json``."""

    def explain(self, message_encoding, schema, channel_metadata=None):
        kind = FOXGLOVE_KINDS.get(schema.name) if schema is not None else None
        if message_encoding != "json" or kind is None:
            return None
        return SampleDecoder(kind, "json", lambda b: _fox_samples(kind, _json_namespace(b)))


class FoxgloveProtobufDecoderFactory(SampleDecoderFactory):
    """Foxglove schemas in protobuf messages, through mcap-protobuf-support (the file's descriptors)."""

    def explain(self, message_encoding, schema, channel_metadata=None):
        kind = FOXGLOVE_KINDS.get(schema.name) if schema is not None else None
        if kind is None or message_encoding != "protobuf" or schema.encoding != "protobuf":
            return None
        label = _label(schema, message_encoding)
        try:
            from mcap_protobuf.decoder import DecoderFactory as ProtoFactory
        except ImportError:
            return f"{label}: needs the protobuf and mcap-protobuf-support packages"
        try:
            proto = ProtoFactory().decoder_for(message_encoding, schema)
        except Exception as exc:  # the file's FileDescriptorSet did not load
            return f"{label}: bad protobuf schema ({one_line(exc, 80)})"
        if proto is None:
            return label
        return SampleDecoder(kind, f"protobuf {package_version('protobuf')}", lambda b: _fox_samples(kind, proto(b)))


#: Asked in this order; the ROS factories claim their encodings whatever the schema's name.
FACTORIES: tuple[SampleDecoderFactory, ...] = (
    Ros2DecoderFactory(), Ros1DecoderFactory(), FoxgloveJsonDecoderFactory(), FoxgloveProtobufDecoderFactory(),
)


def channel_decoder(channel: Channel, schema: Schema | None) -> SampleDecoder | str:
    """The decoder of a supported channel, or why (one line) it is not one."""
    enc = channel.message_encoding
    if schema is None:
        return f"no schema ({enc or 'no encoding'})"
    for factory in FACTORIES:
        found = factory.explain(enc, schema, channel.metadata)
        if found is not None:
            return found
    return _label(schema, enc)
