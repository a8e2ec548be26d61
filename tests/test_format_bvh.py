"""BVH reader: real files (counts, units, upright bodies, T-pose), FK against hand computation, bad input."""

from __future__ import annotations

import dataclasses
import functools
import random
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from dsmc_testutil import SAMPLES, SHARED, ids, shared_file, shared_files
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pipeline.canonical import Capture
from pipeline.config import IngestConfig
from pipeline.errors import CaptureFormatError
from pipeline.formats import bvh, read_capture
from pipeline.formats._common import UNIT_SCALE

#: What MANIFEST.md lists for every BVH under shared/data/bvh:
#: (joints, End Sites, channels, frames in the file, fps rounded to 3 decimals).
EXPECTED: dict[str, tuple[int, int, int, int, float]] = {
    "cmu/cmu_01_01_playground.bvh": (31, 7, 96, 2752, 120.0),
    "cmu/cmu_12_01_walk.bvh": (31, 7, 96, 524, 120.0),
    "cmu/cmu_13_26_direct_traffic_wave.bvh": (31, 7, 96, 3029, 120.0),
    "bandai_namco/dataset-1_bye_normal_001.bvh": (22, 5, 132, 111, 30.0),
    "bandai_namco/dataset-1_byebye_normal_001.bvh": (22, 5, 132, 121, 30.0),
    "bandai_namco/dataset-1_call_normal_001.bvh": (22, 5, 132, 171, 30.0),
    "bandai_namco/dataset-1_dash_normal_001.bvh": (22, 5, 132, 20, 30.0),
    "bandai_namco/dataset-1_guide_normal_001.bvh": (22, 5, 132, 86, 30.0),
    "bandai_namco/dataset-1_punch_normal_001.bvh": (22, 5, 132, 224, 30.0),
    "bandai_namco/dataset-1_walk_normal_001.bvh": (22, 5, 132, 195, 30.0),
    "bandai_namco/dataset-2_raise-up-both-hands_normal_001.bvh": (22, 5, 132, 51, 30.0),
    "bandai_namco/dataset-2_raise-up-right-hand_normal_001.bvh": (22, 5, 132, 59, 30.0),
    "bandai_namco/dataset-2_walk-turn-left_normal_001.bvh": (22, 5, 132, 102, 30.0),
    "bandai_namco/dataset-2_walk_normal_001.bvh": (22, 5, 132, 273, 30.0),
    "bandai_namco/dataset-2_wave-both-hands_normal_001.bvh": (22, 5, 132, 201, 30.0),
    "bandai_namco/dataset-2_wave-left-hand_normal_001.bvh": (22, 5, 132, 197, 30.0),
    "bandai_namco/dataset-2_wave-right-hand_normal_001.bvh": (22, 5, 132, 187, 30.0),
    "bandai_namco/dataset-2_wave-right-hand_normal_002.bvh": (22, 5, 132, 207, 30.0),
    "misc/bvhpython_test_freebvh.bvh": (55, 15, 168, 69, 30.0),
    "misc/bvhpython_test_mocapbank.bvh": (19, 5, 60, 455, 30.0),
    "misc/bvhtoolbox_walk01.bvh": (19, 5, 60, 101, 24.0),
    "misc/pybvh_bvh_example.bvh": (24, 5, 75, 75, 30.0),
    "misc/pybvh_bvh_test2.bvh": (23, 5, 72, 61, 120.005),
    "misc/pybvh_bvh_test3.bvh": (60, 13, 183, 100, 120.005),
    "misc/pymo_AV_8Walk_Meredith_HVHA_Rep1.bvh": (23, 7, 72, 1064, 120.005),
    "edge/bvhanim_test_simple.bvh": (2, 1, 9, 2, 30.0),
    "edge/bvhio_example.bvh": (18, 5, 57, 2, 30.0),
    "edge/fairmotion_sinusoidal_synthetic.bvh": (4, 0, 15, 120, 60.0),
    "edge/pybvh_full_precision_frame_time.bvh": (2, 1, 9, 3, 23.976),
    "edge/pybvh_rotation_first_root.bvh": (4, 2, 15, 4, 25.0),
    "edge/pybvh_standard_skeleton.bvh": (24, 5, 75, 1, 120.005),
    # Leap Motion hand-only captures: the header's Frames is one short of the rows (MANIFEST.md).
    "hands/leap_clenching.bvh": (17, 5, 54, 191, 40.0),
    "hands/leap_fingers_ok.bvh": (17, 5, 54, 246, 40.0),
}
HEADER_FRAMES = {"hands/leap_clenching.bvh": 190, "hands/leap_fingers_ok.bvh": 245}
"""Files whose header declares fewer frames than they hold (the reader warns and reads every row)."""

