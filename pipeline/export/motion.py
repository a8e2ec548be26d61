"""The simulated motion out: per method, a BVH of the character's skeleton and its joint-angle tables (CSV, .mot).

Everything comes from a capture's recorded track (``track.npz``): the joint positions, resampled to the
export's frames (linear between the recorded samples), posed on the character's own kinematics, which
gives every body's world transform exactly as the simulation had it. No simulation runs again.

The BVH's hierarchy is the character's moving bodies (:class:`pipeline.canonical.BodyTree`), named after
them, each placed at its joint centre (where its joint to its parent turns, which need not be the body's
own origin); its rest pose is the character with every DoF at zero, so each OFFSET is a joint centre
from its parent's there. Each joint's local rotation is its world rotation relative to that rest, relative to its
parent's; its three channels are that rotation as angles in the order of the joint's own axes where they
lie along the file's axes (a hinge then has two channels at zero, and its DoF is the third, up to sign),
``Z X Y`` otherwise. The root has 6 channels: its position and rotation (the character's placement).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.canonical import BodyTree, TrackRecord, finite_json, write_bytes_atomic
from pipeline.config import ExportConfig
from pipeline.export.bvh import AXES, Joint, euler_channels, hierarchy_order, write_bvh
from pipeline.export.tables import DEGREE_PLACES, RADIAN_PLACES, length_places, write_angles_csv, write_mot

UNIT_SCALE = {"m": 1.0, "cm": 100.0, "mm": 1000.0, "inch": 1.0 / 0.0254}
"""Metres to each length unit ``export.units`` may name."""

#: World (Z up) -> the file's axes: Y up keeps x forward and puts z up on y (BVH's usual frame).
_TO_AXES = {"z": np.eye(3), "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])}
_DEFAULT_ORDER = "ZXY"


def files_of(method: str, formats: Sequence[str]) -> dict[str, str]:
    """The file names one method's export writes, per format (and the ``.json`` sidecar)."""
    names = {"bvh": f"{method}.bvh", "csv": f"{method}_angles.csv", "mot": f"{method}.mot"}
    return {**{f: names[f] for f in formats}, "json": f"{method}.json"}


@dataclass(frozen=True)
class Skeleton:
    """The BVH skeleton of a character, in the export's units and axes.

    Attributes:
        joints: the BVH joints (:class:`pipeline.export.bvh.Joint`), one per moving body.
        axes: ``(3, 3)`` world -> file axes; scale: metres -> file units.
        channel_of: DoF name -> ``(BVH joint, channel, sign)`` where the DoF turns its joint about one file
            axis (``channel`` like ``"Xrotation"``), ``(BVH joint, "mixed", 0)`` where it does not.
    """

    joints: tuple[Joint, ...]
    axes: np.ndarray
    scale: float
    channel_of: Mapping[str, tuple[str, str, int]]


def skeleton(tree: BodyTree, shapes: Sequence[Mapping[str, Any]], cfg: ExportConfig) -> Skeleton:
    """The BVH skeleton of a character's body tree, with End Sites where each leaf body's shapes end."""
    A, scale = _TO_AXES[cfg.up_axis], UNIT_SCALE[cfg.units]
    rest = tree.rest
    centre = tree.joint_centres(rest)
    joints: list[Joint] = []
    channel_of: dict[str, tuple[str, str, int]] = {}
    leaves = set(range(len(tree.names))) - set(int(p) for p in tree.parents if p >= 0)
    for k, name in enumerate(tree.names):
        p = int(tree.parents[k])
        origin = centre[k] - (centre[p] if p >= 0 else 0.0)
        axes = [_principal(A @ a) for a in tree.axes[k]]
        aligned = [a for a in axes if a is not None]
        # The joint's own axes give the channel order only where every one of them lies along a distinct
        # file axis; then each DoF is one channel (up to sign). Otherwise its DoFs mix in every channel.
        if axes and len({i for i, _ in aligned}) == len(aligned) == len(axes):
            used = [AXES[i] for i, _ in aligned]
            order = "".join(used) + "".join(c for c in AXES if c not in used)
            singles = {d: (name, f"{AXES[i]}rotation", sign) for d, (i, sign) in zip(tree.dofs[k], aligned, strict=True)}
        else:
            order, singles = _DEFAULT_ORDER, {}
        for d in tree.dofs[k]:
            channel_of[tree.dof_names[d]] = singles.get(d, (name, "mixed", 0))
        end = _end_site(name, rest[k], shapes) if k in leaves else None
        if end is not None:
            end = end - rest[k][:3, :3] @ tree.centres[k]
        joints.append(Joint(name, p, scale * (A @ origin), order, None if end is None else scale * (A @ end)))
    return Skeleton(tuple(joints), A, scale, channel_of)


