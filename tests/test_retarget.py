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


# ---------------------------------------------------------------------------------------------
# The channels beyond the hand path
# ---------------------------------------------------------------------------------------------

BONES = {"left": (0.283, 0.270, 0.087), "right": (0.283, 0.270, 0.087)}


def _channels(cap: Capture, cfg: RetargetConfig = CFG, lm=None) -> Retargeted:
    return _retarget_table(table(cap, lm or resolve(cap), LandmarksConfig()), cfg, SHOULDERS, LENGTHS,
                           bone_lengths=BONES, skeleton=cap.skeleton, where=cap.source.file)


def _arm_capture(angle: np.ndarray) -> Capture:
    """Both shoulders, a pelvis and a right arm (shoulder, elbow, wrist, hand, radial and ulnar wrist
    markers) whose elbow and hand turn about the shoulder -> wrist axis by ``angle`` (rad, (n,))."""
    n = len(angle)
    names = ["LSHO", "RSHO", "RELB", "RWRA", "RWRB", "RFIN", "LELB", "LWRA", "LFIN", "SACR"]
    sh = np.array([0.0, -0.2, 1.4])
    wr = np.array([0.35, -0.25, 1.2])
    axis = (wr - sh) / np.linalg.norm(wr - sh)
    R = Rotation.from_rotvec(np.asarray(angle)[:, None] * axis).as_matrix()  # (n, 3, 3) about the axis
    arm = {"RELB": [0.1, -0.2, 1.1], "RFIN": [0.43, -0.27, 1.15], "RWRA": [0.35, -0.23, 1.2], "RWRB": [0.35, -0.27, 1.2]}
    pts = np.zeros((n, len(names), 3))
    fixed = {"LSHO": [0.0, 0.2, 1.4], "RSHO": sh, "LELB": [0.0, 0.2, 1.1], "LWRA": [0.0, 0.2, 0.85],
             "LFIN": [0.0, 0.2, 0.75], "SACR": [0.0, 0.0, 1.0]}
    for k, nm in enumerate(names):
        if nm in fixed:
            pts[:, k] = fixed[nm]
        else:
            pts[:, k] = sh + np.einsum("tij,j->ti", R, np.asarray(arm[nm]) - sh)
    t = np.arange(n) / 100.0
    src = Source("trc", "arm.trc", "0" * 64, "m", 1.0, "z", n, "test")
    return Capture("arm", tuple(names), pts, np.ones((n, len(names)), bool), t, 100.0, src)


def test_swivel_follows_a_rotation_about_the_shoulder_wrist_axis():
    angle = np.linspace(0.0, 1.5, 60)
    rt = _channels(_arm_capture(angle))
    ch = rt.channels["right"]
    assert ch.swivel_valid.all()
    np.testing.assert_allclose(np.unwrap(ch.swivel - ch.swivel[0]), angle, atol=1e-9)
    # The hand turns with the arm: its frame turns by the same angle.
    from pipeline.anatomy import geodesic_deg

    assert ch.hand_rotation_valid.all() and ch.radial_cue == "pair" and ch.hand_rotation_source == "points"
    np.testing.assert_allclose(geodesic_deg(ch.hand_rotation[0], ch.hand_rotation), np.degrees(angle), atol=1e-5)