SHARED_BVH = shared_files("bvh/**/*.bvh")
SAMPLE_BVH = [SAMPLES / "cmu_13_26_direct_traffic_wave.bvh", SAMPLES / "cmu_12_01_walk.bvh"]
CMU = [p for p in SHARED_BVH if p.parent.name == "cmu"]
BANDAI = [p for p in SHARED_BVH if p.parent.name == "bandai_namco"]

#: Joint names (shoulder, elbow, wrist per side; head top; feet) of the two real-body skeletons.
CMU_NAMES = {
    "arms": [("LeftArm", "LeftForeArm", "LeftHand"), ("RightArm", "RightForeArm", "RightHand")],
    "head": "Head_End",
    "hips": "Hips",
    "feet": ["LeftFoot", "RightFoot", "LeftToeBase", "RightToeBase"],
}
BANDAI_NAMES = {
    "arms": [("UpperArm_L", "LowerArm_L", "Hand_L"), ("UpperArm_R", "LowerArm_R", "Hand_R")],
    "head": "Head_End",
    "hips": "Hips",
    "feet": ["Foot_L", "Foot_R", "Toes_L", "Toes_R"],
}

# (x, y, z)_Yup -> (x, -z, y)_Zup, written out here rather than taken from the code under test.
Y_TO_Z = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@functools.lru_cache(maxsize=64)
def load(path: Path, cfg: IngestConfig | None = None) -> Capture:
    """The capture of ``path``, read once per config (IngestConfig is frozen, so it can be a key)."""
    return bvh.read(path, cfg or IngestConfig())


def rel(path: Path) -> str:
    return path.relative_to(SHARED / "bvh").as_posix()


def write(tmp_path: Path, text: str | bytes, name: str = "t.bvh") -> Path:
    p = tmp_path / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text, encoding="utf-8", newline="")
    return p


