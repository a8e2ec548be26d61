"""BVH reader: joint hierarchy and channel motion into a canonical skeletal Capture (joint centres by FK)."""

from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline import __version__
from pipeline.canonical import Capture, Skeleton, unique_names
from pipeline.config import IngestConfig
from pipeline.errors import CaptureFormatError
from pipeline.formats._common import (
    make_capture,
    read_text,
    resolve_rate,
    resolve_units,
    resolve_up,
    to_canonical,
    up_axis_matrix,
)

READER = f"pipeline.bvh {__version__}"

#: BVH files are Y up by convention; nothing in the format states otherwise.
FILE_UP = "y"

_AXIS = {"x": 0, "y": 1, "z": 2}
_IDENTITY_QUAT = np.array([0.0, 0.0, 0.0, 1.0])

#: Longest Frame Time taken as meant (seconds); a larger one is a broken header.
MAX_FRAME_TIME_S = 3600.0
#: Forward kinematics runs on pieces of about this many joint-frames (at least _FK_MIN_FRAMES frames).
_FK_CELLS = 1 << 18
_FK_MIN_FRAMES = 256
#: Quaternions turned into matrices per scipy call (bounds scipy's temporaries).
_QUAT_CHUNK = 1 << 14

# A leading T-pose (drop_tpose=auto) needs all of these. On the staged files the CMU conversions
# show a jump of 62-144x the median step, 0.19 body sizes, with 92-96% of frame 0's rotations at 0;
# no other file exceeds 4x, and none of those has more zeros in frame 0 than in frame 1.
#: The pose's jump from frame 0 to 1 exceeds the median later frame-to-frame step by this factor ...
TPOSE_SPIKE_RATIO = 8.0
#: ... and is large in itself: mean point displacement about the centroid, in body sizes ...
TPOSE_MIN_JUMP = 0.02
#: ... and frame 0 is near rest: at least this fraction of its rotation channels within 1 degree of 0.
TPOSE_MIN_ZERO_FRACTION = 0.5
#: Fewer frames than this cannot tell a T-pose from motion.
TPOSE_MIN_FRAMES = 10

_MOTION_RE = re.compile(r"\bMOTION\b")
_FRAMES_RE = re.compile(r"^\s*frames\s*:?\s*(\S*)\s*$", re.IGNORECASE)
_FRAME_TIME_RE = re.compile(r"^\s*frame\s*time\s*:?\s*(\S*)\s*$", re.IGNORECASE)


@dataclass
class _Joint:
    name: str
    parent: int
    line: int
    offset: np.ndarray | None = None
    #: channel names as written, lower-cased (e.g. "zrotation")
    channels: list[str] = field(default_factory=list)


@dataclass
class _Hierarchy:
    joints: list[_Joint]
    #: index of the joint each End Site hangs from
    end_parents: list[int]
    #: ``(E, 3)`` file units, file frame: End Site offsets from their joint
    end_offsets: np.ndarray

    @property
    def n_channels(self) -> int:
        return sum(len(j.channels) for j in self.joints)


def _fail(path: Path, reason: str) -> CaptureFormatError:
    return CaptureFormatError(path, reason)


def _tokens(text: str, first_line: int) -> list[tuple[str, int]]:
    """Every whitespace-separated token of ``text`` with its 1-based line number in the file."""
    out: list[tuple[str, int]] = []
    for i, line in enumerate(text.split("\n")):
        for tok in line.split():
            out.append((tok, first_line + i))
    return out


