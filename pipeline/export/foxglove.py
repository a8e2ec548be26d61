"""Tracking results out to Foxglove: simulated bodies, paths and targets as an MCAP that Foxglove Studio opens."""

from __future__ import annotations

import dataclasses
import heapq
import io
import json
import re
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from pipeline.errors import listing, one_line
from pipeline.mcap_common import NS, TF_TOPIC, start_writer
from pipeline.types import write_atomic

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
            [f"unknown {listing(extra)}"] if extra else []
        )
        raise ValueError(f"{where}: {'; '.join(parts)} (expected keys {', '.join(allowed)}){hint}")
    return value


def _track_floats(value: Any, key: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape`` (None: any length), ValueError naming ``key``."""
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nested lists
        raise ValueError(f"track {key}: not an array of numbers ({one_line(exc, 120)})") from None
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
        raise ValueError(f"track {key}: unknown side(s) {listing(extra)} (sides are {', '.join(TRACK_SIDES)})")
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
        raise ValueError(f"track {key}.bodies: repeated body name(s) {listing(dup)}")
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
        raise ValueError(f"track meta: not JSON-ready ({one_line(exc, 120)})") from None
    methods_in = d["methods"]
    if not isinstance(methods_in, dict) or not methods_in:
        raise ValueError("track methods: expected a non-empty dict method name -> {bodies, body_times, body_poses, paths}")
    methods = [_track_method(k, v) for k, v in methods_in.items()]
    captured = _track_sides(d["captured"], "captured", allow_empty=False)
    targets = _track_sides(d["targets"], "targets", allow_empty=True)
    return name, meta, methods, captured, targets


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // NS, "nsec": ns % NS}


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
    w = start_writer(fh)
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


__all__ = [
    "PATHS_TOPIC",
    "TRACK_SCHEMA",
    "TRACK_SCHEMA_VERSION",
    "read_track_mcap_summary",
    "write_track_mcap",
]
