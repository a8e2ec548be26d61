"""Tracking results out to Foxglove: an MCAP of protobuf messages with Foxglove's official schemas.

Simulated bodies (``/tf``), the captured and simulated end-point paths and the targets
(``/paths``), and the end points per method and arm, for Foxglove's 3D panel, plots and raw
messages; :func:`read_track_mcap_summary` tells what such a file holds.
"""

from __future__ import annotations

import dataclasses
import heapq
import json
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.duration_pb2 import Duration
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.reader import make_reader
from mcap_protobuf.schema import register_schema

from pipeline.canonical import RESERVED_SOURCES, SIDES, MethodTrack, TrackRecord, to_float32, write_atomic
from pipeline.mcap_common import NS, TF_TOPIC, start_writer

#: Tracking MCAP: the metadata record's ``schema`` and ``schema_version``, and the record's name.
TRACK_SCHEMA = "dsmc.track.mcap"
TRACK_SCHEMA_VERSION = 1
TRACK_META_RECORD = "dsmc.track"
#: Topic of the ``foxglove.SceneUpdate`` with the paths (lines) and targets (spheres).
PATHS_TOPIC = "/paths"
#: Fixed frame of everything in a track file; body frames are ``<method>/<body>`` children of it.
TRACK_WORLD_FRAME = "world"
#: Arm sides, in the order their channels are written.
TRACK_SIDES = SIDES
#: Source name of the captured paths (topics ``/captured/<side>/end_point``, entities ``captured/<side>``)
#: and of the targets' entities (``targets/<side>``): no method may take either.
TRACK_CAPTURED, TRACK_TARGETS = RESERVED_SOURCES

#: Foxglove time's ``sec`` is a uint32 (its JSON and ROS forms); log times are ``round(t * 1e9)`` ns.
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


@dataclasses.dataclass
class TrackPath:
    """A checked end-point path (or target set): times in s and in ns, (N, 3) points in metres."""

    times: list[float]
    ns: list[int]
    points: list[list[float]]


@dataclasses.dataclass
class TrackMethod:
    """A checked simulated character: body names, sample times (s, ns), poses, end-point paths."""

    name: str
    bodies: tuple[str, ...]
    ns: list[int]
    poses: list[list[list[float]]]  # (S, B, 7), quaternions normalised, then rounded to float32
    paths: dict[str, TrackPath]


def _times(t: np.ndarray, key: str) -> tuple[list[float], list[int]]:
    """Sample times (s) -> (seconds, log times ``round(t * 1e9)`` ns): in [0, 2**32) and strictly increasing
    to the nanosecond, as MCAP log times and Foxglove stamps need (ValueError naming ``key`` otherwise)."""
    if t.size and (t.min() < 0 or t.max() >= _MAX_TRACK_SECONDS):
        raise ValueError(f"track {key}: times must lie in [0, 2**32) s, got {t.min()!r} .. {t.max()!r}")
    secs = t.tolist()
    ns = [round(x * 1e9) for x in secs]
    for i in range(1, len(ns)):
        if ns[i] <= ns[i - 1]:
            raise ValueError(f"track {key}: times must increase strictly (to the ns), but sample {i} is at "
                             f"{secs[i]!r} s after {secs[i - 1]!r} s")
    return secs, ns


def _path(times: np.ndarray, points: np.ndarray, key: str) -> TrackPath:
    secs, ns = _times(times, f"{key}.times")
    return TrackPath(secs, ns, to_float32(points).tolist())


def _joined(segments) -> tuple[np.ndarray, np.ndarray]:
    """Segments ``[(times (N,), points (N, 3)), ...]`` as one path (a gap is only missing samples)."""
    if not segments:
        return np.zeros(0), np.zeros((0, 3))
    return np.concatenate([t for t, _ in segments]), np.concatenate([p for _, p in segments])


def _method(name: str, m: MethodTrack, sides: list[str]) -> TrackMethod:
    key = f"methods.{name}"
    _, ns = _times(m.body_times, f"{key}.body_times")
    poses = np.array(m.body_poses, dtype=np.float64)
    norm = np.linalg.norm(poses[..., 3:], axis=-1)
    off = np.abs(norm - 1.0) > _QUAT_TOLERANCE
    if off.any():
        i, j = (int(v) for v in np.argwhere(off)[0])
        raise ValueError(
            f"track {key}.body_poses: quaternion [qx, qy, qz, qw] of body {m.bodies[j]!r} at sample {i} has norm "
            f"{norm[i, j]:.6g}, not 1 ({int(off.sum())} such)"
        )
    poses[..., 3:] /= norm[..., None]
    paths = {s: _path(m.times, m.end_points[s], f"{key}.paths.{s}") for s in TRACK_SIDES if s in sides}
    return TrackMethod(name, tuple(m.bodies), ns, to_float32(poses).tolist(), paths)