# -- independent hand computation ------------------------------------------------------------------
def axis_rot(axis: str, deg: float) -> np.ndarray:
    """``(3, 3)`` right-handed rotation by ``deg`` degrees about the named file axis."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    if axis == "X":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "Y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def euler(order: str, degs) -> np.ndarray:
    """``(3, 3)``: the intrinsic product in listed order, e.g. ``"ZXY"`` -> ``Rz @ Rx @ Ry``."""
    m = np.eye(3)
    for axis, d in zip(order, degs, strict=True):
        m = m @ axis_rot(axis, d)
    return m


TINY_HIERARCHY = """HIERARCHY
ROOT Root
{
  OFFSET 1 2 3
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Arm
  {
    OFFSET 0 10 0
    CHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation
    JOINT Hand
    {
      OFFSET 5 0 0
      CHANNELS 3 Xrotation Zrotation Yrotation
      End Site
      {
        OFFSET 0 2 0
      }
    }
  }
  JOINT Tip
  {
    OFFSET 0 -4 0
    CHANNELS 3 Xposition Yposition Zposition
  }
}
"""
# Columns: Root pos(3) rot ZXY(3) | Arm pos(3) rot YXZ(3) | Hand rot XZY(3) | Tip pos(3)
TINY_FRAMES = [
    [0, 0, 0, 90, 0, 0, 0, 10, 0, 0, 0, 0, 0, 0, 0, 0, -4, 0],
    [1.5, -2, 0.5, 30, -45, 60, 0, 7, 1, 10, 20, -30, 15, -25, 40, 1, -3, 2],
    [-3, 4, 2, -120, 80, 10, 2, 6, -1, -60, 5, 170, -90, 33, 12, 0, 0, 0],
]


def tiny_text(frames=TINY_FRAMES, declared: int | str | None = None, frame_time: str = "0.5") -> str:
    n = len(frames) if declared is None else declared
    rows = "".join(" ".join(v if isinstance(v, str) else f"{v:g}" for v in f) + "\n" for f in frames)
    return f"{TINY_HIERARCHY}MOTION\nFrames: {n}\nFrame Time: {frame_time}\n{rows}"


def tiny_expected(frame) -> dict[str, np.ndarray]:
    """Joint and End Site positions of one TINY frame, file frame and units, by hand."""
    f = np.asarray(frame, dtype=float)
    r_root = euler("ZXY", f[3:6])
    r_arm = r_root @ euler("YXZ", f[9:12])
    r_hand = r_arm @ euler("XZY", f[12:15])
    root = f[0:3]  # position channels replace OFFSET (1, 2, 3)
    arm = root + r_root @ f[6:9]  # ... and Arm's replace its OFFSET (0, 10, 0)
    hand = arm + r_arm @ np.array([5.0, 0, 0])
    return {
        "Root": root,
        "Arm": arm,
        "Hand": hand,
        "Tip": root + r_root @ f[15:18],
        "Hand_End": hand + r_hand @ np.array([0, 2.0, 0]),
    }


M_CFG = IngestConfig(units="m", drop_tpose="never")


# -- every real file: counts as MANIFEST.md lists them ------------------------------------------------
@pytest.mark.shared
def test_manifest_table_matches_the_shared_folder():
    if not SHARED_BVH:
        pytest.skip("shared data not available")
    assert sorted(rel(p) for p in SHARED_BVH) == sorted(EXPECTED)


@pytest.mark.shared
@pytest.mark.parametrize("path", SHARED_BVH, ids=ids(SHARED_BVH))
def test_shared_file_counts(path: Path):
    joints, ends, channels, frames, fps = EXPECTED[rel(path)]
    cap = load(path, IngestConfig(drop_tpose="never"))
    ex = cap.source.extra
    assert (ex["joints"], ex["end_sites"], ex["channels"]) == (joints, ends, channels)
    assert cap.n_frames == frames == ex["frames_present"]
    assert cap.source.frames_in_file == HEADER_FRAMES.get(rel(path), frames)
    assert (rel(path) in HEADER_FRAMES) == any("the header declares" in w for w in cap.warnings)
    assert round(cap.rate_hz, 3) == fps
    assert cap.n_points == joints + ends
    assert cap.skeleton is not None and len(cap.skeleton.joint_names) == joints
    assert cap.source.format == "bvh" and cap.source.reader.startswith("pipeline.bvh")
    assert cap.source.up_axis == "y"
    assert not any(("declares" in w and rel(path) not in HEADER_FRAMES) or "partial" in w for w in cap.warnings)
    # Default config: only the CMU conversions lose a frame (their added T-pose).
    auto = load(path)
    assert auto.n_frames == frames - (path.parent.name in ("cmu", "hands"))  # a leading T-pose (or rest-pose) row
    assert auto.source.frames_in_file == HEADER_FRAMES.get(rel(path), frames)


@pytest.mark.parametrize("path", SAMPLE_BVH, ids=ids(SAMPLE_BVH))
def test_shipped_samples(path: Path):
    joints, ends, channels, frames, fps = EXPECTED[f"cmu/{path.name}"]
    cap = load(path)
    ex = cap.source.extra
    assert (ex["joints"], ex["end_sites"], ex["channels"]) == (joints, ends, channels)
    assert cap.source.frames_in_file == frames and cap.n_frames == frames - 1
    assert ex["tpose_dropped"] is True
    assert round(cap.rate_hz, 3) == fps
    assert cap.source.units == "cmu (inferred)"
    assert cap.source.scale_to_m == pytest.approx(0.0254 / 0.45)
    assert read_capture(path).equals(cap)


@pytest.mark.shared
def test_leaf_without_end_site_and_blank_lines():
    cap = load(shared_file("bvh/edge/fairmotion_sinusoidal_synthetic.bvh"))
    assert cap.point_names == ("base", "child1", "child2", "child3")
    cap = load(shared_file("bvh/edge/bvhio_example.bvh"))
    assert cap.point_names[:2] == ("Hips", "Chest") and "Head_End" in cap.point_names


@pytest.mark.shared
def test_full_precision_frame_time():
    cap = load(shared_file("bvh/edge/pybvh_full_precision_frame_time.bvh"))
    assert cap.rate_hz == 1.0 / 0.0417083750417
    assert cap.source.extra["frame_time_s"] == 0.0417083750417
    assert cap.time[-1] == pytest.approx(2 * 0.0417083750417, rel=1e-12)


# -- physical plausibility of the real bodies ---------------------------------------------------------
def standing_checks(cap: Capture, names: dict) -> None:
    p = cap.points
    head = p[:, cap.index(names["head"]), 2]
    hips = p[:, cap.index(names["hips"]), 2]
    feet = p[:, [cap.index(n) for n in names["feet"]], 2].min(axis=1)
    # Upright along +Z in (nearly) every frame.
    assert np.mean((head > hips) & (hips > feet)) > 0.95
    for shoulder, elbow, wrist in names["arms"]:
        s, e, w = (p[:, cap.index(n)] for n in (shoulder, elbow, wrist))
        arm = np.linalg.norm(e - s, axis=1) + np.linalg.norm(w - e, axis=1)
        assert 0.4 <= arm.min() and arm.max() <= 0.8
        assert np.ptp(arm) < 1e-6  # rigid bones (Bandai's position channels carry 1e-7 cm noise)


@pytest.mark.shared
@pytest.mark.parametrize("path", CMU, ids=ids(CMU))
def test_cmu_body_is_upright_and_human_sized(path: Path):
    cap = load(path)
    assert cap.source.units == "cmu (inferred)"
    assert not any("up_axis" in w for w in cap.warnings)
    standing_checks(cap, CMU_NAMES)
    # The added frame 0 is a straight T-pose: its height (top of head to the lowest point) is the
    # subject's standing height less the soles.
    tpose = load(path, IngestConfig(drop_tpose="never")).points[0]
    height = tpose[cap.index("Head_End"), 2] - tpose[:, 2].min()
    assert 1.4 <= height <= 2.0


@pytest.mark.shared
@pytest.mark.parametrize("path", BANDAI, ids=ids(BANDAI))
def test_bandai_body_is_upright_and_human_sized(path: Path):
    cap = load(path)
    assert cap.source.units == "cm (inferred)"
    assert not any("up_axis" in w for w in cap.warnings)
    standing_checks(cap, BANDAI_NAMES)
    # joint_Root stays on the floor (it travels in 'dash'); Hips rest about 0.94 m above it (an
    # adult's hip height, about 0.53 of the stature): a doubled offset would put them at 1.9 m.
    assert np.abs(cap.point("joint_Root")[:, 2]).max() < 1e-6
    assert 0.85 <= cap.skeleton.offsets[cap.index("Hips"), 2] <= 1.0
    # Joint centres only: dataset-2's End Sites sit on their joints (OFFSET 0 0 0), so the top
    # point is the head joint, 0.15-0.25 m below the top of the skull; 'dash' runs crouched.
    p = cap.points
    top = p[:, cap.index("Head_End"), 2] - p[:, [cap.index(n) for n in BANDAI_NAMES["feet"]], 2].min(axis=1)
    assert 1.25 <= np.percentile(top, 95) <= 2.0


@pytest.mark.shared
@pytest.mark.parametrize("path", BANDAI[:3], ids=ids(BANDAI[:3]))
def test_bandai_positions_replace_offsets(path: Path):
    cap = load(path)
    sk = cap.skeleton
    # Every joint has position channels; those below Hips equal the OFFSETs (Hips' carry the motion).
    for j in range(cap.index("Hips") + 1, len(sk.joint_names)):
        bone = np.linalg.norm(cap.points[:, j] - cap.points[:, sk.parents[j]], axis=1)
        assert np.allclose(bone, np.linalg.norm(sk.offsets[j]), atol=1e-5), sk.joint_names[j]


# -- forward kinematics against independent computations --------------------------------------------
def test_fk_quarter_turn_by_hand(tmp_path: Path):
    cap = bvh.read(write(tmp_path, tiny_text()), M_CFG)
    got = dict(zip(cap.point_names, cap.points[0], strict=True))
    # Zrotation 90 turns file +Y to -X; then (x, y, z)_Yup -> (x, -z, y)_Zup.
    assert np.allclose(got["Root"], [0, 0, 0])
    assert np.allclose(got["Arm"], [-10, 0, 0])
    assert np.allclose(got["Hand"], [-10, 0, 5])
    assert np.allclose(got["Hand_End"], [-12, 0, 5])
    assert np.allclose(got["Tip"], [4, 0, 0])


def test_fk_general_angles_and_skeleton_rotations(tmp_path: Path):
    cap = bvh.read(write(tmp_path, tiny_text()), M_CFG)
    assert cap.point_names == ("Root", "Arm", "Hand", "Tip", "Hand_End")
    sk = cap.skeleton
    assert list(sk.parents) == [-1, 0, 1, 0]
    assert np.allclose(sk.offsets, np.array([[1, 2, 3], [0, 10, 0], [5, 0, 0], [0, -4, 0]]) @ Y_TO_Z.T)
    orders = {"Root": ("ZXY", slice(3, 6)), "Arm": ("YXZ", slice(9, 12)), "Hand": ("XZY", slice(12, 15))}
    for t, frame in enumerate(TINY_FRAMES):
        for name, pos in tiny_expected(frame).items():
            assert np.allclose(cap.point(name)[t], Y_TO_Z @ pos, atol=1e-9), (t, name)
        for j, name in enumerate(sk.joint_names):
            order, cols = orders.get(name, ("", slice(0, 0)))
            local = euler(order, np.asarray(frame, dtype=float)[cols])
            got = Rotation.from_quat(sk.rotations[t, j]).as_matrix()
            assert np.allclose(got, Y_TO_Z @ local @ Y_TO_Z.T, atol=1e-9), (t, name)


@pytest.mark.shared
def test_fk_rotation_first_root_channel_order():
    cap = load(shared_file("bvh/edge/pybvh_rotation_first_root.bvh"), M_CFG)
    rows = [
        [5, -3, 0, 10, 50, -20, 1, 2, 3, 4, 5, 6, 7, 8, 9],
        [6, -2, 2, 11, 51, -19, 1.5, 2.5, 3.5, 4.5, 5.5, 6.5, 7.5, 8.5, 9.5],
        [7, -1, 4, 12, 52, -18, 2, 3, 4, 5, 6, 7, 8, 9, 10],
        [8, 0, 6, 13, 53, -17, 2.5, 3.5, 4.5, 5.5, 6.5, 7.5, 8.5, 9.5, 10.5],
    ]
    for t, f in enumerate(rows):
        r_hips = euler("ZXY", f[0:3])
        hips = np.array(f[3:6], dtype=float)
        spine = hips + r_hips @ [0, 10, 0]
        r_spine = r_hips @ euler("ZXY", f[6:9])
        head = spine + r_spine @ [0, 8, 0]
        head_end = head + r_spine @ euler("ZYX", f[9:12]) @ [0, 4, 0]
        leg = hips + r_hips @ [2, -8, 0]
        leg_end = leg + r_hips @ euler("XYZ", f[12:15]) @ [0, -6, 0]
        want = {"Hips": hips, "Spine": spine, "Head": head, "LeftLeg": leg}
        want |= {"Head_End": head_end, "LeftLeg_End": leg_end}
        for name, pos in want.items():
            assert np.allclose(cap.point(name)[t], Y_TO_Z @ pos, atol=1e-9), (t, name)


@pytest.mark.shared
def test_fk_matches_bvh_toolbox_world_positions():
    """bvh-toolbox's own CSV export of walk01.bvh: an independent FK implementation."""
    cap = load(shared_file("bvh/misc/bvhtoolbox_walk01.bvh"), IngestConfig(units="cm"))
    table = np.genfromtxt(shared_file("csv/bvhtoolbox_walk01_pos.csv"), delimiter=",", names=True)
    assert len(table) == cap.n_frames
    file_frame = (cap.points / 0.01) @ Y_TO_Z  # back to Y up, cm
    for name in cap.point_names:
        ref = np.stack([table[f"{name}x"], table[f"{name}y"], table[f"{name}z"]], axis=1)
        assert np.abs(file_frame[:, cap.index(name)] - ref).max() < 1e-4, name


