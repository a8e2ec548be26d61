"""Captured fingers: their angles from a finger's chain of points, the character's fingers following them,
and hand-only captures (a Leap Motion BVH) with the arm held in a reaching posture."""

from __future__ import annotations

import json

import numpy as np
import pytest
from dsmc_testutil import ROOT, dsmc, shared_file

from pipeline import anatomy, landmarks
from pipeline.canonical import FINGER_JOINTS, FINGERS
from pipeline.config import Config
from pipeline.formats import read_capture

LEAP = ROOT / "data" / "fixtures" / "leap_clenching.bvh"
GLOVE_FIXTURE = ROOT / "data" / "fixtures" / "dfki_glove_pillow_qualisys_100.tsv"
GLOVE_CONFIG = ROOT / "configs" / "dfki_glove.yaml"
SMALL = ["--set", "learn.samples=1500", "--set", "video.enabled=false", "--no-progress"]


def test_finger_angles_recover_the_characters_own_finger_joints(default):
    """On the character's own forward kinematics (both hands, random finger postures within the limits,
    the arms turned too) the capture-side angles are the finger DoFs: the two sides' conventions agree."""
    ch = default.clone()
    rng = np.random.default_rng(7)
    names = list(ch.dof_names)
    q = ch.positions().copy()
    for side in ch.sides:
        q[ch.arms[side].dofs] = 0.5 * rng.uniform(ch.arms[side].lower, ch.arms[side].upper)
    truth = {}
    for i in ch.finger_dofs:
        dof = ch.skeleton.getDof(int(i))
        q[i] = truth[names[i]] = rng.uniform(dof.getPositionLowerLimit(), dof.getPositionUpperLimit())
    ch.set_positions(q)
    for side in ch.sides:
        P = ch.finger_points(side)
        wrist = ch.skeleton.getBodyNode(f"{side}_hand").getWorldTransform().translation()
        R, ok = anatomy.hand_frame(wrist, P[2, 0], P[1, 0] - P[4, 0])
        assert ok
        for i, finger in enumerate(FINGERS):
            a, v = anatomy.finger_angles(R[None], P[i][None], side, finger)
            assert v.all()
            want = [truth[f"{side}_{finger}_{j}"] for j in FINGER_JOINTS[finger]]
            np.testing.assert_allclose(a[0], want, atol=1e-9, err_msg=f"{side} {finger}")


def test_finger_chains_follow_the_common_naming_conventions():
    mixamo = [f"mixamorig:LeftHand{f}{k}" for f in ("Thumb", "Index", "Middle", "Ring", "Pinky") for k in (1, 2, 3, 4)]
    conv, chains, wrist = landmarks.finger_chains(mixamo + ["mixamorig:LeftHand"], "left")
    assert conv == "bvh_long" and wrist == "mixamorig:LeftHand" and set(chains) == set(FINGERS)
    assert chains["little"] == tuple(f"mixamorig:LeftHandPinky{k}" for k in (1, 2, 3, 4))
    assert landmarks.finger_chains(mixamo, "right") == ("", {}, None)
    cap = read_capture(LEAP, Config().ingest)
    conv, chains, wrist = landmarks.finger_chains(cap.point_names, "right")
    assert conv == "leap" and wrist == "rHand"
    assert chains["middle"] == ("rMid1", "rMid2", "rMid3", "rMid3_End")
    # A chain needs its base and one more point: a CMU skeleton's single finger joint is none.
    assert landmarks.finger_chains(["LeftHand", "LeftHandIndex1", "LThumb"], "left")[1] == {}


def test_a_leap_motion_capture_is_read_as_a_hand_without_its_arm():
    cap = read_capture(LEAP, Config().ingest)
    assert any("holds 191" in w for w in cap.warnings)  # one row more than the header says
    assert any("T-pose" in w for w in cap.warnings)  # the rest-pose first row
    assert any("jump by more than 180 degrees" in w for w in cap.warnings)  # an Euler wrap, said
    lm = landmarks.resolve(cap, "auto", {}, require=True)
    assert lm.preset == "hand_only" and lm.sides == () and lm.hand_only == ("right",)
    assert lm.points == {"right_wrist": ("rHand",), "right_hand": ("rMid1",)}


@pytest.fixture(scope="module")
def leap_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("leap")
    out = tmp / "out"
    proc = dsmc("run", str(LEAP), "--out", str(out), "--models", str(tmp / "models"), *SMALL)
    return proc, out