def _parse_hierarchy(path: Path, text: str) -> _Hierarchy:
    """Joints, End Sites and channel lists from the text before ``MOTION``."""
    toks = _tokens(text, 1)
    if not toks or toks[0][0].upper() != "HIERARCHY":
        raise _fail(path, "not a BVH file (it does not start with HIERARCHY)")
    joints: list[_Joint] = []
    end_parents: list[int] = []
    end_offsets: list[np.ndarray] = []
    # Stack of open blocks: a joint index, or -2 for an End Site block (whose parent is one below).
    stack: list[int] = []
    pending: tuple[str, int, int] | None = None  # (kind, joint index or parent, line) awaiting "{"
    end_offset: np.ndarray | None = None
    i, n = 1, len(toks)

    def numbers(k: int, count: int, what: str, line: int) -> list[float]:
        if k + count > n:
            raise _fail(path, f"line {line}: {what} is cut short (truncated HIERARCHY)")
        vals = []
        for tok, ln in toks[k : k + count]:
            try:
                v = float(tok)
            except ValueError:
                raise _fail(path, f"line {ln}: {what}: {tok[:40]!r} is not a number") from None
            if not math.isfinite(v):
                raise _fail(path, f"line {ln}: {what}: {tok[:40]!r} is not finite")
            vals.append(v)
        return vals

    while i < n:
        tok, line = toks[i]
        key = tok.upper()
        if pending is not None and tok != "{":
            raise _fail(path, f"line {line}: expected '{{' after {pending[0]}, found {tok[:40]!r}")
        if key in ("ROOT", "JOINT"):
            if key == "ROOT" and stack:
                raise _fail(path, f"line {line}: ROOT inside another joint")
            if key == "JOINT" and (not stack or stack[-1] < 0):
                raise _fail(path, f"line {line}: JOINT outside a joint block")
            # A name may hold spaces: it is the rest of the line (a "{" written there opens the block).
            j = i + 1
            words = []
            while j < n and toks[j][1] == line:
                words.append(toks[j][0])
                j += 1
            brace = bool(words) and words[-1].endswith("{")
            if brace:
                words[-1] = words[-1][:-1]
                if not words[-1]:
                    words.pop()
            parent = stack[-1] if stack else -1
            joints.append(_Joint(name=" ".join(words), parent=parent, line=line))
            if brace:
                stack.append(len(joints) - 1)
            else:
                pending = (key, len(joints) - 1, line)
            i = j
        elif key == "END":
            if not stack or stack[-1] < 0:
                raise _fail(path, f"line {line}: End Site outside a joint block")
            j = i + 1
            while j < n and toks[j][1] == line and toks[j][0] != "{":
                j += 1  # "Site" (and anything an exporter writes after it) names nothing we need
            end_offset = None
            if j < n and toks[j][0] == "{":
                stack.append(-2)
                j += 1
            else:
                pending = ("End Site", stack[-1], line)
            i = j
        elif tok == "{":
            if pending is None:
                raise _fail(path, f"line {line}: unexpected '{{'")
            kind, idx, _ = pending
            stack.append(-2 if kind == "End Site" else idx)
            if kind == "End Site":
                end_offset = None
            pending = None
            i += 1
        elif tok == "}":
            if not stack:
                raise _fail(path, f"line {line}: unmatched '}}'")
            top = stack.pop()
            if top == -2:
                if end_offset is None:
                    raise _fail(path, f"line {line}: End Site without OFFSET")
                end_parents.append(stack[-1])
                end_offsets.append(end_offset)
            elif joints[top].offset is None:
                raise _fail(path, f"line {joints[top].line}: joint {joints[top].name[:40]!r} has no OFFSET")
            i += 1
        elif key == "OFFSET":
            if not stack:
                raise _fail(path, f"line {line}: OFFSET outside a joint block")
            vals = np.array(numbers(i + 1, 3, "OFFSET", line))
            if stack[-1] == -2:
                end_offset = vals
            else:
                joints[stack[-1]].offset = vals
            i += 4
        elif key == "CHANNELS":
            if not stack or stack[-1] < 0:
                raise _fail(path, f"line {line}: CHANNELS outside a joint block")
            if i + 1 >= n:
                raise _fail(path, f"line {line}: CHANNELS is cut short (truncated HIERARCHY)")
            try:
                count = int(toks[i + 1][0])
            except ValueError:
                raise _fail(
                    path, f"line {line}: CHANNELS count {toks[i + 1][0][:40]!r} is not an integer"
                ) from None
            if count < 0:
                raise _fail(path, f"line {line}: CHANNELS count {count} is negative")
            if i + 2 + count > n:
                raise _fail(path, f"line {line}: CHANNELS is cut short (truncated HIERARCHY)")
            names = [t.lower() for t, _ in toks[i + 2 : i + 2 + count]]
            for name, (written, _) in zip(names, toks[i + 2 : i + 2 + count], strict=True):
                if len(name) != 9 or name[0] not in _AXIS or name[1:] not in ("position", "rotation"):
                    raise _fail(
                        path,
                        f"line {line}: unknown channel {written[:40]!r} (expected e.g. Xposition, Zrotation)",
                    )
            joints[stack[-1]].channels = names
            i += 2 + count
        else:
            raise _fail(path, f"line {line}: unexpected {tok[:40]!r} in HIERARCHY")
    if pending is not None or stack:
        raise _fail(path, "HIERARCHY is truncated (a joint block is never closed)")
    if not joints:
        raise _fail(path, "HIERARCHY holds no joints")
    offs = np.array(end_offsets, dtype=np.float64).reshape(-1, 3)
    return _Hierarchy(joints=joints, end_parents=end_parents, end_offsets=offs)


