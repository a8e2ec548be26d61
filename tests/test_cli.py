"""The dsmc command line end to end: exit codes, one-line errors, inspect JSON, batch ingest."""

from __future__ import annotations

import csv
import json
import os
import subprocess
from pathlib import Path

import pytest
from dsmc_testutil import SAMPLES, dsmc

from pipeline.canonical import Capture

BVH = SAMPLES / "cmu_13_26_direct_traffic_wave.bvh"


def one_error_line(proc: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ")
    assert "Traceback" not in proc.stderr
    return lines[0]


def test_inspect_json_fields():
    proc = dsmc("inspect", str(BVH), "--json")
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    for key in ("format", "frames", "rate_hz", "duration_s", "points", "units", "up_axis", "gap_fraction"):
        assert key in d
    assert d["format"] == "bvh" and d["frames"] == 3029 and d["rate_hz"] == pytest.approx(120.0, rel=1e-5)
    assert d["up_axis"] == "y" and "LeftHand" in d["points"] and d["landmark_preset"] == "cmu_bvh"
    assert d["gap_fraction"] == 0.0


def test_inspect_text_mentions_the_facts():
    proc = dsmc("inspect", str(SAMPLES / "ktk_kinematics_tennis_serve.c3d"))
    assert proc.returncode == 0, proc.stderr
    for word in ("c3d", "1092", "50 Hz", "plug_in_gait", "bounding box"):
        assert word in proc.stdout


@pytest.mark.parametrize(
    "args, fragment",
    [
        (("inspect", "absent.bvh"), "absent.bvh: no such file"),
        (("inspect", "README.md"), "unsupported file type"),
        (("inspect",), "required"),
        (("ingest", str(BVH)), "--out"),
        (("inspect", str(BVH), "--set", "ingest.nope=1"), "unknown key ingest.nope"),
        (("inspect", str(BVH), "--config", "absent.yaml"), "absent.yaml: no such config file"),
        (("frobnicate",), "invalid choice"),
    ],
)
def test_usage_and_input_errors_are_one_line_exit_2(args, fragment):
    proc = dsmc(*args)
    assert proc.returncode == 2
    assert fragment in one_error_line(proc)


def test_debug_shows_the_traceback():
    proc = dsmc("inspect", "absent.bvh", "--debug")
    assert proc.returncode == 2 and "Traceback" in proc.stderr


def test_bad_file_is_named(tmp_path):
    bad = tmp_path / "garbage.c3d"
    bad.write_bytes(os.urandom(2048))
    proc = dsmc("inspect", str(bad))
    assert proc.returncode == 2
    assert str(bad) in one_error_line(proc)


def test_ingest_batch_partial_failure_keeps_good_outputs(tmp_path):
    inputs = tmp_path / "in"
    inputs.mkdir()
    (inputs / "good.bvh").write_bytes(BVH.read_bytes())
    (inputs / "sub").mkdir()
    (inputs / "sub" / "serve.c3d").write_bytes((SAMPLES / "ktk_kinematics_tennis_serve.c3d").read_bytes())
    (inputs / "broken.bvh").write_bytes(BVH.read_bytes()[:300])
    (inputs / "noise.trc").write_bytes(b"\x00\x01 not a trc")
    out = tmp_path / "out"
    proc = dsmc("ingest", str(inputs), "--out", str(out), "--no-progress")
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert "2 of 4 captures" in proc.stdout
    cap = Capture.load(out / "good.bvh.npz")
    assert cap.n_frames == 3028 and cap.source.format == "bvh"  # the T-pose frame was dropped
    assert Capture.load(out / "sub" / "serve.c3d.npz").n_points == 39
    rows = {Path(r["file"]).name: r for r in csv.DictReader((out / "summary.csv").open())}
    assert rows["good.bvh"]["status"] == "ok" and rows["good.bvh"]["landmark_preset"] == "cmu_bvh"
    assert rows["broken.bvh"]["status"] == "failed" and "broken.bvh" in rows["broken.bvh"]["error"]
    assert rows["noise.trc"]["status"] == "failed"
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]

    # A second run over bad files only must not remove or corrupt what the first one wrote.
    before = (out / "good.bvh.npz").read_bytes()
    proc = dsmc("ingest", str(inputs / "broken.bvh"), "--out", str(out), "--no-progress")
    assert proc.returncode == 2
    assert (out / "good.bvh.npz").read_bytes() == before