def test_chained_landmarks_have_the_characters_bone_lengths():
    for name in ("cmu_13_26_direct_traffic_wave.bvh", "ktk_kinematics_tennis_serve.c3d", "pyomeca_markers.trc"):
        cap = read_capture(SAMPLES / name, IngestConfig())
        rt = _channels(cap)
        for side, ch in rt.channels.items():
            L, ok = ch.landmarks, ch.landmarks_valid
            assert ok[:, 3].mean() > 0.9, (name, side)
            np.testing.assert_allclose(L[ok[:, 0], 0], SHOULDERS[side][None].repeat(ok[:, 0].sum(), 0))
            for k in range(3):
                v = ok[:, k + 1]
                np.testing.assert_allclose(np.linalg.norm(L[v, k + 1] - L[v, k], axis=1), BONES[side][k], rtol=1e-9)
            assert np.isnan(L[~ok]).all()
            # The capture's own landmarks: the same directions at the capture's own bone lengths, from its
            # shoulder; the scaled hand path points where the own wrist (or hand) does (it is that times the
            # arm's scale, clamped within the character's reach).
            own = ch.own_landmarks
            assert ch.scale == rt.arms[side].stats["scale"] and np.isnan(own[~ok]).all()
            for k in range(3):
                v = ok[:, k + 1]
                d_own, d_ch = own[v, k + 1] - own[v, k], L[v, k + 1] - L[v, k]
                np.testing.assert_allclose(d_own / np.linalg.norm(d_own, axis=1)[:, None],
                                           d_ch / BONES[side][k], atol=1e-9)
            end = 3 if rt.arms[side].stats["end"] == "hand" else 2
            seg = rt.arms[side].segments[0]
            i = np.searchsorted(ch.time, seg.times[0])
            if ok[i, end]:
                a, b = seg.points[0] - SHOULDERS[side], ch.scale * own[i, end]
                np.testing.assert_allclose(a / np.linalg.norm(a), b / np.linalg.norm(b), atol=1e-6)
                assert np.linalg.norm(a) <= np.linalg.norm(b) + 1e-9
            # The scaled path's swivel is the capture's own (a uniform scale keeps the angle); the chained
            # path's is the chain's (its bones' ratio moves the shoulder -> wrist axis): a few degrees apart.
            from pipeline.anatomy import swivel, wrapped_deg

            ch2 = _channels(cap, dataclasses.replace(CFG, hand_path="chained")).channels[side]
            both = ok[:, 2] & ch2.swivel_valid
            sw, _ = swivel(L[both, 0], L[both, 1], L[both, 2])
            np.testing.assert_allclose(sw, ch2.swivel[both], atol=1e-9)
            assert np.median(wrapped_deg(ch.swivel[both], ch2.swivel[both])) < 10.0, (name, side)


def test_chained_hand_path_ends_at_the_chain_and_stays_close_to_scaled():
    cap = read_capture(SAMPLES / "ktk_kinematics_tennis_serve.c3d", IngestConfig())
    scaled = _channels(cap)
    chained = _channels(cap, dataclasses.replace(CFG, hand_path="chained"))
    for side in ("left", "right"):
        a, b = scaled.arms[side], chained.arms[side]
        assert a.stats["hand_path"] == "scaled" and b.stats["hand_path"] == "chained"
        seg = b.segments[0]
        L = chained.channels[side].landmarks[seg.frames, 3]
        r = np.linalg.norm(L - SHOULDERS[side], axis=1)
        inside = r <= CFG.reach_fraction * LENGTHS[side]
        np.testing.assert_allclose(seg.points[inside & ~seg.interpolated], L[inside & ~seg.interpolated], atol=1e-12)
        # Both are the same gesture on the same arm: a few centimetres apart at most, typically.
        d = np.linalg.norm(a.segments[0].points[: len(seg.points)] - seg.points, axis=1)
        assert np.median(d) < 0.1, (side, np.median(d))


def test_point_hand_frame_from_plug_in_gait_markers():
    cap = read_capture(SAMPLES / "ktk_kinematics_tennis_serve.c3d", IngestConfig())
    rt = _channels(cap)
    for side, ch in rt.channels.items():
        assert ch.radial_cue == "pair" and ch.hand_rotation_source == "points"
        H = ch.hand_rotation[ch.hand_rotation_valid]
        assert len(H) > 0.9 * len(ch.time)
        np.testing.assert_allclose(np.einsum("tji,tjk->tik", H, H), np.broadcast_to(np.eye(3), H.shape), atol=1e-9)
        np.testing.assert_allclose(np.linalg.det(H), 1.0, atol=1e-9)
        # x is distal: along the captured wrist -> hand direction in the torso frame, so along the chain.
        L = ch.landmarks[ch.hand_rotation_valid]
        d = (L[:, 3] - L[:, 2]) / BONES[side][2]
        np.testing.assert_allclose(np.einsum("ti,ti->t", d, H[:, :, 0]), 1.0, atol=1e-9)
        # y is radial: the thumb side, from WRB (ulnar) towards WRA (radial).
        assert rt.found[side]["hand_orientation"] == {"found": True, "source": "points", "valid_frac": 1.0,
                                                      "radial_cue": "pair"}
    assert rt.body.sources == {"torso": "points", "head": "points"}