def _parse_motion(
    path: Path, text: str, first_line: int, n_channels: int
) -> tuple[int | None, str | None, np.ndarray, list[str]]:
    """The MOTION section after its keyword: ``(declared frames, Frame Time text, data, warnings)``.

    ``data`` is ``(T, C)`` float64, the channel values in file units and degrees, one row per frame
    present in the file (whatever the header declares: nothing is allocated from the declared count).
    """
    notes: list[str] = []
    lines = text.split("\n")
    declared: int | None = None
    frame_time: str | None = None
    # The first line is the rest of the MOTION line itself.
    if lines and lines[0].strip():
        raise _fail(path, f"line {first_line}: unexpected text after MOTION")
    k = 1
    while k < len(lines):
        s = lines[k]
        if not s.strip():
            k += 1
            continue
        m = _FRAMES_RE.match(s)
        if m:
            try:
                declared = int(m.group(1))
                if declared < 0:
                    raise ValueError
            except ValueError:
                notes.append(f"Frames: {m.group(1)[:40]!r} is not a frame count; counted the frames present")
                declared = None
            k += 1
            continue
        m = _FRAME_TIME_RE.match(s)
        if m:
            frame_time = m.group(1)
            k += 1
            continue
        break
    tokens: list[str] = []
    counts: list[int] = []
    line_no: list[int] = []
    for idx in range(k, len(lines)):
        row = lines[idx].split()
        if row:
            tokens.extend(row)
            counts.append(len(row))
            line_no.append(first_line + idx)
    n_rows = len(counts)
    bad = [r for r in range(n_rows) if counts[r] != n_channels]
    if bad and bad[-1] == n_rows - 1 and counts[-1] < n_channels:
        notes.append(
            f"line {line_no[-1]}: trailing partial frame ({counts[-1]} of {n_channels} values) dropped"
        )
        del tokens[len(tokens) - counts[-1] :]
        bad.pop()
        n_rows -= 1
    if bad:
        r = bad[0]
        raise _fail(path, f"line {line_no[r]}: expected {n_channels} channel values, found {counts[r]}")
    try:
        data = np.array(tokens, dtype=np.float64)
    except ValueError:
        raise _fail(path, _first_bad_value(lines, line_no, first_line)) from None
    data = data.reshape(n_rows, n_channels)
    if declared is not None and declared != n_rows:
        notes.append(f"the header declares {declared} frames but the file holds {n_rows}; used {n_rows}")
    return declared, frame_time, data, notes


