"""Landmark presets: every bundled sample and the arm captures in ../shared resolve to plausible arms."""

from __future__ import annotations

import numpy as np
import pytest
from dsmc_testutil import SAMPLES, shared_file

from pipeline import landmarks
from pipeline.canonical import Capture, Source
from pipeline.config import IngestConfig, LandmarksConfig
from pipeline.errors import LandmarkError
from pipeline.formats import read_capture


def _synthetic(names, n=4) -> Capture:
    pts = np.arange(n * len(names) * 3, dtype=float).reshape(n, len(names), 3)
    src = Source("csv", "s.csv", "0" * 64, "m", 1.0, "z", n, "test")
    return Capture("s", tuple(names), pts, np.ones((n, len(names)), bool), np.arange(n) / 10, 10.0, src)


def _path(cap: Capture, lm: landmarks.LandmarkMap, name: str):
    return landmarks.table(cap, lm, LandmarksConfig()).path(name)


def _arm_length(cap: Capture, lm: landmarks.LandmarkMap, side: str) -> float:
    sho, _ = _path(cap, lm, f"{side}_shoulder")
    elb, _ = _path(cap, lm, f"{side}_elbow")
    wri, _ = _path(cap, lm, f"{side}_wrist")
    return float(np.nanmedian(np.linalg.norm(elb - sho, axis=1) + np.linalg.norm(wri - elb, axis=1)))


SAMPLE_PRESETS = {
    "cmu_13_26_direct_traffic_wave.bvh": ("cmu_bvh", ("left", "right")),
    "cmu_12_01_walk.bvh": ("cmu_bvh", ("left", "right")),
    "ktk_kinematics_tennis_serve.c3d": ("plug_in_gait", ("left", "right")),
    "ktk_kinematics_tennis_serve.csv": ("plug_in_gait", ("left", "right")),
    "pyomeca_markers.trc": ("irsst_upper_limb", ("right",)),
    "pyomeca_markers.csv": ("irsst_upper_limb", ("right",)),
}


@pytest.mark.parametrize("name", sorted(SAMPLE_PRESETS))
def test_samples_resolve_to_plausible_arms(name):
    cap = read_capture(SAMPLES / name, IngestConfig())
    lm = landmarks.resolve(cap)
    preset, sides = SAMPLE_PRESETS[name]
    assert lm.preset == preset
    assert lm.sides == sides
    for side in sides:
        # Upper arm + forearm of an adult: 0.4 to 0.75 m.
        assert 0.4 < _arm_length(cap, lm, side) < 0.75, side


@pytest.mark.parametrize(
    "rel, preset",
    [
        ("bvh/bandai_namco/dataset-2_wave-both-hands_normal_001.bvh", "bandai_bvh"),
        ("bvh/misc/bvhpython_test_freebvh.bvh", "bvh_standard"),
        ("bvh/misc/bvhpython_test_mocapbank.bvh", "bvh_collar"),
        ("bvh/edge/bvhio_example.bvh", "bvh_standard"),
        ("c3d/arm_hand/Xsens_Basketball.c3d", "xsens"),
        ("c3d/arm_hand/ART-Human_hands_real_no6dof.c3d", "art_human"),
        ("c3d/gait/ezc3d_Qualisys.c3d", "isb_hand"),
        ("c3d/gait/MAC_Sample_Jump2.c3d", "plug_in_gait"),
        ("c3d/gait/ktk_kinematics_basket_sprint.c3d", "ktk_wheelchair"),
        ("trc/opensim_rajagopal_motion_capture_walk.trc", "opensim"),
        ("trc/opensim_gait2354_subject01_walk1.trc", "opensim"),
        ("trc/opensim_arm26_elbow_flex.trc", "opensim"),
    ],
)
def test_shared_captures_match_their_preset(rel, preset):
    cap = read_capture(shared_file(rel), IngestConfig())
    lm = landmarks.resolve(cap)
    assert lm.preset == preset
    for side in lm.sides:
        assert 0.3 < _arm_length(cap, lm, side) < 0.85, (rel, side)


def test_prefix_and_case_insensitive_matching():
    cap = _synthetic(["Subj:rsho", "Subj:RELB", "Subj:RWRA", "Subj:RWRB", "Subj:C7"])
    lm = landmarks.resolve(cap)
    assert lm.preset == "plug_in_gait" and lm.sides == ("right",)
    assert lm.points["right_wrist"] == ("Subj:RWRA", "Subj:RWRB")
    pos, valid = _path(cap, lm, "right_wrist")
    assert valid.all()
    np.testing.assert_allclose(pos, cap.points[:, 2:4].mean(axis=1))


def test_user_mapping_overrides_and_errors():
    cap = _synthetic(["a", "b", "c", "d"])
    with pytest.raises(LandmarkError) as e:
        landmarks.resolve(cap)
    assert "a, b, c, d" in str(e.value) and "s.csv" in str(e.value)
    assert landmarks.resolve(cap, require=False) is None
    lm = landmarks.resolve(cap, mapping={"left_shoulder": "a", "left_elbow": "b", "left_wrist": "c+d"})
    assert lm.sides == ("left",) and lm.preset == "config"
    with pytest.raises(LandmarkError, match="no such point"):
        landmarks.resolve(cap, mapping={"left_shoulder": "zz"})


