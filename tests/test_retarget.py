"""Stage 2: captured hand paths in the character's shoulder frame, on real captures and exact cases."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from dsmc_testutil import SAMPLES
from scipy.spatial.transform import Rotation

from pipeline.canonical import Capture, Source
from pipeline.config import IngestConfig, LandmarksConfig, RetargetConfig
from pipeline.errors import InputError
from pipeline.formats import read_capture
from pipeline.landmarks import resolve, table
from pipeline.retarget import Retargeted
from pipeline.retarget import retarget as _retarget_table

SHOULDERS = {"left": np.array([0.0, 0.175, 1.42]), "right": np.array([0.0, -0.175, 1.42])}
LENGTHS = {"left": 0.64, "right": 0.64}
CFG = RetargetConfig()


def retarget(cap: Capture, lm, cfg: RetargetConfig, shoulders, lengths) -> Retargeted:
    """Stage 2 as the pipeline runs it: the capture's landmark table, then the retargeting."""
    return _retarget_table(table(cap, lm, LandmarksConfig()), cfg, shoulders, lengths, where=cap.source.file)


def _synthetic(n: int = 240, rate: float = 120.0, yaw=None, shift=None) -> Capture:
    """A person whose right hand circles in front of the shoulder; optional whole-body yaw (rad, (n,))
    and translation (m, (n, 3)) applied to every point."""
    t = np.arange(n) / rate
    names = ["LSHO", "RSHO", "RELB", "RWRA", "RFIN", "LELB", "LWRA", "LFIN", "SACR"]
    body = {
        "LSHO": [0.0, 0.2, 1.4], "RSHO": [0.0, -0.2, 1.4], "RELB": [0.0, -0.2, 1.1], "LELB": [0.0, 0.2, 1.1],
        "LWRA": [0.0, 0.2, 0.85], "LFIN": [0.0, 0.2, 0.75], "SACR": [0.0, 0.0, 1.0],
    }
    pts = np.zeros((n, len(names), 3))
    for i, nm in enumerate(names):
        if nm in body:
            pts[:, i] = body[nm]
    a = 2 * np.pi * 0.5 * t
    hand = np.stack([0.3 + 0.1 * np.cos(a), -0.2 + 0.1 * np.sin(a), np.full(n, 1.2)], axis=1)
    pts[:, names.index("RFIN")] = hand
    pts[:, names.index("RWRA")] = 0.5 * (hand + pts[:, names.index("RELB")])
    if yaw is not None:
        R = Rotation.from_euler("z", np.asarray(yaw)[:, None]).as_matrix()  # (n, 3, 3)
        pts = np.einsum("tij,tpj->tpi", R, pts)
    if shift is not None:
        pts = pts + shift[:, None, :]
    src = Source(format="trc", file="synthetic.trc", sha256="0" * 64, units="m", scale_to_m=1.0, up_axis="z",
                 frames_in_file=n, reader="test")
    return Capture("synthetic", tuple(names), pts, np.ones((n, len(names)), bool), t, rate, src)


def _map(cap: Capture):
    return resolve(cap, "plug_in_gait", {
        "left_shoulder": "LSHO", "right_shoulder": "RSHO", "left_elbow": "LELB", "right_elbow": "RELB",
        "left_wrist": "LWRA", "right_wrist": "RWRA", "left_hand": "LFIN", "right_hand": "RFIN", "pelvis": "SACR",
    })


def test_whole_body_motion_is_removed():
    still = _synthetic()
    n = still.n_frames
    t = still.time
    moving = _synthetic(yaw=0.8 * np.sin(t), shift=np.stack([0.5 * t, 0.2 * t, np.zeros(n)], axis=1))
    a = retarget(still, _map(still), CFG, SHOULDERS, LENGTHS).arms["right"]
    b = retarget(moving, _map(moving), CFG, SHOULDERS, LENGTHS).arms["right"]
    assert a.stats["torso_frame"] == "shoulders+pelvis"
    np.testing.assert_allclose(b.segments[0].points, a.segments[0].points, atol=1e-9)