@pytest.mark.parametrize("path", SAMPLE_BVH[1:], ids=ids(SAMPLE_BVH[1:]))
def test_skeleton_rotations_reproduce_points(path: Path):
    """``p[j] = p[parent] + R_world[parent] @ offset[j]`` in the canonical frame (Skeleton contract)."""
    cap = load(path)
    sk = cap.skeleton
    world: list[Rotation] = []
    for j, parent in enumerate(sk.parents):
        local = Rotation.from_quat(sk.rotations[:, j])
        world.append(local if parent < 0 else world[parent] * local)
        if parent >= 0:
            # np.array: scipy 1.17's Rotation.apply rejects read-only inputs.
            want = cap.points[:, parent] + world[parent].apply(np.array(sk.offsets[j]))
            assert np.allclose(cap.points[:, j], want, atol=1e-9), sk.joint_names[j]
    assert np.allclose(np.linalg.norm(sk.rotations, axis=2), 1.0)


# -- T-pose --------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", SAMPLE_BVH, ids=ids(SAMPLE_BVH))
def test_tpose_modes_on_cmu(path: Path):
    auto, never = load(path), load(path, IngestConfig(drop_tpose="never"))
    always = load(path, IngestConfig(drop_tpose="always"))
    assert never.n_frames == auto.n_frames + 1 == never.source.frames_in_file
    assert auto.source.frames_in_file == never.source.frames_in_file
    assert np.array_equal(auto.points, never.points[1:]) and auto.time[0] == 0.0
    assert np.array_equal(auto.skeleton.rotations, never.skeleton.rotations[1:])
    assert auto.source.extra["tpose_dropped"] and not never.source.extra["tpose_dropped"]
    assert any("T-pose" in w for w in auto.warnings)
    assert not any("T-pose" in w for w in never.warnings)
    assert np.array_equal(always.points, auto.points) and always.source.extra["tpose_dropped"]


