"""`dsmc run` and `dsmc subsample` end to end on the bundled samples, with a small learned map."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
from dsmc_testutil import SAMPLES, dsmc

from pipeline.canonical import TRACK_SCHEMA, TRACK_SCHEMA_VERSION, TrackRecord, load_npz_safe, read_meta
from pipeline.export.foxglove import read_track_mcap_summary
from pipeline.viz.plots import PLOT_FILES

SMALL = ["--set", "learn.samples=1500", "--no-progress"]


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("run")
    inputs = tmp / "in"
    inputs.mkdir()
    shutil.copy(SAMPLES / "pyomeca_markers.trc", inputs)
    shutil.copy(SAMPLES / "cmu_12_01_walk.bvh", inputs)
    (inputs / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n")
    out = tmp / "out"
    proc = dsmc("run", str(inputs), "--out", str(out), "--models", str(tmp / "models"),
                "--set", "run.max_duration_s=2.5", *SMALL)
    return proc, out


def test_batch_goes_on_past_a_bad_file(batch):
    proc, out = batch
    assert proc.returncode == 3, proc.stderr  # some inputs failed
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and "broken.bvh" in errors[0] and "Traceback" not in proc.stderr
    rows = {r["capture"]: r for r in csv.DictReader((out / "summary.csv").open())}
    assert set(rows) == {"broken", "cmu_12_01_walk", "pyomeca_markers"}
    assert rows["broken"]["status"] == "failed" and rows["broken"]["error"].startswith(str(out.parent / "in"))
    for name in ("cmu_12_01_walk", "pyomeca_markers"):
        assert rows[name]["status"] == "ok" and rows[name]["error"] == ""
        assert float(rows[name]["jacobian_right_rmse_lag_rel"]) < 0.1
    failed = json.loads((out / "broken" / "metrics.json").read_text())
    assert failed["status"] == "failed" and "broken.bvh" in failed["error"]


def test_metrics_json_has_every_method_and_arm(batch):
    _, out = batch
    m = json.loads((out / "cmu_12_01_walk" / "metrics.json").read_text())
    assert (m["capture"], m["status"], m["error"]) == ("cmu_12_01_walk", "ok", "")
    assert m["frames"] == 523 and m["duration_s"] == pytest.approx(4.35, abs=0.01)
    for method in ("dsmc", "jacobian"):
        for side in ("left", "right"):
            r = m["results"][method][side]
            for key in ("rmse_m", "rmse_lag_m", "rmse_lag_rel", "targets", "targets_reached"):
                assert key in r, (method, side, key)
            assert 0 < r["rmse_lag_m"] <= r["rmse_m"] and r["targets"] >= 2
            assert r["rmse_lag_rel"] == pytest.approx(r["rmse_lag_m"] / m["arm_length_m"][side])
            assert 0 <= r["targets_reached"] <= r["targets"]
            assert r["samples"] <= 2.5 * 120 + 1  # run.max_duration_s
            assert r["frechet_m"] > 0 and r["dtw_m"] > 0 and -1 <= r["speed_corr"] <= 1 and r["torque_rms_nm"] > 0
    assert set(m["capture_movement"]) == {"left", "right"}
    assert m["capture_movement"]["right"]["peak_speed_mps"] > 0
    for method in ("dsmc", "jacobian"):
        sim = m["simulation"][method]
        assert sim["loop"] == "planned" and 0 < sim["plan_seconds"] < sim["seconds"]
        for side in ("left", "right"):
            # the planned path itself meets the walk's targets within a few mm
            assert 0 <= sim["plan_error_m"][side]["median"] <= sim["plan_error_m"][side]["max"] < 0.02
    one_arm = json.loads((out / "pyomeca_markers" / "metrics.json").read_text())
    assert set(one_arm["results"]["dsmc"]) == {"right", "body"}  # the arm it has, and the whole body


def test_metrics_json_has_the_posture_metrics_null_where_the_capture_lacks_them(batch):
    _, out = batch
    m = json.loads((out / "cmu_12_01_walk" / "metrics.json").read_text())
    channels = m.get("retarget", {}).get("channels")
    for method in ("dsmc", "jacobian"):
        for side in ("left", "right"):
            r = m["results"][method][side]
            for key in ("swivel_deg_median", "swivel_deg_rms", "hand_orientation_deg_median", "hand_orientation_deg_rms"):
                assert key in r and (r[key] is None or r[key] >= 0), (method, side, key)
            assert set(r["landmark_error_mm"]) == set(r["landmark_error_capture_mm"]) == {"shoulder", "elbow", "wrist", "hand"}
        body = m["results"][method]["body"]
        assert set(body) == {"mpjpe_mm", "mpjpe_capture_mm", "torso_deg_median", "head_deg_median",
                             "penetration_frames_frac", "penetration_max_mm"}
        if not channels:  # before the retarget's channels: every posture metric is null, never 0
            assert all(v is None for k, v in body.items() if not k.startswith("penetration"))
    rows = {r["capture"]: r for r in csv.DictReader((out / "summary.csv").open())}
    head = next(csv.reader((out / "summary.csv").open()))
    for method in ("dsmc", "jacobian"):
        for key in ("mpjpe_mm", "torso_deg_median", "head_deg_median", "penetration_max_mm"):
            assert f"{method}_body_{key}" in head
        for side in ("left", "right"):
            for key in ("swivel_deg_median", "hand_orientation_deg_median"):
                assert f"{method}_{side}_{key}" in head
    walk = m["results"]["dsmc"]
    v = walk["body"]["mpjpe_mm"]
    assert rows["cmu_12_01_walk"]["dsmc_body_mpjpe_mm"] == ("" if v is None else f"{v:.6g}")
    assert rows["broken"]["dsmc_body_mpjpe_mm"] == ""


def test_run_manifest_and_artefacts(batch):
    _, out = batch
    run = json.loads((out / "run.json").read_text())
    assert run["config_sha256"] and run["config"]["learn"]["samples"] == 1500
    assert {c["status"] for c in run["captures"]} == {"ok", "failed"}
    assert all(len(i["sha256"]) == 64 for i in run["inputs"])
    folder = out / "cmu_12_01_walk"
    arrays = load_npz_safe(folder / "track.npz")
    meta = read_meta(arrays, folder / "track.npz", TRACK_SCHEMA, TRACK_SCHEMA_VERSION)
    assert set(meta["methods"]) == {"dsmc", "jacobian"}
    q = TrackRecord.load(folder).methods["dsmc"].q
    assert q.shape[1] == len(meta["methods"]["dsmc"]["dof_names"]) and np.isfinite(q).all()
    assert arrays["dsmc/q"].dtype == np.uint8 and meta["packed"]["dsmc/q"]["shape"] == list(q.shape)
    summary = read_track_mcap_summary(folder / "track.mcap")
    assert summary["schemas"]["/tf"] == "foxglove.FrameTransforms"
    assert summary["schemas"]["/paths"] == "foxglove.SceneUpdate"
    for topic in ("/dsmc/left/end_point", "/jacobian/right/end_point", "/captured/right/end_point"):
        assert summary["schemas"][topic] == "foxglove.PoseInFrame" and summary["topics"][topic] > 100
    for name in PLOT_FILES:
        assert (folder / "plots" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    targets = json.loads((folder / "targets.json").read_text())
    assert set(targets) == {"left", "right"}
    assert not list(out.rglob("*.tmp*"))  # every write was atomic


def test_subsample_command(tmp_path):
    proc = dsmc("subsample", str(SAMPLES / "cmu_13_26_direct_traffic_wave.bvh"), "--out", str(tmp_path), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((tmp_path / "cmu_13_26_direct_traffic_wave" / "targets.json").read_text())
    for side in ("left", "right"):
        (seg,) = doc["arms"][side]
        st = seg["stats"]
        assert st["max_error_m"] <= st["tolerance_m"] + 1e-12
        assert len(seg["times"]) == st["targets"] < 0.25 * st["samples"]
    assert "targets from" in proc.stdout


def test_run_rejects_bad_run_config(tmp_path):
    proc = dsmc("run", str(SAMPLES / "pyomeca_markers.trc"), "--out", str(tmp_path), "--set", "run.methods=[dsmc, ik]")
    assert proc.returncode == 2 and "run.methods" in proc.stderr and "Traceback" not in proc.stderr


def test_report_and_compare_commands(batch):
    _, out = batch
    assert (out / "report.html").is_file() and (out / "cmu_12_01_walk" / "index.html").is_file()
    assert (out / "cmu_12_01_walk" / "video.webm").stat().st_size > 1000  # dsmc run rendered it
    before = (out / "cmu_12_01_walk" / "video.webm").stat().st_mtime_ns
    proc = dsmc("report", str(out), "--no-video", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert f"report: {out / 'report.html'}" in proc.stdout
    assert (out / "cmu_12_01_walk" / "video.webm").stat().st_mtime_ns == before  # --no-video kept it
    proc = dsmc("compare", str(out), str(out), "--json", str(out / "cmp.json"), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    cmp = json.loads((out / "cmp.json").read_text())
    diffs = cmp["captures"]["cmu_12_01_walk"]["results"]["dsmc"]["right"]
    assert diffs["rmse_lag_m"]["diff"] == 0.0 and (out / "compare.html").is_file()
    proc = dsmc("report", str(out / "nowhere"), "--no-progress")
    assert proc.returncode == 2 and "nowhere" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("name", ["ktk_kinematics_tennis_serve.c3d", "cmu_12_01_walk.bvh", "pyomeca_markers.trc"])
def test_prepare_keyframes_the_channels_at_the_hand_targets(name):
    from pipeline.config import Config, load_config
    from pipeline.run import followed_body, prepare
    from pipeline.sim.character import Character
    from pipeline.sim.figure import figure_spec, sensed_from_cue

    ch = Character.load(Config().character.name)
    # With track.follow empty the plans carry the hand paths alone; the channels are measured.
    plain = prepare(SAMPLES / name, load_config(overrides=["track.follow=[]"]), ch)
    assert all(not p.rotations and not p.swivel for p in plain.plans.values())
    assert followed_body(plain.body, ()) is None
    cfg = Config()  # by default it follows every channel
    assert cfg.track.follow == ("hand_orientation", "swivel", "torso", "head", "fingers")
    pr = prepare(SAMPLES / name, cfg, ch)
    assert set(pr.channels) == set(pr.plans)
    for side, plan in pr.plans.items():
        chan = pr.channels[side]
        assert len(plan.rotations) == len(plan.swivel) == len(plan.segments)
        for (times, _), rot, sw, tj in zip(plan.segments, plan.rotations, plan.swivel, pr.targets_json[side],
                                           strict=True):
            assert rot.shape == (len(times), 3, 3) and sw.shape == (len(times),)
            # The targets' times are capture frames: the keyframes are the channels at those frames.
            idx = np.searchsorted(chan.time, times)
            np.testing.assert_allclose(sw, chan.swivel[idx], atol=1e-12)
            # ... the hand frames turned into the one the character senses (constant on its hand).
            C = sensed_from_cue(ch, figure_spec(ch), side, chan.radial_cue)
            np.testing.assert_allclose(rot, chan.hand_rotation[idx] @ C, atol=1e-9)
            assert len(tj["swivel_rad"]) == len(times) and len(tj["hand_rotation"]) == len(times)
    assert pr.body is pr.retargeted.body and pr.body is not None
    found = pr.retargeted.to_json()["channels"]
    want_head = {"ktk_kinematics_tennis_serve.c3d": "points", "cmu_12_01_walk.bvh": "joints",
                 "pyomeca_markers.trc": None}[name]
    assert found["head"]["source"] == want_head and pr.body.sources["head"] == want_head
    torso_only = followed_body(pr.body, ("torso",))
    assert np.array_equal(torso_only.torso_valid, pr.body.torso_valid) and not torso_only.head_valid.any()
