"""Canonical data types shared by every stage; units, frames and shapes are defined here once.

Conventions (every array in the pipeline follows them unless its docstring says otherwise):

* Lengths are in **metres**, times in **seconds**, angles in **radians**.
* The world frame is **right-handed with +Z up**. Readers convert Y-up files by a +90 degree rotation
  about X, i.e. ``(x, y, z)_Yup -> (x, -z, y)_Zup``; X-up files by -90 degrees about Y.
* ``T`` is the number of frames, ``P`` the number of points, ``J`` the number of skeleton joints.
* Rotations are unit quaternions in scalar-last order ``(x, y, z, w)`` (SciPy's convention).
* A gap is a sample whose ``valid`` flag is False; its coordinates are NaN. Nothing is interpolated
  at ingest: later stages decide what to fill.

Artefacts are saved as ``.npz`` with ``allow_pickle=False`` and carry a JSON header with a schema
version that is checked on load. Arrays handed out after construction or load are read-only.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from pipeline.errors import SchemaError

SIDES = ("left", "right")
"""The two arms, everywhere: landmarks, retargeted paths, the character's arms, results."""
ARM = ("shoulder", "elbow", "wrist", "hand")
"""The landmarks of each arm, proximal to distal."""
TORSO = ("sternum", "spine", "pelvis")
"""The torso's landmarks."""
LANDMARKS = tuple(f"{s}_{a}" for s in SIDES for a in ARM) + TORSO
"""Every landmark name: ``left_shoulder`` ... ``right_hand``, then ``sternum``, ``spine``, ``pelvis``."""

CAPTURE_SCHEMA = "dsmc.capture"
CAPTURE_SCHEMA_VERSION = 1

#: Largest uncompressed member we accept in a saved artefact (a guard against zip bombs).
MAX_MEMBER_BYTES = 4 << 30


def _readonly(a: np.ndarray, dtype: Any) -> np.ndarray:
    out = np.array(a, dtype=dtype, copy=True, order="C")
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class Source:
    """Where a capture came from, and what its file said about itself.

    Attributes:
        format: reader that parsed it: ``"bvh" | "c3d" | "trc" | "csv" | "mcap"``.
        file: the file's name (no folder, so outputs do not leak local paths).
        sha256: hex digest of the file's bytes.
        units: length unit of the file's coordinates as found (``"mm"``, ``"m"``, ``"cm"``,
            ``"inch"``, ``"cmu"`` ...), with `` (inferred)`` or `` (config)`` appended where the file
            did not state it.
        scale_to_m: factor that turned the file's coordinates into metres.
        up_axis: the file's up axis before conversion: ``"x" | "y" | "z"``.
        frames_in_file: frame count as stored (declared by the header where there is one, else the
            number of frames the file holds, before any T-pose frame is dropped).
        reader: the library or parser that read it, with its version (e.g. ``"ezc3d 1.7.2"``).
        extra: format-specific facts (JSON-serialisable), e.g. channel counts or MCAP topics.
    """

    format: str
    file: str
    sha256: str
    units: str
    scale_to_m: float
    up_axis: str
    frames_in_file: int
    reader: str
    extra: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "format": self.format,
            "file": self.file,
            "sha256": self.sha256,
            "units": self.units,
            "scale_to_m": self.scale_to_m,
            "up_axis": self.up_axis,
            "frames_in_file": self.frames_in_file,
            "reader": self.reader,
            "extra": dict(self.extra),
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Source:
        return cls(
            format=str(d["format"]),
            file=str(d["file"]),
            sha256=str(d["sha256"]),
            units=str(d["units"]),
            scale_to_m=float(d["scale_to_m"]),
            up_axis=str(d["up_axis"]),
            frames_in_file=int(d["frames_in_file"]),
            reader=str(d["reader"]),
            extra=dict(d.get("extra", {})),
        )


