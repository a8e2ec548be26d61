"""Stage 5: tracking via-point targets on the real DART character, and the path metrics."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline import metrics
from pipeline.config import Config
from pipeline.sim.character import Character
from pipeline.sim.control import make_provider
from pipeline.track import Plan, track


def _circle(ch: Character, side: str, duration: float = 2.0, rate: float = 100.0, radius: float = 0.08):
    """A slow circle (0.5 Hz, ~0.25 m/s) in front of the shoulder: ``(times (N,), points (N, 3))``."""
    t = np.arange(int(duration * rate) + 1) / rate
    c = ch.shoulder_point(side) + np.array([0.35, 0.0, -0.25])
    a = 2 * np.pi * 0.5 * t
    return t, c + radius * np.stack([np.zeros_like(a), np.cos(a), np.sin(a)], axis=1)


def _jacobian_cfg() -> tuple[Config, object]:
    cfg = Config()
    return cfg, make_provider("jacobian", jacobian=cfg.track.jacobian)


def test_tracks_a_slow_circle_with_both_arms(paper):
    cfg, provider = _jacobian_cfg()
    paths = {s: _circle(paper, s) for s in ("left", "right")}
    # Every 5th sample as a target: via points 50 ms apart.
    plans = {s: Plan(s, [(t[::5], p[::5])]) for s, (t, p) in paths.items()}
    res = track(paper, provider, plans, cfg, "jacobian")
    assert res.status == "ok" and res.error == ""
    assert res.q.shape == (len(res.times), paper.n_dofs) and res.tau.shape == res.q.shape
    assert res.body_poses.shape[1:] == (len(paper.body_names), 7)
    np.testing.assert_allclose(np.linalg.norm(res.body_poses[..., 3:], axis=-1), 1.0, atol=1e-9)
    assert abs(np.diff(res.times).mean() - 1 / cfg.run.record_hz) < 1e-9
    # The bodies are posed after the run (in numpy, from the postures at the body instants): where a body
    # instant is a recorded one too, every body is where DART puts it at the recorded posture.
    from scipy.spatial.transform import Rotation

    ch = paper.clone()
    common = [(i, int(j)) for i, t in enumerate(res.body_times) for j in np.flatnonzero(np.abs(res.times - t) < 1e-9)]
    assert len(common) >= 3
    for i, j in common[:4]:
        ch.set_positions(res.q[j])
        T = ch.body_transforms()
        np.testing.assert_allclose(res.body_poses[i, :, :3], T[:, :3, 3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(Rotation.from_quat(res.body_poses[i, :, 3:]).as_matrix(), T[:, :3, :3], rtol=0,
                                   atol=1e-9)
    for s, (t, p) in paths.items():
        L = paper.arms[s].length
        m = metrics.arm_metrics(res.times, res.end_points[s], [(t, p)], res.arms[s].targets, L)
        assert m["rmse_lag_rel"] < 0.02, (s, m)
        assert m["targets_reached"] >= 0.95 * m["targets"], (s, m)
        assert m["rmse_lag_m"] <= m["rmse_m"] + 1e-12 and abs(m["lag_s"]) <= metrics.LAG_MAX_S


def test_character_state_untouched_and_deterministic(paper):
    cfg, provider = _jacobian_cfg()
    q0 = paper.positions().copy()
    t, p = _circle(paper, "right", duration=0.5)
    plans = {"right": Plan("right", [(t[::5], p[::5])])}
    a = track(paper, provider, plans, cfg, "jacobian")
    b = track(paper, make_provider("jacobian", jacobian=cfg.track.jacobian), plans, cfg, "jacobian")
    np.testing.assert_array_equal(paper.positions(), q0)
    np.testing.assert_array_equal(a.q, b.q)
    # The arm without a plan holds its neutral posture.
    left = paper.arms["left"].dofs
    assert np.abs(a.q[:, left] - q0[left]).max() < 0.02


def test_gap_between_segments_is_crossed_unscored(paper):
    cfg, provider = _jacobian_cfg()
    t, p = _circle(paper, "right", duration=3.0)
    first, second = slice(0, 101), slice(200, 301)  # a 1 s gap between them
    plans = {"right": Plan("right", [(t[first][::5], p[first][::5]), (t[second][::5], p[second][::5])])}
    res = track(paper, provider, plans, cfg, "jacobian")
    segs = {r["segment"] for r in res.arms["right"].targets}
    assert segs == {0, 1}
    m = metrics.arm_metrics(res.times, res.end_points["right"], [(t[first], p[first]), (t[second], p[second])],
                            res.arms["right"].targets, paper.arms["right"].length)
    assert m["samples"] == 202 and m["rmse_lag_rel"] < 0.03


def test_diverging_simulation_marks_the_method_failed(paper):
    cfg, provider = _jacobian_cfg()
    cfg = dataclasses.replace(cfg, track=dataclasses.replace(cfg.track, max_joint_velocity=0.05))
    t, p = _circle(paper, "right", duration=1.0)
    res = track(paper, provider, {"right": Plan("right", [(t[::5], p[::5])])}, cfg, "jacobian")
    assert res.status == "failed" and "diverged" in res.error and "jacobian" in res.error
    assert len(res.times) < 100  # the recording stops where the simulation did


def test_lag_rmse_recovers_a_known_delay():
    t = np.arange(0, 4, 1 / 120)
    c = np.stack([np.sin(2 * t), np.cos(3 * t), 0.1 * t], axis=1)
    ts = np.arange(0, 4.2, 1 / 200)
    x = np.stack([np.sin(2 * (ts - 0.1)), np.cos(3 * (ts - 0.1)), 0.1 * (ts - 0.1)], axis=1)
    r0 = metrics.rmse(ts, x, t, c)
    r, lag = metrics.lag_rmse(ts, x, t, c)
    assert lag == pytest.approx(0.1, abs=1e-9) and r < 1e-4 < r0
    assert math.isnan(metrics.rmse(ts, x, t + 100.0, c))


# -- the planned loop (pipeline/sim/plan.py) -----------------------------------------------------
def _fast_circle(ch: Character, side: str, duration: float = 3.0, rate: float = 120.0):
    """A fast circle (1.5 Hz, radius 0.15 m: about 1.4 m/s, as a waving hand) beside the shoulder."""
    t = np.arange(int(duration * rate) + 1) / rate
    c = ch.shoulder_point(side) + np.array([0.3, 0.0, -0.15])
    a = 2 * np.pi * 1.5 * t
    return t, c + 0.15 * np.stack([np.zeros_like(a), np.cos(a), np.sin(a)], axis=1)


@pytest.fixture(scope="module")
def small_map(tmp_path_factory, paper):
    from pipeline.config import LearnConfig
    from pipeline.learn import load_or_learn

    model, _ = load_or_learn(paper, LearnConfig(learner="active", samples=3000, seed=1),
                             models_dir=tmp_path_factory.mktemp("models"))
    return model


def test_plan_reaches_every_sample_kinematically_inside_the_limits(paper):
    from pipeline.sim.plan import plan_arm

    tc = Config().track
    t, p = _fast_circle(paper, "right", duration=1.0)
    kin = paper.clone()
    q0 = paper.ik("right", p[0])
    path = plan_arm(kin, make_provider("jacobian"), "right", t[::6], p[::6], q0, tc.plan, tc.tracking, tc.kin_every)
    arm = paper.arms["right"]
    L = arm.length
    step = tc.kin_every * tc.plan.every * paper.dt  # track.plan.every kinematic ticks per sample
    assert tc.plan.every == 2 and step == pytest.approx(0.02)
    assert np.allclose(np.diff(path.times)[:-1], step) and 0 < np.diff(path.times)[-1] <= step + 1e-12
    assert path.times[0] == t[0] and path.times[-1] == t[::6][-1]
    assert path.q.shape == (len(path.times), arm.n)
    assert np.all(path.q >= arm.lower - 1e-12) and np.all(path.q <= arm.upper + 1e-12)
    # Within a few mm of the straight lines between the targets, after the 12 Hz smoothing too.
    assert np.median(path.error_m) < 0.005 * L and path.error_m.max() < 0.02 * L
    # ... and between the samples too, where the body follows the path's cubic spline.
    tt = np.arange(path.times[0], path.times[-1], 0.002)
    qq, _, _ = path.sample(tt)
    ref = np.stack([np.interp(tt, t[::6], p[::6][:, j]) for j in range(3)], axis=1)
    between = np.linalg.norm(np.array([kin.fk("right", x) for x in qq]) - ref, axis=1)
    assert np.median(between) < 0.005 * L and between.max() < 0.02 * L
    q, qd, qdd = path.sample(np.array([path.times[0] - 1.0, path.times[-1] + 1.0]))
    np.testing.assert_allclose(q, path.q[[0, -1]]) and np.testing.assert_array_equal(qd, 0.0)


@pytest.mark.parametrize("method", ["dsmc", "jacobian"])
def test_warm_start_secant_and_rescaling_save_steps_not_accuracy(paper, small_map, method, monkeypatch):
    """The planner's warm start (``track.plan.warm_start``), its secant correction from the last steps' sensed
    motions and its sensed rescaling of each step take fewer provider steps for the same path: without the
    warm start and the secant more, and every sample still within the tolerance where it was reachable."""
    import pipeline.sim.plan as plan_mod

    tc = Config().track
    t, p = _fast_circle(paper, "right", duration=1.0)
    q0 = paper.ik("right", p[0])
    L = paper.arms["right"].length
    paths = {}
    for name, warm, secant in (("cold", 0.0, False), ("warm", tc.plan.warm_start, False),
                               ("secant", tc.plan.warm_start, True)):
        monkeypatch.setattr(plan_mod, "SECANT_STEPS", 4 if secant else 0)
        plan = dataclasses.replace(tc.plan, warm_start=warm, cutoff_hz=0.0)
        paths[name] = plan_mod.plan_arm(paper.clone(), make_provider(method, model=small_map), "right", t[::6],
                                        p[::6], q0, plan, tc.tracking, tc.kin_every)
    steps = {k: v.iterations for k, v in paths.items()}
    assert tc.plan.warm_start == 0.8 and steps["warm"] < 0.95 * steps["cold"], steps
    assert steps["secant"] < 0.8 * steps["warm"], steps
    for path in paths.values():
        assert np.median(path.error_m) <= tc.plan.tol_rel * L + 1e-12 and path.error_m.max() < 0.01 * L


def test_inverse_dynamics_is_the_mass_matrix_and_coriolis_terms(default):
    """``fast.inverse_dynamics(acc)`` (one recursive Newton-Euler pass) is ``M acc + c + g`` at a moving state."""
    ch = default.clone()
    rng = np.random.default_rng(5)
    ch.set_positions(ch.positions() + rng.normal(0.0, 0.2, ch.n_dofs) * (ch.speed_watched > 0))
    ch.set_velocities(rng.normal(0.0, 1.0, ch.n_dofs))
    acc = rng.normal(0.0, 3.0, ch.n_dofs)
    want = ch.mass_matrix() @ acc + ch.coriolis_gravity()
    np.testing.assert_allclose(ch.fast.inverse_dynamics(acc), want, rtol=0, atol=1e-9 * np.abs(want).max())


@pytest.mark.parametrize("method", ["dsmc", "jacobian"])
def test_planned_loop_tracks_a_fast_circle_the_sensory_loop_lags_behind(paper, small_map, method):
    cfg = Config()
    tc = cfg.track
    t, p = _fast_circle(paper, "right")
    plans = {"right": Plan("right", [(t[::4], p[::4])])}
    L = paper.arms["right"].length
    out = {}
    for loop in ("planned", "sensory"):
        c = dataclasses.replace(cfg, track=dataclasses.replace(tc, loop=loop))
        res = track(paper, make_provider(method, model=small_map), plans, c, method)
        assert res.status == "ok" and res.loop == loop
        out[loop] = metrics.arm_metrics(res.times, res.end_points["right"], [(t, p)], res.arms["right"].targets, L)
    planned, sensory = out["planned"], out["sensory"]
    assert planned["rmse_lag_rel"] < 0.02 and planned["targets_reached"] >= 0.95 * planned["targets"], planned
    assert abs(planned["lag_s"]) <= 0.02  # the body keeps the captured timing: no delay to compensate
    assert planned["rmse_m"] < 0.5 * sensory["rmse_m"], (planned, sensory)


def test_the_dsmc_tracks_the_bundled_traffic_wave(tmp_path):
    """Issue 5's target, with the default config (its 20k active map, learned here): the DSMC's right hand
    on CMU 13_26 (up to 5 m/s) within 2% of the arm length, lag-compensated RMSE, and 95% of the targets."""
    from dsmc_testutil import SAMPLES

    from pipeline.config import load_config
    from pipeline.learn import load_or_learn
    from pipeline.run import prepare
    from pipeline.sim.control import make_provider as provider_for

    cfg = load_config(None)
    ch = Character.load(cfg.character.name, dt=cfg.track.dt, height_m=cfg.character.height_m)
    model, _ = load_or_learn(ch, cfg.learn, models_dir=tmp_path)
    prep = prepare(SAMPLES / "cmu_13_26_direct_traffic_wave.bvh", cfg, ch)
    provider = provider_for("dsmc", dsmc=cfg.track.dsmc, model=model, model_side=cfg.learn.side)
    res = track(ch, provider, prep.plans, cfg, "dsmc")
    assert res.status == "ok" and res.loop == "planned"
    m = metrics.arm_metrics(res.times, res.end_points["right"], prep.captured["right"], res.arms["right"].targets,
                            ch.arms["right"].length)
    assert m["rmse_lag_rel"] <= 0.02 and m["targets_reached"] >= 0.95 * m["targets"], m


# -- the trunk and self-collision (the default character: a waist, a neck, arms colliding with the body) --


def _body_channels(duration: float, torso_deg: float = 20.0, head_deg: float = 15.0):
    """A synthetic capture's trunk: the torso turned ``torso_deg`` about z (to the left), the head pitched
    ``head_deg`` (flexed forward), held for ``duration`` s at 100 Hz."""
    from pipeline.canonical import BodyChannels

    t = np.arange(int(duration * 100) + 1) / 100.0
    n = len(t)
    torso = np.broadcast_to(Rotation.from_euler("z", torso_deg, degrees=True).as_matrix(), (n, 3, 3)).copy()
    head = np.broadcast_to(Rotation.from_euler("y", head_deg, degrees=True).as_matrix(), (n, 3, 3)).copy()
    ones = np.ones(n, dtype=bool)
    return BodyChannels(time=t, torso=torso, torso_valid=ones, head=head, head_valid=ones,
                        sources={"torso": "joints", "head": "joints"}), torso[0], head[0]


def _relative(res, f: int, parent: str, child: str) -> np.ndarray:
    R = {b: Rotation.from_quat(res.body_poses[f, res.bodies.index(b), 3:]).as_matrix() for b in (parent, child)}
    return R[parent].T @ R[child]


@pytest.mark.parametrize("loop", ["planned", "sensory"])
def test_torso_and_head_follow_their_targets_the_hands_theirs(default, loop):
    """Torso turned 20 deg, head pitched 15 deg: the simulated torso (in the pelvis) and head (in the torso)
    settle within 2 deg of them, while both hands track their circles in the torso-fixed frame."""
    from pipeline.anatomy import geodesic_deg

    cfg, provider = _jacobian_cfg()
    cfg = dataclasses.replace(cfg, track=dataclasses.replace(cfg.track, loop=loop))
    paths = {s: _circle(default, s) for s in ("left", "right")}
    plans = {s: Plan(s, [(t[::5], p[::5])]) for s, (t, p) in paths.items()}
    body, torso, head = _body_channels(2.5)
    res = track(default, provider, plans, cfg, "jacobian", body=body)
    assert res.status == "ok", res.error
    settled = res.body_times >= 0.5
    assert settled.sum() > 10
    for f in np.flatnonzero(settled):
        assert geodesic_deg(_relative(res, f, "pelvis", "torso"), torso) < 2.0
        assert geodesic_deg(_relative(res, f, "torso", "head"), head) < 2.0
    for s, (t, p) in paths.items():
        m = metrics.arm_metrics(res.times, res.end_points[s], [(t, p)], res.arms[s].targets, default.arms[s].length)
        assert m["rmse_lag_rel"] < 0.02 and m["targets_reached"] >= 0.95 * m["targets"], (loop, s, m)
    # The hands' end points are recorded in the torso-fixed frame (the circles' frame), so the torso's turn
    # is not in them; nothing went into the body.
    assert res.penetration_m.shape == res.times.shape and len(res.penetration_pair) == len(res.times)
    assert np.nanmax(res.penetration_m) < 0.005


def test_without_body_channels_the_trunk_holds_neutral(default):
    cfg, provider = _jacobian_cfg()
    t, p = _circle(default, "right", duration=1.0)
    res = track(default, provider, {"right": Plan("right", [(t[::5], p[::5])])}, cfg, "jacobian")
    assert res.status == "ok"
    assert np.degrees(np.abs(res.q[:, default.body_dofs]).max()) < 1.0


def test_a_path_through_the_body_stops_at_its_surface(default):
    """With the default's ``self_collision: arms``, the right hand's path runs from in front of the chest
    straight back into it: the hand stops at the torso's surface (DART's contact holds it; frictionless, it
    slides round to the torso's side), the targets inside are not reached, and the contact is recorded with
    its pair."""
    assert default.spec.self_collision == "arms"
    cfg, provider = _jacobian_cfg()
    sh = default.shoulder_point("right")
    t = np.arange(201) / 100.0
    a = np.clip(t / 1.5, 0.0, 1.0)[:, None]
    start, end = np.array([0.40, -0.05, sh[2] - 0.25]), np.array([0.0, -0.05, sh[2] - 0.25])
    p = (1 - a) * start + a * end
    res = track(default, provider, {"right": Plan("right", [(t[::5], p[::5])])}, cfg, "jacobian")
    assert res.status == "ok", res.error
    # The torso's collision shape: two upright capsules of radius r at y = +-off (builder.trunk_collider).
    box = next(s for s in default.shapes if s.body == "torso" and s.kind == "box")
    r = 0.5 * box.size[0]
    off = 0.5 * box.size[1] - r
    e = res.end_points["right"]
    axis = np.stack([np.zeros(len(e)), np.clip(e[:, 1], -off, off)], axis=1)
    assert np.linalg.norm(e[:, :2] - axis, axis=1).min() > r - 0.005
    assert not res.arms["right"].targets[-1]["reached"]
    touching = {x for x in res.penetration_pair if x}
    assert "torso|right_hand" in touching, touching
    assert np.nanmax(res.penetration_m) > 0.0


def test_track_npz_carries_the_penetration_and_reads_records_without_it(tmp_path):
    """MethodTrack.penetration_m / penetration_pair go through track.npz; a record written without them (as
    before they were recorded) still loads, with None and ()."""
    import dataclasses as dc

    from pipeline.canonical import CaptureFigure, MethodTrack, TrackRecord

    S, sides = 6, ("left", "right")
    t = np.arange(S) / 100.0
    poses = np.tile(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]), (S, 1, 1))
    pen = np.array([0.0, 0.002, 0.011, 0.0, np.nan, 0.0])
    pairs = ("", "torso|right_hand", "torso|right_forearm", "", "", "")
    m = MethodTrack("ok", "", ("torso",), ("a",), t, np.zeros((S, 1)), np.zeros((S, 1)),
                    {s: np.zeros((S, 3)) for s in sides}, t.copy(), poses, penetration_m=pen, penetration_pair=pairs)
    segs = {s: [(t.copy(), np.zeros((S, 3)))] for s in sides}
    fig = CaptureFigure(t[:1], np.zeros((1, 0, 3)), np.zeros((1, 0, 3)), (), (), (), 100.0)
    rec = TrackRecord("c", "default", {"dsmc": m, "jacobian": dc.replace(m, penetration_m=None, penetration_pair=())},
                      segs, segs, fig, {s: 0.6 for s in sides}, {s: [0.0, 0.0, 1.4] for s in sides},
                      {s: [0] for s in sides}, {s: [10.0] for s in sides})
    rec.save(tmp_path / "track.npz")
    back = TrackRecord.load(tmp_path)
    np.testing.assert_array_equal(back.methods["dsmc"].penetration_m, pen.astype(np.float32))  # stored as float32
    assert back.methods["dsmc"].penetration_pair == pairs
    assert back.methods["jacobian"].penetration_m is None and back.methods["jacobian"].penetration_pair == ()
    with pytest.raises(ValueError, match="penetration_pair"):
        dc.replace(rec, methods={"dsmc": dc.replace(m, penetration_pair=pairs[:2])}).save(tmp_path / "bad.npz")


def test_track_npz_keeps_times_exactly_and_values_to_their_steps(tmp_path):
    """What track.npz stores: times exactly; joint states, poses and points as whole multiples of their
    steps (within half a step, and exactly those multiples back), as plain uint8 arrays np.load reads;
    an array with a gap's NaN as float32 and one beyond float32's range (a diverged simulation's torques)
    as float64; quaternions kept on one hemisphere. The record loads back as float64."""
    import zipfile

    from pipeline.canonical import CaptureFigure, MethodTrack, TrackRecord, load_npz_safe
    from pipeline.canonical.tracking import ANGLE_STEP, LENGTH_STEP, QUATERNION_STEP

    rng = np.random.default_rng(3)
    S, sides = 40, ("left", "right")
    t = 1000.0 + np.arange(S) / 200.0 + 1e-9  # float32 would put these on a 61 µs grid
    quat = rng.normal(size=(S, 2, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    poses = np.concatenate([rng.normal(size=(S, 2, 3)), quat], axis=-1)
    q, tau = np.cumsum(rng.normal(size=(S, 3)), axis=0), rng.normal(size=(S, 3))
    tau[5, 1] = 1e39
    m = MethodTrack("failed", "diverged", ("torso", "hand"), ("a", "b", "c"), t, q, tau,
                    {s: rng.normal(size=(S, 3)) for s in sides}, t[::4].copy(), poses[::4])
    segs = {s: [(t.copy(), rng.normal(size=(S, 3)))] for s in sides}
    points = rng.normal(size=(S, 2, 3))
    points[7, 1] = np.nan
    fig = CaptureFigure(t, points, rng.normal(size=(S, 1, 3)), ("p", "r"), ("l",), (), 200.0)
    rec = TrackRecord("c", "default", {"dsmc": m}, segs, segs, fig, {s: 0.6 for s in sides},
                      {s: [0.0, 0.0, 1.4] for s in sides}, {s: [0] for s in sides}, {s: [10.0] for s in sides})
    path = rec.save(tmp_path / "track.npz")
    with zipfile.ZipFile(path) as zf:
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_DEFLATED}
    stored = load_npz_safe(path)
    with np.load(path, allow_pickle=False) as z:  # plain arrays, as numpy reads them
        assert all(np.array_equal(z[k], stored[k], equal_nan=z[k].dtype.kind == "f") for k in z.files)
    dtypes = {k: a.dtype for k, a in stored.items() if k != "meta"}
    times = {"dsmc/times", "dsmc/body_times", "capture/time", "captured/left/0/times", "captured/right/0/times",
             "targets/left/0/times", "targets/right/0/times"}
    assert {k for k, d in dtypes.items() if d == np.float64} == times | {"dsmc/tau"}
    assert {k for k, d in dtypes.items() if d == np.float32} == {"capture/points"}
    assert {k for k, d in dtypes.items() if d == np.uint8} == set(dtypes) - times - {"dsmc/tau", "capture/points"}
    back = TrackRecord.load(tmp_path)
    b = back.methods["dsmc"]
    assert b.times.dtype == b.q.dtype == np.float64 and np.array_equal(b.times, t) and np.array_equal(b.tau, tau)
    np.testing.assert_array_equal(b.q, np.rint(q / ANGLE_STEP) * ANGLE_STEP)
    assert np.abs(b.q - q).max() <= ANGLE_STEP / 2
    np.testing.assert_allclose(b.body_poses[..., :3], poses[::4, :, :3], rtol=0, atol=LENGTH_STEP / 2)
    qb, qa = b.body_poses[..., 3:], poses[::4, :, 3:]
    assert (np.sum(qb[1:] * qb[:-1], axis=-1) >= 0).all()  # one hemisphere from sample to sample
    sign = np.sign(np.sum(qb * qa, axis=-1))[..., None]
    assert np.abs(qb - sign * qa).max() <= QUATERNION_STEP / 2
    np.testing.assert_array_equal(back.figure.points, points.astype(np.float32))
    np.testing.assert_allclose(back.figure.landmarks, fig.landmarks, rtol=0, atol=LENGTH_STEP / 2)


def test_track_npz_of_schema_2_reads_as_it_was_written(tmp_path):
    """A track.npz of the release before (schema 2: float32 members, nothing packed) still loads, its values
    as they were stored."""
    import json

    from pipeline.canonical import CaptureFigure, MethodTrack, TrackRecord, load_npz_safe
    from pipeline.canonical.files import save_npz_atomic, unpack_steps

    rng = np.random.default_rng(4)
    S = 12
    t = np.arange(S) / 200.0
    poses = np.tile(np.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0]), (S, 1, 1))
    m = MethodTrack("ok", "", ("torso",), ("a", "b"), t, rng.normal(size=(S, 2)), rng.normal(size=(S, 2)),
                    {"right": rng.normal(size=(S, 3))}, t.copy(), poses)
    segs = {"right": [(t.copy(), rng.normal(size=(S, 3)))]}
    fig = CaptureFigure(t, rng.normal(size=(S, 1, 3)), rng.normal(size=(S, 1, 3)), ("p",), ("l",), (), 200.0)
    rec = TrackRecord("c", "default", {"dsmc": m}, segs, segs, fig, {"right": 0.6}, {"right": [0.0, 0.0, 1.4]},
                      {"right": [0]}, {"right": [10.0]})
    rec.save(tmp_path / "track.npz")
    arrays = dict(load_npz_safe(tmp_path / "track.npz"))
    meta = json.loads(bytes(arrays["meta"]).decode())
    old = {k: (unpack_steps(a, **meta["packed"][k]) + rng.normal(size=meta["packed"][k]["shape"]) * 1e-3
               ).astype(np.float32) if k in meta["packed"] else a for k, a in arrays.items()}
    del meta["packed"]
    meta["schema_version"] = 2
    old["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    save_npz_atomic(tmp_path / "v2" / "track.npz", old)
    back = TrackRecord.load(tmp_path / "v2")
    np.testing.assert_array_equal(back.methods["dsmc"].q, old["dsmc/q"])
    np.testing.assert_array_equal(back.methods["dsmc"].body_poses, old["dsmc/body_poses"])
    np.testing.assert_array_equal(back.figure.points, old["capture/points"])


def test_saturated_torques_give_the_free_joints_their_accelerations(default):
    """On the default character's mass matrix (arms and trunk): where the waist cannot give the asked
    acceleration, its torques sit at their limits and the other joints' torques are those that give *them*
    their asked accelerations with the waist moving as its clipped torques make it (forward dynamics
    M^-1 (tau - h) on the same block); without saturation it is plain ``M acc + h``."""
    from pipeline.sim.plan import saturated_torques

    ch = default.clone()
    dofs = np.concatenate([ch.arms[s].dofs for s in ch.sides] + [ch.body_dofs])
    q = ch.positions().copy()
    q[ch.arms["right"].dofs[:4]] = [0.4, -0.3, 0.2, 1.1]
    ch.set_positions(q)
    M = ch.mass_matrix()[np.ix_(dofs, dofs)]
    h = ch.fast.coriolis_gravity()[dofs]
    tau_max = np.concatenate([ch.arms[s].torque_limits for s in ch.sides] + [j.torque_limits for j in ch.trunk.values()])
    rng = np.random.default_rng(3)
    calm = rng.normal(0.0, 0.5, len(dofs))
    np.testing.assert_allclose(saturated_torques(M, calm, h, tau_max), M @ calm + h, rtol=0, atol=1e-12)
    waist = np.isin(dofs, ch.trunk["waist"].dofs)
    fast = calm.copy()
    fast[waist] = [400.0, -300.0, 250.0]  # rad/s^2: far past what 200 N·m gives the upper body
    assert (np.abs(M @ fast + h)[waist] > tau_max[waist]).all()
    tau = saturated_torques(M, fast, h, tau_max)
    assert (np.abs(tau) <= tau_max + 1e-9).all()
    np.testing.assert_allclose(np.abs(tau[waist]), tau_max[waist])
    got = np.linalg.solve(M, tau - h)
    free = np.abs(np.abs(tau) - tau_max) > 1e-9
    assert free.sum() >= len(dofs) - 6
    np.testing.assert_allclose(got[free], fast[free], rtol=0, atol=1e-9)
    # Plain clipping would have given the arms torques for a waist that does not move so.
    plain = np.clip(M @ fast + h, -tau_max, tau_max)
    assert np.abs(np.linalg.solve(M, plain - h)[free] - fast[free]).max() > 1.0