@pytest.mark.shared
@pytest.mark.parametrize("path", BANDAI[:4], ids=ids(BANDAI[:4]))
def test_tpose_kept_on_bandai_unless_always(path: Path):
    auto = load(path)
    assert not auto.source.extra["tpose_dropped"]
    always = load(path, IngestConfig(drop_tpose="always"))
    assert always.n_frames == auto.n_frames - 1 and always.source.extra["tpose_dropped"]
    assert always.source.frames_in_file == auto.source.frames_in_file


def test_tpose_always_keeps_a_single_frame(tmp_path: Path):
    cap = bvh.read(write(tmp_path, tiny_text(TINY_FRAMES[:1])), IngestConfig(drop_tpose="always"))
    assert cap.n_frames == 1 and not cap.source.extra["tpose_dropped"]


# -- config overrides -------------------------------------------------------------------------------
def test_units_override():
    path = SAMPLE_BVH[1]
    auto = load(path)
    cm = load(path, IngestConfig(units="cm"))
    assert cm.source.units == "cm (config)" and cm.source.scale_to_m == 0.01
    assert np.allclose(cm.points, auto.points * (0.01 / UNIT_SCALE["cmu"]))
    assert np.allclose(cm.skeleton.offsets, auto.skeleton.offsets * (0.01 / UNIT_SCALE["cmu"]))
    assert np.array_equal(cm.skeleton.rotations, auto.skeleton.rotations)


