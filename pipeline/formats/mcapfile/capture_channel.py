"""Our own lossless capture MCAP: :func:`write_capture_mcap`, and reading those files back exactly."""

from __future__ import annotations

import dataclasses
import io
import json
import math
from pathlib import Path
from typing import BinaryIO

import numpy as np
from mcap.records import Channel, Schema

from pipeline.canonical import (
    CAPTURE_SCHEMA,
    CAPTURE_SCHEMA_VERSION,
    Capture,
    Skeleton,
    Source,
    read_npy_header,
    write_atomic,
)
from pipeline.config import IngestConfig
from pipeline.errors import CaptureFormatError, SchemaError, one_line
from pipeline.formats.mcapfile.decoders import number
from pipeline.mcap_common import NS, TF_TOPIC, start_writer

#: Our own capture MCAP: the metadata record's ``schema`` and ``schema_version`` (checked on read).
MCAP_SCHEMA = "dsmc.capture.mcap"
MCAP_SCHEMA_VERSION = 1
#: Name of the metadata record that holds the capture's JSON meta (``Capture.meta_json()``).
META_RECORD = "dsmc.capture"
#: JSON schema name, topic and attachment names of our lossless per-frame channel.
FRAME_SCHEMA = "dsmc.CaptureFrame"
FRAME_TOPIC = "/dsmc/capture"
SKELETON_ATTACHMENTS = ("parents", "offsets", "rotations")
#: Attachments of ours carry this name prefix.
ATTACHMENT_PREFIX = "dsmc/"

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


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------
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


def _write(capture: Capture, fh: BinaryIO) -> None:
    w = start_writer(fh)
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
            w.add_attachment(
                0, 0, f"{ATTACHMENT_PREFIX}skeleton_{key}.npy", "application/x-npy",
                _npy(getattr(capture.skeleton, key)),
            )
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
        stamp = {"sec": ns // NS, "nsec": ns % NS}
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
    """Write ``capture`` as an MCAP that :func:`pipeline.formats.mcapfile.read` turns back into an equal Capture.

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


# ---------------------------------------------------------------------------------------------
# Reading back
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass
class OwnRecords:
    """What one pass over an MCAP file found of our own capture: meta record, frame messages, attachments."""

    meta: dict[str, str] | None = None
    frames: list[bytes] = dataclasses.field(default_factory=list)
    channel: bool = False
    attachments: dict[str, bytes] = dataclasses.field(default_factory=dict)

    @property
    def found(self) -> bool:
        """Whether the file is one of ours (its metadata record or its frame channel is there)."""
        return self.meta is not None or self.channel


def is_frame_channel(channel: Channel, schema: Schema | None) -> bool:
    """Whether ``channel`` is our lossless per-frame channel."""
    return schema is not None and schema.name == FRAME_SCHEMA and channel.message_encoding == "json"


def _load_npy(blob: bytes) -> np.ndarray:
    """An ``.npy`` attachment, its declared shape checked against its bytes before anything is allocated."""
    f = io.BytesIO(blob)
    shape, fortran, dtype = read_npy_header(f)
    if dtype.kind not in "biuf":
        raise ValueError(f"npy dtype {dtype} is not numeric")
    count = math.prod(shape)
    if count * dtype.itemsize != len(blob) - f.tell():
        raise ValueError(f"npy header declares {shape} {dtype}, not what its {len(blob)} bytes hold")
    return np.frombuffer(blob, dtype=dtype, count=count, offset=f.tell()).reshape(shape, order="F" if fortran else "C")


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
    i, t, pos = d["frame"], number(d["time"]), d["positions"]
    if isinstance(i, bool) or not isinstance(i, int) or not isinstance(pos, list) or len(pos) != n_p:
        raise ValueError("a frame message does not match the capture's points")
    row = np.array([_NAN3 if p is None else p for p in pos], dtype=np.float64).reshape(-1, 3)
    if row.shape != (n_p, 3):
        raise ValueError(f"frame {i}: positions are not [x, y, z] or null")
    return i, t, row


def read_own_capture(
    path: Path, own: OwnRecords, ended_early: str | None, data_end: bool, cfg: IngestConfig
) -> Capture:
    """The Capture that :func:`write_capture_mcap` saved, exactly (its own name and source).

    ``ended_early`` says where the file was cut short (None: it was not), ``data_end`` whether its
    DataEnd record was reached.
    """
    m = own.meta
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
        if len(own.frames) != n_t:
            cut = f"; the file ends early {ended_early}" if ended_early else ""
            raise CaptureFormatError(
                path, f"the capture holds {len(own.frames)} of its {n_t} frames (cut short?){cut}"
            )
        points = np.empty((n_t, n_p, 3))
        time = np.empty(n_t)
        for k, data in enumerate(own.frames):
            i, t, row = _frame_row(data, n_p)
            if i != k:
                raise ValueError(f"frame {k} is labelled {i}")
            points[k], time[k] = row, t
        skeleton = None
        if meta.get("joint_names") is not None:
            arrays = {}
            for key in SKELETON_ATTACHMENTS:
                blob = own.attachments.get(f"{ATTACHMENT_PREFIX}skeleton_{key}.npy")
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
        if ended_early and not data_end:
            warnings.append(f"the file ends early {ended_early}; every frame was read")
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
        raise CaptureFormatError(path, f"not a valid dsmc capture MCAP ({one_line(exc, 160)})") from None
