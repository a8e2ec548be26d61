"""BVH out: a skeleton (offsets from its rest pose) and its motion, for animation tools (Blender, Maya, MotionBuilder).

BVH semantics, as every reader applies them (our own ``pipeline.formats.bvh`` and Blender's importer):
a joint's world rotation is its parent's times its local rotation, the local rotation being the product
of its rotation channels in the order they are listed (``Zrotation Xrotation Yrotation`` is
``Rz @ Rx @ Ry``), and its world position is the parent's plus the parent's world rotation times the
joint's OFFSET. At zero channels every joint frame is parallel to the root's (the rest pose); the root's
position channels place it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.canonical import write_bytes_atomic
from pipeline.export.tables import DEGREE_PLACES, format_rows

AXES = "XYZ"


@dataclass(frozen=True)
class Joint:
    """One BVH joint.

    Attributes:
        name: the joint's (bone's) name: letters, digits and ``_ . -`` (no space).
        parent: index of its parent joint (parents before children), -1 for the root.
        offset: ``(3,)`` in the file's units and axes: from the parent's origin, in the rest pose.
        order: its rotation channels' order, a permutation of ``"XYZ"`` (e.g. ``"ZXY"``).
        end_site: ``(3,)`` the End Site's offset for a leaf joint (where its bone ends), else None.
    """

    name: str
    parent: int
    offset: np.ndarray
    order: str
    end_site: np.ndarray | None = None


def euler_channels(local: np.ndarray, orders: Sequence[str]) -> np.ndarray:
    """Rotation channel values, degrees, ``(F, J, 3)``: each joint's ``(F, 3, 3)`` local rotations
    ``local`` ``(F, J, 3, 3)`` as angles in its own channel order (intrinsic, the first channel outermost).

    Each channel is unwrapped over the frames, so a rotation that turns past 180 degrees does not jump by
    360 (the rotation is the same either way); the decomposition is exact where it is not gimbal-locked,
    and there it is exact too, the split between two of the angles being arbitrary.
    """
    n_frames, n_joints = local.shape[:2]
    out = np.empty((n_frames, n_joints, 3))
    for j, order in enumerate(orders):
        if n_frames:
            out[:, j] = Rotation.from_matrix(local[:, j]).as_euler(order, degrees=True)
    return np.unwrap(out, period=360.0, axis=0) if n_frames > 1 else out


def bvh_text(joints: Sequence[Joint], root_positions: np.ndarray, channels: np.ndarray, frame_time: float,
             position_places: int = 6) -> str:
    """The whole BVH file: the motion's angles to :data:`DEGREE_PLACES` decimals, the root's position to
    ``position_places`` (the header's offsets to 6).

    Args:
        joints: the hierarchy, parents before children; joint 0 is the root (6 channels: position then
            rotation), every other joint has 3 rotation channels.
        root_positions: ``(F, 3)`` the root's position per frame, file units and axes.
        channels: ``(F, J, 3)`` degrees, each joint's rotation channels in its ``order``.
        frame_time: seconds between frames.
    """
    if not joints or joints[0].parent != -1 or any(j.parent < 0 or j.parent >= i for i, j in enumerate(joints) if i):
        raise ValueError("joints must start with the root and list parents before their children")
    n_frames = len(root_positions)
    if channels.shape != (n_frames, len(joints), 3) or root_positions.shape != (n_frames, 3):
        raise ValueError(f"channels {channels.shape} / root positions {root_positions.shape} do not match "
                         f"{n_frames} frames of {len(joints)} joints")
    children: dict[int, list[int]] = {i: [] for i in range(len(joints))}
    for i, j in enumerate(joints[1:], start=1):
        children[j.parent].append(i)
    lines = ["HIERARCHY"]

    def vec(v: np.ndarray) -> str:
        return " ".join(f"{float(x):.6f}" for x in v)

    def emit(i: int, depth: int) -> None:
        j, pad = joints[i], "  " * depth
        rot = " ".join(f"{a}rotation" for a in j.order)
        if i == 0:
            lines.append(f"ROOT {j.name}")
            lines.extend([f"{pad}{{", f"{pad}  OFFSET {vec(j.offset)}",
                          f"{pad}  CHANNELS 6 Xposition Yposition Zposition {rot}"])
        else:
            lines.extend([f"{pad}JOINT {j.name}", f"{pad}{{", f"{pad}  OFFSET {vec(j.offset)}", f"{pad}  CHANNELS 3 {rot}"])
        for c in children[i]:
            emit(c, depth + 1)
        if not children[i]:
            end = np.zeros(3) if j.end_site is None else j.end_site
            lines.extend([f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET {vec(end)}", f"{pad}  }}"])
        lines.append(f"{pad}}}")

    emit(0, 0)
    lines += ["MOTION", f"Frames: {n_frames}", f"Frame Time: {frame_time:.9f}"]
    # The file's channel order: the root's position, then every joint's rotations in hierarchy order.
    order = hierarchy_order(joints)
    values = np.concatenate([root_positions, channels[:, order].reshape(n_frames, -1)], axis=1)
    places = [position_places] * 3 + [DEGREE_PLACES] * (values.shape[1] - 3)
    return "\n".join(lines) + "\n" + format_rows(values, places, " ")


def hierarchy_order(joints: Sequence[Joint]) -> list[int]:
    """The joints in the order a BVH file lists them (depth first, children in index order)."""
    children: dict[int, list[int]] = {i: [] for i in range(len(joints))}
    for i, j in enumerate(joints[1:], start=1):
        children[j.parent].append(i)
    out, stack = [], [0]
    while stack:
        i = stack.pop()
        out.append(i)
        stack.extend(reversed(children[i]))
    return out


def write_bvh(path: str | Path, joints: Sequence[Joint], root_positions: np.ndarray, channels: np.ndarray,
              frame_time: float, position_places: int = 6) -> Path:
    """Write :func:`bvh_text` to ``path`` atomically (a temporary file beside it, then a rename)."""
    text = bvh_text(joints, root_positions, channels, frame_time, position_places)
    return write_bytes_atomic(path, text.encode("ascii"))
