"""The DSMC end to end: a small learned map in the loop, the reach benchmark per map size, its plot."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from dsmc_testutil import ROOT

from pipeline.config import LearnConfig, TrackConfig
from pipeline.learn import load_or_learn
from pipeline.sim.character import Character
from pipeline.sim.control import Controller, make_provider
from pipeline.sim.dsmc import MIRROR, DSMCDirection
from pipeline.sim.tasks import reach, reach_problems


def test_small_learned_map_reaches_targets(tmp_path):
    ch = Character.load("paper6dof")
    model, info = load_or_learn(ch, LearnConfig(learner="active", samples=3000, seed=1), models_dir=tmp_path)
    track = TrackConfig()
    provider = make_provider("dsmc", dsmc=track.dsmc, model=model)
    assert isinstance(provider, DSMCDirection)
    ctl = Controller(ch, provider, track.reach, track.pid, kin_every=track.kin_every,
                     max_joint_velocity=track.max_joint_velocity)
    problems = reach_problems(ch, "right", 6, "central", seed=4)
    arm = ch.arms["right"]
    reached = 0
    for i in range(6):
        q = ch.neutral.copy()
        q[arm.dofs] = problems.q0[i]
        ctl.reset(q)
        r = reach(ctl, "right", problems.targets[i], track.reach)
        reached += r.success
        # Even a failed reach gets most of the way: the map points the hand towards the target.
        start = np.linalg.norm(problems.targets[i] - ch.fk("right", problems.q0[i]))
        assert r.error_m < 0.5 * start
    assert reached >= 4, reached
    assert provider.queries > 0


def test_left_arm_uses_the_mirrored_map():
    ch = Character.load("paper6dof")
    q = ch.arms["right"].neutral + 0.2
    # The arms are mirror images: the same angles put the hands at mirrored points.
    np.testing.assert_allclose(ch.fk("left", q), ch.fk("right", q) * MIRROR, atol=1e-9)


def test_the_provider_steers_the_left_hand_with_the_right_arms_map():
    """DSMCDirection itself, asked for the left arm, mirrors its query into the right arm's map: the left
    hand then moves along the direction asked, as well as the right hand does; without the mirror it does not."""
    from pipeline.learn import learn_map

    ch = Character.load("paper6dof")
    model, _ = learn_map(ch, LearnConfig(learner="active", samples=2000, seed=3))
    rng = np.random.default_rng(5)

    def median_angle_deg(provider: DSMCDirection, side: str) -> float:
        arm = ch.arms[side]
        angles = []
        for _ in range(300):
            q = rng.uniform(arm.lower, arm.upper)
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            u, _ = provider.direction(ch, arm, q, d)
            moved = ch.fk(side, np.clip(q + 1e-3 * u, arm.lower, arm.upper)) - ch.fk(side, q)
            angles.append(np.degrees(np.arccos(np.clip(moved @ d / np.linalg.norm(moved), -1, 1))))
        return float(np.median(angles))

    right = median_angle_deg(DSMCDirection(model, side="right"), "right")
    left = median_angle_deg(DSMCDirection(model, side="right"), "left")
    unmirrored = median_angle_deg(DSMCDirection(model, side="left"), "left")  # the wrong way round
    assert right < 30.0 and abs(left - right) < 5.0, (right, left)
    assert unmirrored > left + 20.0, (left, unmirrored)


def test_bench_reach_dsmc_json_and_plot(tmp_path):
    out, png = tmp_path / "r.json", tmp_path / "r.png"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline", "bench", "reach", "--controller", "dsmc", "--character", "paper6dof",
         "--samples", "600,1200", "--targets", "3", "--models", str(tmp_path / "models"), "--no-progress",
         "--json", str(out), "--plot", str(png)],
        capture_output=True, text=True, env=env, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    d = json.loads(out.read_text())
    assert d["controller"] == "dsmc" and [e["samples"] for e in d["results"]] == [600, 1200]
    for e in d["results"]:
        for key in ("targets", "failures", "failure_rate", "ci95", "median_time_s", "query_us_median", "learn_seconds"):
            assert key in e
        assert e["query_us_median"] > 0
    assert d["baseline"]["controller"] == "jacobian" and d["baseline"]["targets"] == 3
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_step_and_map_json(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    models = str(tmp_path / "models")
    common = ["--character", "paper6dof", "--models", models, "--no-progress", "--set", "learn.samples=400"]
    step = tmp_path / "step.json"
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline", "bench", "step", "--steps", "1000", *common, "--json", str(step)],
        capture_output=True, text=True, env=env, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    d = json.loads(step.read_text())
    assert d["kin_hz"] == 100.0 and d["learn"]["samples"] == 400
    for kind in ("bare", "jacobian", "dsmc"):
        assert d[f"{kind}_steps_per_s"] > 0
    # Control costs time: a controlled step can't be much cheaper than a bare one.
    assert d["jacobian_overhead"] > -0.5 and d["dsmc_overhead"] > -0.5
    # The ticks are timed where they run: a tracking controller's ticks cost more than holding's.
    assert d["jacobian_kinematic_share"] > 0 and d["dsmc_kinematic_share"] > 0
    assert "jacobian_run_share" in d and "dsmc_run_share" in d
    mp = tmp_path / "map.json"
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline", "bench", "map", "--samples", "500", "--queries", "50",
         "--learn-samples", "300", *common, "--json", str(mp)],
        capture_output=True, text=True, env=env, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    d = json.loads(mp.read_text())
    assert d["query"]["samples"] == 500 and d["query"]["n_neighbors"] == 40
    assert 0 < d["query"]["median_us"] <= d["query"]["p99_us"]
    assert {k: v["samples"] for k, v in d["learn"].items()} == {"naive": 300, "active": 300}
    # 6 joint angles + 3 direction in, 6 out, gain and weight, plus the index: some hundreds of bytes.
    assert 100 < d["memory"]["bytes_per_sample"] < 1000
    assert d["memory"]["file_bytes_per_sample"] > 0
    # The controller's query at each search eps: even a 500-sample map points far better than chance
    # (mean cosine 0), and the approximate searches point about as well as the exact one.
    by_eps = {r["eps"]: r for r in d["direction"]}
    assert {0.0, 0.5, 1.0, 2.0} <= set(by_eps)
    assert by_eps[0.0]["alignment_mean"] > 0.5
    for r in by_eps.values():
        assert r["median_us"] > 0 and abs(r["alignment_mean"] - by_eps[0.0]["alignment_mean"]) < 0.05
    # The GRNN alone on a synthetic map of the same size (what the index's tuning was measured with).
    assert [(q["n_samples"], q["n_state"]) for q in d["synthetic"]["query"]] == [(500, 6), (500, 7)]
    for q in d["synthetic"]["query"]:
        assert q["median_us"] > 0 and q["p99_us"] >= q["median_us"] and q["bytes_per_sample"] > 0
    assert [i["chunk"] for i in d["synthetic"]["insert"]] == [1, 256]
    for i in d["synthetic"]["insert"]:
        assert i["rebuilds"] >= 1 and i["points_per_s"] > 0


def test_bench_track_times_bare_stepping_beside_tracking(tmp_path):
    """``dsmc bench track`` on the short TRC sample: per method a real-time factor and its ratio to bare
    stepping of the same character timed in the same run, in CPU time (controlled steps cost more than bare ones)."""
    from dsmc_testutil import SAMPLES

    out = tmp_path / "track.json"
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline", "bench", "track", str(SAMPLES / "pyomeca_markers.trc"),
         "--models", str(tmp_path / "models"), "--no-progress", "--set", "learn.samples=400",
         "--set", "track.follow=[hand_orientation,swivel,torso,head]", "--json", str(out)],
        capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    (r,) = json.loads(out.read_text())["results"]
    assert r["bare_real_time_factor"] > 1.0
    for method in ("dsmc", "jacobian"):
        m = r[method]
        assert m["status"] == "ok"
        assert m["bare_ratio"] == pytest.approx(m["steps"] * 0.001 / m["cpu_s"] / r["bare_real_time_factor"])
        assert 0 < m["cpu_s"] <= m["wall_s"] * 1.05
        assert 0.0 < m["bare_ratio"] < 1.5, m


def test_bench_video_times_drawing_and_encoding_per_frame(tmp_path):
    """``dsmc bench video`` on the short TRC sample: per frame the CPU time of drawing alone, of drawing
    with both encoders and what each encoder alone adds, and the files' sizes."""
    from dsmc_testutil import SAMPLES

    out = tmp_path / "video.json"
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline", "bench", "video", str(SAMPLES / "pyomeca_markers.trc"),
         "--models", str(tmp_path / "models"), "--no-progress", "--set", "learn.samples=400",
         "--set", "run.methods=[jacobian]", "--set", "video.method=jacobian", "--set", "video.width=320",
         "--set", "video.height=240", "--json", str(out)],
        capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    (r,) = json.loads(out.read_text())["results"]
    assert r["status"] == "ok" and r["frames"] == round(r["duration_s"] * 30) and (r["width"], r["height"]) == (320, 240)
    assert 0 < r["draw_ms"] < r["total_ms"] and r["encode_ms"] == pytest.approx(r["total_ms"] - r["draw_ms"])
    assert set(r["format_ms"]) == {"webm", "mp4"}
    assert set(r["mb"]) == {"webm", "mp4"} and all(v > 0 for v in r["mb"].values())
    assert "ms CPU a frame" in proc.stdout
