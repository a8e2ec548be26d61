"""Captures: named 3-D points over time (BVH skeletons too), the landmark vocabulary, and a capture's landmarks."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.canonical.files import load_npz_safe, read_meta, readonly, save_npz_atomic
from pipeline.errors import SchemaError

SIDES = ("left", "right")
"""The two arms, everywhere: landmarks, retargeted paths, the character's arms, results."""
ARM = ("shoulder", "elbow", "wrist", "hand")
"""The landmarks of each arm, proximal to distal."""
TORSO = ("sternum", "spine", "pelvis")
"""The torso's landmarks."""
HAND_CUES = ("radial", "ulnar", "thumb")
"""Each hand's radial cue points (:data:`pipeline.anatomy.RADIAL_CUES`): its radial and ulnar wrist points
(Plug-in Gait ``WRA``/``WRB``, styloids), or the thumb's base (a skeleton's thumb joint)."""
HEAD = ("head_right", "head_left", "head_front", "head_back", "head_top", "head", "neck")
"""The head's landmarks: its right, left, front and back points (head markers, or their midpoints), its
top, and a skeleton's head and neck joints."""
PELVIS = ("pelvis_right", "pelvis_left", "pelvis_back")
"""The pelvis frame's points: the right and left ASIS (or hips), and the back (PSIS midpoint, sacrum)."""
THORAX = ("clav", "strn", "c7", "t10")
"""The thorax markers, by their Plug-in Gait names: jugular notch, xiphoid, C7 and T10 (or the nearest)."""
CORE_LANDMARKS = tuple(f"{s}_{a}" for s in SIDES for a in ARM) + TORSO
"""The landmarks that choose a preset (the hand path's): ``left_shoulder`` ... ``right_hand``, the torso's."""
LANDMARKS = CORE_LANDMARKS + tuple(f"{s}_{c}" for s in SIDES for c in HAND_CUES) + HEAD + PELVIS + THORAX
"""Every landmark name: :data:`CORE_LANDMARKS`, then per side the :data:`HAND_CUES` (``left_radial`` ...),
then :data:`HEAD`, :data:`PELVIS` and :data:`THORAX`."""

CAPTURE_SCHEMA = "dsmc.capture"
CAPTURE_SCHEMA_VERSION = 1



@dataclass(frozen=True)
class Source:
    """Where a capture came from, and what its file said about itself.

    Attributes:
        format: reader that parsed it: ``"bvh" | "c3d" | "trc" | "csv" | "mcap" | "tsv"``.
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
        subject: the subject (``Subject:`` prefix) the capture was cut to from a file holding several
            (:func:`pipeline.landmarks.pick`); None for a file's own capture.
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
    subject: str | None = None

    def to_json(self) -> dict[str, Any]:
        # A file's own capture stores no subject key, so its files stay as they were before subjects.
        subject = {} if self.subject is None else {"subject": self.subject}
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
            **subject,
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
            subject=None if d.get("subject") is None else str(d["subject"]),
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
        object.__setattr__(self, "parents", readonly(self.parents, np.int64))
        object.__setattr__(self, "offsets", readonly(self.offsets, np.float64))
        object.__setattr__(self, "rotations", readonly(self.rotations, np.float64))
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
        hand_only: the hands of a capture without arms (their wrist and hand landmarks only).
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
    hand_only: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "names", tuple(self.names))
        n, k = len(self.time), len(self.names)
        for key, dtype, shape in (("time", np.float64, (n,)), ("positions", np.float64, (n, k, 3)),
                                  ("valid", bool, (n, k))):
            arr = readonly(getattr(self, key), dtype)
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
        return {"preset": self.preset, "sides": list(self.sides), "hand_only": list(self.hand_only),
                "points": {k: list(v) for k, v in self.sources.items()}}