def _principal(axis: np.ndarray) -> tuple[int, int] | None:
    k = int(np.argmax(np.abs(axis)))
    if np.abs(np.delete(axis, k)).max(initial=0.0) > 1e-9:
        return None
    return k, int(np.sign(axis[k]))


def _end_site(body: str, rest: np.ndarray, shapes: Sequence[Mapping[str, Any]]) -> np.ndarray | None:
    """Where a leaf body's capsules or cylinders end farthest from its origin (world directions at rest)."""
    tips = []
    for sh in shapes:
        if sh["body"] != body or sh["kind"] not in ("capsule", "cylinder"):
            continue
        T = np.asarray(sh["transform"], dtype=np.float64)
        r, length = sh["size"][0], sh["size"][1]
        half = 0.5 * length + (r if sh["kind"] == "capsule" else 0.0)
        for s in (-1.0, 1.0):
            tips.append(T[:3, :3] @ np.array([0.0, 0.0, s * half]) + T[:3, 3])
    if not tips:
        return None
    tip = max(tips, key=lambda v: float(np.linalg.norm(v)))
    return rest[:3, :3] @ tip


def frame_times(record: TrackRecord, method: str, rate_hz: float) -> np.ndarray:
    """The export's frames, s: from the method's first recorded time to its last, at ``rate_hz``."""
    t = record.methods[method].times
    n = int(np.floor((t[-1] - t[0]) * rate_hz + 1e-9)) + 1
    return t[0] + np.arange(n) / rate_hz


def postures(record: TrackRecord, method: str, times: np.ndarray) -> np.ndarray:
    """``(F, n_dofs)`` the recorded joint positions at ``times`` (linear between the recorded samples)."""
    m = record.methods[method]
    return np.stack([np.interp(times, m.times, m.q[:, j]) for j in range(m.q.shape[1])], axis=1)


def bvh_motion(sk: Skeleton, posed: np.ndarray, tree: BodyTree) -> tuple[np.ndarray, np.ndarray]:
    """The root's positions ``(F, 3)`` and every joint's channels ``(F, J, 3)`` degrees, from the bodies'
    world transforms ``posed`` ``(F, J, 4, 4)`` (the tree's bodies; its rest transforms, its joint centres)."""
    rest = tree.rest
    A = sk.axes
    # Each body's rotation from its rest, in the file's axes: W = A R(t) R_rest^T A^T.
    W = A @ posed[..., :3, :3] @ np.swapaxes(rest[:, :3, :3], -1, -2) @ A.T
    local = W.copy()
    for k, j in enumerate(sk.joints):
        if j.parent >= 0:
            local[:, k] = np.swapaxes(W[:, j.parent], -1, -2) @ W[:, k]
    channels = euler_channels(local, [j.order for j in sk.joints])
    root = sk.scale * np.einsum("ij,fj->fi", A, tree.joint_centres(posed[:, :1])[:, 0])
    return root, channels


