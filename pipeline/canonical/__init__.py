"""Canonical data types shared by every stage; units, frames and shapes are defined here once.

Conventions (every array in the pipeline follows them unless its docstring says otherwise):

* Lengths are in **metres**, times in **seconds**, angles in **radians**.
* The world frame is **right-handed with +Z up**. Readers convert Y-up files by a +90 degree rotation
  about X, i.e. ``(x, y, z)_Yup -> (x, -z, y)_Zup``; X-up files by -90 degrees about Y.
* ``T`` is the number of frames, ``P`` the number of points, ``J`` the number of skeleton joints.
* Rotations are unit quaternions in scalar-last order ``(x, y, z, w)`` (SciPy's convention), or
  rotation matrices ``(..., 3, 3)`` whose columns are a frame's axes.
* A gap is a sample whose ``valid`` flag is False; its coordinates are NaN. Nothing is interpolated
  at ingest: later stages decide what to fill.

Artefacts are saved as ``.npz`` with ``allow_pickle=False`` and carry a JSON header with a schema
version that is checked on load. Arrays handed out after construction or load are read-only.

The types live in :mod:`.capture` (captures, landmarks), :mod:`.channels` (the upper body's retargeted
channels), :mod:`.tracking` (the body tree, ``track.npz``) and :mod:`.files` (atomic, pickle-free files);
this package hands them all on.
"""

from pipeline.canonical.capture import (
    ARM,
    CAPTURE_SCHEMA,
    CAPTURE_SCHEMA_VERSION,
    CORE_LANDMARKS,
    HAND_CUES,
    HEAD,
    LANDMARKS,
    PELVIS,
    SIDES,
    THORAX,
    TORSO,
    Capture,
    LandmarkTable,
    Skeleton,
    Source,
    unique_names,
)
from pipeline.canonical.channels import (
    ARM_LANDMARKS,
    FINGER_JOINTS,
    FINGER_POINTS,
    FINGERS,
    GLOVE,
    ArmChannels,
    BodyChannels,
    FingerChannels,
    FingerPoints,
)
from pipeline.canonical.files import (
    MAX_NPZ_BYTES,
    finite_json,
    load_npz_safe,
    pack_steps,
    read_caller,
    read_meta,
    read_npy_header,
    readonly,
    save_npz_atomic,
    to_float32,
    unpack_steps,
    write_atomic,
    write_bytes_atomic,
)
from pipeline.canonical.tracking import (
    METHOD_NAME,
    RESERVED_SOURCES,
    TRACK_SCHEMA,
    TRACK_SCHEMA_VERSION,
    BodyTree,
    CaptureFigure,
    MethodTrack,
    Segments,
    TrackRecord,
)

__all__ = [
    "ARM", "ARM_LANDMARKS", "CAPTURE_SCHEMA", "CAPTURE_SCHEMA_VERSION", "CORE_LANDMARKS", "HAND_CUES", "HEAD",
    "LANDMARKS", "PELVIS", "THORAX", "MAX_NPZ_BYTES", "METHOD_NAME",
    "RESERVED_SOURCES", "SIDES", "TORSO", "TRACK_SCHEMA", "TRACK_SCHEMA_VERSION", "ArmChannels", "BodyChannels", "FINGERS", "FINGER_JOINTS", "FINGER_POINTS", "FingerChannels", "FingerPoints", "GLOVE",
    "BodyTree", "Capture", "CaptureFigure", "LandmarkTable", "MethodTrack", "Segments", "Skeleton", "Source",
    "TrackRecord", "finite_json", "load_npz_safe", "pack_steps", "read_caller", "read_meta", "read_npy_header", "readonly", "save_npz_atomic", "to_float32", "unique_names", "unpack_steps",
    "write_atomic", "write_bytes_atomic",
]