def test_mean_landmark_is_a_gap_where_any_part_is():
    cap = _synthetic(["RSHO", "RELB", "RWRA", "RWRB"])
    pts = np.array(cap.points)
    pts[1, 3] = np.nan
    cap = Capture("s", cap.point_names, pts, np.ones(pts.shape[:2], bool), cap.time, 10.0, cap.source)
    lm = landmarks.resolve(cap)
    _, valid = _path(cap, lm, "right_wrist")
    assert valid.tolist() == [True, False, True, True]


def test_topic_names_match_like_marker_names():
    # MCAP captures name points after topics or TF frames.
    cap = _synthetic(["/mocap/RSHO/pose", "/mocap/RELB/pose", "/mocap/RWRI/pose", "/mocap/C7/pose"])
    lm = landmarks.resolve(cap)
    assert lm.preset == "plug_in_gait" and lm.points["right_wrist"] == ("/mocap/RWRI/pose",)


# The radial cues, head, pelvis and thorax points of the bundled samples (and their arms unchanged).
SAMPLE_EXTRAS = {
    "cmu_13_26_direct_traffic_wave.bvh": {
        "right_hand": ("RightHandIndex1",), "right_wrist": ("RightHand",), "right_shoulder": ("RightArm",),
        "left_thumb": ("LThumb_End",), "right_thumb": ("RThumb_End",), "head": ("Head",), "neck": ("Neck",),
    },
    "ktk_kinematics_tennis_serve.csv": {
        "right_hand": ("RFIN",), "right_wrist": ("RWRA", "RWRB"), "right_shoulder": ("RSHO",),
        "right_radial": ("RWRA",), "right_ulnar": ("RWRB",), "left_radial": ("LWRA",), "left_ulnar": ("LWRB",),
        "head_right": ("RFHD", "RBHD"), "head_left": ("LFHD", "LBHD"), "head_front": ("LFHD", "RFHD"),
        "head_back": ("LBHD", "RBHD"), "pelvis_right": ("RASI",), "pelvis_left": ("LASI",),
        "pelvis_back": ("LPSI", "RPSI"), "clav": ("CLAV",), "strn": ("STRN",), "c7": ("C7",), "t10": ("T10",),
    },
    "pyomeca_markers.trc": {
        "right_hand": ("INDEX",), "right_wrist": ("STYLr", "STYLu"), "right_shoulder": ("ACRO_tip",),
        "right_radial": ("STYLr",), "right_ulnar": ("STYLu",), "pelvis_right": ("ASISr",), "pelvis_left": ("ASISl",),
        "pelvis_back": ("PSISl", "PSISr"), "clav": ("STER",), "strn": ("XIPH",), "t10": ("T10",),
    },
}


@pytest.mark.parametrize("name", sorted(SAMPLE_EXTRAS))
def test_samples_resolve_their_cues_head_and_pelvis(name):
    cap = read_capture(SAMPLES / name, IngestConfig())
    lm = landmarks.resolve(cap)
    for key, points in SAMPLE_EXTRAS[name].items():
        assert lm.points.get(key) == points, (name, key)
    lt = landmarks.table(cap, lm, LandmarksConfig())
    for key in SAMPLE_EXTRAS[name]:
        assert lt.has(key) and lt.path(key)[1].mean() > 0.9, (name, key)
    # Nothing else is claimed: no head for the one-arm set, no radial pair for the skeleton.
    absent = {"cmu_13_26_direct_traffic_wave.bvh": ("right_radial", "head_left", "pelvis_back"),
              "ktk_kinematics_tennis_serve.csv": ("right_thumb", "head", "head_top"),
              "pyomeca_markers.trc": ("head_left", "right_thumb", "c7")}[name]
    assert not any(lt.has(k) for k in absent)


def test_extra_names_never_change_the_chosen_preset():
    # The arm names of one preset with a second preset's head and radial names: the arm's preset wins,
    # and the other's extras are not borrowed.
    cap = _synthetic(["RSHO", "RELB", "RWRA", "RWRB", "pRightAuricularis", "pLeftAuricularis", "pBackOfHead",
                      "pRightRadialStyloid", "pRightUlnarStyloid"])
    lm = landmarks.resolve(cap)
    assert lm.preset == "plug_in_gait" and lm.points["right_radial"] == ("RWRA",)
    assert "head_left" not in lm.points


def test_a_skeletal_captures_figure_has_its_whole_skeleton():
    """The capture panel's figure of a BVH: a bone from every joint to its parent and from every End Site to
    its joint (the skeleton's own lengths in every frame); a marker capture has none."""
    cap = read_capture(SAMPLES / "cmu_12_01_walk.bvh", IngestConfig())
    lm = landmarks.resolve(cap, "auto", {}, require=True)
    fig = landmarks.figure(cap, landmarks.table(cap, lm, LandmarksConfig()))
    sk = cap.skeleton
    J = len(sk.joint_names)
    ends = [n for n in cap.point_names[J:] if n.endswith("_End")]
    assert len(fig.point_bones) == (J - 1) + len(ends) and ends
    children = {a for a, _ in fig.point_bones}
    assert children == set(range(1, J)) | {J + i for i in range(len(ends))}
    for a, b in fig.point_bones:
        if a < J:
            assert b == sk.parents[a]
        length = np.linalg.norm(fig.points[:, a] - fig.points[:, b], axis=1)
        assert np.ptp(length) < 1e-6  # a rigid bone of the skeleton, not a marker pair
    trc = read_capture(SAMPLES / "pyomeca_markers.trc", IngestConfig())
    assert landmarks.figure(trc, landmarks.table(trc, landmarks.resolve(trc, "auto", {}, require=True),
                                                 LandmarksConfig())).point_bones == ()
