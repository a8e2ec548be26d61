"""One pass over an MCAP file: its records decoded into per-point sample tracks (and our own capture's records)."""

from __future__ import annotations

import dataclasses
from array import array
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
from mcap.records import Attachment, Channel, DataEnd, Header, Message, Metadata, Schema

from pipeline.errors import one_line
from pipeline.formats.mcapfile.capture_channel import (
    ATTACHMENT_PREFIX,
    META_RECORD,
    OwnRecords,
    is_frame_channel,
)
from pipeline.formats.mcapfile.decoders import Sample, channel_decoder
from pipeline.formats.mcapfile.records import RecordStream

_INT64_MIN, _INT64_MAX = -(1 << 63), (1 << 63) - 1


@dataclasses.dataclass
class DecodedChannel:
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


def _decoded_channel(channel: Channel, schema: Schema | None) -> DecodedChannel | str:
    """A decoder for a supported channel, or the reason (one line) why it is not one."""
    dec = channel_decoder(channel, schema)
    if isinstance(dec, str):
        return dec
    return DecodedChannel(
        channel.topic, schema.name, channel.message_encoding, dec.kind, dec, dec.library,
        _is_static_topic(channel.topic),
    )


def frame_name(frame_id: str) -> str:
    """A TF frame's name: tf2 drops a leading slash (``/world`` and ``world`` are one frame)."""
    return frame_id.lstrip("/")


class Track:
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
        self.frames = array("l")  # index into Scan.frame_names: parent (transforms) or frame_id (points)
        self.values = array("d")
        self.static = array("b")

    # filled by assemble.finish_tracks: sorted unique stamps (n,) ns, values (n, 3 or 7), the one frame,
    # static or not
    stamp_ns: np.ndarray
    vals: np.ndarray
    frame: str
    is_static: bool


@dataclasses.dataclass
class Scan:
    """What one pass over the file found."""

    size: int
    profile: str = ""
    library: str = ""
    schemas: dict[int, Schema] = dataclasses.field(default_factory=dict)
    channels: dict[int, Channel] = dataclasses.field(default_factory=dict)
    # channel id -> its decoder, "own" (our frame channel) or why it is skipped
    decoders: dict[int, DecodedChannel | str] = dataclasses.field(default_factory=dict)
    counts: Counter = dataclasses.field(default_factory=Counter)
    orphans: int = 0
    tracks: dict[tuple[bool, str], Track] = dataclasses.field(default_factory=dict)
    frame_ids: dict[str, int] = dataclasses.field(default_factory=dict)
    frame_names: list[str] = dataclasses.field(default_factory=list)
    log_time_used: int = 0
    samples: int = 0
    data_end: bool = False
    ended_early: str | None = None
    own: OwnRecords = dataclasses.field(default_factory=OwnRecords)

    def frame_index(self, frame_id: str) -> int:
        name = frame_name(frame_id)
        i = self.frame_ids.get(name)
        if i is None:
            i = self.frame_ids[name] = len(self.frame_names)
            self.frame_names.append(name)
        return i

    def track(self, name: str, is_frame: bool) -> Track:
        key = (is_frame, name)
        tr = self.tracks.get(key)
        if tr is None:
            tr = self.tracks[key] = Track(name, is_frame, len(self.tracks))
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
            if is_frame_channel(ch, schema):
                dec = "own"
                self.own.channel = True
            else:
                dec = _decoded_channel(ch, schema)
            self.decoders[msg.channel_id] = dec
        if dec == "own":
            self.own.frames.append(msg.data)
            return
        if isinstance(dec, str) or self.own.found:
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
                dec.first_error = one_line(exc, 120)
            return
        for s, stamp in zip(samples, stamps, strict=True):
            self.log_time_used += s[3] == 0
            self.samples += 1
            if s[0] == "T":
                tr = self.track(frame_name(s[1]), True)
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


def scan(path: Path) -> Scan:
    """One linear pass: schemas, channels, decoded samples, our own records; faults become one line."""
    with RecordStream(path) as stream:
        result = Scan(size=stream.size)
        for rec in stream:
            if isinstance(rec, Message):
                result.on_message(rec)
            elif isinstance(rec, Schema):
                result.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                result.channels[rec.id] = rec
            elif isinstance(rec, Header):
                result.profile, result.library = rec.profile, rec.library
            elif isinstance(rec, Metadata) and rec.name == META_RECORD:
                result.own.meta = dict(rec.metadata)
            elif isinstance(rec, Attachment) and rec.name.startswith(ATTACHMENT_PREFIX):
                result.own.attachments[rec.name] = rec.data
            elif isinstance(rec, DataEnd):
                result.data_end = True
        result.ended_early = stream.ended_early
    return result