@dataclass(frozen=True, eq=False)
class Skeleton:
    """Joint hierarchy and rotations of a skeletal capture (BVH).

    The first ``J`` entries of ``Capture.point_names`` are the joints, in this order; End Sites
    follow them as extra points named ``<parent>_End`` (their positions are in ``Capture.points``).

    Attributes:
        joint_names: ``J`` joint names, parents before children.
        parents: ``(J,)`` int64, index of each joint's parent, ``-1`` for the root.
        offsets: ``(J, 3)`` float64, metres, canonical frame: each joint's rest offset from its parent
            (the root's is its rest position).
        rotations: ``(T, J, 4)`` float64 unit quaternions ``(x, y, z, w)``: each joint's rotation
            relative to its parent, expressed in the canonical frame, so that
            ``R_world[j] = R_world[parent] @ R_local[j]`` and
            ``p[j] = p[parent] + R_world[parent] @ offset[j]`` (with the joint's translation, where it
            has position channels, in place of its offset).
    """

    joint_names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    rotations: np.ndarray

    def __post_init__(self) -> None:
        j = len(self.joint_names)
        object.__setattr__(self, "joint_names", tuple(str(n) for n in self.joint_names))
        object.__setattr__(self, "parents", _readonly(self.parents, np.int64))
        object.__setattr__(self, "offsets", _readonly(self.offsets, np.float64))
        object.__setattr__(self, "rotations", _readonly(self.rotations, np.float64))
        if self.parents.shape != (j,) or self.offsets.shape != (j, 3):
            raise ValueError(f"skeleton arrays do not match {j} joints")
        if self.rotations.ndim != 3 or self.rotations.shape[1:] != (j, 4):
            raise ValueError(f"rotations must be (T, {j}, 4), got {self.rotations.shape}")
        if np.any(self.parents >= np.arange(j)):
            raise ValueError("parents must come before their children")


