"""MCAP captures: ROS 1/2 and Foxglove poses, points and transforms in; our own lossless capture MCAP out.

The layers, each its own module: :mod:`.records` (the bounded record stream), :mod:`.decoders`
(mcap ``DecoderFactory`` plug-ins: messages -> samples), :mod:`.tracks` (one pass: samples per
point), :mod:`.tftree` (TF-tree composition), :mod:`.assemble` (tracks -> canonical Capture) and
:mod:`.capture_channel` (our own lossless files, written and read back).
"""

from __future__ import annotations

from pathlib import Path

from pipeline.canonical import Capture
from pipeline.config import IngestConfig
from pipeline.formats.mcapfile.assemble import foreign_capture
from pipeline.formats.mcapfile.capture_channel import (
    FRAME_TOPIC,
    MCAP_SCHEMA,
    MCAP_SCHEMA_VERSION,
    read_own_capture,
    write_capture_mcap,
)
from pipeline.formats.mcapfile.decoders import SUPPORTED
from pipeline.formats.mcapfile.records import MAX_CHUNK_BYTES
from pipeline.formats.mcapfile.tracks import scan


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
    found = scan(path)
    if found.own.found:
        return read_own_capture(path, found.own, found.ended_early, found.data_end, cfg)
    return foreign_capture(path, found, cfg)



__all__ = [
    "FRAME_TOPIC",
    "MAX_CHUNK_BYTES",
    "MCAP_SCHEMA",
    "MCAP_SCHEMA_VERSION",
    "SUPPORTED",
    "read",
    "write_capture_mcap",
]
