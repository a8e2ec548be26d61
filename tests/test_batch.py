"""Batches: local processes and a real Dask LocalCluster give the same results; kill and resume;
one bad file, one diverging capture and one over its time limit fail alone."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from dsmc_testutil import ROOT, SAMPLES, dsmc, dsmc_command, dsmc_env

COMMON = ["--set", "learn.samples=1500", "--set", "video.enabled=false", "--set", "run.max_duration_s=2",
          "--no-progress"]


def still_trc(path: Path, frames: int = 60) -> Path:
    """The pyomeca TRC's first frame held for ``frames`` frames: a capture whose arm does not move."""
    lines = (SAMPLES / "pyomeca_markers.trc").read_text().split("\n")
    i = next(k for k, ln in enumerate(lines) if ln.startswith("1,"))
    first = lines[i].split(",")
    out = lines[:i]
    for k in range(frames):
        out.append(",".join([str(k + 1), f"{k / 100:.2f}", *first[2:]]))
    head = out[2].split(",")
    head[2] = head[7] = str(frames)
    out[2] = ",".join(head)
    path.write_text("\n".join(out) + "\n")
    return path


def _no_timings(v):
    if isinstance(v, dict):
        return {k: _no_timings(x) for k, x in v.items() if k != "seconds"}
    if isinstance(v, list):
        return [_no_timings(x) for x in v]
    return v


def results(out: Path) -> dict[str, dict]:
    """Every capture's results as stored, without what depends on the machine (wall times)."""
    keep = ("status", "error", "frames", "results", "capture_movement", "subsample", "retarget")
    return {p.parent.name: _no_timings({k: json.loads(p.read_text()).get(k) for k in keep})
            for p in sorted(out.glob("*/metrics.json"))}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    still_trc(d / "still.trc")
    for name in ("pyomeca_markers.trc", "cmu_12_01_walk.bvh"):
        (d / name).write_bytes((SAMPLES / name).read_bytes())
    return d


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return str(tmp_path_factory.mktemp("models"))


@pytest.fixture(scope="module")
def sequential(inputs, models, tmp_path_factory):
    out = tmp_path_factory.mktemp("seq") / "out"
    proc = dsmc("run", str(inputs), "--out", str(out), "--models", models, "--jobs", "1", *COMMON)
    assert proc.returncode == 0, proc.stderr
    return out


def test_dask_local_cluster_gives_the_same_results(inputs, models, sequential, tmp_path):
    out = tmp_path / "dask"
    log = tmp_path / "log.jsonl"
    proc = dsmc("run", str(inputs), "--out", str(out), "--models", models, "--executor", "dask", "--jobs", "2",
                "--log-json", str(log), *COMMON)
    assert proc.returncode == 0, proc.stderr
    assert results(out) == results(sequential)
    events = [json.loads(ln) for ln in log.read_text().splitlines()]
    assert sorted(e["capture"] for e in events if e["event"] == "done") == ["cmu_12_01_walk", "pyomeca_markers", "still"]
    parallel = tmp_path / "local2"
    proc = dsmc("run", str(inputs), "--out", str(parallel), "--models", models, "--jobs", "2", *COMMON)
    assert proc.returncode == 0, proc.stderr
    assert results(parallel) == results(sequential)


def test_a_killed_run_resumes_to_the_same_results(inputs, models, sequential, tmp_path):
    out = tmp_path / "out"
    cmd = dsmc_command("run", str(inputs), "--out", str(out), "--models", models, "--jobs", "1", *COMMON)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=dsmc_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.monotonic() + 300
    try:
        # Kill it (SIGKILL, the whole process group) once the first capture is complete, mid-batch.
        while time.monotonic() < deadline and proc.poll() is None:
            done = [p for p in out.glob("*/metrics.json") if "provenance" in p.read_text()]
            if done:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the batch finished before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert len(results(out)) < 3
    # A kill while the summary or the manifest is being rewritten leaves their hidden temporaries (the kill
    # above lands there only sometimes): the resumed run removes them.
    for name in ("summary.csv", "run.json"):
        (out / f".{name}.killed.tmp").write_text("half")
    log = tmp_path / "resume.jsonl"
    again = dsmc("run", str(inputs), "--out", str(out), "--models", models, "--jobs", "1", "--log-json", str(log),
                 *COMMON)
    assert again.returncode == 0, again.stderr
    assert results(out) == results(sequential)
    events = [json.loads(ln) for ln in log.read_text().splitlines()]
    assert any(e["event"] == "skipped" for e in events)
    assert not list(out.rglob(".*.tmp*"))
    # Up to date: nothing is redone; --force redoes everything.
    third = dsmc("run", str(inputs), "--out", str(out), "--models", models, "--jobs", "1", *COMMON)
    assert third.returncode == 0 and "3 up to date and skipped" in third.stdout
    forced = dsmc("run", str(inputs), "--out", str(out), "--models", models, "--jobs", "1", "--force", *COMMON)
    assert forced.returncode == 0 and "skipped" not in forced.stdout
    assert results(out) == results(sequential)