Pose = Callable[[np.ndarray], np.ndarray]
"""``pose(Q)``: the body tree's ``(F, K, 4, 4)`` world transforms at postures ``Q`` ``(F, n_dofs)`` (the
character's kinematics: :func:`pipeline.sim.bodies.posed`)."""


def export_method(folder: Path, record: TrackRecord, method: str, tree: BodyTree, pose: Pose, cfg: ExportConfig,
                  provenance: Mapping[str, Any]) -> dict[str, str]:
    """Write one method's export files into ``folder`` (atomically); returns format -> file name."""
    rate = cfg.rate_hz or record.figure.rate_hz
    if not rate or rate <= 0:
        raise ValueError(f"{record.capture}: no frame rate to export at (set export.rate_hz)")
    times = frame_times(record, method, rate)
    Q = postures(record, method, times)
    names = files_of(method, cfg.formats)
    m = record.methods[method]
    if tree.dof_names != tuple(m.dof_names):
        raise ValueError(f"{record.capture}: the {method} track's DoFs are not those of its character")
    angular = ~tree.translational()
    sk = skeleton(tree, record.shapes, cfg)
    rel_times = times - times[0]
    if "bvh" in cfg.formats:
        root, channels = bvh_motion(sk, pose(Q), tree)
        write_bvh(folder / names["bvh"], sk.joints, root, channels, 1.0 / rate, length_places(sk.scale))
    degrees = np.where(angular, np.degrees(Q), Q)
    # Translations in metres to 1 µm; angles to 1e-4 degrees, or 1e-6 radians.
    in_degrees = np.where(angular, DEGREE_PLACES, length_places(1.0)).tolist()
    if "csv" in cfg.formats:
        if cfg.angles == "deg":
            write_angles_csv(folder / names["csv"], rel_times, m.dof_names, degrees, in_degrees)
        else:
            write_angles_csv(folder / names["csv"], rel_times, m.dof_names, Q,
                             np.where(angular, RADIAN_PLACES, length_places(1.0)).tolist())
    if "mot" in cfg.formats:
        write_mot(folder / names["mot"], rel_times, m.dof_names, degrees, in_degrees,
                  title=f"{record.capture} {method}")
    sidecar = {
        "schema": "dsmc.export", "schema_version": 1, "capture": record.capture, "method": method,
        "character": record.character, **dict(provenance), "files": {f: n for f, n in names.items() if f != "json"},
        "frames": len(times), "rate_hz": rate, "start_s": float(times[0]), "up_axis": cfg.up_axis,
        "units": cfg.units, "angles": cfg.angles, "status": m.status,
        "bvh_joints": [sk.joints[i].name for i in hierarchy_order(sk.joints)],
        "channels": {d: {"joint": j, "channel": c, "sign": s} for d, (j, c, s) in sk.channel_of.items()},
        "translational_dofs": [d for d, a in zip(m.dof_names, angular, strict=True) if not a],
    }
    write_bytes_atomic(folder / names["json"], (json.dumps(finite_json(sidecar), indent=1) + "\n").encode())
    return names


def export_capture(folder: Path, record: TrackRecord, tree: BodyTree, pose: Pose, cfg: ExportConfig, *,
                   methods: Sequence[str] | None = None,
                   provenance: Mapping[str, Any] | None = None) -> dict[str, dict[str, str]]:
    """Every method's export of one capture into ``folder/export/``; returns method -> format -> file name.

    ``tree`` and ``pose`` are the character's (its body tree and kinematics); ``methods`` (default: all
    the record holds) must be in the record; ``provenance`` goes into each sidecar.
    """
    out = folder / "export"
    out.mkdir(parents=True, exist_ok=True)
    chosen = list(record.methods) if methods is None else list(methods)
    missing = [m for m in chosen if m not in record.methods]
    if missing:
        raise ValueError(f"track.npz holds no {', '.join(missing)} (it has {', '.join(record.methods)})")
    return {m: export_method(out, record, m, tree, pose, cfg, provenance or {}) for m in chosen}