def _first_bad_value(lines: list[str], line_no: list[int], first_line: int) -> str:
    """The reason for the error: the first motion line that numpy cannot read as numbers."""
    for ln in line_no:
        row = lines[ln - first_line].split()
        try:
            np.array(row, dtype=np.float64)
        except ValueError:
            for tok in row:
                try:
                    np.float64(tok)
                except ValueError:
                    return f"line {ln}: motion value {tok[:40]!r} is not a number"
            return f"line {ln}: motion values are not numbers"
    return "motion values are not numbers"


def _axis_quat(axis: int, angle_deg: np.ndarray) -> np.ndarray:
    """``(T, 4)`` quaternions xyzw of rotations by ``angle_deg`` ``(T,)`` degrees about file axis ``axis``
    (a non-finite angle gives a non-finite quaternion: a gap)."""
    return Rotation.from_euler("xyz"[axis], angle_deg[:, None], degrees=True).as_quat()


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of ``(..., 4)`` xyzw quaternions (the rotation ``R_a @ R_b``).

    Not scipy's ``Rotation.__mul__``: that costs about 1.4 us per rotation (scipy 1.17), 30 times this,
    and refuses the non-finite quaternions of gaps.
    """
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` unit xyzw quaternions -> ``(..., 3, 3)`` rotation matrices (NaN stays NaN)."""
    flat = q.reshape(-1, 4)
    out = np.empty((flat.shape[0], 3, 3))
    # In pieces: scipy keeps several quaternion-sized temporaries, which on a long take would add
    # more to the reader's peak than the matrices themselves.
    for a in range(0, flat.shape[0], _QUAT_CHUNK):
        part = flat[a : a + _QUAT_CHUNK]
        ok = np.isfinite(part).all(axis=1)
        if ok.all():
            out[a : a + part.shape[0]] = Rotation.from_quat(part).as_matrix()
        else:
            m = Rotation.from_quat(np.where(ok[:, None], part, _IDENTITY_QUAT)).as_matrix()
            m[~ok] = np.nan
            out[a : a + part.shape[0]] = m
    return out.reshape(q.shape[:-1] + (3, 3))