def test_failures_stay_isolated(inputs, models, tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    still_trc(d / "still.trc")
    (d / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n")
    (d / "wave.bvh").write_bytes((SAMPLES / "cmu_13_26_direct_traffic_wave.bvh").read_bytes())
    out = tmp_path / "out"
    # The waving arm's joints exceed 12 rad/s within 8 s (the simulation counts as diverged: both methods
    # reach 18-22 rad/s there); the still one's never.
    proc = dsmc("run", str(d), "--out", str(out), "--models", models, *COMMON,
                "--set", "run.max_duration_s=8", "--set", "track.max_joint_velocity=12")
    assert proc.returncode == 3, proc.stderr
    rows = {r["capture"]: r for r in csv.DictReader((out / "summary.csv").open())}
    assert rows["still"]["status"] == "ok"
    assert rows["broken"]["status"] == "failed" and "broken.bvh" in rows["broken"]["error"]
    assert rows["wave"]["status"] == "failed" and "diverged" in rows["wave"]["error"]
    run = json.loads((out / "run.json").read_text())
    assert {c["capture"]: c["status"] for c in run["captures"]} == {"broken": "failed", "still": "ok", "wave": "failed"}
    assert json.loads((out / "wave" / "metrics.json").read_text())["status"] == "failed"
    report = (out / "report.html").read_text()
    assert "diverged" in report and "broken.bvh" in report


def test_a_capture_over_its_time_limit_is_stopped(inputs, models, tmp_path):
    out = tmp_path / "out"
    proc = dsmc("run", str(inputs / "still.trc"), "--out", str(out), "--models", models, *COMMON,
                "--set", "run.time_limit_base_s=0.5", "--set", "run.time_limit_factor=0.01")
    assert proc.returncode == 2, proc.stderr  # the only capture failed
    m = json.loads((out / "still" / "metrics.json").read_text())
    assert m["status"] == "failed" and "over its time limit" in m["error"]


def test_batch_usage_errors(inputs, tmp_path):
    for args, key in ((["--jobs", "0"], "--jobs"), (["--scheduler", "tcp://127.0.0.1:1"], "--scheduler")):
        proc = dsmc("run", str(inputs / "still.trc"), "--out", str(tmp_path), *args)
        assert proc.returncode == 2 and key in proc.stderr and "Traceback" not in proc.stderr


def test_a_server_that_cannot_warm_up_leaves_the_capture_its_own_error(sequential, capfd):
    """A warm server whose warm-up fails (here: its models folder is a file) says so in one line, and the
    capture starts afresh and fails with its own error: no traceback reaches the batch's output."""
    from pipeline import batch

    fields = json.loads((sequential / ".dsmc" / "still.job.json").read_text())
    not_a_dir = sequential.parent / "models-is-a-file"
    not_a_dir.write_text("x")
    keep = ("input", "name", "config", "debug", "subject")
    work = sequential.parent / "cold-work"  # its own job files: the module's batch keeps its own
    work.mkdir()
    job = batch.Job(**{k: fields[k] for k in keep}, models=str(not_a_dir), out_dir=str(sequential.parent / "cold"),
                    time_limit_factor=10.0, time_limit_base_s=60.0, workdir=str(work))
    try:
        m = batch.run_job(job)
    finally:
        batch._SERVERS.close()
    assert m["status"] == "failed" and "models-is-a-file" in m["error"], m
    err = capfd.readouterr().err
    assert "Traceback" not in err and "warm-up failed" in err


def test_a_warm_server_outlives_a_capture_killed_on_its_time_limit(sequential):
    """The batch's warm server forks each capture: one killed on its time limit fails alone, and the next
    capture runs on the same server, with the same results as the batch's own."""
    from pipeline import batch

    fields = json.loads((sequential / ".dsmc" / "still.job.json").read_text())
    keep = ("input", "name", "config", "models", "debug", "subject")

    def job(out: Path, factor: float, base: float) -> batch.Job:
        return batch.Job(**{k: fields[k] for k in keep}, out_dir=str(out), time_limit_factor=factor,
                         time_limit_base_s=base, workdir=str(sequential / ".dsmc"))

    out = sequential.parent / "warm"
    try:
        killed = batch.run_job(job(out / "a", 0.0, 0.0))
        assert killed["status"] == "failed" and "over its time limit" in killed["error"]
        [server] = [s for idle in batch._SERVERS._idle.values() for s in idle]
        ok = batch.run_job(job(out / "b", 10.0, 60.0))
        assert ok["status"] == "ok", ok.get("error")
        assert [s for idle in batch._SERVERS._idle.values() for s in idle] == [server] and server.alive()
    finally:
        batch._SERVERS.close()
    # A child started afresh (where the platform cannot fork) gives the same results as a forked one.
    fresh = out / "c.job.json"
    fresh.write_text(json.dumps({**fields, "out_dir": str(out / "c"), "progress": str(out / "c.progress.json"),
                                 "stderr": None}))
    proc = subprocess.run([sys.executable, "-m", "pipeline.worker", str(fresh)], env=dsmc_env(),
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    want = {k: v for k, v in results(sequential).items() if k == "still"}
    assert results(out / "b") == want and results(out / "c") == want