@dataclasses.dataclass
class CheckedTrack:
    """What a track MCAP holds, ready to encode: the capture's name, the meta to store (with ``schema``,
    ``schema_version`` and ``name``), the methods in their order, and the captured paths and targets
    per side in :data:`TRACK_SIDES` order."""

    name: str
    meta: dict
    methods: list[TrackMethod]
    captured: dict[str, TrackPath]
    targets: dict[str, TrackPath]


def _encodable(record: TrackRecord) -> CheckedTrack:
    """The record in the form the writer encodes: times as ns (checked against what MCAP can hold), body
    quaternions normalised, each arm's segments joined; methods with no body sample are left out.

    Every position and quaternion is rounded to float32 (:func:`pipeline.canonical.to_float32`: 0.25 µm
    within 4 m; ``track.npz`` keeps 0.1 µm): the messages hold doubles, and zstd packs the zero low bits
    of such values, which makes the file 40% smaller."""
    sides = record.sides
    methods = [_method(n, m, sides) for n, m in record.methods.items() if len(m.body_times)]
    if not methods:
        raise ValueError("track methods: no method has a body sample")
    captured = {s: _path(*_joined(record.captured[s]), f"captured.{s}") for s in TRACK_SIDES if s in sides}
    targets = {s: _path(*_joined(record.targets[s]), f"targets.{s}") for s in TRACK_SIDES if s in record.targets}
    meta = {"capture": record.capture, "character": record.character, "methods": [m.name for m in methods],
            "schema": TRACK_SCHEMA, "schema_version": TRACK_SCHEMA_VERSION, "name": record.capture}
    return CheckedTrack(record.capture, meta, methods, captured, targets)


# ---------------------------------------------------------------------------------------------
# Messages (foxglove protobuf)
# ---------------------------------------------------------------------------------------------
def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // NS, nanos=ns % NS)


def _color(c: tuple[float, float, float, float]) -> Color:
    return Color(r=c[0], g=c[1], b=c[2], a=c[3])