def test_up_axis_override():
    path = SAMPLE_BVH[1]
    auto = load(path)
    z = load(path, IngestConfig(up_axis="z"))
    assert z.source.up_axis == "z" and auto.source.up_axis == "y"
    assert np.allclose(z.points, auto.points @ Y_TO_Z)  # undo the Y-up -> Z-up turn


@pytest.mark.shared
def test_z_up_file_is_flagged_and_override_makes_it_upright():
    path = shared_file("bvh/misc/pybvh_bvh_example.bvh")
    assert any("ingest.up_axis=z" in w for w in load(path).warnings)
    cap = load(path, IngestConfig(up_axis="z"))
    assert not any("up_axis" in w for w in cap.warnings)
    head = cap.point("Head_End")[:, 2]
    feet = np.minimum(cap.point("LeftFoot")[:, 2], cap.point("RightFoot")[:, 2])
    assert np.all(head - feet > 1.2)


def test_rate_override_and_bad_frame_time(tmp_path: Path):
    p = write(tmp_path, tiny_text())
    cap = bvh.read(p, IngestConfig(rate_hz=50.0))
    assert cap.rate_hz == 50.0 and cap.time[1] == 0.02
    assert any("50 Hz" in w for w in cap.warnings)
    for bad in ("0", "-0.01", "abc", "nan", "1e9"):
        with pytest.raises(CaptureFormatError, match="Frame Time"):
            bvh.read(write(tmp_path, tiny_text(frame_time=bad), "bad.bvh"), IngestConfig())
        assert bvh.read(tmp_path / "bad.bvh", IngestConfig(rate_hz=10.0)).rate_hz == 10.0


# -- robustness ---------------------------------------------------------------------------------------
def parses_or_format_error(path: Path) -> Capture | None:
    try:
        return bvh.read(path, IngestConfig())
    except CaptureFormatError as exc:
        assert str(exc).startswith(str(path)) and "\n" not in str(exc)
        return None


def test_truncated_copies(tmp_path: Path):
    text = tiny_text()
    for cut in range(0, len(text), 3):
        parses_or_format_error(write(tmp_path, text[:cut]))
    data = SAMPLE_BVH[1].read_bytes()
    for frac in np.linspace(0.0005, 0.999, 13):
        cut = int(frac * len(data))
        cap = parses_or_format_error(write(tmp_path, data[:cut]))
        if cap is not None:
            assert cap.n_frames >= 1 and cap.source.frames_in_file == 524


