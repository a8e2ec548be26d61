"""Comparison metrics against oracles: brute-force DTW and Fréchet, known smoothness and power-law values."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from pipeline import metrics


def _dtw_brute(x, c, w):
    n, m = len(x), len(c)
    D = np.full((n + 1, m + 1), np.inf)
    D[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            if abs(i - j) <= w:
                D[i, j] = np.linalg.norm(x[i - 1] - c[j - 1]) + min(D[i - 1, j - 1], D[i - 1, j], D[i, j - 1])
    return D[n, m]


def _frechet_brute(x, c):
    n, m = len(x), len(c)
    F = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            d = np.linalg.norm(x[i] - c[j])
            if i == 0 and j == 0:
                F[i, j] = d
            elif i == 0:
                F[i, j] = max(d, F[i, j - 1])
            elif j == 0:
                F[i, j] = max(d, F[i - 1, j])
            else:
                F[i, j] = max(d, min(F[i - 1, j], F[i - 1, j - 1], F[i, j - 1]))
    return F[-1, -1]


@pytest.mark.parametrize("seed", range(12))
def test_dtw_and_frechet_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    n, m = (int(v) for v in rng.integers(1, 22, 2))
    x, c = rng.normal(size=(n, 3)), rng.normal(size=(m, 3))
    band = float(rng.choice([0.1, 0.3, 1.0]))
    w = max(math.ceil(band * max(n, m)), abs(n - m), 1)
    mean_err, path = metrics.dtw(x, c, band)
    total = sum(np.linalg.norm(x[i] - c[j]) for i, j in path)
    assert total == pytest.approx(_dtw_brute(x, c, w), abs=1e-9)
    assert mean_err == pytest.approx(total / len(path))
    assert tuple(path[0]) == (0, 0) and tuple(path[-1]) == (n - 1, m - 1)
    steps = np.diff(path, axis=0)
    assert np.all((steps >= 0) & (steps <= 1)) and np.all(steps.sum(axis=1) >= 1)
    assert metrics.frechet(x, c) == pytest.approx(_frechet_brute(x, c), abs=1e-12)


def test_dtw_forgives_timing_that_rmse_does_not():
    t = np.linspace(0, 2, 241)
    c = np.stack([np.sin(3 * t), np.cos(2 * t), t], axis=1)
    late = np.stack([np.sin(3 * (t - 0.1)), np.cos(2 * (t - 0.1)), t - 0.1], axis=1)
    d_same, _ = metrics.dtw(c, c)
    d_late, _ = metrics.dtw(late, c)
    sync = np.sqrt(np.mean(np.sum((late - c) ** 2, axis=1)))
    assert d_same == 0.0 and d_late < 0.25 * sync
    # A constant offset: Fréchet sees it in full (the end points are always coupled, and the identity
    # coupling costs no more); DTW may pair shifted samples, which can only lower the mean.
    off = c + np.array([0.03, 0.0, 0.04])
    assert metrics.frechet(off, c) == pytest.approx(0.05)
    assert 0.0 < metrics.dtw(off, c)[0] <= 0.05 + 1e-12


def _min_jerk(t, T):
    s = np.clip(t / T, 0, 1)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def test_smoothness_prefers_a_minimum_jerk_reach():
    rate = 200.0
    t = np.arange(0, 1.0 + 1e-9, 1 / rate)
    one = np.outer(_min_jerk(t, 1.0), [0.3, 0.0, 0.0])
    # The same distance in four sub-movements: a jerkier, less smooth reach.
    sub = sum(np.outer(_min_jerk(np.clip(t - k * 0.25, 0, None), 0.25), [0.075, 0.0, 0.0]) for k in range(4))
    m1 = metrics.movement_metrics(t, one)
    m4 = metrics.movement_metrics(t, sub)
    assert -1.8 < m1["sparc"] < -1.4  # the published value for a minimum-jerk profile is about -1.6
    assert m4["sparc"] < m1["sparc"] and m4["ldj"] < m1["ldj"]
    assert m1["peak_speed_mps"] == pytest.approx(1.875 * 0.3, rel=0.02)  # 15/8 D/T


def test_two_thirds_power_law_of_an_ellipse():
    # Harmonic motion on an ellipse obeys the law exactly: v = k * curvature^(-1/3).
    t = np.arange(0, 4, 1 / 120)
    p = np.stack([0.2 * np.cos(2 * np.pi * t), 0.08 * np.sin(2 * np.pi * t), np.zeros_like(t)], axis=1)
    m = metrics.movement_metrics(t, p)
    assert m["power_law_beta"] == pytest.approx(1 / 3, abs=0.02) and m["power_law_r2"] > 0.95
    # A constant-speed ellipse breaks it (beta near 0).
    theta = np.linspace(0, 8 * np.pi, len(t))
    q = np.stack([0.2 * np.cos(theta), 0.2 * np.sin(theta), np.zeros_like(t)], axis=1)
    assert abs(metrics.movement_metrics(t, q)["power_law_beta"]) < 0.05 or math.isnan(
        metrics.movement_metrics(t, q)["power_law_beta"])


def test_arm_metrics_report_shape_smoothness_and_effort():
    t = np.arange(0, 2, 1 / 120)
    c = np.stack([0.3 + 0.1 * np.cos(np.pi * t), 0.1 * np.sin(np.pi * t), 1.2 + 0 * t], axis=1)
    ts = np.arange(0, 2.01, 1 / 200)
    x = np.stack([0.3 + 0.1 * np.cos(np.pi * ts), 0.1 * np.sin(np.pi * ts), 1.2 + 0.005 + 0 * ts], axis=1)
    targets = [{"time": 1.0, "min_distance_m": 0.005, "closest_time_s": 1.02},
               {"time": 2.0, "min_distance_m": 0.02, "closest_time_s": 1.95}]
    tau = np.tile([10.0, -20.0], (len(ts), 1))
    m = metrics.arm_metrics(ts, x, [(t, c)], targets, 0.64, tau=tau, torque_limits=[80.0, 20.0])
    assert m["rmse_m"] == pytest.approx(0.005, abs=1e-4) and m["frechet_m"] == pytest.approx(0.005, abs=1e-4)
    assert m["targets_reached"] == 1 and m["targets_within_1pct"] == 1
    assert m["via_timing_error_max_s"] == pytest.approx(0.05)
    assert m["speed_corr"] > 0.99 and m["peak_speed_ratio"] == pytest.approx(1.0, abs=0.02)
    assert m["torque_rms_nm"] == pytest.approx(math.sqrt((100 + 400) / 2))
    assert m["torque_saturation_frac"] == pytest.approx(0.5)


# ------------------------------------------------------------------------------ the upper body's posture


def _arm(T=5, seed=0, **over):
    """Synthetic channels of one arm on a 100 Hz clock: points in a plausible layout, frames orthonormal."""
    from scipy.spatial.transform import Rotation

    from pipeline.canonical import ArmChannels

    rng = np.random.default_rng(seed)
    lm = np.array([[0.0, -0.2, 1.4], [0.05, -0.25, 1.12], [0.25, -0.25, 1.0], [0.33, -0.25, 0.98]])
    lm = lm + 0.01 * rng.normal(size=(T, 4, 3))
    kw = dict(side="right", time=np.arange(T) / 100.0, landmarks=lm, landmarks_valid=np.ones((T, 4), bool),
              swivel=rng.uniform(-3, 3, T), swivel_valid=np.ones(T, bool),
              hand_rotation=Rotation.random(T, random_state=seed).as_matrix(), hand_rotation_valid=np.ones(T, bool),
              radial_cue="pair")
    kw.update(over)
    return ArmChannels(**kw)


def _body(T=5, seed=0, **over):
    from scipy.spatial.transform import Rotation

    from pipeline.canonical import BodyChannels

    kw = dict(time=np.arange(T) / 100.0, torso=Rotation.random(T, random_state=seed).as_matrix(),
              torso_valid=np.ones(T, bool), head=Rotation.random(T, random_state=seed + 1).as_matrix(),
              head_valid=np.ones(T, bool), sources={"torso": "points", "head": "points"})
    kw.update(over)
    return BodyChannels(**kw)


def test_posture_metrics_known_errors():
    import dataclasses

    from scipy.spatial.transform import Rotation

    cap = _arm()
    same = metrics.arm_posture_metrics(cap, cap)
    # geodesic_deg's arccos of the trace resolves about 1e-6 degrees near 0
    assert same == {"swivel_deg_median": 0.0, "swivel_deg_rms": 0.0,
                    "hand_orientation_deg_median": pytest.approx(0.0, abs=1e-5),
                    "hand_orientation_deg_rms": pytest.approx(0.0, abs=1e-5),
                    "landmark_error_mm": {"shoulder": 0.0, "elbow": 0.0, "wrist": 0.0, "hand": 0.0},
                    # no own landmarks (as on the character's side): nothing at the capture's size
                    "landmark_error_capture_mm": {"shoulder": None, "elbow": None, "wrist": None, "hand": None}}
    # swivel off by 2, 2, 2, 4, 4 degrees (wrapped across +-180 for one frame); the hand turned 3, 3, 3, 6, 6
    off = np.radians([2.0, 2.0, 2.0, 4.0, 4.0])
    sw = cap.swivel.copy()
    sw[0] = np.pi - 0.01
    cap = dataclasses.replace(cap, swivel=sw)
    sim_sw = sw + off
    sim_sw[0] = -np.pi + (off[0] - 0.01)  # the same angle, wrapped
    turns = Rotation.from_rotvec(np.radians([3.0, 3.0, 3.0, 6.0, 6.0])[:, None] * np.array([0.6, 0.0, 0.8])).as_matrix()
    lm = cap.landmarks.copy()
    lm[:, 3] += np.array([0.0, 0.003, 0.004])  # the hand 5 mm off
    lm[:, 1] += np.array([[0.01, 0, 0], [0.01, 0, 0], [0.03, 0, 0], [0.03, 0, 0], [0.03, 0, 0]])  # elbow 10/30 mm
    sim = dataclasses.replace(cap, swivel=sim_sw, hand_rotation=cap.hand_rotation @ turns, landmarks=lm)
    m = metrics.arm_posture_metrics(cap, sim)
    assert m["swivel_deg_median"] == pytest.approx(2.0) and m["swivel_deg_rms"] == pytest.approx(math.sqrt(44 / 5))
    assert m["hand_orientation_deg_median"] == pytest.approx(3.0)
    assert m["hand_orientation_deg_rms"] == pytest.approx(math.sqrt((3 * 9 + 2 * 36) / 5))
    assert m["landmark_error_mm"]["hand"] == pytest.approx(5.0)
    assert m["landmark_error_mm"]["elbow"] == pytest.approx(30.0)
    assert m["landmark_error_mm"]["shoulder"] == 0.0
    body = metrics.body_metrics({"right": cap}, {"right": sim}, None, None, None)
    per_frame = (np.array([10.0, 10.0, 30.0, 30.0, 30.0]) + 5.0) / 4
    assert body["mpjpe_mm"] == pytest.approx(per_frame.mean())


def test_posture_metrics_null_where_the_capture_lacks_a_channel():
    import dataclasses

    T = 5
    cap = _arm(T)
    none = metrics.arm_posture_metrics(None, cap)
    assert none["swivel_deg_median"] is None and none["landmark_error_mm"]["elbow"] is None
    blind = dataclasses.replace(cap, swivel_valid=np.zeros(T, bool), hand_rotation_valid=np.zeros(T, bool),
                                radial_cue=None, landmarks_valid=np.zeros((T, 4), bool) | [True, False, False, False])
    m = metrics.arm_posture_metrics(blind, cap)
    assert m["swivel_deg_median"] is None and m["swivel_deg_rms"] is None
    assert m["hand_orientation_deg_median"] is None and m["hand_orientation_deg_rms"] is None
    assert m["landmark_error_mm"] == {"shoulder": 0.0, "elbow": None, "wrist": None, "hand": None}
    # a frame where only some landmarks are valid counts its valid ones; one with none does not count
    lm = cap.landmarks.copy()
    lm[:, 0] += [0.004, 0.0, 0.0]
    lm[:, 2] += [0.0, 0.0, 0.008]
    valid = np.ones((T, 4), bool)
    valid[0] = False
    valid[1, 2] = False
    part = dataclasses.replace(cap, landmarks_valid=valid)
    body = metrics.body_metrics({"right": part}, {"right": dataclasses.replace(cap, landmarks=lm)}, None, None,
                                np.zeros(0))
    assert body["mpjpe_mm"] == pytest.approx((4.0 / 3 + 3 * 12.0 / 4) / 4)
    assert body["torso_deg_median"] is None and body["head_deg_median"] is None
    assert body["penetration_frames_frac"] is None and body["penetration_max_mm"] is None
    assert metrics.body_metrics({}, {}, None, None, None)["mpjpe_mm"] is None
    # two arms on clocks of their own pool per frame time: frames 0.02 to 0.04 hold both arms' landmarks
    left = _arm(4, seed=1, side="left", time=np.arange(2, 6) / 100.0)
    off = dataclasses.replace(left, landmarks=left.landmarks + [0.0, 0.006, 0.0])
    exact = dataclasses.replace(cap, landmarks_valid=np.ones((T, 4), bool))
    body = metrics.body_metrics({"right": exact, "left": left}, {"right": exact, "left": off}, None, None, None)
    assert body["mpjpe_mm"] == pytest.approx(np.mean([0.0, 0.0, 3.0, 3.0, 3.0, 6.0]))


def test_body_metrics_torso_head_and_penetration():
    import dataclasses

    from scipy.spatial.transform import Rotation

    T = 5
    cap = _body(T)
    tilt = Rotation.from_rotvec([[0.0, math.radians(4.0), 0.0]] * T).as_matrix()
    sim = dataclasses.replace(cap, torso=cap.torso @ tilt, head=np.einsum("ij,fjk->fik", tilt[0], cap.head))
    head_valid = np.array([True, False, False, False, False])
    cap = dataclasses.replace(cap, head_valid=head_valid)
    m = metrics.body_metrics({}, {}, cap, sim, np.array([0.0, 0.001, 0.0051, 0.0049, 0.02, 0.0]))
    assert m["torso_deg_median"] == pytest.approx(4.0) and m["head_deg_median"] == pytest.approx(4.0)
    assert m["penetration_frames_frac"] == pytest.approx(2 / 6) and m["penetration_max_mm"] == pytest.approx(20.0)
    none = dataclasses.replace(cap, torso_valid=np.zeros(T, bool), head_valid=np.zeros(T, bool))
    m = metrics.body_metrics({}, {}, none, sim, np.zeros(3))
    assert m["torso_deg_median"] is None and m["head_deg_median"] is None
    assert m["penetration_frames_frac"] == 0.0 and m["penetration_max_mm"] == 0.0


def test_posture_metrics_take_the_capture_frames_inside_the_simulated_span():
    cap = _arm(10)
    inside = metrics.in_span(cap, 0.025, 0.065)
    assert np.allclose(inside.time, [0.03, 0.04, 0.05, 0.06]) and inside.landmarks.shape == (4, 4, 3)
    np.testing.assert_array_equal(inside.hand_rotation, cap.hand_rotation[3:7])
    body = metrics.in_span(_body(10), 0.025, 0.065)
    assert body.torso.shape == (4, 3, 3) and body.sources == {"torso": "points", "head": "points"}
    with pytest.raises(ValueError, match="capture's clock"):
        metrics.arm_posture_metrics(cap, inside)


def test_landmark_errors_at_the_captures_own_size():
    """A capture 1.25x smaller than the character (scale = 1.25): its own landmarks are the character's
    relative to the shoulder divided by 1.25, so a 10 mm elbow error on the character reads 8 mm at the
    capture's size; the shoulder is the origin of both. Without own landmarks (the character's side) the
    capture-size errors are None."""
    sim = _arm(T=6)
    rel = (sim.landmarks - sim.landmarks[:, :1]) / 1.25
    cap = _arm(T=6, landmarks=sim.landmarks.copy(), own_landmarks=rel.copy(), scale=1.25)
    m = metrics.arm_posture_metrics(cap, sim)
    assert m["landmark_error_capture_mm"] == pytest.approx({k: 0.0 for k in ("shoulder", "elbow", "wrist", "hand")},
                                                            abs=1e-9)
    moved = sim.landmarks.copy()
    moved[:, 1] += [0.0, 0.0, 0.010]
    m = metrics.arm_posture_metrics(cap, dataclasses.replace(sim, landmarks=moved))
    assert m["landmark_error_mm"]["elbow"] == pytest.approx(10.0) and m["landmark_error_capture_mm"]["elbow"] == pytest.approx(8.0)
    assert m["landmark_error_capture_mm"]["wrist"] == pytest.approx(0.0, abs=1e-9)
    body = metrics.body_metrics({"right": cap}, {"right": dataclasses.replace(sim, landmarks=moved)}, None, None, None)
    assert body["mpjpe_mm"] == pytest.approx(2.5) and body["mpjpe_capture_mm"] == pytest.approx(2.0)
    plain = metrics.arm_posture_metrics(_arm(T=6), sim)
    assert plain["landmark_error_capture_mm"] == {k: None for k in ("shoulder", "elbow", "wrist", "hand")}
    assert metrics.body_metrics({"right": _arm(T=6)}, {"right": sim}, None, None, None)["mpjpe_capture_mm"] is None