def test_bvh_hand_frame_from_joint_rotations():
    from pipeline.anatomy import geodesic_deg

    cap = read_capture(SAMPLES / "cmu_13_26_direct_traffic_wave.bvh", IngestConfig())
    rt = _channels(cap)
    names = cap.point_names
    for side, ch in rt.channels.items():
        assert ch.hand_rotation_source == "joints" and ch.radial_cue == "thumb" and ch.hand_rotation_valid.all()
        # The hand frame rides on the wrist joint (CMU's finger base and thumb joints sit on it, so no
        # point shows its rotation): in the wrist joint's own frame, found here by composing the local
        # rotations down the chain, the hand frame stays put.
        sk = cap.skeleton
        j = sk.joint_names.index(f"{side.capitalize()}Hand")
        chain = [j]
        while sk.parents[chain[-1]] >= 0:
            chain.append(int(sk.parents[chain[-1]]))
        W = Rotation.identity(cap.n_frames)
        for k in reversed(chain):
            W = W * Rotation.from_quat(sk.rotations[:, k])
        world = np.einsum("tij,tjk->tik", rt_torso(cap, side), ch.hand_rotation)
        local = np.einsum("tji,tjk->tik", W.as_matrix(), world)
        assert np.abs(local - local[0]).max() < 1e-9
        # Its x axis is distal: within the finger base's flexion of the wrist -> hand (index) direction.
        wrist = cap.points[:, names.index(f"{side.capitalize()}Hand")]
        hand = cap.points[:, names.index(f"{side.capitalize()}HandIndex1")]
        u = (hand - wrist) / np.linalg.norm(hand - wrist, axis=1)[:, None]
        assert np.median(np.degrees(np.arccos(np.clip(np.einsum("ti,ti->t", u, world[:, :, 0]), -1, 1)))) < 45.0
        # Frames are rotations, and the hand turns during the capture.
        assert geodesic_deg(ch.hand_rotation[0], ch.hand_rotation).max() > 20.0
    assert rt.body.sources == {"torso": "joints", "head": "joints"}
    assert rt.body.torso_valid.all() and rt.body.head_valid.all()


def rt_torso(cap: Capture, side: str) -> np.ndarray:
    from pipeline.retarget import _torso_frames

    return _torso_frames(table(cap, resolve(cap), LandmarksConfig()), side)[0]


def test_captures_lacking_a_channel_report_it_absent():
    cap = read_capture(SAMPLES / "pyomeca_markers.trc", IngestConfig())
    rt = _channels(cap)
    assert set(rt.channels) == {"right"}
    assert rt.found["head"] == {"found": False, "source": None, "valid_frac": 0.0}
    assert rt.found["torso"]["found"] and rt.found["torso"]["source"] == "points"
    assert rt.body.sources["head"] is None and not rt.body.head_valid.any() and np.isnan(rt.body.head).all()
    # A capture with no radial cue (an elbow-and-wrist set): no hand orientation, NaN, never zeros.
    names = ["LSHO", "RSHO", "LELB", "RELB", "LWRI", "RWRI", "LFIN", "RFIN"]
    src = _arm_capture(np.zeros(30))
    keep = {"LSHO": "LSHO", "RSHO": "RSHO", "LELB": "LELB", "RELB": "RELB", "LWRI": "LWRA", "RWRI": "RWRA",
            "LFIN": "LFIN", "RFIN": "RFIN"}
    pts = src.points[:, [src.point_names.index(keep[n]) for n in names]]
    bare = Capture("bare", tuple(names), pts, np.ones(pts.shape[:2], bool), src.time, 100.0, src.source)
    rt = _channels(bare)
    for side in ("left", "right"):
        ch = rt.channels[side]
        assert ch.radial_cue is None and ch.hand_rotation_source is None
        assert not ch.hand_rotation_valid.any() and np.isnan(ch.hand_rotation).all()
        assert rt.found[side]["hand_orientation"]["found"] is False
    assert rt.body is None
    assert rt.found["torso"]["found"] is False and rt.found["head"]["found"] is False
    assert rt.to_json()["channels"] == rt.found