def _at(p: list[float]) -> Pose:
    """The pose at point ``p`` (metres, world frame) with the identity orientation."""
    return Pose(position=Vector3(x=p[0], y=p[1], z=p[2]), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


_IDENTITY_POSE = _at([0.0, 0.0, 0.0])
#: Zero lifetime: an entity is shown until it is replaced.
_FOREVER = Duration(seconds=0, nanos=0)


def _tf_stream(methods: list[TrackMethod]) -> Iterator[tuple[int, bytes]]:
    """One ``FrameTransforms`` per distinct sample time: every body of every method sampled then."""
    order = sorted((ns, k, i) for k, m in enumerate(methods) for i, ns in enumerate(m.ns))
    start = 0
    while start < len(order):
        ns = order[start][0]
        stop = start
        while stop < len(order) and order[stop][0] == ns:
            stop += 1
        sec, nsec = divmod(ns, NS)
        msg = FrameTransforms()
        for _, k, i in order[start:stop]:
            m = methods[k]
            for body, p in zip(m.bodies, m.poses[i], strict=True):
                # Fields set in place: about twice as fast as building each sub-message and copying it in.
                tf = msg.transforms.add(parent_frame_id=TRACK_WORLD_FRAME, child_frame_id=f"{m.name}/{body}")
                tf.timestamp.seconds, tf.timestamp.nanos = sec, nsec
                tr, rot = tf.translation, tf.rotation
                tr.x, tr.y, tr.z = p[0], p[1], p[2]
                rot.x, rot.y, rot.z, rot.w = p[3], p[4], p[5], p[6]
        yield ns, msg.SerializeToString()
        start = stop


def _end_point_stream(path: TrackPath) -> Iterator[tuple[int, bytes]]:
    for ns, p in zip(path.ns, path.points, strict=True):
        yield ns, PoseInFrame(timestamp=_stamp(ns), frame_id=TRACK_WORLD_FRAME, pose=_at(p)).SerializeToString()


def _entity(
    stamp: Timestamp, eid: str, info: dict[str, str], lines: list[LinePrimitive] | None = None,
    spheres: list[SpherePrimitive] | None = None,
) -> SceneEntity:
    return SceneEntity(
        timestamp=stamp,
        frame_id=TRACK_WORLD_FRAME,
        id=eid,
        lifetime=_FOREVER,
        frame_locked=False,
        metadata=[KeyValuePair(key=k, value=v) for k, v in info.items()],
        lines=lines or [],
        spheres=spheres or [],
    )


def _line(path: TrackPath, color: tuple[float, float, float, float]) -> LinePrimitive:
    return LinePrimitive(
        type=LinePrimitive.LINE_STRIP,
        pose=_IDENTITY_POSE,
        thickness=_LINE_THICKNESS,
        scale_invariant=False,
        points=[Point3(x=p[0], y=p[1], z=p[2]) for p in path.points],
        color=_color(color),
    )


def _scene_update(
    ns: int, methods: list[TrackMethod], captured: dict[str, TrackPath], targets: dict[str, TrackPath]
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
    size = Vector3(x=_TARGET_DIAMETER, y=_TARGET_DIAMETER, z=_TARGET_DIAMETER)
    for side, tg in targets.items():
        spheres = [SpherePrimitive(pose=_at(p), size=size, color=_color(_TARGET_COLOR)) for p in tg.points]
        info = {"kind": TRACK_TARGETS, "side": side, "times": json.dumps(tg.times)}
        entities.append(_entity(stamp, f"{TRACK_TARGETS}/{side}", info, spheres=spheres))
    return SceneUpdate(deletions=[], entities=entities).SerializeToString()


# ---------------------------------------------------------------------------------------------
# The file
# ---------------------------------------------------------------------------------------------
def _tagged(k: int, channel: int, stream: Iterator[tuple[int, bytes]]) -> Iterator[tuple[int, int, int, bytes]]:
    return ((ns, k, channel, data) for ns, data in stream)


def _write_track(track: CheckedTrack, fh: BinaryIO) -> None:
    methods, captured, targets = track.methods, track.captured, track.targets
    w = start_writer(fh)
    w.add_metadata(
        TRACK_META_RECORD,
        {
            "schema": TRACK_SCHEMA,
            "schema_version": str(TRACK_SCHEMA_VERSION),
            "name": track.name,
            "meta": json.dumps(track.meta, allow_nan=False),
        },
    )
    # Each schema is the FileDescriptorSet of the official type and everything it uses.
    tf_schema = register_schema(w, FrameTransforms)
    scene_schema = register_schema(w, SceneUpdate)
    pose_schema = register_schema(w, PoseInFrame)
    streams = [(w.register_channel(TF_TOPIC, "protobuf", tf_schema), _tf_stream(methods))]
    paths_ch = w.register_channel(PATHS_TOPIC, "protobuf", scene_schema)
    firsts = [m.ns[0] for m in methods] + [p.ns[0] for p in captured.values()]
    firsts += [p.ns[0] for m in methods for p in m.paths.values()] + [p.ns[0] for p in targets.values() if p.ns]
    start = min(firsts)
    streams.append((paths_ch, iter([(start, _scene_update(start, methods, captured, targets))])))
    end_points = [(m.name, m.paths) for m in methods] + [(TRACK_CAPTURED, captured)]
    for source, paths in end_points:
        for side, p in paths.items():
            ch = w.register_channel(f"/{source}/{side}/end_point", "protobuf", pose_schema)
            streams.append((ch, _end_point_stream(p)))
    # Every stream is in time order: merged, the file is too (equal times keep the channel order above).
    for ns, _, ch, data in heapq.merge(*(_tagged(k, ch, it) for k, (ch, it) in enumerate(streams))):
        w.add_message(ch, ns, data, ns)
    w.finish()


def write_track_mcap(path: str | Path, record: TrackRecord) -> Path:
    """Write a capture's tracking results as an MCAP that Foxglove opens (3D panel, plots, raw messages).

    From the :class:`TrackRecord` (lengths in metres, world frame of the character, Z up; times in
    seconds, which must lie in [0, 2**32) and increase strictly to the nanosecond: ValueError naming the
    field otherwise, before anything is written). Atomic: a temporary file beside ``path``, then a rename.
    The file holds protobuf messages of Foxglove's official schemas (foxglove-schemas-protobuf; each
    channel's schema is the type's ``FileDescriptorSet``); log time = publish time = ``round(t * 1e9)``
    ns, and every ``timestamp`` the same time as a ``google.protobuf.Timestamp``:

    * metadata record ``dsmc.track``: ``schema``, ``schema_version`` (``"1"``), ``name`` (the capture) and
      ``meta`` (JSON: ``capture``, ``character``, ``methods``, ``schema``, ``schema_version``, ``name``);
    * ``/tf`` (``foxglove.FrameTransforms``): one message per distinct body sample time (the union
      over methods; one timeline when the methods share it), holding a transform ``world`` ->
      ``<method>/<body>`` for every body of every method sampled at that time;
    * ``/paths`` (``foxglove.SceneUpdate``): one message at the earliest time in the track; entities
      (frame ``world``, lifetime 0 = forever, not frame-locked) ``captured/<side>`` (grey line strip),
      ``<method>/<side>`` (line strip, one colour per method in order) and ``targets/<side>``
      (a red sphere per target; the target times in the entity's ``times`` metadata entry);
    * ``/<method>/<side>/end_point`` and ``/captured/<side>/end_point`` (``foxglove.PoseInFrame``,
      frame ``world``, identity orientation): one message per path sample.
    """
    checked = _encodable(record)
    return write_atomic(path, lambda fh: _write_track(checked, fh))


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


__all__ = ["PATHS_TOPIC", "TRACK_SCHEMA", "TRACK_SCHEMA_VERSION", "read_track_mcap_summary", "write_track_mcap"]