def _local_motion(h: _Hierarchy, data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint translation and rotation of every frame, in the file's frame and units.

    Args:
        data: ``(T, C)`` channel values (file units, degrees) in hierarchy order.

    Returns:
        ``(trans, quats)``: ``(T, J, 3)`` file units, each joint's offset from its parent with any
        position channels replacing the OFFSET axis by axis; ``(T, J, 4)`` xyzw, the joint's rotation
        relative to its parent, composed intrinsically in the listed channel order (``Zrotation
        Xrotation Yrotation`` gives ``Rz @ Rx @ Ry``).
    """
    n_frames = data.shape[0]
    n_joints = len(h.joints)
    trans = np.empty((n_frames, n_joints, 3))
    quats = np.zeros((n_frames, n_joints, 4))
    quats[..., 3] = 1.0
    col = 0
    for j, joint in enumerate(h.joints):
        assert joint.offset is not None
        trans[:, j, :] = joint.offset
        q = None
        for name in joint.channels:
            axis = _AXIS[name[0]]
            if name[1:] == "position":
                trans[:, j, axis] = data[:, col]
            else:
                qa = _axis_quat(axis, data[:, col])
                q = qa if q is None else _qmul(q, qa)
            col += 1
        if q is not None:
            quats[:, j, :] = q
    return trans, quats


def _forward_kinematics(
    parents: np.ndarray,
    trans: np.ndarray,
    quats: np.ndarray,
    end_parents: list[int],
    end_offsets: np.ndarray,
) -> np.ndarray:
    """World positions of joint centres then End Sites, in whatever frame and units the inputs use.

    Args:
        parents: ``(J,)`` parent index, ``-1`` for a root; parents come before children.
        trans: ``(T, J, 3)`` each joint's translation from its parent (a root's is its position).
        quats: ``(T, J, 4)`` xyzw local rotations, ``R_world[j] = R_world[parent] @ R_local[j]``.
        end_parents: ``E`` joint indices; end_offsets: ``(E, 3)`` End Site offsets from them.

    Returns:
        ``(T, J + E, 3)`` positions, same frame and units as ``trans``.
    """
    n_frames, n_joints = trans.shape[:2]
    out = np.empty((n_frames, n_joints + len(end_parents), 3))
    # In pieces of frames: the rotation matrices take 144 bytes per joint and frame, far more than
    # the file's few bytes per channel value.
    step = max(_FK_MIN_FRAMES, _FK_CELLS // max(n_joints, 1))
    for a in range(0, n_frames, step):
        t = slice(a, a + step)
        local = _quat_to_matrix(quats[t])
        world_r = np.empty_like(local)
        pos = out[t]
        for j in range(n_joints):
            p = parents[j]
            if p < 0:
                world_r[:, j] = local[:, j]
                pos[:, j] = trans[t, j]
            else:
                world_r[:, j] = world_r[:, p] @ local[:, j]
                pos[:, j] = pos[:, p] + np.einsum("tab,tb->ta", world_r[:, p], trans[t, j])
        for e, (p, off) in enumerate(zip(end_parents, end_offsets, strict=True)):
            pos[:, n_joints + e] = pos[:, p] + world_r[:, p] @ off
    return out


def _pose_extent(positions: np.ndarray, body: np.ndarray) -> tuple[float | None, np.ndarray]:
    """The body's size and per-axis extent, medians over (a sample of) frames, in file units.

    Args:
        positions: ``(T, P, 3)`` file units, file frame (joint centres and End Sites).
        body: ``(P,)`` bool, the points that make up the body. Root joints are left out by the
            caller: a floor-level root (Bandai's ``joint_Root``) would otherwise add the distance
            the body travels from it to the size.

    Returns:
        ``(size, extent)``: the median of each frame's largest bounding-box side (None if no frame
        has two finite points), and ``(3,)`` the median bounding-box side along each file axis.
    """
    pts = positions[:, body, :]
    # A long take needs no more than a few hundred frames for a stable median.
    pts = pts[:: max(1, pts.shape[0] // 256)]
    finite = np.isfinite(pts).all(axis=2)
    usable = finite.sum(axis=1) >= 2
    if not usable.any():
        return None, np.full(3, np.nan)
    pts = pts[usable]
    masked = np.where(finite[usable][..., None], pts, np.nan)
    side = np.nanmax(masked, axis=1) - np.nanmin(masked, axis=1)  # (T', 3)
    size = float(np.median(side.max(axis=1)))
    return (size if size > 0 else None), np.median(side, axis=0)


def _tpose_evidence(
    positions: np.ndarray, body: np.ndarray, data: np.ndarray, rot_cols: np.ndarray, size: float | None
) -> tuple[bool, str]:
    """Whether frame 0 is an added T-pose, and why (for the warning).

    CMU's cgspeed conversions prepend a rest pose: its rotations are (near) zero and the pose
    jumps to the first captured frame, far more than any later frame-to-frame step.

    Args:
        positions: ``(T, P, 3)`` file units, file frame.
        body: ``(P,)`` bool, the points whose shape is the pose; it is measured about their centroid,
            so that travel (a walk) is not mistaken for a change of pose.
        data: ``(T, C)`` channel values (degrees for rotation channels).
        rot_cols: indices of the rotation channels in ``data``.
        size: body size in file units (from ``_pose_extent``), or None.
    """
    n_frames = positions.shape[0]
    if n_frames < TPOSE_MIN_FRAMES or not size or rot_cols.size == 0:
        return False, "too few frames or no rotation channels to tell"
    pts = positions[: 2 + 240, body, :]  # frame 0's jump and the median of the 240 steps after it
    rel = pts - np.nanmean(pts, axis=1, keepdims=True)
    step = np.linalg.norm(np.diff(rel, axis=0), axis=2)
    step = np.nanmean(step, axis=1) / size  # (T-1,) mean joint displacement per frame, in body sizes
    jump = float(step[0])
    later = step[1 : min(len(step), 1 + 240)]
    later = later[np.isfinite(later)]
    typical = float(np.median(later)) if later.size else math.inf
    zero_frac = float(np.mean(np.abs(data[0, rot_cols]) < 1.0))
    first_zero_frac = float(np.mean(np.abs(data[1, rot_cols]) < 1.0))
    ratio = jump / typical if typical > 0 else math.inf
    why = (
        f"pose jump 0->1 {jump:.3g} body sizes, {ratio:.3g}x the median step; "
        f"{zero_frac:.0%} of frame 0 rotations near 0 (frame 1: {first_zero_frac:.0%})"
    )
    ok = (
        math.isfinite(jump)
        and ratio > TPOSE_SPIKE_RATIO
        and jump > TPOSE_MIN_JUMP
        and zero_frac >= TPOSE_MIN_ZERO_FRACTION
        and zero_frac > first_zero_frac
    )
    return ok, why


def read(path: Path, cfg: IngestConfig) -> Capture:
    """Read one BVH file into the canonical Capture.

    Points are the ``J`` joint centres by forward kinematics, then one ``<joint>_End`` per End Site,
    in metres, Z up (the file is taken as Y up unless ``cfg.up_axis`` says otherwise). The unit is
    inferred from the body's size unless ``cfg.units`` sets it. A leading T-pose frame is dropped
    per ``cfg.drop_tpose``. ``Source.extra`` holds ``joints``, ``end_sites``, ``channels``,
    ``frames_present``, ``frame_time_s``, ``tpose_dropped`` (with the evidence in ``tpose_check``)
    and ``body_size_file_units``.
    """
    path = Path(path)
    text = read_text(path)
    m = _MOTION_RE.search(text)
    if m is None:
        if text.lstrip().upper().startswith("HIERARCHY"):
            _parse_hierarchy(path, text)  # a truncated HIERARCHY says so; a complete one has no MOTION
            raise _fail(path, "no MOTION section")
        raise _fail(path, "not a BVH file (it does not start with HIERARCHY)")
    h = _parse_hierarchy(path, text[: m.start()])
    n_channels = h.n_channels
    if n_channels == 0:
        raise _fail(path, "the HIERARCHY declares no channels, so the motion cannot be read")
    motion_line = text.count("\n", 0, m.start()) + 1
    declared, frame_time_text, data, warn = _parse_motion(path, text[m.end() :], motion_line, n_channels)
    n_present = data.shape[0]
    if n_present == 0:
        raise _fail(path, "the MOTION section holds no frames")

    file_rate: float | None = None
    frame_time = math.nan
    if frame_time_text is not None:
        try:
            frame_time = float(frame_time_text)
        except ValueError:
            pass
    if 0 < frame_time <= MAX_FRAME_TIME_S and math.isfinite(1.0 / frame_time):
        file_rate = 1.0 / frame_time
    else:
        problem = (
            "no Frame Time line"
            if frame_time_text is None
            else f"Frame Time {frame_time_text[:40]!r} is not a positive number of seconds"
        )
        if cfg.rate_hz is None:
            raise _fail(path, f"{problem}; set ingest.rate_hz")
        warn.append(f"{problem}; used the configured rate")
    rate = resolve_rate(path, file_rate, cfg, warn)

    names = [j.name for j in h.joints]
    parents = np.array([j.parent for j in h.joints], dtype=np.int64)
    n_joints = len(h.joints)
    names += [f"{names[p]}_End" for p in h.end_parents]

    body = np.ones(len(names), dtype=bool)
    body[np.flatnonzero(parents < 0)] = False
    if body.sum() < 2:
        body[:] = True
    rot_cols = np.array(
        [k for k, name in enumerate(ch for j in h.joints for ch in j.channels) if name[1:] == "rotation"],
        dtype=np.int64,
    )
    with np.errstate(all="ignore"), warnings.catch_warnings():
        # Non-finite channel values (nan, 1e999) end as gaps; numpy's warnings about them are noise.
        warnings.simplefilter("ignore", RuntimeWarning)
        trans, quats = _local_motion(h, data)
        raw = _forward_kinematics(parents, trans, quats, h.end_parents, h.end_offsets)
        size, extent = _pose_extent(raw, body)
        is_tpose, why = _tpose_evidence(raw, body, data, rot_cols, size)
        # An Euler channel that jumps by more than 180 degrees from one frame to the next wraps near +-180 (or
        # turns to the other angle triple of the same rotation): each frame is read as the rotation it
        # writes, so the joints' positions do not jump; it is said, as it would trip a naive consumer.
        wraps = np.abs(np.diff(data[:, rot_cols], axis=0)) > 180.0 if rot_cols.size and len(data) > 1 else None
    if wraps is not None:
        n_wraps = int(wraps[1:].sum() if is_tpose and cfg.drop_tpose == "auto" else wraps.sum())
        if n_wraps:
            warn.append(f"{n_wraps} rotation channel value(s) jump by more than 180 degrees between frames (Euler "
                        "angles wrapping near +-180): read as the rotations they are, so the joints do not jump")
    del data, trans  # a long take's arrays are what the reader's memory peaks on: keep only what is used
    units, scale, unit_warning = resolve_units(None, cfg, size)
    if unit_warning:
        warn.append(unit_warning)
    up = resolve_up(FILE_UP, cfg)
    if cfg.up_axis == "auto" and np.all(np.isfinite(extent)):
        along = _AXIS[up]
        if extent[along] < 0.5 * extent.max():
            longest = "xyz"[int(np.argmax(extent))]
            warn.append(
                f"the body is longest along file {longest}, not along {up} (the BVH up axis): "
                f"if the file is {longest}-up, set ingest.up_axis={longest}"
            )
    drop = False
    if cfg.drop_tpose == "always":
        if n_present > 1:
            drop = True
            warn.append("dropped frame 0 as a T-pose (drop_tpose=always)")
        else:
            warn.append("drop_tpose=always: frame 0 kept, it is the only frame")
    elif cfg.drop_tpose == "auto" and is_tpose:
        drop = True
        warn.append(f"dropped frame 0: a leading T-pose ({why})")
    if drop:
        raw, quats = raw[1:], quats[1:]

    c = up_axis_matrix(up)
    with np.errstate(all="ignore"):
        points = to_canonical(raw, scale, up)
        # R' = C R C^T for a proper rotation C: the quaternion's vector part turns with C, w stays.
        rot = np.concatenate([quats[..., :3] @ c.T, quats[..., 3:]], axis=-1)
    del raw, quats
    offsets = to_canonical(np.stack([j.offset for j in h.joints]), scale, up)

    uniq, _ = unique_names(names)  # the same renaming that make_capture applies (and reports)
    skeleton = Skeleton(joint_names=uniq[:n_joints], parents=parents, offsets=offsets, rotations=rot)
    extra = {
        "joints": n_joints,
        "end_sites": len(h.end_parents),
        "channels": n_channels,
        "frames_present": n_present,
        "frame_time_s": frame_time if file_rate else None,
        "tpose_dropped": drop,
        "tpose_check": why,
        "body_size_file_units": size,
    }
    return make_capture(
        path,
        fmt="bvh",
        names=names,
        points=points,
        valid=None,
        rate_hz=rate,
        units=units,
        scale_to_m=scale,
        up_axis=up,
        frames_in_file=declared if declared is not None else n_present,
        reader=READER,
        extra=extra,
        warnings=warn,
        skeleton=skeleton,
    )
