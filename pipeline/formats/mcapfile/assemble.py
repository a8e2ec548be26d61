"""Capture assembly: the chosen sample tracks of a foreign MCAP on one timeline, composed to canonical points."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.canonical import Capture
from pipeline.config import IngestConfig
from pipeline.errors import CaptureFormatError, listing
from pipeline.formats._common import (
    estimate_rate,
    make_capture,
    resolve_rate,
    resolve_units,
    resolve_up,
    to_canonical,
)
from pipeline.formats.mcapfile.decoders import SUPPORTED
from pipeline.formats.mcapfile.tftree import Composer, Cycle
from pipeline.formats.mcapfile.tracks import DecodedChannel, Scan, Track
from pipeline.mcap_common import package_version


def finish_tracks(scan: Scan, warnings: list[str]) -> None:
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
            "samples in a frame other than their point's usual one were dropped: " + listing(reparented)
        )


def _select(path: Path, scan: Scan, cfg: IngestConfig) -> list[Track]:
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
            f"ingest.mcap_topics names {listing(missing)}, not in the file; "
            f"topics: {listing(topics) or 'none'}; frames: {listing(frames) or 'none'}",
        )
    return chosen


def _no_data_error(path: Path, scan: Scan) -> CaptureFormatError:
    found = []
    for cid, ch in sorted(scan.channels.items()):
        dec = scan.decoders.get(cid)
        schema = scan.schemas.get(ch.schema_id) if ch.schema_id else None
        what = dec if isinstance(dec, str) else (f"{schema.name} ({ch.message_encoding})" if schema else "no schema")
        found.append(f"{ch.topic} [{what}, {scan.counts[cid]} msgs]")
    usable = [d for d in scan.decoders.values() if isinstance(d, DecodedChannel)]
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
        parts.append(f"found {listing(found)}")
    elif scan.orphans:
        parts.append(f"{scan.orphans} messages refer to channels that have no Channel record")
    else:
        parts.append("the file holds no channels")
    if scan.ended_early:
        parts.append(f"the file ends early {scan.ended_early}")
    if not usable:
        parts.append(f"supported: {SUPPORTED}")
    return CaptureFormatError(path, "; ".join(parts))


def foreign_capture(path: Path, scan: Scan, cfg: IngestConfig) -> Capture:
    """The canonical Capture of a foreign file's scan: points, gaps, rate and ``Source.extra`` (see ``read``)."""
    warnings: list[str] = []
    if not scan.tracks:
        raise _no_data_error(path, scan)
    finish_tracks(scan, warnings)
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
    comp = Composer(timeline, frames)

    names, cols, oks, roots = [], [], [], {}
    dropped, cyclic = [], []
    for tr in chosen:
        try:
            root = comp.root(tr.frame)
            w = comp.world(tr.frame)
        except Cycle:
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
        warnings.append(f"transforms form a cycle; these points have no root and were dropped: {listing(cyclic)}")
    if not names:
        raise CaptureFormatError(path, "every point's transform chain is a cycle; nothing has a root frame")
    if dropped:
        dropped.sort(reverse=True)
        worst = [f"{n} {a}/{b}" for a, b, n in dropped]
        warnings.append(
            f"{sum(a for a, _, _ in dropped)} samples of {len(dropped)} chained points dropped: a link of their "
            f"chain had no transform at the same stamp (no interpolation): {listing(worst)}"
        )
    root_set = sorted(set(roots.values()))
    if len(root_set) > 1:
        warnings.append(
            f"points lie in {len(root_set)} unrelated frames ({listing(root_set)}); each is given in its own root"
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
    used = [d for d in scan.decoders.values() if isinstance(d, DecodedChannel)]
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
        reader=" + ".join([f"mcap {package_version('mcap')}", *libraries]),
        time_s=time_s,
        extra=extra,
        warnings=warnings,
    )
