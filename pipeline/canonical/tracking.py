"""What a run records and the exporters read: the character's body tree, and a capture's ``track.npz``."""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.canonical.capture import SIDES
from pipeline.canonical.files import (
    finite_json,
    load_npz_safe,
    pack_steps,
    read_meta,
    save_npz_atomic,
    to_float32,
    unpack_steps,
)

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
        centres: ``(K, 3)`` m, each body's joint centre (the origin of its joint to its parent) in the
            body's own frame: zero where the body's frame sits on its joint, as on the built-in arms; not
            zero for the torso above a waist, or a model file's body whose joint is offset.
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
    centres: np.ndarray

    def joint_centres(self, transforms: np.ndarray) -> np.ndarray:
        """``(..., K, 3)`` world joint centres from the bodies' world transforms ``(..., K, 4, 4)``."""
        return np.einsum("...kij,kj->...ki", transforms[..., :3, :3], self.centres) + transforms[..., :3, 3]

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
TRACK_SCHEMA_VERSION = 3
"""3: values as whole multiples of a stated step, differenced in time (:meth:`TrackRecord.save`); 2 (read too):
deflate-compressed float32 values, no joint velocities; 1 (refused) was uncompressed float64."""
_READ_ALSO = (2,)

#: The steps :meth:`TrackRecord.save` rounds to: angles 1e-7 rad (6e-6 degrees; the exports print 1e-4) and
#: lengths 0.1 µm (they print 1 µm), both finer than float32 was at pi rad or 4 m; torques 1e-6 N·m;
#: a quaternion's components 1e-8 (a rotation within 2e-8 rad).
ANGLE_STEP = LENGTH_STEP = 1e-7
TORQUE_STEP = 1e-6
QUATERNION_STEP = 1e-8
_POSE_STEPS = [LENGTH_STEP] * 3 + [QUATERNION_STEP] * 4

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
        q, tau: ``(S, n)`` joint positions (rad) and generalized forces (N·m). (The joint velocities are
            not stored: nothing that is drawn or exported from a record reads them.)
        end_points: side -> ``(S, 3)`` m, the end point (the character's torso-fixed frame: its world frame with the torso at neutral).
        body_times: ``(F,)`` s at ``run.body_hz``; body_poses: ``(F, B, 7)`` world ``[x, y, z, qx, qy, qz, qw]``.
        targets: side -> per scored target: ``time``, ``point``, ``segment``, ``min_distance_m`` (null
            where never active), ``closest_time_s``, ``reached``.
        penetration_m: ``(S,)`` m or None: at each recorded time the deepest penetration between two of
            the character's bodies (DART's contacts' ``penetrationDepth``; 0 without contact, NaN where
            the character has no self-collision); None in records written before it was recorded.
        penetration_pair: ``S`` strings, that contact's two bodies ``"a|b"`` (``""`` without contact);
            empty where ``penetration_m`` is None.
    """

    status: str
    error: str
    bodies: tuple[str, ...]
    dof_names: tuple[str, ...]
    times: np.ndarray
    q: np.ndarray
    tau: np.ndarray
    end_points: Mapping[str, np.ndarray]
    body_times: np.ndarray
    body_poses: np.ndarray
    targets: Mapping[str, list[dict[str, Any]]] = field(default_factory=dict)
    penetration_m: np.ndarray | None = None
    penetration_pair: tuple[str, ...] = ()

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
        point_bones: index pairs into the points, a skeletal capture's whole skeleton (each joint to its
            parent, each End Site to its joint); empty for markers.
    """

    time: np.ndarray
    points: np.ndarray
    landmarks: np.ndarray
    point_names: tuple[str, ...]
    landmark_names: tuple[str, ...]
    bones: tuple[tuple[int, int], ...]
    rate_hz: float
    point_bones: tuple[tuple[int, int], ...] = ()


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
            for q in ("q", "tau"):
                arr(getattr(r, q), f"{key}.{q}", (len(r.times), len(r.dof_names)))
            arr(r.body_times, f"{key}.body_times", (None,))
            arr(r.body_poses, f"{key}.body_poses", (len(r.body_times), len(r.bodies), 7))
            for s in self.captured:
                if s not in r.end_points:
                    raise ValueError(f"{key}.end_points: no {s} arm")
            for s, e in r.end_points.items():
                arr(e, f"{key}.end_points.{s}", (len(r.times), 3))
            if r.penetration_m is not None:
                arr(r.penetration_m, f"{key}.penetration_m", (len(r.times),), finite=False)
                if len(r.penetration_pair) != len(r.times) or not all(isinstance(x, str) for x in r.penetration_pair):
                    raise ValueError(f"{key}.penetration_pair: expected {len(r.times)} strings")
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
        if any(not (0 <= i < len(f.point_names)) for bone in f.point_bones for i in bone):
            raise ValueError("figure.point_bones: an index names no point")

    def save(self, path: str | Path) -> Path:
        """Write ``path`` atomically (schema :data:`TRACK_SCHEMA`), deflate-compressed.

        Times stay float64: they are the clock of every export frame and MCAP stamp. Every other array is
        stored as whole multiples of a step (:data:`ANGLE_STEP`, :data:`LENGTH_STEP`, :data:`TORQUE_STEP`,
        :data:`QUATERNION_STEP`; joint positions mix angles and a free root's lengths, both 1e-7), differenced
        in time (:func:`~pipeline.canonical.files.pack_steps`, the header's ``packed`` entry says how): three
        times for the smooth 200 Hz joint positions and end points (13% smaller than twice), twice for the rest;
        the rounding, at most half a step, is the only loss, finer than the float32 of schema 2 on joint
        angles and on positions within 4 m. An array that cannot be so packed (a gap's NaN, a diverged
        simulation's torques) is stored as float32, or float64 beyond float32's range; penetration depths
        (NaN without self-collision) always are. Body quaternions are stored on one hemisphere from sample
        to sample (q and -q are one rotation), which keeps their differences small. The metrics are
        computed before, from the simulation's own values; :meth:`load` hands the stored ones back as float64.
        """
        f = self.figure
        arrays: dict[str, np.ndarray] = {}
        packed: dict[str, dict[str, Any]] = {}

        def put(key: str, a: np.ndarray, step: float | list[float], order: int = 2) -> None:
            planes = pack_steps(a, step, order)
            if planes is None:
                arrays[key] = to_float32(a)
            else:
                arrays[key] = planes
                packed[key] = {"shape": list(np.shape(a)), "step": step, "order": order}

        arrays["capture/time"] = f.time
        put("capture/points", f.points, LENGTH_STEP)
        put("capture/landmarks", f.landmarks, LENGTH_STEP)
        meta: dict[str, Any] = {
            "schema": TRACK_SCHEMA, "schema_version": TRACK_SCHEMA_VERSION, "capture": self.capture, "methods": {},
            "character": self.character,
            "capture_figure": {"point_names": list(f.point_names), "landmark_names": list(f.landmark_names),
                               "landmark_bones": [list(b) for b in f.bones], "rate_hz": f.rate_hz,
                               "point_bones": [list(b) for b in f.point_bones]},
            "arm_length_m": dict(self.arm_length_m), "shoulders": {s: list(v) for s, v in self.shoulders.items()},
            "arm_dofs": {s: list(v) for s, v in self.arm_dofs.items()},
            "torque_limits": {s: list(v) for s, v in self.torque_limits.items()}, "shapes": list(self.shapes),
        }
        for m, r in self.methods.items():
            meta["methods"][m] = {"status": r.status, "error": r.error, "bodies": list(r.bodies),
                                  "dof_names": list(r.dof_names), "sides": r.sides, "targets": dict(r.targets)}
            arrays.update({f"{m}/times": r.times, f"{m}/body_times": r.body_times})
            put(f"{m}/q", r.q, ANGLE_STEP, 3)
            put(f"{m}/tau", r.tau, TORQUE_STEP)
            put(f"{m}/body_poses", _one_hemisphere(r.body_poses), _POSE_STEPS)
            for s, e in r.end_points.items():
                put(f"{m}/end_{s}", e, LENGTH_STEP, 3)
            if r.penetration_m is not None:
                # The pairs as indices into a list of names in the header (-1: no contact).
                pairs = sorted({x for x in r.penetration_pair if x})
                index = {x: i for i, x in enumerate(pairs)}
                arrays[f"{m}/penetration_m"] = to_float32(r.penetration_m)
                arrays[f"{m}/penetration_pair"] = np.array([index.get(x, -1) for x in r.penetration_pair], dtype=np.int32)
                meta["methods"][m]["penetration_pairs"] = pairs
        for kind, paths in (("captured", self.captured), ("targets", self.targets)):
            for s, segs in paths.items():
                for j, (t, p) in enumerate(segs):
                    arrays[f"{kind}/{s}/{j}/times"] = t
                    put(f"{kind}/{s}/{j}/points", p, LENGTH_STEP)
        meta["segments"] = {s: len(v) for s, v in self.captured.items()}
        meta["packed"] = packed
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
            meta = read_meta(arrays, path, TRACK_SCHEMA, TRACK_SCHEMA_VERSION, older="dsmc run makes it again",
                             also=_READ_ALSO)
        except InputError as exc:
            raise InputError(folder, f"track.npz: {exc.reason}") from None
        try:
            return _track_from(arrays, meta)
        except (KeyError, IndexError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(folder, f"track.npz: malformed ({type(exc).__name__}: {exc})") from None


def _track_from(arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> TrackRecord:
    """A record from a ``track.npz``'s arrays and header (the record checks itself)."""

    packed = meta.get("packed", {})  # schema 2 packed nothing
    if not isinstance(packed, dict):
        raise TypeError("packed is not a mapping")

    def num(key: str) -> np.ndarray:
        a = arrays[key]
        if key in packed:
            how = packed[key]
            return unpack_steps(a, how["shape"], how["step"], how["order"])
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
    def penetration(m: str, info: Mapping[str, Any]) -> dict[str, Any]:
        # Optional (records before it have none): depths, and pair indices into the header's names.
        if f"{m}/penetration_m" not in arrays:
            return {}
        names = [str(x) for x in info.get("penetration_pairs", [])]
        idx = arrays[f"{m}/penetration_pair"]
        if idx.dtype.kind not in "iu" or idx.size and not (-1 <= int(idx.min()) and int(idx.max()) < len(names)):
            raise ValueError(f"{m}/penetration_pair: indices outside the {len(names)} pair names")
        return {"penetration_m": num(f"{m}/penetration_m"), "penetration_pair": tuple(names[i] if i >= 0 else "" for i in idx.tolist())}

    methods = {
        m: MethodTrack(
            status=str(info.get("status", "ok")), error=str(info.get("error", "")), bodies=tuple(info["bodies"]),
            dof_names=tuple(info["dof_names"]), times=num(f"{m}/times"), q=num(f"{m}/q"),
            tau=num(f"{m}/tau"), end_points={s: num(f"{m}/end_{s}") for s in info.get("sides", [])},
            body_times=num(f"{m}/body_times"), body_poses=num(f"{m}/body_poses"), targets=info.get("targets", {}),
            **penetration(m, info))
        for m, info in meta["methods"].items()
    }
    fig = meta.get("capture_figure", {})
    figure = CaptureFigure(
        num("capture/time"), num("capture/points"), num("capture/landmarks"), tuple(fig.get("point_names", [])),
        tuple(fig.get("landmark_names", [])), tuple((int(a), int(b)) for a, b in fig.get("landmark_bones", [])),
        float(fig.get("rate_hz") or 0.0), tuple((int(a), int(b)) for a, b in fig.get("point_bones", [])))
    shapes = meta.get("shapes", [])
    if not isinstance(shapes, list):
        raise TypeError("shapes is not a list")
    return TrackRecord(
        capture=str(meta.get("capture", "")), character=str(meta.get("character", "")), methods=methods,
        captured=paths["captured"], targets=paths["targets"], figure=figure,
        arm_length_m=dict(meta.get("arm_length_m", {})), shoulders=dict(meta.get("shoulders", {})),
        arm_dofs=dict(meta["arm_dofs"]), torque_limits=dict(meta.get("torque_limits", {})), shapes=shapes)


def _one_hemisphere(poses: np.ndarray) -> np.ndarray:
    """``poses`` ``(F, B, 7)`` with each body's quaternion negated where that keeps it on the previous
    sample's hemisphere (q and -q are one rotation)."""
    poses = np.array(poses, dtype=np.float64)
    if len(poses) > 1:
        q = poses[..., 3:]
        flip = np.sum(q[1:] * q[:-1], axis=-1) < 0
        sign = np.concatenate([np.ones((1, q.shape[1])), np.cumprod(np.where(flip, -1.0, 1.0), axis=0)])
        poses[..., 3:] = q * sign[..., None]
    return poses