def test_a_hand_only_capture_drives_the_hand_frame_and_fingers(leap_run):
    proc, out = leap_run
    assert proc.returncode == 0, proc.stderr
    m = json.loads((out / "leap_clenching" / "metrics.json").read_text())
    assert m["status"] == "ok"
    channels = m["retarget"]["channels"]
    assert channels["hand_only"] == ["right"] and "left" not in channels
    right = channels["right"]
    assert right["hand_path"]["found"] is False and right["hand_path"]["method"] == "held"
    assert right["hand_orientation"]["found"] and right["swivel"]["found"] is False
    assert right["fingers"]["found"] and right["fingers"]["source"] == "joints" and len(right["fingers"]["joints"]) == 20
    for method in ("dsmc", "jacobian"):
        r = m["results"][method]["right"]
        # The clench's fingers are followed (the passive fingers would stay at neutral, far off) ...
        assert r["finger_deg_median"] is not None and r["finger_deg_median"] < 10.0, (method, r["finger_deg_median"])
        # ... the hand frame turns with the captured hand, and the arm holds its reaching point.
        assert r["hand_orientation_deg_median"] < 5.0, (method, r["hand_orientation_deg_median"])
        assert r["rmse_lag_rel"] < 0.01, (method, r["rmse_lag_rel"])
    rows = (out / "summary.csv").read_text().splitlines()
    assert "dsmc_right_finger_deg_median" in rows[0].split(",")


def test_passive_fingers_do_not_follow(tmp_path):
    """With ``track.follow`` without fingers, the fingers stay passive springs: their error is far larger."""
    out = tmp_path / "out"
    proc = dsmc("run", str(LEAP), "--out", str(out), "--models", str(tmp_path / "models"), *SMALL,
                "--set", "run.methods=[jacobian]", "--set", "track.follow=[hand_orientation]")
    assert proc.returncode == 0, proc.stderr
    m = json.loads((out / "leap_clenching" / "metrics.json").read_text())
    assert m["results"]["jacobian"]["right"]["finger_deg_median"] > 15.0


@pytest.mark.parametrize("rel", ["c3d/arm_hand/ART-Human_hands_real_no6dof.c3d", "bvh/hands/leap_fingers_ok.bvh",
                                 "tsv/dfki_glove_pillow_qualisys.tsv", "trc/dfki_glove_pillow.trc"])
def test_the_shared_finger_captures_are_followed_within_10_degrees(tmp_path_factory, rel):
    """Issue 16's target, with the default map (20k samples, learned once for all): the DSMC's fingers
    within 10 degrees, its hands within 1% of the arm where the capture has arms."""
    path = shared_file(rel)
    out = tmp_path_factory.mktemp("out")
    models = tmp_path_factory.getbasetemp() / "fingers-default-map"
    glove = ["--config", str(GLOVE_CONFIG)] if "glove" in rel else []
    proc = dsmc("run", str(path), "--out", str(out), "--models", str(models), "--set", "video.enabled=false",
                "--no-progress", "--set", "run.max_duration_s=4", "--set", "run.methods=[dsmc]", *glove)
    assert proc.returncode == 0, proc.stderr
    m = json.loads((out / path.stem / "metrics.json").read_text())
    for side, r in m["results"]["dsmc"].items():
        if side == "body":
            continue
        assert r["finger_deg_median"] < 10.0, (side, r["finger_deg_median"])
        if m["retarget"][side]["hand_path"] != "held":  # a hand-only capture has no arm path to follow
            assert r["rmse_lag_rel"] < 0.01, (side, r["rmse_lag_rel"])


def test_finger_bones_invert_finger_angles():
    """The glove's finger model turns its joints as :func:`anatomy.finger_angles` reads them, on both sides."""
    rng = np.random.default_rng(3)
    for finger in FINGERS:
        a = rng.uniform(-0.3, 1.2, (40, 4))
        a[:, 1] = rng.uniform(-0.4, 0.4, 40)
        bones, dorsal = anatomy.finger_bones(a, finger)
        np.testing.assert_allclose(np.einsum("tki,tki->tk", bones, dorsal), 0.0, atol=1e-12)
        pts = np.concatenate([np.zeros((40, 1, 3)), np.cumsum(bones, axis=1)], axis=1)
        for side in ("left", "right"):
            p = pts.copy()
            if side == "right":  # the right hand's palm is its frame's -z
                p[..., 2] *= -1.0
            got, ok = anatomy.finger_angles(np.broadcast_to(np.eye(3), (40, 3, 3)), p, side, finger)
            assert ok.all()
            np.testing.assert_allclose(got, a, atol=1e-9, err_msg=f"{side} {finger}")