@pytest.mark.parametrize("rel", ["bvh/misc/bvhpython_test_freebvh.bvh", "bvh/misc/pybvh_bvh_test3.bvh"])
def test_bvh_joint_and_point_hand_frames_agree(rel):
    """Where a skeleton's thumb and hand points ride on its wrist joint (Mixamo-style ``HandThumb1`` and
    ``HandMiddle1``), the frame from the joint rotation and the one from the points agree."""
    from dsmc_testutil import shared_file

    from pipeline.anatomy import geodesic_deg
    from pipeline.retarget import _hand_rotation_points

    cap = read_capture(shared_file(rel), IngestConfig())
    lm = table(cap, resolve(cap), LandmarksConfig())
    rt = _channels(cap)
    for side, ch in rt.channels.items():
        assert ch.hand_rotation_source == "joints"
        H, v, cue, source = _hand_rotation_points(lm, side)
        assert cue == "thumb" and source == "points" and v.all()
        from pipeline.retarget import _torso_frames

        R = _torso_frames(lm, side)[0]
        H = np.einsum("tji,tjk->tik", R, H)
        assert np.median(geodesic_deg(H, ch.hand_rotation)) < 6.0, side


def test_chained_path_without_a_hand_carries_the_forearm_on():
    src = _arm_capture(np.linspace(0.0, 1.0, 40))
    names = [n for n in src.point_names if not n.endswith("FIN")]
    pts = src.points[:, [src.point_names.index(n) for n in names]]
    cap = Capture("nohand", tuple(names), pts, np.ones(pts.shape[:2], bool), src.time, 100.0, src.source)
    rt = _channels(cap, dataclasses.replace(CFG, hand_path="chained"))
    arm, ch = rt.arms["right"], rt.channels["right"]
    assert arm.end == "wrist" and arm.stats["hand_path"] == "chained"
    assert not ch.landmarks_valid[:, 3].any() and ch.landmarks_valid[:, 2].all()
    L = ch.landmarks
    fore = (L[:, 2] - L[:, 1]) / BONES["right"][1]
    np.testing.assert_allclose(arm.segments[0].points, L[:, 2] + BONES["right"][2] * fore, atol=1e-12)
    assert rt.found["right"]["hand_orientation"]["found"] is False  # no hand point: no hand frame


def test_a_path_ending_at_the_wrist_carries_the_characters_hand_on_along_the_forearm():
    """``retarget.end = wrist`` (as a capture without hand markers): the scale is the shoulder -> wrist
    lengths' ratio, and the path is the scaled wrist carried on by the character's hand length along the
    captured forearm, so that the character's end point (its hand) puts its wrist on the scaled wrist."""
    cap = read_capture(SAMPLES / "ktk_kinematics_tennis_serve.c3d", IngestConfig())
    rt = _channels(cap, dataclasses.replace(CFG, end="wrist"))
    hand = _channels(cap)
    for side in ("left", "right"):
        arm, ch = rt.arms[side], rt.channels[side]
        assert arm.stats["end"] == "wrist" and arm.stats["hand_carried"]
        assert not hand.arms[side].stats["hand_carried"]
        b = BONES[side]
        assert arm.stats["scale"] == pytest.approx((b[0] + b[1]) / arm.stats["capture_arm_length_m"])
        seg = arm.segments[0]
        keep = ~seg.interpolated
        i = np.searchsorted(ch.time, seg.times[keep])
        fore = ch.own_landmarks[i, 2] - ch.own_landmarks[i, 1]
        want = arm.stats["scale"] * ch.own_landmarks[i, 2] + b[2] * fore / np.linalg.norm(fore, axis=1)[:, None]
        near = np.linalg.norm(want, axis=1) < CFG.reach_fraction * LENGTHS[side] - 1e-6  # not pulled back
        assert near.mean() > 0.5
        np.testing.assert_allclose(seg.points[keep][near] - SHOULDERS[side], want[near], atol=1e-9)