def test_scale_and_frame_on_the_character():
    cap = _synthetic()
    arm = retarget(cap, _map(cap), CFG, SHOULDERS, LENGTHS).arms["right"]
    # Capture arm: 0.3 (upper arm) + 0.3 (forearm to the wrist marker mean) + ... measured from its markers.
    sh, el = np.array([0, -0.2, 1.4]), np.array([0, -0.2, 1.1])
    p = arm.segments[0].points
    assert arm.end == "hand" and arm.stats["scale"] == pytest.approx(0.64 / arm.stats["capture_arm_length_m"])
    assert arm.stats["capture_arm_length_m"] > np.linalg.norm(sh - el)
    # The hand circles in front of (x > 0) and below the shoulder, on the right side, scaled.
    rel = (p - SHOULDERS["right"]) / arm.stats["scale"]
    assert np.all(rel[:, 0] > 0.15) and np.allclose(rel[:, 2], -0.2, atol=1e-9)


def test_gaps_short_interpolated_long_split():
    cap = _synthetic(n=360)
    valid = np.ones(cap.valid.shape, bool)
    i = cap.point_names.index("RFIN")
    valid[100:106, i] = False  # 50 ms: filled in
    valid[200:260, i] = False  # 0.5 s: splits the path
    pts = np.where(valid[..., None], cap.points, np.nan)
    cap2 = dataclasses.replace(cap, points=pts, valid=valid)
    arm = retarget(cap2, _map(cap2), CFG, SHOULDERS, LENGTHS).arms["right"]
    assert arm.stats["segments"] == 2 and arm.stats["frames_interpolated"] == 6
    s0, s1 = arm.segments
    assert s0.frames[0] == 0 and s0.frames[-1] == 199 and s1.frames[0] == 260
    assert s0.interpolated[100:106].all() and not s0.interpolated[:100].any()
    full = retarget(cap, _map(cap), CFG, SHOULDERS, LENGTHS).arms["right"].segments[0].points
    # A straight line through a gap on a circle stays within the chord's sagitta.
    assert np.abs(s0.points[100:106] - full[100:106]).max() < 0.01


def test_points_beyond_reach_are_clamped_and_counted():
    cap = _synthetic()
    short = {"left": 0.64, "right": 0.3}  # a character with short arms: the path lies beyond its reach
    arm = retarget(cap, _map(cap), dataclasses.replace(CFG, reach_fraction=0.9), SHOULDERS, short).arms["right"]
    r = np.linalg.norm(arm.segments[0].points - SHOULDERS["right"], axis=1)
    assert r.max() <= 0.9 * 0.3 + 1e-9
    assert arm.stats["clamped"] == int(np.sum(r > 0.9 * 0.3 - 1e-9))


def test_real_captures_land_within_reach():
    for name in ("cmu_13_26_direct_traffic_wave.bvh", "ktk_kinematics_tennis_serve.c3d", "pyomeca_markers.trc"):
        cap = read_capture(SAMPLES / name, IngestConfig())
        rt = retarget(cap, resolve(cap), CFG, SHOULDERS, LENGTHS)
        for side, arm in rt.arms.items():
            assert arm.segments, (name, side)
            assert 0.7 < arm.stats["scale"] < 1.4, (name, side, arm.stats)
            for seg in arm.segments:
                r = np.linalg.norm(seg.points - SHOULDERS[side], axis=1)
                assert r.max() <= CFG.reach_fraction * LENGTHS[side] + 1e-9
                assert np.all(np.diff(seg.times) > 0)
            if name.startswith("pyomeca"):
                # One arm: its frame comes from the sternum, spine and pelvis; the hand works in front.
                assert arm.stats["torso_frame"] == "sternum+spine+pelvis"
                assert np.median(arm.segments[0].points[:, 0]) > 0.0


def test_no_common_arm_is_an_input_error():
    cap = read_capture(SAMPLES / "pyomeca_markers.trc", IngestConfig())
    with pytest.raises(InputError, match="no arm in common"):
        retarget(cap, resolve(cap), CFG, {"left": SHOULDERS["left"]}, {"left": 0.64})