def test_ingest_glob_and_landmark_requirement(tmp_path):
    proc = dsmc("ingest", str(SAMPLES / "*.trc"), "--out", str(tmp_path), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "pyomeca_markers.trc.npz").exists()
    # A capture without arm landmarks fails unless the requirement is lifted.
    foot = tmp_path / "foot.csv"
    foot.write_text("time,toe_x,toe_y,toe_z\n0,0,0,0\n0.01,0,0,0.001\n")
    proc = dsmc("ingest", str(foot), "--out", str(tmp_path / "o"), "--no-progress")
    assert proc.returncode == 2 and "no arm landmarks" in proc.stderr and "toe" in proc.stderr
    proc = dsmc("ingest", str(foot), "--out", str(tmp_path / "o"), "--no-progress",
                "--set", "ingest.require_landmarks=false")
    assert proc.returncode == 0, proc.stderr


def test_config_landmarks_and_characters_commands():
    proc = dsmc("config", "--set", "ingest.units=cm")
    assert proc.returncode == 0
    assert json.loads(proc.stdout)["config"]["ingest"]["units"] == "cm"
    proc = dsmc("landmarks")
    assert proc.returncode == 0 and "plug_in_gait" in proc.stdout
    proc = dsmc("characters")
    lines = proc.stdout.splitlines()
    assert proc.returncode == 0 and lines[0].startswith("default ") and lines[1].startswith("paper6dof ")


def test_ingest_as_mcap_reads_back_equal(tmp_path):
    proc = dsmc("ingest", str(SAMPLES / "pyomeca_markers.csv"), "--out", str(tmp_path), "--as", "mcap",
                "--no-progress")
    assert proc.returncode == 0, proc.stderr
    from pipeline.config import IngestConfig
    from pipeline.formats import read_capture

    back = read_capture(tmp_path / "pyomeca_markers.csv.mcap", IngestConfig())
    assert back.equals(read_capture(SAMPLES / "pyomeca_markers.csv", IngestConfig()))


def test_every_shared_edge_file_ends_in_a_capture_or_one_clean_line(tmp_path):
    from dsmc_testutil import SHARED

    edges = sorted(p for p in SHARED.glob("*/edge") if p.is_dir()) if SHARED.is_dir() else []
    if not edges:
        pytest.skip("shared data not available")
    out = tmp_path / "out"
    proc = dsmc("ingest", *map(str, edges), "--out", str(out), "--no-progress",
                "--set", "ingest.require_landmarks=false")
    assert proc.returncode in (0, 3), proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    for line in proc.stderr.splitlines():
        assert line.startswith(("error: ", "warning: ")), line
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert len(rows) >= 30
    assert {r["status"] for r in rows} <= {"ok", "failed"}
    for r in rows:
        if r["status"] == "failed":
            assert r["error"].startswith(r["file"]), r
        else:
            Capture.load(r["output"])


def test_bench_reach_json(tmp_path):
    out = tmp_path / "reach.json"
    proc = dsmc("bench", "reach", "--controller", "jacobian", "--character", "paper6dof", "--targets", "3",
                "--seed", "2", "--no-progress", "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    d = json.loads(out.read_text())
    assert (d["controller"], d["character"], d["protocol"]) == ("jacobian", "paper6dof", "central")
    (entry,) = d["results"]
    for key in ("targets", "failures", "failure_rate", "ci95", "median_time_s"):
        assert key in entry
    assert entry["targets"] == 3 and entry["failures"] == 0 and d["seconds"] > 0
    lo, hi = entry["ci95"]
    assert 0.0 <= lo <= entry["failure_rate"] <= hi <= 1.0
    proc = dsmc("bench", "reach", "--targets", "0")
    assert proc.returncode == 2 and "--targets" in one_error_line(proc)