def test_trailing_partial_frame_and_declared_count(tmp_path: Path):
    text = tiny_text(declared=7) + "1 2 3 4\n"
    cap = bvh.read(write(tmp_path, text), M_CFG)
    assert cap.n_frames == 3 and cap.source.frames_in_file == 7
    assert any("partial frame" in w for w in cap.warnings)
    assert any("declares 7 frames" in w for w in cap.warnings)


def test_billion_declared_frames_small_file(tmp_path: Path):
    frames = [TINY_FRAMES[k % 3] for k in range(8)]
    p = write(tmp_path, tiny_text(frames, declared=1_000_000_000))
    assert p.stat().st_size <= 1024
    tracemalloc.start()
    try:
        cap = bvh.read(p, IngestConfig())
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50 * 2**20
    assert cap.n_frames == 8 and cap.source.frames_in_file == 1_000_000_000
    assert any("declares 1000000000 frames" in w for w in cap.warnings)


BAD_ROW = [*TINY_FRAMES[0][:-1], "zz"]
BAD_FILES = {
    "no-motion": (tiny_text().split("MOTION")[0], "no MOTION"),
    "cut-hierarchy": (TINY_HIERARCHY[:200], "truncated"),
    "no-frames": (tiny_text([]), "no frames"),
    "zero-frames": (tiny_text([], declared=0), "no frames"),
    "bare-motion": (TINY_HIERARCHY + "MOTION\n", "no frames"),
    "non-numeric": (tiny_text([TINY_FRAMES[0], BAD_ROW]), "line 30: motion value 'zz' is not a number"),
    "short-row": (
        tiny_text([TINY_FRAMES[0][:-2], TINY_FRAMES[1]]),
        "line 29: expected 18 channel values, found 16",
    ),
    "long-row": (tiny_text([[*TINY_FRAMES[0], 1]]), "line 29: expected 18"),
    "bad-channel": (
        tiny_text().replace("Zrotation Xrotation", "Zrotation Wibble", 1),
        "unknown channel 'Wibble'",
    ),
    "bad-offset": (
        tiny_text().replace("OFFSET 5 0 0", "OFFSET 5 x 0", 1),
        "line 12: OFFSET: 'x' is not a number",
    ),
    "no-offset": (tiny_text().replace("OFFSET 5 0 0\n", "", 1), "'Hand' has no OFFSET"),
    "bad-count": (tiny_text().replace("CHANNELS 3 Xrot", "CHANNELS 3.5 Xrot", 1), "not an integer"),
    "extra-brace": (tiny_text().replace("}\nMOTION", "}\n}\nMOTION", 1), "unmatched"),
    "no-channels": (
        "HIERARCHY\nROOT A\n{\nOFFSET 0 0 0\n}\nMOTION\nFrames: 1\nFrame Time: 1\n\n",
        "no channels",
    ),
    "prose": ("hello, world\n", "not a BVH"),
    "motion-only": ("MOTION\nFrames: 1\n", "not a BVH"),
}


@pytest.mark.parametrize(("text", "match"), BAD_FILES.values(), ids=BAD_FILES.keys())
def test_bad_files_fail_cleanly(tmp_path: Path, text: str, match: str):
    with pytest.raises(CaptureFormatError, match=match):
        bvh.read(write(tmp_path, text), IngestConfig())


def test_garbage_bytes(tmp_path: Path):
    rng = random.Random(7)
    for k in range(5):
        blob = rng.randbytes(1 << (8 + k))
        with pytest.raises(CaptureFormatError):
            bvh.read(write(tmp_path, blob), IngestConfig())
    with pytest.raises(CaptureFormatError):
        bvh.read(write(tmp_path, bytes(range(0x80, 0x100)) * 4), IngestConfig())


_MUTATION_ALPHABET = list("{}\n\t 0123456789.-+eE") + [
    "JOINT",
    "End Site",
    "OFFSET",
    "CHANNELS",
    "MOTION",
    "nan",
]


@settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    edits=st.lists(
        st.tuples(st.floats(0, 1), st.integers(0, 6), st.sampled_from(_MUTATION_ALPHABET)),
        min_size=1,
        max_size=4,
    )
)
def test_mutated_files_parse_or_fail_cleanly(tmp_path: Path, edits):
    text = tiny_text()
    for where, n_del, ins in edits:
        k = int(where * len(text))
        text = text[:k] + ins + text[k + n_del :]
    cap = parses_or_format_error(write(tmp_path, text))
    if cap is not None:
        assert cap.skeleton.rotations.shape[:2] == (cap.n_frames, len(cap.skeleton.joint_names))