def test_a_glove_reads_back_each_fingers_curl_and_spread(default):
    """Markers made by the model (the character's finger proportions, a curl and a spread per finger, the
    markers above the bones) in a hand-back frame turned off the metacarpals: the turn and every angle
    come back, and a frame with an unseen marker is invalid."""
    lengths = default.finger_lengths("right")
    rng = np.random.default_rng(5)
    n, turn = 30, np.radians(12.0)
    truth = np.zeros((n, len(FINGERS), 4))
    middle, tip = np.zeros((n, len(FINGERS), 3)), np.zeros((n, len(FINGERS), 3))
    for i, finger in enumerate(FINGERS):
        kind = "thumb" if finger == "thumb" else "long"
        (a_lo, a_hi), (q_lo, q_hi) = (np.radians(r) for r in anatomy.GLOVE_RANGE_DEG[kind])
        spread = np.zeros(n) if finger == "middle" else rng.uniform(a_lo + 0.05, a_hi - 0.05, n)
        curl = rng.uniform(q_lo + 0.05, q_hi - 0.05, n)
        truth[:, i] = curl[:, None] * np.asarray(anatomy.FINGER_CURL[kind])
        truth[:, i, 1] = spread
        bones, dorsal = anatomy.finger_bones(truth[:, i], finger)
        m = anatomy.GLOVE_MARKER_BONE[kind]
        h = anatomy.GLOVE_MARKER_HEIGHT * lengths[i, m]
        seg = lengths[i][None, :, None] * bones
        middle[:, i] = seg[:, :m].sum(axis=1) + 0.5 * seg[:, m] + h * dorsal[:, m]
        tip[:, i] = seg.sum(axis=1) + h * dorsal[:, 2]
    middle[..., 2] *= -1.0  # a right hand: anatomical palmar is the frame's -z
    tip[..., 2] *= -1.0
    # The true hand frame, turned about its z; the markers' frame sees it turned back by `turn`.
    from scipy.spatial.transform import Rotation

    R = Rotation.random(n, random_state=9).as_matrix()
    Rz = Rotation.from_rotvec([0.0, 0.0, -turn]).as_matrix()
    world = lambda v: np.einsum("tij,tfj->tfi", R, v) + 0.3  # noqa: E731
    middle, tip = world(middle), world(tip)
    tip[4, 2] = np.nan
    angles, valid, got_turn = anatomy.glove_hand_angles(R @ Rz, middle, tip, "right", lengths, FINGERS)
    assert got_turn == pytest.approx(np.degrees(turn), abs=1e-4)
    assert not valid[4, 2].any() and valid[4, 1].all() and valid.sum() == n * len(FINGERS) * 4 - 4
    np.testing.assert_allclose(angles[valid], truth[valid], atol=1e-5)


def test_a_gloves_unsided_finger_markers_belong_to_the_captures_only_arm():
    cap = read_capture(GLOVE_FIXTURE, Config().ingest)
    source, names, pts, _ = landmarks.finger_points(cap, "right", ("right",))
    assert source == "glove" and set(names) == set(FINGERS)
    assert names["index"] == (None, "index_middle", None, "index_tip")
    assert np.isnan(pts[:, :, [0, 2]]).all() and np.isfinite(pts[:, :, [1, 3]]).all()
    # Names without a side word are nobody's where the capture has two arms, or another one.
    assert landmarks.finger_points(cap, "right", ("left", "right")) is None
    assert landmarks.finger_points(cap, "left", ("right",)) is None


def test_a_glove_capture_drives_the_fingers(tmp_path):
    """The glove's first second with its shipped config: the fingers are read from the glove (all four
    angles of each) and followed."""
    out = tmp_path / "out"
    proc = dsmc("run", str(GLOVE_FIXTURE), "--config", str(GLOVE_CONFIG), "--out", str(out),
                "--models", str(tmp_path / "models"), *SMALL, "--set", "run.methods=[jacobian]")
    assert proc.returncode == 0, proc.stderr
    m = json.loads((out / GLOVE_FIXTURE.stem / "metrics.json").read_text())
    fingers = m["retarget"]["channels"]["right"]["fingers"]
    assert fingers["found"] and fingers["source"] == "glove" and len(fingers["joints"]) == 20
    assert m["results"]["jacobian"]["right"]["finger_deg_median"] < 10.0


def test_inspect_lists_each_hands_fingers():
    proc = dsmc("inspect", str(GLOVE_FIXTURE), "--config", str(GLOVE_CONFIG), "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["fingers"] == {"right": {"convention": "glove", "fingers": list(FINGERS)}}
    proc = dsmc("inspect", str(LEAP))
    assert "fingers       right: thumb, index, middle, ring, little (leap)" in proc.stdout