@dataclass(frozen=True, eq=False)
class Capture:
    """One capture: named 3-D points over time, in the canonical frame (see the module docstring).

    Attributes:
        name: short identifier, the input file's stem; outputs are named after it.
        point_names: ``P`` unique point names (markers or joint centres).
        points: ``(T, P, 3)`` float64, metres, right-handed, Z up; NaN where ``valid`` is False.
        valid: ``(T, P)`` bool, False marks a gap (occluded marker, negative residual, NaN ...).
        time: ``(T,)`` float64, seconds from the first frame (``time[0] == 0``), increasing.
        rate_hz: nominal frame rate in Hz (from the file, or estimated from ``time``).
        source: provenance and what the file said about itself.
        skeleton: hierarchy and joint rotations for skeletal formats, else None.
        warnings: what the reader noticed and worked around (one line each).
    """

    name: str
    point_names: tuple[str, ...]
    points: np.ndarray
    valid: np.ndarray
    time: np.ndarray
    rate_hz: float
    source: Source
    skeleton: Skeleton | None = None
    warnings: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.point_names)
        object.__setattr__(self, "point_names", names)
        object.__setattr__(self, "warnings", tuple(str(w) for w in self.warnings))
        pts = np.array(self.points, dtype=np.float64, copy=True)
        valid = np.array(self.valid, dtype=bool, copy=True)
        t = np.array(self.time, dtype=np.float64, copy=True)
        if pts.ndim != 3 or pts.shape[1:] != (len(names), 3):
            raise ValueError(f"points must be (T, {len(names)}, 3), got {pts.shape}")
        if valid.shape != pts.shape[:2]:
            raise ValueError(f"valid must be {pts.shape[:2]}, got {valid.shape}")
        if t.shape != (pts.shape[0],):
            raise ValueError(f"time must be ({pts.shape[0]},), got {t.shape}")
        if len(set(names)) != len(names):
            raise ValueError("point names must be unique")
        if t.size and (not np.isfinite(t).all() or t[0] != 0.0 or np.any(np.diff(t) <= 0)):
            raise ValueError("time must start at 0 and increase")
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz}")
        valid &= np.isfinite(pts).all(axis=2)
        pts[~valid] = np.nan
        if self.skeleton is not None and self.skeleton.rotations.shape[0] != pts.shape[0]:
            raise ValueError("skeleton rotations and points disagree on the frame count")
        for key, arr in (("points", pts), ("valid", valid), ("time", t)):
            arr.flags.writeable = False
            object.__setattr__(self, key, arr)
        object.__setattr__(self, "rate_hz", float(self.rate_hz))

    # -- derived facts -----------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.points.shape[1])

    @property
    def duration_s(self) -> float:
        return float(self.time[-1]) if self.n_frames else 0.0

    @property
    def gap_fraction(self) -> float:
        """Fraction of (frame, point) samples that are gaps."""
        return float(1.0 - self.valid.mean()) if self.valid.size else 1.0

    def bbox(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(lo, hi)``, each ``(3,)`` metres, over every valid sample; None if there is none."""
        if not self.valid.any():
            return None
        v = self.points[self.valid]
        return v.min(axis=0), v.max(axis=0)

    def index(self, name: str) -> int:
        try:
            return self.point_names.index(name)
        except ValueError:
            raise KeyError(name) from None

    def point(self, name: str) -> np.ndarray:
        """``(T, 3)`` metres, read-only view of one point's path (NaN in gaps)."""
        return self.points[:, self.index(name), :]

    def equals(self, other: Capture) -> bool:
        """Exact equality of every array and every recorded fact (NaN equals NaN)."""
        if not isinstance(other, Capture):
            return False
        same = (
            self.name == other.name
            and self.point_names == other.point_names
            and self.rate_hz == other.rate_hz
            and self.source == other.source
            and self.warnings == other.warnings
            and np.array_equal(self.points, other.points, equal_nan=True)
            and np.array_equal(self.valid, other.valid)
            and np.array_equal(self.time, other.time)
        )
        if not same or (self.skeleton is None) != (other.skeleton is None):
            return False
        if self.skeleton is None:
            return True
        a, b = self.skeleton, other.skeleton
        assert b is not None
        return (
            a.joint_names == b.joint_names
            and np.array_equal(a.parents, b.parents)
            and np.array_equal(a.offsets, b.offsets, equal_nan=True)
            and np.array_equal(a.rotations, b.rotations, equal_nan=True)
        )

    # -- persistence -------------------------------------------------------------------------
    def meta_json(self) -> dict[str, Any]:
        return {
            "schema": CAPTURE_SCHEMA,
            "schema_version": CAPTURE_SCHEMA_VERSION,
            "name": self.name,
            "point_names": list(self.point_names),
            "rate_hz": self.rate_hz,
            "source": self.source.to_json(),
            "warnings": list(self.warnings),
            "joint_names": None if self.skeleton is None else list(self.skeleton.joint_names),
        }

    def save(self, path: str | Path) -> Path:
        """Write ``path`` (``.npz``) atomically: a temporary file in the same folder, then a rename."""
        arrays: dict[str, np.ndarray] = {
            "meta": np.frombuffer(json.dumps(self.meta_json()).encode("utf-8"), dtype=np.uint8),
            "points": self.points,
            "valid": self.valid,
            "time": self.time,
        }
        if self.skeleton is not None:
            arrays["skeleton_parents"] = self.skeleton.parents
            arrays["skeleton_offsets"] = self.skeleton.offsets
            arrays["skeleton_rotations"] = self.skeleton.rotations
        return save_npz_atomic(path, arrays)

    @classmethod
    def load(cls, path: str | Path) -> Capture:
        """Read a capture written by :meth:`save`; the schema and its version are checked."""
        arrays = load_npz_safe(path)
        meta = read_meta(arrays, path, CAPTURE_SCHEMA, CAPTURE_SCHEMA_VERSION)
        try:
            skeleton = None
            if meta.get("joint_names") is not None:
                skeleton = Skeleton(
                    joint_names=tuple(meta["joint_names"]),
                    parents=arrays["skeleton_parents"],
                    offsets=arrays["skeleton_offsets"],
                    rotations=arrays["skeleton_rotations"],
                )
            return cls(
                name=str(meta["name"]),
                point_names=tuple(meta["point_names"]),
                points=arrays["points"],
                valid=arrays["valid"],
                time=arrays["time"],
                rate_hz=float(meta["rate_hz"]),
                source=Source.from_json(meta["source"]),
                skeleton=skeleton,
                warnings=tuple(meta.get("warnings", ())),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise SchemaError(path, f"not a valid capture file ({exc})") from None


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# Read once: os.umask can only be read by setting it, which is not safe while other threads create files.
_UMASK = _read_umask()


def write_atomic(path: str | Path, write: Callable[[BinaryIO], None]) -> Path:
    """Call ``write(fh)`` on a temporary file beside ``path``, then rename it into place.

    A crash or an exception leaves the previous ``path`` (if any) untouched and no temporary behind.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file private (0600); results are meant to be shared like any file the user writes.
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def save_npz_atomic(path: str | Path, arrays: Mapping[str, np.ndarray]) -> Path:
    """Write an uncompressed ``.npz`` atomically (see :func:`write_atomic`)."""
    return write_atomic(path, lambda fh: np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()}))


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` atomically (see :func:`write_atomic`)."""
    return write_atomic(path, lambda fh: fh.write(data))


def load_npz_safe(path: str | Path) -> dict[str, np.ndarray]:
    """Load every member of an ``.npz`` without pickle, refusing oversized or object members.

    Sizes declared inside the file are checked against :data:`MAX_MEMBER_BYTES` before anything is
    decompressed, so a hostile archive cannot make us allocate gigabytes.
    """
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if info.file_size > MAX_MEMBER_BYTES:
                    raise SchemaError(path, f"member {info.filename} declares {info.file_size} bytes")
        with np.load(path, allow_pickle=False) as npz:
            out: dict[str, np.ndarray] = {}
            for key in npz.files:
                arr = npz[key]
                arr.flags.writeable = False
                out[key] = arr
            return out
    except SchemaError:
        raise
    except FileNotFoundError:
        raise SchemaError(path, "no such file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise SchemaError(path, f"not a readable .npz artefact ({exc})") from None


def read_meta(arrays: Mapping[str, np.ndarray], path: str | Path, schema: str, version: int) -> dict[str, Any]:
    if "meta" not in arrays:
        raise SchemaError(path, "no metadata header; not a pipeline artefact")
    try:
        meta = json.loads(bytes(np.asarray(arrays["meta"], dtype=np.uint8)).decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise SchemaError(path, f"unreadable metadata header ({exc})") from None
    if not isinstance(meta, dict) or meta.get("schema") != schema:
        raise SchemaError(path, f"not a {schema} artefact")
    if meta.get("schema_version") != version:
        raise SchemaError(
            path, f"schema version {meta.get('schema_version')!r} is not supported (this code reads {version})"
        )
    return meta


def unique_names(names: Sequence[str], blank: str = "unnamed") -> tuple[tuple[str, ...], list[str]]:
    """Make labels unique and non-blank: ``A, A, ''`` becomes ``A, A_2, unnamed_3``.

    A new name never takes a label that the file uses elsewhere. Returns the new names and one
    message per renamed label (for the capture's warnings).
    """
    stripped = [str(n).strip() for n in names]
    reserved = set(stripped)
    seen: set[str] = set()
    out: list[str] = []
    notes: list[str] = []
    for i, name in enumerate(stripped):
        if name and name not in seen:
            cand = name
        else:
            base, k = (name, 2) if name else (blank, i + 1)
            cand = f"{base}_{k}"
            while cand in seen or cand in reserved:
                k += 1
                cand = f"{base}_{k}"
            why = "duplicate" if name else "blank"
            notes.append(f"label {i + 1} {name!r} is {why}; renamed {cand!r}")
        seen.add(cand)
        out.append(cand)
    return tuple(out), notes


# ---------------------------------------------------------------------------------------------
# Landmarks, resolved once per capture
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LandmarkTable:
    """A capture's landmarks (see :data:`LANDMARKS`), resolved once, on the capture's clock.

    Attributes:
        preset: the landmark preset that named them (``"config"`` where the user mapping alone did).
        sources: landmark -> the capture point names whose mean it is.
        sides: the arms whose shoulder, elbow and wrist all resolved.
        time: ``(T,)`` float64 s, the capture's clock.
        names: the ``L`` landmarks found, in :data:`LANDMARKS` order.
        positions: ``(T, L, 3)`` float64 m, canonical frame; NaN where ``valid`` is False.
        valid: ``(T, L)`` bool: every source point was seen (one-frame spikes are gaps).
        spikes: point name -> one-frame spikes (a teleporting marker) made gaps.
        frozen: point name -> seconds of its longest exactly-still stretch while the others moved.
        warnings: what was noticed while resolving them (spikes, frozen markers).
    """

    preset: str
    sources: Mapping[str, tuple[str, ...]]
    sides: tuple[str, ...]
    time: np.ndarray
    names: tuple[str, ...]
    positions: np.ndarray
    valid: np.ndarray
    spikes: Mapping[str, int] = field(default_factory=dict)
    frozen: Mapping[str, float] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "names", tuple(self.names))
        n, k = len(self.time), len(self.names)
        for key, dtype, shape in (("time", np.float64, (n,)), ("positions", np.float64, (n, k, 3)),
                                  ("valid", bool, (n, k))):
            arr = _readonly(getattr(self, key), dtype)
            if arr.shape != shape:
                raise ValueError(f"LandmarkTable.{key} must be {shape}, got {arr.shape}")
            object.__setattr__(self, key, arr)

    def has(self, landmark: str) -> bool:
        return landmark in self.names

    def path(self, landmark: str) -> tuple[np.ndarray, np.ndarray]:
        """``(T, 3)`` m (NaN in gaps) and ``(T,)`` bool validity of one landmark (read-only views)."""
        j = self.names.index(landmark)
        return self.positions[:, j], self.valid[:, j]

    def to_json(self) -> dict[str, Any]:
        return {"preset": self.preset, "sides": list(self.sides),
                "points": {k: list(v) for k, v in self.sources.items()}}


# ---------------------------------------------------------------------------------------------
# The character's skeleton, as the exporters see it
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class BodyTree:
    """The bodies that move (the root, and every body whose joint to its parent has DoFs), parents first.

    A body welded to its parent moves with it: it is left out, and its children hang from the nearest
    kept ancestor. Made by :func:`pipeline.sim.bodies.body_tree` (DART's joint types name the joints).

    Attributes:
        dof_names: the character's DoFs, in DART's order (what postures ``(F, n_dofs)`` index).
        names: the ``K`` body names.
        parents: ``(K,)`` index of each body's kept parent, -1 for the root.
        bodies: ``(K,)`` index of each into the character's ``body_names``.
        joints: the name of each body's joint to its parent; joint_types: its DART type.
        dofs: per body, the DoF indices (into the character's DoFs) of that joint.
        axes: per body, ``(n, 3)`` the world direction at rest (all DoFs zero) of each rotation axis of
            a 1- or 2-DoF joint (Revolute, Universal) and of an Euler joint's three, else ``(0, 3)``.
        rest: ``(K, 4, 4)`` each body's world transform at rest.
    """

    dof_names: tuple[str, ...]
    names: tuple[str, ...]
    parents: np.ndarray
    bodies: np.ndarray
    joints: tuple[str, ...]
    joint_types: tuple[str, ...]
    dofs: tuple[tuple[int, ...], ...]
    axes: tuple[np.ndarray, ...]
    rest: np.ndarray

    def translational(self) -> np.ndarray:
        """``(n_dofs,)`` bool: the DoFs that are lengths (a prismatic joint's, a free root's translation:
        DART orders a FreeJoint's coordinates rotation first), not angles."""
        out = np.zeros(len(self.dof_names), dtype=bool)
        for kind, dofs in zip(self.joint_types, self.dofs, strict=True):
            if kind == "PrismaticJoint":
                out[list(dofs)] = True
            elif kind == "FreeJoint":
                out[list(dofs[3:])] = True
        return out


# ---------------------------------------------------------------------------------------------
# track.npz: what a run recorded per capture
# ---------------------------------------------------------------------------------------------

TRACK_SCHEMA = "dsmc.track"
"""Schema of a capture's ``track.npz`` (what ``dsmc run`` recorded; plots, videos, exports and reports read it)."""
TRACK_SCHEMA_VERSION = 1

Segments = Sequence[tuple[np.ndarray, np.ndarray]]
"""Path segments: ``(times (N,) s, points (N, 3) m)`` each, in time order."""

_MAX_SEGMENTS = 100_000


@dataclass(frozen=True, eq=False)
class MethodTrack:
    """One method's simulation of a capture, as recorded (checked by :class:`TrackRecord`).

    Attributes:
        status, error: ``ok`` or ``failed`` and why (a diverging simulation).
        bodies: the ``B`` body names; dof_names: the ``n`` DoF names, in DART's order.
        times: ``(S,)`` s, capture clock, at ``run.record_hz``.
        q, qd, tau: ``(S, n)`` joint positions (rad), velocities (rad/s), generalized forces (N·m).
        end_points: side -> ``(S, 3)`` m, the end point (world frame).
        body_times: ``(F,)`` s at ``run.body_hz``; body_poses: ``(F, B, 7)`` world ``[x, y, z, qx, qy, qz, qw]``.
        targets: side -> per scored target: ``time``, ``point``, ``segment``, ``min_distance_m`` (null
            where never active), ``closest_time_s``, ``reached``.
    """

    status: str
    error: str
    bodies: tuple[str, ...]
    dof_names: tuple[str, ...]
    times: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    end_points: Mapping[str, np.ndarray]
    body_times: np.ndarray
    body_poses: np.ndarray
    targets: Mapping[str, list[dict[str, Any]]] = field(default_factory=dict)

    @property
    def sides(self) -> list[str]:
        return sorted(self.end_points)


@dataclass(frozen=True, eq=False)
class CaptureFigure:
    """The capture as drawn beside the simulation, in its own frame.

    Attributes:
        time: ``(T,)`` s; points: ``(T, P, 3)`` m, every capture point (NaN in gaps);
        landmarks: ``(T, L, 3)`` m; point_names, landmark_names: their names;
        bones: index pairs into the landmarks (the stick figure); rate_hz: the capture's frame rate.
    """

    time: np.ndarray
    points: np.ndarray
    landmarks: np.ndarray
    point_names: tuple[str, ...]
    landmark_names: tuple[str, ...]
    bones: tuple[tuple[int, int], ...]
    rate_hz: float


METHOD_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]*")
"""A method's name goes into array keys, topics and frame ids: letters, digits, ``_ . + -`` (no slash, no space)."""
RESERVED_SOURCES = ("captured", "targets")
"""Names the captured paths and the targets take beside the methods: no method may take them."""


@dataclass(frozen=True, eq=False)
class TrackRecord:
    """``<capture>/track.npz``: everything the plots, videos, exports and report are drawn from.

    Attributes:
        capture: the capture's name; character: the character's name.
        methods: method -> :class:`MethodTrack` (at least one).
        captured: side -> the retargeted captured end-point path, :data:`Segments` (world frame, m).
        targets: side -> the sub-sampled targets, one entry per captured segment.
        figure: the capture's own figure (:class:`CaptureFigure`).
        arm_length_m, shoulders (``(3,)`` m), arm_dofs (indices into the DoFs), torque_limits (N·m): per side.
        shapes: the character's drawable shapes: ``body``, ``kind``, ``size``, ``transform`` (4x4, body
            frame), ``rgba``.

    Made in code or by :meth:`load`, a record is checked once, when it is made (:meth:`_check`): every
    array's dtype, shape and finiteness, every index, every name; ValueError or TypeError naming the field
    (``methods.dsmc.body_poses``). Its arrays are float64.
    """

    capture: str
    character: str
    methods: Mapping[str, MethodTrack]
    captured: Mapping[str, Segments]
    targets: Mapping[str, Segments]
    figure: CaptureFigure
    arm_length_m: Mapping[str, float]
    shoulders: Mapping[str, Sequence[float]]
    arm_dofs: Mapping[str, Sequence[int]]
    torque_limits: Mapping[str, Sequence[float]]
    shapes: Sequence[Mapping[str, Any]] = ()

    def __post_init__(self) -> None:
        self._check()

    @property
    def sides(self) -> list[str]:
        """The arms with a captured path, sorted."""
        return sorted(self.captured)

    def _check(self) -> None:
        def arr(a: Any, key: str, shape: tuple[int | None, ...], finite: bool = True) -> None:
            if not isinstance(a, np.ndarray) or a.dtype.kind not in "fiu" or a.ndim != len(shape) or any(
                    want is not None and got != want for got, want in zip(a.shape, shape, strict=True)):
                got = f"dtype {a.dtype} and shape {a.shape}" if isinstance(a, np.ndarray) else type(a).__name__
                raise ValueError(f"{key}: expected numbers of shape {shape}, got {got}")
            if finite and not np.isfinite(a).all():
                raise ValueError(f"{key}: {int((~np.isfinite(a)).sum())} non-finite value(s)")

        def names(v: Any, key: str) -> None:
            if not isinstance(v, (tuple, list)) or not all(isinstance(x, str) and x for x in v):
                raise TypeError(f"{key}: expected a list of non-empty names")
            if len(set(v)) != len(v):
                raise ValueError(f"{key}: repeated names")

        if not self.captured:
            raise ValueError("captured: no arm has a path")
        for kind, paths in (("captured", self.captured), ("targets", self.targets)):
            for s in paths:
                if s not in SIDES:
                    raise ValueError(f"{kind}: unknown side {s!r}; sides are {', '.join(SIDES)}")
        if set(self.targets) != set(self.captured):
            raise ValueError(f"targets: sides {sorted(self.targets)} are not the captured ones {self.sides}")
        for kind, paths in (("captured", self.captured), ("targets", self.targets)):
            for s, segs in paths.items():
                if not 1 <= len(segs) <= _MAX_SEGMENTS or (kind == "targets" and len(segs) != len(self.captured[s])):
                    raise ValueError(f"{kind}.{s}: {len(segs)} segment(s)")
                for j, (t, p) in enumerate(segs):
                    arr(t, f"{kind}.{s}.{j}.times", (None,))
                    arr(p, f"{kind}.{s}.{j}.points", (len(t), 3))
                    if len(t) == 0:
                        raise ValueError(f"{kind}.{s}.{j}: empty")
        if not self.methods:
            raise ValueError("methods: none")
        for m, r in self.methods.items():
            key = f"methods.{m}"
            if not isinstance(m, str) or not METHOD_NAME.fullmatch(m) or m in RESERVED_SOURCES:
                raise ValueError(f"methods: method name {m!r} must be letters, digits, _ . + - (no slash or space), "
                                 f"and neither {' nor '.join(map(repr, RESERVED_SOURCES))}")
            names(r.bodies, f"{key}.bodies")
            names(r.dof_names, f"{key}.dof_names")
            arr(r.times, f"{key}.times", (None,))
            for q in ("q", "qd", "tau"):
                arr(getattr(r, q), f"{key}.{q}", (len(r.times), len(r.dof_names)))
            arr(r.body_times, f"{key}.body_times", (None,))
            arr(r.body_poses, f"{key}.body_poses", (len(r.body_times), len(r.bodies), 7))
            for s in self.captured:
                if s not in r.end_points:
                    raise ValueError(f"{key}.end_points: no {s} arm")
            for s, e in r.end_points.items():
                arr(e, f"{key}.end_points.{s}", (len(r.times), 3))
            if not isinstance(r.targets, Mapping) or not all(isinstance(v, list) for v in r.targets.values()):
                raise TypeError(f"{key}.targets: expected side -> list of target records")
            for s in self.captured:
                dofs = self.arm_dofs.get(s)
                if not isinstance(dofs, (list, tuple)) or not all(
                        isinstance(d, int) and not isinstance(d, bool) and 0 <= d < len(r.dof_names) for d in dofs):
                    raise ValueError(f"arm_dofs.{s}: does not index the {len(r.dof_names)} recorded joints of {m}")
        f = self.figure
        arr(f.time, "figure.time", (None,))
        names(f.landmark_names, "figure.landmark_names")
        arr(f.points, "figure.points", (len(f.time), len(f.point_names), 3), finite=False)
        arr(f.landmarks, "figure.landmarks", (len(f.time), len(f.landmark_names), 3), finite=False)
        if any(not (0 <= i < len(f.landmark_names)) for bone in f.bones for i in bone):
            raise ValueError("figure.bones: an index names no landmark")

    def save(self, path: str | Path) -> Path:
        """Write ``path`` atomically (schema :data:`TRACK_SCHEMA`)."""
        f = self.figure
        arrays: dict[str, np.ndarray] = {"capture/time": f.time, "capture/points": f.points,
                                         "capture/landmarks": f.landmarks}
        meta: dict[str, Any] = {
            "schema": TRACK_SCHEMA, "schema_version": TRACK_SCHEMA_VERSION, "capture": self.capture, "methods": {},
            "character": self.character,
            "capture_figure": {"point_names": list(f.point_names), "landmark_names": list(f.landmark_names),
                               "landmark_bones": [list(b) for b in f.bones], "rate_hz": f.rate_hz},
            "arm_length_m": dict(self.arm_length_m), "shoulders": {s: list(v) for s, v in self.shoulders.items()},
            "arm_dofs": {s: list(v) for s, v in self.arm_dofs.items()},
            "torque_limits": {s: list(v) for s, v in self.torque_limits.items()}, "shapes": list(self.shapes),
        }
        for m, r in self.methods.items():
            meta["methods"][m] = {"status": r.status, "error": r.error, "bodies": list(r.bodies),
                                  "dof_names": list(r.dof_names), "sides": r.sides, "targets": dict(r.targets)}
            arrays.update({f"{m}/times": r.times, f"{m}/q": r.q, f"{m}/qd": r.qd, f"{m}/tau": r.tau,
                           f"{m}/body_times": r.body_times, f"{m}/body_poses": r.body_poses})
            for s, e in r.end_points.items():
                arrays[f"{m}/end_{s}"] = e
        for kind, paths in (("captured", self.captured), ("targets", self.targets)):
            for s, segs in paths.items():
                for j, (t, p) in enumerate(segs):
                    arrays[f"{kind}/{s}/{j}/times"] = t
                    arrays[f"{kind}/{s}/{j}/points"] = p
        meta["segments"] = {s: len(v) for s, v in self.captured.items()}
        arrays["meta"] = np.frombuffer(json.dumps(finite_json(meta)).encode(), dtype=np.uint8)
        return save_npz_atomic(path, arrays)

    @classmethod
    def load(cls, folder: str | Path) -> TrackRecord:
        """Read ``folder/track.npz``: a missing, truncated, tampered, other-schema or malformed file is
        ``InputError(folder, "track.npz: ...")`` (never pickle; sizes checked before anything is read)."""
        from pipeline.errors import InputError

        folder = Path(folder)
        path = folder / "track.npz"
        try:
            arrays = load_npz_safe(path)
            meta = read_meta(arrays, path, TRACK_SCHEMA, TRACK_SCHEMA_VERSION)
        except InputError as exc:
            raise InputError(folder, f"track.npz: {exc.reason}") from None
        try:
            return _track_from(arrays, meta)
        except (KeyError, IndexError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(folder, f"track.npz: malformed ({type(exc).__name__}: {exc})") from None


def _track_from(arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> TrackRecord:
    """A record from a ``track.npz``'s arrays and header (the record checks itself)."""

    def num(key: str) -> np.ndarray:
        a = arrays[key]
        if a.dtype.kind not in "fiu":
            raise ValueError(f"{key} holds {a.dtype} values, not numbers")
        return np.asarray(a, dtype=np.float64)

    segments = meta["segments"]
    if not isinstance(segments, dict):
        raise TypeError("segments is not a mapping")
    paths: dict[str, dict[str, list[tuple[np.ndarray, np.ndarray]]]] = {"captured": {}, "targets": {}}
    for s, n in segments.items():
        if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= _MAX_SEGMENTS:
            raise ValueError(f"segments[{s!r}] = {n!r}")
        for kind, out in paths.items():
            out[s] = [(num(f"{kind}/{s}/{j}/times"), num(f"{kind}/{s}/{j}/points")) for j in range(n)]
    if not isinstance(meta["methods"], dict):
        raise TypeError("methods is not a mapping")
    methods = {
        m: MethodTrack(
            status=str(info.get("status", "ok")), error=str(info.get("error", "")), bodies=tuple(info["bodies"]),
            dof_names=tuple(info["dof_names"]), times=num(f"{m}/times"), q=num(f"{m}/q"), qd=num(f"{m}/qd"),
            tau=num(f"{m}/tau"), end_points={s: num(f"{m}/end_{s}") for s in info.get("sides", [])},
            body_times=num(f"{m}/body_times"), body_poses=num(f"{m}/body_poses"), targets=info.get("targets", {}))
        for m, info in meta["methods"].items()
    }
    fig = meta.get("capture_figure", {})
    figure = CaptureFigure(
        num("capture/time"), num("capture/points"), num("capture/landmarks"), tuple(fig.get("point_names", [])),
        tuple(fig.get("landmark_names", [])), tuple((int(a), int(b)) for a, b in fig.get("landmark_bones", [])),
        float(fig.get("rate_hz") or 0.0))
    shapes = meta.get("shapes", [])
    if not isinstance(shapes, list):
        raise TypeError("shapes is not a list")
    return TrackRecord(
        capture=str(meta.get("capture", "")), character=str(meta.get("character", "")), methods=methods,
        captured=paths["captured"], targets=paths["targets"], figure=figure,
        arm_length_m=dict(meta.get("arm_length_m", {})), shoulders=dict(meta.get("shoulders", {})),
        arm_dofs=dict(meta["arm_dofs"]), torque_limits=dict(meta.get("torque_limits", {})), shapes=shapes)


def finite_json(v: Any) -> Any:
    """``v`` with every NaN and infinity made None: JSON has neither."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: finite_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite_json(x) for x in v]
    if isinstance(v, np.generic):
        return finite_json(v.item())
    if isinstance(v, np.ndarray):
        return finite_json(v.tolist())
    return v