def test_whitespace_crlf_tabs_and_blank_lines(tmp_path: Path):
    plain = bvh.read(write(tmp_path, tiny_text(), "plain.bvh"), M_CFG)
    text = tiny_text().replace("  ", "\t").replace("{\n", "{\n\n \t\n").replace(" ", " \t ")
    messy = bvh.read(write(tmp_path, text.replace("\n", "\r\n"), "messy.bvh"), M_CFG)
    assert messy.point_names == plain.point_names
    assert np.array_equal(messy.points, plain.points)
    assert messy.rate_hz == plain.rate_hz


def test_brace_on_the_name_line_and_names_with_spaces(tmp_path: Path):
    text = tiny_text().replace("ROOT Root\n{", "ROOT Root {").replace("JOINT Tip\n  {", "JOINT Left Tip{")
    cap = bvh.read(write(tmp_path, text), M_CFG)
    assert cap.point_names == ("Root", "Arm", "Hand", "Left Tip", "Hand_End")


def test_duplicate_joint_names_are_made_unique(tmp_path: Path):
    cap = bvh.read(write(tmp_path, tiny_text().replace("JOINT Tip", "JOINT Arm")), M_CFG)
    assert cap.point_names == ("Root", "Arm", "Hand", "Arm_2", "Hand_End")
    assert cap.skeleton.joint_names == cap.point_names[:4]
    assert any("duplicate" in w for w in cap.warnings)
    # A joint may take the name an End Site would get: the joint keeps it, the End Site is renamed.
    cap = bvh.read(write(tmp_path, tiny_text().replace("JOINT Tip", "JOINT Hand_End")), M_CFG)
    assert cap.point_names == ("Root", "Arm", "Hand", "Hand_End", "Hand_End_2")
    assert cap.skeleton.joint_names == cap.point_names[:4]


def test_two_roots_and_a_bad_frames_line(tmp_path: Path):
    second = "ROOT Prop\n{\n  OFFSET 0 0 0\n  CHANNELS 3 Xposition Yposition Zposition\n}\n"
    frames = [[*f, 1, 2, 3] for f in TINY_FRAMES]
    text = tiny_text(frames, declared="lots").replace("MOTION", second + "MOTION", 1)
    cap = bvh.read(write(tmp_path, text), M_CFG)
    assert list(cap.skeleton.parents) == [-1, 0, 1, 0, -1]
    assert np.allclose(cap.point("Prop"), [1, -3, 2])  # (1, 2, 3) Y up -> Z up
    assert cap.source.frames_in_file == 3 and any("'lots' is not a frame count" in w for w in cap.warnings)


def test_non_finite_values_become_gaps(tmp_path: Path):
    frames = [list(f) for f in TINY_FRAMES]
    frames[1][12] = float("nan")  # Hand's first rotation: Hand's End Site is lost, the rest stays
    cap = bvh.read(write(tmp_path, tiny_text(frames)), M_CFG)
    assert not cap.valid[1, cap.index("Hand_End")]
    assert cap.valid[1, : cap.index("Tip") + 1].all() and cap.valid[[0, 2]].all()


# -- invariants and speed ---------------------------------------------------------------------------
@pytest.mark.parametrize("path", SAMPLE_BVH, ids=ids(SAMPLE_BVH))
def test_capture_invariants_and_round_trip(path: Path, tmp_path: Path):
    cap = load(path)
    sk = cap.skeleton
    for arr in (cap.points, cap.valid, cap.time, sk.parents, sk.offsets, sk.rotations):
        assert not arr.flags.writeable
    with pytest.raises(ValueError):
        sk.rotations[0, 0, 0] = 1.0
    assert cap.points.shape == (cap.n_frames, cap.n_points, 3)
    assert sk.rotations.shape == (cap.n_frames, len(sk.joint_names), 4)
    assert cap.point_names[: len(sk.joint_names)] == sk.joint_names
    assert all(n.endswith("_End") for n in cap.point_names[len(sk.joint_names) :])
    assert cap.valid.all() and cap.time[0] == 0.0
    assert np.allclose(np.diff(cap.time), 1.0 / cap.rate_hz)
    loaded = Capture.load(cap.save(tmp_path / "c.npz"))
    assert loaded.equals(cap) and dataclasses.asdict(loaded.source) == dataclasses.asdict(cap.source)
